"""``mindvla data``: generate the synthetic driving data set (``synth``) and look at a frame (``inspect``).

    mindvla data synth --out data/synth --split train --sequences 24 --seed 0 --report
    mindvla data synth --out data/synth --split val --sequences 6 --seed 0 --report
    mindvla data inspect data/synth/train --frame synth-train-s0-0000-10 --out frame.png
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
    from mindvla_jax.data.synthetic.generate import ALL_CAMERAS, DEFAULT_FRAMES, DEFAULT_SEQUENCES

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
    s.add_argument("--frames", type=int, default=DEFAULT_FRAMES,
                   help=f"frames per sequence at 10 Hz (default {DEFAULT_FRAMES} = 20 s, like WOD-E2E)")
    s.add_argument("--short", action="store_true", help="preset: 60 frames (6 s) per sequence")
    s.add_argument("--sequences-per-shard", type=int, default=4)
    s.add_argument("--supersample", type=int, default=2, help="rays per pixel side (anti-aliasing)")
    s.add_argument("--workers", type=int, default=None, help="processes (default: min(2, cores, sequences))")
    s.add_argument("--report", action="store_true", help="print the reference numbers (always saved to "
                                                          "OUT/<split>/report.json)")
    i = sub.add_parser("inspect", help="draw one frame (camera views, bird's-eye view, labels) as a PNG")
    i.add_argument("data", help="a shard directory (e.g. OUT/train) or a data set root")
    i.add_argument("--frame", default=None, help="frame name (default: the first rated frame)")
    i.add_argument("--out", default="frame.png")
    i.add_argument("--scale", type=int, default=3, help="upscaling of the camera views")
    return p


def cli(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd == "synth":
        from mindvla_jax.data.synthetic.generate import generate
        from mindvla_jax.data.synthetic.report import format_report

        frames = 60 if args.short else args.frames
        try:
            stats = generate(args.out, args.sequences, args.seed, args.split, args.cameras, args.image_size,
                             frames, args.sequences_per_shard, args.workers, args.supersample, report=True,
                             progress=lambda i, n: print(f"\rsequence {i}/{n}", end="", file=sys.stderr, flush=True))
        except ValueError as e:
            print(f"\nmindvla data synth: {e}", file=sys.stderr)
            return 2
        print(file=sys.stderr)
        summary = {k: stats[k] for k in ("split", "sequences", "frames", "seconds", "rated_frames", "probe_frames",
                                         "clusters", "collisions", "red_light_runs")}
        print(json.dumps(summary))
        if args.report:
            print(format_report(stats["report"]))
        return 0
    from mindvla_jax.data.frame_view import inspect_frame

    try:
        path = inspect_frame(args.data, args.frame, args.out, args.scale)
    except (FileNotFoundError, KeyError) as e:
        print(f"mindvla data inspect: {e}", file=sys.stderr)
        return 2
    print(path)
    return 0
