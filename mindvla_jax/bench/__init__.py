"""``mindvla bench <name>``: benchmark scripts that print side-by-side ratios (never asserted in tests)."""

from __future__ import annotations

import importlib
import sys

BENCHMARKS = {
    "sample": ("mindvla_jax.bench.sample", "naive vs cached vs cached+batched-CFG sampling latency, per ordering"),
    "stream": ("mindvla_jax.bench.stream", "per-frame time and peak memory of streaming over 4/16/64 frames"),
    "train": ("mindvla_jax.bench.train", "train-step MFU vs the matmul peak; backbone fwd+bwd vs HF transformers"),
    "data": ("mindvla_jax.bench.data", "decoded frames/s with 0 and N decode workers vs the train step's consumption"),
    "drive": ("mindvla_jax.bench.drive", "closed loop: simulation, rendering, model and control time per step"),
    "gpu": ("mindvla_jax.bench.gpu", "the lent-GPU check: 2B latency, ms/token decoding, MFU, fused attention"),
}


def cli(argv: list[str]) -> int:
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: mindvla bench <name> [options]\n\nbenchmarks:")
        for name, (_, help_) in BENCHMARKS.items():
            print(f"  {name:<8} {help_}")
        return 0
    if argv[0] not in BENCHMARKS:
        print(f"mindvla bench: unknown benchmark {argv[0]!r}; choose from {sorted(BENCHMARKS)}", file=sys.stderr)
        return 2
    return importlib.import_module(BENCHMARKS[argv[0]][0]).cli(argv[1:])
