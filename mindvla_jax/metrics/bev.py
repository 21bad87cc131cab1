"""Bird's-eye-view pictures of one frame (pillow only): the first thing to look at when a metric surprises.

The view is the frame's ego frame with x (forward) pointing up and y (left) pointing left, the ego box at the
origin (the rear axle), a 10 m grid, the road where the data has one (edges dark grey, the centre line
ochre, lane dividers light grey; mindvla_jax.data.roads), the past (grey), the logged future (blue), the
rated trajectories coloured by score (red 0 -> yellow 5 -> green 10) with their 3 s / 5 s trust-region boxes,
and the prediction (magenta). A legend row under the view names every colour.
"""

from __future__ import annotations

from typing import Mapping

import numpy as np
from PIL import Image, ImageDraw

from mindvla_jax.metrics.rfs import (BASE_LAT_THRESHOLDS, LNG_MULTIPLIER, rater_feedback_score, rater_headings,
                                     threshold_scale)

PAST = (140, 140, 140)
FUTURE = (40, 90, 230)
PRED = (220, 0, 200)
EGO = (30, 30, 30)
GRID = (232, 232, 232)
ROAD = {"edge": (95, 95, 95), "centre": (200, 150, 30), "lane": (175, 175, 175)}
ROAD_LABEL = {"edge": "road edge", "centre": "centre line", "lane": "lane divider"}


def plot_road(ax, road, labelled: bool = True) -> None:
    """Draw road lines ``(kind, xy [N, 2])`` (ego frame) on a matplotlib BEV axis whose horizontal axis is the
    lateral y and vertical the forward x, in :data:`ROAD`'s colours (the PNG views' own), behind everything
    else; ``labelled``: one legend entry per kind. Every matplotlib figure with a road (the fan-out figure,
    the notebooks) draws it here."""
    style = {"edge": dict(lw=1.2), "centre": dict(lw=0.9), "lane": dict(lw=0.8, ls="--")}
    shown = set()
    for kind, xy in road or []:
        label = ROAD_LABEL[kind] if labelled and kind not in shown else None
        shown.add(kind)
        ax.plot(xy[:, 1], xy[:, 0], label=label, zorder=0, color=tuple(c / 255 for c in ROAD[kind]), **style[kind])


def score_colour(score: float) -> tuple[int, int, int]:
    """Red (0) -> yellow (5) -> green (10)."""
    s = float(np.clip(score, 0.0, 10.0)) / 10.0
    if s < 0.5:
        return 220, int(40 + 360 * s), 40
    return int(220 - 400 * (s - 0.5)), 200, 40


