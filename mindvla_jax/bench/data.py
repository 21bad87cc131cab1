"""``mindvla bench data``: can the input pipeline feed the train step of a preset? Decoded frames per second
with 0 and with N decode worker processes, side by side, next to what the step consumes.

    mindvla bench data --config wod-qwen3vl-2b                     # synthesised 1920 x 1280 JPEGs, 8 views
    mindvla bench data --config wod-qwen3vl-2b --data ROOT         # the real shards (ROOT/train or flat)
    mindvla bench data --config synth-tiny --workers 1             # the CPU main job's 48 x 64 images
    mindvla bench data --config wod-qwen3vl-2b --step-time 2.5     # consumption for a measured step time

What is timed is the training path itself: :class:`mindvla_jax.train.source.StreamSource` (the stream
schedule, record reads, proto decoding, JPEG decode + resize, prompt encoding, batching, and with workers the
spawned grain processes and the copy back), over ``--steps`` steps of ``--batch`` rows after the first batch
(which also pays the workers' start-up and is reported apart). Throughput per image does not depend on the
batch, so a small bench batch measures what the preset's batch would get; consumption is counted at the
preset's own batch: ``batch_size x window x chain_windows`` frames of ``num_views`` images per step.

The step time is ``--step-time`` if given, else the ``step_time_s`` median of ``--workdir W/metrics.jsonl``
if given, else the preset's reference in :data:`REFERENCE_STEP_S` (a measurement on this machine, or for the
2B preset an estimate from its FLOPs, printed with its assumption). The verdict says plainly whether the
pipeline would be the bottleneck and, from the per-process rate measured here, how many decode workers the
step would need: on a machine with more cores than this one, that is the number to give ``data_workers``.

Without ``--data`` the bench writes a few sequences of straight, constant-speed driving with JPEGs of the
preset's real source size (``--source-size``, default 1280 x 1920 for the WOD preset, the model's own size for
the synthetic ones), smooth pictures with sensor-like noise so that their size and decode time are those of
camera images (~14 ms per 1920 x 1280 JPEG here, as the issue measured).
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

# Step time per preset when neither --step-time nor --workdir is given: (seconds, where it comes from).
# The 2B figure: 8 x N x T matmul FLOPs per step (forward 2, backward 4, full-remat recompute 2) with
# N = 2.93e9 parameters and T its tokens per step, on 8 H100s at 989 TFLOP/s bf16 and 40 % MFU.
H100_BF16_FLOPS, ASSUMED_MFU, PARAMS_2B = 989e12, 0.40, 2.93e9
REFERENCE_STEP_S = {
    "synth-tiny": (0.6, "measured on this machine, 1 CPU device (docs/training.md, 0.55-0.65 s/step)"),
    "tiny": (0.1, "order of magnitude on this machine (tiny model, 1 CPU device)"),
}


def reference_step(tcfg) -> tuple[float, str]:
    """(seconds per step, where the number comes from) for a preset without a measured step time."""
    if tcfg.name in REFERENCE_STEP_S:
        return REFERENCE_STEP_S[tcfg.name]
    from mindvla_jax.train.step import tokens_per_step

    tokens = tokens_per_step(tcfg.model_config(), tcfg)
    devices = 8
    s = 8 * PARAMS_2B * tokens / (devices * H100_BF16_FLOPS * ASSUMED_MFU)
    return s, (f"estimate: 8 x {PARAMS_2B:.3g} params x {tokens} tokens/step on {devices} H100s at "
               f"{ASSUMED_MFU:.0%} MFU (no measured step time; pass --step-time or --workdir)")


def measured_step(workdir: str | Path) -> float | None:
    """Median ``step_time_s`` of a run's ``metrics.jsonl`` (None if it has none)."""
    from mindvla_jax.train.logging import read_jsonl

    times = [r["step_time_s"] for r in read_jsonl(Path(workdir) / "metrics.jsonl") if r.get("step_time_s")]
    return statistics.median(times) if times else None


