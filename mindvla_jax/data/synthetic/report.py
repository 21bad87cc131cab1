"""Reference numbers of a generated split: what a trivial and a perfect-imitation planner score on it.

* ``constant_velocity``: the last measured velocity held for 5 s (:func:`mindvla_jax.metrics.baselines.constant_velocity`);
* ``logged_future``: the ground-truth future scored as a prediction -- the human-driver row of the paper
  (8.13 RFS on WOD-E2E val); here the "human" is the planner that drove the sequence and the raters are its
  perturbed, slowed and unsafe variants.

Each gets RFS (cluster-averaged as on the leaderboard, and the plain frame mean) on the rated frames, and ADE at
3 s / 5 s against the logged future (all frames) and against the top-rated trajectory (rated frames), overall
and on the frames of each probe. A learned model is read against these: above constant velocity on the
probe frames means the capability is used.

Two more blocks say what the split can tell apart:

* ``rater_histogram``: the rated trajectories' scores in unit bins over [0, 10], overall, per rank (best,
  second, third) and per candidate kind (:data:`mindvla_jax.data.synthetic.rating.KINDS`);
* ``power`` (:func:`benchmark_power`): constant velocity's RFS with its 95 % bootstrap interval over
  sequences (cluster-stratified, :mod:`mindvla_jax.metrics.bootstrap`), and the paired comparison of constant
  velocity against the same planner 10 % faster (its waypoints scaled by 1.1) on the same frames: the paired
  half-width and the minimum detectable effect (``bootstrap.mde``). A difference between two planners on this
  split smaller than the MDE is not something the split can show.
"""

from __future__ import annotations

import numpy as np

from mindvla_jax.data.synthetic.frames import PROBES


def _scores(pred: np.ndarray, m: dict, mask: np.ndarray) -> dict:
    from mindvla_jax.metrics.ade import gt_ade, top_rater_ade
    from mindvla_jax.metrics.rfs import dataset_rfs, rater_feedback_score

    rated = mask & (m["rater_scores"][:, 0] >= 0)
    out = {"frames": int(mask.sum()), "rated_frames": int(rated.sum())}
    if rated.any():
        speed = np.hypot(m["past"][rated, -1, 2], m["past"][rated, -1, 3])
        r = rater_feedback_score(pred[rated][:, None], np.ones((int(rated.sum()), 1)), m["rater_xy"][rated],
                                 m["rater_scores"][rated], speed)
        d = dataset_rfs(r["rfs"], clusters=m["cluster"][rated], in_trust_region=r["in_trust_region"])
        out.update(rfs=d["rfs"], rfs_frame_mean=d["rfs_frame_mean"], trust_region_rate=d["trust_region_rate"],
                   rfs_per_cluster=d["per_cluster"])
        top = top_rater_ade(pred[rated], m["rater_xy"][rated], m["rater_scores"][rated])
        out.update(top_rater_ade_3s=float(top["ade_3s"].mean()), top_rater_ade_5s=float(top["ade_5s"].mean()))
    if mask.any():
        g = gt_ade(pred[mask], m["future"][mask])
        out.update(gt_ade_3s=float(g["ade_3s"].mean()), gt_ade_5s=float(g["ade_5s"].mean()))
    return out


FASTER = 1.1              # the paired comparison's second planner: constant velocity's waypoints x 1.1
POWER_REPLICATES = 2000


def benchmark_power(sequence, cluster, past, rater_xy, rater_scores, replicates: int = POWER_REPLICATES,
                    seed: int = 0) -> dict:
    """Constant velocity's RFS with its 95 % interval over sequences, and the paired comparison against it
    10 % faster, on the rated frames (first score >= 0) of the per-frame arrays ``sequence [B]`` (sequence
    ids), ``cluster [B]``, ``past [B, 16, 6]``, ``rater_xy [B, R, 20, 2]``, ``rater_scores [B, R]``.

    Returns ``{"cv": interval, "cv_faster": interval, "paired": paired interval with "mde", "sequences",
    "rated_frames", "singleton_clusters"}`` (intervals as :func:`mindvla_jax.metrics.bootstrap.interval`)."""
    from mindvla_jax.metrics.baselines import constant_velocity
    from mindvla_jax.metrics.bootstrap import Resampler, interval, paired
    from mindvla_jax.metrics.rfs import rater_feedback_score

    scores = np.asarray(rater_scores, np.float64)
    rated = scores[:, 0] >= 0
    if not rated.any():
        raise ValueError("benchmark_power: no rated frame (every rater_scores[:, 0] < 0)")
    seq = np.asarray(sequence)[rated]
    cl = np.asarray(cluster, dtype=object)[rated]
    p = np.asarray(past, np.float64)[rated]
    speed = np.hypot(p[:, -1, 2], p[:, -1, 3])
    cv = constant_velocity(p)
    per_frame = {}
    for name, pred in (("cv", cv), ("cv_faster", FASTER * cv)):
        per_frame[name] = rater_feedback_score(pred[:, None], np.ones((len(p), 1)), np.asarray(rater_xy)[rated],
                                               scores[rated], speed)["rfs"]
    res = Resampler.make(seq, cl, replicates, seed)
    stats = {name: res.cluster_mean(v, cl) for name, v in per_frame.items()}
    return {"cv": interval(*stats["cv"]), "cv_faster": interval(*stats["cv_faster"]),
            "paired": paired(res, stats["cv"], stats["cv_faster"]), "sequences": res.num_sequences,
            "rated_frames": int(rated.sum()), "singleton_clusters": res.singleton_strata}


