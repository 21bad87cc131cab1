"""One call from per-frame arrays to the full metrics dict, and the paper-style results table.

:func:`compute_metrics` is what ``mindvla eval`` and the benchmark scripts call; its output is plain JSON
(floats, ints, strings, nested dicts; NaN becomes None). :func:`format_table` lays several such dicts out
like the paper's WOD-E2E table, with per-cluster and per-probe rows under each method.

Frame sets. Every column is an average over one stated set of frames, and its size is reported next to it
(:data:`FRAME_SETS`), so that two columns or two rows are never silently computed over different frames:

======================  ==========================================================================  ================
column                  frames                                                                       N key
======================  ==========================================================================  ================
RFS, TR rate, score_*,  rated frames: the first rater score is >= 0 (the official metric skips the  ``num_rated``
rater ADEs              others); the rater ADEs (top, matched, min) use the same frames
RFS (cluster mean)      rated frames with a scenario cluster (frames without one are counted)      ``num_clustered``
RFS-GT ADE              frames with a logged future                                                  ``num_gt``
L B/R                   frames whose reference answer has words (intent token removed)               ``num_language``
Intent acc              frames with a prediction and a label outside ``intent_ignore``               ``num_intent``
N                       every frame                                                                  ``num_frames``
======================  ==========================================================================  ================
"""

from __future__ import annotations

import math
from typing import Any, Mapping, Sequence

import numpy as np

from mindvla_jax.metrics import ade as A
from mindvla_jax.metrics import language as L
from mindvla_jax.metrics.rfs import HORIZONS_S, dataset_rfs, rater_feedback_score

_TRAJ_KEYS = ("pred_xy", "rater_xy", "rater_scores")

# metric keys -> the key of the number of frames they average over (module doc).
FRAME_SETS = {"rfs": "num_clustered", "rfs_frame_mean": "num_rated", "trust_region_rate": "num_rated",
              "score_3s": "num_rated", "score_5s": "num_rated", "gt_ade_3s": "num_gt", "gt_ade_5s": "num_gt",
              "matched_ade_3s": "num_rated", "matched_ade_5s": "num_rated", "top_rater_ade_3s": "num_rated",
              "top_rater_ade_5s": "num_rated", "min_rater_ade_3s": "num_rated", "min_rater_ade_5s": "num_rated",
              "bleu4": "num_language", "rouge_l": "num_language", "intent_acc": "num_intent"}


def _has_cluster(clusters) -> np.ndarray:
    """Frames that carry a scenario cluster ("" or None: none, see :func:`rfs.dataset_rfs`)."""
    return np.asarray([c is not None and c != "" for c in clusters.tolist()], bool)


def _mean(values, mask) -> float:
    values = np.asarray(values, np.float64)
    return float(values[mask].mean()) if np.any(mask) else float("nan")


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (np.floating, float)):
        return None if math.isnan(float(x)) or math.isinf(float(x)) else float(x)
    if isinstance(x, (np.integer, int)) and not isinstance(x, bool):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _init_speed(frames: Mapping[str, Any], b: int) -> np.ndarray:
    if frames.get("init_speed") is not None:
        return np.asarray(frames["init_speed"], np.float64).reshape(b)
    if frames.get("past_states") is not None:
        return np.linalg.norm(np.asarray(frames["past_states"], np.float64)[:, -1, 2:4], axis=-1)
    raise ValueError("compute_metrics: need init_speed [B] or past_states [B, 16, 6]")


