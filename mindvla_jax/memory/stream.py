"""The streaming read-forward-write loop: ONE step, called per arriving frame (deployment, evaluation,
benchmarks) and scanned over a window of frames (training).

Per frame i (paper "Streaming Paradigm"):

    m_i          = READ(channel, pose_i, time_i)              # [B, N_m, H], prepended by the model
    out_i        = frame_fn(m_i, frame_i, rng_i)              # backbone pass (+ loss, or sampling)
    channel      = push(channel, WRITE(h_i), pose_i, time_i)  # oldest entry evicted; padding frames skipped

:func:`stream_step` is that step; :func:`scan_frames` runs the same step as the body of a ``jax.lax.scan``
over the frame axis, so training and inference share one code path and gradients flow through the channel:
the loss at frame i reaches the WRITE (and the backbone pass) of frames i-1, i-2, ... of the window, never
of frames > i. Frames may be spaced irregularly; the ``time`` field enters the modulation's dt channel.

This package knows nothing of the model: ``frame_fn(memory_tokens [B, N_m, H], frame: dict of [B, ...]
arrays, rng) -> out`` is supplied from the layer above (:mod:`mindvla_jax.streaming` composes the model's
frame loss for training and its sampler for deployment). ``out`` must hold ``hidden`` [B, T, H] (the
backbone outputs h_i) and ``hidden_valid`` [B, T] bool when the channel is written, and a scalar ``loss``
when it is trained through :func:`scan_frames`; other entries are passed through. ``frame`` holds at least
``pose`` [B, 3], ``time`` [B] and ``valid`` [B].

Memory modes (``MemoryConfig.mode``, the paper's streaming table plus one row it does not run):

* ``stream``       -- the full model: gradients flow through the channel across the frames of a window.
* ``detached``     -- as ``stream``, but the gradient is stopped at every WRITE: the channel carries the same
                      content forward, the READ and the backbone still learn to use it, but no loss ever
                      reaches the WRITE of an earlier frame (so the propagation transformer's write side is
                      trained by nothing). Says whether gradient through the scan matters.
* ``no_memory``    -- the streaming schedule (frames scanned in order, N_m memory tokens prepended, the same
                      sequence length and backbone cost) but the channel is never written: every frame reads
                      the empty channel, so m_i is the learned all-invalid read (a function of the parameters
                      only) and carries no history. Isolates what the channel's *content* contributes.
* ``single_frame`` -- chunk-wise training: no memory tokens at all (``memory_tokens`` has N_m = 0 rows, so
                      ``frame_fn`` must accept an empty memory segment); frames are independent samples,
                      processed in parallel by ``jax.vmap`` over the frame axis. The propagation transformer
                      is not run. ``MemoryConfig.enabled = False`` behaves the same way (no memory parameters).
"""

from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp

from mindvla_jax import nn
from mindvla_jax.config import ModelConfig
from mindvla_jax.memory.channel import MemoryChannel, push
from mindvla_jax.memory.modulation import init_modulation, modulate
from mindvla_jax.memory.propagation import init_propagation, propagate

FrameFn = Callable[[jax.Array, dict, Any], dict]
# Outputs of frame_fn consumed by the WRITE and not stacked over frames by scan_frames (they are the size of
# a whole backbone pass per frame).
_CONSUMED = ("hidden", "hidden_valid")


def mode_of(cfg: ModelConfig) -> str:
    """The effective memory mode (a disabled memory is ``single_frame``)."""
    return cfg.memory.mode if cfg.memory.enabled else "single_frame"


def writes(cfg: ModelConfig) -> bool:
    """Whether frames write the channel (so the frame function must return ``hidden``)."""
    return mode_of(cfg) in ("stream", "detached")


def init_memory(key, cfg: ModelConfig) -> nn.Params:
    """Boxed parameters of the memory module: the modulation MLP and the propagation transformer."""
    k_mod, k_prop = jax.random.split(key)
    return {"modulation": init_modulation(k_mod, cfg), "propagation": init_propagation(k_prop, cfg)}


