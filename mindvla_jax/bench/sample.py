"""``mindvla bench sample``: the naive sampler, cached sampling, and cached sampling with batched CFG, side by side.

For each config (``tiny`` and a mid-size config with the paper's token counts: 128 memory tokens, 8 views of 56
vision tokens, a 624-token prefix and 20 action tokens) and each ordering (``action_only``, ``vqa_first`` with a
given templated answer), it times 2 Euler steps with Intent-CFG on three paths:

* naive: the paper's procedure -- the prefix embeddings (the vision tower included) once per frame, then the
  whole sequence through the backbone at every Euler step, CFG as two passes;
* cached: the prefix once into a KV cache, then each Euler step runs only the action tokens, CFG as two
  passes over that cache;
* cached + batched CFG: as cached, with the conditional and unconditional action tokens in one backbone pass
  that reads one copy of the cache (see :mod:`mindvla_jax.model.sampling`).

So "caching" (naive / cached) and "batched CFG" (cached / cached + batched) are separate ratios. Before any
ratio is printed, the three paths' actions must agree (largest absolute difference, relative to max(1, largest
|naive action|), under ``--tol``); otherwise the bench names the disagreeing rows and exits with status 1.

The expected work ratio of caching is (steps * 2 * (prefix + N)) / (prefix + steps * 2 * N) backbone
token-passes; the measured latency ratio is printed next to it. Results are written to
``WORKDIR/bench_sample.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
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


def _time_interleaved(fns: dict, *args, reps: int) -> dict:
    """Median seconds per call of each function (already compiled and warmed up), timed round-robin so that
    a change of machine load during the run hits every path alike."""
    times = {k: [] for k in fns}
    for _ in range(reps):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times[k].append(time.perf_counter() - t0)
    return {k: float(np.median(v)) for k, v in times.items()}


PATHS = ("naive", "cached", "batched")  # naive / cached, CFG as two passes / cached + batched CFG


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
            fns = {
                "naive": lambda p, bt, m, r: sampling.sample_naive(p, cfg, bt, m, r, **kw)["action"],
                "cached": lambda p, bt, m, r: sampling.sample(p, cfg, bt, m, r, **kw, **extra,
                                                              batched_cfg=False)["action"],
                "batched": lambda p, bt, m, r: sampling.sample(p, cfg, bt, m, r, **kw, **extra,
                                                               batched_cfg=True)["action"],
            }
            jitted = {path: jax.jit(fn) for path, fn in fns.items()}
            actions = {path: np.asarray(f(params, b, mem, rng)) for path, f in jitted.items()}  # compile + warm up
            ms = {k: 1e3 * v for k, v in _time_interleaved(jitted, params, b, mem, rng, reps=reps).items()}
            ref = actions["naive"]
            scale = max(1.0, float(np.abs(ref).max()))
            lay = tokens.build_layout(cfg, ordering)
            n = cfg.action.horizon
            prefix = lay.length - n
            work = steps * 2 * (prefix + n) / (prefix + steps * 2 * n)
            rows.append(dict(config=name, ordering=ordering, dtype=cfg.dtype, prefix_tokens=prefix, action_tokens=n,
                             steps=steps, naive_ms=ms["naive"], cached_ms=ms["cached"], batched_ms=ms["batched"],
                             caching_speedup=ms["naive"] / ms["cached"],
                             batched_cfg_speedup=ms["cached"] / ms["batched"],
                             speedup=ms["naive"] / ms["batched"], work_ratio=work, action_scale=scale,
                             diff_cached=float(np.abs(actions["cached"] - ref).max()) / scale,
                             diff_batched=float(np.abs(actions["batched"] - ref).max()) / scale))
    return rows


def disagreements(rows, tol: float) -> list[str]:
    """One line per row whose cached or batched action differs from the naive one by more than ``tol``."""
    bad = []
    for r in rows:
        for path in ("cached", "batched"):
            d = r[f"diff_{path}"]
            if not d <= tol:  # NaN disagrees too
                bad.append(f"{r['config']} {r['ordering']}: {path} vs naive action differ by {d:.3g} "
                           f"(relative to max(1, |naive|) = {r['action_scale']:.3g}) > tol {tol:g}")
    return bad


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla bench sample", description=__doc__.split("\n\n")[0])
    ap.add_argument("--configs", default="tiny,mid", help="comma list of tiny, mid")
    ap.add_argument("--orderings", default="action_only,vqa_first")
    ap.add_argument("--steps", type=int, default=2)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--tol", type=float, default=1e-3,
                    help="largest allowed |action - naive action| / max(1, |naive action|) (fp32 configs)")
    ap.add_argument("--workdir", default="runs/bench")
    a = ap.parse_args(argv)
    table = {"tiny": lambda: C.get_model_config("tiny"), "mid": mid_config}
    configs = [(n, table[n]()) for n in a.configs.split(",")]
    rows = run(configs, a.orderings.split(","), a.steps, a.reps, a.batch)
    bad = disagreements(rows, a.tol)
    if bad:
        print("mindvla bench sample: the samplers disagree, so no ratio is printed:\n  " + "\n  ".join(bad),
              file=sys.stderr)
        return 1
    print(f"bench sample: device={jax.devices()[0].device_kind} batch={a.batch} steps={a.steps} CFG (two branches), "
          f"median of {a.reps}; actions agree with naive within {a.tol:g}")
    print(f"{'config':<6} {'ordering':<12} {'prefix':>6} | {'naive ms':>9} {'cached ms':>9} {'+batched ms':>11} | "
          f"{'caching':>7} {'batching':>8} {'total':>7} | {'work ratio':>10} | {'max diff':>8}")
    for r in rows:
        print(f"{r['config']:<6} {r['ordering']:<12} {r['prefix_tokens']:>6} | {r['naive_ms']:>9.2f} "
              f"{r['cached_ms']:>9.2f} {r['batched_ms']:>11.2f} | {r['caching_speedup']:>6.2f}x "
              f"{r['batched_cfg_speedup']:>7.2f}x {r['speedup']:>6.2f}x | {r['work_ratio']:>9.2f}x | "
              f"{max(r['diff_cached'], r['diff_batched']):>8.1e}")
    print("caching = naive / cached (both CFG as two passes); batching = cached / cached+batched CFG; "
          "total = naive / cached+batched. work ratio = expected caching ratio in backbone token-passes.")
    os.makedirs(a.workdir, exist_ok=True)
    with open(os.path.join(a.workdir, "bench_sample.json"), "w") as f:
        json.dump({"device": str(jax.devices()[0]), "tol": a.tol, "rows": rows}, f, indent=2)
    return 0
