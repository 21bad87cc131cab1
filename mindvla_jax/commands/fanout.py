"""``mindvla fanout``: Intent-CFG fan-out of a trained work directory, measured (paper: "Language-to-Action
Controllability via Intent-CFG", its figure of one frame planned under each intent).

    mindvla fanout --workdir W [--split val] [--step N] [--frames probe:intent | rated | alternatives | NAME,NAME]
                   [--max-frames 6] [--scales 0,1,1.5,3] [--ordering action_only|vqa_first]
                   [--euler-steps K] [--out DIR] [--no-plot] [--replicates 2000]

Plans the chosen frames (default: intent-probe frames, one per sequence, each streamed with its memory from
the start of its evaluation stream) under every intent of both vocabularies plus the unconditional row, at
every guidance scale, from one prefix and one noise per frame (``sampling.sample(..., fanout=)``), so plans
differ only by their condition. Writes into ``--out`` (default ``W/fanout/<split>/step_<N>/``):

* ``fanout_wod.npz`` and ``fanout_mindlabel.npz``: ``trajectory`` [I, S, F, 20, 2] (ego frame, metres),
  ``intents`` (class names, ``unconditional`` last), ``scales``, and per frame ``frame_name``,
  ``future_xy``, ``has_future``, ``label`` (the frame's class in that vocabulary, -1 if none);
* ``fanout.json``: per vocabulary and scale, the adherence (the planned trajectory's class, by the same
  trajectory labeller as the ``trajectory`` source, equals the requested one) per intent and overall with
  a 95 % bootstrap interval over the frames' sequences, chance (1 / classes), and the spread (mean pairwise
  distance of the intents' end points); and ``ground_truth``: the plans against the futures the logged
  driver drives under each intent where the data holds one (the logged future under the frame's own class,
  the synthetic world's ``alternatives`` under the others; :func:`ground_truth_futures`): per scale the ADE
  of each intent's plan to its own future, the gain over the unconditional plan, and the nearest-future
  match rate against its chance, plus how often the trajectory labeller gives those futures their own class
  (the ceiling of adherence). Also in the npz files: ``ground_truth`` [I, F, 20, 2], NaN where none;
* ``fanout_wod.png`` / ``fanout_mindlabel.png``: the first frame's front camera, a BEV of every intent at
  the paper's scale (1.5), and one panel per intent with its plan at every scale (and that intent's future
  where the data holds one), over the road around the ego where the data has one (the synthetic world's
  ``roads.jsonl``).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np

from mindvla_jax import evaluation
from mindvla_jax.commands.eval import add_bootstrap_args
from mindvla_jax.data.prompt import wod_intent_to_class
from mindvla_jax.intents import MINDLABEL_INTENTS, VOCABULARIES, WOD_INTENTS, mindlabel_from_trajectory
from mindvla_jax.metrics.bev import plot_road
from mindvla_jax.model import action as act
from mindvla_jax.model.sampling import FANOUT_ORDERINGS

PAPER_SCALE = 1.5


def vocab_rows(cfg, vocabulary: str) -> list[int]:
    """Embedding rows of every class of ``vocabulary`` (the layout of ``act.class_rows``)."""
    n = act.vocabulary_size(cfg, vocabulary)
    base = 0 if vocabulary == "wod" else cfg.action.num_intents
    return [base + c for c in range(n)]


def trajectory_labels(vocabulary: str, traj: np.ndarray, init_speed: np.ndarray) -> np.ndarray:
    """Class of each trajectory ``[..., F, 20, 2]`` by the trajectory labeller of ``vocabulary``."""
    if vocabulary == "wod":            # the rule reads the last waypoint: any leading axes
        return np.asarray(act.trajectory_intent(traj))
    frames = traj.shape[-3]
    speed = np.broadcast_to(np.asarray(init_speed, np.float64), (traj.size // (frames * 40), frames)).reshape(-1)
    return mindlabel_from_trajectory(traj.reshape(-1, *traj.shape[-2:]), speed).reshape(traj.shape[:-2])


def intent_hits(vocabulary: str, traj: np.ndarray, init_speed) -> np.ndarray:
    """``[I, S, F]`` bool: whether the plan of intent ``i`` at scale ``s`` on frame ``f`` of a fan-out ``traj``
    [I + 1, S, F, 20, 2] (unconditional last) gets the requested class from the trajectory labeller. Its mean
    over intents is a frame's adherence, so two runs (or seeds) on the same frames compare frame by frame."""
    cond = traj[:-1]
    labels = trajectory_labels(vocabulary, cond, init_speed)             # [I, S, F]
    return labels == np.arange(cond.shape[0])[:, None, None]


