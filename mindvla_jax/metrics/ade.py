"""Displacement errors: per-frame ADE/FDE against three references, and sequence-level ADE over stitched clips.

Per frame (predictions [B, 20, 2] at 4 Hz in the frame's ego frame), ADE/FDE at 3 s use the first 12 points,
at 5 s all 20, against:

- ``gt``: the logged future ("RFS-GT ADE", the convention of external methods and the paper's tables); frames
  without a logged future (test split) are not counted;
- ``top_rater``: the highest-scored rater trajectory (the official challenge ADE; ties -> the first rater);
- ``matched``: the rater that gives the prediction its best RFS ("RFS-matched ADE"). Precisely: the rater r
  maximising ``mean_h rater_score[r] * 0.1 ** max(nd[r, h] - 1, 0)`` over the 3 s and 5 s horizons (the
  per-rater score of :func:`mindvla_jax.metrics.rfs.rater_feedback_score`), ties broken by the smaller mean
  normalised distance. One rater serves both horizons, so the 3 s and 5 s numbers are about the same
  reference;
- ``min_rater``: the minimum over raters, separately per horizon (minADE; the appendix's "rater-matched
  distance" reads like this variant, so it is reported beside the precise one).

Rater-based references need a rated frame (first rater score >= 0); absent raters (negative score) are never
chosen.

Sequence-level ADE (:func:`stitch_predictions`, :func:`sequence_ade`): per-frame predictions are stitched into
one long global trajectory by the *anchored* rule. Clip frames are chosen along the sequence at least
``clip_interval_s`` apart (greedy from the first frame; None: every frame); each clip's prediction is placed
in the global frame by its frame's logged pose and followed for its own interval, i.e. the waypoints with
time in (t_i, t_{i+1}]; the last clip keeps its whole horizon. This is the paper's "stitched clips" (4 clips
over ~17 s, each clip predicted from its own frame, re-anchored at the clip boundary by the pose chain). The
sequence ADE at horizon H is the mean error over the stitched points with 0 < t - t_0 <= H against the logged
global trajectory, linearly interpolated at the waypoint times; FDE is the error at the last such point. A
horizon that the stitched prediction or the log does not reach is NaN.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from mindvla_jax import geometry
from mindvla_jax.metrics.rfs import FREQUENCY_HZ, HORIZONS_S, rater_feedback_score

SEQUENCE_HORIZONS_S = (3, 5, 10, 15, 20, 25)
_EPS_T = 1e-6


def displacement_errors(pred_xy, ref_xy, *, frequency: int = FREQUENCY_HZ,
                        horizons_s: Sequence[int] = HORIZONS_S) -> dict:
    """ADE and FDE per sample: pred_xy, ref_xy [..., T, 2] -> {ade_3s, fde_3s, ade_5s, fde_5s} of shape [...].

    ADE at h seconds averages the point errors over the first ``h * frequency`` waypoints; FDE is the error
    at waypoint ``h * frequency - 1``.
    """
    pred = np.asarray(pred_xy, np.float64)
    ref = np.asarray(ref_xy, np.float64)
    if pred.shape[-1] != 2 or pred.shape != ref.shape:
        raise ValueError(f"displacement_errors: pred {pred.shape} and reference {ref.shape} must both be "
                         "[..., T, 2]")
    err = np.linalg.norm(pred - ref, axis=-1)
    out = {}
    for h in horizons_s:
        n = int(h * frequency)
        if n > err.shape[-1]:
            raise ValueError(f"displacement_errors: {err.shape[-1]} waypoints do not reach {h} s at "
                             f"{frequency} Hz")
        out[f"ade_{h}s"] = err[..., :n].mean(-1)
        out[f"fde_{h}s"] = err[..., n - 1]
    return out


def _check_pred(pred_xy, name):
    pred = np.asarray(pred_xy, np.float64)
    if pred.ndim != 3 or pred.shape[-1] != 2:
        raise ValueError(f"{name}: pred_xy must be [B, T, 2], got {pred.shape}")
    return pred


def _check_raters(pred, rater_xy, rater_scores, name):
    rater = np.asarray(rater_xy, np.float64)
    scores = np.asarray(rater_scores, np.float64)
    b, t = pred.shape[:2]
    if rater.ndim != 4 or rater.shape[0] != b or rater.shape[2:] != (t, 2) or scores.shape != rater.shape[:2]:
        raise ValueError(f"{name}: rater_xy {rater.shape} / rater_scores {scores.shape} must be "
                         f"[B={b}, R, T={t}, 2] / [B, R]")
    return rater, scores


def gt_ade(pred_xy, future_xy, has_future=None) -> dict:
    """RFS-GT ADE/FDE per frame against the logged future; ``valid`` [B] = has_future."""
    pred = _check_pred(pred_xy, "gt_ade")
    out = displacement_errors(pred, future_xy)
    out["valid"] = np.ones(len(pred), bool) if has_future is None else np.asarray(has_future, bool)
    return out


def top_rater_ade(pred_xy, rater_xy, rater_scores) -> dict:
    """Official challenge ADE/FDE against the highest-scored rater; ``rater`` [B] is its index."""
    pred = _check_pred(pred_xy, "top_rater_ade")
    rater, scores = _check_raters(pred, rater_xy, rater_scores, "top_rater_ade")
    best = np.argmax(np.where(scores >= 0, scores, -np.inf), axis=1)
    ref = rater[np.arange(len(pred)), best]
    out = displacement_errors(pred, ref)
    out["valid"] = scores[:, 0] >= 0
    out["rater"] = best
    return out


def rfs_matched_ade(pred_xy, rater_xy, rater_scores, init_speed, *, rfs_out: dict | None = None) -> dict:
    """RFS-matched ADE/FDE: against the rater that gives the prediction its best per-rater score.

    ``rfs_out`` may pass an already computed K = 1 :func:`rater_feedback_score` result for these inputs.
    """
    pred = _check_pred(pred_xy, "rfs_matched_ade")
    rater, scores = _check_raters(pred, rater_xy, rater_scores, "rfs_matched_ade")
    if rfs_out is None:
        rfs_out = rater_feedback_score(pred[:, None], np.ones((len(pred), 1)), rater, scores, init_speed)
    matched = np.asarray(rfs_out["matched_rater"])[:, 0]
    out = displacement_errors(pred, rater[np.arange(len(pred)), matched])
    out["valid"] = scores[:, 0] >= 0
    out["rater"] = matched
    return out


def min_rater_ade(pred_xy, rater_xy, rater_scores) -> dict:
    """minADE/minFDE over the present raters, per horizon separately."""
    pred = _check_pred(pred_xy, "min_rater_ade")
    rater, scores = _check_raters(pred, rater_xy, rater_scores, "min_rater_ade")
    per = displacement_errors(np.broadcast_to(pred[:, None], rater.shape), rater)    # each [B, R]
    absent = scores < 0
    out = {k: np.min(np.where(absent, np.inf, v), axis=1) for k, v in per.items()}
    out["valid"] = scores[:, 0] >= 0
    return out


# -------------------------------------------------------------------------------------------- sequences
def select_clip_frames(times, clip_interval_s: float | None) -> np.ndarray:
    """Indices of clip frames: greedily from the first frame, each at least ``clip_interval_s`` after the
    previous one (times must be increasing); None selects every frame."""
    times = np.asarray(times, np.float64).reshape(-1)
    if np.any(np.diff(times) <= 0):
        raise ValueError("select_clip_frames: frame times must be strictly increasing")
    if clip_interval_s is None or len(times) == 0:
        return np.arange(len(times))
    chosen = [0]
    for i in range(1, len(times)):
        if times[i] - times[chosen[-1]] >= clip_interval_s - _EPS_T:
            chosen.append(i)
    return np.asarray(chosen)


def stitch_predictions(pred_xy, poses, times, *, frequency: int = FREQUENCY_HZ,
                       clip_interval_s: float | None = None):
    """Stitch per-frame ego-frame predictions into one global trajectory (the anchored rule, module doc).

    pred_xy [N, T, 2] (frame i's waypoint k is at time times[i] + (k + 1) / frequency), poses [N, 3]
    (x, y, yaw of each frame in the sequence's global frame), times [N] seconds, increasing.
    Returns (t [M], xy [M, 2], clip [M]): waypoint times, global positions and the source frame index.
    """
    pred = np.asarray(pred_xy, np.float64)
    poses = np.asarray(poses, np.float64)
    times = np.asarray(times, np.float64).reshape(-1)
    n = len(times)
    if pred.ndim != 3 or pred.shape[0] != n or pred.shape[-1] != 2 or poses.shape != (n, 3):
        raise ValueError(f"stitch_predictions: pred_xy {pred.shape}, poses {poses.shape} and times ({n},) "
                         "must be [N, T, 2], [N, 3] and [N]")
    frames = select_clip_frames(times, clip_interval_s)
    dt = (np.arange(pred.shape[1]) + 1.0) / frequency
    ts, xys, clips = [], [], []
    for j, i in enumerate(frames):
        t = times[i] + dt
        keep = np.ones_like(t, bool) if j + 1 == len(frames) else t <= times[frames[j + 1]] + _EPS_T
        ts.append(t[keep])
        xys.append(geometry.apply(poses[i], pred[i])[keep])
        clips.append(np.full(int(keep.sum()), i))
    if not ts:
        return np.zeros(0), np.zeros((0, 2)), np.zeros(0, int)
    return np.concatenate(ts), np.concatenate(xys), np.concatenate(clips)


def logged_global_trajectory(future_xy, poses, times, has_future=None, *, frequency: int = FREQUENCY_HZ):
    """The logged global path of one sequence from its frames: each frame's position at its own time plus its
    logged future placed by its pose, later frames taking over from their own time (the stitching rule with
    every frame). Returns (t [M], xy [M, 2]) sorted by time."""
    future = np.asarray(future_xy, np.float64)
    poses = np.asarray(poses, np.float64)
    times = np.asarray(times, np.float64).reshape(-1)
    has = np.ones(len(times), bool) if has_future is None else np.asarray(has_future, bool).reshape(-1)
    ts, xys = [times], [poses[:, :2]]
    if has.any():
        t, xy, _ = stitch_predictions(future[has], poses[has], times[has], frequency=frequency)
        ts.append(t)
        xys.append(xy)
    t = np.concatenate(ts)
    xy = np.concatenate(xys)
    order = np.argsort(t, kind="stable")
    t, xy = t[order], xy[order]
    keep = np.concatenate([[True], np.diff(t) > _EPS_T])
    return t[keep], xy[keep]


def sequence_ade(pred_xy, poses, times, gt_t, gt_xy, *, horizons_s: Sequence[float] = SEQUENCE_HORIZONS_S,
                 clip_interval_s: float | None = 4.0, frequency: int = FREQUENCY_HZ) -> dict:
    """Sequence-level ADE/FDE of one sequence at ``horizons_s`` (seconds after its first frame).

    pred_xy [N, T, 2], poses [N, 3], times [N]: the sequence's frames (see :func:`stitch_predictions`);
    gt_t [M], gt_xy [M, 2]: the logged global trajectory (e.g. :func:`logged_global_trajectory`).
    Returns {ade_<h>s, fde_<h>s} as floats (NaN when the horizon is not reached) and the stitched arrays
    under ``stitched_t``, ``stitched_xy``.
    """
    t, xy, _ = stitch_predictions(pred_xy, poses, times, frequency=frequency, clip_interval_s=clip_interval_s)
    gt_t = np.asarray(gt_t, np.float64).reshape(-1)
    gt_xy = np.asarray(gt_xy, np.float64)
    if gt_xy.shape != (len(gt_t), 2) or np.any(np.diff(gt_t) <= 0):
        raise ValueError(f"sequence_ade: gt_t {gt_t.shape} must increase strictly and gt_xy {gt_xy.shape} "
                         "must be [M, 2]")
    covered = (t >= gt_t[0] - _EPS_T) & (t <= gt_t[-1] + _EPS_T)
    t, xy = t[covered], xy[covered]
    ref = np.stack([np.interp(t, gt_t, gt_xy[:, 0]), np.interp(t, gt_t, gt_xy[:, 1])], -1)
    err = np.linalg.norm(xy - ref, axis=-1)
    rel = t - float(np.asarray(times, np.float64).reshape(-1)[0])
    out = {"stitched_t": t, "stitched_xy": xy}
    for h in horizons_s:
        m = rel <= h + _EPS_T
        reached = m.any() and rel[m].max() >= h - 1.0 / frequency + _EPS_T
        out[f"ade_{h:g}s"] = float(err[m].mean()) if reached else float("nan")
        out[f"fde_{h:g}s"] = float(err[m][-1]) if reached else float("nan")
    return out
