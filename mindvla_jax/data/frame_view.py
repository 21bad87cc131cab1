"""A picture of one frame for eyeballing a data set: the camera views around a bird's-eye view, plus its labels.

The views are placed as they sit on the car (FRONT_LEFT, FRONT, FRONT_RIGHT on top; SIDE_LEFT and SIDE_RIGHT
beside the bird's-eye view; REAR_LEFT, REAR, REAR_RIGHT below); the bird's-eye view
(:func:`mindvla_jax.metrics.bev.draw_bev`) shows past, logged future and the rated trajectories coloured by
score. Below: the frame's name, intent, cluster, probes and QA from the label sidecar when there is one.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from mindvla_jax.intents import MINDLABEL_INTENTS
from mindvla_jax.data.schema import CAMERA_NAMES, INTENT_NAMES, DrivingFrame

_LAYOUT = (("FRONT_LEFT", "FRONT", "FRONT_RIGHT"), ("SIDE_LEFT", None, "SIDE_RIGHT"),
           ("REAR_LEFT", "REAR", "REAR_RIGHT"))


def find_frame(data: str | os.PathLike, name: str | None = None) -> tuple[DrivingFrame, Path]:
    """The frame called ``name`` (default: the first rated frame, else the first frame) under ``data`` (a shard
    directory, the official flat layout, a data set root with split directories, or a shard file); also returns
    its shard's directory. Looking at one frame mixes no splits, so every split's shards are searched."""
    from mindvla_jax.data.wod import list_shards, read_shard, shard_paths

    p = Path(data)
    if p.is_dir():
        shards = list_shards(p)
        if not shards:
            shards = [x for d in sorted(p.iterdir()) if d.is_dir() for x in list_shards(d)]
        if not shards:
            raise FileNotFoundError(f"{p}: no shards here or in a split directory below")
    else:
        shards = shard_paths(p)
    first = None
    for shard in shards:
        for frame in read_shard(shard):
            if name is not None:
                if frame.name == name:
                    return frame, shard.parent
                continue
            if first is None:
                first = (frame, shard.parent)
            if frame.preference_trajectories:
                return frame, shard.parent
    if name is not None:
        raise KeyError(f"{p}: no frame named {name!r}")
    if first is None:
        raise FileNotFoundError(f"{p}: the shards hold no frames")
    return first


def render_frame(frame: DrivingFrame, labels=None, scale: int = 3, road=None) -> Image.Image:
    """The picture of ``frame`` (``labels``: its :class:`mindvla_jax.data.labels.FrameLabels` or None;
    ``road``: the lines around it in its ego frame, :meth:`mindvla_jax.data.roads.SequenceRoad.around_world`)."""
    from mindvla_jax.metrics.bev import draw_bev

    by_name = {v: k for k, v in CAMERA_NAMES.items()}
    views = {by_name[c]: Image.open(io.BytesIO(b)).convert("RGB") for c, b in frame.images.items()}
    w = max((im.width for im in views.values()), default=64) * scale
    h = max((im.height for im in views.values()), default=48) * scale
    grid = Image.new("RGB", (3 * w, 3 * h), (30, 30, 30))
    draw = ImageDraw.Draw(grid)
    for r, row in enumerate(_LAYOUT):
        for c, cam in enumerate(row):
            if cam in views:
                grid.paste(views[cam].resize((w, h), Image.NEAREST), (c * w, r * h))
                draw.text((c * w + 3, r * h + h - 12), cam, fill=(255, 255, 0))
    rater_xy = np.stack([t for t, _ in frame.preference_trajectories]) if frame.preference_trajectories else None
    scores = np.array([s for _, s in frame.preference_trajectories]) if frame.preference_trajectories else None
    bev_frame = {"past_states": frame.past_states, "future_xy": frame.future_states, "rater_xy": rater_xy,
                 "rater_scores": scores, "road": road}
    bev = draw_bev(None, {k: v for k, v in bev_frame.items() if v is not None}, size=3 * h - 24,
                   title=f"{frame.name}  scores {[round(float(s), 1) for s in scores] if scores is not None else '-'}")
    centre = [INTENT_NAMES.get(frame.intent, str(frame.intent)), f"v0 {float(np.hypot(*frame.past_states[-1, 2:4])):.1f} m/s"]
    for k, line in enumerate(centre):
        draw.text((w + 8, h + 8 + 14 * k), line, fill=(255, 255, 255))
    lines = [f"{frame.name}   intent {INTENT_NAMES.get(frame.intent, frame.intent)}   "
             f"v0 {float(np.hypot(*frame.past_states[-1, 2:4])):.1f} m/s"]
    if labels is not None:
        on = [k for k, v in sorted(labels.probes.items()) if v]
        mind = "-" if labels.intent20 is None else MINDLABEL_INTENTS[labels.intent20]
        alts = ", ".join(labels.alternatives) or "-"
        lines.append(f"cluster {labels.cluster}   mindlabel {mind}   alternatives {alts}   probes {on or '-'}")
        lines += [f"Q: {q}   A: {a}" for q, a in labels.qa]
    text_h = 14 * len(lines) + 8
    out = Image.new("RGB", (3 * w + bev.width, max(3 * h, bev.height) + text_h), "white")
    out.paste(grid, (0, 0))
    out.paste(bev, (3 * w, 0))
    d = ImageDraw.Draw(out)
    for i, line in enumerate(lines):
        d.text((6, max(3 * h, bev.height) + 4 + 14 * i), line, fill=(0, 0, 0))
    return out


def inspect_frame(data: str | os.PathLike, name: str | None, out_png: str | os.PathLike, scale: int = 3) -> Path:
    """Find a frame (see :func:`find_frame`), draw it with its sidecar labels and save the PNG."""
    from mindvla_jax.data.labels import find_labels, read_labels

    from mindvla_jax.data.roads import read_roads

    frame, shard_dir = find_frame(data, name)
    lab_path = find_labels(shard_dir)
    labels = read_labels(lab_path).get(frame.name) if lab_path is not None else None
    road = read_roads(shard_dir).get(frame.sequence_id)
    out_png = Path(out_png)
    render_frame(frame, labels, scale, None if road is None else road.around_world(frame.pose)).save(out_png)
    return out_png
