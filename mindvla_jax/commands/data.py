"""``mindvla data``: generate the synthetic driving data set (``synth``), look at a frame (``inspect``) and
count what a split holds (``stats``).

    mindvla data synth --out data/synth --split train --sequences 24 --seed 0 --report
    mindvla data synth --out data/synth --split val --sequences 6 --seed 0 --report
    mindvla data inspect data/synth/train --frame synth-train-s0-0000-10 --out frame.png
    mindvla data stats /data/wod_e2e --split val --json val_stats.json --on-corrupt skip

``stats`` reads ROOT/<split>/ or the official flat layout (training_*, val_*, test_* shards in one folder) and
prints frames, sequences, rated frames, frames with a future, cameras, what the skip policy dropped (by
reason and shard), join residuals and yaw uncertainties, pose sources, time gaps, and the action
normalisation statistics computed by the same function training uses (over every frame with a future; a
training run estimates them from ``stats_windows`` windows).
"""

from __future__ import annotations

import argparse
import json
import sys


def _image_size(text: str) -> tuple[int, int]:
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--image-size must look like 48x64 (HxW), got {text!r}") from None
    return h, w


def _parser() -> argparse.ArgumentParser:
    from mindvla_jax.data.synthetic.generate import ALL_CAMERAS, DEFAULT_FRAMES, DEFAULT_RATED_EVERY, DEFAULT_SEQUENCES

    p = argparse.ArgumentParser(prog="mindvla data", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    s = sub.add_parser("synth", help="generate a split of the procedural driving world as WOD-E2E shards")
    s.add_argument("--out", required=True, help="data set root; the split goes to OUT/<split>/, the tokenizer to "
                                                "OUT/tokenizer/")
    s.add_argument("--split", default="train", choices=("train", "val", "test"))
    s.add_argument("--sequences", type=int, default=None,
                   help=f"number of sequences (default {DEFAULT_SEQUENCES})")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--cameras", nargs="+", default=list(ALL_CAMERAS), metavar="CAMERA",
                   help=f"WOD cameras to render (default all 8: {' '.join(ALL_CAMERAS)})")
    s.add_argument("--image-size", type=_image_size, default=(48, 64), metavar="HxW")
    s.add_argument("--frames", type=int, default=None,
                   help=f"frames per sequence at 10 Hz (default per split {DEFAULT_FRAMES}; 200 = 20 s, like WOD-E2E)")
    s.add_argument("--rated-every", type=int, default=None,
                   help=f"every N-th frame carries rated trajectories (default per split {DEFAULT_RATED_EVERY})")
    s.add_argument("--short", action="store_true", help="preset: 60 frames (6 s) per sequence")
    s.add_argument("--sequences-per-shard", type=int, default=4)
    s.add_argument("--supersample", type=int, default=2, help="rays per pixel side (anti-aliasing)")
    s.add_argument("--workers", type=int, default=None, help="processes (default: min(2, cores, sequences))")
    s.add_argument("--report", action="store_true", help="print the reference numbers (always saved to "
                                                          "OUT/<split>/report.json)")
    r = sub.add_parser("roads", help="add the road file (roads.jsonl, for bird's-eye views) to a synthetic split "
                                     "generated before it existed; the shards stay as they are")
    r.add_argument("root", help="the synthetic data set root (ROOT/<split>/)")
    r.add_argument("--split", default="val", choices=("train", "val", "test"))
    i = sub.add_parser("inspect", help="draw one frame (camera views, bird's-eye view, labels) as a PNG")
    i.add_argument("data", help="a shard directory (e.g. OUT/train) or a data set root")
    i.add_argument("--frame", default=None, help="frame name (default: the first rated frame)")
    i.add_argument("--out", default="frame.png")
    i.add_argument("--scale", type=int, default=3, help="upscaling of the camera views")
    st = sub.add_parser("stats", help="count frames, sequences, ratings, cameras, skips, join residuals and the "
                                      "action normalisation statistics of one split")
    st.add_argument("root", help="data set root: ROOT/<split>/ or the official flat layout")
    st.add_argument("--split", default=None, help="train / val / test (aliases training, validation); required "
                                                  "when ROOT holds several splits' shards")
    st.add_argument("--json", default=None, metavar="F", help="write the full statistics as JSON to F")
    st.add_argument("--on-corrupt", default="raise", choices=("raise", "skip"),
                    help="skip (and count) corrupt records, invalid frames and inconsistent sequences")
    st.add_argument("--no-action-stats", action="store_true", help="leave out the action normalisation")
    return p


