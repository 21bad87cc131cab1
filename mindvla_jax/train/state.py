"""The train state, its optimizer and its shardings.

The state is a plain dict pytree ``{"step", "params", "opt_state", "rng", "stream", "nonfinite"}``: ``params`` are the fp32
master weights (``cfg.param_dtype``; the step casts them to ``cfg.dtype`` for compute), ``rng`` a raw uint32
key from which every step's randomness is folded in (so a resumed run draws exactly the same numbers), and
``stream`` the memory channel every batch row carries from one window of its sequence to the next
(:func:`mindvla_jax.memory.to_state` form, ``[B, ...]`` sharded like the batch rows). The channel is part
of the checkpoint, so a resumed run continues every row's stream where it stopped. ``nonfinite`` counts the
steps whose update the non-finite guard refused (``count``) and names the first (``first``, -1 if none).

Optimizer (paper appendix "Implementation details"): AdamW (lr 1e-4, weight decay 0.1, betas 0.9 / 0.999) under
linear warmup then cosine annealing to ``min_lr_ratio`` x peak. Gradient clipping at global norm
``clip_norm`` (1.0) is ours: the paper states no clipping for supervised training (its only clip, 0.3, is in
RL); 1.0 is the Hugging Face Trainer's default, which a DeepSpeed run through it would have used.
Weight decay applies to matrices and embeddings only (norm scales and biases are not decayed), the usual
choice that the paper does not contradict. Leaves outside :func:`model.trainable_mask` (the frozen ViT of
the vision tower -- its merger trains, as in the paper -- and the dataset statistics) go through
``optax.set_to_zero`` inside ``optax.multi_transform``, so they carry no optimizer state at all.

Shape-first initialisation: :func:`abstract_state` is ``jax.eval_shape`` of :func:`init_state`;
:func:`state_shardings` derives NamedShardings from the parameters' logical axes (optimizer moments follow
their parameters through ``optax.tree_map_params``), and :func:`create_state` jits the initialiser with those
``out_shardings`` so no device ever holds an unsharded copy.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh, NamedSharding, PartitionSpec as P

from mindvla_jax import memory as mem
from mindvla_jax import nn
from mindvla_jax import streaming
from mindvla_jax.config import ModelConfig
from mindvla_jax.model import action as act
from mindvla_jax.model import model as M
from mindvla_jax.sharding import tree_shardings
from mindvla_jax.train.config import TrainConfig


# --------------------------------------------------------------------------------------------- optimizer
def lr_schedule(tcfg: TrainConfig):
    """Linear warmup from peak/warmup to the peak over ``warmup_steps``, then cosine to min_lr_ratio x peak."""
    peak, warm, total = tcfg.lr, tcfg.warmup_steps, tcfg.steps
    floor = tcfg.min_lr_ratio * peak

    def schedule(step):
        step = jnp.asarray(step, jnp.float32)
        warmup = peak * jnp.minimum(step + 1.0, max(warm, 1)) / max(warm, 1)
        frac = jnp.clip((step - warm) / max(total - warm, 1), 0.0, 1.0)
        cosine = floor + 0.5 * (peak - floor) * (1.0 + jnp.cos(jnp.pi * frac))
        return jnp.where(step < warm, warmup, cosine)

    return schedule


def _decay_mask(params):
    return jax.tree.map(lambda x: x.ndim >= 2, params)


def make_optimizer(cfg: ModelConfig, tcfg: TrainConfig, params_like) -> optax.GradientTransformation:
    """Clip + AdamW on the trainable leaves, nothing (and no state) on the others."""
    adamw = optax.chain(
        optax.clip_by_global_norm(tcfg.clip_norm),
        optax.adamw(lr_schedule(tcfg), b1=tcfg.b1, b2=tcfg.b2, eps=tcfg.eps, weight_decay=tcfg.weight_decay,
                    mask=_decay_mask),
    )
    labels = jax.tree.map(lambda t: "train" if t else "frozen", M.trainable_mask(cfg, params_like))
    return optax.multi_transform({"train": adamw, "frozen": optax.set_to_zero()}, labels)


# ------------------------------------------------------------------------------------------------- state
def init_params(key, cfg: ModelConfig):
    params, axes = streaming.init_params(key, cfg)
    dt = nn.DTYPES[cfg.param_dtype]
    return jax.tree.map(lambda x: x.astype(dt) if jnp.issubdtype(x.dtype, jnp.floating) else x, params), axes


def param_axes(cfg: ModelConfig):
    """Logical axes of the parameter tree (computed abstractly: nothing is allocated)."""
    box = {}

    def f(key):
        p, a = init_params(key, cfg)
        box["axes"] = a
        return p

    jax.eval_shape(f, jax.random.PRNGKey(0))
    return box["axes"]


def init_state(cfg: ModelConfig, tcfg: TrainConfig, key):
    params, _ = init_params(key, cfg)
    opt = make_optimizer(cfg, tcfg, params)
    return {"step": jnp.zeros((), jnp.int32), "params": params, "opt_state": opt.init(params),
            "rng": jax.random.fold_in(key, 1),
            "stream": mem.to_state(mem.empty_channel(cfg, tcfg.batch_size)),
            "nonfinite": {"count": jnp.zeros((), jnp.int32), "first": jnp.full((), -1, jnp.int32)}}


def abstract_state(cfg: ModelConfig, tcfg: TrainConfig):
    return jax.eval_shape(lambda k: init_state(cfg, tcfg, k), jax.random.PRNGKey(tcfg.seed))


def grad_shardings(cfg: ModelConfig, mesh: Mesh, abstract_params):
    """Shardings of the gradients and of the Adam moments: the logical axes with ``embed`` over ``fsdp`` (and
    heads / FFN over ``tensor``), in both sharding modes."""
    return tree_shardings(mesh, param_axes(cfg), abstract_params)


def state_shardings(cfg: ModelConfig, tcfg: TrainConfig, mesh: Mesh, abstract=None):
    """NamedShardings of the whole state: the optimizer moments from the logical axes (``embed`` over
    ``fsdp``...); the parameters the same in ``fsdp`` mode, replicated over ``fsdp`` (tensor sharding kept) in
    ``zero2`` mode; every other leaf (step, counts, rng) replicated."""
    abstract = abstract_state(cfg, tcfg) if abstract is None else abstract
    axes = param_axes(cfg)
    sharded = tree_shardings(mesh, axes, abstract["params"])
    p_sh = sharded if tcfg.sharding == "fsdp" else tree_shardings(mesh, axes, abstract["params"],
                                                                   replicate=("fsdp",))
    rep = NamedSharding(mesh, P())
    o_sh = _follow_params(abstract["opt_state"], abstract["params"], sharded, rep)
    rows = NamedSharding(mesh, P(("data", "fsdp")))  # the carried channels follow their batch rows
    stream = jax.tree.map(lambda _: rows, abstract["stream"])
    return {"step": rep, "params": p_sh, "opt_state": o_sh, "rng": rep, "stream": stream,
            "nonfinite": jax.tree.map(lambda _: rep, abstract["nonfinite"])}


def _dict_keys(path) -> tuple[str, ...]:
    return tuple(str(k.key) for k in path if isinstance(k, jax.tree_util.DictKey))


def _follow_params(opt_state, params, param_shardings, default):
    """Shardings of an optimizer state: a leaf whose trailing dict keys name a parameter of the same shape
    (Adam's ``mu`` / ``nu``) takes that parameter's sharding; anything else (counts) gets ``default``."""
    by_path = {}
    for (path, p), (_, sh) in zip(jax.tree_util.tree_leaves_with_path(params),
                                  jax.tree_util.tree_leaves_with_path(param_shardings)):
        by_path[_dict_keys(path)] = (tuple(p.shape), sh)

    def pick(path, leaf):
        keys = _dict_keys(path)
        for i in range(len(keys)):
            hit = by_path.get(keys[i:])
            if hit is not None and hit[0] == tuple(leaf.shape):
                return hit[1]
        return default

    return jax.tree_util.tree_map_with_path(pick, opt_state)


def with_shardings(abstract, shardings):
    """Attach shardings to an abstract tree (ShapeDtypeStructs), e.g. as a restore target."""
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract, shardings)


def create_state(cfg: ModelConfig, tcfg: TrainConfig, mesh: Mesh, shardings=None):
    shardings = state_shardings(cfg, tcfg, mesh) if shardings is None else shardings
    init = jax.jit(lambda k: init_state(cfg, tcfg, k), out_shardings=shardings)
    return init(jax.random.PRNGKey(tcfg.seed))


# ------------------------------------------------------------------------------------ action statistics
def window_actions(wb) -> tuple[np.ndarray, np.ndarray | None]:
    """The frames of one window batch that have a future and their raw 20 x 6 action, exactly as the loss
    builds its targets: ``keep`` [B, W] (``has_future`` and ``valid``) and the action [n, 20, 6] (float64) of
    the kept frames in row-major order, None when no frame is kept. Inputs: ``future_xy`` [B, W, 20, 2],
    ``past_states`` [B, W, 16, 6], and the logged ``future_vel`` [B, W, 20, 2] / ``has_future_vel`` [B, W]
    where the batch has them."""
    fut = np.asarray(wb["future_xy"], np.float32)
    keep = np.asarray(wb.get("has_future", np.ones(fut.shape[:2], bool)), bool)
    keep = keep & np.asarray(wb.get("valid", np.ones(fut.shape[:2], bool)), bool)
    if not keep.any():
        return keep, None
    vel = has_vel = None
    if wb.get("future_vel") is not None:
        vel = jnp.asarray(np.asarray(wb["future_vel"], np.float32)[keep])
        has_vel = np.asarray(wb.get("has_future_vel", np.ones(keep.shape, bool)), bool)[keep]
    past = np.asarray(wb["past_states"], np.float32)[keep]
    return keep, np.asarray(act.action_targets(jnp.asarray(fut[keep]), jnp.asarray(past), vel, has_vel), np.float64)


def action_moments(windows) -> np.ndarray:
    """Sufficient statistics ``[count, sum(6), sum of squares(6)]`` (float64) of the raw 20 x 6 action over
    the frames of ``windows`` that have a future (:func:`window_actions`). Moments from several processes
    simply add up."""
    out = np.zeros(13)
    for wb in windows:
        _, a = window_actions(wb)
        if a is None:
            continue
        a = a.reshape(-1, 6)
        out[0] += a.shape[0]
        out[1:7] += a.sum(0)
        out[7:13] += (a * a).sum(0)
    return out


def prototype_moments(windows, cfg) -> tuple[np.ndarray, np.ndarray]:
    """Per intent row: the sum of the raw 20 x 6 action [rows, 20, 6] and the frame count [rows] over the frames
    of ``windows`` that have a future (:func:`window_actions`). A frame adds to its WOD row (``intent``)
    and, where it has a MindLabel label (``intent20`` >= 0), to its MindLabel row; an unknown intent adds
    nowhere, so the unconditional row stays empty. Sums from several processes simply add up."""
    rows = act.num_rows(cfg)
    sums, counts = np.zeros((rows, cfg.action.horizon, 6)), np.zeros(rows)
    for wb in windows:
        keep, a = window_actions(wb)
        if a is None:
            continue
        labels = [np.asarray(act.wod_rows(cfg, np.asarray(wb["intent"])[keep]))]
        if cfg.action.mindlabel_intents and "intent20" in wb:
            labels.append(np.asarray(act.mindlabel_rows(cfg, np.asarray(wb["intent20"])[keep])))
        for r in labels:
            has = r != act.uncond_row(cfg)
            np.add.at(sums, r[has], a[has])
            np.add.at(counts, r[has], 1.0)
    return sums, counts


def action_statistics(moments: np.ndarray, min_std: float = 1e-3) -> dict[str, np.ndarray]:
    """Per-channel mean / std from :func:`action_moments` (std floored at ``min_std``)."""
    n = moments[0]
    if n == 0:
        raise ValueError("action statistics: no training frame with a future trajectory was found")
    mean = moments[1:7] / n
    std = np.sqrt(np.maximum(moments[7:13] / n - mean * mean, 0.0))
    return {"mean": mean.astype(np.float32), "std": np.maximum(std, min_std).astype(np.float32)}


def set_action_stats(state, stats: dict[str, np.ndarray], shardings):
    """Put the statistics into ``params["action_stats"]`` (replicated), keeping everything else."""
    params = dict(state["params"])
    missing = set(params["action_stats"]) - set(stats)
    if missing:
        raise ValueError(f"action statistics: missing {sorted(missing)} (the config's action_stats has "
                         f"{sorted(params['action_stats'])})")
    params["action_stats"] = {k: host_to_global(np.asarray(stats[k], params["action_stats"][k].dtype),
                                                shardings["params"]["action_stats"][k])
                              for k in params["action_stats"]}
    return {**state, "params": params}


def host_to_global(x: np.ndarray, sharding):
    """A global array from a host value that every process holds identically (safe on many hosts)."""
    x = np.asarray(x)
    return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])
