"""The static world: a route through straights, curves and intersections, and everything painted or posted on it.

The ego always drives on the *route*: the centreline of lane 0 (the lane next to the road's centre line, on the
right of it -- traffic keeps right) built by a turtle from straight and arc pieces. A road has ``lanes`` lanes
per direction; lane k's centre lies ``k * LANE_WIDTH`` to the right of lane 0, so every position on a road is
``(s, d)``: arc length along the route and lateral offset to the right of lane 0. The road's centre line is at
``d = -LANE_WIDTH / 2``.

An intersection is a square box of half size ``lanes * LANE_WIDTH + CORNER`` whose arms leave in the approach
direction, to the left and to the right (a crossing has all three, a T junction two). Inside the box the route
is a quarter circle (left or right turn) or a straight line; the other options are kept as *branch paths* so
that the planner can be run under another intent (counterfactual futures for the intent probe and the
wrong-intent rated trajectory). A route only turns so that its heading stays within ``MAX_DRIFT`` of the start,
and a layout whose pieces overlap is redrawn, so the world is always a drivable, non-self-intersecting network.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

LANE_WIDTH = 3.5
SHOULDER = 2.5            # paved shoulder beyond the edge line (parked cars stand here)
STEP = 0.25               # path sampling interval, m
CORNER = 6.0              # box half size beyond the carriageway: sets the turn radii
STOP_OFFSET = 1.5         # stop line, m before the box
ARM_LENGTH = 90.0         # drawn length of a side arm
BRANCH_LENGTH = 160.0     # length of a branch path beyond its box (only for counterfactual rollouts)
MAX_DRIFT = math.radians(100.0)
# Every approach ends within ALIGN of its stretch's start heading (the heading out of the previous box; 0 for
# the first): the curves of a stretch are undone by ALIGN_RADIUS arcs before its straight approach. Why: at the
# first box both turns are then within MAX_DRIFT, so its options are the kind's (generator 3 drew the approach
# heading freely, and at 70-75 % of first boxes one of the turns was excluded: no right turn in a 24-sequence
# train split).
ALIGN = math.radians(10.0)
ALIGN_RADIUS = 90.0
LIMITS_KMH = (30, 40, 50, 60)
# When the driver acts on its choice at a junction, and when the navigation cue is shown, in seconds at the
# approach's speed limit v (Intersection.d_* hold the distances, front bumper to the box edge, in m):
# - the braking for the turn and for the exit road's caps starts ACT_S * v before the box (>= 25 m),
# - the lane change to the left lane before a left turn LANE_S * v + 5 m before it (needs ~2.5 v m),
# - the cue is shown from (CUE_END_S + CUE_S) * v to CUE_END_S * v before the box.
# So there are frames, 3 s after the cue has gone, whose motion so far is the same whatever the choice while
# their 5 s future already depends on it; frames.py finds them with counterfactual rollouts.
ACT_S, LANE_S, CUE_END_S, CUE_S = 2.4, 3.5, 7.5, 2.5
EGO_FRONT = 3.8           # the ego's rear axle -> front bumper (the planner's; the lane plan reads rear-axle s)

GO_STRAIGHT, GO_LEFT, GO_RIGHT = 1, 2, 3
KINDS = {  # intersection kind -> options (WOD EgoIntent)
    "cross": (GO_STRAIGHT, GO_LEFT, GO_RIGHT),
    "tee_lr": (GO_LEFT, GO_RIGHT),
    "tee_sl": (GO_STRAIGHT, GO_LEFT),
    "tee_sr": (GO_STRAIGHT, GO_RIGHT),
}
_TURN = {GO_STRAIGHT: 0.0, GO_LEFT: math.pi / 2, GO_RIGHT: -math.pi / 2}


def kmh_to_ms(v: float) -> float:
    return v / 3.6


def left_normal(heading):
    return np.stack([-np.sin(heading), np.cos(heading)], -1)


def right_normal(heading):
    return np.stack([np.sin(heading), -np.cos(heading)], -1)


def _sq_dist(px: np.ndarray, py: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Squared distances of points (``px``, ``py`` [N, 1]) to ``xy`` [K, 2] or [N, K, 2]: ``dx^2 + dy^2``, in
    place (the same sums as a dot product over the last axis, with half the temporaries)."""
    dx, dy = px - xy[..., 0], py - xy[..., 1]
    dx *= dx
    dy *= dy
    dx += dy
    return dx