def _quantiles(x) -> dict:
    import numpy as np

    x = np.asarray(x, np.float64)
    if not len(x):
        return {"n": 0, "max": None, "median": None, "p95": None}
    return {"n": int(len(x)), "max": float(x.max()), "median": float(np.median(x)),
            "p95": float(np.percentile(x, 95))}


def dataset_stats(index, action_stats: bool = True) -> dict:
    """Everything ``mindvla data stats`` reports about a :class:`~mindvla_jax.data.streams.WindowIndex`
    (JSON-ready). The action normalisation goes through ``train.state.action_moments`` and
    ``action_statistics``, the functions training calls, over every frame with a future."""
    import numpy as np

    from mindvla_jax.data.schema import CAMERA_NAMES

    seqs = index.sequences
    frames = int(sum(len(q.names) for q in seqs))
    masks = np.concatenate([q.cameras for q in seqs]) if seqs else np.zeros(0, np.int64)
    stitched = [q for q in seqs if q.pose_source == "stitched"]
    joined = np.concatenate([q.residual[1:] for q in stitched]) if stitched else np.zeros(0)
    sigma = np.concatenate([q.yaw_sigma[1:] for q in stitched]) if stitched else np.zeros(0)
    carried = np.concatenate([q.carried[1:] for q in stitched]) if stitched else np.zeros(0)
    sources: dict[str, int] = {}
    for q in seqs:
        sources[q.pose_source] = sources.get(q.pose_source, 0) + 1
    out = {
        "shards": len(index.paths), "frames": frames, "sequences": len(seqs),
        "rated_frames": int(sum(int(q.rated.sum()) for q in seqs)),
        "frames_with_future": int(sum(int(q.has_future.sum()) for q in seqs)),
        "cameras": {name: int(((masks >> cid) & 1).sum()) for name, cid in CAMERA_NAMES.items()},
        "skipped": _skips(index),
        "join_residual_m": _quantiles(joined),
        "join_yaw_sigma_rad": _quantiles(sigma),
        "standstill_joins": int((carried > 0.5).sum()),
        "pose_source": dict(sorted(sources.items())),
        "gaps": int(sum(len(q.runs) - 1 for q in seqs)),
        "windows": len(index.windows),
    }
    if action_stats:
        out["action_normalisation"] = _action_stats(index)
    return out


def _skips(index) -> dict:
    from mindvla_jax.data.skips import count_skips

    c = count_skips(index.skips)
    c["examples"] = {}
    for s in index.skips:  # the first message of each reason, to see what went wrong
        c["examples"].setdefault(s.reason, s.message)
    return c


