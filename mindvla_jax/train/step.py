"""The train step: ONE pure function ``train_step(state, batch, rng) -> (state, metrics)``.

A batch holds B windows of ``tcfg.frames_per_step`` consecutive frames (``[B, F, ...]``) plus ``reset`` [B];
row r of every batch continues row r's sequence (:class:`mindvla_jax.data.streams.StreamSchedule`). Within a
step:

1. Carried state. Row r starts from the memory channel it ended the previous step with
   (``state["stream"]``), emptied where ``reset`` says the row begins a new sequence. The carried channel
   enters the step as data: gradients never cross a step boundary (truncated backpropagation through time).
2. Cells. With k orderings and m microbatches, rows are taken in groups of k neighbours (group g = rows
   [g k, g k + k)); each group sends one row to every ordering (a random permutation inside the group, drawn
   from the step's rng, when ``shuffle_orderings`` is on, so every sample meets every ordering over training)
   and group g goes to microbatch g mod m (:func:`to_cells`). Each (microbatch, ordering) cell is a static
   slice with its own token layout. The assignment of a row depends on neither m nor the device count, and
   every device keeps its own rows in every cell (the reshapes split only local axes).
3. Randomness. Every row and frame has its own key (``fold_in`` of the step's key by global row, then
   frame), carried with the frames as ``rng``: a sample's noise, time and intent dropout are the same in
   whichever cell or device computes it.
4. Streaming. Each cell's frames are cut into ``tcfg.chain_windows`` windows of ``tcfg.window`` frames,
   each scanned frame by frame through the memory (:func:`mindvla_jax.streaming.window_loss`: read -> frame
   forward -> write). Between the windows of a chain the channel is passed on with its gradient
   (``truncate_bptt=False``: the chain is one window of ``chain x window`` frames) or through
   ``stop_gradient`` (``truncate_bptt=True``).
5. Loss. L = L_AR + L_FM, where L_AR is the cross-entropy summed over every answer token of the step and
   L_FM the flow-matching loss summed over every sample with a future, each divided by its count over the
   whole step (:func:`mindvla_jax.model.model.loss_counts`, known before any forward pass). Padding frames
   count for nothing. The loss of a microbatch is its share of that one mean, so the accumulated gradient
   is the big batch's gradient exactly, for any m (tests/test_train.py).
6. Gradient accumulation. ``tcfg.microbatches`` > 1 scans the microbatches and sums their gradients in
   fp32 (pinned to the optimizer's sharding: reduce-scattered, never held whole).
7. Non-finite guard. The update is applied only if the loss, the gradient norm and the update norm are all
   finite; otherwise parameters and optimizer state stay as they were and ``state["nonfinite"]`` counts the
   step (``count``; ``first``: the first such step). With ``tcfg.on_nonfinite="stop"`` a bad step also
   freezes every later update, so the host (which looks only at log and checkpoint steps, never per step)
   finds the state exactly as it was before the first bad step and never saves a bad update; with
   ``"skip"`` training goes on and the count is logged.
8. Update. Clip + AdamW on the trainable leaves (:mod:`mindvla_jax.train.state`); the new channels are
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
SUM_KEYS = streaming.SUM_KEYS


# --------------------------------------------------------------------------------------------- one slice
def chain_loss(params, cfg: ModelConfig, tcfg: TrainConfig, frames: dict, channel: mem.MemoryChannel,
               ordering: str):
    """Loss sums of ``frames`` ([G, chain x W, ...], with per-row keys ``rng``) under one ordering, from
    ``channel``; returns (sums, final channel). A chain of two untruncated windows of W frames is exactly one
    window of 2W frames."""
    c, w = tcfg.chain_windows, tcfg.window
    if c == 1:
        return streaming.window_loss(params, cfg, frames, channel, ordering)
    b = frames["valid"].shape[0]
    chunks = jax.tree.map(lambda x: jnp.swapaxes(x.reshape((b, c, w) + x.shape[2:]), 0, 1), frames)
    zero = {k: jnp.zeros((), jnp.float32) for k in SUM_KEYS}

    def body(carry, window):
        ch, acc = carry
        sums, ch = streaming.window_loss(params, cfg, window, ch, ordering)
        if tcfg.truncate_bptt:
            ch = jax.lax.stop_gradient(ch)
        return (ch, {k: acc[k] + sums[k] for k in SUM_KEYS}), None

    (channel, sums), _ = jax.lax.scan(body, (channel, zero), chunks)
    return sums, channel


def to_cells(tree, k: int, m: int, perm=None):
    """``[B, ...]`` arrays (frames and channels) to ``[m, k, B / (k m), ...]`` cells: group g = rows
    [g k, g k + k) sends its row ``perm[g, j]`` (row j without ``perm``) to ordering j, and goes to
    microbatch g mod m. Axis 2 keeps the rows' device order, so every device holds its own rows of every
    cell; :func:`from_cells` inverts it."""
    def f(x):
        b = x.shape[0]
        g = x.reshape((b // k, k) + x.shape[1:])
        if perm is not None:
            g = jnp.take_along_axis(g, perm.reshape(perm.shape + (1,) * (g.ndim - 2)), axis=1)
        g = g.reshape((b // (k * m), m, k) + x.shape[1:])
        g = constrain(g, ("batch",) + (None,) * (g.ndim - 1))
        return jnp.moveaxis(jnp.moveaxis(g, 1, 0), 2, 1)
    return jax.tree.map(f, tree)


def from_cells(tree, perm=None):
    """Inverse of :func:`to_cells`: ``[m, k, G, ...]`` back to ``[B, ...]`` in row order."""
    def f(y):
        m, k, g = y.shape[:3]
        x = jnp.moveaxis(jnp.moveaxis(y, 1, 2), 0, 1).reshape((g * m, k) + y.shape[3:])
        if perm is not None:
            inv = jnp.argsort(perm, axis=1)
            x = jnp.take_along_axis(x, inv.reshape(inv.shape + (1,) * (x.ndim - 2)), axis=1)
        return x.reshape((g * m * k,) + y.shape[3:])
    return jax.tree.map(f, tree)


def frame_keys(rng, b: int, f: int):
    """[B, F] raw keys: ``fold_in(fold_in(rng, row), frame)``, a pure function of the global row and frame."""
    rows = jax.vmap(lambda i: jax.random.fold_in(rng, i))(jnp.arange(b))
    return jax.vmap(lambda r: jax.vmap(lambda j: jax.random.fold_in(r, j))(jnp.arange(f)))(rows)


def cell_loss(params, cfg: ModelConfig, tcfg: TrainConfig, cell, scale):
    """One microbatch: ``cell`` {"frames", "channel"} with a leading ordering axis [k, G, ...]. ``scale`` =
    (1 / answer tokens, 1 / action samples) of the WHOLE step. Returns (this microbatch's share of the step's
    loss, (per-ordering sums, channels [k, G, ...]))."""
    sums, channels = {}, []
    for j, o in enumerate(tcfg.orderings):
        sl = jax.tree.map(lambda x: x[j], cell)
        sums[o], ch = chain_loss(params, cfg, tcfg, sl["frames"], sl["channel"], o)
        channels.append(ch)
    total = sum(s["ar_sum"] * scale[0] + s["fm_sum"] * scale[1] for s in sums.values())
    return total, (sums, jax.tree.map(lambda *xs: jnp.stack(xs), *channels))


def step_metrics(sums: dict, tcfg: TrainConfig) -> dict:
    """The step's loss and parts (means over the step's answer tokens and action samples) and each
    ordering's own, from the per-ordering sums of the whole step."""
    def mean(orderings):
        tot = {k: sum(sums[o][k] for o in orderings) for k in SUM_KEYS}
        ar = tot["ar_sum"] / jnp.maximum(tot["ar_count"], 1.0)
        fm = tot["fm_sum"] / jnp.maximum(tot["fm_count"], 1.0)
        return ar + fm, ar, fm

    metrics = {f"loss/{o}": mean([o])[0] for o in tcfg.orderings}
    metrics["loss"], metrics["loss_ar"], metrics["loss_fm"] = mean(list(tcfg.orderings))
    metrics["answer_tokens"] = sum(sums[o]["ar_count"] for o in tcfg.orderings)
    metrics["action_samples"] = sum(sums[o]["fm_count"] for o in tcfg.orderings)
    return metrics


