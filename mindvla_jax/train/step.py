"""The train step: ONE pure function ``train_step(state, batch, rng) -> (state, metrics)``.

A batch holds B windows of W consecutive frames (``[B, W, ...]``). Within a step:

1. Orderings. The batch is split into one static slice per ordering of ``tcfg.orderings`` (each slice is its
   own token layout, so shapes stay static); when ``shuffle_orderings`` is on, a random permutation of the
   samples (drawn from the step's rng) decides which samples land in which slice, so every sample sees every
   ordering over training.
2. Streaming. Each window is scanned frame by frame through the streaming memory
   (:func:`mindvla_jax.memory.scan_frames`: read -> frame forward -> write, gradients through the channel).
   Without the memory package (or with the memory disabled) the scan runs with zero memory tokens.
   Padding frames (``valid`` False) contribute no loss.
3. Loss. Per slice, the per-frame losses L = L_AR + L_FM are averaged over the frames weighted by their
   valid samples; slices are weighted by their number of samples.
4. Gradient accumulation. ``tcfg.microbatches`` > 1 reshapes the batch into microbatches (sample ``i``
   goes to microbatch ``i % m``, so every device keeps its own rows) and sums gradients in fp32 over a
   ``lax.scan``.
5. Update. Clip + AdamW on the trainable leaves (:mod:`mindvla_jax.train.state`).

:func:`jit_train_step` wraps it with in/out NamedShardings on a mesh: the state's from the logical axes,
the batch over ``("data", "fsdp")``, rng and metrics replicated; the state is donated.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mindvla_jax.config import ModelConfig
from mindvla_jax.model import model as M
from mindvla_jax.model import tokens
from mindvla_jax.sharding import constrain, use_mesh
from mindvla_jax.train import state as S
from mindvla_jax.train.config import TrainConfig

BATCH_AXES = ("data", "fsdp")


# --------------------------------------------------------------------------------------------- one window
def _frame_inputs(frame):
    """Fold frame validity into the loss masks: a padding frame has no answer tokens and no future."""
    v = frame["valid"]
    out = dict(frame)
    out["answer_mask"] = frame["answer_mask"] & v[:, None]
    out["has_future"] = frame["has_future"] & v
    return out


def _zero_memory(cfg: ModelConfig, b: int):
    n = tokens.memory_len(cfg)
    return jnp.zeros((b, n, cfg.hidden), jnp.float32) if n else None


def window_loss(params, cfg: ModelConfig, window, ordering: str, rng):
    """Mean loss of ``window`` ([B, W, ...]) under one ordering, and its parts (fp32 scalars)."""
    b = window["past_states"].shape[0]

    def frame_fn(memory_tokens, frame, key):
        loss, aux = M.frame_loss(params, cfg, _frame_inputs(frame), memory_tokens, ordering, key, train=True)
        return {"loss": loss, "loss_ar": aux["loss_ar"], "loss_fm": aux["loss_fm"], "hidden": aux["hidden"],
                "hidden_valid": aux["hidden_valid"] & frame["valid"][:, None],
                "weight": jnp.sum(frame["valid"].astype(jnp.float32))}

    if S.use_memory(cfg):
        from mindvla_jax.memory import empty_channel, scan_frames
        channel0 = empty_channel(cfg, b)
        _, outs = scan_frames(params["memory"], cfg, channel0, window, frame_fn, rng)
        outs = {k: outs[k] for k in ("loss", "loss_ar", "loss_fm", "weight")}
    else:
        frames = jax.tree.map(lambda x: jnp.swapaxes(x, 0, 1), window)  # [W, B, ...]
        keys = jax.random.split(rng, frames["valid"].shape[0])
        mem = _zero_memory(cfg, b)

        def body(_, xs):
            frame, key = xs
            out = frame_fn(mem, frame, key)
            return None, {k: out[k] for k in ("loss", "loss_ar", "loss_fm", "weight")}

        _, outs = jax.lax.scan(body, None, (frames, keys))
    w = outs["weight"]
    norm = jnp.maximum(jnp.sum(w), 1.0)
    return {k: jnp.sum(outs[k] * w) / norm for k in ("loss", "loss_ar", "loss_fm")}


def split_orderings(batch, k: int, rng=None):
    """Split a batch of ``b`` samples into ``k`` ordering slices of ``b / k`` samples each.

    Sample ``i`` belongs to group ``i // k``; each group of ``k`` neighbouring samples (which live on the same
    device when every device holds a multiple of ``k`` samples) sends one sample to every ordering. With
    ``rng`` the assignment inside each group is a random permutation, so every sample meets every ordering
    over training; the shuffle is a gather along an unsharded axis, i.e. local to each device.
    Returns a list of ``k`` batches ``[b / k, ...]``."""
    b = batch["past_states"].shape[0]
    groups = jax.tree.map(lambda x: x.reshape((b // k, k) + x.shape[1:]), batch)
    if rng is not None and k > 1:
        perm = jnp.argsort(jax.random.uniform(rng, (b // k, k)), axis=1)
        groups = jax.tree.map(
            lambda x: jnp.take_along_axis(x, perm.reshape(perm.shape + (1,) * (x.ndim - 2)), axis=1), groups)
    groups = jax.tree.map(lambda x: constrain(x, ("batch",) + (None,) * (x.ndim - 1)), groups)
    return [jax.tree.map(lambda x: x[:, j], groups) for j in range(k)]


def batch_loss(params, cfg: ModelConfig, tcfg: TrainConfig, batch, rng):
    """Loss of a (micro)batch with its samples split over the orderings. Returns (loss, metrics)."""
    b = batch["past_states"].shape[0]
    k = len(tcfg.orderings)
    if b % k:
        raise ValueError(f"microbatch of {b} samples does not split over {k} orderings")
    k_perm, k_loss = jax.random.split(rng)
    slices = split_orderings(batch, k, k_perm if tcfg.shuffle_orderings else None)
    keys = jax.random.split(k_loss, k)
    outs = {o: window_loss(params, cfg, sl, o, keys[i]) for i, (o, sl) in enumerate(zip(tcfg.orderings, slices))}
    metrics = {f"loss/{o}": out["loss"] for o, out in outs.items()}
    metrics["loss"] = sum(out["loss"] for out in outs.values()) / k
    zero = jnp.zeros((), jnp.float32)
    ar = [out["loss_ar"] for o, out in outs.items() if o != "action_only"]
    fm = [out["loss_fm"] for o, out in outs.items() if o != "vqa_only"]
    metrics["loss_ar"] = sum(ar) / len(ar) if ar else zero
    metrics["loss_fm"] = sum(fm) / len(fm) if fm else zero
    return metrics["loss"], metrics


# ------------------------------------------------------------------------------------------------ the step
def make_train_step(cfg: ModelConfig, tcfg: TrainConfig, abstract_params, mesh: Mesh | None = None,
                    param_shardings=None):
    """Build the pure ``train_step(state, batch, rng) -> (state, metrics)``. ``param_shardings`` pins the
    gradients (and the fp32 accumulator of gradient accumulation) to the parameters' shardings, so they are
    reduce-scattered rather than held whole on every device."""
    opt = S.make_optimizer(cfg, tcfg, abstract_params)

    def pin(tree):
        if param_shardings is None:
            return tree
        return jax.tree.map(jax.lax.with_sharding_constraint, tree, param_shardings)

    schedule = S.lr_schedule(tcfg)
    trainable = M.trainable_mask(cfg, abstract_params)
    m = tcfg.microbatches
    grad_fn = jax.value_and_grad(lambda p, bt, r: batch_loss(p, cfg, tcfg, bt, r), has_aux=True)

    def train_step(state, batch, rng):
        with use_mesh(mesh):
            params = state["params"]
            if m == 1:
                (_, metrics), grads = grad_fn(params, batch, rng)
                grads = pin(grads)
            else:
                def split(x):  # sample i -> microbatch i % m: each device keeps its own rows
                    y = jnp.swapaxes(x.reshape((x.shape[0] // m, m) + x.shape[1:]), 0, 1)
                    return constrain(y, (None, "batch") + (None,) * (y.ndim - 2))

                micro = jax.tree.map(split, batch)
                zeros = pin(jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), params))

                def body(acc, xs):
                    mb, key = xs
                    (_, mets), g = grad_fn(params, mb, key)
                    return pin(jax.tree.map(lambda a, x: a + x.astype(jnp.float32), acc, pin(g))), mets

                grads, mets = jax.lax.scan(body, zeros, (micro, jax.random.split(rng, m)))
                grads = jax.tree.map(lambda g, p: (g / m).astype(p.dtype), grads, params)
                metrics = jax.tree.map(jnp.mean, mets)
            train_grads = jax.tree.map(lambda g, t: g if t else jnp.zeros_like(g), grads, trainable)
            metrics["grad_norm"] = optax.tree.norm(train_grads)
            metrics["lr"] = schedule(state["step"])
            updates, opt_state = opt.update(grads, state["opt_state"], params)
            new_params = optax.apply_updates(params, updates)
            new_state = {"step": state["step"] + 1, "params": new_params, "opt_state": opt_state,
                         "rng": state["rng"]}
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
    step = make_train_step(cfg, tcfg, abstract_params, mesh, shardings["params"])
    return jax.jit(step, in_shardings=(shardings, batch_sharding(mesh), rep), out_shardings=(shardings, rep),
                   donate_argnums=(0,))


def step_rng(base_rng, step: int) -> np.ndarray:
    """The rng of step ``step``: a pure function of the state's key and the step (exact resume)."""
    return np.asarray(jax.random.fold_in(jnp.asarray(np.asarray(base_rng)), step))


def tokens_per_step(cfg: ModelConfig, tcfg: TrainConfig) -> int:
    """Backbone tokens processed by one optimizer step (for the tokens/s readout)."""
    per = sum(n * tokens.build_layout(cfg, o).length for o, n in zip(tcfg.orderings, tcfg.ordering_sizes()))
    return per * tcfg.window * tcfg.microbatches
