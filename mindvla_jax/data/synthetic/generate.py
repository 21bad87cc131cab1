"""Write a split of the synthetic world as WOD-E2E shards, with its label sidecar, tokenizer and reference report.

Layout under ``out_dir``::

    tokenizer/                       Hugging Face tokenizer (shared by all splits)
    <split>/<split>-00000-of-00006.tfrecord ...   E2EDFrame records, whole sequences per shard
    <split>/labels.jsonl             label sidecar (mindvla_jax.data.labels format)
    <split>/roads.jsonl              the road of every sequence, for bird's-eye views (mindvla_jax.data.roads)
    <split>/report.json              reference numbers (constant velocity, logged future)
    <split>/stats.json               generation statistics and the driving self-checks (written last)

Everything is a function of ``(seed, split, sequence index)`` and the rendering options: sequences are
generated independently (in a process pool when ``workers > 1``, results consumed in order), so the shards are
byte-identical for the same arguments whatever the worker count.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import time
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from mindvla_jax.intents import MINDLABEL_INTENTS
from mindvla_jax.data.synthetic.frames import PROBES, SPLITS, SequenceResult, generate_sequence
from mindvla_jax.data.synthetic.render import CAMERA_YAW_DEG, CameraRig

ALL_CAMERAS = tuple(CAMERA_YAW_DEG)
# Split sizes (docs/synthetic.md, "Split sizes and power"). Train keeps 20 s sequences (the main job streams
# whole sequences). Val and test are many shorter sequences: the unit of the bootstrap is the sequence and
# nearly all of the variance is between sequences (rating every 4th instead of every 8th frame left the
# half-widths unchanged), so an interval shrinks with the number of sequences, not with rated frames.
# 480 (80 per cluster) is the count at which both of two independently seeded val splits meet the power
# targets, the paired half-width of constant velocity against itself 10 % faster included (0.047-0.048 <=
# 0.05; 288 gave 0.061-0.065). Shorter sequences are no way around it: 50-frame ones, rated every 5th, had a
# 1.4x wider paired interval per sequence and lost nine tenths of the memory-probe frames.
# Bumped whenever the world, the raters or the probes change what a seed generates, so that a cache written
# by an older generator is regenerated rather than silently trained on (mindvla_jax.train.data).
GENERATOR_VERSION = 4
DEFAULT_SEQUENCES = {"train": 24, "val": 480, "test": 480}
DEFAULT_FRAMES = {"train": 200, "val": 100, "test": 100}
DEFAULT_RATED_EVERY = {"train": 10, "val": 10, "test": 10}

_RIG: CameraRig | None = None
_ARGS: dict = {}


def _init_worker(cameras, image_size, supersample, seed, split, frames, rated_every) -> None:
    global _RIG, _ARGS
    _RIG = CameraRig(list(cameras), tuple(image_size), supersample)
    _ARGS = dict(seed=seed, split=split, frames=frames, rated_every=rated_every)


def _run(index: int) -> SequenceResult:
    t0 = time.process_time()
    res = generate_sequence(_ARGS["seed"], _ARGS["split"], index, _RIG, _ARGS["frames"],
                            rated_every=_ARGS["rated_every"])
    res.stats["cpu_seconds"] = round(time.process_time() - t0, 3)
    return res


def generate(out_dir: str | os.PathLike, sequences: int | None = None, seed: int = 0, split: str = "train",
             cameras: Sequence[str] = ALL_CAMERAS, image_size: tuple[int, int] = (48, 64),
             frames_per_sequence: int | None = None, sequences_per_shard: int = 4, workers: int | None = None,
             supersample: int = 2, report: bool = True,
             progress: Callable[[int, int], None] | None = None, rated_every: int | None = None) -> dict:
    """Generate ``sequences`` sequences of ``frames_per_sequence`` frames, rated every ``rated_every``-th, of
    ``split`` into ``out_dir``; None takes the split's default (:data:`DEFAULT_SEQUENCES`,
    :data:`DEFAULT_FRAMES`, :data:`DEFAULT_RATED_EVERY`).

    Returns the statistics (also written to ``<split>/stats.json``), with the reference report under
    ``"report"`` when ``report`` is set (also written to ``<split>/report.json``)."""
    from mindvla_jax.data.labels import FrameLabels, check_alternatives, write_labels
    from mindvla_jax.data.roads import ROADS_FILE, write_roads
    from mindvla_jax.data.synthetic.tokenizer import save_tokenizer
    from mindvla_jax.data.wod import write_shard

    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
    n = DEFAULT_SEQUENCES[split] if sequences is None else int(sequences)
    frames_per_sequence = DEFAULT_FRAMES[split] if frames_per_sequence is None else int(frames_per_sequence)
    rated_every = DEFAULT_RATED_EVERY[split] if rated_every is None else int(rated_every)
    if rated_every < 1:
        raise ValueError(f"rated_every must be >= 1, got {rated_every}")
    if n < 1:
        raise ValueError(f"sequences must be >= 1, got {n}")
    if sequences_per_shard < 1:
        raise ValueError(f"sequences_per_shard must be >= 1, got {sequences_per_shard}")
    if frames_per_sequence < 1:
        raise ValueError(f"frames_per_sequence must be >= 1, got {frames_per_sequence}")
    if supersample < 1:
        raise ValueError(f"supersample must be >= 1, got {supersample}")
    cameras = list(cameras)
    CameraRig(cameras, tuple(image_size), supersample)            # validate the options before forking
    root = Path(out_dir)
    out = root / split
    out.mkdir(parents=True, exist_ok=True)
    for old in [*out.glob(f"{split}-*-of-*.tfrecord*"), out / "stats.json"]:
        old.unlink(missing_ok=True)
    if not (root / "tokenizer" / "tokenizer.json").is_file():
        save_tokenizer(root / "tokenizer")
    workers = min(n, os.cpu_count() or 1, 2) if workers is None else max(1, int(workers))
    n_shards = (n + sequences_per_shard - 1) // sequences_per_shard
    t0 = time.perf_counter()
    init = (cameras, tuple(image_size), supersample, seed, split, frames_per_sequence, rated_every)
    labels, per_seq, metrics, shards, roads = {}, [], [], [], {}
    pending: list = []

    def flush(shard: int) -> None:
        path = out / f"{split}-{shard:05d}-of-{n_shards:05d}.tfrecord"
        write_shard(path, [fr for r in pending for fr in r.frames])
        shards.append(path.name)
        pending.clear()

    def consume(results) -> None:
        for i, r in enumerate(results):
            for lab in r.labels:
                labels[lab["frame"]] = FrameLabels(lab["cluster"], lab["probes"], lab.get("intent20"),
                                                   tuple((p["q"], p["a"]) for p in lab["qa"]),
                                                   check_alternatives(lab.get("alternatives", {}), lab["frame"]))
            per_seq.append(r.stats)
            roads[r.frames[0].sequence_id] = r.road
            metrics.append(r.metrics)
            pending.append(r)
            if len(pending) == sequences_per_shard or i == n - 1:
                flush(len(shards))
            if progress is not None:
                progress(i + 1, n)

    if workers == 1:
        _init_worker(*init)
        consume(_run(i) for i in range(n))
    else:
        with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=init) as pool:
            consume(pool.imap(_run, range(n)))
    write_labels(out / "labels.jsonl", labels)
    write_roads(out / ROADS_FILE, roads)
    seconds = time.perf_counter() - t0
    merged = {k: np.concatenate([m[k] for m in metrics]) for k in metrics[0]}
    stats = {"split": split, "generator_version": GENERATOR_VERSION, "seed": seed, "sequences": n, "frames": int(len(merged["has_future"])),
             "frames_per_sequence": frames_per_sequence, "rated_every": rated_every, "cameras": cameras, "image_size": list(image_size),
             "supersample": supersample, "workers": workers, "seconds": round(seconds, 2),
             "cpu_seconds": round(sum(s["cpu_seconds"] for s in per_seq), 2),
             "cpu_seconds_per_sequence": round(sum(s["cpu_seconds"] for s in per_seq) / n, 3), "shards": shards,
             "clusters": {c: sum(s["cluster"] == c for s in per_seq) for c in sorted({s["cluster"] for s in per_seq})},
             "probe_frames": {p: sum(s["probes"][p] for s in per_seq) for p in PROBES},
             "rated_frames": sum(s["rated"] for s in per_seq),
             # the MindLabel class histogram of the frames with a future, and how many frames carry an
             # alternative future under each class (docs/synthetic.md, "MindLabel intents")
             "intent20": _by_class(per_seq, "intent20"), "alternatives": _by_class(per_seq, "alternatives"),
             "collisions": sum(s["collisions"] for s in per_seq),
             "red_light_runs": sum(s["red_light_runs"] for s in per_seq),
             "max_over_limit": max(s["max_over_limit"] for s in per_seq),
             "per_sequence": per_seq}
    if report:
        from mindvla_jax.data.synthetic.report import reference_report
        merged["sequence"] = np.concatenate([np.full(len(m["has_future"]), i) for i, m in enumerate(metrics)])
        rep = reference_report(merged)
        (out / "report.json").write_text(json.dumps(rep, indent=1))
    # stats.json is written last: its presence marks a complete split (the trainer relies on it)
    (out / "stats.json").write_text(json.dumps(stats, indent=1))
    if report:
        stats["report"] = rep
    return stats


def write_roads_only(out_dir: str | os.PathLike, split: str) -> Path:
    """Add ``roads.jsonl`` to a generated split that lacks it (written before the file existed): the roads
    of the split's sequences from its ``stats.json`` (seed, count, length), simulated but not rendered, so
    the shards are left as they are. Returns the file written."""
    from mindvla_jax.data.roads import ROADS_FILE, write_roads
    from mindvla_jax.data.synthetic.frames import sequence_id, sequence_road

    out = Path(out_dir) / split
    stats_path = out / "stats.json"
    if not stats_path.is_file():
        raise FileNotFoundError(f"{stats_path}: no generated {split} split here (its stats.json is written last)")
    st = json.loads(stats_path.read_text())
    seed, n, frames = int(st["seed"]), int(st["sequences"]), int(st["frames_per_sequence"])
    roads = {sequence_id(seed, split, i): sequence_road(seed, split, i, frames) for i in range(n)}
    write_roads(out / ROADS_FILE, roads)
    return out / ROADS_FILE


def _by_class(per_seq: list[dict], key: str) -> dict[str, int]:
    counts = np.sum([s[key] for s in per_seq], axis=0)
    return {c: int(n) for c, n in zip(MINDLABEL_INTENTS, counts)}


def format_intents(stats: dict) -> str:
    """The MindLabel histogram of a split as text: class, frames, share, frames with that alternative."""
    total = max(sum(stats["intent20"].values()), 1)
    lines = [f"MindLabel intents ({total} frames with a future): class, frames, share, frames with an alternative"]
    for c in MINDLABEL_INTENTS:
        n = stats["intent20"][c]
        lines.append(f"  {c:<18} {n:>6} {100.0 * n / total:5.1f} % {stats['alternatives'][c]:>6}")
    return "\n".join(lines)


def generate_dataset(out_dir: str | os.PathLike, seed: int = 0, splits: Sequence[str] = ("train", "val"),
                     sequences: int | dict | None = None, **kw) -> dict:
    """Generate several splits into one data set root (the trainer's first-use call).

    ``sequences``: None (defaults per split), an int (the train split's count; the others keep their
    defaults) or {split: count}. Other keywords go to :func:`generate`. Returns {split: stats}."""
    counts = sequences if isinstance(sequences, dict) else {"train": sequences} if sequences else {}
    return {split: generate(out_dir, counts.get(split), seed, split, **kw) for split in splits}
