"""The label sidecar: per-frame language and evaluation labels kept beside the shards as ``labels.jsonl``.

WOD-E2E itself carries no language; MindLabel-style annotations (and the synthetic world's ground truth) live in
a JSON Lines file next to the TFRecord shards. One object per line, keyed by the frame's ``context.name``::

    {"frame": "seq0042-017",                      # required: E2EDFrame.frame.context.name
     "cluster": "intersection",                   # optional: scenario cluster (str)
     "probes": {"occluded_pedestrian": true},     # optional: probe flags (name -> bool)
     "intent20": 7,                               # optional: MindLabel class, index into MINDLABEL_INTENTS
     "alternatives": {"turning_left": [[x, y], ...]},   # optional: class name -> 20 x 2 waypoints (ego frame, m)
     "qa": [{"q": "What should the ego vehicle do next?",
             "a": "<|intent_left|> turn left at the intersection"}]}   # optional: question/answer pairs

``alternatives`` are futures the logged driver would have driven under other MindLabel intents (the
synthetic world rolls its planner out from the frame's state, :mod:`mindvla_jax.data.synthetic.alternatives`):
the ground truth of an Intent-CFG fan-out. Names must be :data:`~mindvla_jax.intents.MINDLABEL_INTENTS`,
each value 20 finite (x, y) waypoints at 4 Hz in the frame's ego frame, metres.

Blank lines are ignored; unknown keys, wrong types, and a frame listed twice are errors naming the file and line.
Answers should begin with an intent token (see :mod:`mindvla_jax.data.prompt`). When a frame has several pairs,
the pipeline picks the driving question (:data:`~mindvla_jax.data.prompt.DRIVING_QUESTION`) by default, or one
pair per sample with its seeded RNG (``qa_mode="random"``).
"""

from __future__ import annotations

import dataclasses
import json
import os
from pathlib import Path
from typing import Mapping

import numpy as np

from mindvla_jax.intents import MINDLABEL_INTENTS

LABELS_FILENAME = "labels.jsonl"
_KEYS = {"frame", "cluster", "probes", "intent20", "qa", "alternatives"}
ALTERNATIVE_SHAPE = (20, 2)        # = schema.NUM_FUTURE waypoints, (x, y)


class LabelError(ValueError):
    """A line of the label sidecar is malformed."""


@dataclasses.dataclass(frozen=True)
class FrameLabels:
    cluster: str | None = None
    probes: Mapping[str, bool] = dataclasses.field(default_factory=dict)
    intent20: int | None = None
    qa: tuple[tuple[str, str], ...] = ()
    # MindLabel class name -> waypoints [20, 2] (float64, the frame's ego frame, metres)
    alternatives: Mapping[str, np.ndarray] = dataclasses.field(default_factory=dict)

    def to_json(self, frame: str) -> dict:
        out: dict = {"frame": frame}
        if self.cluster is not None:
            out["cluster"] = self.cluster
        if self.probes:
            out["probes"] = {k: bool(v) for k, v in sorted(self.probes.items())}
        if self.intent20 is not None:
            out["intent20"] = int(self.intent20)
        if self.qa:
            out["qa"] = [{"q": q, "a": a} for q, a in self.qa]
        if self.alternatives:
            # millimetres are plenty for a 5 s future and keep the sidecar small
            order = sorted(self.alternatives, key=MINDLABEL_INTENTS.index)
            out["alternatives"] = {k: np.round(np.asarray(self.alternatives[k], np.float64), 3).tolist() for k in order}
        return out