def _frame_metrics(pred, frames, speed, b):
    """Per-frame arrays of every trajectory metric (computed once, then averaged over subsets)."""
    rater = np.asarray(frames["rater_xy"], np.float64)
    scores = np.asarray(frames["rater_scores"], np.float64)
    res = rater_feedback_score(pred[:, None], np.ones((b, 1)), rater, scores, speed)
    per = {"rfs": res["rfs"], "valid": res["valid"], "in_trust_region": res["in_trust_region"][:, 0]}
    for h in HORIZONS_S:
        per[f"score_{h}s"] = res[f"score_{h}s"][:, 0]
    refs = {"top_rater": A.top_rater_ade(pred, rater, scores),
            "matched": A.rfs_matched_ade(pred, rater, scores, speed, rfs_out=res),
            "min_rater": A.min_rater_ade(pred, rater, scores)}
    if frames.get("future_xy") is not None:
        refs["gt"] = A.gt_ade(pred, frames["future_xy"], frames.get("has_future"))
    for name, r in refs.items():
        for key, v in r.items():
            if key.startswith(("ade_", "fde_")):
                per[f"{name}_{key}"] = v
        per[f"{name}_valid"] = r["valid"]
    return per


def _subset(per, mask, clusters) -> dict:
    """Trajectory metrics over the frames of ``mask``. With ``clusters`` the ``rfs`` is the cluster mean over
    the clustered frames; without (a subset row), the frame mean of the subset."""
    out = {"num_frames": int(mask.sum())}
    if per is None:           # no trajectory (vqa_only): the trajectory columns are absent, not zero
        return out
    valid = per["valid"] & mask
    out["num_rated"] = int(valid.sum())
    ds = dataset_rfs(per["rfs"], None if clusters is None else clusters, valid, per["in_trust_region"])
    out["rfs"] = ds["rfs"]
    out["rfs_frame_mean"] = ds["rfs_frame_mean"]
    out["num_clustered"] = out["num_rated"] - ds["num_unclustered"]
    if clusters is not None:
        out["num_unclustered"] = ds["num_unclustered"]
        out["num_clusters"] = ds["num_clusters"]
    out["trust_region_rate"] = ds["trust_region_rate"]
    for h in HORIZONS_S:
        out[f"score_{h}s"] = _mean(per[f"score_{h}s"], valid)
    for name in ("gt", "top_rater", "matched", "min_rater"):
        if f"{name}_valid" not in per:
            continue
        # The rater ADEs share the RFS frames (rated frames), the GT ADE has its own (a logged future).
        m = per[f"{name}_valid"] & mask & (per["valid"] if name != "gt" else True)
        if name == "gt":
            out["num_gt"] = int(m.sum())
        for h in HORIZONS_S:
            out[f"{name}_ade_{h}s"] = _mean(per[f"{name}_ade_{h}s"], m)
            out[f"{name}_fde_{h}s"] = _mean(per[f"{name}_fde_{h}s"], m)
    return out


def _language(frames, mask, intent_ignore) -> dict:
    """BLEU-4 / ROUGE-L on answer words over the frames with a reference (:func:`language.language_metrics`),
    intent accuracy over the frames with a known label."""
    out = {}
    if frames.get("answer_pred") is not None and frames.get("answer_ref") is not None:
        hyps = [h for h, m in zip(frames["answer_pred"], mask) if m]
        refs = [r for r, m in zip(frames["answer_ref"], mask) if m]
        out.update(L.language_metrics(hyps, refs))
    if frames.get("intent_pred") is not None and frames.get("intent_gt") is not None:
        gt = np.asarray(frames["intent_gt"]).reshape(-1)
        known = np.asarray(mask, bool) & ~np.isin(gt, np.asarray(list(intent_ignore), dtype=gt.dtype))
        out["intent_acc"] = L.intent_accuracy(frames["intent_pred"], gt, mask=known)
        out["num_intent"] = int(known.sum())
    return out