class Path:
    """A polyline sampled every ``STEP`` metres: positions, heading and signed curvature (left > 0) per sample."""

    def __init__(self, xy: np.ndarray, heading: np.ndarray, curvature: np.ndarray):
        self.xy, self.heading, self.curvature = xy, heading, curvature
        self.n = len(xy)
        self.length = (self.n - 1) * STEP
        self.s = np.arange(self.n) * STEP

    @classmethod
    def from_samples(cls, xy, heading, curvature) -> "Path":
        """Resample a dense, not necessarily uniform, polyline to uniform ``STEP`` spacing."""
        xy, heading, curvature = (np.asarray(a, np.float64) for a in (xy, heading, curvature))
        seg = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        keep = np.concatenate([[True], seg > 1e-9])
        xy, heading, curvature = xy[keep], np.unwrap(heading[keep]), curvature[keep]
        s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
        su = np.arange(0.0, s[-1] + 1e-9, STEP)
        return cls(np.stack([np.interp(su, s, xy[:, 0]), np.interp(su, s, xy[:, 1])], -1),
                   np.interp(su, s, heading), np.interp(su, s, curvature))

    def _interp(self, s, arr):
        f = np.clip(np.asarray(s, np.float64) / STEP, 0.0, self.n - 1.000001)
        i = f.astype(np.int64)
        w = f - i
        if arr.ndim == 2:
            w = w[..., None]
        return arr[i] * (1 - w) + arr[i + 1] * w

    def point(self, s, d=0.0):
        """World position of ``(s, d)`` (d to the right); broadcasts."""
        s = np.asarray(s, np.float64)
        h = self._interp(s, self.heading)
        return self._interp(s, self.xy) + np.asarray(d, np.float64)[..., None] * right_normal(h)

    def heading_at(self, s):
        return self._interp(s, self.heading)

    def point1(self, s: float, d: float = 0.0) -> tuple[float, float, float]:
        """Scalar fast path of :meth:`point` and :meth:`heading_at`: (x, y, heading) at ``(s, d)``."""
        f = min(max(s / STEP, 0.0), self.n - 1.000001)
        i = int(f)
        w = f - i
        x = self.xy[i, 0] * (1 - w) + self.xy[i + 1, 0] * w
        y = self.xy[i, 1] * (1 - w) + self.xy[i + 1, 1] * w
        h = self.heading[i] * (1 - w) + self.heading[i + 1] * w
        return x + d * math.sin(h), y - d * math.cos(h), h

    def curvature_at(self, s):
        return self._interp(s, self.curvature)

    def project1(self, x: float, y: float, s_lo: float, s_hi: float) -> float:
        """Scalar fast path of :meth:`project` for a short window: the closest arc length only."""
        i0 = max(0, int(s_lo / STEP))
        i1 = min(self.n, int(s_hi / STEP) + 2)
        seg = self.xy[i0:i1]
        j = int(np.argmin((seg[:, 0] - x) ** 2 + (seg[:, 1] - y) ** 2))
        h = self.heading[i0 + j]
        along = (x - seg[j, 0]) * math.cos(h) + (y - seg[j, 1]) * math.sin(h)
        return min(max((i0 + j) * STEP + along, 0.0), self.length)

    def project(self, points: np.ndarray, s_lo: float, s_hi: float):
        """Closest ``(s, d)`` of ``points [N, 2]`` on the part ``[s_lo, s_hi]`` of the path (d to the right)."""
        i0 = int(max(0, math.floor(s_lo / STEP)))
        i1 = int(min(self.n, math.ceil(s_hi / STEP) + 1))
        if i1 - i0 < 2:
            i0, i1 = max(0, min(i0, self.n - 2)), max(2, min(i1, self.n))
        # coarse search every 4th sample, then refine around the coarse minimum. The squared distances are
        # formed per coordinate in place (dx^2 + dy^2, the same sums as a dot product over the last axis):
        # the projections of the replayed road users are the largest array work of a rollout, and this
        # halves their temporaries
        px, py = points[:, 0:1], points[:, 1:2]
        cand = (np.argmin(_sq_dist(px, py, self.xy[i0:i1:4]), axis=1) * 4 + i0)[:, None] + np.arange(-4, 5)
        np.clip(cand, i0, i1 - 1, out=cand)
        j = cand[np.arange(len(points)), np.argmin(_sq_dist(px, py, self.xy[cand]), axis=1)]
        base = self.xy[j]
        h = self.heading[j]
        rx, ry = points[:, 0] - base[:, 0], points[:, 1] - base[:, 1]
        s = np.clip(j * STEP + (rx * np.cos(h) + ry * np.sin(h)), 0.0, self.length)
        rn = right_normal(h)
        d = rx * rn[:, 0] + ry * rn[:, 1]
        return s, d