def plan_spread(traj: np.ndarray) -> np.ndarray:
    """``[S, F]``: the mean end-point distance (m) between the plans of two different intents of a fan-out
    ``traj`` [I + 1, S, F, 20, 2] (unconditional last)."""
    ends = traj[:-1, :, :, -1]                                           # [I, S, F, 2]
    n = ends.shape[0]
    d = np.linalg.norm(ends[:, None] - ends[None, :], axis=-1)           # [I, I, S, F]
    return d.sum((0, 1)) / max(n * (n - 1), 1)


def adherence(vocabulary: str, traj: np.ndarray, scales, init_speed, sequence_ids, clusters, replicates: int,
              seed: int) -> dict:
    """Adherence and spread of a fan-out ``traj`` [I + 1, S, F, 20, 2] (unconditional last) per scale."""
    from mindvla_jax.metrics.bootstrap import Resampler, interval

    classes = VOCABULARIES[vocabulary][:traj.shape[0] - 1]
    hit = intent_hits(vocabulary, traj, init_speed)                      # [I, S, F]
    spread = plan_spread(traj)
    res = Resampler.make(np.asarray(sequence_ids), np.asarray(clusters, dtype=object), replicates, seed)
    out = {"chance": 1.0 / len(classes), "frames": int(traj.shape[2]), "scales": {}}
    for s in range(traj.shape[1]):
        point, reps = res.mean(hit[:, s].mean(0).astype(np.float64))
        out["scales"][f"{float(scales[s]):g}"] = {
            "adherence": interval(point, reps),
            "per_intent": {c: float(hit[i, s].mean()) for i, c in enumerate(classes)},
            "spread_m": float(spread[s].mean())}
    return out


# WOD's classes that a MindLabel alternative future is a ground truth for: the junction's other turn options
# (lane changes, stops and u-turns are no WOD intent)
WOD_FROM_ALTERNATIVE = {"turning_left": WOD_INTENTS.index("left"), "turning_right": WOD_INTENTS.index("right")}


def ground_truth_futures(vocabulary: str, n_classes: int, future_xy, has_future, label, alternatives) -> np.ndarray:
    """``[I, F, 20, 2]``: per class of ``vocabulary`` and frame, the future the logged driver drives under that
    class where the data holds one, NaN elsewhere -- the ground truth a fan-out is measured against.

    The frame's own class (``label``, -1 none) gets the logged future; the other classes get the synthetic
    world's alternative futures (``labels.jsonl`` ``alternatives``: the logged driver's planner restarted from
    the frame's state under another MindLabel intent, :mod:`mindvla_jax.data.synthetic.alternatives`), which
    WOD's vocabulary reads through :data:`WOD_FROM_ALTERNATIVE`. Why: adherence asks only whether a plan *looks
    like* its class to a trajectory labeller; the ground truth asks whether it is the future that intent leads
    to on this road, and it needs no labeller."""
    frames = len(label)
    gt = np.full((n_classes, frames, 20, 2), np.nan)
    for f in range(frames):
        own = int(label[f])
        for name, wp in (alternatives[f] or {}).items():
            c = MINDLABEL_INTENTS.index(name) if vocabulary == "mindlabel" else WOD_FROM_ALTERNATIVE.get(name, -1)
            if 0 <= c < n_classes and c != own:
                gt[c, f] = np.asarray(wp, np.float64)
        if 0 <= own < n_classes and bool(has_future[f]):
            gt[own, f] = np.asarray(future_xy[f], np.float64)
    return gt


