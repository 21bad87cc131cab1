"""The FIFO memory channel (paper appendix "Streaming Memory", DESIGN.md section 3).

The channel is a fixed-size pytree so that it can be the carry of ``jax.lax.scan``: the number of entries
never changes, an empty slot is marked by ``valid = False``. Slots are ordered oldest first: slot 0 is the
oldest entry, slot ``N_g - 1`` the newest. :func:`push` shifts every slot one place towards the front (the
oldest falls out) and writes the new entry last, so after ``k < N_g`` pushes into an empty channel the last
``k`` slots are valid.

Each entry keeps the pose and time of the frame that wrote it, in the sequence's global frame; the
read side (:mod:`mindvla_jax.memory.modulation`) re-expresses them in the reading frame.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mindvla_jax.config import ModelConfig


class MemoryChannel(NamedTuple):
    """One batch of FIFO channels.

    tokens [B, N_g, N_m, H]  compressed memory tokens of each entry
    pose   [B, N_g, 3]       (x, y, yaw) of the frame that wrote the entry, sequence-global frame
    time   [B, N_g]          seconds since the sequence start of that frame
    valid  [B, N_g] bool     False for empty slots (the first frame reads an all-False channel)
    """

    tokens: jax.Array
    pose: jax.Array
    time: jax.Array
    valid: jax.Array


def empty_channel(cfg: ModelConfig, batch: int, hidden: int | None = None, dtype=None) -> MemoryChannel:
    """An all-invalid channel of ``cfg.memory.num_entries`` slots, what the first frame of a sequence reads.

    ``hidden`` defaults to the model width, ``dtype`` (of the tokens) to the compute dtype ``cfg.dtype``.
    """
    m = cfg.memory
    hidden = cfg.hidden if hidden is None else hidden
    dtype = jnp.dtype(cfg.dtype) if dtype is None else dtype
    return MemoryChannel(
        tokens=jnp.zeros((batch, m.num_entries, m.num_tokens, hidden), dtype),
        pose=jnp.zeros((batch, m.num_entries, 3), jnp.float32),
        time=jnp.zeros((batch, m.num_entries), jnp.float32),
        valid=jnp.zeros((batch, m.num_entries), bool),
    )


def push(channel: MemoryChannel, tokens, pose, time, valid_frame) -> MemoryChannel:
    """Append one entry per batch element, evicting the oldest; batch elements whose frame is padding
    (``valid_frame`` False) keep their channel unchanged.

    tokens [B, N_m, H], pose [B, 3], time [B], valid_frame [B] bool.
    """
    b, n_g, n_m, h = channel.tokens.shape
    if tokens.shape != (b, n_m, h):
        raise ValueError(f"push: tokens have shape {tokens.shape}, the channel holds entries of {(b, n_m, h)}")
    if pose.shape != (b, 3) or time.shape != (b,) or valid_frame.shape != (b,):
        raise ValueError(f"push: pose {pose.shape}, time {time.shape}, valid_frame {valid_frame.shape} must be "
                         f"[{b}, 3], [{b}], [{b}]")

    def shifted(old, new):
        return jnp.concatenate([old[:, 1:], new[:, None].astype(old.dtype)], axis=1)

    keep = valid_frame.astype(bool)
    pushed = MemoryChannel(
        tokens=shifted(channel.tokens, tokens),
        pose=shifted(channel.pose, pose),
        time=shifted(channel.time, time),
        valid=shifted(channel.valid, jnp.ones((b,), bool)),
    )

    def select(new, old):
        return jnp.where(keep.reshape((b,) + (1,) * (old.ndim - 1)), new, old)

    return MemoryChannel(*(select(n, o) for n, o in zip(pushed, channel)))
