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


# The one dtype of the channel's tokens, in training, evaluation and benchmarks alike. The channel is state
# carried across frames (and across train steps), so it is kept in fp32 whatever the compute dtype: a bf16
# channel would round every carried entry once per frame.
CHANNEL_DTYPE = jnp.float32


def empty_channel(cfg: ModelConfig, batch: int) -> MemoryChannel:
    """An all-invalid channel of ``cfg.memory.num_entries`` slots, what the first frame of a sequence reads."""
    m = cfg.memory
    return MemoryChannel(
        tokens=jnp.zeros((batch, m.num_entries, m.num_tokens, cfg.hidden), CHANNEL_DTYPE),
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


def reset(channel: MemoryChannel, start) -> MemoryChannel:
    """Empty the channels of the batch rows whose ``start`` [B] bool is set (a row that begins a new sequence
    must not read the previous sequence's memory); other rows keep theirs."""
    b = channel.valid.shape[0]
    start = jnp.asarray(start, bool)
    if start.shape != (b,):
        raise ValueError(f"reset: start has shape {start.shape}, the channel holds {b} rows")

    def keep(x):
        return jnp.where(start.reshape((b,) + (1,) * (x.ndim - 1)), jnp.zeros_like(x), x)

    return MemoryChannel(*(keep(x) for x in channel))


def to_state(channel: MemoryChannel) -> dict:
    """The channel as a plain dict (how the train state and its checkpoint hold it)."""
    return dict(channel._asdict())


def from_state(d: dict) -> MemoryChannel:
    missing = [f for f in MemoryChannel._fields if f not in d]
    if missing:
        raise KeyError(f"memory channel state is missing {missing} (has {sorted(d)})")
    return MemoryChannel(**{f: d[f] for f in MemoryChannel._fields})


def channel_bytes(cfg: ModelConfig, batch: int = 1) -> int:
    """Bytes of the carried state of ``batch`` streams (tokens, poses, times, flags)."""
    m = cfg.memory
    n = m.num_entries
    return batch * (n * m.num_tokens * cfg.hidden * jnp.dtype(CHANNEL_DTYPE).itemsize + n * 3 * 4 + n * 4 + n)
