"""Can the synthetic val split tell planners apart? Two independently seeded val splits, read as a user reads them.

Generates (or reuses, when a finished split with the same sizes is already there) the val split of the
synthetic world for two seeds under ``--root`` (``ROOT/seed<S>/val``; a split is finished once its
``stats.json`` is written, so an interrupted run redoes only the unfinished seed). Then it reads the shards
with the project's reader (``mindvla_jax.data.wod.read_shard`` and the label sidecar,
``mindvla_jax.data.labels``), not the generator's per-frame arrays, and prints per seed:

* constant velocity's RFS (``mindvla_jax.metrics.baselines.constant_velocity`` on ``past_states``) with its
  95 % bootstrap half-width over sequences, cluster-stratified (``mindvla_jax.metrics.bootstrap``);
* the paired comparison on the same frames of constant velocity against the same planner 10 % faster (its
  waypoints scaled by 1.1): the difference, its half-width and the minimum detectable effect
  (``bootstrap.mde``: 95 % two-sided, 80 % power);

and the difference between the two seeds' constant-velocity RFS. The targets of issue 14: seeds agree within
0.15, half-width <= 0.15, paired half-width <= 0.05. Writes ``experiments/results/benchmark_power.json``.

    python experiments/benchmark_power.py [--root data_cache/benchmark_power] [--seeds 0 1] [--sequences N]
        [--frames F] [--rated-every R] [--cameras FRONT ...] [--image-size 48x64] [--supersample 2] [--workers 2]

Defaults are the generator's val defaults (``mindvla_jax.data.synthetic.generate``); the scores do not depend
on the cameras, so ``--cameras FRONT --image-size 16x16 --supersample 1`` gives the same numbers faster.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mindvla_jax.data.labels import find_labels, read_labels  # noqa: E402
from mindvla_jax.data.synthetic.generate import (ALL_CAMERAS, DEFAULT_FRAMES, DEFAULT_RATED_EVERY,  # noqa: E402
                                                  DEFAULT_SEQUENCES, GENERATOR_VERSION, generate)
from mindvla_jax.data.synthetic.report import benchmark_power, format_power, rater_histogram  # noqa: E402
from mindvla_jax.data.wod import read_shard, split_shards  # noqa: E402
from mindvla_jax.metrics.rfs import NUM_RATERS, NUM_WAYPOINTS  # noqa: E402

TARGETS = {"seed_difference": 0.15, "half_width": 0.15, "paired_half_width": 0.05}


def read_split(root: Path, split: str = "val") -> dict:
    """Per-frame arrays of a split read through the project's reader: sequence ids, clusters (label sidecar),
    past states and the rated trajectories padded to ``NUM_RATERS`` with score -1 (as the pipeline does)."""
    shards = split_shards(root, split)
    if not shards:
        raise FileNotFoundError(f"benchmark_power: no {split} shards under {root}")
    labels_path = find_labels(shards[0].parent)
    if labels_path is None:
        raise FileNotFoundError(f"benchmark_power: no label sidecar (labels.jsonl) next to {shards[0]}")
    labels = read_labels(labels_path)
    seq, cluster, past, future, rater_xy, scores = [], [], [], [], [], []
    for path in shards:
        for fr in read_shard(path):
            lab = labels.get(fr.name)
            if lab is None or not lab.cluster:
                raise ValueError(f"benchmark_power: frame {fr.name!r} of {path} has no cluster in {labels_path}")
            xy = np.zeros((NUM_RATERS, NUM_WAYPOINTS, 2))
            sc = np.full(NUM_RATERS, -1.0)
            rated = [(t, s) for t, s in fr.preference_trajectories if s >= 0][:NUM_RATERS]
            for r, (t, s) in enumerate(rated):
                xy[r], sc[r] = t, s
            seq.append(fr.sequence_id)
            cluster.append(lab.cluster)
            past.append(fr.past_states)
            future.append(np.full((NUM_WAYPOINTS, 2), np.nan) if fr.future_states is None else fr.future_states)
            rater_xy.append(xy)
            scores.append(sc)
    return {"sequence": np.asarray(seq), "cluster": np.asarray(cluster, dtype=object), "past": np.stack(past),
            "future": np.stack(future), "rater_xy": np.stack(rater_xy), "rater_scores": np.stack(scores)}


def logged_future_rfs(frames: dict) -> float:
    """The logged future scored as a prediction on the rated frames (cluster mean): the human-driver row."""
    from mindvla_jax.metrics.rfs import dataset_rfs, rater_feedback_score

    rated = (frames["rater_scores"][:, 0] >= 0) & np.isfinite(frames["future"]).all((1, 2))
    speed = np.hypot(frames["past"][rated, -1, 2], frames["past"][rated, -1, 3])
    r = rater_feedback_score(frames["future"][rated][:, None], np.ones((int(rated.sum()), 1)),
                             frames["rater_xy"][rated], frames["rater_scores"][rated], speed)
    return dataset_rfs(r["rfs"], clusters=frames["cluster"][rated])["rfs"]


def ensure_split(root: Path, seed: int, args) -> dict:
    """The val split of ``seed`` under ``root``: reused when finished by this generator version with the
    requested sizes, else generated.

    The rendering options (cameras, image size, supersampling) do not enter the reuse test: the rated
    trajectories and their scores are a function of the world alone, so a split rendered with one small
    camera answers the power question as well as the 8-camera one (its stats say how it was rendered and
    how long it took)."""
    stats_path = root / "val" / "stats.json"
    want = {"generator_version": GENERATOR_VERSION, "sequences": args.sequences or DEFAULT_SEQUENCES["val"],
            "frames_per_sequence": args.frames or DEFAULT_FRAMES["val"],
            "rated_every": args.rated_every or DEFAULT_RATED_EVERY["val"]}
    if stats_path.is_file():
        stats = json.loads(stats_path.read_text())
        if all(stats.get(k) == v for k, v in want.items()) and stats.get("seed") == seed:
            print(f"seed {seed}: reusing {root / 'val'} ({stats['sequences']} sequences, rendered "
                  f"{len(stats['cameras'])} camera(s) at {'x'.join(map(str, stats['image_size']))})", flush=True)
            return stats
    print(f"seed {seed}: generating into {root / 'val'} ...", flush=True)
    return generate(root, args.sequences, seed, "val", args.cameras, tuple(args.image_size), args.frames,
                    workers=args.workers, supersample=args.supersample, report=False, rated_every=args.rated_every,
                    progress=lambda i, n: print(f"\r  sequence {i}/{n}", end="", file=sys.stderr, flush=True))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--root", default="data_cache/benchmark_power")
    p.add_argument("--seeds", type=int, nargs=2, default=(0, 1))
    p.add_argument("--sequences", type=int, default=None, help="default: the generator's val default")
    p.add_argument("--frames", type=int, default=None, help="frames per sequence (default: the val default)")
    p.add_argument("--rated-every", type=int, default=None, help="default: the val default")
    p.add_argument("--cameras", nargs="+", default=list(ALL_CAMERAS))
    p.add_argument("--image-size", type=lambda t: tuple(int(v) for v in t.lower().split("x")), default=(48, 64))
    p.add_argument("--supersample", type=int, default=2)
    p.add_argument("--workers", type=int, default=None)
    p.add_argument("--replicates", type=int, default=2000)
    p.add_argument("--out", default=str(ROOT / "experiments" / "results" / "benchmark_power.json"))
    args = p.parse_args(argv)
    if args.seeds[0] == args.seeds[1]:
        p.error("--seeds must be two different seeds (independent splits)")
    result = {"seeds": {}, "targets": TARGETS}
    for seed in args.seeds:
        root = Path(args.root) / f"seed{seed}"
        t0 = time.perf_counter()
        stats = ensure_split(root, seed, args)
        print(file=sys.stderr)
        frames = read_split(root, "val")
        pw = benchmark_power(frames["sequence"], frames["cluster"], frames["past"], frames["rater_xy"],
                             frames["rater_scores"], replicates=args.replicates, seed=seed)
        pw["generation"] = {k: stats.get(k) for k in ("sequences", "frames", "frames_per_sequence", "rated_every",
                                                       "seconds", "cpu_seconds", "cpu_seconds_per_sequence",
                                                       "workers", "cameras", "image_size", "supersample")}
        pw["wall_seconds"] = round(time.perf_counter() - t0, 1)
        pw["logged_future_rfs"] = logged_future_rfs(frames)
        pw["rater_histogram"] = rater_histogram(frames["rater_scores"])
        result["seeds"][str(seed)] = pw
        print(f"seed {seed}: " + format_power(pw), flush=True)
        print(f"  logged future RFS {pw['logged_future_rfs']:.3f}; rated scores per unit bin 0-1 ... 9-10: "
              f"{pw['rater_histogram']['all']}", flush=True)
    a, b = (result["seeds"][str(s)] for s in args.seeds)
    diff = a["cv"]["value"] - b["cv"]["value"]
    result["seed_difference"] = diff
    worst_hw = max(a["cv"]["half_width"], b["cv"]["half_width"])
    worst_paired = max(a["paired"]["half_width"], b["paired"]["half_width"])
    result["meets_targets"] = {"seed_difference": abs(diff) <= TARGETS["seed_difference"],
                               "half_width": worst_hw <= TARGETS["half_width"],
                               "paired_half_width": worst_paired <= TARGETS["paired_half_width"]}
    print(f"CV RFS seed {args.seeds[0]} - seed {args.seeds[1]}: {diff:+.3f} (target |d| <= "
          f"{TARGETS['seed_difference']}); worst half-width {worst_hw:.3f} (<= {TARGETS['half_width']}); worst "
          f"paired half-width {worst_paired:.3f} (<= {TARGETS['paired_half_width']}); MDE "
          f"{a['paired']['mde']:.3f} / {b['paired']['mde']:.3f}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=1, default=float))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