class _Turtle:
    """Builds a path from straight and arc pieces; records the pieces so a prefix can be replayed."""

    def __init__(self, xy=(0.0, 0.0), heading=0.0):
        self.xy = np.array(xy, np.float64)
        self.heading = float(heading)
        self.pts, self.hds, self.ks = [self.xy.copy()], [self.heading], [0.0]
        self.length = 0.0
        self.ops: list[tuple] = []

    def straight(self, length: float) -> None:
        self.ops.append(("straight", length))
        n = max(2, int(math.ceil(length / 0.1)))
        t = np.linspace(0.0, length, n + 1)[1:]
        u = np.array([math.cos(self.heading), math.sin(self.heading)])
        self.pts.extend(self.xy + t[:, None] * u)
        self.hds.extend([self.heading] * n)
        self.ks.extend([0.0] * n)
        self.xy = self.xy + length * u
        self.length += length

    def arc(self, radius: float, angle: float) -> None:
        """Circular arc of ``radius``, turning by ``angle`` (left > 0)."""
        self.ops.append(("arc", radius, angle))
        sgn = 1.0 if angle > 0 else -1.0
        centre = self.xy + sgn * radius * left_normal(self.heading)
        n = max(2, int(math.ceil(radius * abs(angle) / 0.1)))
        th = np.linspace(0.0, angle, n + 1)[1:]
        h = self.heading + th
        self.pts.extend(centre - sgn * radius * left_normal(h))
        self.hds.extend(h)
        self.ks.extend([sgn / radius] * n)
        self.xy = centre - sgn * radius * left_normal(self.heading + angle)
        self.heading += angle
        self.length += radius * abs(angle)

    def replay(self, ops) -> None:
        for op in ops:
            getattr(self, op[0])(*op[1:])

    def path(self) -> Path:
        return Path.from_samples(np.array(self.pts), np.array(self.hds), np.array(self.ks))


@dataclass
class LightCycle:
    """A fixed-time signal: the route's approach gets green, yellow, then red while the cross road runs."""

    green: float
    yellow: float
    all_red: float
    cross_green: float
    offset: float

    @property
    def period(self) -> float:
        return self.green + 2 * self.yellow + 2 * self.all_red + self.cross_green

    def state(self, t: float, cross: bool = False) -> int:
        """0 green, 1 yellow, 2 red for the route's approach (or the cross road)."""
        p = (t + self.offset) % self.period
        if cross:
            p = (p - self.green - self.yellow - self.all_red) % self.period
            g = self.cross_green
        else:
            g = self.green
        return 0 if p < g else 1 if p < g + self.yellow else 2