def read_memory(params: nn.Params, cfg: ModelConfig, channel: MemoryChannel, pose, time):
    """READ: the memory tokens m_i [B, N_m, H] of the frame at ``pose`` [B, 3], ``time`` [B].

    The channel is motion-modulated into the current frame, then the read queries cross-attend to its valid
    entries. With every entry invalid the result depends on ``params`` only.
    """
    tokens, valid = modulate(params["modulation"], cfg, channel, pose, time)
    return propagate(params["propagation"], cfg, "read", tokens, valid)


def write_memory(params: nn.Params, cfg: ModelConfig, channel: MemoryChannel, hidden, hidden_valid, pose, time,
                 frame_valid) -> MemoryChannel:
    """WRITE: compress the backbone outputs ``hidden`` [B, T, H] (``hidden_valid`` [B, T]) into N_m tokens and
    push them with the frame's ``pose`` [B, 3] and ``time`` [B]; batch elements with ``frame_valid`` [B]
    False (padding frames) keep their channel."""
    tokens = propagate(params["propagation"], cfg, "write", hidden, hidden_valid)
    return push(channel, tokens, pose, time, frame_valid)


def _check_frame(frame: dict, where: str) -> int:
    for name in ("pose", "time", "valid"):
        if name not in frame:
            raise KeyError(f"{where}: frame dict has no {name!r} field (keys: {sorted(frame)})")
    b = frame["valid"].shape[0] if frame["valid"].ndim else None
    if frame["valid"].ndim != 1 or frame["pose"].shape != (b, 3) or frame["time"].shape != (b,):
        raise ValueError(f"{where}: frame fields pose {frame['pose'].shape}, time {frame['time'].shape}, "
                         f"valid {frame['valid'].shape} must be [B, 3], [B], [B]")
    return b


def _check_out(out: dict, b: int, hidden: int, need_hidden: bool, need_loss: bool) -> None:
    if not isinstance(out, dict) or (need_loss and "loss" not in out):
        raise ValueError(f"frame_fn must return a dict{' with a loss entry' if need_loss else ''}, got "
                         f"{type(out).__name__} {sorted(out) if isinstance(out, dict) else ''}")
    if need_loss and jnp.ndim(out["loss"]) != 0:
        raise ValueError(f"frame_fn: 'loss' must be a scalar (mean over the batch), got shape {jnp.shape(out['loss'])}")
    if not need_hidden:
        return
    h, hv = out.get("hidden"), out.get("hidden_valid")
    if h is None or hv is None or h.ndim != 3 or h.shape[0] != b or h.shape[2] != hidden or hv.shape != h.shape[:2]:
        raise ValueError(f"frame_fn: 'hidden' must be [B={b}, T, H={hidden}] and 'hidden_valid' [B, T], got "
                         f"{getattr(h, 'shape', None)} and {getattr(hv, 'shape', None)}")


def stream_step(mem_params: nn.Params, cfg: ModelConfig, channel: MemoryChannel, frame: dict, frame_fn: FrameFn,
                rng=None, *, need_loss: bool = False) -> tuple[MemoryChannel, dict]:
    """One read-forward-write step: the deployed loop calls it per arriving frame and keeps ``channel``;
    :func:`scan_frames` scans it over a training window.

    Returns (channel after this frame, frame_fn's output dict). ``rng`` is handed to ``frame_fn`` unchanged.
    """
    b = _check_frame(frame, "stream_step")
    mode = mode_of(cfg)
    if mode == "single_frame":
        empty = jnp.zeros((b, 0, cfg.hidden), jnp.dtype(cfg.dtype))
        out = frame_fn(empty, frame, rng)
        _check_out(out, b, cfg.hidden, need_hidden=False, need_loss=need_loss)
        return channel, out
    memory = read_memory(mem_params, cfg, channel, frame["pose"], frame["time"])
    out = frame_fn(memory, frame, rng)
    _check_out(out, b, cfg.hidden, need_hidden=writes(cfg), need_loss=need_loss)
    if writes(cfg):
        written = write_memory(mem_params, cfg, channel, out["hidden"], out["hidden_valid"], frame["pose"],
                               frame["time"], frame["valid"])
        channel = jax.lax.stop_gradient(written) if mode == "detached" else written
    return channel, out


