"""Multimodal rotary position embedding (M-RoPE) of the Qwen3-VL text decoder.

Every token has a 3-D position id (temporal, height, width); text tokens carry the same value on all three.
The ``head_dim / 2`` rotary frequencies are assigned to the three axes by ``mrope_section``. Qwen3-VL
*interleaves* them (frequency i uses height if i % 3 == 1 and i < 3*section[1], width if i % 3 == 2 and
i < 3*section[2], otherwise temporal); Qwen2-VL used contiguous sections. Angles are computed in fp32 as in
Hugging Face, then cast to the activation dtype.
"""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np

from mindvla_jax.config import TextConfig


@functools.lru_cache(maxsize=None)
def axis_selector(head_dim: int, section: tuple[int, int, int], interleaved: bool) -> np.ndarray:
    """Which position axis (0 t, 1 h, 2 w) drives each of the head_dim/2 frequencies."""
    half = head_dim // 2
    sel = np.zeros(half, np.int32)
    if interleaved:
        for axis in (1, 2):
            sel[axis: section[axis] * 3: 3] = axis
    else:
        sel[section[0]: section[0] + section[1]] = 1
        sel[section[0] + section[1]:] = 2
    return sel


def mrope_cos_sin(cfg: TextConfig, positions, dtype=jnp.float32):
    """positions [3, B, T] int -> (cos, sin) each [B, T, head_dim]."""
    d = cfg.head_dim
    inv_freq = 1.0 / (cfg.rope_theta ** (np.arange(0, d, 2, dtype=np.float32) / d))
    freqs = positions.astype(jnp.float32)[..., None] * jnp.asarray(inv_freq)  # [3, B, T, d/2]
    sel = axis_selector(d, tuple(cfg.mrope_section), cfg.mrope_interleaved)
    freqs = jnp.take_along_axis(freqs, jnp.asarray(sel)[None, None, None, :], axis=0)[0]  # [B, T, d/2]
    emb = jnp.concatenate([freqs, freqs], axis=-1)
    return jnp.cos(emb).astype(dtype), jnp.sin(emb).astype(dtype)


def rotate_half(x):
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([-x2, x1], axis=-1)


def apply_rope(x, cos, sin):
    """x [B, T, heads, d]; cos/sin [B, T, d]."""
    cos, sin = cos[:, :, None, :].astype(x.dtype), sin[:, :, None, :].astype(x.dtype)
    return x * cos + rotate_half(x) * sin