@dataclass
class Intersection:
    index: int
    kind: str
    choice: int                  # WOD intent the route takes here
    centre: np.ndarray
    heading_in: float            # route heading when entering
    half_size: float
    s_entry: float               # route arc length at the box edge (lane 0)
    s_exit: float
    light: LightCycle | None
    op_index: int                # turtle ops before the box (for branch paths)
    d_act: float = 25.0          # the driver acts on the choice from here (m before the box, front bumper)
    d_lane: float = 25.0         # the lane change before a left turn starts here
    d_cue_end: float = 60.0      # the navigation cue is shown from d_cue_start to d_cue_end
    d_cue_start: float = 90.0

    def set_timing(self, v_limit: float) -> None:
        """Distances of the driver's acting and of the cue from the approach's speed limit (m/s)."""
        self.d_act = max(25.0, ACT_S * v_limit)
        self.d_lane = max(self.d_act, LANE_S * v_limit + 5.0)
        self.d_cue_end = CUE_END_S * v_limit
        self.d_cue_start = self.d_cue_end + max(30.0, CUE_S * v_limit)

    @property
    def options(self) -> tuple[int, ...]:
        return KINDS[self.kind]

    @property
    def s_stop(self) -> float:
        return self.s_entry - STOP_OFFSET

    def arm_headings(self) -> dict[int, float]:
        """Heading of every road leaving the box (route exit included), keyed by the intent that takes it."""
        return {o: self.heading_in + _TURN[o] for o in self.options}


@dataclass
class SpeedZone:
    s_start: float
    limit: float                 # m/s
    limit_kmh: int
    sign_xy: np.ndarray | None   # None for the zone the sequence starts in before its first sign
    sign_heading: float = 0.0    # the plate's face looks along this heading (towards approaching traffic)


@dataclass
class Crosswalk:
    s: float
    xy: np.ndarray
    heading: float               # route heading at the crosswalk


@dataclass
class Closure:
    """Construction: lane ``lane`` is closed over ``[s_start, s_end]`` of the route."""

    s_start: float
    s_end: float
    lane: int


