"""``mindvla bench stream``: per-frame time and memory of the streaming loop over windows of 4, 16 and 64 frames.

The claim under test (paper "Streaming Paradigm"): with a bounded FIFO channel, the per-frame cost does not
grow with the length of the stream. Two paths, both over the real model (``frame_loss`` of a preset, default
``tiny``, through :func:`mindvla_jax.memory.model_frame_fn`):

* **inference**: one jitted :func:`~mindvla_jax.memory.stream_step` (READ, one backbone pass of
  ``frame_loss`` with ``train=False`` -- the sampler's extra Euler passes are not included -- and WRITE)
  called once per arriving frame, the channel carried by the caller. Memory: the step executable's
  ``memory_analysis`` (temp + argument + output bytes; the same executable serves every window) and the
  process peak RSS after the window.
* **training**: ``jax.value_and_grad`` of the scanned sequence loss (:func:`~mindvla_jax.memory.scan_frames`),
  one executable per window. Memory: its ``memory_analysis`` per frame. Without rematerialisation the
  backward pass keeps every frame's activations, so total memory grows linearly and per-frame memory stays
  flat; with ``--remat full`` only the channel and inputs are kept per frame.

Every number is printed with its ratio to the 4-frame window; a ratio near 1.0 is "constant per frame".
Times are medians over ``--repeats`` calls after one warm-up call, on whatever device JAX picked.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux reports KiB


def _median_time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def run(preset: str, windows: list[int], batch: int, repeats: int, remat: str, ordering: str) -> dict:
    from mindvla_jax.memory import empty_channel, model_frame_fn, scan_frames, sequence_loss, stream_step
    from mindvla_jax.model import model as M

    cfg = C.get_model_config(preset)
    cfg = cfg.replace(remat=remat) if remat else cfg
    params, _ = M.init_params(jax.random.key(0), cfg)
    key = jax.random.key(1)

    step = jax.jit(lambda p, ch, f, r: stream_step(p["memory"], cfg, ch, f, model_frame_fn(p, cfg, ordering, False),
                                                   r))
    window = {k: jnp.asarray(v) for k, v in synthetic_window(cfg, batch, 1).items()}
    frame0 = {k: v[:, 0] for k, v in window.items()}
    ch0 = empty_channel(cfg, batch)
    step_c = step.lower(params, ch0, frame0, key).compile()
    step_bytes = _bytes(step_c)

    # All inference windows first, so that the peak RSS they report is not raised by the training compiles.
    windows_data, rows = {}, []
    for w in windows:
        frames = {k: jnp.asarray(v) for k, v in synthetic_window(cfg, batch, w, seed=w).items()}
        per_frame = [{k: v[:, i] for k, v in frames.items()} for i in range(w)]
        keys = jax.random.split(key, w)

        def stream_loop():
            ch = ch0
            for i in range(w):
                ch, out = step_c(params, ch, per_frame[i], keys[i])
            return ch, out["loss"]

        rows.append({"frames": w, "infer_s_per_frame": _median_time(stream_loop, repeats) / w,
                     "infer_step_bytes": step_bytes, "infer_peak_rss_mib": _rss_mib()})
        windows_data[w] = frames

    def seq_loss(p, f):
        _, out = scan_frames(p["memory"], cfg, empty_channel(cfg, batch), f, model_frame_fn(p, cfg, ordering), key)
        return sequence_loss(out)

    for row in rows:
        w, frames = row["frames"], windows_data[row["frames"]]
        train_c = jax.jit(jax.value_and_grad(seq_loss)).lower(params, frames).compile()
        row.update({"train_s_per_frame": _median_time(lambda: train_c(params, frames), repeats) / w,
                    "train_bytes_per_frame": _bytes(train_c) / w, "train_total_bytes": _bytes(train_c),
                    "peak_rss_mib": _rss_mib()})
    return {"preset": preset, "batch": batch, "remat": cfg.remat, "ordering": ordering,
            "device": str(jax.devices()[0].device_kind), "frame_fn": "mindvla_jax.model.model.frame_loss",
            "rows": rows}


def _print(result: dict) -> None:
    rows = result["rows"]
    base = rows[0]
    print(f"bench stream: preset={result['preset']} batch={result['batch']} remat={result['remat']} "
          f"ordering={result['ordering']} device={result['device']} frame_fn={result['frame_fn']}")
    print(f"{'frames':>6} | {'infer ms/frame':>14} {'x':>5} | {'step MiB':>8} {'RSS MiB':>8} | "
          f"{'train ms/frame':>14} {'x':>5} {'marginal':>8} | {'train MiB/frame':>15} {'x':>5} {'marginal':>8} | "
          f"{'train MiB':>9}")
    prev = None
    for r in rows:
        # marginal = cost of each frame added since the previous window: (total_W - total_prev) / (W - prev)
        if prev is None or r["frames"] == prev["frames"]:
            m_t = m_b = "-"
        else:
            dw = r["frames"] - prev["frames"]
            m_t = f"{1e3 * (r['train_s_per_frame'] * r['frames'] - prev['train_s_per_frame'] * prev['frames']) / dw:.2f}"
            m_b = f"{(r['train_total_bytes'] - prev['train_total_bytes']) / dw / 2**20:.2f}"
        print(f"{r['frames']:>6} | {1e3 * r['infer_s_per_frame']:>14.2f} "
              f"{r['infer_s_per_frame'] / base['infer_s_per_frame']:>5.2f} | "
              f"{r['infer_step_bytes'] / 2**20:>8.1f} {r['infer_peak_rss_mib']:>8.0f} | "
              f"{1e3 * r['train_s_per_frame']:>14.2f} {r['train_s_per_frame'] / base['train_s_per_frame']:>5.2f} "
              f"{m_t:>8} | {r['train_bytes_per_frame'] / 2**20:>15.2f} "
              f"{r['train_bytes_per_frame'] / base['train_bytes_per_frame']:>5.2f} {m_b:>8} | "
              f"{r['train_total_bytes'] / 2**20:>9.1f}")
        prev = r
    print("x = ratio to the first window (below 1 where a fixed per-call cost -- the parameter gradient, dispatch "
          "-- is amortised over more frames); marginal = ms or MiB per frame added since the previous window. "
          "The inference step is one executable, so its memory is constant by construction; RSS is the process "
          "peak after the inference loops (before any training compile).")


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
