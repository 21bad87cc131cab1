"""Reference planners that every results table is read against.

- :func:`constant_velocity`: the ego keeps its last measured velocity; a floor that any learned planner must
  beat on the straight, steady frames and loses to on turns and stops.
- :func:`logged_future`: the human driver's own logged trajectory scored as a prediction (the paper's "real
  human driver" row, 8.13 RFS on WOD-E2E val): the ceiling of imitation, not of RFS.
"""

from __future__ import annotations

import numpy as np

from mindvla_jax.metrics.rfs import FREQUENCY_HZ, NUM_WAYPOINTS


def constant_velocity(past_states, *, num_points: int = NUM_WAYPOINTS, frequency: int = FREQUENCY_HZ):
    """past_states [B, 16, 6] (x, y, vx, vy, ax, ay; last row t = 0) -> [B, num_points, 2].

    Point k is the last position plus the last velocity times t_k = (k + 1) / frequency (0.25 s ... 5 s).
    """
    past = np.asarray(past_states, np.float64)
    if past.ndim != 3 or past.shape[-1] < 4:
        raise ValueError(f"constant_velocity: past_states must be [B, T, 6], got {past.shape}")
    t = (np.arange(num_points) + 1.0) / frequency
    return past[:, -1, None, 0:2] + t[None, :, None] * past[:, -1, None, 2:4]


def logged_future(future_xy, has_future):
    """The logged future as a prediction [B, 20, 2], and the mask of frames where it exists."""
    future = np.asarray(future_xy, np.float64)
    has = np.asarray(has_future, bool).reshape(-1)
    if future.ndim != 3 or future.shape[0] != has.shape[0]:
        raise ValueError(f"logged_future: future_xy {future.shape} and has_future {has.shape} disagree")
    return future, has
