"""``mindvla bench stream``: per-frame time and memory of the streaming loop over windows of 4, 16 and 64 frames.

The claim under test (paper "Streaming Paradigm"): with a bounded FIFO channel, the per-frame cost does not
grow with the length of the stream. Both paths are the ones the project runs, over the real model of a preset
(default ``tiny``):

* **deployed step**: :func:`mindvla_jax.streaming.make_deployed_step` exactly as ``mindvla eval`` runs it --
  READ, the cached sampler (prefix KV cache, answer decoding where the ordering has one, Euler steps with
  batched Intent-CFG) and WRITE -- called once per arriving frame, the channel carried by the caller.
* **training step**: the real ``train_step`` (:func:`mindvla_jax.train.step.make_train_step`: carried
  channel, the frame scan, value and gradient, AdamW update) on a window of W frames, one executable per W.

Per window: time per frame (median over ``--repeats`` calls after a warm-up), the carried state's bytes (the
channel, independent of W by construction), the executables' memory (``memory_analysis``: temp + arguments +
outputs) and the resident memory the phase added (current RSS after minus before, not the process peak).
Every number is printed with its ratio to the first window; a ratio near 1.0 is "constant per frame".
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import config as C


def synthetic_window(cfg: C.ModelConfig, batch: int, frames: int, seed: int = 0) -> dict:
    """Random arrays in the SAMPLE_FIELDS layout, [B, W, ...], with irregular frame times."""
    rng = np.random.default_rng(seed)
    tk = cfg.tokens
    h, w = tk.image_size
    ans = rng.integers(10, max(11, cfg.text.vocab_size - 10), (batch, frames, tk.answer_len)).astype(np.int32)
    ans[..., 0] = tk.answer_start_id
    if tk.intent_token_ids:
        ans[..., 1] = tk.intent_token_ids[0]
    yaw = np.cumsum(rng.uniform(-0.1, 0.1, (batch, frames)), 1)
    return dict(
        images=rng.integers(0, 255, (batch, frames, tk.num_views, h, w, 3), dtype=np.uint8),
        past_states=rng.normal(size=(batch, frames, cfg.action.num_past, 6)).astype(np.float32),
        question_ids=rng.integers(10, max(11, cfg.text.vocab_size - 10),
                                  (batch, frames, tk.question_len)).astype(np.int32),
        question_mask=np.ones((batch, frames, tk.question_len), bool),
        answer_ids=ans, answer_mask=np.ones((batch, frames, tk.answer_len), bool),
        future_xy=np.cumsum(rng.normal(size=(batch, frames, cfg.action.horizon, 2)), 2).astype(np.float32),
        intent=np.ones((batch, frames), np.int32), has_future=np.ones((batch, frames), bool),
        pose=np.stack([np.cumsum(rng.uniform(0, 3, (batch, frames)), 1), rng.normal(size=(batch, frames)), yaw],
                      -1).astype(np.float32),
        time=np.cumsum(rng.uniform(0.2, 0.6, (batch, frames)), 1).astype(np.float32),
        valid=np.ones((batch, frames), bool),
    )


def _bytes(compiled) -> int:
    m = compiled.memory_analysis()
    return int(m.temp_size_in_bytes + m.argument_size_in_bytes + m.output_size_in_bytes)


def _rss_mib() -> float:
    """Current resident set size of this process (VmRSS), MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _median_time(fn, repeats: int) -> tuple[float, float]:
    """(median seconds per call, resident MiB the timed calls added after a warm-up call). The baseline is
    taken after compile and warm-up, so the difference is what running the stream holds on to, not code."""
    jax.block_until_ready(fn())  # warm-up
    rss0 = _rss_mib()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), _rss_mib() - rss0