@dataclass
class World:
    lanes: int
    route: Path
    ops: list
    intersections: list[Intersection]
    stretches: list[tuple[float, float]]        # route arc-length ranges between boxes
    zones: list[SpeedZone]
    crosswalks: list[Crosswalk] = field(default_factory=list)
    closures: list[Closure] = field(default_factory=list)
    _branches: dict = field(default_factory=dict)

    @property
    def half_width(self) -> float:
        """Carriageway of one direction (edge line to centre line)."""
        return self.lanes * LANE_WIDTH

    def zone_at(self, s: float) -> SpeedZone:
        z = self.zones[0]
        for zone in self.zones:
            if zone.s_start <= s:
                z = zone
        return z

    def limit_at(self, s: float) -> float:
        return self.zone_at(s).limit

    def next_intersection(self, s: float) -> Intersection | None:
        """The first intersection whose box the point ``s`` has not yet left."""
        for it in self.intersections:
            if s < it.s_exit:
                return it
        return None

    def lane_plan(self, s: float, choices: dict[int, int] | None = None) -> int:
        """The lane the ego wants to be in at ``s``: the right lane, except from ``d_lane`` m before a left turn
        (until 20 m after its box) and around a closure. ``choices`` ({junction index: intent}) replaces the
        route's choice at those junctions (the lane plan of a branch that takes another option)."""
        if self.lanes == 1:
            return 0
        for it in self.intersections:
            choice = it.choice if choices is None else choices.get(it.index, it.choice)
            if choice == GO_LEFT and it.s_entry - it.d_lane - EGO_FRONT <= s <= it.s_exit + 20.0:
                return 0
        for c in self.closures:
            if c.s_start - 60.0 <= s <= c.s_end + 10.0:
                return 0
        return self.lanes - 1

    def branch(self, it: Intersection, intent: int) -> Path:
        """The path that follows the route up to ``it`` and then takes ``intent`` (the route itself for its choice)."""
        if intent == it.choice:
            return self.route
        key = (it.index, intent)
        if key not in self._branches:
            t = _Turtle()
            t.replay(self.ops[:it.op_index])
            _box_turn(t, it.half_size, intent)
            t.straight(BRANCH_LENGTH)
            self._branches[key] = t.path()
        return self._branches[key]


    def u_turn_branch(self, it: Intersection) -> Path | None:
        """The path that follows the route up to ``it`` and turns back inside its box onto the opposite
        carriageway, or None where the road does not allow it. Why only on two-lane roads: the path is lane 0's
        (a half circle of radius LANE_WIDTH / 2 into the oncoming lane 0) and the ego drives it from the right
        lane (d = LANE_WIDTH), a circle of radius 1.5 LANE_WIDTH = 5.25 m into the oncoming outer lane -- above
        the planner's tightest turn (|kappa| <= 0.2 /m, 5 m); on one lane per direction it would need 1.75 m.
        Used for the alternative futures only: the logged route never turns back (``MAX_DRIFT``)."""
        if self.lanes < 2:
            return None
        key = (it.index, "u_turn")
        if key not in self._branches:
            t = _Turtle()
            t.replay(self.ops[:it.op_index])
            n0 = len(t.ks)
            t.arc(LANE_WIDTH / 2, math.pi)
            n1 = len(t.ks)
            # the speed caps read the curvature of the line the ego drives (d = LANE_WIDTH: radius 5.25 m),
            # not lane 0's 1.75 m, which would cap the turn at 1.9 instead of 3.2 m/s
            t.ks[n0:n1] = [1.0 / (1.5 * LANE_WIDTH)] * (n1 - n0)
            t.straight(BRANCH_LENGTH)
            self._branches[key] = t.path()
        return self._branches[key]


def _box_turn(t: _Turtle, half: float, intent: int) -> None:
    r = LANE_WIDTH / 2
    if intent == GO_STRAIGHT:
        t.straight(2 * half)
    elif intent == GO_LEFT:
        t.arc(half + r, math.pi / 2)
    else:
        t.arc(half - r, -math.pi / 2)


@dataclass(frozen=True)
class RoadStyle:
    """How a cluster shapes the route."""

    n_intersections: tuple[int, int] = (1, 2)
    first_stretch: tuple[float, float] = (60.0, 110.0)
    stretch: tuple[float, float] = (110.0, 170.0)
    p_cross: float = 0.7
    p_signal: float = 0.6


def build_world(rng: np.random.Generator, lanes: int, length: float, style: RoadStyle,
                limits_kmh: list[int], first_sign_s: float, first_box_s: float,
                first_choice: int | None = None) -> World:
    """Draw a route of at least ``length`` m with its boxes and speed zones (``limits_kmh[k]`` in zone k, the
    first sign at ``first_sign_s``); the first box comes after ``first_box_s`` and, if ``first_choice`` is
    given, the route takes that option there (a crossing where the drawn kind lacks it). Redrawn until nothing
    overlaps."""
    for _ in range(50):
        world = _draw_world(rng, lanes, length, style, limits_kmh, first_sign_s, first_box_s, first_choice)
        if not _overlaps(world):
            return world
    raise RuntimeError("could not draw a non-overlapping road layout in 50 attempts")


