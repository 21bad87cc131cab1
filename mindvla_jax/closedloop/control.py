"""The tracking controller: how a planned trajectory becomes the ego's motion on the world's vehicle model.

A plan is what every planner outputs (the model, constant velocity, a hand-built test planner): 20 waypoints
``[20, 2]`` at 4 Hz (0.25 .. 5 s) in the ego frame of the frame it was planned at (x forward, y left, origin
at the rear axle). The controller fixes it in the world frame when it is handed over and follows it at the
simulation's 20 Hz until the next plan replaces it:

* lateral: pure pursuit on the plan's polyline (the current position prepended), with the world driver's
  own look-ahead ``L_d = clip(2 + 0.8 v, 4, 16)`` m and steering limit (:data:`planner.MAX_KAPPA`); past the
  plan's end the polyline goes on straight along its last segment;
* longitudinal: a P-controller on speed (the plan's, averaged over 0.75 s) and position along the plan's time
  profile,
  ``a = K_V (v_plan(tau + PREVIEW) - v) + K_S (s_plan(tau) - s)``, clipped to ``[A_MIN, A_MAX]`` and
  rate-limited to ``JERK_LIMIT``; ``s`` is the ego's arc length projected onto the plan, ``tau`` the time
  since it was planned. A plan that covers under ``STILL_M`` in 5 s is a stop: brake to a standstill, do not steer.

Both act through :func:`mindvla_jax.data.synthetic.planner.bicycle_step`, the kinematic bicycle the world's
driver moves with, so the closed loop adds no second vehicle model. The gains were set so that following the
logged future of the world's own driver, replanned every frame, stays within the tolerance that
``tests/test_drive.py`` pins (docs/closed_loop.md, "Tracking").
"""

from __future__ import annotations

import math

import numpy as np

from mindvla_jax import geometry
from mindvla_jax.data.synthetic.planner import A_MIN, MAX_KAPPA, LaneShift, MoverState, Route, bicycle_step

PLAN_DT = 0.25          # s between waypoints
K_V = 2.0               # 1/s: speed error -> acceleration
K_S = 0.8               # 1/s^2: position error along the plan -> acceleration
PREVIEW = 0.25          # s: the controller aims at where the plan is a little ahead, which absorbs its lag
A_MAX = 4.0             # m/s^2: the strongest acceleration the controller commands (the world's driver: < 2)
JERK_LIMIT = 10.0       # m/s^3: how fast the commanded acceleration may change (a new plan's speed step would
                        # otherwise jump it at once: jerk spikes no vehicle makes); -8 m/s^2 is still 0.8 s away
SPEED_SMOOTH = 3        # segments (0.75 s) the aimed-at speed is averaged over
STILL_M = 0.5           # a plan shorter than this (m over 5 s) means: stop


def plan_to_world(plan_xy: np.ndarray, pose) -> np.ndarray:
    """Ego-frame waypoints ``[N, 2]`` at ``pose`` (x, y, yaw of the rear axle) -> world frame ``[N, 2]``."""
    return geometry.apply(np.asarray(pose, np.float64), np.asarray(plan_xy, np.float64))


