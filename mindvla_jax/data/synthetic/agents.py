"""The other road users: vehicles that follow paths with the shared driver model, and pedestrians that cross.

Vehicles are exactly on their path (no lateral tracking error) at offset ``d`` (which a :class:`LaneShift`
changes for pull-outs and cut-ins). Kinds:

* ``lead`` / ``follower``: on the route ahead of / behind the ego; a lead may have scripted *brake events*
  (brake at ``decel`` to a standstill, hold, then drive on) -- the lead vehicle that brakes.
* ``parked``: standing on the shoulder.  ``pullout``: parked until the ego comes within ``trigger`` m, then
  drives off into the ego's lane (a cut-in from the kerb).
* ``cutin``: drives in the adjacent lane, faster than the ego, and changes into the ego's lane once it is
  ``trigger`` m ahead of the ego's bumper; then slows down.
* ``oncoming``: on the opposite carriageway of one stretch, spawned out of sight (>= 55 m from the ego).
* ``cross``: cross traffic of a signalised box, from a side arm through the box, obeying the cross phase and
  never entering a box the ego's movement occupies (and vice versa).

Pedestrians walk across the road at a crosswalk, starting when the ego's bumper is ``trigger`` m before it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mindvla_jax.data.synthetic.planner import (A_MIN, EGO_FRONT, EGO_LENGTH, EGO_WIDTH, DriverParams, LaneShift,
                                                MoverState, Route, Snapshot, longitudinal, perceive)

VEHICLE_COLOURS = np.array([[200, 200, 205], [40, 40, 45], [30, 70, 160], [150, 150, 155], [120, 30, 30],
                            [30, 110, 60], [220, 210, 190], [90, 60, 140], [20, 120, 140]], np.float32)
PED_COLOURS = np.array([[250, 140, 20], [240, 60, 160], [60, 200, 230], [250, 230, 40], [160, 250, 60]],
                       np.float32)
KIND_CODES = {"ego": 0, "lead": 1, "follower": 2, "parked": 3, "pullout": 4, "cutin": 5, "oncoming": 6, "cross": 7}


@dataclass
class Agent:
    id: int
    kind: str
    route: Route
    st: MoverState
    length: float = 4.6
    width: float = 1.9
    height: float = 1.5
    colour: np.ndarray = field(default_factory=lambda: VEHICLE_COLOURS[0])
    params: DriverParams = field(default_factory=DriverParams)
    alive: bool = True
    spawn_t: float = 0.0
    trigger: float = 0.0
    triggered: bool = False
    d_after: float = 0.0              # lane offset after the pull-out / cut-in
    factor_after: float = 1.0         # speed factor after the cut-in
    brake_events: list = field(default_factory=list)  # [t_start, decel, hold]
    _event: int = 0
    _hold_until: float = -1.0
    _braking: bool = False
    _return_d: float | None = None

    @property
    def is_cross(self) -> bool:
        return self.kind == "cross"

    def pose(self) -> tuple[float, float, float]:
        """Box centre and heading (the path heading tilted by the lane-shift slope)."""
        st = self.st
        x, y, h = self.route.path.point1(st.s, st.d_ref())
        return x, y, h - math.atan(st.shift.slope(st.s))


@dataclass
class Pedestrian:
    id: int
    start: np.ndarray
    direction: np.ndarray         # unit vector of the walk
    speed: float
    distance: float
    trigger_s: float              # the ego's route arc length (front bumper) that starts the walk
    crosswalk: int
    colour: np.ndarray
    from_left: bool = False
    t_start: float | None = None
    size: tuple[float, float, float] = (0.5, 0.6, 1.8)

    def position(self, t: float) -> np.ndarray:
        if self.t_start is None or t <= self.t_start:
            return self.start.copy()
        return self.start + self.direction * min(self.speed * (t - self.t_start), self.distance)

    def velocity(self, t: float) -> np.ndarray:
        if self.t_start is None or t < self.t_start or self.speed * (t - self.t_start) >= self.distance:
            return np.zeros(2)
        return self.direction * self.speed


def agent_step(ag: Agent, t: float, snap: Snapshot, leaders: np.ndarray, ego: MoverState, ego_route_s_front: float,
               dt: float) -> None:
    """Advance one agent in place (spawning, triggers, brake events, IDM, despawning at the path end)."""
    st = ag.st
    if not ag.alive:
        if ag.spawn_t <= t and st.s < ag.route.path.length:
            st.x, st.y, st.yaw = ag.pose()
            if math.hypot(st.x - ego.x, st.y - ego.y) > 55.0:
                ag.alive = True
        return
    if ag.kind == "parked":
        return
    if ag.kind == "pullout" and not ag.triggered:
        if 0.0 < st.s - ag.length / 2 - ego_route_s_front < ag.trigger:
            ag.triggered = True
            st.shift = LaneShift(st.s, st.d_ref(), ag.d_after, 18.0)
        else:
            st.v, st.a = 0.0, 0.0
            return
    if ag.kind == "cutin" and not ag.triggered:
        gap = st.s - ag.length / 2 - ego_route_s_front
        ego_in_lane = abs(ego.shift.d_to - ag.d_after) < 0.5 and ego.shift.done(ego.s)
        # and room ahead in the target lane: cutting in 3 m behind a car there (a pull-out), it stopped half
        # across the line, angled into the ego's lane beyond the ego's corridor test (generator 4, one val
        # sequence in 480 collided so)
        room = not _lane_taken(leaders, ag.d_after, st.s - 5.0, st.s + 25.0)
        if gap > ag.trigger and ego_in_lane and gap < ag.trigger + 15.0 and room:
            ag.triggered = True
            st.shift = LaneShift(st.s, st.d_ref(), ag.d_after, max(20.0, 1.8 * st.v))
            ag.params = DriverParams(**{**ag.params.__dict__, "speed_factor": ag.factor_after})
    _merge_around_closures(ag, leaders)
    seen = perceive(ag.route.path, snap, st.x, st.y, st.s, peds_only=True)
    seen.veh = leaders[:, :4]
    a, kind = longitudinal(st, ag.route, ag.length / 2, t, snap, seen, ag.params, is_cross=ag.is_cross)
    a = _brake_event(ag, t, a)
    st.v = max(0.0, st.v + a * dt)
    st.a = a
    st.s += st.v * dt
    st.binding = kind
    st.x, st.y, st.yaw = ag.pose()
    if st.s >= ag.route.path.length - 1.0:
        ag.alive = False


def _lane_taken(leaders: np.ndarray, d: float, s_lo: float, s_hi: float) -> bool:
    """Whether a vehicle of ``leaders`` (path rows s, d, ...) is in the lane at offset ``d`` between ``s_lo``
    and ``s_hi``: the one occupancy test of the cut-in and the closure merges."""
    return bool(len(leaders)) and bool(np.any((np.abs(leaders[:, 1] - d) < 2.5) & (leaders[:, 0] > s_lo) &
                                              (leaders[:, 0] < s_hi)))


def _merge_around_closures(ag: Agent, leaders: np.ndarray) -> None:
    """Route vehicles in a closed lane merge into the lane next to it once that is clear, and back after."""
    st = ag.st
    if not ag.route.closures or not st.shift.done(st.s):
        return
    for c0, c1, dc in ag.route.closures:
        if abs(st.shift.d_to - dc) < 0.5 and c0 - 60.0 < st.s < c1:
            target = dc - 3.5
            if not _lane_taken(leaders, target, st.s - 15.0, st.s + 20.0):
                ag._return_d = dc
                st.shift = LaneShift(st.s, st.d_ref(), target, max(25.0, 2.5 * st.v))
            return
        if ag._return_d is not None and st.s > c1 + 10.0 and abs(st.shift.d_to - (dc - 3.5)) < 0.5:
            if not _lane_taken(leaders, dc, st.s - 15.0, st.s + 20.0):
                st.shift = LaneShift(st.s, st.d_ref(), ag._return_d, max(25.0, 2.5 * st.v))
                ag._return_d = None
            return


def _brake_event(ag: Agent, t: float, a: float) -> float:
    """Scripted hard stops of a lead vehicle: brake to a standstill, hold, then hand back to IDM."""
    ag._braking = False
    if ag._event >= len(ag.brake_events):
        return a
    t0, decel, hold = ag.brake_events[ag._event]
    if t < t0:
        return a
    if ag._hold_until < 0.0:
        if ag.st.v > 0.05:
            ag._braking = True
            return min(a, max(A_MIN, -decel))
        ag._hold_until = t + hold
    if t < ag._hold_until:
        ag.st.v = 0.0
        return min(a, 0.0)
    ag._event += 1
    ag._hold_until = -1.0
    return a


def make_snapshot(t: float, ego: MoverState | None, agents: list[Agent], peds: list[Pedestrian]) -> Snapshot:
    """All alive vehicles (the ego as id 0, box centre 1.4 m ahead of its rear axle) and all pedestrians."""
    ids, xy, yaw, v, ln, wd, cross = [], [], [], [], [], [], []
    if ego is not None:
        c = EGO_FRONT - EGO_LENGTH / 2
        ids.append(0)
        xy.append((ego.x + c * math.cos(ego.yaw), ego.y + c * math.sin(ego.yaw)))
        yaw.append(ego.yaw), v.append(ego.v), ln.append(EGO_LENGTH), wd.append(EGO_WIDTH), cross.append(False)
    for ag in agents:
        if not ag.alive:
            continue
        ids.append(ag.id), xy.append((ag.st.x, ag.st.y)), yaw.append(ag.st.yaw), v.append(ag.st.v)
        ln.append(ag.length), wd.append(ag.width), cross.append(ag.is_cross)
    pxy = np.array([p.position(t) for p in peds]).reshape(-1, 2)
    pv = np.array([p.velocity(t) for p in peds]).reshape(-1, 2)
    return Snapshot(t, np.array(ids, np.int64), np.array(xy, np.float64).reshape(-1, 2), np.array(yaw, np.float64),
                    np.array(v, np.float64), np.array(ln, np.float64), np.array(wd, np.float64),
                    np.array(cross, bool), pxy, pv)