def _parse(obj, where: str) -> tuple[str, FrameLabels]:
    if not isinstance(obj, dict):
        raise LabelError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    unknown = set(obj) - _KEYS
    if unknown:
        raise LabelError(f"{where}: unknown keys {sorted(unknown)} (allowed: {sorted(_KEYS)})")
    frame = obj.get("frame")
    if not isinstance(frame, str) or not frame:
        raise LabelError(f"{where}: field `frame` must be a non-empty string (the frame's context.name)")
    cluster = obj.get("cluster")
    if cluster is not None and not isinstance(cluster, str):
        raise LabelError(f"{where}: field `cluster` must be a string")
    probes = obj.get("probes", {})
    if not isinstance(probes, dict) or not all(isinstance(k, str) and isinstance(v, bool) for k, v in probes.items()):
        raise LabelError(f"{where}: field `probes` must map names to true/false")
    intent20 = obj.get("intent20")
    if intent20 is not None and (not isinstance(intent20, int) or isinstance(intent20, bool) or
                                 not 0 <= intent20 < len(MINDLABEL_INTENTS)):
        raise LabelError(f"{where}: field `intent20` must be an integer in [0, {len(MINDLABEL_INTENTS)}) "
                         f"(an index into MINDLABEL_INTENTS), got {intent20!r}")
    alternatives = _parse_alternatives(obj.get("alternatives", {}), where)
    qa = obj.get("qa", [])
    if not isinstance(qa, list):
        raise LabelError(f"{where}: field `qa` must be a list of {{\"q\", \"a\"}} objects")
    pairs = []
    for k, p in enumerate(qa):
        if not (isinstance(p, dict) and set(p) == {"q", "a"} and isinstance(p["q"], str) and isinstance(p["a"], str)):
            raise LabelError(f"{where}: field `qa[{k}]` must be an object with string keys `q` and `a` only")
        pairs.append((p["q"], p["a"]))
    return frame, FrameLabels(cluster, dict(probes), intent20, tuple(pairs), alternatives)


def check_alternatives(alternatives, where: str) -> dict[str, np.ndarray]:
    """Validate {class name: waypoints}: names in MINDLABEL_INTENTS, each [20, 2] and finite; returns float64
    copies. ``where`` (file:line or a caller's name) leads every error."""
    if not isinstance(alternatives, Mapping):
        raise LabelError(f"{where}: field `alternatives` must map MindLabel class names to 20x2 waypoints")
    out = {}
    for name, wp in alternatives.items():
        if name not in MINDLABEL_INTENTS:
            raise LabelError(f"{where}: field `alternatives` has unknown intent {name!r} (allowed: MINDLABEL_INTENTS "
                             f"{list(MINDLABEL_INTENTS)})")
        try:
            arr = np.asarray(wp, np.float64)
        except (TypeError, ValueError):
            raise LabelError(f"{where}: field `alternatives.{name}` must be a 20x2 array of numbers") from None
        if arr.shape != ALTERNATIVE_SHAPE:
            raise LabelError(f"{where}: field `alternatives.{name}` must have shape {ALTERNATIVE_SHAPE}, "
                             f"got {arr.shape}")
        if not np.all(np.isfinite(arr)):
            raise LabelError(f"{where}: field `alternatives.{name}` holds non-finite values")
        out[name] = arr
    return out


def _parse_alternatives(obj, where: str) -> dict[str, np.ndarray]:
    if isinstance(obj, Mapping):
        # JSON numbers only: booleans and strings that numpy would coerce are a malformed file
        for name, wp in obj.items():
            if not (isinstance(wp, list) and all(isinstance(p, list) and all(
                    isinstance(x, (int, float)) and not isinstance(x, bool) for x in p) for p in wp)):
                raise LabelError(f"{where}: field `alternatives.{name}` must be a list of [x, y] number pairs")
    return check_alternatives(obj, where)


def read_labels(path: str | os.PathLike) -> dict[str, FrameLabels]:
    """Parse a ``labels.jsonl`` file into {frame name: FrameLabels}."""
    out: dict[str, FrameLabels] = {}
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            if not line.strip():
                continue
            where = f"{path}:{n}"
            try:
                obj = json.loads(line)
            except json.JSONDecodeError as e:
                raise LabelError(f"{where}: invalid JSON ({e})") from None
            frame, labels = _parse(obj, where)
            if frame in out:
                raise LabelError(f"{where}: frame {frame!r} is listed twice")
            out[frame] = labels
    return out


def write_labels(path: str | os.PathLike, labels: Mapping[str, FrameLabels]) -> int:
    """Write {frame name: FrameLabels} as ``labels.jsonl`` (sorted by name, atomically); returns the line count."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        for name in sorted(labels):
            f.write(json.dumps(labels[name].to_json(name), ensure_ascii=False) + "\n")
    os.replace(tmp, path)
    return len(labels)


def find_labels(shard_dir: str | os.PathLike) -> Path | None:
    """``<shard_dir>/labels.jsonl`` if it exists."""
    p = Path(shard_dir) / LABELS_FILENAME
    return p if p.is_file() else None


def probe_names(labels: Mapping[str, FrameLabels]) -> tuple[str, ...]:
    """Sorted union of the probe names used anywhere in ``labels`` (the sample's probe axis)."""
    return tuple(sorted({k for fl in labels.values() for k in fl.probes}))