class Tracker:
    """Follows one plan (handed over at time ``t0`` from ego state ``st``) until replaced."""

    def __init__(self, plan_xy, st: MoverState, t0: float):
        plan = np.asarray(plan_xy, np.float64)
        if plan.ndim != 2 or plan.shape[1] != 2 or len(plan) < 1 or not np.isfinite(plan).all():
            raise ValueError(f"tracking controller: a plan must be finite [N, 2] waypoints, got shape {plan.shape}"
                             + ("" if plan.ndim != 2 or np.isfinite(plan).all() else " with NaN/inf"))
        self.t0 = float(t0)
        self.world = np.concatenate([[[st.x, st.y]], plan_to_world(plan, (st.x, st.y, st.yaw))])
        seg = np.linalg.norm(np.diff(self.world, axis=0), axis=1)
        self.cum = np.concatenate([[0.0], np.cumsum(seg)])            # arc length at each waypoint
        self.times = np.arange(len(self.world)) * PLAN_DT
        self.still = self.cum[-1] < STILL_M
        # the plan's speed on each segment, at the segment's mid time (and the first speed at t = 0)
        self.v_mid_t = (self.times[:-1] + self.times[1:]) / 2
        self.v_seg = seg / PLAN_DT
        # the speed the controller aims at: the segment speeds averaged over SPEED_SMOOTH segments, since a
        # sampled plan's waypoints jitter by decimetres, i.e. its per-segment speeds by ~1 m/s from one
        # 0.25 s segment to the next -- chased at once, that is a jerk the plan did not mean
        pad = SPEED_SMOOTH // 2
        padded = np.concatenate([np.full(pad, self.v_seg[0]), self.v_seg, np.full(pad, self.v_seg[-1])])
        self.v_aim = np.convolve(padded, np.ones(SPEED_SMOOTH) / SPEED_SMOOTH, mode="valid")
        self._s = 0.0           # last projection onto the plan (searched forward from here)

    def _s_plan(self, tau: float) -> float:
        if tau >= self.times[-1]:   # past the horizon: keep going at the last segment's speed
            return float(self.cum[-1] + self.v_seg[-1] * (tau - self.times[-1]))
        return float(np.interp(tau, self.times, self.cum))

    def _v_plan(self, tau: float) -> float:
        return float(np.interp(tau, self.v_mid_t, self.v_aim))

    def _point_at(self, s: float) -> tuple[float, float]:
        """The plan polyline at arc length ``s``, extended straight past its end."""
        if s <= self.cum[-1] or len(self.world) < 2:
            i = int(np.clip(np.searchsorted(self.cum, s, side="right") - 1, 0, len(self.cum) - 2))
            w = (s - self.cum[i]) / max(self.cum[i + 1] - self.cum[i], 1e-9)
            p = self.world[i] + min(max(w, 0.0), 1.0) * (self.world[i + 1] - self.world[i])
            return float(p[0]), float(p[1])
        j = len(self.cum) - 1
        while j > 0 and self.cum[j] - self.cum[j - 1] < 1e-6:
            j -= 1
        d = self.world[j] - self.world[max(j - 1, 0)]
        n = float(np.linalg.norm(d))
        u = d / n if n > 1e-9 else np.zeros(2)
        p = self.world[-1] + (s - self.cum[-1]) * u
        return float(p[0]), float(p[1])

    def _project(self, x: float, y: float) -> float:
        """Arc length of the closest point of the plan to (x, y), searched forward from the last one."""
        best, best_d = self._s, math.inf
        for i in range(len(self.world) - 1):
            if self.cum[i + 1] < self._s - 1.0:
                continue
            a, b = self.world[i], self.world[i + 1]
            ab = b - a
            L2 = float(ab @ ab)
            w = 0.0 if L2 < 1e-12 else min(max(float((np.array([x, y]) - a) @ ab) / L2, 0.0), 1.0)
            p = a + w * ab
            d = (p[0] - x) ** 2 + (p[1] - y) ** 2
            if d < best_d:
                best, best_d = self.cum[i] + w * math.sqrt(L2), d
        if best >= self.cum[-1] - 1e-9:   # beyond the end: along the straight extension
            ex, ey = self._point_at(self.cum[-1] + 1.0)
            u = np.array([ex, ey]) - self.world[-1]
            best = self.cum[-1] + max(0.0, float((np.array([x, y]) - self.world[-1]) @ u))
        self._s = max(self._s, best)
        return self._s

    def step(self, st: MoverState, route: Route, t: float, dt: float) -> MoverState:
        """The ego's state ``dt`` later (a new object; ``st`` is not changed)."""
        st = st.copy()
        tau = t - self.t0
        if self.still:
            v_new = max(0.0, st.v + A_MIN * dt) if st.v > 0.0 else 0.0
            kappa = 0.0
        else:
            s_ego = self._project(st.x, st.y)
            a = K_V * (self._v_plan(tau + PREVIEW) - st.v) + K_S * (self._s_plan(tau) - s_ego)
            a = min(max(a, st.a - JERK_LIMIT * dt, A_MIN), st.a + JERK_LIMIT * dt, A_MAX)
            v_new = max(0.0, st.v + a * dt)
            ld = min(max(2.0 + 0.8 * st.v, 4.0), 16.0)
            tx, ty = self._point_at(s_ego + ld)
            alpha = math.atan2(ty - st.y, tx - st.x) - st.yaw
            dist = max(math.hypot(tx - st.x, ty - st.y), 1.0)
            kappa = max(-MAX_KAPPA, min(MAX_KAPPA, 2.0 * math.sin(alpha) / dist))
        bicycle_step(st, route.path, v_new, (v_new - st.v) / dt, kappa, dt)
        # where the ego really is across the route: the other drivers read it (a cut-in waits for the ego to
        # be in its target lane; the follower keeps its lane)
        _, d = route.path.project(np.array([[st.x, st.y]]), st.s - 2.0, st.s + 2.0)
        st.shift = LaneShift(st.s, float(d[0]), float(d[0]), 1.0)
        st.binding = "free"
        return st