# ------------------------------------------------------------------------------------------ synthetic shards
def _picture(h: int, w: int, seed: int) -> bytes:
    """A smooth scene with sensor-like noise, JPEG quality 90 (decodes like a camera image of that size)."""
    from PIL import Image

    rng = np.random.default_rng(seed)
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([128 + 100 * np.sin(x / (37 + seed) + y / 53), 128 + 90 * np.cos(y / 41 - x / (71 + seed)),
                    255 * (y / h)], -1)
    img += rng.normal(0, 6, img.shape)
    buf = io.BytesIO()
    Image.fromarray(np.clip(img, 0, 255).astype(np.uint8)).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def synthesise(root: Path, cameras, source_size: tuple[int, int], sequences: int = 4, frames: int = 40,
               pictures: int = 3) -> dict:
    """Write ``sequences`` 10 Hz sequences of ``frames`` frames (straight at 8 m/s) with JPEGs of
    ``source_size`` (H, W) for every camera into ``root/train``; ``pictures`` distinct images per camera are
    reused so that writing stays fast. Returns {"jpeg_kib", "frames"}."""
    from mindvla_jax.data.schema import CAMERA_NAMES, CameraCalibration, DrivingFrame
    from mindvla_jax.data.wod import write_shard

    h, w = source_size
    ids = [CAMERA_NAMES[c] for c in cameras]
    pics = {c: [_picture(h, w, 7 * c + k) for k in range(pictures)] for c in ids}
    cals = [CameraCalibration(name=c, intrinsic=np.array([w * 1.1, w * 1.1, w / 2, h / 2, 0, 0, 0, 0, 0.0]),
                              extrinsic=np.eye(4), width=w, height=h) for c in ids]
    v, dt = 8.0, 0.1
    t_past, t_fut = (np.arange(16) - 15) * 0.25, (np.arange(20) + 1) * 0.25
    past = np.stack([v * t_past, 0 * t_past, v + 0 * t_past, 0 * t_past, 0 * t_past, 0 * t_past], -1)
    future = np.stack([v * t_fut, 0 * t_fut], -1)
    out = root / "train"
    out.mkdir(parents=True, exist_ok=True)
    for s in range(sequences):
        fs = [DrivingFrame(name=f"bench{s:02d}-{i:03d}", timestamp_micros=int((100 + s * 1000 + i * dt) * 1e6),
                           images={c: pics[c][(i + s) % pictures] for c in ids}, calibrations=cals,
                           past_states=past, future_states=future, intent=1,
                           preference_trajectories=[(future, 8.0)]) for i in range(frames)]
        write_shard(out / f"training_bench.tfrecord-{s:05d}-of-{sequences:05d}", fs)
    return {"jpeg_kib": float(np.mean([len(p) for ps in pics.values() for p in ps]) / 1024),
            "frames": sequences * frames}


# ---------------------------------------------------------------------------------------------- measuring
def measure(data_dir, cfg, data_cfg, prompt_encoder, workers: int, steps: int) -> dict:
    """Images decoded per second by the training source with ``workers`` decode processes: the first batch
    (start-up included) apart, then ``steps`` steps timed after the buffers the workers filled meanwhile have
    been drained (so the rate is the steady one, not a read of pre-decoded batches)."""
    from mindvla_jax.train.source import StreamSource

    t0 = time.perf_counter()
    src = StreamSource(data_dir, cfg, data_cfg, prompt_encoder, global_batch=data_cfg.batch_size, workers=workers)
    try:
        b = next(src)
        first = time.perf_counter() - t0
        per_step = int(np.prod(b["images"].shape[:3]))  # rows x frames x views
        for _ in range(workers * (src.prefetch + 2)):  # drain what was decoded while we waited
            next(src)
        t1 = time.perf_counter()
        for _ in range(steps):
            next(src)
        dt = time.perf_counter() - t1
    finally:
        src.close()
    return {"workers": workers, "first_batch_s": first, "steps": steps, "images_per_step": per_step,
            "images_per_s": steps * per_step / dt, "s_per_bench_step": dt / steps,
            "decoded_in_workers": os.getpid() not in src.decoded_by}