def _draw_world(rng, lanes, length, style: RoadStyle, limits, first_sign_s, first_box_s, first_choice=None) -> World:
    half = lanes * LANE_WIDTH + CORNER
    t = _Turtle()
    intersections: list[Intersection] = []
    stretches = []
    n_int = int(rng.integers(style.n_intersections[0], style.n_intersections[1] + 1))
    stretch_start = 0.0
    k = 0
    while True:
        lo, hi = style.first_stretch if k == 0 else style.stretch
        target = rng.uniform(lo, hi) + (first_box_s if k == 0 else 0.0)
        last = k >= n_int
        if last:
            target = max(target, length - t.length)
        _stretch(t, rng, target, t.heading)
        if last:
            stretches.append((stretch_start, t.length))
            break
        stretches.append((stretch_start, t.length))
        kind = str(rng.choice(list(KINDS), p=_kind_probs(style.p_cross)))
        if k == 0 and first_choice is not None and first_choice not in KINDS[kind]:
            kind = "cross"
        drift = t.heading
        options = [o for o in KINDS[kind] if abs(drift + _TURN[o]) <= MAX_DRIFT]
        # uniform over the options: straight, left and right are equally likely (the T junctions' pairs are
        # symmetric), so the intent and memory probes are balanced and no prior on the turn can be learned;
        # the first box's choice is dealt by the sequence index (frames.sequence_plan), which balances it in
        # small splits too (the draw is still made: the later boxes keep their random streams)
        choice = int(options[int(rng.integers(len(options)))])
        if k == 0 and first_choice is not None:
            choice = int(first_choice)
        centre = t.xy + half * np.array([math.cos(t.heading), math.sin(t.heading)]) + \
            (LANE_WIDTH / 2) * left_normal(t.heading)
        light = None
        if rng.uniform() < style.p_signal:
            light = LightCycle(green=rng.uniform(7.0, 12.0), yellow=3.0, all_red=1.0,
                               cross_green=rng.uniform(4.0, 7.0), offset=0.0)
            light.offset = float(rng.uniform(0.0, light.period))
        it = Intersection(index=k, kind=kind, choice=choice, centre=centre, heading_in=t.heading, half_size=half,
                          s_entry=t.length, s_exit=0.0, light=light, op_index=len(t.ops))
        _box_turn(t, half, choice)
        it.s_exit = t.length
        intersections.append(it)
        stretch_start = t.length
        k += 1
    route = t.path()
    world = World(lanes=lanes, route=route, ops=t.ops, intersections=intersections, stretches=stretches, zones=[])
    world.zones = _draw_zones(rng, world, limits, first_sign_s)
    for it in intersections:
        it.set_timing(world.limit_at(it.s_entry - 1.0))
    return world


def _kind_probs(p_cross: float) -> list[float]:
    q = (1.0 - p_cross) / 3.0
    return [p_cross, q, q, q]


def _align_arc(dev: float) -> float:
    """Length of the arc that brings a heading ``dev`` off its stretch's start heading back (0 within ALIGN)."""
    return ALIGN_RADIUS * abs(dev) if abs(dev) > ALIGN else 0.0


def _stretch(t: _Turtle, rng, target: float, h0: float) -> None:
    """Straights and gentle curves, always ending in a straight approach of >= 35 m whose heading is within
    ``ALIGN`` of ``h0`` (the heading the stretch starts with); the curve that undoes the drift counts in the
    stretch's length, so the boxes stay where the cluster's style puts them."""
    start = t.length
    t.straight(rng.uniform(20.0, 35.0))
    while t.length - start + _align_arc(t.heading - h0) < target - 40.0:
        if rng.uniform() < 0.5:
            t.straight(rng.uniform(15.0, 45.0))
        else:
            radius = rng.uniform(45.0, 140.0)
            angle = math.radians(rng.uniform(15.0, 45.0))
            # curve back towards the start heading once it has drifted, so the route never loops
            sgn = -np.sign(t.heading) if abs(t.heading) > math.radians(25.0) else rng.choice([-1.0, 1.0])
            bound = MAX_DRIFT - math.radians(10.0)
            angle = float(np.clip(t.heading + float(sgn) * angle, -bound, bound) - t.heading)
            if abs(angle) > math.radians(5.0):
                t.arc(radius, angle)
    dev = t.heading - h0
    if abs(dev) > ALIGN:
        t.arc(ALIGN_RADIUS, -dev)
    t.straight(max(35.0, target - (t.length - start)))