def _sequences(pred, frames, clip_interval_s) -> dict:
    seq = np.asarray(frames["sequence_id"]).reshape(-1)
    poses = np.asarray(frames["pose"], np.float64)
    times = np.asarray(frames["time"], np.float64).reshape(-1)
    future = np.asarray(frames["future_xy"], np.float64)
    has = np.ones(len(seq), bool) if frames.get("has_future") is None else np.asarray(frames["has_future"], bool)
    acc: dict[str, list[float]] = {}
    for s in sorted(set(seq.tolist()), key=str):
        idx = np.flatnonzero(seq == s)
        idx = idx[np.argsort(times[idx], kind="stable")]
        gt_t, gt_xy = A.logged_global_trajectory(future[idx], poses[idx], times[idx], has[idx])
        res = A.sequence_ade(pred[idx], poses[idx], times[idx], gt_t, gt_xy, clip_interval_s=clip_interval_s)
        for h in A.SEQUENCE_HORIZONS_S:
            for kind in ("ade", "fde"):
                acc.setdefault(f"seq_{kind}_{h}s", []).append(res[f"{kind}_{h}s"])
    out = {"num_sequences": len(set(seq.tolist()))}
    for key, vals in acc.items():
        vals = [v for v in vals if not math.isnan(v)]
        out[key] = float(np.mean(vals)) if vals else float("nan")
        if key.startswith("seq_ade"):
            out[key.replace("seq_ade", "seq_count")] = len(vals)
    return out


def compute_metrics(frames: Mapping[str, Any], *, intent_ignore: Sequence = (0,),
                    sequence_clip_interval_s: float | None = 4.0) -> dict:
    """The full metrics dict for B frames, one prediction each.

    ``frames`` keys (arrays over B frames; optional ones may be missing or None):
      pred_xy [B, 20, 2], rater_xy [B, R, 20, 2], rater_scores [B, R] (required, except that a row with
        answers and no trajectory, an ordering without action such as ``vqa_only``, may leave out all three:
        its trajectory columns are then absent);
      init_speed [B] or past_states [B, 16, 6];
      future_xy [B, 20, 2] with has_future [B] -> RFS-GT ADE;
      cluster [B] scenario cluster ids/names -> official cluster-mean RFS and ``per_cluster`` rows; frames
        whose cluster is "" or None are left out of the cluster mean, counted (``num_unclustered``) and
        reported on their own as ``no_cluster``;
      probes: {name: bool [B]} -> ``per_probe`` rows (subset metrics);
      answer_pred, answer_ref: [B] strings (ref: one string or a list per frame) -> BLEU-4, ROUGE-L;
      intent_pred, intent_gt [B] -> intent accuracy (labels in ``intent_ignore`` not counted; WOD's 0 =
        UNKNOWN by default; pass ``()`` for the 20-class vocabulary);
      sequence_id [B], pose [B, 3], time [B] (with future_xy) -> sequence-level ADE/FDE at 3..25 s over
        clips at least ``sequence_clip_interval_s`` apart (:mod:`mindvla_jax.metrics.ade`).

    Subset rows report the frame mean RFS of their frames as ``rfs`` (within one cluster the official
    cluster mean is that same number). Keys: num_frames, num_rated, num_clustered, num_unclustered,
    num_clusters, num_gt, rfs, rfs_frame_mean, trust_region_rate, score_3s, score_5s,
    {gt, top_rater, matched, min_rater}_{ade, fde}_{3, 5}s, bleu4, rouge_l, num_language, num_no_reference,
    intent_acc, num_intent, seq_{ade, fde}_{3, 5, 10, 15, 20, 25}s, seq_count_<h>s, num_sequences,
    per_cluster, no_cluster, per_probe. Each average's frame set and its N key: :data:`FRAME_SETS`.
    """
    traj = frames.get("pred_xy") is not None
    missing = [k for k in _TRAJ_KEYS if frames.get(k) is None and (traj or k != "pred_xy")]
    if missing and (traj or frames.get("answer_pred") is None):
        raise ValueError(f"compute_metrics: missing required fields {missing}")
    pred = per = None
    if traj:
        pred = np.asarray(frames["pred_xy"], np.float64)
        if pred.ndim != 3 or pred.shape[-1] != 2:
            raise ValueError(f"compute_metrics: pred_xy must be [B, T, 2], got {pred.shape}")
        b = pred.shape[0]
        per = _frame_metrics(pred, frames, _init_speed(frames, b), b)
    else:
        b = len(frames["answer_pred"])
    everything = np.ones(b, bool)
    clusters = None if frames.get("cluster") is None else np.asarray(frames["cluster"], dtype=object).reshape(-1)

    out = _subset(per, everything, clusters)
    out.update(_language(frames, everything, intent_ignore))
    if traj and all(frames.get(k) is not None for k in ("sequence_id", "pose", "time", "future_xy")):
        out.update(_sequences(pred, frames, sequence_clip_interval_s))
    if clusters is not None:
        named = _has_cluster(clusters)
        out["per_cluster"] = {}
        for c in sorted(set(clusters[named].tolist()), key=str):
            m = clusters == c
            out["per_cluster"][str(c)] = {**_subset(per, m, None), **_language(frames, m, intent_ignore)}
        if (~named).any():   # reported on their own row, never pooled into an unnamed cluster
            out["no_cluster"] = {**_subset(per, ~named, None), **_language(frames, ~named, intent_ignore)}
    if frames.get("probes"):
        out["per_probe"] = {}
        for name, m in frames["probes"].items():
            m = np.asarray(m, bool).reshape(-1)
            if m.shape != (b,):
                raise ValueError(f"compute_metrics: probe {name!r} has shape {m.shape}, expected ({b},)")
            out["per_probe"][str(name)] = {**_subset(per, m, None), **_language(frames, m, intent_ignore)}
    return _jsonable(out)


