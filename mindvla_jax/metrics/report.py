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

Intervals. With ``replicates > 0`` every row (the overall one, every cluster, "no cluster", every probe)
gets an ``intervals`` dict: for each metric of :data:`INTERVAL_METRICS` that the row has frames for, a 95 %
percentile interval ``{"value", "lo", "hi", "half_width", "se"}`` from the shared cluster-stratified
bootstrap over sequences (:mod:`mindvla_jax.metrics.bootstrap`). Each statistic is bootstrapped the way its
point value is defined, over the same frames: corpus BLEU-4 from the summed per-frame n-gram counts
(:meth:`~mindvla_jax.metrics.bootstrap.Resampler.ratio`), ROUGE-L, ADE/FDE, the trust-region rate, the
per-horizon scores and intent accuracy as frame means over their frame sets, RFS as the cluster mean on the
overall row and as the frame mean on sub-rows. The bootstrap settings (replicates, seed, strata) are in the
top row's ``bootstrap`` dict. :func:`replicate_rows` returns the raw ``(point, replicates)`` pairs, which is
what a paired comparison of two runs on the same frames needs (``mindvla compare``). The sequence-level
ADEs (``seq_*``) have no interval.

Strata. The leaderboard's clusters are per sequence on WOD; a label sidecar may still name a cluster on
some frames of a sequence only. A sequence's stratum is therefore the set of clusters its frames carry
(``"cruise"``, ``"cruise|"`` for a sequence with clustered and unclustered frames, ``""`` for none), so the
resampling stays over whole sequences whatever the labels say. A stratum with one sequence cannot be
resampled within: kept alone it would contribute no variance, and a split with one sequence per cluster
(the synthetic val split: 6 sequences, 6 clusters) would get zero-width intervals on every metric. Such
strata are pooled into one (:data:`POOLED`) whenever there are two or more of them; the bootstrap info
counts the strata and the singletons left. In a replicate that drew no sequence of a pooled cluster, the
cluster-mean RFS is the mean over the clusters it drew. A row whose frames lie in fewer than two sequences
(a cluster of one sequence) keeps its value but gets no bounds (``interval_sequences`` says how many
sequences a row spans): every replicate would hold that one sequence and agree, and a zero-width interval
would claim a precision that nothing measured.
"""

from __future__ import annotations

import math
import warnings
from typing import Any, Mapping, Sequence

import numpy as np

from mindvla_jax.metrics import ade as A
from mindvla_jax.metrics import bootstrap as B
from mindvla_jax.metrics import language as L
from mindvla_jax.metrics.rfs import HORIZONS_S, dataset_rfs, rater_feedback_score

_TRAJ_KEYS = ("pred_xy", "rater_xy", "rater_scores")

# metric keys -> the key of the number of frames they average over (module doc).
FRAME_SETS = {"rfs": "num_clustered", "rfs_frame_mean": "num_rated", "trust_region_rate": "num_rated",
              "score_3s": "num_rated", "score_5s": "num_rated", "gt_ade_3s": "num_gt", "gt_ade_5s": "num_gt",
              "matched_ade_3s": "num_rated", "matched_ade_5s": "num_rated", "top_rater_ade_3s": "num_rated",
              "top_rater_ade_5s": "num_rated", "min_rater_ade_3s": "num_rated", "min_rater_ade_5s": "num_rated",
              "bleu4": "num_language", "rouge_l": "num_language", "intent_acc": "num_intent"}
# Every metric that gets a bootstrap interval: the FRAME_SETS columns and the FDEs beside their ADEs.
INTERVAL_METRICS = tuple(FRAME_SETS) + tuple(f"{n}_fde_{h}s" for n in ("gt", "matched", "top_rater", "min_rater")
                                             for h in HORIZONS_S)


def _has_cluster(clusters) -> np.ndarray:
    """Frames that carry a scenario cluster ("" or None: none, see :func:`rfs.dataset_rfs`)."""
    return np.asarray([c is not None and c != "" for c in clusters.tolist()], bool)


def _mean(values, mask) -> float:
    values = np.asarray(values, np.float64)
    return float(values[mask].mean()) if np.any(mask) else float("nan")


def jsonable(x):
    """A JSON-ready copy of nested dicts / lists of numpy scalars: NaN and infinity become null (JSON has
    neither), numpy integers and bools plain ones."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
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


