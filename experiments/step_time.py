"""Time a training preset's jitted train step on pre-built random batches (no data loading), for side-by-side
comparisons of two checkouts under the same load.

    python experiments/step_time.py                       # this checkout
    python experiments/step_time.py --repo /path/to/other/checkout --preset synth-tiny --steps 20

Prints the first call (compile + one step) and the median-free mean seconds per step over ``--steps`` calls.
Run the two checkouts back to back (or concurrently, so they share the same load) and compare the ratio.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repo", default=str(Path(__file__).resolve().parents[1]))
    ap.add_argument("--preset", default="synth-tiny")
    ap.add_argument("--steps", type=int, default=20)
    a = ap.parse_args(argv)
    sys.path.insert(0, a.repo)
    import jax
    import numpy as np

    from mindvla_jax.train import step as ST
    from mindvla_jax.train import trainer as T
    from mindvla_jax.train.config import get_train_config

    tcfg = get_train_config(a.preset).replace(data="random", stats_windows=8)
    mesh = T.resolve_mesh("fsdp=1", jax.devices()[:1])
    cfg, _, _, step_fn, init_fn = T._setup(tcfg, mesh)
    state = init_fn(jax.random.PRNGKey(0))
    src = T.make_source(tcfg, cfg)
    bsh = ST.batch_sharding(mesh)
    batches = [T.to_global(next(src), bsh) for _ in range(4)]
    key = np.asarray(jax.random.PRNGKey(0))
    t = time.perf_counter()
    state, m = step_fn(state, batches[0], ST.step_rng(key, 0))
    float(m["loss"])
    first = time.perf_counter() - t
    t = time.perf_counter()
    for i in range(a.steps):
        state, m = step_fn(state, batches[i % 4], ST.step_rng(key, i + 1))
        float(m["loss"])
    per = (time.perf_counter() - t) / a.steps
    print(f"{a.repo}: preset {a.preset}: first call (compile + step) {first:.1f} s, {per:.3f} s/step "
          f"over {a.steps} steps")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