def _per_frame(out: dict, frame: dict) -> dict:
    """What scan_frames stacks per frame: frame_fn's outputs minus h_i, the loss zeroed on all-padding frames
    (a frame_fn that divides by the number of valid elements may return NaN there), and ``frame_valid`` [B]."""
    kept = {k: v for k, v in out.items() if k not in _CONSUMED}
    any_valid = jnp.any(frame["valid"])
    kept["loss"] = jnp.where(any_valid, out["loss"], jnp.zeros_like(out["loss"]))
    kept["frame_valid"] = frame["valid"].astype(bool)
    return kept


def frames_to_time_major(frames: dict) -> tuple[dict, int]:
    """Move the frame axis of a window (dict of [B, W, ...]) to the front ([W, B, ...]); returns (frames, W)."""
    if "valid" not in frames or frames["valid"].ndim != 2:
        raise ValueError("scan_frames: frames must hold a 'valid' field of shape [B, W]"
                         + (f", got {frames['valid'].shape}" if "valid" in frames else f" (keys: {sorted(frames)})"))
    bw = frames["valid"].shape
    for name, arr in frames.items():
        if arr.shape[:2] != bw:
            raise ValueError(f"scan_frames: field {name!r} has shape {arr.shape}, expected leading [B, W] = {bw}")
    return {k: jnp.moveaxis(v, 1, 0) for k, v in frames.items()}, bw[1]


def scan_frames(mem_params: nn.Params, cfg: ModelConfig, channel0: MemoryChannel, frames: dict, frame_fn: FrameFn,
                rng=None, *, keys=None) -> tuple[MemoryChannel, dict]:
    """Training: :func:`stream_step` scanned over the W frames of ``frames`` (a dict of [B, W, ...] arrays),
    starting from ``channel0`` (the empty channel at a sequence start, or the channel carried from the
    previous window of the same sequence).

    ``rng`` is split into W keys, frame w getting ``jax.random.split(rng, W)[w]`` (so a Python loop of
    ``stream_step`` with those keys gives the same result); ``keys`` [W] gives the frames' keys directly
    (chained windows of one sequence draw from one split). The frame step itself is not rematerialised
    here: recomputation belongs to the layer bodies inside ``frame_fn`` (``ModelConfig.remat``), applied once.

    Returns (final channel, per-frame outputs): every entry of frame_fn's output except ``hidden`` and
    ``hidden_valid``, stacked with the frame axis first ([W, ...]), with ``loss`` [W] zeroed on frames where
    every batch element is padding, plus ``frame_valid`` [W, B].
    """
    xs, w = frames_to_time_major(frames)
    if keys is None:
        keys = None if rng is None else jax.random.split(rng, w)
    if mode_of(cfg) == "single_frame":
        def independent(frame, key):
            _, out = stream_step(mem_params, cfg, channel0, frame, frame_fn, key, need_loss=True)
            return _per_frame(out, frame)
        return channel0, jax.vmap(independent)(xs, keys)

    def body(channel, x):
        frame, key = x
        channel, out = stream_step(mem_params, cfg, channel, frame, frame_fn, key, need_loss=True)
        return channel, _per_frame(out, frame)

    # cfg.scan_layers=False turns every scan of the frame step into straight-line code (XLA's cost analysis
    # counts a while-loop body once, so FLOP counts need it unrolled).
    return jax.lax.scan(body, channel0, (xs, keys), unroll=1 if cfg.scan_layers else w)


def sequence_loss(per_frame: dict):
    """The per-frame losses of a window summed over frames (padding frames contribute 0)."""
    return jnp.sum(per_frame["loss"])
