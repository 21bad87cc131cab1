"""Scenario clusters: how one sequence's world and road users are drawn (the analogue of WOD-E2E's clusters).

Every sequence has speed zones (the first sign is seen in the first frames), at least one intersection, oncoming
traffic, parked cars and, at signalised boxes, cross traffic. Its cluster adds the situation it is named after:

==========================  ===================================================================================
cluster                     what it adds
==========================  ===================================================================================
``intersection``            2-3 signalised boxes, mostly crossings
``pedestrian``              2-3 crosswalks, pedestrians stepping out when the ego approaches
``cut_in``                  a car changing into the ego's lane from the adjacent lane (2 lanes) and one pulling
                            out from the kerb
``multi_lane_maneuver``     2 lanes per direction, two boxes (a left turn changes to the left lane first)
``single_lane_maneuver``    1 lane, curves, a lead vehicle that brakes hard to a standstill (1-2 times)
``construction``            2 lanes, the right lane closed by barriers: merge left and back
==========================  ===================================================================================
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from mindvla_jax.data.synthetic.agents import PED_COLOURS, VEHICLE_COLOURS, Agent, Pedestrian
from mindvla_jax.data.synthetic.planner import EGO_FRONT, DriverParams, LaneShift, MoverState, Route, route_for
from mindvla_jax.data.synthetic.road import (ARM_LENGTH, LANE_WIDTH, SHOULDER, STOP_OFFSET, Closure, Crosswalk,
                                             RoadStyle, World, arms, build_world, draw_limits, free_spot, kmh_to_ms,
                                             path_from_points, right_normal)

CLUSTERS = ("intersection", "pedestrian", "cut_in", "multi_lane_maneuver", "single_lane_maneuver", "construction")
EGO_START_S = 40.0
WARMUP = 4.0              # s simulated before the first frame (its past states)

# Approaches are long enough for the navigation cue (>= 110 m from box to box, the first box >= 60 m after the
# first frame): the cue is shown from 10 s to 7.5 s (at the limit) before a box and the driver acts on its
# choice only from 3.5 s / 2.4 s before it (road.Intersection.set_timing), so a cue fits between the previous
# box and the next one with room for frames that have to remember it.
_STYLES = {
    "intersection": RoadStyle(n_intersections=(2, 3), first_stretch=(60.0, 100.0), stretch=(110.0, 150.0),
                              p_cross=0.85, p_signal=1.0),
    "pedestrian": RoadStyle(n_intersections=(1, 2), first_stretch=(60.0, 110.0)),
    "cut_in": RoadStyle(n_intersections=(1, 2), first_stretch=(60.0, 110.0)),
    "multi_lane_maneuver": RoadStyle(n_intersections=(2, 2), first_stretch=(60.0, 100.0), p_cross=0.8),
    "single_lane_maneuver": RoadStyle(n_intersections=(1, 2), first_stretch=(60.0, 110.0)),
    "construction": RoadStyle(n_intersections=(1, 2), first_stretch=(160.0, 200.0)),
}


@dataclass
class Scenario:
    cluster: str
    world: World
    route: Route
    ego: MoverState
    ego_params: DriverParams
    agents: list[Agent]
    peds: list[Pedestrian]
    duration: float


def build_scenario(rng: np.random.Generator, cluster: str, duration: float, first_choice: int | None = None,
                   red_start: bool = False) -> Scenario:
    """Draw one sequence's world, ego and road users for ``cluster``, simulated for ``duration`` s.

    ``first_choice`` (a WOD intent) is the option the route takes at the first box (drawn when None);
    ``red_start`` starts the ego at rest at the first box's stop line while its light is red (only in the
    ``intersection`` cluster, whose boxes are all signalised): see :func:`_red_start`."""
    if cluster not in CLUSTERS:
        raise ValueError(f"unknown cluster {cluster!r}; choose one of {CLUSTERS}")
    if red_start and cluster != "intersection":
        raise ValueError(f"red_start needs the intersection cluster's signalised boxes, got cluster {cluster!r}")
    lanes = {"intersection": int(rng.integers(1, 3)), "pedestrian": 1, "cut_in": int(rng.integers(1, 3)),
             "multi_lane_maneuver": 2, "single_lane_maneuver": 1, "construction": 2}[cluster]
    if red_start:
        # one lane per direction: on two, a left-turner waits in the left lane, and its lane would tell the
        # turn on the frames that are meant to be intent probes (the cue is the only source there)
        lanes = 1
    ego_params = DriverParams(a_max=rng.uniform(1.2, 1.8), headway=rng.uniform(1.2, 1.7),
                              speed_factor=rng.uniform(0.93, 1.0))
    limits = draw_limits(rng, 3)
    v_cruise = kmh_to_ms(limits[0]) * ego_params.speed_factor
    first_sign = EGO_START_S + WARMUP * v_cruise + rng.uniform(20.0, 45.0)
    length = 17.0 * duration + 120.0
    style = _STYLES[cluster]
    if red_start:
        # the first box right after the start (the shortest stretch a style allows: 55-70 m of road)
        style = dataclasses.replace(style, first_stretch=(5.0, 10.0))
        world = build_world(rng, lanes, length, style, limits, first_sign, EGO_START_S, first_choice)
        s_ego, v_init = _red_start(rng, world, ego_params), 0.0
    else:
        # the first box comes after the ego's position at the first frame (after the 4 s warm-up)
        world = build_world(rng, lanes, length, style, limits, first_sign, EGO_START_S + WARMUP * v_cruise,
                            first_choice)
        s_ego, v_init = EGO_START_S, v_cruise
    travel = v_cruise * duration          # a rough reach of the ego, for placing furniture
    _add_furniture(rng, world, cluster, v_cruise, travel, s_ego)
    route = route_for(world)
    d0 = world.lane_plan(s_ego) * LANE_WIDTH
    x0, y0 = world.route.point(s_ego, d0)
    ego = MoverState(float(x0), float(y0), float(world.route.heading_at(s_ego)), v_init, 0.0, s_ego,
                     LaneShift(0.0, d0, d0, 1.0))
    agents = _vehicles(rng, world, route, cluster, duration, v_cruise, s_ego, red_start)
    peds = _pedestrians(rng, world)
    return Scenario(cluster, world, route, ego, ego_params, agents, peds, duration)


RED_LEFT_S = (6.0, 10.0)       # red still to run at the first frame of a red start
RED_CROSS_GREEN_S = (10.0, 13.0)


def _red_start(rng, world: World, params: DriverParams) -> float:
    """Set up a stop-at-red start at the first box; returns the ego's start arc length (rear axle).

    The ego stands where its planner stops (``s0_stop`` short of the stop line); the light is
    red from before the warm-up until ``RED_LEFT_S`` s after the first frame (the cross road gets a long green,
    ``RED_CROSS_GREEN_S``, so red outlasts warm-up + wait). So a sequence opens with ``waiting`` frames (< 1.5 m
    in the next 5 s), then ``starting`` and the junction's manoeuvre -- the classes a moving start rarely shows
    (generator 3: waiting 0.19 %, starting 0.75 % of val frames). The navigation cue is shown until the box
    (``d_cue_end = 0``): the ego starts inside the range where it would have been hidden, and a navigation
    display shows the turn while the car waits."""
    it = world.intersections[0]
    light = it.light
    light.cross_green = float(rng.uniform(*RED_CROSS_GREEN_S))
    red_left = float(rng.uniform(*RED_LEFT_S))
    # red is p in [green + yellow, period): at the first frame (t = WARMUP) p = period - red_left
    light.offset = float((light.period - red_left - WARMUP) % light.period)
    it.d_cue_end = 0.0
    return float(it.s_stop - params.s0_stop - EGO_FRONT)


def _signs_s(world: World) -> list[float]:
    return [z.s_start for z in world.zones if z.sign_xy is not None]


def _add_furniture(rng, world: World, cluster: str, v0: float, travel: float, s_ego: float = EGO_START_S) -> None:
    """Crosswalks and lane closures, on straight parts of stretches away from boxes and signs."""
    lo = s_ego + WARMUP * v0 + 25.0
    n_cw = {"pedestrian": int(rng.integers(2, 4))}.get(cluster, int(rng.uniform() < 0.3))
    taken = _signs_s(world)
    for k in range(n_cw):
        s = free_spot(world, lo + rng.uniform(0.0, max(travel * 0.5, 30.0)) * (k + 1) / n_cw,
                      margin=25.0, avoid=taken, avoid_margin=25.0)
        if s is not None:
            world.crosswalks.append(Crosswalk(s, world.route.point(s), float(world.route.heading_at(s))))
            taken.append(s)
    if cluster == "construction":
        s = lo + rng.uniform(10.0, 40.0)
        for _ in range(80):
            s = free_spot(world, s, margin=70.0, avoid=taken, avoid_margin=20.0, straight=None)
            if s is None:
                break
            nxt = world.next_intersection(s)
            if nxt is None or nxt.s_entry - (s + 50.0) > 60.0:
                world.closures.append(Closure(s, s + rng.uniform(35.0, 50.0), world.lanes - 1))
                break
            s = nxt.s_exit + 70.0


def _route_agent(aid, kind, route: Route, s, d, v, params, rng, p_big: float = 0.15, **kw) -> Agent:
    colour = VEHICLE_COLOURS[int(rng.integers(len(VEHICLE_COLOURS)))]
    big = rng.uniform() < p_big and kind in ("lead", "follower", "parked", "oncoming", "cross")
    size = dict(length=7.0, width=2.4, height=2.8) if big else {}
    st = MoverState(0.0, 0.0, 0.0, v, 0.0, s, LaneShift(0.0, d, d, 1.0))
    ag = Agent(aid, kind, route, st, colour=colour, params=params, **size, **kw)
    ag.st.x, ag.st.y, ag.st.yaw = ag.pose()
    return ag


def _vehicles(rng, world: World, route: Route, cluster: str, duration: float, v0: float,
              s_ego: float = EGO_START_S, red_start: bool = False) -> list[Agent]:
    agents: list[Agent] = []
    nid = lambda: len(agents) + 1
    # The traffic ahead of the ego (leads, the pull-out, the cut-in) takes its own, independently drawn option
    # at the first box: were it to follow the ego's route, its turn (or its braking for it) would show the
    # ego's choice in the images before the ego acts on it. (After the first box it may be on the route again;
    # frames.py does not make probes of a box such a vehicle approaches.)
    first = world.intersections[0] if world.intersections else None
    traffic = route
    if first is not None:
        o = int(first.options[int(rng.integers(len(first.options)))])
        if o != first.choice:
            traffic = route_for(world, world.branch(first, o), branch_at=first, intent=o)
    right_lane = (world.lanes - 1) * LANE_WIDTH
    park_d = world.half_width - LANE_WIDTH / 2 + SHOULDER / 2
    # leads (the ego's lane at the start) and a follower
    # Two leads where the nearer is often a truck (7 x 2.4 x 2.8 m, taller than the 1.8 m camera): the car in
    # front of it -- braking in single_lane_maneuver -- or a pedestrian crossing ahead of it is hidden once it
    # is straight ahead, after having been visible on a curve or beside it (the occlusion probe).
    # (fewer leads in the pedestrian and multi-lane clusters than there were: a lead makes most of a sequence
    # ``following``, and the MindLabel classes are balanced by the clusters' draws, docs/synthetic.md; the
    # other clusters keep theirs, which tests/test_probes.py's approach frames were calibrated on)
    # (two draws, in this order, whatever the cluster: the other clusters' worlds stay those of generator 2)
    pair, single = int(rng.integers(1, 3)), int(rng.integers(0, 2))
    n_lead = {"single_lane_maneuver": 2, "multi_lane_maneuver": 1 + single, "pedestrian": pair - 1}.get(cluster,
                                                                                                         single)
    if red_start:
        n_lead = 0        # the ego is first in the queue at the light
    s = s_ego + rng.uniform(30.0, 70.0)
    for n in range(n_lead):
        p = DriverParams(speed_factor=rng.uniform(0.88, 1.05), headway=rng.uniform(1.2, 1.8))
        events = []
        if cluster == "single_lane_maneuver" or rng.uniform() < 0.3:
            for _ in range(int(rng.integers(1, 3))):
                # single_lane_maneuver's leads stop at up to 7 m/s^2: an emergency stop ahead makes the ego
                # brake hard (``braking``); the other clusters keep 3-5 (tests/test_rating.py's junction
                # approaches are drawn from them)
                events.append([rng.uniform(5.0, max(6.0, duration - 9.0)),
                               rng.uniform(3.0, 7.0 if cluster == "single_lane_maneuver" else 5.0),
                               rng.uniform(1.0, 3.0)])
            events.sort()
        d = world.lane_plan(s) * LANE_WIDTH
        agents.append(_route_agent(nid(), "lead", traffic, s, d, v0 * p.speed_factor, p, rng,
                                   p_big=0.5 if n == 0 and n_lead == 2 else 0.15, brake_events=events))
        s += rng.uniform(30.0, 45.0)
    if rng.uniform() < 0.5:
        p = DriverParams(speed_factor=rng.uniform(1.0, 1.05))
        # (at a red start: standing in the queue behind the ego)
        agents.append(_route_agent(nid(), "follower", route, s_ego - rng.uniform(20.0, 35.0),
                                   world.lane_plan(s_ego) * LANE_WIDTH, 0.0 if red_start else v0, p, rng))
    # parked cars and pull-outs on the shoulder
    taken = _signs_s(world) + [c.s for c in world.crosswalks]
    n_pull = 1 if cluster == "cut_in" else int(rng.uniform() < 0.15)
    n_park = int(rng.integers(1, 4))
    s = s_ego + WARMUP * v0 + rng.uniform(10.0, 40.0)
    for k in range(n_pull + n_park):
        s = free_spot(world, s, margin=20.0, avoid=taken, avoid_margin=15.0)
        if s is None or any(c.s_start - 30.0 < s < c.s_end + 10.0 for c in world.closures):
            break
        taken.append(s)
        if k < n_pull:
            p = DriverParams(a_max=2.5, speed_factor=0.7)
            agents.append(_route_agent(nid(), "pullout", traffic, s, park_d, 0.0, p, rng,
                                       trigger=rng.uniform(40.0, 55.0), d_after=right_lane))
        else:
            agents.append(_route_agent(nid(), "parked", route, s, park_d, 0.0, DriverParams(), rng))
        s += rng.uniform(25.0, 80.0)
    # a car cutting in from the adjacent lane
    if cluster == "cut_in" and world.lanes == 2:
        p = DriverParams(speed_factor=1.12)
        agents.append(_route_agent(nid(), "cutin", traffic, s_ego - rng.uniform(5.0, 15.0), 0.0, v0 * 1.1, p,
                                   rng, trigger=rng.uniform(8.0, 14.0), d_after=right_lane, factor_after=0.75))
    agents += _oncoming(rng, world, duration, nid())
    agents += _cross(rng, world, duration, len(agents) + 1)
    return agents


def _oncoming(rng, world: World, duration: float, first_id: int) -> list[Agent]:
    """Opposite-direction traffic on each stretch, 1-2 cars per 80 m and lane over the sequence."""
    out = []
    for s0, s1 in world.stretches:
        if s1 - s0 < 40.0:
            continue
        s = np.arange(s1, s0, -1.0)
        for lane in range(world.lanes):
            path = path_from_points(world.route.point(s, -LANE_WIDTH * (lane + 1)))
            limit = (lambda s1_: (lambda u: world.limit_at(s1_ - u)))(s1)
            r = Route(path, [], limit)
            n = int(rng.poisson(duration / 12.0 * (s1 - s0) / 120.0)) + 1
            for _ in range(n):
                p = DriverParams(speed_factor=rng.uniform(0.85, 1.0))
                start = rng.uniform(0.0, path.length) if rng.uniform() < 0.4 else 0.0
                st = MoverState(0.0, 0.0, 0.0, world.limit_at(s1) * p.speed_factor, 0.0, start,
                                LaneShift(0.0, 0.0, 0.0, 1.0))
                colour = VEHICLE_COLOURS[int(rng.integers(len(VEHICLE_COLOURS)))]
                ag = Agent(first_id + len(out), "oncoming", r, st, colour=colour, params=p, alive=False,
                           spawn_t=0.0 if start > 0.0 else rng.uniform(0.0, duration))
                ag.st.x, ag.st.y, ag.st.yaw = ag.pose()
                out.append(ag)
    # keep oncoming cars that share a lane apart: drop ones that would start too close to another
    # (sorted by the lane's creation order, not by id(route): a memory address differs from process to
    # process, and with it the agents' order and ids -- the same seed gave different logs in two runs)
    lane_of: dict[int, int] = {}
    for a in out:
        lane_of.setdefault(id(a.route), len(lane_of))
    kept: list[Agent] = []
    for ag in sorted(out, key=lambda a: (lane_of[id(a.route)], a.spawn_t, -a.st.s)):
        clash = any(k.route is ag.route and abs(k.spawn_t - ag.spawn_t) < 3.0 and abs(k.st.s - ag.st.s) < 25.0
                    for k in kept)
        if not clash:
            kept.append(ag)
    for k, ag in enumerate(kept):
        ag.id = first_id + k
    return kept


def _cross(rng, world: World, duration: float, first_id: int) -> list[Agent]:
    """Cross traffic of signalised boxes: from each side arm through the box, 20 m into the far road."""
    out = []
    by_index = {it.index: it for it in world.intersections}
    for idx, start, h in arms(world):
        it = by_index[idx]
        heads = list(it.arm_headings().values())
        far = h + math.pi
        if it.light is None or not any(abs(math.remainder(far - g, 2 * math.pi)) < 1e-6 for g in heads):
            continue
        u = np.array([math.cos(h), math.sin(h)])
        entry = start + (LANE_WIDTH / 2) * right_normal(far)
        length_in = ARM_LENGTH - 10.0
        a = entry + length_in * u
        b = entry - (2 * it.half_size + 20.0) * u
        pts = a + np.linspace(0.0, 1.0, int((length_in + 2 * it.half_size + 20.0) / 0.5))[:, None] * (b - a)
        path = path_from_points(pts)
        lim = world.limit_at(it.s_entry)
        r = Route(path, [(length_in - STOP_OFFSET, it, True)], lambda s, lim=lim: lim)
        times = np.sort(rng.uniform(0.0, duration, int(rng.poisson(duration / 8.0)) + 1))
        for t in times:
            p = DriverParams(speed_factor=rng.uniform(0.85, 1.0))
            st = MoverState(0.0, 0.0, 0.0, lim * p.speed_factor, 0.0, 0.0, LaneShift(0.0, 0.0, 0.0, 1.0))
            colour = VEHICLE_COLOURS[int(rng.integers(len(VEHICLE_COLOURS)))]
            ag = Agent(first_id + len(out), "cross", r, st, colour=colour, params=p, alive=False, spawn_t=float(t))
            ag.st.x, ag.st.y, ag.st.yaw = ag.pose()
            out.append(ag)
    return out


def _pedestrians(rng, world: World) -> list[Pedestrian]:
    peds = []
    left_edge = -LANE_WIDTH / 2 - world.half_width
    right_edge = world.half_width - LANE_WIDTH / 2
    for k, cw in enumerate(world.crosswalks):
        for j in range(1 if rng.uniform() < 0.5 else 2):
            from_left = bool(rng.uniform() < 0.5) if j == 0 else not peds[-1].from_left
            d_start = left_edge - 1.5 if from_left else right_edge + 1.5
            start = world.route.point(cw.s + rng.uniform(-1.0, 1.0), d_start)
            direction = right_normal(cw.heading) * (1.0 if from_left else -1.0)
            ped = Pedestrian(len(peds), start, direction, rng.uniform(1.2, 1.6), right_edge - left_edge + 3.0,
                             cw.s - rng.uniform(30.0, 50.0), k, PED_COLOURS[int(rng.integers(len(PED_COLOURS)))],
                             from_left=from_left)
            peds.append(ped)
    return peds
