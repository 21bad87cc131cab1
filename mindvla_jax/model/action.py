"""Ego-state encoder, the flow-matching action head and Intent-CFG conditioning (paper: "Joint AR + Flow
Matching", "Language-to-Action Bridge via Intent-CFG"; DESIGN.md section 1).

Action representation (20 x 6 at 4 Hz): per-step position displacements (the delta channel), then absolute
velocity and acceleration. The logged WOD-E2E future carries positions only, so velocity and acceleration
targets are finite differences at 4 Hz anchored on the current state. All six channels are normalised with
dataset statistics (``params["action_stats"]``, saved with every checkpoint and never trained).

Flow matching (t = 1 is noise): x_t = t * eps + (1 - t) * x0, target u = eps - x0, t ~ Beta(1.5, 1).
Inference integrates dx/dt = v from t = 1 to t = 0 with Euler steps.

Intent conditioning: an embedding table with one row per intent class and a last, unconditional row. The
selected row is projected and added to the sinusoidal time embedding, which the action-in MLP fuses with the
noisy action. Training drops the intent to the unconditional row with p = 0.15.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import nn
from mindvla_jax.config import ModelConfig

STATE_HZ = 4.0
# Fixed scales that bring raw ego states to O(1) before the state MLPs (metres, m/s, m/s^2).
STATE_SCALE = np.array([20.0, 20.0, 10.0, 10.0, 3.0, 3.0], np.float32)


def init_action_modules(key, cfg: ModelConfig) -> nn.Params:
    h = cfg.hidden
    a = cfg.action
    hid = a.head_hidden or h
    k = nn.keys(key, 8)
    return {
        # Three MLPs over the 16 past states: position, velocity, acceleration -> one token each.
        "state_encoder": {name: nn.init_mlp(k[i], (2 * a.num_past, h, h), ("state", "mlp", "embed"))
                          for i, name in enumerate(("position", "velocity", "acceleration"))},
        "action_in": nn.init_dense(k[3], a.dim, h, ("action", "embed"), bias=True),
        "time_mlp": nn.init_mlp(k[4], (2 * h, h, h), ("mlp", "mlp", "embed")),
        "intent_embed": nn.param(k[5], (a.num_intents + 1, h), ("intent", "embed")),
        "intent_proj": nn.init_dense(k[6], h, h, ("mlp", "embed"), bias=True),
        # The thin velocity head: 2-layer SiLU MLP.
        "action_out": nn.init_mlp(k[7], (h, hid, a.dim), ("embed", "mlp", "action")),
    }


def init_action_stats(dim: int = 6) -> nn.Params:
    return {"mean": nn.param(None, (dim,), ("action",), "zeros"), "std": nn.param(None, (dim,), ("action",), "ones")}


# ------------------------------------------------------------------------------------------------ ego state
def encode_state(p: nn.Params, past_states):
    """past_states [B, 16, 6] (x, y, vx, vy, ax, ay) -> [B, 3, H] state tokens."""
    s = past_states.astype(jnp.float32) / jnp.asarray(STATE_SCALE)
    b = s.shape[0]
    toks = [nn.mlp(p["state_encoder"][name], s[:, :, 2 * i:2 * i + 2].reshape(b, -1))
            for i, name in enumerate(("position", "velocity", "acceleration"))]
    return jnp.stack(toks, axis=1)


# -------------------------------------------------------------------------------------- action representation
def action_targets(future_xy, past_states):
    """Raw 20 x 6 action (dx, dy, vx, vy, ax, ay) from logged future positions and the current state."""
    p = future_xy.astype(jnp.float32)
    prev = jnp.concatenate([jnp.zeros_like(p[:, :1]), p[:, :-1]], axis=1)
    delta = p - prev
    vel = delta * STATE_HZ
    v0 = past_states[:, -1:, 2:4].astype(jnp.float32)
    acc = (vel - jnp.concatenate([v0, vel[:, :-1]], axis=1)) * STATE_HZ
    return jnp.concatenate([delta, vel, acc], axis=-1)


def normalize(stats, a):
    return (a - jax.lax.stop_gradient(stats["mean"])) / jax.lax.stop_gradient(stats["std"])


def denormalize(stats, x):
    return x * stats["std"] + stats["mean"]


def trajectory(action):
    """Raw action [..., N, 6] -> positions [..., N, 2] by integrating the delta channel."""
    return jnp.cumsum(action[..., :2], axis=-2)


def sample_time(rng, shape, cfg: ModelConfig):
    a, b = cfg.action.time_beta
    return jax.random.beta(rng, a, b, shape).astype(jnp.float32)


def loss_weights(cfg: ModelConfig):
    wp, wv, wa = cfg.action.loss_weights
    return jnp.asarray([wp, wp, wv, wv, wa, wa], jnp.float32)


# -------------------------------------------------------------------------------------------- action tokens
def intent_classes(cfg: ModelConfig, intent):
    """Batch intent (WOD EgoIntent 0..3 for the 3-class vocabulary, else class ids with -1 unknown) -> class
    ids in [0, num_intents], where ``num_intents`` is the unconditional row."""
    intent = jnp.asarray(intent, jnp.int32)
    n = cfg.action.num_intents
    if n == 3:
        cls = intent - 1  # GO_STRAIGHT 1 -> 0, GO_LEFT 2 -> 1, GO_RIGHT 3 -> 2, UNKNOWN 0 -> -1
    else:
        cls = intent
    return jnp.where((cls >= 0) & (cls < n), cls, n)


def embed_actions(p: nn.Params, cfg: ModelConfig, x_t, t, intent_cls):
    """Action tokens: x_t [B, N, 6] normalised noisy action, t [B], intent_cls [B] (num_intents = uncond)."""
    h = cfg.hidden
    dtype = x_t.dtype
    time_emb = nn.sinusoidal_embedding(t, h)  # [B, H]
    cond = time_emb + nn.dense(p["intent_proj"], jnp.take(p["intent_embed"], intent_cls, axis=0))
    a = nn.dense(p["action_in"], x_t)
    cond = jnp.broadcast_to(cond[:, None, :].astype(a.dtype), a.shape)
    return nn.mlp(p["time_mlp"], jnp.concatenate([a, cond], axis=-1)).astype(dtype)


def velocity(p: nn.Params, h_action):
    """Velocity field at the action slots: [B, N, H] -> [B, N, 6] (fp32)."""
    return nn.mlp(p["action_out"], h_action).astype(jnp.float32)


def trajectory_intent(future_xy, lateral_threshold: float = 4.0):
    """Trajectory-derived 3-class intent from the future's geometry (a conditioning source at evaluation):
    final lateral offset beyond ``lateral_threshold`` metres is a turn (left positive y), else straight.
    Returns WOD EgoIntent ids (1 straight, 2 left, 3 right)."""
    y = future_xy[..., -1, 1]
    return jnp.where(y > lateral_threshold, 2, jnp.where(y < -lateral_threshold, 3, 1)).astype(jnp.int32)
