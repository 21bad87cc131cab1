"""``mindvla bench sample``: cached + batched-CFG sampling versus the naive sampler, side by side.

For each config (``tiny`` and a mid-size config with the paper's token counts: 128 memory tokens, 8 views of 56
vision tokens, a 624-token prefix and 20 action tokens) and each ordering (``action_only``, ``vqa_first`` with a
given templated answer), it times 2 Euler steps with CFG on:

* naive: the full frame-step (vision tower included) recomputed at every Euler step, CFG as two passes;
* cached: the prefix once into a KV cache, then each Euler step runs only the action tokens, conditional and
  unconditional stacked in one batch.

The expected work ratio is (steps * 2 * (prefix + N)) / (prefix + steps * 2 * N) in token-passes; the measured
latency ratio is printed next to it. Results are written to ``WORKDIR/bench_sample.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import config as C
from mindvla_jax.model import model as M
from mindvla_jax.model import sampling, tokens


def mid_config() -> C.ModelConfig:
    base = C.get_model_config("tiny")
    text = C.TextConfig(vocab_size=1024, hidden_size=256, intermediate_size=768, num_layers=4, num_heads=4,
                        num_kv_heads=2, head_dim=64, rope_theta=10000.0, mrope_section=(16, 8, 8))
    vision = C.VisionConfig(depth=1, hidden_size=64, intermediate_size=128, num_heads=2, patch_size=16,
                            out_hidden_size=256, num_position_embeddings=64, deepstack_visual_indexes=(0,),
                            frozen=True)
    tk = dataclasses.replace(base.tokens, num_views=8, image_size=(224, 256), question_len=29, answer_len=8,
                             vision_start_id=1000, vision_end_id=1001, image_pad_id=1002, answer_start_id=1003,
                             eos_id=1004, pad_id=0, intent_token_ids=(1005, 1006, 1007))
    return base.replace(text=text, vision=vision, tokens=tk,
                        mot=C.MoTConfig(groups=("VL", "MSA"), num_heads=(None, 2), intermediate_size=(None, 256)),
                        memory=C.MemoryConfig(num_tokens=128, num_layers=1, num_heads=4))


def _batch(cfg: C.ModelConfig, b: int):
    rng = np.random.default_rng(0)
    tk = cfg.tokens
    h, w = tk.image_size
    ans = np.full((b, tk.answer_len), tk.pad_id, np.int32)
    ans[:, 0], ans[:, 1], ans[:, 2] = tk.answer_start_id, tk.intent_token_ids[0], tk.eos_id
    am = np.zeros((b, tk.answer_len), bool)
    am[:, :3] = True
    return dict(images=rng.integers(0, 255, (b, tk.num_views, h, w, 3), dtype=np.uint8),
                past_states=rng.normal(size=(b, 16, 6)).astype(np.float32),
                question_ids=rng.integers(10, 100, (b, tk.question_len)).astype(np.int32),
                question_mask=np.ones((b, tk.question_len), bool), answer_ids=ans, answer_mask=am,
                future_xy=np.zeros((b, 20, 2), np.float32), intent=np.ones(b, np.int32))


def _time(fn, *args, reps: int):
    jax.block_until_ready(fn(*args))  # compile + warm up
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def run(configs, orderings, steps: int, reps: int, batch: int):
    rows = []
    for name, cfg in configs:
        params, _ = M.init_params(jax.random.PRNGKey(0), cfg)
        b = _batch(cfg, batch)
        mem = jnp.zeros((batch, tokens.memory_len(cfg), cfg.hidden), jnp.float32)
        rng = jax.random.PRNGKey(0)
        for ordering in orderings:
            kw = dict(ordering=ordering, intent_source="gt", steps=steps, cfg_scale=1.5)
            extra = {"answer": "given"} if ordering == "vqa_first" else {}
            cached = jax.jit(lambda p, bt, m, r: sampling.sample(p, cfg, bt, m, r, **kw, **extra)["action"])
            naive = jax.jit(lambda p, bt, m, r: sampling.sample_naive(p, cfg, bt, m, r, **kw)["action"])
            t_c = _time(cached, params, b, mem, rng, reps=reps)
            t_n = _time(naive, params, b, mem, rng, reps=reps)
            lay = tokens.build_layout(cfg, ordering)
            n = cfg.action.horizon
            prefix = lay.length - n
            work = steps * 2 * (prefix + n) / (prefix + steps * 2 * n)
            rows.append(dict(config=name, ordering=ordering, prefix_tokens=prefix, action_tokens=n, steps=steps,
                             naive_ms=1e3 * t_n, cached_ms=1e3 * t_c, speedup=t_n / t_c, work_ratio=work))
    return rows


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla bench sample", description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", default="tiny,mid", help="comma list of tiny, mid")
    ap.add_argument("--orderings", default="action_only,vqa_first")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--workdir", default="runs/bench")
    a = ap.parse_args(argv)
    table = {"tiny": lambda: C.get_model_config("tiny"), "mid": mid_config}
    configs = [(n, table[n]()) for n in a.configs.split(",")]
    rows = run(configs, a.orderings.split(","), a.steps, a.reps, a.batch)
    print(f"{'config':<6} {'ordering':<12} {'prefix':>6} {'naive ms':>9} {'cached ms':>9} {'speedup':>8} "
          f"{'work ratio':>10}")
    for r in rows:
        print(f"{r['config']:<6} {r['ordering']:<12} {r['prefix_tokens']:>6} {r['naive_ms']:>9.2f} "
              f"{r['cached_ms']:>9.2f} {r['speedup']:>7.2f}x {r['work_ratio']:>9.2f}x")
    os.makedirs(a.workdir, exist_ok=True)
    with open(os.path.join(a.workdir, "bench_sample.json"), "w") as f:
        json.dump({"device": str(jax.devices()[0]), "rows": rows}, f, indent=2)
    return 0
