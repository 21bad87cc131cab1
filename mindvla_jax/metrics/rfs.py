"""The WOD-E2E Rater Feedback Score (RFS), per frame and over a data set (DESIGN.md section 5).

One implementation serves evaluation (numpy in, numpy out, float64 like the official metric) and the GRPO
reward (JAX arrays in, JAX out, inside ``jit``): the array namespace is picked from the inputs, and every step
is a fixed-shape array expression (no Python loop over frames or time steps), so the same code traces.

Per frame (prediction k, rater r, horizon h in {3 s, 5 s}):

1. raters are padded/truncated to 3 x 20 points (:func:`pad_raters` for ragged inputs); in fixed-shape inputs
   a rater with a negative score is *absent* (the data pipeline pads with score -1). Treating it as absent is
   exactly the official padding-by-repetition, because a repeated rater changes neither a max nor an any.
   Frames whose first score is negative carry no rating: ``valid`` is False, their scores are 0.
2. the rater heading at waypoint t is the direction of the step t-1 -> t (waypoint -1 is the origin); a
   zero-length step reuses the previous heading, (1, 0) before any motion;
3. the prediction's longitudinal/lateral offsets from the rater at the horizon waypoint, along those axes;
4. thresholds: ``scale = clip(0.5 + 0.5 (v - 1.4) / (11 - 1.4), 0.5, 1)``, lateral ``scale * (1.0, 1.8)`` m,
   longitudinal 4x lateral;
5. ``nd = max(lng / lng_thr, lat / lat_thr)``;
6. ``score[r, h] = rater_score[r] * 0.1 ** max(nd - 1, 0)``; per horizon the max over raters, then the mean
   over the two horizons;
7. inside the trust region (one rater with nd <= 1 at both horizons) the score is kept as is; outside it is
   floored at 4;
8. frame RFS = sum_k prob_k * score_k.
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

HORIZONS_S = (3, 5)
FREQUENCY_HZ = 4
NUM_RATERS = 3
NUM_WAYPOINTS = 20
BASE_LAT_THRESHOLDS = (1.0, 1.8)   # metres at 3 s and 5 s, before speed scaling
LNG_MULTIPLIER = 4.0               # longitudinal threshold = 4 x lateral
DECAY = 0.1
MIN_SCORE_OUTSIDE = 4.0
SPEED_LOW, SPEED_HIGH = 1.4, 11.0  # m/s: threshold scale 0.5 at and below, 1.0 at and above


def _xp(*arrays):
    return jnp if any(isinstance(a, jax.Array) for a in arrays) else np


def _cummax(xp, a, axis: int):
    if xp is np:
        return np.maximum.accumulate(a, axis=axis)
    return jax.lax.cummax(a, axis=axis % a.ndim)


def threshold_scale(init_speed):
    """Speed scaling of the trust region: 0.5 at <= 1.4 m/s, linear, 1.0 at >= 11 m/s."""
    xp = _xp(init_speed)
    v = xp.asarray(init_speed)
    return xp.clip(0.5 + 0.5 * (v - SPEED_LOW) / (SPEED_HIGH - SPEED_LOW), 0.5, 1.0)


def rater_headings(rater_xy):
    """Unit longitudinal axes [..., T, 2] of rater trajectories [..., T, 2] (step 2 of the metric).

    The heading at waypoint t is the step from waypoint t-1 (the origin for t = 0) to t. A zero-length step
    keeps the last non-zero step's direction, and (1, 0), the ego's forward axis, before the first one.
    """
    xp = _xp(rater_xy)
    t = rater_xy.shape[-2]
    prev = xp.concatenate([xp.zeros_like(rater_xy[..., :1, :]), rater_xy[..., :-1, :]], axis=-2)
    steps = rater_xy - prev
    moving = (steps[..., 0] != 0) | (steps[..., 1] != 0)                     # [..., T]
    last = _cummax(xp, xp.where(moving, xp.arange(t), -1), axis=-1)          # last moving step <= t
    heading = xp.take_along_axis(steps, xp.maximum(last, 0)[..., None], axis=-2)
    forward = xp.asarray([1.0, 0.0], dtype=steps.dtype)
    heading = xp.where((last >= 0)[..., None], heading, forward)
    return heading / xp.linalg.norm(heading, axis=-1, keepdims=True)


def rater_feedback_score(pred_xy, pred_probs, rater_xy, rater_scores, init_speed, *,
                         frequency: int = FREQUENCY_HZ, horizons_s: Sequence[int] = HORIZONS_S,
                         base_lat_thresholds: Sequence[float] = BASE_LAT_THRESHOLDS,
                         lng_multiplier: float = LNG_MULTIPLIER, decay: float = DECAY,
                         min_score_outside: float = MIN_SCORE_OUTSIDE) -> dict:
    """Official per-frame RFS, batched over B frames, for K predictions against R raters.

    Args:
      pred_xy: [B, K, T, 2] predicted waypoints (ego frame at t = 0, 4 Hz, first point at 0.25 s).
      pred_probs: [B, K] prediction probabilities (the challenge uses K = 1, prob 1).
      rater_xy: [B, R, T, 2] rated trajectories (same T; see :func:`pad_raters` for ragged ones).
      rater_scores: [B, R] scores in [0, 10]; negative = absent rater; frames whose first score is negative
        are invalid.
      init_speed: [B] |(vx, vy)| of the last past state, m/s.
      The keyword arguments are the official constants; ``frequency=1`` reproduces the official unit tests'
      5-point setting. They must be static under ``jit``.

    Returns a dict (numpy arrays for numpy inputs, JAX arrays otherwise), H = len(horizons_s):
      rfs [B] frame score (0 where not valid); valid [B];
      score [B, K] per-prediction score after the floor; score_raw [B, K] before it;
      score_<h>s [B, K] per-horizon score (max over raters), e.g. score_3s, score_5s;
      in_trust_region [B, K]; normalized_distance [B, R, K, H] (nd);
      per_rater_score [B, R, K]: mean over horizons of rater_score * decay ** max(nd - 1, 0), -inf for
        absent raters;
      matched_rater [B, K]: the rater that gives the prediction its best per-rater score, ties broken by
        the smaller mean nd (the reference of "RFS-matched ADE");
      lat_threshold, lng_threshold [B, H] in metres.
    """
    xp = _xp(pred_xy, pred_probs, rater_xy, rater_scores, init_speed)
    dtype = np.float64 if xp is np else jnp.result_type(float)
    pred = xp.asarray(pred_xy, dtype)
    probs = xp.asarray(pred_probs, dtype)
    rater = xp.asarray(rater_xy, dtype)
    scores = xp.asarray(rater_scores, dtype)
    speed = xp.asarray(init_speed, dtype)
    if pred.ndim != 4 or pred.shape[-1] != 2:
        raise ValueError(f"rater_feedback_score: pred_xy must be [B, K, T, 2], got {pred.shape}")
    b, k, t, _ = pred.shape
    if rater.ndim != 4 or rater.shape[0] != b or rater.shape[2:] != (t, 2):
        raise ValueError(f"rater_feedback_score: rater_xy must be [B={b}, R, T={t}, 2], got {rater.shape}")
    r = rater.shape[1]
    if probs.shape != (b, k):
        raise ValueError(f"rater_feedback_score: pred_probs must be [B={b}, K={k}], got {probs.shape}")
    if scores.shape != (b, r):
        raise ValueError(f"rater_feedback_score: rater_scores must be [B={b}, R={r}], got {scores.shape}")
    if speed.shape != (b,):
        raise ValueError(f"rater_feedback_score: init_speed must be [B={b}], got {speed.shape}")
    idx = [int(h * frequency) - 1 for h in horizons_s]
    if max(idx) >= t:
        raise ValueError(f"rater_feedback_score: {t} waypoints at {frequency} Hz do not reach the "
                         f"{max(horizons_s)} s horizon")
    if len(base_lat_thresholds) != len(horizons_s):
        raise ValueError("rater_feedback_score: one base lateral threshold per horizon is needed, got "
                         f"{tuple(base_lat_thresholds)} for horizons {tuple(horizons_s)}")

    lng_axis = rater_headings(rater)[:, :, idx]                               # [B, R, H, 2]
    lat_axis = xp.stack([-lng_axis[..., 1], lng_axis[..., 0]], axis=-1)       # +90 deg
    offset = pred[:, None, :, idx] - rater[:, :, None, idx]                   # [B, R, K, H, 2]
    lng = xp.abs(xp.sum(offset * lng_axis[:, :, None], axis=-1))              # [B, R, K, H]
    lat = xp.abs(xp.sum(offset * lat_axis[:, :, None], axis=-1))
    lat_thr = threshold_scale(speed)[:, None] * xp.asarray(base_lat_thresholds, dtype)   # [B, H]
    lng_thr = lng_multiplier * lat_thr
    nd = xp.maximum(lng / lng_thr[:, None, None], lat / lat_thr[:, None, None])          # [B, R, K, H]

    valid = scores[:, 0] >= 0                                                 # [B]
    present = (scores >= 0)[:, :, None]                                       # [B, R, 1]
    pair = scores[:, :, None, None] * decay ** xp.maximum(nd - 1.0, 0.0)      # [B, R, K, H]
    pair = xp.where(present[..., None], pair, -xp.inf)
    per_horizon = xp.max(pair, axis=1)                                        # [B, K, H]
    per_horizon = xp.where(valid[:, None, None], per_horizon, 0.0)
    raw = xp.mean(per_horizon, axis=-1)                                       # [B, K]
    inside = xp.any(xp.all(nd <= 1.0, axis=-1) & present, axis=1) & valid[:, None]     # [B, K]
    score = xp.where(inside, raw, xp.maximum(raw, min_score_outside))
    score = xp.where(valid[:, None], score, 0.0)
    rfs = xp.sum(probs * score, axis=-1)

    per_rater = xp.where(present, xp.mean(xp.where(present[..., None], pair, 0.0), axis=-1), -xp.inf)
    best = xp.max(per_rater, axis=1, keepdims=True)                          # [B, 1, K]
    tie_key = xp.where(per_rater >= best, xp.mean(nd, axis=-1), xp.inf)
    matched = xp.argmin(tie_key, axis=1)                                      # [B, K]

    out = {"rfs": rfs, "valid": valid, "score": score, "score_raw": raw, "in_trust_region": inside,
           "normalized_distance": nd, "per_rater_score": per_rater, "matched_rater": matched,
           "lat_threshold": lat_thr, "lng_threshold": lng_thr}
    for j, h in enumerate(horizons_s):
        out[f"score_{h}s"] = per_horizon[..., j]
    return out


def pad_raters(trajectories: Sequence[np.ndarray], scores: Sequence[float], *,
               num_raters: int = NUM_RATERS, num_points: int = NUM_WAYPOINTS):
    """One frame's ragged rater set -> (rater_xy [3, 20, 2], scores [3]), the official way.

    Keeps the first ``num_raters`` trajectories or pads by repeating the last trajectory and its score; each
    trajectory is truncated to ``num_points`` or padded by repeating its last point. A frame without any
    rated trajectory becomes zeros with scores -1 (invalid, skipped by the metric).
    """
    if len(trajectories) != len(scores):
        raise ValueError(f"pad_raters: {len(trajectories)} trajectories but {len(scores)} scores")
    if len(trajectories) == 0:
        return np.zeros((num_raters, num_points, 2)), -np.ones(num_raters)
    trajs = list(trajectories[:num_raters])
    labels = [float(s) for s in list(scores)[:num_raters]]
    trajs += [trajs[-1]] * (num_raters - len(trajs))
    labels += [labels[-1]] * (num_raters - len(labels))
    out = np.zeros((num_raters, num_points, 2))
    for i, traj in enumerate(trajs):
        traj = np.asarray(traj, np.float64).reshape(-1, 2)
        if len(traj) == 0:
            raise ValueError(f"pad_raters: rater trajectory {i} has no points")
        n = min(len(traj), num_points)
        out[i, :n] = traj[:n]
        out[i, n:] = traj[n - 1]
    return out, np.asarray(labels, np.float64)


def pad_rater_batch(trajectories: Sequence[Sequence[np.ndarray]], scores: Sequence[Sequence[float]], **kw):
    """:func:`pad_raters` over frames: lists of B ragged rater sets -> ([B, 3, 20, 2], [B, 3])."""
    if len(trajectories) != len(scores):
        raise ValueError(f"pad_rater_batch: {len(trajectories)} frames of trajectories but {len(scores)} "
                         "frames of scores")
    pairs = [pad_raters(t, s, **kw) for t, s in zip(trajectories, scores)]
    return np.stack([p[0] for p in pairs]), np.stack([p[1] for p in pairs])


def dataset_rfs(frame_rfs, clusters=None, valid=None, in_trust_region=None) -> dict:
    """Data-set RFS from per-frame scores.

    The official leaderboard number (``rfs``) is the mean over scenario clusters of each cluster's mean frame
    RFS; ``rfs_frame_mean`` is the plain mean over frames. Only ``valid`` frames count (all if None); a
    cluster without valid frames is left out. ``clusters``: [B] ids or names (None: one cluster). A frame
    whose cluster is ``""`` or None has no cluster: it counts in ``rfs_frame_mean`` but not in ``rfs`` (pooling
    such frames into one unnamed cluster would weigh them like a real scenario cluster of the leaderboard);
    ``num_unclustered`` counts the valid ones, and ``rfs`` is NaN when no valid frame has a cluster.
    ``in_trust_region``: optional [B, K] (or [B]) booleans; ``trust_region_rate`` is the share of the valid
    frames' predictions that lie inside some rater's trust region.
    Returns plain Python floats/ints (JSON-serialisable); NaN where there is no valid frame.
    """
    frame_rfs = np.asarray(frame_rfs, np.float64).reshape(-1)
    n = frame_rfs.shape[0]
    valid = np.ones(n, bool) if valid is None else np.asarray(valid, bool).reshape(-1)
    clusters = np.zeros(n, int) if clusters is None else np.asarray(clusters).reshape(-1)
    if valid.shape[0] != n or clusters.shape[0] != n:
        raise ValueError(f"dataset_rfs: frame_rfs has {n} frames, valid {valid.shape[0]}, clusters "
                         f"{clusters.shape[0]}")
    named = np.asarray([c is not None and c != "" for c in clusters.tolist()], bool)
    per_cluster = {}
    for c in sorted(set(clusters[valid & named].tolist()), key=str):
        m = valid & named & (clusters == c)
        per_cluster[str(c)] = float(frame_rfs[m].mean())
    out = {"rfs": float(np.mean(list(per_cluster.values()))) if per_cluster else float("nan"),
           "rfs_frame_mean": float(frame_rfs[valid].mean()) if valid.any() else float("nan"),
           "per_cluster": per_cluster, "num_frames": int(valid.sum()), "num_clusters": len(per_cluster),
           "num_unclustered": int((valid & ~named).sum())}
    if in_trust_region is not None:
        tr = np.asarray(in_trust_region, bool).reshape(n, -1)
        out["trust_region_rate"] = float(tr[valid].mean()) if valid.any() else float("nan")
    return out

