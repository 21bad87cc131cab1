"""The driver model shared by the ego and the other vehicles: IDM car-following along a path, pure pursuit laterally.

Longitudinal (Treiber's Intelligent Driver Model, extended to several obstacles by taking the most restrictive
interaction term): the free-road term drives towards the cap in force (limit times the driver's speed factor, or
the curve speed ``sqrt(a_lat / |kappa|)``), and a *preview* brakes for lower caps ahead at the constant
deceleration that meets them (so the driver is at a lower limit when its front passes the sign, and at the curve
speed when it enters a turn). Obstacles are the vehicle ahead in
its lane corridor, the stop line of a red light (or of a yellow one it can stop for comfortably; the decision is
latched), a pedestrian on or stepping into its lane, a box still occupied by cross traffic, and a lane closure.
The speed in force (at the front bumper) is a hard cap, and a stop line is never crossed on red.

Lateral (ego only): pure pursuit towards the point ``L_d = clip(2 + 0.8 v, 4, 16)`` m ahead on the path, shifted
by the lane offset; a lane change is a cosine blend of that offset over ``max(25, 2.5 v)`` m, begun only when the
target lane is clear. The ego is a kinematic bicycle about its rear axle.

The same :func:`ego_step` runs in the world simulation (with live agents) and in counterfactual rollouts (with
the logged agents replayed), so a rollout under the logged intent reproduces the logged future.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np

from mindvla_jax.data.synthetic.road import EGO_FRONT, LANE_WIDTH, STEP, Intersection, Path, World

EGO_LENGTH, EGO_WIDTH = 4.8, 1.9
EGO_REAR = 1.0             # rear axle -> rear bumper
WHEELBASE = 2.8
A_MIN = -8.0               # emergency braking limit
CORRIDOR = 2.3             # |lateral offset| below which a vehicle shares the lane
MAX_KAPPA = 0.2           # the tightest turn the vehicle model steers, 1/m (5 m radius)
OBSTACLES = ("free", "curve", "limit", "vehicle", "light", "pedestrian", "box", "closure")


@dataclass(frozen=True)
class DriverParams:
    a_max: float = 1.5        # IDM maximum acceleration, m/s^2
    b_comf: float = 2.0       # IDM comfortable deceleration
    headway: float = 1.4      # s
    s0: float = 2.5           # jam distance behind a vehicle
    s0_stop: float = 1.0      # distance kept to a stop line / crosswalk edge
    a_lat: float = 2.0        # lateral acceleration allowed in curves
    b_preview: float = 1.2    # preview braking starts once a cap ahead needs b_preview / 2
    b_yellow: float = 3.0     # stop at yellow if this deceleration suffices
    speed_factor: float = 1.0 # desired speed as a fraction of the limit


def perturbed(p: DriverParams, rng: np.random.Generator, amount: float) -> DriverParams:
    """A slightly different good driver (rated 'expert' alternative)."""
    f = lambda: float(1.0 + rng.uniform(-amount, amount))
    return replace(p, a_max=p.a_max * f(), b_comf=p.b_comf * f(), headway=p.headway * f(),
                   b_preview=p.b_preview * f(), a_lat=p.a_lat * f())


@dataclass
class LaneShift:
    """Lateral offset that blends from ``d_from`` to ``d_to`` over ``length`` m of path starting at ``s_start``."""

    s_start: float
    d_from: float
    d_to: float
    length: float

    def d(self, s: float) -> float:
        u = min(max((s - self.s_start) / self.length, 0.0), 1.0)
        return self.d_from + (self.d_to - self.d_from) * 0.5 * (1.0 - math.cos(math.pi * u))

    def d_array(self, s: np.ndarray) -> np.ndarray:
        # maximum/minimum rather than np.clip: the same values, without np.clip's dispatch (a planner step
        # calls this for every vehicle it sees)
        u = np.minimum(np.maximum((s - self.s_start) / self.length, 0.0), 1.0)
        return self.d_from + (self.d_to - self.d_from) * 0.5 * (1.0 - np.cos(np.pi * u))

    def slope(self, s: float) -> float:
        u = (s - self.s_start) / self.length
        if u <= 0.0 or u >= 1.0:
            return 0.0
        return (self.d_to - self.d_from) * 0.5 * math.pi / self.length * math.sin(math.pi * u)

    def done(self, s: float) -> bool:
        return s >= self.s_start + self.length


@dataclass
class Snapshot:
    """Everything other movers can see at one instant: vehicle boxes and pedestrians, world frame."""

    t: float
    veh_id: np.ndarray        # [N]
    veh_xy: np.ndarray        # [N, 2] box centre
    veh_yaw: np.ndarray
    veh_v: np.ndarray
    veh_len: np.ndarray
    veh_wid: np.ndarray
    veh_cross: np.ndarray     # [N] bool: cross traffic (for box occupancy)
    ped_xy: np.ndarray        # [M, 2]
    ped_vel: np.ndarray       # [M, 2]
    occupied: dict = field(default_factory=dict, repr=False, compare=False)   # _box_occupied's memo

    def without(self, vid: int) -> "Snapshot":
        keep = self.veh_id != vid
        return replace(self, veh_id=self.veh_id[keep], veh_xy=self.veh_xy[keep], veh_yaw=self.veh_yaw[keep],
                       veh_v=self.veh_v[keep], veh_len=self.veh_len[keep], veh_wid=self.veh_wid[keep],
                       veh_cross=self.veh_cross[keep], occupied={})


@dataclass
class Route:
    """What a mover follows: a path, its stop lines, its speed caps and (for the route) its lane plan."""

    path: Path
    stops: list[tuple[float, Intersection, bool]]          # (s of the stop line, intersection, cross phase?)
    limit: Callable[[float], float]
    lane_plan: Callable[[float], int] | None = None
    closures: list[tuple[float, float, float]] = field(default_factory=list)   # (s_start, s_end, d of the lane)
    # (s_lo, s_hi, d_act): caps there (a box's turn, the exit road's curves and limits) are not previewed while
    # the front bumper is more than d_act before s_lo -- the driver acts on its choice at a junction only from
    # its d_act on, so its speed farther out does not tell which way it goes
    gates: list[tuple[float, float, float]] = field(default_factory=list)
    _caps: dict = field(default_factory=dict)

    def caps(self, params: DriverParams) -> np.ndarray:
        """Per-sample speed cap: limit (times the driver's factor) and curve speed."""
        key = (params.speed_factor, params.a_lat)
        if key not in self._caps:
            lim = np.array([self.limit(s) for s in self.path.s[::8]])
            lim = np.repeat(lim, 8)[: self.path.n]
            curve = np.sqrt(params.a_lat / np.maximum(np.abs(self.path.curvature), 1e-4))
            self._caps[key] = np.minimum(lim * params.speed_factor, curve)
        return self._caps[key]

    def preview_floor(self, params: DriverParams, horizon_samples: int) -> np.ndarray:
        """``floor[i]``: the lowest cap among the samples ``i, i + 4, ...`` before ``i + horizon_samples`` (the
        samples :func:`preview_brake` reads from sample ``i``), +inf past the end. Why: where the floor is not
        below the speed, no cap ahead binds and the preview is free without looking at them (most steps)."""
        key = ("floor", params.speed_factor, params.a_lat, horizon_samples)
        if key not in self._caps:
            caps = self.caps(params)
            n, width = len(caps), -(-horizon_samples // 4)
            floor = np.full(n, np.inf)
            for r in range(4):
                lane = np.concatenate([caps[r::4], np.full(width, np.inf)])
                floor[r::4] = np.lib.stride_tricks.sliding_window_view(lane, width)[: len(caps[r::4])].min(1)
            self._caps[key] = floor
        return self._caps[key]


def route_for(world: World, path: Path | None = None, branch_at: Intersection | None = None,
              intent: int | None = None) -> Route:
    """The ego's route, or the branch that leaves the route at ``branch_at`` by option ``intent`` (default:
    the option whose :meth:`World.branch` path is ``path``); the branch's lane plan is that of its option."""
    path = world.route if path is None else path
    cut = branch_at.index if branch_at is not None else None
    its = [it for it in world.intersections if cut is None or it.index <= cut]
    stops = [(it.s_stop, it, False) for it in its if it.light is not None]
    gates = [(it.s_entry, it.s_entry + 2.5 * it.half_size + 60.0, it.d_act) for it in its]
    if branch_at is None:
        limit, plan = world.limit_at, world.lane_plan
    else:
        if intent is None:
            intent = next((o for o in branch_at.options if world.branch(branch_at, o) is path), None)
            if intent is None:
                raise ValueError(f"route_for: the path is not a branch of junction {branch_at.index}; pass intent")
        s_cut = branch_at.s_entry
        choices = {branch_at.index: intent}
        limit = lambda s: world.limit_at(min(s, s_cut))
        plan = lambda s: world.lane_plan(s, choices) if s < s_cut else world.lanes - 1
    closures = [(c.s_start, c.s_end, c.lane * LANE_WIDTH) for c in world.closures
                if branch_at is None or c.s_end < branch_at.s_entry]
    return Route(path, stops, limit, plan, closures, gates)


@dataclass
class MoverState:
    """The state a planner step reads and writes (ego and agents alike)."""

    x: float
    y: float
    yaw: float
    v: float
    a: float
    s: float
    shift: LaneShift
    decisions: dict = field(default_factory=dict)   # intersection index -> True (stop) / False (go) at yellow
    binding: str = "free"

    def copy(self) -> "MoverState":
        # built directly: dataclasses.replace is the largest cost of a rollout step after the planner itself
        sh = self.shift
        return MoverState(self.x, self.y, self.yaw, self.v, self.a, self.s,
                          LaneShift(sh.s_start, sh.d_from, sh.d_to, sh.length), dict(self.decisions), self.binding)

    def d_ref(self, s: float | None = None) -> float:
        return self.shift.d(self.s if s is None else s)

    @property
    def target_lane(self) -> int:
        return int(round(self.shift.d_to / LANE_WIDTH))


def idm_free(v: float, v0: float, p: DriverParams) -> float:
    return p.a_max * (1.0 - (v / max(v0, 0.1)) ** 4)


def idm_interaction(v: float, gap: float, v_obs: float, s0: float, p: DriverParams) -> float:
    s_star = s0 + max(0.0, v * p.headway + v * (v - v_obs) / (2.0 * math.sqrt(p.a_max * p.b_comf)))
    return -p.a_max * (s_star / max(gap, 0.05)) ** 2


def preview_brake(route: Route, s: float, front: float, v: float, p: DriverParams,
                  horizon: float = 110.0) -> tuple[float, str]:
    """Deceleration needed to meet the lowest cap ahead (a lower limit from its sign on, a curve's speed).

    For every sample ahead whose cap is below ``v``, the constant deceleration that reaches the cap there is
    ``(cap^2 - v^2) / (2 dist)``; the driver brakes at the strongest of them once it exceeds ``b_preview / 2``
    (so it coasts into the change and is at the cap when it gets there). Distances are measured from the front
    bumper, which is exact for limits and conservative for curves. Returns (acceleration or 0, what binds)."""
    i0 = int(s / STEP)
    span = int(horizon / STEP)
    if i0 >= route.path.n or (i0 >= 0 and route.preview_floor(p, span)[i0] >= v - 1e-3):
        return 0.0, "free"
    caps = route.caps(p)
    i1 = min(route.path.n, i0 + span)
    idx = np.arange(i0, i1, 4)
    if len(idx) == 0:
        return 0.0, "free"
    c = caps[i0:i1:4] if i0 >= 0 else caps[idx]    # == caps[idx]; a view where it can be
    below = c < v - 1e-3
    pos = None
    for g0, g1, d_act in route.gates:
        if s + front < g0 - d_act:
            if pos is None:
                pos = idx * STEP
            below &= ~((pos >= g0) & (pos <= g1))
    if not below.any():
        return 0.0, "free"
    dist = np.maximum(idx[below] * STEP - s - front, 0.3)
    need = (c[below] ** 2 - v * v) / (2.0 * dist)
    k = int(np.argmin(need))
    if need[k] > -0.5 * p.b_preview:
        return 0.0, "free"
    curve = float(np.sqrt(p.a_lat / max(abs(route.path.curvature[idx[below][k]]), 1e-4)))
    return 1.05 * float(need[k]), ("curve" if curve <= c[below][k] + 1e-6 else "limit")


def _box_occupied(it: Intersection, snap: Snapshot, by_cross: bool) -> bool:
    """Whether a vehicle of the other movement (cross traffic or not) is inside ``it``'s box (memoised on
    the snapshot: the replayed rollouts of a frame all ask it of the same shared snapshots)."""
    key = (it.index, by_cross)
    hit = snap.occupied.get(key)
    if hit is None:
        hit = snap.occupied[key] = _box_occupied_now(it, snap, by_cross)
    return hit


def _box_occupied_now(it: Intersection, snap: Snapshot, by_cross: bool) -> bool:
    sel = snap.veh_cross == by_cross
    if not np.any(sel):
        return False
    rel = snap.veh_xy[sel] - it.centre
    c, s = math.cos(it.heading_in), math.sin(it.heading_in)
    lx, ly = rel[:, 0] * c + rel[:, 1] * s, -rel[:, 0] * s + rel[:, 1] * c
    lim = it.half_size + 2.0
    return bool(np.any((np.abs(lx) < lim) & (np.abs(ly) < lim)))


@dataclass
class Seen:
    """Road users in a path's own coordinates, as a planner step consumes them.

    ``veh [K, 4]``: s of the box centre, d, speed along the path, length (same-direction vehicles only);
    ``ped [M, 3]``: s, d and lateral speed (to the right) of the pedestrians near the path."""

    veh: np.ndarray
    ped: np.ndarray


_NO_VEH, _NO_PED = np.zeros((0, 4)), np.zeros((0, 3))


def _veh_rows(path: Path, xy, yaw, v, length, s: float, lo: float, hi: float) -> np.ndarray:
    if not len(xy):
        return _NO_VEH
    sj, dj = path.project(xy, lo, hi)
    hj = path.heading_at(sj)
    c = np.cos(yaw - hj)
    keep = c > 0.7
    return np.stack([sj, dj, v * c, length], -1)[keep]


def _ped_rows(path: Path, xy, vel, lo: float, hi: float) -> np.ndarray:
    if not len(xy):
        return _NO_PED
    sp, dp = path.project(xy, lo, hi)
    hp = path.heading_at(sp)
    return np.stack([sp, dp, vel[:, 0] * np.sin(hp) - vel[:, 1] * np.cos(hp)], -1)


def perceive(path: Path, snap: Snapshot, x: float, y: float, s: float, peds_only: bool = False) -> Seen:
    """Project the snapshot's vehicles (within 90 m) and pedestrians (within 60 m) onto ``path`` near ``s``."""
    veh = _NO_VEH
    if not peds_only and len(snap.veh_id):
        near = np.hypot(snap.veh_xy[:, 0] - x, snap.veh_xy[:, 1] - y) < 90.0
        if np.any(near):
            veh = _veh_rows(path, snap.veh_xy[near], snap.veh_yaw[near], snap.veh_v[near], snap.veh_len[near], s,
                            s - 5.0, s + 85.0)
    ped = _NO_PED
    if len(snap.ped_xy):
        near = np.hypot(snap.ped_xy[:, 0] - x, snap.ped_xy[:, 1] - y) < 60.0
        if np.any(near):
            ped = _ped_rows(path, snap.ped_xy[near], snap.ped_vel[near], s, s + 60.0)
    return Seen(veh, ped)


def longitudinal(st: MoverState, route: Route, front: float, t: float, snap: Snapshot, seen: Seen,
                 p: DriverParams, is_cross: bool = False, ignore: Sequence[str] = ()) -> tuple[float, str]:
    """IDM acceleration of a mover at ``st.s`` (front bumper ``front`` m ahead) and the obstacle that binds.

    ``seen`` holds the vehicles and pedestrians in path coordinates; ``snap`` is used for box occupancy."""
    v = st.v
    s_front = st.s + front
    caps = route.caps(p)
    v0 = min(route.limit(s_front) * p.speed_factor, float(caps[min(int(st.s / STEP), route.path.n - 1)]))
    a_free = idm_free(v, v0, p)
    a_prev, kind = preview_brake(route, st.s, front, v, p)
    best = min(0.0, a_prev - a_free) if a_prev < 0.0 else 0.0
    d_now, d_to = st.d_ref(), st.shift.d_to
    path = route.path

    def consider(a: float, what: str):
        nonlocal best, kind
        if a < best:
            best = a
            if a < -0.3:     # a far leader's tiny interaction does not make it the binding obstacle
                kind = what

    if "vehicles" not in ignore and len(seen.veh):
        sj, dj = seen.veh[:, 0], seen.veh[:, 1]
        # ahead within 90 m and near the current offset first; the corridor test (the lane offset at each
        # vehicle) only for those, in the same order
        near = np.flatnonzero((sj > st.s) & (sj < st.s + 90.0) & (np.abs(dj - d_now) < 8.0))
        if len(near):
            sn, dn = sj[near], dj[near]
            lat = np.minimum(np.abs(dn - st.shift.d_array(sn)), np.abs(dn - d_to))
            for j in near[lat < CORRIDOR]:
                consider(idm_interaction(v, sj[j] - seen.veh[j, 3] / 2 - s_front, seen.veh[j, 2], p.s0, p),
                         "vehicle")
    for s_stop, it, cross in route.stops:
        if "lights" in ignore:
            break
        dist = s_stop - s_front
        if dist < -0.05 or dist > 120.0:
            continue
        state = it.light.state(t, cross=cross)
        if state == 0:
            st.decisions.pop(it.index, None)
            # keep out of a box the other movement still occupies
            if dist < 25.0 and _box_occupied(it, snap, by_cross=not is_cross):
                consider(idm_interaction(v, dist, 0.0, p.s0_stop, p), "box")
            continue
        if state == 1 and it.index not in st.decisions:
            st.decisions[it.index] = dist > v * v / (2.0 * p.b_yellow) + 1.0
        if state == 2 or st.decisions.get(it.index, True):
            consider(idm_interaction(v, dist, 0.0, p.s0_stop, p), "light")
    if "pedestrians" not in ignore and len(seen.ped):
        for sp, dp, vd in seen.ped:
            if sp <= s_front - 0.5 or sp >= path.length - 1.0 or sp > s_front + 60.0:
                continue
            dref = st.d_ref(sp)
            lat = min(abs(dp - dref), abs(dp + vd - dref), abs(dp + 2.0 * vd - dref))
            if lat < CORRIDOR + 0.3:
                consider(idm_interaction(v, sp - 2.0 - s_front, 0.0, p.s0_stop, p), "pedestrian")
    for c0, c1, dc in route.closures:
        if "closures" in ignore:
            break
        if abs(d_to - dc) < 1.0 and c0 - 3.0 - s_front > -0.5 and c0 - s_front < 80.0 and st.s < c1:
            consider(idm_interaction(v, c0 - 3.0 - s_front, 0.0, p.s0_stop, p), "closure")
    a = max(A_MIN, min(p.a_max, a_free + best))
    return a, kind


def stop_guard(st: MoverState, route: Route, front: float, t: float, v_new: float, dt: float,
               ignore: Sequence[str] = ()) -> float:
    """Cap the new speed so the front bumper does not pass a stop line that must be respected this step."""
    if "lights" in ignore:
        return v_new
    s_front = st.s + front
    for s_stop, it, cross in route.stops:
        dist = s_stop - s_front
        if dist < -0.05 or dist > 30.0:
            continue
        state = it.light.state(t + dt, cross=cross)
        must_stop = state == 2 or (state == 1 and st.decisions.get(it.index, True))
        if must_stop and dist >= -0.05:
            v_new = min(v_new, max(0.0, 2.0 * max(dist - 0.05, 0.0) / dt - st.v))
    return v_new


LANE_WAIT_DECEL = 1.0      # m/s^2: how the ego eases off while the lane its plan wants is taken


def lane_clear(st: MoverState, seen: Seen, d_target: float) -> bool:
    """No same-direction vehicle in the target lane from 18 m behind to 22 m ahead."""
    if not len(seen.veh):
        return True
    sj, dj = seen.veh[:, 0], seen.veh[:, 1]
    return not bool(np.any((np.abs(dj - d_target) < 2.5) & (sj > st.s - 18.0) & (sj < st.s + 22.0)))


def ego_step(st: MoverState, route: Route, t: float, snap: Snapshot, p: DriverParams, dt: float,
             ignore: Sequence[str] = (), d_force: float | None = None, seen: Seen | None = None) -> MoverState:
    """Advance the ego by ``dt``: lane plan, IDM, speed cap, stop-line guard, pure pursuit, bicycle model.

    ``seen`` (precomputed path coordinates of the road users) defaults to projecting ``snap``. ``d_force``
    replaces the lane offset (a rollout that drifts out of its lane, for the unsafe rated variant).
    """
    st = st.copy()
    path = route.path
    if seen is None:
        seen = perceive(path, snap, st.x, st.y, st.s)
    blocked = False
    if route.lane_plan is not None and d_force is None:
        want = route.lane_plan(st.s) * LANE_WIDTH
        if abs(want - st.shift.d_to) > 0.1 and st.shift.done(st.s):
            if lane_clear(st, seen, want):
                st.shift = LaneShift(st.s, st.shift.d_to, want, max(25.0, 2.5 * st.v))
            else:
                blocked = True
    if d_force is not None and abs(st.shift.d_to - d_force) > 0.1:
        st.shift = LaneShift(st.s, st.d_ref(), d_force, max(20.0, 2.0 * st.v))
    a, kind = longitudinal(st, route, EGO_FRONT, t, snap, seen, p, ignore=ignore)
    v_new = max(0.0, st.v + a * dt)
    if "limits" not in ignore:
        v_new = min(v_new, route.limit(st.s + EGO_FRONT + st.v * dt))
    v_new = stop_guard(st, route, EGO_FRONT, t, v_new, dt, ignore)
    if blocked:
        # the lane it needs is taken beside it: ease off so the car there passes, instead of riding alongside
        # into the junction in the wrong lane (generator 4 found a left turn made from the right lane across a
        # car going straight in the left one, while a curve held both at the same speed)
        v_new = min(v_new, max(0.0, st.v - LANE_WAIT_DECEL * dt))
    a = (v_new - st.v) / dt
    # pure pursuit on the offset path
    ld = min(max(2.0 + 0.8 * st.v, 4.0), 16.0)
    s_t = min(st.s + ld, path.length)
    tx, ty, _ = path.point1(s_t, st.d_ref(s_t))
    alpha = math.atan2(ty - st.y, tx - st.x) - st.yaw
    dist = max(math.hypot(tx - st.x, ty - st.y), 1.0)
    kappa = max(-MAX_KAPPA, min(MAX_KAPPA, 2.0 * math.sin(alpha) / dist))
    bicycle_step(st, path, v_new, a, kappa, dt)
    st.binding = kind
    return st


def bicycle_step(st: MoverState, path: Path, v_new: float, a: float, kappa: float, dt: float) -> None:
    """The vehicle model, in place: a kinematic bicycle about the rear axle driven at the mean of the old and
    new speed along an arc of curvature ``kappa`` for ``dt``, then the arc length on ``path`` re-projected.
    Shared by the world's driver (:func:`ego_step`) and the closed loop's tracking controller, so a planned
    trajectory is followed by the very vehicle the world simulates."""
    v_mid = 0.5 * (st.v + v_new)
    st.x += v_mid * math.cos(st.yaw + 0.5 * v_mid * kappa * dt) * dt
    st.y += v_mid * math.sin(st.yaw + 0.5 * v_mid * kappa * dt) * dt
    st.yaw += v_mid * kappa * dt
    st.v, st.a = v_new, a
    st.s = path.project1(st.x, st.y, st.s - 1.0, st.s + v_mid * dt + 3.0)


def replay_seen(path: Path, log, k: int, steps: int, s0: float) -> list[Seen]:
    """What the ego would perceive along ``path`` at log steps ``k .. k + steps`` (batched projections)."""
    kk = np.minimum(np.arange(k, k + steps + 1), log.steps - 1)
    reach = float(log.ego[k, 3]) * steps * log.dt + 0.5 * 2.0 * (steps * log.dt) ** 2   # at most a_max ~ 2
    lo, hi = s0 - 10.0, min(s0 + reach + 90.0, path.length)
    centre = path.point(0.5 * (lo + hi))
    radius = 0.5 * (hi - lo) + 20.0
    alive = (log.veh[kk, :, 5] > 0.5) & (np.hypot(log.veh[kk, :, 0] - centre[0], log.veh[kk, :, 1] - centre[1])
                                          < radius)                  # [S, N]
    si, ni = np.nonzero(alive)
    v = log.veh[kk[si], ni]
    rows = np.zeros((0, 4))
    if len(si):
        sj, dj = path.project(v[:, :2], lo, hi)
        c = np.cos(v[:, 2] - path.heading_at(sj))
        rows = np.stack([sj, dj, v[:, 3] * c, log.veh_size[ni, 0]], -1)
        keep = c > 0.7
        si, rows = si[keep], rows[keep]
    m = log.ped.shape[1]
    ped_rows = np.zeros((len(kk), 0, 3))
    if m:
        pts = log.ped[kk].reshape(-1, 4)
        sp, dp = path.project(pts[:, :2], lo, hi)
        hp = path.heading_at(sp)
        ped_rows = np.stack([sp, dp, pts[:, 2] * np.sin(hp) - pts[:, 3] * np.cos(hp)], -1).reshape(len(kk), m, 3)
    split = np.searchsorted(si, np.arange(len(kk) + 1))
    return [Seen(rows[split[j]:split[j + 1]], ped_rows[j]) for j in range(len(kk))]


def rollout(st: MoverState, route: Route, t0: float, steps: int, snapshots: Callable[[int], Snapshot],
            p: DriverParams, dt: float, ignore: Sequence[str] = (), d_force: float | None = None,
            seen: list[Seen] | None = None, states: list[MoverState] | None = None) -> np.ndarray:
    """Run the ego alone against replayed agents; returns the rear-axle poses ``[steps + 1, 4]`` (x, y, yaw, v).

    ``seen`` (from :func:`replay_seen`) skips the per-step projections of the replayed road users; ``states``,
    if given, receives the planner state after every step (binding, lane shift: what the state labeller
    reads)."""
    out = np.empty((steps + 1, 4))
    out[0] = st.x, st.y, st.yaw, st.v
    for k in range(steps):
        st = ego_step(st, route, t0 + k * dt, snapshots(k), p, dt, ignore, d_force,
                      seen=None if seen is None else seen[k])
        out[k + 1] = st.x, st.y, st.yaw, st.v
        if states is not None:
            states.append(st)
    return out