def _language_frames(frames, intent_ignore) -> dict:
    """Per-frame language and intent statistics, computed once for every row (tokenising is the slow part):
    :func:`language.language_frames` plus ``intent_correct`` [B] and ``intent_known`` [B]."""
    out = {}
    if frames.get("answer_pred") is not None and frames.get("answer_ref") is not None:
        out.update(L.language_frames(list(frames["answer_pred"]), list(frames["answer_ref"])))
    if frames.get("intent_pred") is not None and frames.get("intent_gt") is not None:
        gt = np.asarray(frames["intent_gt"]).reshape(-1)
        pred = np.asarray(frames["intent_pred"]).reshape(-1)
        if pred.shape != gt.shape:
            raise ValueError(f"compute_metrics: intent_pred has {pred.shape[0]} frames, intent_gt {gt.shape[0]}")
        out["intent_known"] = ~np.isin(gt, np.asarray(list(intent_ignore), dtype=gt.dtype))
        out["intent_correct"] = (pred == gt).astype(np.float64)
    return out


def _language(lang, mask) -> dict:
    """BLEU-4 / ROUGE-L on answer words over the frames with a reference (:func:`language.language_metrics`),
    intent accuracy over the frames with a known label."""
    out = {}
    mask = np.asarray(mask, bool)
    if "scored" in lang:
        m = lang["scored"] & mask
        n = int(m.sum())
        out.update(bleu4=L.bleu_from_counts(lang["bleu_counts"][m].sum(0))[3] if n else float("nan"),
                   rouge_l=float(lang["rouge_l"][m].mean()) if n else float("nan"),
                   num_language=n, num_no_reference=int(mask.sum()) - n)
    if "intent_known" in lang:
        known = lang["intent_known"] & mask
        out["intent_acc"] = _mean(lang["intent_correct"], known)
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
                    sequence_clip_interval_s: float | None = 4.0, replicates: int = 0, seed: int = 0) -> dict:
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

    ``replicates > 0`` (needs ``sequence_id``) adds ``intervals`` to every row and ``bootstrap`` (replicates,
    seed, sequences, strata) to the top row (module doc); ``seed`` seeds the replicate draw.
    """
    stats = frame_statistics(frames, intent_ignore=intent_ignore)
    per, lang, b, clusters = stats["per"], stats["lang"], stats["num_frames"], stats["clusters"]
    everything = np.ones(b, bool)

    out = _subset(per, everything, clusters)
    out.update(_language(lang, everything))
    if per is not None and all(frames.get(k) is not None for k in ("sequence_id", "pose", "time", "future_xy")):
        out.update(_sequences(stats["pred"], frames, sequence_clip_interval_s))
    sub = {}
    if clusters is not None:
        out["per_cluster"] = {}
    if stats["probes"]:
        out["per_probe"] = {}
    for key, mask in _row_masks(stats)[1:]:
        sub[key] = {**_subset(per, mask, None), **_language(lang, mask)}
        kind, _, name = key.partition(" ")
        if kind == "cluster":
            out["per_cluster"][name] = sub[key]
        elif kind == "probe":
            out["per_probe"][name] = sub[key]
        else:
            out["no_cluster"] = sub[key]
    if replicates:
        if frames.get("sequence_id") is None:
            raise ValueError("compute_metrics: intervals (replicates > 0) need sequence_id [B]: the bootstrap "
                             "resamples whole sequences")
        rs = make_resampler(frames["sequence_id"], clusters, replicates, seed)
        reps, n_seq = replicate_rows(stats, rs), row_sequences(stats, rs)
        for key, row in [("all", out)] + list(sub.items()):
            row["intervals"] = {m: interval_of(pr, n_seq[key]) for m, pr in reps[key].items()}
            row["interval_sequences"] = n_seq[key]
        out["bootstrap"] = bootstrap_info(rs, replicates, seed, frames["sequence_id"], clusters)
    return jsonable(out)


def frame_statistics(frames: Mapping[str, Any], *, intent_ignore: Sequence = (0,)) -> dict:
    """Everything every row of :func:`compute_metrics` averages, per frame, computed once: ``per`` (the
    trajectory metrics of every frame, None without trajectories), ``lang`` (language and intent
    statistics), ``pred``, ``clusters`` and ``probes`` (name -> bool [B]), ``num_frames``. Validates the
    fields (see :func:`compute_metrics`)."""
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
    clusters = None if frames.get("cluster") is None else np.asarray(frames["cluster"], dtype=object).reshape(-1)
    if clusters is not None and clusters.shape != (b,):
        raise ValueError(f"compute_metrics: cluster has {clusters.shape[0]} frames, expected {b}")
    probes = {}
    for name, m in (frames.get("probes") or {}).items():
        m = np.asarray(m, bool).reshape(-1)
        if m.shape != (b,):
            raise ValueError(f"compute_metrics: probe {name!r} has shape {m.shape}, expected ({b},)")
        probes[str(name)] = m
    return {"per": per, "lang": _language_frames(frames, intent_ignore), "pred": pred, "clusters": clusters,
            "probes": probes, "num_frames": b}


def _row_masks(stats) -> list[tuple[str, np.ndarray]]:
    """(row key, frame mask) of every row: ``all``, ``cluster <name>``, ``no cluster``, ``probe <name>``."""
    b, clusters = stats["num_frames"], stats["clusters"]
    rows = [("all", np.ones(b, bool))]
    if clusters is not None:
        named = _has_cluster(clusters)
        for c in sorted(set(clusters[named].tolist()), key=str):
            rows.append((f"cluster {c}", clusters == c))
        if (~named).any():   # reported on their own row, never pooled into an unnamed cluster
            rows.append(("no cluster", ~named))
    rows += [(f"probe {p}", m) for p, m in stats["probes"].items()]
    return rows


POOLED = "(clusters with one sequence)"


def sequence_strata(sequence_ids, clusters) -> np.ndarray | None:
    """Per-frame stratum of the bootstrap: the sorted set of clusters its sequence's frames carry, joined
    with "|"; the strata that hold a single sequence pooled into one (:data:`POOLED`, module doc); None
    without clusters."""
    if clusters is None:
        return None
    seq = np.asarray(sequence_ids).reshape(-1).astype(str)
    cl = np.asarray(clusters, dtype=object).reshape(-1)
    if cl.shape != seq.shape:
        raise ValueError(f"bootstrap: cluster has {cl.shape[0]} frames, sequence_id {seq.shape[0]}")
    sets: dict[str, set] = {}
    for s, c in zip(seq.tolist(), cl.tolist()):
        sets.setdefault(s, set()).add("" if c is None else str(c))
    joined = {s: "|".join(sorted(v, key=lambda x: (x == "", x))) for s, v in sets.items()}
    size: dict[str, int] = {}
    for st in joined.values():
        size[st] = size.get(st, 0) + 1
    if sum(n == 1 for n in size.values()) > 1:
        joined = {s: POOLED if size[st] == 1 else st for s, st in joined.items()}
    return np.asarray([joined[s] for s in seq.tolist()], dtype=object)


def make_resampler(sequence_ids, clusters=None, replicates: int = B.DEFAULT_REPLICATES,
                   seed: int = 0) -> B.Resampler:
    """The report's bootstrap: whole sequences, stratified by :func:`sequence_strata`."""
    return B.Resampler.make(sequence_ids, sequence_strata(sequence_ids, clusters), replicates=replicates, seed=seed)