def ground_truth_scores(traj: np.ndarray, gt: np.ndarray) -> dict:
    """Per-frame scores of a fan-out ``traj`` [I + 1, S, F, 20, 2] (unconditional last) against its ground
    truth ``gt`` [I, F, 20, 2] (NaN where a class has none), averaged over the classes a frame has:

    * ``ade`` [S, F]: the ADE (m) of the plan of class c to the future of class c;
    * ``gain`` [S, F]: the unconditional plan's ADE to those futures minus it (m; > 0: conditioning on the
      intent moved the plan toward the future of that intent);
    * ``match`` [S, F]: whether the plan of class c is nearer (ADE) to the future of c than to every other
      future of the frame (frames with >= 2 futures; at s = 0 every plan is the unconditional one, so exactly
      one class matches: the chance rate);
    * ``chance`` [F]: 1 / the number of the frame's futures, the match rate of plans that ignore the intent;
    * ``futures`` [F]: how many classes of the frame have a future.

    NaN where a frame has no future (``match``, ``chance``: fewer than 2). Only classes with a future enter a
    frame's mean, so a non-finite plan there makes the frame's value NaN (which :func:`ground_truth` refuses
    to average), and one of a class without a future does not count."""
    has = np.isfinite(gt).all((-2, -1))                                          # [I, F]
    plans = traj[:-1]                                                            # [I, S, F, 20, 2]
    g = np.nan_to_num(gt)
    ade = np.linalg.norm(plans - g[:, None], axis=-1).mean(-1)                   # [I, S, F]
    un = np.linalg.norm(traj[-1][None] - g[:, None], axis=-1).mean(-1)          # [I, S, F]
    # nearest[i, s, f]: the plan of class i is nearer to the future of i than to any other future of the frame
    # (one future class j at a time: [I, S, F] each, not an [I, J, S, F, 20, 2] block)
    best, arg = np.full(ade.shape, np.inf), np.full(ade.shape, -1)
    for j in range(gt.shape[0]):
        if not has[j].any():
            continue
        d = np.linalg.norm(plans - g[j][None, None], axis=-1).mean(-1)           # [I, S, F]
        d = np.where(has[j][None, None], d, np.inf)
        closer = d < best
        best, arg = np.where(closer, d, best), np.where(closer, j, arg)
    nearest = arg == np.arange(plans.shape[0])[:, None, None]                    # [I, S, F]
    k = has.sum(0)                                                               # [F]
    w = has[:, None, :]
    with np.errstate(invalid="ignore", divide="ignore"):
        def mean(x):
            return np.where(k > 0, np.where(w, x, 0.0).sum(0) / k, np.nan)
        out = {"ade": mean(ade), "gain": mean(un - ade),
               "match": np.where(k >= 2, np.where(w, nearest, False).sum(0) / k, np.nan),
               "chance": np.where(k >= 2, 1.0 / k, np.nan), "futures": k}
    return out