def jpeg_cost(data_dir, data_cfg, image_size, repeats: int = 10) -> dict:
    """Seconds to decode + resize one JPEG of the data on one core: the best of ``repeats`` (the least
    disturbed by other work on a shared machine), over the first frame's cameras."""
    from mindvla_jax.data import pipeline
    from mindvla_jax.data.wod import decode_frame, decode_jpeg

    index = pipeline.make_source(data_dir, data_cfg).index
    frame = decode_frame(*index.frame_bytes(0, 0))
    best = []
    for jpeg in frame.images.values():
        times = []
        for _ in range(repeats):
            t = time.perf_counter()
            decode_jpeg(jpeg, tuple(image_size))
            times.append(time.perf_counter() - t)
        best.append(min(times))
    kib = float(np.mean([len(j) for j in frame.images.values()])) / 1024
    return {"jpeg_s": float(np.mean(best)), "jpeg_kib_read": kib}


def run(preset: str, data: str | None = None, workers: int | None = None, steps: int = 6, batch: int = 4,
        step_time: float | None = None, workdir: str | None = None, source_size: tuple[int, int] | None = None,
        quick: bool = False) -> dict:
    import dataclasses

    from mindvla_jax.data import pipeline
    from mindvla_jax.train import data as D
    from mindvla_jax.train.config import get_train_config

    tcfg = get_train_config(preset)
    cfg = tcfg.model_config()
    tk = cfg.tokens
    cameras = pipeline.default_cameras(tk.num_views)
    tmp = None
    info: dict = {}
    if data:
        root = Path(data)
        data_dir = D.split_data(root, "train")
        tok = root / "tokenizer"
        try:  # the tokenizer beside the data, if the preset's special tokens agree with it
            encoder = D.prompt_encoder(str(tok), cfg) if (tok / "tokenizer.json").is_file() else None
        except ValueError as e:
            print(f"bench data: text encoding off ({e})", file=sys.stderr)
            encoder = None
        info["data"] = str(data_dir)
    else:
        size = source_size or ((1280, 1920) if tcfg.data == "wod" else tuple(tk.image_size))
        if quick:
            size = (min(size[0], 96), min(size[1], 128))
        tmp = tempfile.TemporaryDirectory(prefix="mindvla-bench-data-")
        root = Path(tmp.name)
        info.update(synthesise(root, cameras, size, sequences=2 if quick else 4, frames=24 if quick else 40))
        info["data"] = f"synthesised {size[0]} x {size[1]} JPEGs ({info['jpeg_kib']:.0f} KiB each)"
        data_dir, encoder = root / "train", None
    data_cfg = dataclasses.replace(tcfg.data_config("train", batch), on_corrupt="skip")
    if workers is None:  # the auto count, or (small images: auto is 0) 2, to show what workers would do
        workers = pipeline.resolve_workers(None, pipeline.make_source(data_dir, data_cfg)) or 2
    try:
        cost = jpeg_cost(data_dir, data_cfg, tk.image_size, 3 if quick else 10)
        rows = [measure(data_dir, cfg, data_cfg, encoder, w, steps) for w in ((0, workers) if workers else (0,))]
    finally:
        if tmp is not None:
            tmp.cleanup()
    if step_time is not None:
        step_s, step_src = step_time, "given (--step-time)"
    elif workdir and (m := measured_step(workdir)) is not None:
        step_s, step_src = m, f"median step_time_s of {workdir}/metrics.jsonl"
    else:
        step_s, step_src = reference_step(tcfg)
    images_per_step = tcfg.batch_size * tcfg.frames_per_step * tk.num_views
    need = images_per_step / step_s
    # Cores the step needs: at the best single-core JPEG cost (the pipeline's own rates say less on a machine
    # whose cores are shared with other work).
    per_worker = 1.0 / cost["jpeg_s"]
    best = max(r["images_per_s"] for r in rows)
    return {"config": preset, "cpus": os.cpu_count(), "load_average": os.getloadavg()[0], **info,
            "text_encoding": encoder is not None,
            "image_size": list(tk.image_size), "views": tk.num_views, "bench_batch": batch,
            "rows": rows, "step_s": step_s, "step_time_source": step_src,
            "consumption": {"rows": tcfg.batch_size, "frames_per_row": tcfg.frames_per_step,
                            "images_per_step": images_per_step, "images_per_s": need,
                            "frames_per_s": need / tk.num_views},
            "bottleneck": best < need, "headroom": best / need,
            "jpeg_ms": 1e3 * cost["jpeg_s"], "images_per_s_per_worker": per_worker,
            "workers_needed": math.ceil(need / per_worker) if per_worker > 0 else None}