def bootstrap_info(rs: B.Resampler, replicates: int, seed: int, sequence_ids=None, clusters=None) -> dict:
    """What a reader needs to reproduce or judge an interval (recorded next to the numbers); with the
    frames' ``sequence_ids`` and ``clusters``, also how many sequences sit in the pooled stratum."""
    pooled = 0
    if sequence_ids is not None and clusters is not None:
        st = sequence_strata(sequence_ids, clusters)
        pooled = len(set(np.asarray(sequence_ids).astype(str)[st == POOLED].tolist()))
    return {"pooled_sequences": pooled, "replicates": int(replicates), "seed": int(seed), "level": 0.95, "kind": "percentile",
            "unit": "sequence", "strata": "the set of clusters of the sequence's frames; strata of one "
            "sequence pooled",
            "num_sequences": rs.num_sequences, "num_strata": int(len(np.unique(rs.strata))),
            "singleton_strata": int(rs.singleton_strata)}


def _bleu4_of_totals(t: np.ndarray) -> float:
    return L.bleu_from_counts(t)[3]


def _row_replicates(stats, rs: B.Resampler, mask, overall: bool) -> dict:
    """{metric: (point, replicates [R])} of one row (see :func:`replicate_rows`)."""
    items, out = {}, {}
    per, lang, clusters = stats["per"], stats["lang"], stats["clusters"]
    cluster_keys = []
    if per is not None:
        valid = per["valid"] & mask
        if valid.any():
            items["rfs_frame_mean"] = (per["rfs"], valid)
            if overall and clusters is not None:
                # the leaderboard's mean of per-cluster means (Resampler.cluster_mean, batched in rs.means)
                named = _has_cluster(clusters) & valid
                for c in sorted(set(clusters[named].tolist()), key=str):
                    cluster_keys.append(f"\0cluster {c}")
                    items[cluster_keys[-1]] = (per["rfs"], named & (clusters == c))
            else:
                items["rfs"] = (per["rfs"], valid)
            items["trust_region_rate"] = (per["in_trust_region"].astype(np.float64), valid)
            for h in HORIZONS_S:
                items[f"score_{h}s"] = (per[f"score_{h}s"], valid)
        for name in ("gt", "top_rater", "matched", "min_rater"):
            if f"{name}_valid" not in per:
                continue
            m = per[f"{name}_valid"] & mask & (per["valid"] if name != "gt" else True)
            if not m.any():
                continue
            for h in HORIZONS_S:
                for kind in ("ade", "fde"):
                    items[f"{name}_{kind}_{h}s"] = (per[f"{name}_{kind}_{h}s"], m)
    if "scored" in lang:
        m = lang["scored"] & mask
        if m.any():
            out["bleu4"] = rs.ratio(_bleu4_of_totals, lang["bleu_counts"], m)
            items["rouge_l"] = (lang["rouge_l"], m)
    if "intent_known" in lang:
        m = lang["intent_known"] & mask
        if m.any():
            items["intent_acc"] = (lang["intent_correct"], m)
    means = rs.means(items)
    if cluster_keys:
        # a replicate that drew no sequence of a cluster (possible only for pooled strata) averages the
        # clusters it drew
        with np.errstate(invalid="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            out["rfs"] = (float(np.mean([means[k][0] for k in cluster_keys])),
                          np.nanmean(np.stack([means.pop(k)[1] for k in cluster_keys]), axis=0))
    elif overall and per is not None and clusters is not None and (per["valid"] & mask).any():
        out["rfs"] = (float("nan"), np.full(rs.weights.shape[0], np.nan))     # no rated frame has a cluster
    order = [k for k in INTERVAL_METRICS if k in means or k in out]
    merged = {**means, **out}
    return {k: merged[k] for k in order}