def run(preset: str, windows: list[int], batch: int, repeats: int, remat: str, ordering: str) -> dict:
    from mindvla_jax import memory as mem
    from mindvla_jax import streaming
    from mindvla_jax.train import state as S
    from mindvla_jax.train import step as ST
    from mindvla_jax.train.config import TrainConfig

    cfg = C.get_model_config(preset)
    cfg = cfg.replace(remat=remat) if remat else cfg
    params, _ = streaming.init_params(jax.random.key(0), cfg)
    key = jax.random.key(1)
    # The deployed intent source: NTP-predicted where the ordering decodes the answer first, else GT-supplied.
    intent_source = "predicted" if ordering == "vqa_first" else "gt"
    deployed = streaming.make_deployed_step(cfg, ordering, intent_source, cfg.action.cfg_scale,
                                            cfg.action.euler_steps)
    ch0 = mem.empty_channel(cfg, batch)
    state_bytes = mem.channel_bytes(cfg, batch)

    rows = []
    # One executable serves every stream length: the deployed step sees one frame at a time.
    one = {k: jnp.asarray(v[:, 0]) for k, v in synthetic_window(cfg, batch, 1).items()}
    step_c = deployed.lower(params, ch0, one, key).compile()
    for w in windows:
        frames = {k: jnp.asarray(v) for k, v in synthetic_window(cfg, batch, w, seed=w).items()}
        per_frame = [{k: v[:, i] for k, v in frames.items()} for i in range(w)]
        keys = jax.random.split(key, w)

        def stream_loop():
            ch = ch0
            for i in range(w):
                ch, out = step_c(params, ch, per_frame[i], keys[i])
            return ch, out["trajectory"]

        t, drss = _median_time(stream_loop, repeats)
        rows.append({"frames": w, "infer_s_per_frame": t / w, "infer_step_bytes": _bytes(step_c),
                     "state_bytes": state_bytes, "infer_rss_delta_mib": drss})

    for row in rows:
        w = row["frames"]
        tcfg = TrainConfig(name="bench", model=preset, batch_size=batch, window=w, orderings=(ordering,), steps=10,
                           warmup_steps=1, model_overrides=(("remat", cfg.remat),))
        state = jax.jit(lambda k: S.init_state(cfg, tcfg, k))(jax.random.key(0))
        batch_w = {k: jnp.asarray(v) for k, v in synthetic_window(cfg, batch, w, seed=w).items()}
        batch_w["reset"] = jnp.zeros((batch,), bool)
        step = jax.jit(ST.make_train_step(cfg, tcfg, state["params"]))
        train_c = step.lower(state, batch_w, jax.random.key(2)).compile()
        t, drss = _median_time(lambda: train_c(state, batch_w, jax.random.key(2)), repeats)
        row.update({"train_s_per_frame": t / w, "train_bytes_per_frame": _bytes(train_c) / w,
                    "train_total_bytes": _bytes(train_c), "train_rss_delta_mib": drss})
    return {"preset": preset, "batch": batch, "remat": cfg.remat, "ordering": ordering, "intent_source": intent_source,
            "device": str(jax.devices()[0].device_kind), "euler_steps": cfg.action.euler_steps,
            "cfg_scale": cfg.action.cfg_scale, "rows": rows}


def _print(result: dict) -> None:
    rows = result["rows"]
    base = rows[0]
    print(f"bench stream: preset={result['preset']} batch={result['batch']} remat={result['remat']} "
          f"ordering={result['ordering']} intent={result['intent_source']} device={result['device']} "
          f"(deployed step: cached sampler, "
          f"{result['euler_steps']} Euler steps, CFG s={result['cfg_scale']}, memory read/write; training: "
          f"train_step with the carried channel)")
    print(f"{'frames':>6} | {'deployed ms/frame':>17} {'x':>5} | {'step MiB':>8} {'state KiB':>9} {'+RSS MiB':>8} | "
          f"{'train ms/frame':>14} {'x':>5} | {'train MiB/frame':>15} {'x':>5} | {'train MiB':>9} {'+RSS MiB':>8}")
    for r in rows:
        print(f"{r['frames']:>6} | {1e3 * r['infer_s_per_frame']:>17.2f} "
              f"{r['infer_s_per_frame'] / base['infer_s_per_frame']:>5.2f} | "
              f"{r['infer_step_bytes'] / 2**20:>8.1f} {r['state_bytes'] / 1024:>9.1f} {r['infer_rss_delta_mib']:>8.1f} | "
              f"{1e3 * r['train_s_per_frame']:>14.2f} {r['train_s_per_frame'] / base['train_s_per_frame']:>5.2f} | "
              f"{r['train_bytes_per_frame'] / 2**20:>15.2f} "
              f"{r['train_bytes_per_frame'] / base['train_bytes_per_frame']:>5.2f} | "
              f"{r['train_total_bytes'] / 2**20:>9.1f} {r['train_rss_delta_mib']:>8.1f}")
    print("x = ratio to the first window (below 1 where a fixed per-call cost -- the optimizer update, "
          "dispatch -- is amortised over more frames). state = the carried channel of the batch (what a stream "
          "keeps between frames). +RSS = resident memory the phase added (after minus before, not the peak).")


def cli(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="mindvla bench stream", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny", choices=sorted(C.MODEL_PRESETS))
    ap.add_argument("--windows", default="4,16,64", help="comma-separated window lengths (frames)")
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--remat", default="", choices=["", "none", "full", "dots"],
                    help="override the preset's per-frame rematerialisation")
    ap.add_argument("--ordering", default="vqa_first", choices=C.ORDERINGS)
    ap.add_argument("--workdir", default="", help="if set, write stream_bench.json there")
    args = ap.parse_args(argv)
    try:
        windows = [int(x) for x in args.windows.split(",") if x.strip()]
    except ValueError:
        print(f"--windows: expected comma-separated integers, got {args.windows!r}", file=sys.stderr)
        return 2
    if not windows or min(windows) < 1 or args.batch < 1 or args.repeats < 1:
        print("--windows, --batch and --repeats must be positive", file=sys.stderr)
        return 2
    result = run(args.preset, windows, args.batch, args.repeats, args.remat, args.ordering)
    _print(result)
    if args.workdir:
        os.makedirs(args.workdir, exist_ok=True)
        path = os.path.join(args.workdir, "stream_bench.json")
        with open(path, "w") as f:
            json.dump(result, f, indent=2)
        print(f"wrote {path}")
    return 0
