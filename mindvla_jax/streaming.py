"""The frame step: the model composed with the streaming memory, from the layer above both.

``mindvla_jax.model`` (one frame through the backbone, its losses, its sampler) and ``mindvla_jax.memory``
(the FIFO channel and the read-forward-write loop) do not import each other. This module joins them, and
training, evaluation and the benchmarks use what it builds:

* :func:`init_params` -- the whole parameter tree (model + ``memory``).
* :func:`window_loss` -- training: the model's frame loss as the ``frame_fn`` of
  :func:`mindvla_jax.memory.scan_frames`, over a window that starts from a carried channel; returns loss
  *sums and counts* (so windows, orderings and microbatches combine into exactly the mean over every answer
  token and every action sample of the step, padding frames included) and the channel the window ends with.
* :func:`make_deployed_step` -- deployment and evaluation: the model's cached sampler (prefix cache, answer
  decoding, Intent-CFG Euler steps) as the ``frame_fn`` of :func:`mindvla_jax.memory.stream_step`.

Both run the same :func:`mindvla_jax.memory.stream_step`: one read-forward-write loop.

The planner (``cfg.planner``) is chosen here and nowhere below: ``"vla"`` is the model above; ``"ego_mlp"``,
the ego-only baseline (:mod:`mindvla_jax.model.ego`, no memory, so ``single_frame`` streaming), supplies
its own parameters, frame loss and prediction to the same three functions, so the trainer, the checkpoints
and the evaluator serve both unchanged.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mindvla_jax import memory as mem
from mindvla_jax import nn
from mindvla_jax.config import ModelConfig
from mindvla_jax.model import ego
from mindvla_jax.model import model as M
from mindvla_jax.model import sampling

# What a window reports: the answer cross-entropy summed over target tokens and their number, and the
# flow-matching loss summed over samples with a future and their number.
SUM_KEYS = ("ar_sum", "ar_count", "fm_sum", "fm_count")


def init_params(key, cfg: ModelConfig):
    """(params, logical axes) of the whole model: the frame model plus, when the memory is enabled, the
    streaming memory's modulation MLP and propagation transformer under ``"memory"``. The ego-only
    planner's tree is its MLP and the statistics."""
    if cfg.planner == "ego_mlp":
        return nn.unbox(ego.init_boxed(key, cfg))
    k_model, k_mem = jax.random.split(key)
    boxed = M.init_boxed(k_model, cfg)
    if cfg.memory.enabled:
        boxed["memory"] = mem.init_memory(k_mem, cfg)
    return nn.unbox(boxed)


def _frame_inputs(frame):
    """Fold frame validity into the loss masks: a padding frame has no answer tokens and no future."""
    v = frame["valid"]
    out = dict(frame)
    out["answer_mask"] = frame["answer_mask"] & v[:, None]
    out["has_future"] = frame["has_future"] & v
    return out


def training_frame_fn(params, cfg: ModelConfig, ordering: str):
    """The model's frame loss as a ``frame_fn``: ``loss`` (the frame's mean, for monitoring), the sums and
    counts of :data:`SUM_KEYS`, and the backbone outputs the memory writes. A frame's noise comes from its
    per-row keys ``frame["rng"]`` [B] when it has them (training: a sample's randomness is then the same in any
    microbatch, device or ordering slice), else from the scan's key. The ego-only planner's frame loss
    is deterministic and writes no memory (it streams ``single_frame``)."""
    if cfg.planner == "ego_mlp":
        return lambda memory_tokens, frame, key: ego.frame_loss_sums(
            params, cfg, _frame_inputs({k: v for k, v in frame.items() if k != "rng"}))

    def frame_fn(memory_tokens, frame, key):
        rng = frame.get("rng", key)
        inputs = _frame_inputs({k: v for k, v in frame.items() if k != "rng"})
        loss, aux = M.frame_loss(params, cfg, inputs, memory_tokens, ordering, rng, train=True)
        return {"loss": loss, **{k: aux[k] for k in SUM_KEYS}, "hidden": aux["hidden"],
                "hidden_valid": aux["hidden_valid"] & frame["valid"][:, None]}

    return frame_fn


def window_loss(params, cfg: ModelConfig, window: dict, channel0: mem.MemoryChannel, ordering: str, keys=None):
    """Loss sums of ``window`` ([B, W, ...] frames) under one ordering, starting from ``channel0``.

    ``keys`` [W]: the frames' rng keys, unless the window carries per-row keys ``rng`` [B, W]. Returns (sums,
    channel): the :data:`SUM_KEYS` summed over the window's frames.
    """
    frame_fn = training_frame_fn(params, cfg, ordering)
    # No checkpoint around the frame: the layer scans inside it are already under cfg.remat (nn.remat), and
    # a second, per-frame checkpoint would re-run those layers once more in the backward pass.
    channel, outs = mem.scan_frames(params.get("memory"), cfg, channel0, window, frame_fn, keys=keys)
    return {k: jnp.sum(outs[k]) for k in SUM_KEYS}, channel


def make_deployed_step(cfg: ModelConfig, ordering: str, intent_source: str, cfg_scale: float, steps: int,
                       answer: str | None = None):
    """The deployed frame step, jitted: ``step(params, channel, frame, rng) -> (channel, out)`` reads the
    channel, samples with the cached sampler (the answer decoded, except in ``action_only``), and writes
    the frame's context back. ``out`` holds the sampler's outputs (``trajectory``, ``intent``, answer ids).
    The ego-only planner predicts from the frame's past states alone (``trajectory`` and ``action`` only;
    its settings are checked by :func:`mindvla_jax.evaluation.resolve_settings`)."""
    answer = answer or ("decode" if ordering != "action_only" else "given")

    def frame_fn(memory_tokens, frame, key, params):
        if cfg.planner == "ego_mlp":
            return ego.sample(params, cfg, frame)
        return sampling.sample(params, cfg, frame, memory_tokens, key, ordering=ordering,
                               intent_source=intent_source, cfg_scale=cfg_scale, steps=steps, answer=answer)

    @jax.jit
    def step(params, channel, frame, rng):
        channel, out = mem.stream_step(params.get("memory"), cfg, channel, frame,
                                       lambda m, f, k: frame_fn(m, f, k, params), rng)
        return channel, {k: v for k, v in out.items() if k not in ("hidden", "hidden_valid")}

    return step


def make_fanout_step(cfg: ModelConfig, ordering: str, rows, scales, steps: int):
    """The Intent-CFG fan-out at one frame, jitted: ``plan(params, channel, frame, rng) -> trajectory
    [R, S, B, N, 2]``: read the channel (the memory streamed up to this
    frame), then plan under every embedding row of ``rows`` and guidance scale of ``scales`` from one prefix
    and one noise (``sampling.sample(..., fanout=...)``). The channel is not advanced: the fan-out frame is
    the last one a row plans."""
    f_rows, f_scales = jnp.asarray(rows, jnp.int32), jnp.asarray(scales, jnp.float32)

    @jax.jit
    def plan(params, channel, frame, rng):
        fn = lambda m, f, k: sampling.sample(params, cfg, f, m, k, ordering=ordering, intent_source="none",
                                             steps=steps, fanout=(f_rows, f_scales))
        _, out = mem.stream_step(params.get("memory"), cfg, channel, frame, fn, rng)
        return out["fanout_trajectory"]

    return plan