def row_sequences(stats: Mapping, rs: B.Resampler) -> dict[str, int]:
    """{row key: number of sequences among the row's frames}: below 2, resampling sequences says nothing
    about the row's spread (every replicate holds the same one sequence, k times), see :func:`interval_of`."""
    return {key: int(len(np.unique(rs.seq_index[mask]))) for key, mask in _row_masks(stats)}


def interval_of(pr: tuple, sequences: int, paired_with: tuple | None = None, rs: B.Resampler | None = None) -> dict:
    """:func:`bootstrap.interval` (or :func:`bootstrap.paired` against ``paired_with``) of ``(point,
    replicates)``; no bounds (NaN, "n/a" in the table) where the row has fewer than two sequences: its
    replicates would all agree and a zero-width interval would claim a precision nothing measured."""
    out = B.paired(rs, pr, paired_with) if paired_with is not None else B.interval(*pr)
    if sequences < 2:
        out.update({k: float("nan") for k in ("lo", "hi", "half_width", "se", "mde") if k in out})
    return out


def replicate_rows(stats: Mapping, rs: B.Resampler) -> dict[str, dict[str, tuple[float, np.ndarray]]]:
    """{row key: {metric: (point, replicates [R])}} for every row of :func:`compute_metrics` (``all``,
    ``cluster <c>``, ``no cluster``, ``probe <p>``) and every metric of :data:`INTERVAL_METRICS` that the row
    has frames for. ``stats``: :func:`frame_statistics`; ``rs``: a resampler over the same frames
    (:func:`make_resampler`). Two runs on the same frames with the same ``rs`` give paired replicates
    (:func:`mindvla_jax.metrics.bootstrap.paired`)."""
    if rs.seq_index.shape[0] != stats["num_frames"]:
        raise ValueError(f"replicate_rows: the resampler has {rs.seq_index.shape[0]} frames, the statistics "
                         f"{stats['num_frames']}")
    return {key: _row_replicates(stats, rs, mask, key == "all") for key, mask in _row_masks(stats)}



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


def _half_width_cell(metrics: Mapping, keys, digits) -> str:
    """The interval line's cell: "+-h" per value (the 95 % half-width; "n/a" for a row of one sequence),
    blank for N columns and rows without intervals."""
    iv = metrics.get("intervals") or {}
    if not digits or not any(k in iv for k in keys):
        return ""
    hw = [(iv.get(k) or {}).get("half_width") for k in keys]
    return "/".join("n/a" if h is None or (isinstance(h, float) and math.isnan(h)) else f"+-{h:.{digits}f}"
                    for h in hw)


