"""Motion-aware modulation (paper appendix, Eq. se2_warp): re-express every memory entry in the reading frame.

Entry j was written under pose P_j; frame i reads it. The relative transform T_{j->i} (coordinates of frame j
mapped into frame i, :func:`mindvla_jax.geometry.relative_transform`) is computed from the two global poses,
so the feature depends only on the relative motion: moving the whole world by one rigid transform leaves it
unchanged. The 5-d feature is

    (cos phi, sin phi, dx / pos_scale, dy / pos_scale, (t_i - t_j) / dt_scale)

with (dx, dy, phi) = T_{j->i}. ``pos_scale`` (metres, ``MemoryConfig.pos_scale``, default 10 m: about the
distance covered between two frames at urban speed and 2-4 Hz) and ``dt_scale`` (seconds) keep the inputs of
order one; frames may arrive at non-uniform intervals, which the dt channel carries. A two-layer MLP
(5 -> H -> H, SiLU) maps the feature to one vector that is added to all N_m tokens of entry j.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mindvla_jax import geometry
from mindvla_jax import nn
from mindvla_jax.config import ModelConfig
from mindvla_jax.memory.channel import MemoryChannel

FEATURE_DIM = 5


def init_modulation(key, cfg: ModelConfig) -> nn.Params:
    h = cfg.hidden
    return nn.init_mlp(key, (FEATURE_DIM, h, h), (None, "mlp", "embed"), bias=True)


def motion_feature(cfg: ModelConfig, pose_i, time_i, pose_j, time_j):
    """The 5-d feature of T_{j->i}. pose_i [B, 3], time_i [B], pose_j [B, N_g, 3], time_j [B, N_g] -> [B, N_g, 5]."""
    m = cfg.memory
    rel = geometry.relative_transform(pose_i[:, None, :].astype(jnp.float32), pose_j.astype(jnp.float32))
    dt = time_i[:, None].astype(jnp.float32) - time_j.astype(jnp.float32)
    return jnp.stack([jnp.cos(rel[..., 2]), jnp.sin(rel[..., 2]), rel[..., 0] / m.pos_scale,
                      rel[..., 1] / m.pos_scale, dt / m.dt_scale], axis=-1)


def modulate(params: nn.Params, cfg: ModelConfig, channel: MemoryChannel, pose, time):
    """The modulated channel contents, flattened for the read's cross-attention.

    Returns (tokens [B, N_g * N_m, H], valid [B, N_g * N_m] bool); invalid entries are modulated too (their
    pose is meaningless) but masked out by ``valid``.
    """
    b, n_g, n_m, h = channel.tokens.shape
    feat = motion_feature(cfg, pose, time, channel.pose, channel.time)
    shift = nn.mlp(params, feat, act=jax.nn.silu).astype(channel.tokens.dtype)  # [B, N_g, H]
    tokens = channel.tokens + shift[:, :, None, :]
    valid = jnp.broadcast_to(channel.valid[:, :, None], (b, n_g, n_m))
    return tokens.reshape(b, n_g * n_m, h), valid.reshape(b, n_g * n_m)