def draw_limits(rng: np.random.Generator, n_zones: int) -> list[int]:
    """Speed limits (km/h) of consecutive zones, each different from the one before."""
    limits = [int(rng.choice(LIMITS_KMH))]
    for _ in range(n_zones - 1):
        limits.append(int(rng.choice([v for v in LIMITS_KMH if v != limits[-1]])))
    return limits


def _draw_zones(rng, world: World, limits: list[int], first_sign_s: float) -> list[SpeedZone]:
    """Zone 0 (no sign) covers the start; each later zone starts at a sign on a straight part of a stretch."""
    zones = [SpeedZone(0.0, kmh_to_ms(limits[0]), limits[0], None)]
    s = first_sign_s
    for lim in limits[1:]:
        s = free_spot(world, s, margin=18.0)
        if s is None:
            break
        h = float(world.route.heading_at(s))
        d = world.half_width - LANE_WIDTH / 2 + SHOULDER + 1.0
        zones.append(SpeedZone(s, kmh_to_ms(lim), lim, world.route.point(s, d), h + math.pi))
        s += rng.uniform(110.0, 220.0)
    return zones


def free_spot(world: World, s: float, margin: float, avoid: list[float] = (), avoid_margin: float = 0.0,
              straight: float | None = 8.0) -> float | None:
    """The first ``s' >= s`` on a straight part (``straight`` m; None: anywhere) of a stretch, ``margin`` m from
    every box and ``avoid_margin`` m from every arc length in ``avoid`` (signs, crosswalks, ...); None if none."""
    route = world.route
    while s < route.length - 30.0:
        ok = all(not (it.s_entry - margin - 10.0 <= s <= it.s_exit + margin) for it in world.intersections)
        ok = ok and all(abs(s - a) >= avoid_margin for a in avoid)
        if ok and (straight is None or
                   np.all(np.abs(route.curvature[int(s / STEP):int((s + straight) / STEP) + 1]) < 1e-6)):
            return s
        s += 2.0
    return None


def path_from_points(xy: np.ndarray) -> Path:
    """A path through dense points, heading and curvature by finite differences."""
    d = np.gradient(xy, axis=0)
    h = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    ds = np.maximum(np.linalg.norm(d, axis=1), 1e-9)
    return Path.from_samples(xy, h, np.gradient(h) / ds)


# --------------------------------------------------------------------------------------------- layout checks


def arms(world: World) -> list[tuple[int, np.ndarray, float]]:
    """Side arms: (intersection index, start point on the road centre line at the box edge, heading)."""
    out = []
    for it in world.intersections:
        for intent, h in it.arm_headings().items():
            if intent == it.choice:
                continue
            u = np.array([math.cos(h), math.sin(h)])
            out.append((it.index, it.centre + it.half_size * u, h))
    return out


ROAD_LINE_KINDS = ("edge", "centre", "lane")


def _in_a_box(world: World, xy: np.ndarray) -> np.ndarray:
    """[N] True where a point lies inside an intersection box (where no line is painted)."""
    inside = np.zeros(len(xy), bool)
    for it in world.intersections:
        u = np.array([math.cos(it.heading_in), math.sin(it.heading_in)])
        d = xy - it.centre
        along, across = d @ u, d @ np.array([-u[1], u[0]])
        inside |= (np.abs(along) < it.half_size) & (np.abs(across) < it.half_size)
    return inside