def format_table(rows: Mapping[str, Mapping], *, sub_rows: bool = True) -> str:
    """A text table like the paper's: one line per method, then its per-cluster and per-probe lines.

    Columns: L B/R (BLEU-4 / ROUGE-L), RFS-GT ADE 3/5 s, RFS-matched ADE 3/5 s, RFS (the leaderboard's
    cluster mean) and RFS frame (the plain frame mean), trust-region rate, intent accuracy, each followed by
    its N (the frames it averages over, module doc), and N, every frame. Missing values print as "--".
    Sub-rows: one per cluster, one for the frames without a cluster, one per probe, one per question type
    (``per_question``, language columns only). A row with ``intervals``
    (:func:`compute_metrics` with ``replicates``) is followed by a line of 95 % half-widths ("+-0.12") under
    its values, so that the value line stays as it was.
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
            for q, qm in (m.get("per_question") or {}).items():
                lines.append((f"  question {q}", qm))
    header = ["Method"] + [c[0] for c in _COLUMNS]
    body = []
    for n, m in lines:
        body.append([n] + [_cell(m, keys, d) for _, keys, d in _COLUMNS])
        if m.get("intervals"):
            body.append(["    95% CI"] + [_half_width_cell(m, keys, d) for _, keys, d in _COLUMNS])
    widths = [max(len(r[i]) for r in [header] + body) for i in range(len(header))]
    fmt = lambda r: "  ".join(c.ljust(widths[i]) if i == 0 else c.rjust(widths[i]) for i, c in enumerate(r))
    out = [fmt(header), "  ".join("-" * w for w in widths)]
    out += [fmt(r).rstrip() for r in body]
    boot = next((m["bootstrap"] for m in rows.values() if m.get("bootstrap")), None)
    if boot:
        note = (f"95% CI: percentile bootstrap over {boot['num_sequences']} sequences ({boot['replicates']} "
                f"replicates, seed {boot['seed']}), {_strata_note(boot)}")
        if boot.get("singleton_strata"):
            note += f"; {boot['singleton_strata']} strata hold one sequence and add no variance"
        out.append(note)
    return "\n".join(out)


# ------------------------------------------------------------------------------------- paired comparison
def row_of(doc: Mapping, key: str) -> Mapping | None:
    """The sub-dict of a :func:`compute_metrics` result that row ``key`` (:func:`replicate_rows`) names."""
    if key == "all":
        return doc
    if key == "no cluster":
        return doc.get("no_cluster")
    kind, _, name = key.partition(" ")
    return (doc.get({"cluster": "per_cluster", "probe": "per_probe"}.get(kind, "")) or {}).get(name)


def compare_runs(inputs: Mapping[str, Mapping[str, Any]], *, replicates: int = B.DEFAULT_REPLICATES, seed: int = 0,
                 intent_ignore: Sequence = (0,)) -> dict:
    """Paired differences of every run against the first, on the same frames.

    ``inputs``: {run name: :func:`compute_metrics` input}, every run over the same frames in the same order
    (the caller checks the frame names, :func:`mindvla_jax.metrics.bootstrap.same_frames`) with the same
    sequences, clusters and probes (checked here). One resampler (the first run's sequences, stratified by
    cluster) draws the replicates of every run, so a difference's replicates are the differences of the
    runs' replicates, and a run compared with itself differs by exactly zero in every replicate.

    Returns ``{"reference", "bootstrap", "num_frames", "rows": {row key: {metric: {"n", "values": {run:
    interval}, "differences": {run: interval + mde}}}}}``; a metric appears in a row where the reference has
    it, and a difference where the other run has it too (a ``vqa_only`` run has no trajectory metrics).
    """
    names = list(inputs)
    if not names:
        raise ValueError("compare_runs: no runs")
    ref = inputs[names[0]]
    seq = np.asarray(ref["sequence_id"]).astype(str)
    for n in names[1:]:
        other = inputs[n]
        for key in ("sequence_id", "cluster"):
            a, b = ref.get(key), other.get(key)
            if (a is None) != (b is None) or (a is not None and not np.array_equal(np.asarray(a).astype(str),
                                                                                 np.asarray(b).astype(str))):
                raise ValueError(f"compare_runs: {n!r} has other {key} values than {names[0]!r} on the same frames")
        pa, pb = ref.get("probes") or {}, other.get("probes") or {}
        if set(pa) != set(pb) or any(not np.array_equal(np.asarray(pa[p], bool), np.asarray(pb[p], bool)) for p in pa):
            raise ValueError(f"compare_runs: {n!r} has other probes than {names[0]!r} on the same frames")
    rs = make_resampler(seq, ref.get("cluster"), replicates, seed)
    reps, docs = {}, {}
    for n in names:
        stats = frame_statistics(inputs[n], intent_ignore=intent_ignore)
        reps[n] = replicate_rows(stats, rs)
        docs[n] = compute_metrics(inputs[n], intent_ignore=intent_ignore)
        if n == names[0]:
            n_seq = row_sequences(stats, rs)
    rows: dict[str, dict] = {}
    for key, ref_row in reps[names[0]].items():
        out = rows.setdefault(key, {})
        ref_doc = row_of(docs[names[0]], key) or {}
        for metric, ref_pr in ref_row.items():
            n_key = FRAME_SETS.get(metric) or FRAME_SETS.get(metric.replace("_fde_", "_ade_"))
            entry = {"n": ref_doc.get(n_key), "sequences": n_seq[key], "values": {}, "differences": {}}
            for n in names:
                pr = reps[n].get(key, {}).get(metric)
                if pr is None:
                    continue
                entry["values"][n] = interval_of(pr, n_seq[key])
                if n != names[0]:
                    entry["differences"][n] = interval_of(pr, n_seq[key], ref_pr, rs)
            out[metric] = entry
    return jsonable({"reference": names[0], "runs": names,
                      "bootstrap": bootstrap_info(rs, replicates, seed, seq, ref.get("cluster")),
                      "num_frames": int(len(seq)), "rows": rows})


# The metrics a comparison prints and plots (the JSON has every metric of INTERVAL_METRICS).
COMPARE_METRICS = {"rfs": "RFS (0-10)", "rfs_frame_mean": "RFS frame mean (0-10)",
                   "trust_region_rate": "trust-region rate (fraction)", "gt_ade_3s": "RFS-GT ADE 3 s (m)",
                   "gt_ade_5s": "RFS-GT ADE 5 s (m)", "matched_ade_3s": "RFS-matched ADE 3 s (m)",
                   "matched_ade_5s": "RFS-matched ADE 5 s (m)", "bleu4": "BLEU-4 (0-1)", "rouge_l": "ROUGE-L (0-1)",
                   "intent_acc": "intent accuracy (fraction)"}


def _strata_note(boot: Mapping) -> str:
    note = f"{boot['num_strata']} cluster strata"
    if boot.get("pooled_sequences"):
        note += f" ({boot['pooled_sequences']} sequences alone in their cluster pooled into one)"
    return note


def format_comparison(result: Mapping) -> str:
    """A text table of :func:`compare_runs`: one line per (row, metric, run) with the reference's value, the
    run's, the paired difference run - reference with its 95 % interval, the MDE and N."""
    ref = result["reference"]
    head = ["row", "metric", "run", "N", ref, "run value", "run - ref [95% CI]", "MDE"]
    body = []
    for key, metrics in result["rows"].items():
        for metric in COMPARE_METRICS:
            e = metrics.get(metric)
            if not e:
                continue
            for run, d in e["differences"].items():
                f = lambda x, p="": "--" if x is None else f"{x:{p}.3f}"
                body.append([key, metric, run, "--" if e["n"] is None else str(e["n"]),
                             f(e["values"][ref]["value"]), f(e["values"][run]["value"]),
                             f"{f(d['value'], '+')} [{f(d['lo'], '+')}, {f(d['hi'], '+')}]", f(d["mde"])])
    widths = [max(len(r[i]) for r in [head] + body) for i in range(len(head))]
    fmt = lambda r: "  ".join(c.ljust(widths[i]) if i < 3 else c.rjust(widths[i]) for i, c in enumerate(r))
    b = result["bootstrap"]
    lines = [fmt(head), "  ".join("-" * w for w in widths)] + [fmt(r).rstrip() for r in body]
    lines.append(f"paired over the same {result['num_frames']} frames; 95% CI: percentile bootstrap over "
                 f"{b['num_sequences']} sequences ({b['replicates']} replicates, seed {b['seed']}), {_strata_note(b)}; "
                 f"MDE: 95 % two-sided, 80 % power")
    return "\n".join(lines)
