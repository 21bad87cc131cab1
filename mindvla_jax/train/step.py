"""The train step: ONE pure function ``train_step(state, batch, rng) -> (state, metrics)``.

A batch holds B windows of ``tcfg.frames_per_step`` consecutive frames (``[B, F, ...]``) plus ``reset`` [B];
row r of every batch continues row r's sequence (:class:`mindvla_jax.data.streams.StreamSchedule`). Within a
step:

1. Carried state. Row r starts from the memory channel it ended the previous step with
   (``state["stream"]``), emptied where ``reset`` says the row begins a new sequence. The carried channel
   enters the step as data: gradients never cross a step boundary (truncated backpropagation through time).
2. Orderings. The batch is split into one static slice per ordering of ``tcfg.orderings`` (each slice is its
   own token layout, so shapes stay static); when ``shuffle_orderings`` is on, a random permutation of the
   samples inside each group of k neighbours (drawn from the step's rng) decides which samples land in which
   slice, so every sample sees every ordering over training. The channels travel with their rows and are
   put back in row order afterwards.
3. Streaming. Each slice's frames are cut into ``tcfg.chain_windows`` windows of ``tcfg.window`` frames,
   each scanned frame by frame through the memory (:func:`mindvla_jax.streaming.window_loss`: read -> frame
   forward -> write). Between the windows of a chain the channel is passed on with its gradient
   (``truncate_bptt=False``: the chain is one window of ``chain x window`` frames) or through
   ``stop_gradient`` (``truncate_bptt=True``). Padding frames (``valid`` False) contribute no loss.
4. Loss. L = L_AR + L_FM per frame, summed over frames, slices and microbatches weighted by each frame's
   number of valid samples, divided once by the total weight: the per-sample mean over every valid frame
   of the step, whatever the split into microbatches and orderings (padding included).
5. Gradient accumulation. ``tcfg.microbatches`` > 1 reshapes the batch (and the channels) into microbatches
   (sample ``i`` goes to microbatch ``i % m``, so every device keeps its own rows) and sums the gradients of
   the loss sums in fp32 over a ``lax.scan``.
6. Non-finite guard. The update is applied only if the loss, the gradient norm and the update norm are all
   finite; otherwise parameters and optimizer state stay as they were and ``state["nonfinite"]`` counts the
   step (``count``; ``first``: the first such step). With ``tcfg.on_nonfinite="stop"`` a bad step also
   freezes every later update, so the host (which looks only at log and checkpoint steps, never per step)
   finds the state exactly as it was before the first bad step and never saves a bad update; with
   ``"skip"`` training goes on and the count is logged.
7. Update. Clip + AdamW on the trainable leaves (:mod:`mindvla_jax.train.state`); the new channels are
   stored in ``state["stream"]``.

Sharding (``tcfg.sharding``). ``fsdp`` (ZeRO-3 style): parameters, gradients and Adam moments are all sharded
over ``fsdp``; every layer's weights are all-gathered for its forward and backward. ``zero2`` (the paper's
DeepSpeed ZeRO-2): parameters are replicated over ``fsdp`` while gradients (reduce-scattered) and Adam moments
stay sharded; each device updates its shard and the new parameters are all-gathered once per step.

:func:`jit_train_step` wraps it with in/out NamedShardings on a mesh: the state's from the logical axes (the
channels over the batch axes), the batch over ``("data", "fsdp")``, rng and metrics replicated; the state is
donated.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mindvla_jax import memory as mem
from mindvla_jax import streaming
from mindvla_jax.config import ModelConfig
from mindvla_jax.model import model as M
from mindvla_jax.model import tokens
from mindvla_jax.sharding import constrain, use_mesh
from mindvla_jax.train import state as S
from mindvla_jax.train.config import TrainConfig

BATCH_AXES = ("data", "fsdp")
_SUMS = streaming.LOSS_PARTS + ("weight",)


# --------------------------------------------------------------------------------------------- one slice
def chain_loss(params, cfg: ModelConfig, tcfg: TrainConfig, frames: dict, channel: mem.MemoryChannel,
               ordering: str, rng):
    """Loss sums of ``frames`` ([B, chain x W, ...]) under one ordering, from ``channel``; returns (sums,
    final channel). The frames' keys are ``jax.random.split(rng, chain x W)`` in order, so a chain of two
    untruncated windows of W frames is exactly one window of 2W frames."""
    c, w = tcfg.chain_windows, tcfg.window
    keys = jax.random.split(rng, c * w)
    if c == 1:
        return streaming.window_loss(params, cfg, frames, channel, ordering, keys)
    b = frames["valid"].shape[0]
    chunks = jax.tree.map(lambda x: jnp.swapaxes(x.reshape((b, c, w) + x.shape[2:]), 0, 1), frames)
    zero = {k: jnp.zeros((), jnp.float32) for k in _SUMS}

    def body(carry, xs):
        ch, acc = carry
        window, ks = xs
        sums, ch = streaming.window_loss(params, cfg, window, ch, ordering, ks)
        if tcfg.truncate_bptt:
            ch = jax.lax.stop_gradient(ch)
        return (ch, {k: acc[k] + sums[k] for k in _SUMS}), None

    (channel, sums), _ = jax.lax.scan(body, (channel, zero), (chunks, keys.reshape((c, w) + keys.shape[1:])))
    return sums, channel


def split_orderings(tree, k: int, rng=None):
    """Split a tree of ``[b, ...]`` arrays (a batch and its channels) into ``k`` ordering slices of ``b / k``.

    Sample ``i`` belongs to group ``i // k``; each group of ``k`` neighbouring samples (which live on the same
    device when every device holds a multiple of ``k`` samples) sends one sample to every ordering. With
    ``rng`` the assignment inside each group is a random permutation, so every sample meets every ordering
    over training; the shuffle is a gather along an unsharded axis, i.e. local to each device.
    Returns (list of ``k`` trees ``[b / k, ...]``, perm [b / k, k] or None); :func:`merge_orderings` inverts it."""
    b = jax.tree.leaves(tree)[0].shape[0]
    groups = jax.tree.map(lambda x: x.reshape((b // k, k) + x.shape[1:]), tree)
    perm = None
    if rng is not None and k > 1:
        perm = jnp.argsort(jax.random.uniform(rng, (b // k, k)), axis=1)
        groups = _take(groups, perm)
    groups = jax.tree.map(lambda x: constrain(x, ("batch",) + (None,) * (x.ndim - 1)), groups)
    return [jax.tree.map(lambda x: x[:, j], groups) for j in range(k)], perm


def _take(groups, idx):
    return jax.tree.map(lambda x: jnp.take_along_axis(x, idx.reshape(idx.shape + (1,) * (x.ndim - 2)), axis=1),
                        groups)


def merge_orderings(slices: list, perm):
    """Inverse of :func:`split_orderings`: ``k`` trees ``[b / k, ...]`` back to ``[b, ...]`` in row order."""
    groups = jax.tree.map(lambda *xs: jnp.stack(xs, axis=1), *slices)
    if perm is not None:
        groups = _take(groups, jnp.argsort(perm, axis=1))
    return jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), groups)


def batch_loss(params, cfg: ModelConfig, tcfg: TrainConfig, batch, channel: mem.MemoryChannel, rng):
    """Loss sums of a (micro)batch with its samples split over the orderings.

    Returns (loss sum, (per-ordering sums, channels after the step in row order))."""
    k = len(tcfg.orderings)
    b = batch["past_states"].shape[0]
    if b % k:
        raise ValueError(f"microbatch of {b} samples does not split over {k} orderings")
    k_perm, k_loss = jax.random.split(rng)
    frames = {key: v for key, v in batch.items() if key != "reset"}
    slices, perm = split_orderings({"frames": frames, "channel": channel}, k,
                                   k_perm if tcfg.shuffle_orderings else None)
    keys = jax.random.split(k_loss, k)
    sums, channels = {}, []
    for i, (o, sl) in enumerate(zip(tcfg.orderings, slices)):
        sums[o], ch = chain_loss(params, cfg, tcfg, sl["frames"], sl["channel"], o, keys[i])
        channels.append(ch)
    total = sum(s["loss"] for s in sums.values())
    return total, (sums, merge_orderings(channels, perm))


def step_metrics(sums: dict, tcfg: TrainConfig) -> dict:
    """Per-sample means from the per-ordering loss sums of a whole step."""
    def mean(orderings, part):
        num = sum(sums[o][part] for o in orderings)
        den = sum(sums[o]["weight"] for o in orderings)
        return num / jnp.maximum(den, 1.0) if orderings else jnp.zeros((), jnp.float32)

    metrics = {f"loss/{o}": mean([o], "loss") for o in tcfg.orderings}
    metrics["loss"] = mean(list(tcfg.orderings), "loss")
    metrics["loss_ar"] = mean([o for o in tcfg.orderings if o != "action_only"], "loss_ar")
    metrics["loss_fm"] = mean([o for o in tcfg.orderings if o != "vqa_only"], "loss_fm")
    metrics["frames"] = sum(sums[o]["weight"] for o in tcfg.orderings)
    return metrics


# ------------------------------------------------------------------------------------------------ the step
def make_train_step(cfg: ModelConfig, tcfg: TrainConfig, abstract_params, mesh: Mesh | None = None,
                    grad_shardings=None):
    """Build the pure ``train_step(state, batch, rng) -> (state, metrics)``. ``grad_shardings`` pins the
    gradients (and the fp32 accumulator of gradient accumulation) to the optimizer's shardings
    (:func:`mindvla_jax.train.state.grad_shardings`), so they are reduce-scattered rather than held whole on
    every device."""
    opt = S.make_optimizer(cfg, tcfg, abstract_params)

    def pin(tree):
        if grad_shardings is None:
            return tree
        return jax.tree.map(jax.lax.with_sharding_constraint, tree, grad_shardings)

    schedule = S.lr_schedule(tcfg)
    trainable = M.trainable_mask(cfg, abstract_params)
    m = tcfg.microbatches
    grad_fn = jax.value_and_grad(lambda p, bt, ch, r: batch_loss(p, cfg, tcfg, bt, ch, r), has_aux=True)

    def train_step(state, batch, rng):
        with use_mesh(mesh):
            params = state["params"]
            channel = mem.reset(mem.from_state(state["stream"]), batch["reset"])
            if m == 1:
                (_, (sums, channel)), grads = grad_fn(params, batch, channel, rng)
                grads = pin(jax.tree.map(lambda g: g.astype(jnp.float32), grads))
            else:
                def split(x):  # sample i -> microbatch i % m: each device keeps its own rows
                    y = jnp.swapaxes(x.reshape((x.shape[0] // m, m) + x.shape[1:]), 0, 1)
                    return constrain(y, (None, "batch") + (None,) * (y.ndim - 2))

                def unsplit(y):
                    return jnp.swapaxes(y, 0, 1).reshape((-1,) + y.shape[2:])

                micro = jax.tree.map(split, (batch, channel))
                zeros = pin(jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), params))

                def body(acc, xs):
                    (mb, ch), key = xs
                    (_, (sums, ch)), g = grad_fn(params, mb, ch, key)
                    return pin(jax.tree.map(lambda a, x: a + x.astype(jnp.float32), acc, pin(g))), (sums, ch)

                grads, (sums, channel) = jax.lax.scan(body, zeros, (micro, jax.random.split(rng, m)))
                sums = jax.tree.map(jnp.sum, sums)
                channel = jax.tree.map(unsplit, channel)
            metrics = step_metrics(sums, tcfg)
            # The loss sums' gradient over the step's total weight: the gradient of the per-sample mean.
            norm = jnp.maximum(metrics["frames"], 1.0)
            grads = jax.tree.map(lambda g, p: (g / norm).astype(p.dtype), grads, params)
            train_grads = jax.tree.map(lambda g, t: g if t else jnp.zeros_like(g), grads, trainable)
            metrics["grad_norm"] = optax.tree.norm(train_grads)
            metrics["lr"] = schedule(state["step"])
            updates, opt_state = opt.update(grads, state["opt_state"], params)
            metrics["update_norm"] = optax.tree.norm(updates)
            finite = (jnp.isfinite(metrics["loss"]) & jnp.isfinite(metrics["grad_norm"])
                      & jnp.isfinite(metrics["update_norm"]))
            nonfinite = state["nonfinite"]
            apply = finite & (nonfinite["count"] == 0) if tcfg.on_nonfinite == "stop" else finite
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(apply, a, b), new, old)
            new_params = keep(optax.apply_updates(params, updates), params)
            opt_state = keep(opt_state, state["opt_state"])
            bad = (~finite).astype(jnp.int32)
            nonfinite = {"count": nonfinite["count"] + bad,
                         "first": jnp.where((nonfinite["first"] < 0) & ~finite, state["step"] + 1,
                                            nonfinite["first"])}
            metrics["nonfinite_steps"] = nonfinite["count"]
            metrics["update_applied"] = apply.astype(jnp.float32)
            new_state = {"step": state["step"] + 1, "params": new_params, "opt_state": opt_state,
                         "rng": state["rng"], "stream": mem.to_state(jax.lax.stop_gradient(channel)),
                         "nonfinite": nonfinite}
        return new_state, metrics

    return train_step


def batch_sharding(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P(BATCH_AXES))


def check_batch_divisible(tcfg: TrainConfig, mesh: Mesh) -> None:
    """Every device must hold whole ordering groups of every microbatch (else the ordering slices would be
    resharded, or computed on a fraction of the devices)."""
    n = int(np.prod([mesh.shape[a] for a in BATCH_AXES]))
    k = len(tcfg.orderings)
    if tcfg.batch_size % (n * tcfg.microbatches * k):
        raise ValueError(f"batch_size={tcfg.batch_size} must be divisible by microbatches={tcfg.microbatches} x "
                         f"orderings={k} x the batch-parallel devices (data x fsdp = {n}), i.e. by "
                         f"{n * tcfg.microbatches * k}")


def jit_train_step(cfg: ModelConfig, tcfg: TrainConfig, mesh: Mesh, shardings, abstract_params):
    """``train_step`` jitted over ``mesh`` with explicit in/out shardings; the state is donated."""
    check_batch_divisible(tcfg, mesh)
    rep = NamedSharding(mesh, P())
    step = make_train_step(cfg, tcfg, abstract_params, mesh, S.grad_shardings(cfg, mesh, abstract_params))
    return jax.jit(step, in_shardings=(shardings, batch_sharding(mesh), rep), out_shardings=(shardings, rep),
                   donate_argnums=(0,))


def step_rng(base_rng, step: int) -> np.ndarray:
    """The rng of step ``step``: a pure function of the state's key and the step (exact resume)."""
    return np.asarray(jax.random.fold_in(jnp.asarray(np.asarray(base_rng)), step))


def tokens_per_step(cfg: ModelConfig, tcfg: TrainConfig) -> int:
    """Backbone tokens processed by one optimizer step (for the tokens/s readout)."""
    per = sum(n * tokens.build_layout(cfg, o).length for o, n in zip(tcfg.orderings, tcfg.ordering_sizes()))
    return per * tcfg.frames_per_step * tcfg.microbatches