def draw_bev(path_png, frame: Mapping, pred_xy=None, *, size: int = 512, title: str | None = None,
             trust_regions: bool = True) -> Image.Image:
    """Draw one frame and save it as a PNG at ``path_png`` (None: only return the image).

    ``frame``: a mapping with any of ``past_states`` [16, 6] (or ``past_xy`` [16, 2]), ``future_xy`` [20, 2]
    with ``has_future``, ``rater_xy`` [R, 20, 2] with ``rater_scores`` [R] (negative = absent) and
    ``init_speed`` (else taken from the last past state; sizes the trust regions), and ``road``: ``(kind,
    xy [N, 2])`` lines in the ego frame (:meth:`mindvla_jax.data.roads.SequenceRoad.around`). ``pred_xy``:
    [20, 2] or [K, 20, 2]. The title line reports the prediction's RFS when raters are present.
    """
    def arr(key):
        v = frame.get(key)
        return None if v is None else np.asarray(v, np.float64)

    past = arr("past_xy")
    states = arr("past_states")
    if past is None and states is not None:
        past = states[:, :2]
    future = arr("future_xy")
    if future is not None and "has_future" in frame and not bool(np.asarray(frame["has_future"])):
        future = None
    raters, scores = arr("rater_xy"), arr("rater_scores")
    if raters is not None:
        present = scores >= 0 if scores is not None else np.ones(len(raters), bool)
        raters = raters[present]
        scores = scores[present] if scores is not None else np.full(len(raters), 10.0)
    preds = None if pred_xy is None else np.asarray(pred_xy, np.float64).reshape(-1, np.shape(pred_xy)[-2], 2)
    speed = arr("init_speed")
    if speed is None:
        speed = np.linalg.norm(states[-1, 2:4]) if states is not None else 0.0

    road = frame.get("road") or []
    pts = [np.zeros((1, 2))] + [p.reshape(-1, 2) for p in (past, future, raters, preds) if p is not None]
    allp = np.concatenate(pts)
    lo, hi = allp.min(0) - 5.0, allp.max(0) + 5.0
    if road:   # enough of the road to read the lane: at least 40 m across the view
        grow = np.maximum(40.0 - (hi - lo), 0.0) / 2
        lo, hi = lo - grow, hi + grow
    span = float(max(hi - lo))
    header, footer = 24, 32
    scale = (size - 20) / span
    cx, cy = (lo + hi) / 2

    def px(p):
        p = np.asarray(p, np.float64).reshape(-1, 2)
        u = size / 2 - (p[:, 1] - cy) * scale
        v = header + (size - header) / 2 - (p[:, 0] - cx) * scale
        return [(float(a), float(b)) for a, b in zip(u, v)]

    img = Image.new("RGB", (size, size + header + footer), "white")
    d = ImageDraw.Draw(img)
    for g in np.arange(np.floor(lo.min() / 10) * 10, hi.max() + 10, 10.0):
        d.line(px([[g, lo[1] - 50], [g, hi[1] + 50]]), fill=GRID)
        d.line(px([[lo[0] - 50, g], [hi[0] + 50, g]]), fill=GRID)
    for kind, xy in road:
        d.line(px(xy), fill=ROAD[kind], width=2 if kind == "edge" else 1)

    if raters is not None and len(raters) and trust_regions:
        lat_thr = float(threshold_scale(speed)) * np.asarray(BASE_LAT_THRESHOLDS)
        lng_thr = LNG_MULTIPLIER * lat_thr
        heads = rater_headings(raters)
        for r in range(len(raters)):
            for j, idx in enumerate((11, 19)):
                if idx >= raters.shape[1]:
                    continue
                f = heads[r, idx]
                lat = np.array([-f[1], f[0]])
                c = raters[r, idx]
                corners = [c + sx * lng_thr[j] * f + sy * lat_thr[j] * lat
                           for sx, sy in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
                d.polygon(px(corners), outline=score_colour(scores[r]))
    d.polygon(px([[3.8, 1.0], [3.8, -1.0], [-1.0, -1.0], [-1.0, 1.0]]), outline=EGO, fill=(200, 200, 200))
    if past is not None:
        d.line(px(past), fill=PAST, width=3)
    if raters is not None:
        for r in np.argsort(scores):
            d.line(px(np.concatenate([np.zeros((1, 2)), raters[r]])), fill=score_colour(scores[r]), width=3)
    if future is not None:
        d.line(px(np.concatenate([np.zeros((1, 2)), future])), fill=FUTURE, width=2)
    if preds is not None:
        for p in preds:
            q = px(np.concatenate([np.zeros((1, 2)), p]))
            d.line(q, fill=PRED, width=2)
            for u, v in q[1:]:
                d.ellipse([u - 2, v - 2, u + 2, v + 2], fill=PRED)

    text = title or ""
    if preds is not None and raters is not None and len(raters):
        k = len(preds)
        res = rater_feedback_score(preds[None], np.full((1, k), 1.0 / k), raters[None], scores[None],
                                   np.asarray([speed]))
        text = f"{text}  RFS {float(res['rfs'][0]):.2f}".strip()
    text = f"{text}  v={float(speed):.1f} m/s  grid 10 m".strip()
    d.text((6, 6), text, fill=(0, 0, 0))
    legend = [("past", PAST), ("logged future", FUTURE)]
    legend += [("prediction", PRED)] if preds is not None else []
    legend += [("rated 0/5/10", None)] if raters is not None and len(raters) else []
    legend += [(ROAD_LABEL[k], ROAD[k]) for k in ("edge", "centre", "lane")] if road else []
    x, y = 6, size + header + 3
    for label, colour in legend:
        width = (20 if colour is None else 18) + int(d.textlength(label)) + 10
        if x + width > size and x > 6:     # wrap to the legend's second row
            x, y = 6, y + 14
        if colour is None:        # the rater scale: three swatches, red 0 -> yellow 5 -> green 10
            for j, sc in enumerate((0.0, 5.0, 10.0)):
                d.rectangle([x + 6 * j, y + 3, x + 6 * j + 5, y + 9], fill=score_colour(sc))
        else:
            d.line([(x, y + 6), (x + 14, y + 6)], fill=colour, width=3)
        d.text((x + width - 10 - int(d.textlength(label)), y), label, fill=(0, 0, 0))
        x += width
    if path_png is not None:
        img.save(path_png)
    return img