def rater_histogram(scores: np.ndarray, kinds: np.ndarray | None = None) -> dict:
    """Counts of the rated scores in unit bins [0, 1), ..., [9, 10]: ``all``, per rank and per kind."""
    from mindvla_jax.data.synthetic.rating import KINDS

    s = np.asarray(scores, np.float64)
    ok = s[:, 0] >= 0
    s = s[ok]
    hist = lambda v: np.histogram(np.clip(v, 0.0, 10.0), bins=10, range=(0.0, 10.0))[0].astype(int).tolist()
    out = {"bins": list(range(11)), "all": hist(s[s >= 0]),
           "rank": {r: hist(s[:, i][s[:, i] >= 0]) for i, r in enumerate(("best", "second", "third")[:s.shape[1]])}}
    if kinds is not None:
        kd = np.asarray(kinds)[ok]
        out["kind"] = {kind: hist(s[kd == i]) for i, kind in enumerate(KINDS) if (kd == i).any()}
        out["kind_mean"] = {kind: float(s[kd == i].mean()) for i, kind in enumerate(KINDS) if (kd == i).any()}
    return out


def reference_report(m: dict) -> dict:
    """``m``: per-frame arrays (past [B,16,6], future [B,20,2], rater_xy [B,3,20,2], rater_scores [B,3],
    probes [B,3] bool, cluster [B] str, has_future [B] bool, intent20 [B]; optional rater_kind [B,3] and
    sequence [B], the sequence of each frame, which the power block needs) concatenated over sequences."""
    from mindvla_jax.metrics.baselines import constant_velocity

    has = np.asarray(m["has_future"], bool)
    report = {"frames": int(len(has)), "frames_with_future": int(has.sum()),
              "rated_frames": int((m["rater_scores"][:, 0] >= 0).sum()),
              "probe_frames": {p: int(m["probes"][:, i].sum()) for i, p in enumerate(PROBES)},
              "cluster_frames": {str(c): int((m["cluster"] == c).sum()) for c in sorted(set(m["cluster"].tolist()))},
              "rater_score_mean": _rater_means(m["rater_scores"]),
              "rater_histogram": rater_histogram(m["rater_scores"], m.get("rater_kind"))}
    if not has.any():
        report["note"] = "no frame has a future (test split): no reference numbers"
        return report
    if "sequence" in m and report["rated_frames"]:
        report["power"] = benchmark_power(m["sequence"], m["cluster"], m["past"], m["rater_xy"], m["rater_scores"])
    preds = {"constant_velocity": constant_velocity(m["past"]), "logged_future": m["future"]}
    for name, pred in preds.items():
        block = {"all": _scores(pred, m, has)}
        for i, p in enumerate(PROBES):
            block[p] = _scores(pred, m, has & m["probes"][:, i])
        report[name] = block
    return report


def _rater_means(scores: np.ndarray) -> dict:
    ok = scores[:, 0] >= 0
    if not ok.any():
        return {}
    s = scores[ok]
    return {"best": float(s[:, 0].mean()), "second": float(s[:, 1].mean()), "third": float(s[:, 2].mean())}


def format_report(report: dict) -> str:
    """A short table of the reference numbers."""
    lines = [f"frames {report['frames']} (with future {report['frames_with_future']}, rated {report['rated_frames']}); "
             f"probe frames {report['probe_frames']}",
             f"mean rater scores {({k: round(v, 2) for k, v in report['rater_score_mean'].items()})}"]
    h = report.get("rater_histogram")
    if h:
        lines.append("rater score histogram (unit bins 0-1 ... 9-10):")
        lines.append(f"  {'all':<13} " + " ".join(f"{c:>5}" for c in h["all"]))
        for name, counts in [*h["rank"].items(), *h.get("kind", {}).items()]:
            mean = h.get("kind_mean", {}).get(name)
            lines.append(f"  {name:<13} " + " ".join(f"{c:>5}" for c in counts) +
                         (f"   mean {mean:.2f}" if mean is not None and name not in h["rank"] else ""))
    if "note" in report:
        return "\n".join(lines + [report["note"]])
    lines.append(f"{'planner':<18} {'subset':<9} {'frames':>6} {'rated':>5} {'RFS':>6} {'RFSfm':>6} "
                 f"{'ADE3':>6} {'ADE5':>6} {'topADE3':>7} {'topADE5':>7}")
    for name in ("constant_velocity", "logged_future"):
        for subset, r in report[name].items():
            f = lambda k: f"{r[k]:.3f}" if k in r else "-"
            lines.append(f"{name:<18} {subset:<9} {r['frames']:>6} {r['rated_frames']:>5} {f('rfs'):>6} "
                         f"{f('rfs_frame_mean'):>6} {f('gt_ade_3s'):>6} {f('gt_ade_5s'):>6} "
                         f"{f('top_rater_ade_3s'):>7} {f('top_rater_ade_5s'):>7}")
    if "power" in report:
        lines.append(format_power(report["power"]))
    return "\n".join(lines)


def format_power(pw: dict) -> str:
    """The power block as two lines (95 % intervals over sequences, cluster-stratified)."""
    cv, pr = pw["cv"], pw["paired"]
    return (f"power ({pw['sequences']} sequences, {pw['rated_frames']} rated frames, 95 % bootstrap over sequences"
            f"{', ' + str(pw['singleton_clusters']) + ' single-sequence clusters' if pw['singleton_clusters'] else ''}):"
            f"\n  constant velocity RFS {cv['value']:.3f} +- {cv['half_width']:.3f}; paired CV - CV x{FASTER} "
            f"{pr['value']:+.3f} +- {pr['half_width']:.3f}, MDE {pr['mde']:.3f}")