# ------------------------------------------------------------------------------------------------ the step
def make_grad_fn(cfg: ModelConfig, tcfg: TrainConfig, grad_shardings=None):
    """``grads(params, batch, channel, rng) -> (grads fp32, per-ordering sums, channels)``: steps 2-6 of the
    module docstring, the gradient of the step's one mean loss over every microbatch. ``grad_shardings`` pins
    the gradients and the fp32 accumulator (:func:`mindvla_jax.train.state.grad_shardings`), so they are
    reduce-scattered rather than held whole on every device."""
    k, m = len(tcfg.orderings), tcfg.microbatches
    grad_fn = jax.value_and_grad(lambda p, cell, scale: cell_loss(p, cfg, tcfg, cell, scale), has_aux=True)

    def pin(tree):
        if grad_shardings is None:
            return tree
        return jax.tree.map(jax.lax.with_sharding_constraint, tree, grad_shardings)

    def grads_of(params, batch, channel, rng):
        b, f = batch["valid"].shape
        k_perm, k_noise = jax.random.split(rng)
        perm = None
        if tcfg.shuffle_orderings and k > 1:
            perm = jnp.argsort(jax.random.uniform(k_perm, (b // k, k)), axis=1)
        frames = {key: v for key, v in batch.items() if key != "reset"}
        frames["rng"] = frame_keys(k_noise, b, f)
        cells = to_cells({"frames": frames, "channel": channel}, k, m, perm)
        counts = [M.loss_counts(cfg, jax.tree.map(lambda x: x[:, j], cells["frames"]), o)
                  for j, o in enumerate(tcfg.orderings)]
        scale = (1.0 / jnp.maximum(sum(c[0] for c in counts), 1.0),
                 1.0 / jnp.maximum(sum(c[1] for c in counts), 1.0))
        zeros = pin(jax.tree.map(lambda p: jnp.zeros(p.shape, jnp.float32), params))

        def body(acc, cell):
            (_, (sums, ch)), g = grad_fn(params, cell, scale)
            return pin(jax.tree.map(lambda a, x: a + x.astype(jnp.float32), acc, pin(g))), (sums, ch)

        if m == 1:  # no loop (and no zero accumulator) for a single microbatch
            grads, (sums, chans) = body(zeros, jax.tree.map(lambda x: x[0], cells))
            chans = jax.tree.map(lambda x: x[None], chans)
        else:
            grads, (sums, chans) = jax.lax.scan(body, zeros, cells)
            sums = jax.tree.map(jnp.sum, sums)
        return grads, sums, from_cells(chans, perm)

    return grads_of


def make_train_step(cfg: ModelConfig, tcfg: TrainConfig, abstract_params, mesh: Mesh | None = None,
                    grad_shardings=None):
    """Build the pure ``train_step(state, batch, rng) -> (state, metrics)`` (see the module docstring)."""
    opt = S.make_optimizer(cfg, tcfg, abstract_params)
    schedule = S.lr_schedule(tcfg)
    trainable = M.trainable_mask(cfg, abstract_params)
    grads_of = make_grad_fn(cfg, tcfg, grad_shardings)

    def train_step(state, batch, rng):
        with use_mesh(mesh):
            params = state["params"]
            channel = mem.reset(mem.from_state(state["stream"]), batch["reset"])
            grads, sums, channel = grads_of(params, batch, channel, rng)
            metrics = step_metrics(sums, tcfg)
            metrics["frames"] = jnp.sum(batch["valid"].astype(jnp.float32))
            grads = jax.tree.map(lambda g, p: g.astype(p.dtype), grads, params)
            train_grads = jax.tree.map(lambda g, t: g if t else jnp.zeros_like(g), grads, trainable)
            metrics["grad_norm"] = optax.tree.norm(train_grads)
            metrics["lr"] = schedule(state["step"])
            updates, opt_state = opt.update(grads, state["opt_state"], params)
            metrics["update_norm"] = optax.tree.norm(updates)
            finite = (jnp.isfinite(metrics["loss"]) & jnp.isfinite(metrics["grad_norm"])
                      & jnp.isfinite(metrics["update_norm"]))
            nonfinite = state["nonfinite"]
            apply = finite & (nonfinite["count"] == 0) if tcfg.on_nonfinite == "stop" else finite
            keep = lambda new, old: jax.tree.map(lambda a, b: jnp.where(apply, a, b), new, old)  # noqa: E731
            new_params = keep(optax.apply_updates(params, updates), params)
            opt_state = keep(opt_state, state["opt_state"])
            nonfinite = {"count": nonfinite["count"] + (~finite).astype(jnp.int32),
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
    """Backbone tokens processed by one optimizer step (for the tokens/s readout); 0 for the ego-only planner,
    which runs no backbone."""
    if cfg.planner == "ego_mlp":
        return 0
    per = sum(n * tokens.build_layout(cfg, o).length for o, n in zip(tcfg.orderings, tcfg.ordering_sizes()))
    return per * tcfg.frames_per_step * tcfg.microbatches
