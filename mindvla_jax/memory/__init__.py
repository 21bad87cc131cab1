"""Streaming memory: the FIFO channel, motion-aware modulation, the propagation transformer, and the
read-forward-write loop scanned over frames (paper "Streaming Paradigm", DESIGN.md section 3)."""

from mindvla_jax.memory.channel import MemoryChannel, empty_channel, push
from mindvla_jax.memory.modulation import motion_feature
from mindvla_jax.memory.propagation import propagate
from mindvla_jax.memory.stream import (init_memory, model_frame_fn, read_memory, scan_frames, sequence_loss,
                                       stream_step, write_memory)

__all__ = ["MemoryChannel", "empty_channel", "push", "motion_feature", "propagate", "init_memory", "read_memory",
           "write_memory", "stream_step", "scan_frames", "sequence_loss", "model_frame_fn"]
