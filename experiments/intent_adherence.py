"""Paired Intent-CFG adherence of two work directories on the same frames (the prototype-grounded intent rows
against the plain table, or any two checkpoints of one data set).

    python experiments/intent_adherence.py RUN_A RUN_B [--frames probe:intent] [--max-frames 48]
                                           [--scales 0,1,1.5,3] [--ordering action_only] [--out FILE.json]

Fans out the same frames of each run (`mindvla_jax.commands.fanout.run`: every WOD and MindLabel intent plus
the unconditional row, each frame streamed with its memory, one noise per frame) and prints, per vocabulary
and guidance scale, each run's adherence and spread and the paired difference B - A of the adherence with
its 95 % bootstrap interval over sequences (stratified by cluster) and the minimum detectable effect. A
frame's adherence is the share of the vocabulary's intents whose plan the trajectory labeller gives the
requested class, so the two runs are compared frame by frame.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mindvla_jax.commands import fanout  # noqa: E402
from mindvla_jax.metrics.bootstrap import Resampler, interval, paired  # noqa: E402
from mindvla_jax.intents import VOCABULARIES  # noqa: E402


def per_frame_hits(res: dict, vocabulary: str) -> np.ndarray:
    """[S, F]: per scale and frame, the share of the vocabulary's intents whose plan has the requested class."""
    speed = np.linalg.norm(res["frames"]["past_states"][:, -1, 2:4], axis=-1)
    return fanout.intent_hits(vocabulary, res["trajectory"][vocabulary], speed).mean(0).astype(np.float64)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run_a")
    ap.add_argument("run_b")
    ap.add_argument("--frames", default="probe:intent")
    ap.add_argument("--max-frames", type=int, default=48)
    ap.add_argument("--scales", default="0,1,1.5,3")
    ap.add_argument("--ordering", default="action_only")
    ap.add_argument("--replicates", type=int, default=2000)
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    scales = [float(s) for s in a.scales.split(",")]
    runs = {}
    for name in (a.run_a, a.run_b):
        runs[name] = fanout.run(name, frames=a.frames, max_frames=a.max_frames, scales=scales, ordering=a.ordering,
                                out=Path(name) / "fanout" / "adherence", plot=False, replicates=a.replicates)
    ra, rb = runs[a.run_a], runs[a.run_b]
    if list(ra["doc"]["frames"]) != list(rb["doc"]["frames"]):
        raise SystemExit("the two runs fanned out different frames: they must share the data set")
    res = Resampler.make(ra["frames"]["sequence_id"], ra["frames"]["cluster"], a.replicates, 0)
    doc = {"runs": [a.run_a, a.run_b], "frames": ra["doc"]["frames"], "ordering": a.ordering,
           "sequences": res.num_sequences, "vocabularies": {}}
    for voc in VOCABULARIES:
        if voc not in ra["trajectory"] or voc not in rb["trajectory"]:
            continue
        ha, hb = per_frame_hits(ra, voc), per_frame_hits(rb, voc)
        rows = {}
        print(f"{voc} ({len(ra['intents'][voc]) - 1} intents, chance {1 / (len(ra['intents'][voc]) - 1):.3f}), "
              f"{ha.shape[1]} frames of {res.num_sequences} sequences")
        for s, scale in enumerate(scales):
            ma, mb = res.mean(ha[s]), res.mean(hb[s])
            d = paired(res, mb, ma)
            row = {"a": interval(*ma), "b": interval(*mb), "b_minus_a": d,
                   "spread_a": ra["doc"]["vocabularies"][voc]["scales"][f"{scale:g}"]["spread_m"],
                   "spread_b": rb["doc"]["vocabularies"][voc]["scales"][f"{scale:g}"]["spread_m"]}
            rows[f"{scale:g}"] = row
            print(f"  s = {scale:>4g}: A {row['a']['value']:.3f} [{row['a']['lo']:.3f}, {row['a']['hi']:.3f}]  "
                  f"B {row['b']['value']:.3f} [{row['b']['lo']:.3f}, {row['b']['hi']:.3f}]  "
                  f"B - A {d['value']:+.3f} [{d['lo']:+.3f}, {d['hi']:+.3f}] (MDE {d['mde']:.3f})  "
                  f"spread {row['spread_a']:.2f} / {row['spread_b']:.2f} m")
        doc["vocabularies"][voc] = rows
    if a.out:
        Path(a.out).write_text(json.dumps(doc, indent=1))
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
