"""The road around the ego, for bird's-eye views: ``<split>/roads.jsonl`` beside a split's shards.

WOD-E2E ships no map, so its frames have no road and every picture leaves it out. The synthetic world knows
its road: the generator writes, per sequence, the painted lines it drove along (edges, the centre line
between the directions, lane dividers, and the side arms of its junctions) in the sequence's *first ego
frame* -- the frame in which :class:`mindvla_jax.data.streams.WindowIndex` gives every frame's ``pose``. So a
frame's road is one rigid transform away (:func:`in_ego_frame`), and the file stays small (one set of lines per
sequence, not per frame).

One JSON object per line: ``{"sequence_id": str, "origin": [x, y, yaw], "lines": [{"kind": "edge" | "centre"
| "lane", "xy": [[x, y], ...]}, ...]}``: ``origin`` is the first frame's world pose, the lines' coordinates are
metres in the first ego frame, rounded to 1 cm.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mindvla_jax import geometry

ROADS_FILE = "roads.jsonl"
KINDS = ("edge", "centre", "lane")

Lines = list[tuple[str, np.ndarray]]


@dataclass(frozen=True)
class SequenceRoad:
    """One sequence's road: ``lines`` ``(kind, xy [N, 2])`` in the sequence's first ego frame, and ``origin``
    (x, y, yaw), the first frame's world pose, so a frame known only by its world pose finds its place too."""

    lines: Lines
    origin: tuple[float, float, float]

    def around(self, pose) -> Lines:
        """The lines in the ego frame (x forward, y left) of a frame at ``pose`` (x, y, yaw in the first ego
        frame: WindowIndex's ``pose`` row)."""
        pose = np.asarray(pose, np.float64)
        return [(kind, geometry.apply_inverse(pose, np.asarray(xy, np.float64))) for kind, xy in self.lines]

    def around_world(self, pose_matrix) -> Lines:
        """As :meth:`around`, for a frame whose world pose is the 4 x 4 ``pose_matrix`` (a record's ``pose``)."""
        m = np.asarray(pose_matrix, np.float64)
        world = np.array([m[0, 3], m[1, 3], math.atan2(m[1, 0], m[0, 0])])
        return self.around(geometry.relative_transform(np.asarray(self.origin, np.float64), world))


def write_roads(path, roads: dict[str, SequenceRoad]) -> None:
    """Write ``{sequence_id: SequenceRoad}`` as ``roads.jsonl``."""
    with open(path, "w") as f:
        for sid, road in roads.items():
            doc = {"sequence_id": sid, "origin": [round(float(v), 6) for v in road.origin],
                   "lines": [{"kind": k, "xy": np.round(np.asarray(xy, np.float64), 2).tolist()}
                             for k, xy in road.lines]}
            f.write(json.dumps(doc, separators=(",", ":")) + "\n")


def read_roads(split_dir) -> dict[str, SequenceRoad]:
    """The roads of a split directory (``{}`` when it has no ``roads.jsonl``: WOD-E2E, or an older cache).
    A damaged line is an error that names the file, the line and the field."""
    path = Path(split_dir) / ROADS_FILE
    if not path.is_file():
        return {}
    out: dict[str, SequenceRoad] = {}
    with open(path) as f:
        for n, text in enumerate(f, 1):
            if not text.strip():
                continue
            try:
                doc = json.loads(text)
                sid, lines = doc["sequence_id"], []
                origin = tuple(float(v) for v in doc["origin"])
                if len(origin) != 3:
                    raise ValueError(f"origin must be (x, y, yaw), got {doc['origin']!r}")
                for i, line in enumerate(doc["lines"]):
                    xy = np.asarray(line["xy"], np.float64)
                    if line["kind"] not in KINDS or xy.ndim != 2 or xy.shape[1] != 2 or not np.isfinite(xy).all():
                        raise ValueError(f"lines[{i}]: kind must be one of {KINDS} and xy finite [N, 2], got "
                                         f"kind {line['kind']!r}, xy shape {xy.shape}")
                    lines.append((line["kind"], xy))
            except (ValueError, KeyError, TypeError) as e:
                raise ValueError(f"{path}:{n}: bad road record ({type(e).__name__}: {e})") from None
            out[sid] = SequenceRoad(lines, origin)
    return out


def frame_roads(split_dir, index, names) -> list[Lines | None]:
    """The road around each frame called ``names`` (``None`` where the split has no road for its sequence):
    ``index`` is the split's :class:`mindvla_jax.data.streams.WindowIndex`, whose ``pose`` places a frame in
    its sequence's first ego frame."""
    roads = read_roads(split_dir)
    if not roads:
        return [None] * len(names)
    out = []
    for name in names:
        q, i = index.frame_position.get(str(name), (None, None))
        seq = None if q is None else index.sequences[q]
        road = None if seq is None else roads.get(seq.sequence_id)
        out.append(None if road is None else road.around(seq.pose[i]))
    return out