def ground_truth(vocabulary: str, traj: np.ndarray, gt: np.ndarray, scales, init_speed, sequence_ids, clusters,
                 replicates: int, seed: int) -> dict:
    """:func:`ground_truth_scores` per scale with 95 % bootstrap intervals over the frames' sequences, and the
    trajectory labeller's agreement with the ground truth's own classes (``labeller_on_gt``: the ceiling of
    :func:`adherence` that the labeller alone sets, whatever the model)."""
    from mindvla_jax.metrics.bootstrap import Resampler, interval

    sc = ground_truth_scores(traj, gt)
    k = sc["futures"]
    classes = VOCABULARIES[vocabulary][:gt.shape[0]]
    out = {"frames": int((k > 0).sum()), "frames_with_alternatives": int((k >= 2).sum()), "futures": int(k.sum()),
           "per_class": {c: int(np.isfinite(gt[i]).all((-2, -1)).sum()) for i, c in enumerate(classes)},
           "scales": {}}
    if not k.any():
        return out
    res = Resampler.make(np.asarray(sequence_ids), np.asarray(clusters, dtype=object), replicates, seed)
    has = np.isfinite(gt).all((-2, -1))
    lab = trajectory_labels(vocabulary, np.nan_to_num(gt), init_speed) == np.arange(gt.shape[0])[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        agree = np.where(k > 0, (lab & has).sum(0) / np.maximum(k, 1), 0.0)
    out["labeller_on_gt"] = interval(*res.mean(agree, k > 0))
    multi = k >= 2
    if multi.any():
        out["chance_match"] = float(np.nanmean(sc["chance"]))
    for s in range(traj.shape[1]):
        # zeros only where the mask leaves a frame out: a NaN inside it (a non-finite plan) is an error there
        got = res.means({"ade": (np.where(k > 0, sc["ade"][s], 0.0), k > 0),
                         "gain": (np.where(k > 0, sc["gain"][s], 0.0), k > 0),
                         "match": (np.where(multi, sc["match"][s], 0.0), multi)})
        out["scales"][f"{float(scales[s]):g}"] = {
            "ade_m": interval(*got["ade"]), "gain_m": interval(*got["gain"]),
            "match": interval(*got["match"]) if multi.any() else None}
    return out


def _fit(ax, arrays, margin: float = 6.0, min_span: float = 30.0) -> None:
    """Limit a BEV axis to the plans (plus margin, at least ``min_span`` m across, and 10 m behind the ego for
    the start of the past), so that the road lines, which run far beyond them, do not shrink the plans to a
    dot. x is lateral (inverted), y forward."""
    pts = np.concatenate([np.array([[-10.0, 0.0]])] + [np.asarray(a).reshape(-1, 2) for a in arrays if a is not None])
    lo, hi = pts.min(0) - margin, pts.max(0) + margin
    grow = np.maximum(min_span - (hi - lo), 0.0) / 2
    lo, hi = lo - grow, hi + grow
    ax.set_ylim(lo[0], hi[0])
    ax.set_xlim(hi[1], lo[1])        # inverted: left of the ego on the left


def draw(path: Path, vocabulary: str, traj: np.ndarray, scales, frame: dict, intents: list[str],
         truth: np.ndarray | None = None) -> None:
    """The paper-style figure of one frame: front camera, BEV of every intent at s = 1.5, one panel per
    intent with its plan at every scale. ``traj`` [I + 1, S, 20, 2] (unconditional last)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(intents)
    cols = 6 if n > 8 else 4
    rows = -(-n // cols)
    fig = plt.figure(figsize=(6.5 + 2.3 * cols, max(6.0, 2.3 * rows + 1.0)))
    grid = fig.add_gridspec(max(rows, 2), cols + 3)
    # tab20 (tab10 for few intents) without its greys, then tab20b: 20 distinct colours, none grey (the
    # unconditional plan's) or black (the logged future's)
    base = plt.get_cmap("tab20" if n > 10 else "tab10").colors
    palette = [c for i, c in enumerate(base) if i not in ((14, 15) if n > 10 else (7,))] + \
        list(plt.get_cmap("tab20b").colors[::4])
    colours = lambda i: palette[i % len(palette)]
    s_idx = int(np.argmin(np.abs(np.asarray(scales) - PAPER_SCALE)))
    future = frame["future_xy"] if frame["has_future"] else None

    img_ax = fig.add_subplot(grid[0, :2])
    img_ax.imshow(frame["image"])
    img_ax.set_title("front camera")
    img_ax.axis("off")
    bev = fig.add_subplot(grid[1:, :2])

    road = frame.get("road")

    def bev_axes(ax, title):
        ax.set_aspect("equal")
        ax.set_xlabel("lateral y (m, left +)")
        ax.set_ylabel("forward x (m)")
        ax.invert_xaxis()                      # left of the ego on the left
        ax.grid(True, color="0.9")
        ax.set_title(title, fontsize=8)

    plot_road(bev, road)
    for i, name in enumerate(intents):
        t = traj[i, s_idx]
        style = dict(color="0.4", ls="--") if name == "unconditional" else dict(color=colours(i))
        bev.plot(np.r_[0.0, t[:, 1]], np.r_[0.0, t[:, 0]], lw=1.4, label=name, **style)
    if future is not None:        # black: no intent colour (tab10 / tab20) is black or grey
        bev.plot(np.r_[0.0, future[:, 1]], np.r_[0.0, future[:, 0]], color="black", lw=2.5,
                 label="logged future (GT)")
    past = frame["past_states"][:, :2]
    bev.plot(past[:, 1], past[:, 0], color="0.7", lw=1.0, label="past")
    bev_axes(bev, f"every intent at s = {float(scales[s_idx]):g}")
    _fit(bev, [traj[:, s_idx], future])
    bev.legend(fontsize=6, ncol=1, loc="upper left", bbox_to_anchor=(1.02, 1.0))

    styles = ["-", "--", ":", "-."]
    for i, name in enumerate(intents):
        ax = fig.add_subplot(grid[i // cols, 3 + i % cols])
        plot_road(ax, road, labelled=False)
        for s in range(traj.shape[1]):
            t = traj[i, s]
            ax.plot(np.r_[0.0, t[:, 1]], np.r_[0.0, t[:, 0]], ls=styles[s % 4], color="tab:blue", lw=1.2,
                    label=f"s = {float(scales[s]):g}")
        if future is not None:
            ax.plot(np.r_[0.0, future[:, 1]], np.r_[0.0, future[:, 0]], color="black", lw=1.5, label="logged future")
        own = truth[i] if truth is not None and i < len(truth) and np.isfinite(truth[i]).all() else None
        tag = ""
        if own is not None and future is not None and np.allclose(own, future):
            tag = " (GT: the logged future)"
        elif own is not None:
            ax.plot(np.r_[0.0, own[:, 1]], np.r_[0.0, own[:, 0]], color="tab:red", lw=1.5, ls="--",
                    label="this intent's future (GT)")
            ax.legend(fontsize=5)
            tag = " (GT: red)"
        bev_axes(ax, name + tag)
        _fit(ax, [traj[i], future, own])
        if i == 0:
            ax.legend(fontsize=6)
    fig.suptitle(f"Intent-CFG fan-out ({vocabulary}, {n - 1} intents + unconditional), frame {frame['name']}; "
                 f"axes in metres, ego at the origin facing up", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(workdir, *, split: str = "val", step: int | None = None, frames: str = "probe:intent", max_frames: int = 6,
        scales=evaluation.FANOUT_SCALES, ordering: str = "action_only", euler_steps: int | None = None,
        seed: int = 0, out=None, plot: bool = True, replicates: int = 2000, bootstrap_seed: int = 0,
        log=print) -> dict:
    """The fan-out of ``workdir`` (what ``mindvla fanout`` runs; a notebook calls it directly). Writes the
    files described in the module docstring into ``out`` (default ``W/fanout/<split>/step_<N>/``) and returns
    ``{"doc": fanout.json's content, "out": the directory, "trajectory": {vocabulary: [I, S, F, 20, 2]},
    "intents": {vocabulary: names}, "ground_truth": {vocabulary: [I, F, 20, 2]}, "frames": the targets'
    per-frame fields (images, past, future, road),
    "action_stats": the checkpoint's action statistics}``.
    Raises ValueError / FileNotFoundError with a clear message for a work directory it cannot fan out."""
    from mindvla_jax.data import pipeline
    from mindvla_jax.train import checkpoint as ckpt

    scales = [float(v) for v in scales]
    b = ckpt.load_for_eval(workdir, split, step)
    cfg = b.model_cfg
    if cfg.planner != "vla":
        raise ValueError(f"{workdir} is a {cfg.planner!r} planner: it takes no intent")
    if b.data_dir is None:
        raise ValueError(f"{workdir} trained on random data: there are no frames to plan")
    source = pipeline.make_source(b.data_dir, dataclasses.replace(b.data_cfg, window=1, stride=1))
    meta = evaluation.read_frames(b.data_dir, b.data_cfg, source=source)
    n_alt = [len(_alternatives(source, n)) for n in np.asarray(meta["frame_name"]).astype(str)] \
        if frames == "alternatives" else None
    picks = evaluation.fanout_frames(meta, source.probe_names, frames, max_frames, alternatives=n_alt)
    vocabularies = [v for v in VOCABULARIES if act.vocabulary_size(cfg, v) > 0]
    rows = [r for v in vocabularies for r in vocab_rows(cfg, v)] + [act.uncond_row(cfg)]
    names = np.asarray(meta["frame_name"]).astype(str)[picks].tolist()
    log(f"[fanout] {len(names)} frames x {len(rows)} rows x {len(scales)} scales ({ordering})")
    got = evaluation.fanout(b.params, cfg, source, names, rows, scales, ordering=ordering, steps=euler_steps,
                            seed=seed, data_cfg=b.data_cfg, prompt_encoder=b.prompt_encoder)
    out = Path(out or Path(workdir) / "fanout" / split / f"step_{b.step}")
    out.mkdir(parents=True, exist_ok=True)
    speed = np.linalg.norm(got["past_states"][:, -1, 2:4], axis=-1)
    doc = {"workdir": str(workdir), "step": int(b.step), "split": split, "ordering": ordering,
           "frames": names, "scales": scales, "vocabularies": {}}
    result = {"doc": doc, "out": out, "trajectory": {}, "intents": {}, "ground_truth": {}, "frames": got,
              "action_stats": b.params["action_stats"]}
    alternatives = [_alternatives(source, n) for n in names]
    offset = 0
    for v in vocabularies:
        n = act.vocabulary_size(cfg, v)
        sel = list(range(offset, offset + n)) + [len(rows) - 1]
        offset += n
        traj = got["trajectory"][sel]
        intents = list(VOCABULARIES[v][:n]) + ["unconditional"]
        result["trajectory"][v], result["intents"][v] = traj, intents
        label = (np.asarray([wod_intent_to_class(i) for i in got["intent"]]) if v == "wod"
                 else np.asarray(got.get("intent20", np.full(len(names), -1))))
        gt = ground_truth_futures(v, n, got["future_xy"], got["has_future"], label, alternatives)
        np.savez(out / f"fanout_{v}.npz", trajectory=traj.astype(np.float32), intents=np.asarray(intents),
                 scales=np.asarray(scales, np.float32), frame_name=np.asarray(names), future_xy=got["future_xy"],
                 has_future=got["has_future"], label=label.astype(np.int32), ground_truth=gt.astype(np.float32))
        doc["vocabularies"][v] = adherence(v, traj, scales, speed, got["sequence_id"], got["cluster"], replicates,
                                           bootstrap_seed)
        truth = doc["vocabularies"][v]["ground_truth"] = ground_truth(
            v, traj, gt, scales, speed, got["sequence_id"], got["cluster"], replicates, bootstrap_seed)
        result["ground_truth"][v] = gt
        if plot:
            draw(out / f"fanout_{v}.png", v, traj[:, :, 0], scales, frame_view(got, 0), intents, gt[:, 0])
        for sc, e in doc["vocabularies"][v]["scales"].items():
            ad = e["adherence"]
            log(f"  {v:9s} s={sc:>4}: adherence {ad['value']:.2f} [{ad['lo']:.2f}, {ad['hi']:.2f}] "
                f"(chance {doc['vocabularies'][v]['chance']:.2f}), spread {e['spread_m']:.2f} m")
            g = truth["scales"].get(sc)
            if g:
                line = (f"             vs ground truth ({truth['futures']} futures on {truth['frames']} frames): "
                        f"ADE {_iv(g['ade_m'])} m, gain over unconditional {_iv(g['gain_m'], '+.2f')} m")
                if g["match"]:
                    line += f", nearest-future match {_iv(g['match'])} (chance {truth['chance_match']:.2f})"
                log(line)
        if "labeller_on_gt" in truth:
            log(f"  {v:9s} the labeller gives the ground-truth futures their own class on "
                f"{_iv(truth['labeller_on_gt'])} (the ceiling of adherence)")
    (out / "fanout.json").write_text(json.dumps(doc, indent=1, default=float))
    return result


def _alternatives(source, name: str) -> dict:
    """The alternative futures of frame ``name`` in the source's label sidecar ({} without an entry)."""
    lab = source.labels.get(name)
    return dict(lab.alternatives) if lab is not None else {}


def _iv(e: dict, fmt: str = ".2f") -> str:
    return f"{e['value']:{fmt}} [{e['lo']:{fmt}}, {e['hi']:{fmt}}]"


def frame_view(got: dict, i: int) -> dict:
    """What :func:`draw` needs of target frame ``i`` of :func:`mindvla_jax.evaluation.fanout`'s output."""
    return {"image": got["images"][i, 0], "future_xy": got["future_xy"][i], "has_future": bool(got["has_future"][i]),
            "past_states": got["past_states"][i], "name": str(got["frame_name"][i]), "road": got["road"][i]}


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla fanout", description="Intent-CFG fan-out of a trained work "
                                 "directory: every intent of both vocabularies at several guidance scales, "
                                 "with adherence and spread.")
    ap.add_argument("--workdir", required=True)
    ap.add_argument("--split", default="val")
    ap.add_argument("--step", type=int, default=None)
    ap.add_argument("--frames", default="probe:intent",
                    help="probe:NAME, rated, alternatives (frames with an alternative future: ground truth "
                    "beyond the logged future), or comma-separated frame names")
    ap.add_argument("--max-frames", type=int, default=6)
    ap.add_argument("--scales", default=",".join(f"{s:g}" for s in evaluation.FANOUT_SCALES))
    ap.add_argument("--ordering", default="action_only", choices=FANOUT_ORDERINGS)
    ap.add_argument("--euler-steps", type=int, default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default=None)
    ap.add_argument("--no-plot", action="store_true")
    add_bootstrap_args(ap)
    a = ap.parse_args(argv)
    try:
        scales = [float(v) for v in a.scales.split(",") if v.strip()]
    except ValueError:
        print(f"mindvla fanout: --scales must be comma-separated numbers, got {a.scales!r}", file=sys.stderr)
        return 2
    try:
        res = run(a.workdir, split=a.split, step=a.step, frames=a.frames, max_frames=a.max_frames, scales=scales,
                  ordering=a.ordering, euler_steps=a.euler_steps, seed=a.seed, out=a.out, plot=not a.no_plot,
                  replicates=a.replicates, bootstrap_seed=a.bootstrap_seed, log=lambda m: print(m, flush=True))
    except (ValueError, FileNotFoundError) as e:
        print(f"mindvla fanout: {e}", file=sys.stderr)
        return 2
    print(f"results in {res['out']}/ (fanout_*.npz, fanout.json" + ("" if a.no_plot else ", fanout_*.png") + ")")
    return 0