def _runs(xy: np.ndarray, keep: np.ndarray) -> list[np.ndarray]:
    """The maximal runs of ``keep`` as separate polylines (at least two points each)."""
    out, start = [], None
    for i, k in enumerate(np.r_[keep, False]):
        if k and start is None:
            start = i
        elif not k and start is not None:
            if i - start >= 2:
                out.append(xy[start:i])
            start = None
    return out


def road_lines(world: World, s0: float, s1: float, step: float = 2.0, arm_length: float = 40.0
               ) -> list[tuple[str, np.ndarray]]:
    """The painted road along the route between arc lengths ``s0`` and ``s1`` (world frame, metres), for
    bird's-eye views: ``(kind, xy [N, 2])`` polylines of :data:`ROAD_LINE_KINDS` -- the two outer ``edge``
    lines, the ``centre`` line between the directions and the ``lane`` dividers of both directions -- broken
    inside intersection boxes, plus the edges and centre line of every side arm (``arm_length`` m out of its
    box) whose box lies in the range."""
    s0, s1 = max(float(s0), 0.0), min(float(s1), float(world.route.s[-1]))
    out: list[tuple[str, np.ndarray]] = []
    if s1 - s0 < step:
        return out
    s = np.arange(s0, s1 + 1e-9, step)
    c = -LANE_WIDTH / 2                                   # the centre line's offset from lane 0
    offsets = [("edge", c - world.half_width), ("edge", c + world.half_width), ("centre", c)]
    offsets += [("lane", c + sign * k * LANE_WIDTH) for k in range(1, world.lanes) for sign in (1, -1)]
    for kind, d in offsets:
        xy = np.asarray(world.route.point(s, d), np.float64).reshape(-1, 2)
        out += [(kind, run) for run in _runs(xy, ~_in_a_box(world, xy))]
    t = np.arange(0.0, arm_length + 1e-9, step)
    for index, start, heading in arms(world):
        it = world.intersections[index]
        if not s0 - it.half_size <= it.s_entry <= s1 + it.half_size:
            continue
        u, r = np.array([math.cos(heading), math.sin(heading)]), right_normal(heading)
        for kind, d in (("edge", -world.half_width), ("edge", world.half_width), ("centre", 0.0)):
            out.append((kind, start[None] + t[:, None] * u[None] + d * np.asarray(r)[None]))
    return out


def road_centre(world: World, s0: float, s1: float, step: float = 2.0) -> np.ndarray:
    s = np.arange(s0, s1 + 1e-9, step)
    return world.route.point(s, -LANE_WIDTH / 2)


def _overlaps(world: World) -> bool:
    """True if two road pieces that do not meet at a box come closer than their widths allow."""
    r = world.half_width + SHOULDER
    pieces = []   # (points, boxes this piece touches)
    for k, (s0, s1) in enumerate(world.stretches):
        touch = {k - 1, k} & set(range(len(world.intersections)))
        pieces.append((road_centre(world, s0, s1), touch))
    for idx, start, h in arms(world):
        u = np.array([math.cos(h), math.sin(h)])
        pieces.append((start + np.arange(0.0, ARM_LENGTH + 1e-9, 2.0)[:, None] * u, {idx}))
    for it in world.intersections:
        pieces.append((it.centre[None, :], {it.index}))
    clear = 2 * r + 4.0
    for a in range(len(pieces)):
        for b in range(a + 1, len(pieces)):
            pa, ta = pieces[a]
            pb, tb = pieces[b]
            shared = ta & tb
            if shared:
                # pieces meeting at a box may touch near it: drop their points close to that box
                near = [world.intersections[i].centre for i in shared]
                lim = world.intersections[0].half_size * 1.5 + r + 4.0
                pa = pa[np.all([np.linalg.norm(pa - c, axis=1) > lim for c in near], axis=0)]
                pb = pb[np.all([np.linalg.norm(pb - c, axis=1) > lim for c in near], axis=0)]
                if len(pa) == 0 or len(pb) == 0:
                    continue
            d = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=-1)
            if d.min() < clear:
                return True
    return False
