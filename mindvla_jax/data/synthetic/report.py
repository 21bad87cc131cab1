"""Reference numbers of a generated split: what a trivial and a perfect-imitation planner score on it.

* ``constant_velocity``: the last measured velocity held for 5 s (:func:`mindvla_jax.metrics.baselines.constant_velocity`);
* ``logged_future``: the ground-truth future scored as a prediction -- the human-driver row of the paper
  (8.13 RFS on WOD-E2E val); here the "human" is the planner that drove the sequence and the raters are its
  perturbed, slowed and unsafe variants.

Each gets RFS (cluster-averaged as on the leaderboard, and the plain frame mean) on the rated frames, and ADE at
3 s / 5 s against the logged future (all frames) and against the top-rated trajectory (rated frames), overall
and on the frames of each probe. A learned model is read against these: above constant velocity on the
probe frames means the capability is used.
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


def reference_report(m: dict) -> dict:
    """``m``: per-frame arrays (past [B,16,6], future [B,20,2], rater_xy [B,3,20,2], rater_scores [B,3],
    probes [B,3] bool, cluster [B] str, has_future [B] bool, intent20 [B]) concatenated over sequences."""
    from mindvla_jax.metrics.baselines import constant_velocity

    has = np.asarray(m["has_future"], bool)
    report = {"frames": int(len(has)), "frames_with_future": int(has.sum()),
              "rated_frames": int((m["rater_scores"][:, 0] >= 0).sum()),
              "probe_frames": {p: int(m["probes"][:, i].sum()) for i, p in enumerate(PROBES)},
              "cluster_frames": {str(c): int((m["cluster"] == c).sum()) for c in sorted(set(m["cluster"].tolist()))},
              "rater_score_mean": _rater_means(m["rater_scores"])}
    if not has.any():
        report["note"] = "no frame has a future (test split): no reference numbers"
        return report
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
    return {"expert": float(s[:, 0].mean()), "conservative": float(s[:, 1].mean()), "unsafe": float(s[:, 2].mean())}


def format_report(report: dict) -> str:
    """A short table of the reference numbers."""
    lines = [f"frames {report['frames']} (with future {report['frames_with_future']}, rated {report['rated_frames']}); "
             f"probe frames {report['probe_frames']}",
             f"mean rater scores {({k: round(v, 2) for k, v in report['rater_score_mean'].items()})}"]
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
    return "\n".join(lines)
