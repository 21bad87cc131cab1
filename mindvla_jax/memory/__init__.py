"""Streaming memory: the FIFO channel, motion-aware modulation, the propagation transformer, and the
read-forward-write loop scanned over frames (paper "Streaming Paradigm", DESIGN.md section 3).

This package imports nothing of :mod:`mindvla_jax.model`; :mod:`mindvla_jax.streaming` composes the two."""

from mindvla_jax.memory.channel import (CHANNEL_DTYPE, MemoryChannel, channel_bytes, empty_channel, from_state,
                                        push, reset, to_state)
from mindvla_jax.memory.modulation import motion_feature
from mindvla_jax.memory.propagation import propagate
from mindvla_jax.memory.stream import (init_memory, mode_of, read_memory, scan_frames, sequence_loss, stream_step,
                                       write_memory, writes)

__all__ = ["CHANNEL_DTYPE", "MemoryChannel", "channel_bytes", "empty_channel", "from_state", "push", "reset",
           "to_state", "motion_feature", "propagate", "init_memory", "mode_of", "read_memory", "write_memory",
           "writes", "stream_step", "scan_frames", "sequence_loss"]
