"""The two intent vocabularies that one checkpoint serves (issue 15; paper: "Intent-CFG", appendix "Action
Dreaming").

* ``wod``: WOD-E2E's 3-class ego intent (``EgoIntent``: GO_STRAIGHT, GO_LEFT, GO_RIGHT). It is the deployed
  path: the answer's first token is this intent, learned by next-token prediction from WOD's label, and it
  steers the action head through classifier-free guidance.
* ``mindlabel``: the paper's 20-class MindLabel vocabulary. The paper lists 15 of its classes in its val/test
  intent table (accelerating ... u_turn) and names reversing and parking in its fan-out figure; the project
  completes the 20 with the two curve classes, creeping and pulling over (parking at the kerb). In the
  synthetic world the labels come from the simulation's own state (what the driver model is doing and why),
  not from trajectory geometry alone; on real data without such labels the trajectory-derived labeller
  stands in.

A foundation module (beside ``config``): the model's intent rows, the data's labels and the evaluation's
fan-out all read these tuples, and the model may import nothing of the data package.

The class index of a name is its position in the tuple; the unconditional row of the intent embedding comes
after every class of both vocabularies. These tuples are public: changing an order changes what a
checkpoint's embedding rows mean.
"""

from __future__ import annotations

import math

import numpy as np

WOD_INTENTS = ("straight", "left", "right")
MINDLABEL_INTENTS = (
    "cruising", "accelerating", "decelerating", "stopping", "waiting", "starting", "following", "yielding",
    "braking", "avoiding_obstacle", "lane_change_left", "lane_change_right", "turning_left", "turning_right",
    "u_turn", "curve_left", "curve_right", "creeping", "pulling_over", "reversing",
)
VOCABULARIES = {"wod": WOD_INTENTS, "mindlabel": MINDLABEL_INTENTS}


def intent_index(vocabulary: str, name: str) -> int:
    """Class index of ``name`` in ``vocabulary`` ('wod' or 'mindlabel'); a clear error for an unknown one."""
    if vocabulary not in VOCABULARIES:
        raise ValueError(f"unknown intent vocabulary {vocabulary!r}; choose one of {sorted(VOCABULARIES)}")
    classes = VOCABULARIES[vocabulary]
    if name not in classes:
        raise ValueError(f"{name!r} is not a {vocabulary} intent; choose one of {list(classes)}")
    return classes.index(name)


def mindlabel_from_trajectory(future_xy, init_speed, dt: float = 0.25) -> np.ndarray:
    """The trajectory-derived MindLabel intent: class indices ``[B]`` of futures ``[B, 20, 2]`` (ego frame,
    4 Hz) with initial speeds ``[B]``, from their geometry and speed profile alone (first matching rule wins).

    Why a geometry labeller at all: it is the ``trajectory`` conditioning source (paper: "Trajectory-derived
    extracts an intent class from the GT trajectory geometry") and the judge of a fan-out's adherence (the
    planned trajectory's class equals the requested one). Geometry cannot see *why* the ego slows, so
    ``following`` and ``yielding`` (which need the other road users) and ``pulling_over`` are never returned;
    a stop with no motion at all is ``waiting``. Rules:

    1. ``reversing``: the ego is more than 0.5 m behind its start after 1 s (a u-turn goes forward first); 2. ``waiting``: it moves < 1.5 m in 5 s;
    3. ``braking``: it decelerates at >= 4 m/s^2 somewhere (4 Hz step lengths);
    4. ``u_turn``: the heading turns by >= 150 deg; 5. ``turning_left/right``: >= 45 deg;
    6. ``curve_left/right``: 12-45 deg;
    7. ``lane_change_left/right``: the end heading within 5 deg of the start, a heading excursion of >= 2 deg
       towards one side that comes back, and a lateral offset not explained by a circular arc through the end
       pose (``y_end - x_end tan(dpsi / 2)``) of >= 2 m; ``avoiding_obstacle``: the same with 1-2 m (a nudge);
    8. ``starting`` (initial speed < 1 m/s), ``stopping`` (final < 0.5 m/s), ``accelerating`` /
       ``decelerating`` (final minus initial speed >= +2 / <= -2 m/s), ``creeping`` (never above 3 m/s),
       otherwise ``cruising``.
    """
    xy = np.asarray(future_xy, np.float64)
    v0 = np.broadcast_to(np.asarray(init_speed, np.float64), xy.shape[:1])
    if xy.ndim != 3 or xy.shape[2] != 2:
        raise ValueError(f"mindlabel_from_trajectory: future_xy must be [B, T, 2], got {xy.shape}")
    return np.array([MINDLABEL_INTENTS.index(_geometry_class(t, float(v), dt)) for t, v in zip(xy, v0)], np.int32)


def _geometry_class(future_xy: np.ndarray, v0: float, dt: float) -> str:
    pts = np.concatenate([np.zeros((1, 2)), future_xy])
    if pts[min(4, len(pts) - 1), 0] < -0.5:      # backwards along the start heading within the first second
        return "reversing"
    step = np.diff(pts, axis=0)
    dist = np.linalg.norm(step, axis=1)
    if dist.sum() < 1.5:
        return "waiting"
    speed = dist / dt
    acc = np.diff(np.concatenate([[v0], speed])) / dt
    if -acc.min() >= 4.0:
        return "braking"
    moving = np.nonzero(dist > 0.05)[0]
    heads = np.unwrap(np.concatenate([[0.0], np.arctan2(step[moving, 1], step[moving, 0])]))
    dpsi = float(heads[-1])
    side = "left" if dpsi > 0 else "right"
    a = abs(math.degrees(dpsi))
    if a >= 150.0:
        return "u_turn"
    if a >= 45.0:
        return f"turning_{side}"
    if a >= 12.0:
        return f"curve_{side}"
    x_end, y_end = pts[-1]
    shift = y_end - x_end * math.tan(dpsi / 2)
    # a lane change is a heading excursion towards the side of the shift that comes back (detrended by the
    # straight line from the initial to the final heading along the path)
    s_cum = np.concatenate([[0.0], np.cumsum(dist[moving])])
    excursion = (heads - dpsi * s_cum / max(s_cum[-1], 1e-6)) * (1.0 if shift > 0 else -1.0)
    swerve = a < 5.0 and math.degrees(float(excursion.max())) >= 2.0
    if swerve and abs(shift) >= 2.0:
        return "lane_change_left" if shift > 0 else "lane_change_right"
    if swerve and abs(shift) >= 1.0:
        return "avoiding_obstacle"
    if v0 < 1.0:
        return "starting"
    if speed[-1] < 0.5:
        return "stopping"
    if speed[-1] - v0 >= 2.0:
        return "accelerating"
    if v0 - speed[-1] >= 2.0:
        return "decelerating"
    if speed.max() < 3.0:
        return "creeping"
    return "cruising"