# --------------------------------------------------------------------------------------------- the table
# Each metric column is followed by the number of frames it averages over (FRAME_SETS).
_COLUMNS = (("L B/R", ("bleu4", "rouge_l"), 2), ("N_L", ("num_language",), 0),
            ("RFS-GT ADE 3/5", ("gt_ade_3s", "gt_ade_5s"), 2), ("N_GT", ("num_gt",), 0),
            ("RFS-matched ADE 3/5", ("matched_ade_3s", "matched_ade_5s"), 2), ("RFS", ("rfs",), 2),
            ("N_cl", ("num_clustered",), 0), ("RFS frame", ("rfs_frame_mean",), 2),
            ("TR rate", ("trust_region_rate",), 2), ("N_rated", ("num_rated",), 0),
            ("Intent acc", ("intent_acc",), 3), ("N_int", ("num_intent",), 0), ("N", ("num_frames",), 0))


def _cell(metrics: Mapping, keys, digits) -> str:
    vals = [metrics.get(k) for k in keys]
    if all(v is None or (isinstance(v, float) and math.isnan(v)) for v in vals):
        return "--"
    return "/".join("--" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}f}"
                    for v in vals)


def format_table(rows: Mapping[str, Mapping], *, sub_rows: bool = True) -> str:
    """A text table like the paper's: one line per method, then its per-cluster and per-probe lines.

    Columns: L B/R (BLEU-4 / ROUGE-L), RFS-GT ADE 3/5 s, RFS-matched ADE 3/5 s, RFS (the leaderboard's
    cluster mean) and RFS frame (the plain frame mean), trust-region rate, intent accuracy, each followed by
    its N (the frames it averages over, module doc), and N, every frame. Missing values print as "--".
    Sub-rows: one per cluster, one for the frames without a cluster, one per probe.
    """
    lines = []
    for name, m in rows.items():
        lines.append((str(name), m))
        if sub_rows:
            for c, cm in (m.get("per_cluster") or {}).items():
                lines.append((f"  cluster {c}", cm))
            if m.get("no_cluster"):
                lines.append(("  no cluster", m["no_cluster"]))
            for p, pm in (m.get("per_probe") or {}).items():
                lines.append((f"  probe {p}", pm))
    header = ["Method"] + [c[0] for c in _COLUMNS]
    body = [[n] + [_cell(m, keys, d) for _, keys, d in _COLUMNS] for n, m in lines]
    widths = [max(len(r[i]) for r in [header] + body) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(widths[i]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(r))
    out = [fmt(header), "  ".join("-" * w for w in widths)]
    out += [fmt(r) for r in body]
    return "\n".join(out)