def print_result(res: dict) -> None:
    c = res["consumption"]
    print(f"mindvla bench data --config {res['config']}: {res['data']}; model images {res['image_size'][0]} x "
          f"{res['image_size'][1]}, {res['views']} views; {res['cpus']} CPU cores (load {res['load_average']:.1f}); "
          f"bench batch {res['bench_batch']} "
          f"rows; text encoding {'on' if res['text_encoding'] else 'off (no tokenizer)'}")
    print("| decode workers | first batch s | images/s | frames/s (all views) | decoded in workers |")
    print("|---|---|---|---|---|")
    for r in res["rows"]:
        print(f"| {r['workers']} | {r['first_batch_s']:.2f} | {r['images_per_s']:.1f} | "
              f"{r['images_per_s'] / res['views']:.1f} | {'yes' if r['decoded_in_workers'] else 'no'} |")
    if len(res["rows"]) > 1:
        ratio = res["rows"][1]["images_per_s"] / res["rows"][0]["images_per_s"]
        print(f"{res['rows'][1]['workers']} workers vs 0: x{ratio:.2f}")
    print(f"train step: {c['rows']} rows x {c['frames_per_row']} frames x {res['views']} views = "
          f"{c['images_per_step']} images per step; step {res['step_s']:.3g} s ({res['step_time_source']}) -> "
          f"consumes {c['images_per_s']:.1f} images/s ({c['frames_per_s']:.1f} frames/s)")
    print(f"one JPEG: {res['jpeg_ms']:.2f} ms to decode + resize on one core (best of several) -> the step needs "
          f"at least {res['workers_needed']} core(s) of decoding")
    if res["bottleneck"]:
        print(f"VERDICT: the pipeline WOULD be the bottleneck here: it decodes {res['headroom']:.2f}x what the "
              f"step consumes. Give it at least {res['workers_needed']} decode workers (data_workers / "
              f"DataConfig.worker_count) on cores free of other work.")
    else:
        print(f"VERDICT: the pipeline is not the bottleneck: it decodes {res['headroom']:.2f}x what the step "
              f"consumes.")


def cli(argv: list[str]) -> int:
    from mindvla_jax.train.config import TRAIN_PRESETS

    ap = argparse.ArgumentParser(prog="mindvla bench data", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="wod-qwen3vl-2b", choices=sorted(TRAIN_PRESETS))
    ap.add_argument("--data", default=None, help="WOD-E2E root (ROOT/train or the flat layout); default: synthesise")
    ap.add_argument("--workers", type=int, default=None,
                    help="decode workers of the second column (default: the auto count, or 2 where auto is 0; "
                         "0: the in-process column only)")
    ap.add_argument("--steps", type=int, default=6, help="timed steps per column, after the first batch")
    ap.add_argument("--batch", type=int, default=4, help="rows per bench step (the rate per image is the same)")
    ap.add_argument("--step-time", type=float, default=None, help="train step seconds to compare with")
    ap.add_argument("--workdir", default=None, help="read the step time from W/metrics.jsonl; write data_bench.json")
    ap.add_argument("--source-size", default=None, help="synthesised JPEG size HxW, e.g. 1280x1920")
    ap.add_argument("--quick", action="store_true", help="small images, few steps (the CPU test)")
    ap.add_argument("--json", default=None, help="also write the result to this file")
    args = ap.parse_args(argv)
    size = None
    if args.source_size:
        try:
            size = tuple(int(x) for x in args.source_size.lower().split("x"))
            assert len(size) == 2 and min(size) > 0
        except (ValueError, AssertionError):
            print(f"--source-size: expected HxW, got {args.source_size!r}", file=sys.stderr)
            return 2
    if args.steps < 1 or args.batch < 1 or (args.workers is not None and args.workers < 0) or \
            (args.step_time is not None and args.step_time <= 0):
        print("--steps, --batch and --step-time must be positive, --workers >= 0", file=sys.stderr)
        return 2
    steps = min(args.steps, 2) if args.quick else args.steps
    res = run(args.config, args.data, args.workers, steps, 1 if args.quick else args.batch, args.step_time,
              args.workdir, size, args.quick)
    print_result(res)
    for path in [p for p in (args.json, args.workdir and os.path.join(args.workdir, "data_bench.json")) if p]:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(res, indent=2))
        print(f"wrote {path}")
    return 0
