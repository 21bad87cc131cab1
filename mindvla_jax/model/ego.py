"""The ego-only baseline planner (``ModelConfig.planner = "ego_mlp"``): what driving from the ego's past alone
achieves, the floor under the paper's title claim (docs/training.md "Baselines").

An MLP maps the 16 past ego states (x, y, vx, vy, ax, ay in the current ego frame, scaled by the state
encoder's fixed :data:`~mindvla_jax.model.action.STATE_SCALE`) to the 20 x 6 action, in the same normalised
representation the flow-matching head denoises (:func:`mindvla_jax.model.action.action_targets` and the
dataset statistics ``params["action_stats"]``), and the trajectory is read out the same way (denormalise,
integrate the delta channel). No vision, language, intent or memory.

Loss: L2 regression of the normalised action with the action head's per-channel weights (position 1.0,
velocity 0.5, acceleration 0.5), averaged over waypoints and channels per sample: the flow-matching loss with
the regression target x0 in place of the velocity target. Why regression and not flow matching: an ego-only
input cannot tell a left turn from a right one, so its best single prediction under ADE is the conditional
mean, which L2 regression estimates directly and deterministically (no sampling noise in a paired
comparison, one pass per frame); a flow head would sample among the modes the input cannot separate, a
weaker baseline for the trajectory metrics. The like-for-like flow version is the VA model
(``synth-tiny-va``): the real action head, with vision and memory.

The functions have the shapes of the model's own (:mod:`mindvla_jax.model.model`, :mod:`~.sampling`), so
:mod:`mindvla_jax.streaming` dispatches training and deployment on ``cfg.planner`` and the trainer, the
checkpoints and the evaluator are the model's. Parameter tree::

    {"ego": {"layer_0": ..., "layer_k": ...}, "action_stats": {"mean", "std"} (dataset statistics, never trained)}
"""

from __future__ import annotations

import jax.numpy as jnp

from mindvla_jax import nn
from mindvla_jax.config import ModelConfig
from mindvla_jax.model import action as act
from mindvla_jax.model import model as M


def init_boxed(key, cfg: ModelConfig) -> nn.Params:
    """Boxed parameters: the MLP ``16 x 6 -> ego.hidden... -> 20 x 6`` and the dataset statistics."""
    a = cfg.action
    dims = (a.num_past * 6, *cfg.ego.hidden, a.horizon * a.dim)
    axes = ("state",) + ("mlp",) * len(cfg.ego.hidden) + ("action",)
    return {"ego": nn.init_mlp(key, dims, axes), "action_stats": act.init_action_stats(a.dim)}


def predict_normalized(params, cfg: ModelConfig, past_states):
    """past_states [B, 16, 6] (raw units) -> the normalised action [B, 20, 6] (fp32)."""
    a = cfg.action
    b = past_states.shape[0]
    x = (past_states.astype(jnp.float32) / jnp.asarray(act.STATE_SCALE)).reshape(b, a.num_past * 6)
    p = nn.cast(params["ego"], nn.DTYPES[cfg.dtype])
    return nn.mlp(p, x.astype(nn.DTYPES[cfg.dtype])).astype(jnp.float32).reshape(b, a.horizon, a.dim)


def frame_loss_sums(params, cfg: ModelConfig, batch) -> dict:
    """The regression loss of one frame batch as the model's loss sums (``mindvla_jax.streaming.SUM_KEYS``):
    ``fm_sum`` / ``fm_count`` hold the action loss summed over the samples with a logged future and their
    number (the same slot the flow-matching loss uses, so a step's mean and its logs are built identically);
    there are no answer tokens. ``loss`` is the frame's sample mean (monitoring)."""
    raw = act.action_targets(batch["future_xy"], batch["past_states"], batch.get("future_vel"),
                             batch.get("has_future_vel"))
    x0 = act.normalize(params["action_stats"], raw)
    weight, _ = M.loss_masks(batch)
    fm_sum, fm_count = M.fm_loss_sum(cfg, predict_normalized(params, cfg, batch["past_states"]), x0, weight)
    zero = jnp.zeros((), jnp.float32)
    return {"loss": fm_sum / jnp.maximum(fm_count, 1.0), "ar_sum": zero, "ar_count": zero, "fm_sum": fm_sum,
            "fm_count": fm_count}


def sample(params, cfg: ModelConfig, batch) -> dict:
    """The deployed prediction: ``action`` [B, 20, 6] (raw units) and ``trajectory`` [B, 20, 2] (positions from
    the integrated delta channel), as :func:`mindvla_jax.model.sampling.sample` returns them."""
    raw = act.denormalize(params["action_stats"], predict_normalized(params, cfg, batch["past_states"]))
    return {"action": raw, "trajectory": act.trajectory(raw)}