def _action_stats(index) -> dict | None:
    import numpy as np

    from mindvla_jax.train import state as S

    arrays = [index.frame_arrays(q) for q in range(len(index.sequences))]
    if not arrays:
        return None
    batch = {k: np.concatenate([a[k] for a in arrays])[None] for k in arrays[0]}
    batch["valid"] = np.ones(batch["has_future"].shape, bool)
    moments = S.action_moments([batch])
    if moments[0] == 0:
        return {"frames": 0, "mean": None, "std": None}
    st = S.action_statistics(moments)
    return {"frames": int(moments[0] // 20), "channels": ["dx", "dy", "vx", "vy", "ax", "ay"],
            "mean": [float(v) for v in st["mean"]], "std": [float(v) for v in st["std"]]}


def format_stats(st: dict) -> str:
    """The human-readable table of :func:`dataset_stats`."""
    def num(v, f="{:.4g}"):
        return "-" if v is None else f.format(v)

    lines = [f"{'frames':<24}{st['frames']}", f"{'sequences':<24}{st['sequences']}",
             f"{'rated frames':<24}{st['rated_frames']}", f"{'frames with future':<24}{st['frames_with_future']}",
             f"{'windows':<24}{st['windows']}", f"{'time gaps':<24}{st['gaps']}",
             f"{'pose source':<24}" + ", ".join(f"{k} {v}" for k, v in st["pose_source"].items()),
             f"{'cameras':<24}" + ", ".join(f"{k} {v}" for k, v in st["cameras"].items() if v)]
    for key, label, unit in (("join_residual_m", "join residual", "m"), ("join_yaw_sigma_rad", "join yaw sigma",
                                                                          "rad")):
        q = st[key]
        lines.append(f"{label:<24}max {num(q['max'])} {unit}, median {num(q['median'])}, p95 {num(q['p95'])} "
                     f"({q['n']} joins)")
    lines.append(f"{'standstill joins':<24}{st['standstill_joins']}")
    sk = st["skipped"]
    lines.append(f"{'skipped':<24}{sk['total']} ({sk['frames']} frames)" + "".join(
        f"\n  {r:<22}{n}" for r, n in sk["by_reason"].items()))
    for shard, by in sk["by_shard"].items():
        lines.append(f"  {shard}: " + ", ".join(f"{r} {n}" for r, n in by.items()))
    a = st.get("action_normalisation")
    if a and a.get("mean"):
        lines.append(f"{'action normalisation':<24}over {a['frames']} frames")
        lines.append("  " + " ".join(f"{c:>9}" for c in ["", *a["channels"]]))
        lines.append("  " + f"{'mean':>9}" + " ".join(f"{v:>9.4f}" for v in a["mean"]))
        lines.append("  " + f"{'std':>9}" + " ".join(f"{v:>9.4f}" for v in a["std"]))
    return "\n".join(lines)


def cli(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd == "roads":
        from mindvla_jax.data.synthetic.generate import write_roads_only

        try:
            path = write_roads_only(args.root, args.split)
        except (FileNotFoundError, KeyError, ValueError) as e:
            print(f"mindvla data roads: {e}", file=sys.stderr)
            return 2
        print(f"wrote {path}")
        return 0
    if args.cmd == "synth":
        from mindvla_jax.data.synthetic.generate import format_intents, generate
        from mindvla_jax.data.synthetic.report import format_report

        frames = 60 if args.short else args.frames
        try:
            stats = generate(args.out, args.sequences, args.seed, args.split, args.cameras, args.image_size,
                             frames, args.sequences_per_shard, args.workers, args.supersample, report=True,
                             progress=lambda i, n: print(f"\rsequence {i}/{n}", end="", file=sys.stderr, flush=True),
                             rated_every=args.rated_every)
        except ValueError as e:
            print(f"\nmindvla data synth: {e}", file=sys.stderr)
            return 2
        print(file=sys.stderr)
        summary = {k: stats[k] for k in ("split", "sequences", "frames", "seconds", "cpu_seconds_per_sequence",
                                         "rated_frames", "probe_frames", "clusters", "collisions", "red_light_runs")}
        print(json.dumps(summary))
        if args.report:
            print(format_report(stats["report"]))
            print(format_intents(stats))
        return 0
    if args.cmd == "stats":
        from mindvla_jax.data.streams import WindowIndex
        from mindvla_jax.data.wod import split_shards

        try:
            index = WindowIndex(split_shards(args.root, args.split), on_corrupt=args.on_corrupt)
        except (OSError, ValueError) as e:  # missing split, mixed splits, corrupt data under "raise"
            print(f"mindvla data stats: {e}", file=sys.stderr)
            return 2
        st = dataset_stats(index, action_stats=not args.no_action_stats)
        st["root"], st["split"], st["on_corrupt"] = str(args.root), args.split, args.on_corrupt
        print(format_stats(st))
        if args.json:
            with open(args.json, "w") as f:
                json.dump(st, f, indent=1)
        return 0
    from mindvla_jax.data.frame_view import inspect_frame

    try:
        path = inspect_frame(args.data, args.frame, args.out, args.scale)
    except (FileNotFoundError, KeyError) as e:
        print(f"mindvla data inspect: {e}", file=sys.stderr)
        return 2
    print(path)
    return 0
