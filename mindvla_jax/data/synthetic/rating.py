"""Rated trajectories: a pool of candidate drivings per rated frame, a graded rule that scores them (the raters'
stand-in), and the choice of the three that a frame carries (``NUM_RATERS``, as WOD-E2E's raters do).

Why graded and why a *good driver* at the top: on WOD-E2E the human driver scores 8.13 RFS, because the raters'
best trajectory is not the logged one and mediocre or wrong alternatives get intermediate scores. If the top
rated trajectory were the logged driver itself and the others sat in fixed bands, RFS would measure imitation
only (the logged future scored 9.8 here before). So the reference of the rule is a *good driver* -- the planner
with brisk, rule-abiding parameters (:data:`GOOD_DRIVER`) -- not the logged driver (whose parameters are drawn
per sequence: slower, longer headways); the logged future lands in the trust region of a top rating only where
it drives like a good driver.

The pool (each run by the same planner against the logged road users, or derived from the good driver's path):

* ``good``: the planner with :data:`GOOD_DRIVER`, taking the lane that a turn or a closure needs
  ``ANTICIPATE_M`` earlier than the logged driver does; also the rule's reference;
* ``expert``: the same with the good driver's parameters perturbed by up to +-15 %;
* ``logged_like``: the planner with the logged driver's parameters perturbed by up to +-30 %;
* ``conservative``: the good path with its arc length at every time scaled by 0.5-0.85;
* ``hesitant``: the good path slowed to a quarter speed for a moment, ending 0.8-2 s behind;
* ``aggressive``: the good path with its arc length scaled by 1.12-1.4 (closes gaps, speeds);
* ``offset``: the good path shifted sideways by 0.6-2.8 m to either side as it moves (off centre, over a line);
* ``ignore``: the planner ignoring vehicles, signals, pedestrians, closures and limits;
* ``wrong_branch``: the planner taking another option at the junction ahead (when a choice is pending).

The rule (:func:`score_trajectory`), on the 20 Hz poses of a candidate over the 5 s horizon ``H``, is the
minimum of a *quality* score and of the *caps* of the violations it commits, each graded:

* quality ``10 - P_progress - P_lateral - P_comfort - P_headway`` clipped to [3, 10], with ``L`` the distance
  covered and ``L_ref`` the good driver's: ``P_progress = (8 max(0, L_ref - L) + 4 max(0, L - L_ref)) /
  max(L_ref, 10 m)`` (slower is worse than faster: the good driver already drives at the limit);
  ``P_lateral = 2 max(0, mean |d - d_ref| - 0.2 m)`` (at most 3; d: the lateral offset from the route);
  ``P_comfort = 0.5 max(0, |a|max - 2.5) + 0.3 max(0, |a_lat|max - 3)`` (at most 2.5);
  ``P_headway = 3 max(0, 1 - THW_min / 0.8 s)`` to the vehicle ahead while moving;
* collision (the footprint overlapping a vehicle ahead, a pedestrian or a barrier) or the front bumper
  crossing a stop line on red, first at time tau: cap ``3 tau / H`` (0..3: the sooner, the worse);
* leaving the route (another branch: more than 5 m beside the road, or heading more than 15 deg away from the
  route's heading where it is), first off at tau: cap ``0.5 + 2.5 tau / H``;
* lane departure (the footprint over the centre line or the edge line), depth ``u`` in car widths (at most 1)
  first at tau: cap ``9 - 7 u (1 - tau / 2H)``;
* speeding, the largest excess ``e`` over the limit in force beyond 0.5 m/s first at tau, ``u = min(1, e / 4)``:
  cap ``9 - 7 u (1 - tau / 2H)``.

The three rated trajectories of a frame: the best-scored candidate, then one *mid* (3.5 < score < best - 0.5)
and one *low* (<= 3.5) drawn with the frame's seeded generator (the wrong branch, when available, is the low
one with probability 0.6), falling back to the remaining candidates with the most different score; candidates
whose waypoints are within 0.3 m of an earlier one are duplicates. Everything is a deterministic function of
``(seed, split, sequence, frame)``; the three are stored best first.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from mindvla_jax.data.synthetic.planner import (EGO_FRONT, EGO_LENGTH, EGO_WIDTH, DriverParams, MoverState, Route,
                                                perturbed, replay_seen, rollout)
from mindvla_jax.data.synthetic.render import BARRIER, Boxes
from mindvla_jax.data.synthetic.road import LANE_WIDTH, World
from mindvla_jax.data.synthetic.simulate import STATE_STEPS, SimLog

RATED_EVERY = 10          # frames (the train split's default; generate.DEFAULT_RATED_EVERY holds every split's)
HORIZON_STEPS = 100       # 5 s at 20 Hz
NUM_RATED = 3             # = mindvla_jax.metrics.rfs.NUM_RATERS
GOOD_DRIVER = DriverParams(a_max=2.5, b_comf=3.0, headway=1.0, a_lat=3.0, b_preview=2.4, speed_factor=1.0)
ANTICIPATE_M = 40.0       # the good driver takes the lane a turn or a closure needs this much earlier
LOW_SCORE, MID_GAP = 3.5, 0.5
DUPLICATE_M = 0.3
OFF_HEADING = math.radians(15.0)   # at a junction: the route's own path is followed within a few degrees
KINDS = ("good", "expert", "logged_like", "conservative", "hesitant", "aggressive", "offset", "ignore",
         "wrong_branch", "creep")


@dataclass
class Alternative:
    kind: str             # one of KINDS
    poses: np.ndarray     # [101, 3] rear-axle x, y, yaw at 20 Hz from the frame on
    score: float
    reason: str           # what set the score: ok (quality) | collision | red_light | wrong_route | lane_departure | speeding


# ------------------------------------------------------------------------------------------------ geometry


def _obb_overlap(c1, yaw1, half1, c2, yaw2, half2) -> np.ndarray:
    """Vectorised separating-axis test of oriented rectangles; every argument broadcasts (half: [..., 2])."""
    c1, c2 = np.asarray(c1, np.float64), np.asarray(c2, np.float64)
    yaw1, yaw2 = np.asarray(yaw1, np.float64), np.asarray(yaw2, np.float64)
    half1, half2 = np.asarray(half1, np.float64), np.asarray(half2, np.float64)
    d = c2 - c1
    u1 = np.stack([np.cos(yaw1), np.sin(yaw1)], -1)
    v1 = np.stack([-np.sin(yaw1), np.cos(yaw1)], -1)
    u2 = np.stack([np.cos(yaw2), np.sin(yaw2)], -1)
    v2 = np.stack([-np.sin(yaw2), np.cos(yaw2)], -1)
    dot = lambda a, b: np.sum(a * b, -1)
    sep = np.zeros(np.broadcast_shapes(d.shape[:-1], u1.shape[:-1], u2.shape[:-1]), bool)
    for ax in (u1, v1, u2, v2):
        r1 = half1[..., 0] * np.abs(dot(ax, u1)) + half1[..., 1] * np.abs(dot(ax, v1))
        r2 = half2[..., 0] * np.abs(dot(ax, u2)) + half2[..., 1] * np.abs(dot(ax, v2))
        sep |= np.abs(dot(d, ax)) > r1 + r2
    return ~sep


def _ego_centres(poses: np.ndarray) -> np.ndarray:
    c = EGO_FRONT - EGO_LENGTH / 2
    return poses[:, :2] + c * np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], -1)


def _first(mask: np.ndarray) -> int | None:
    idx = np.flatnonzero(mask)
    return int(idx[0]) if len(idx) else None


def collision_time(poses: np.ndarray, k: int, log: SimLog, barriers: Boxes) -> float | None:
    """Seconds until the footprint at ``poses [K, 3]`` (from log step ``k``) first overlaps a vehicle ahead of
    it (one behind that runs into the ego is not the ego's doing), a pedestrian or a barrier; None if never."""
    kk = np.minimum(k + np.arange(len(poses)), log.steps - 1)
    c = _ego_centres(poses)
    yaw = poses[:, 2]
    half = np.array([EGO_LENGTH / 2, EGO_WIDTH / 2])
    hit = np.zeros(len(poses), bool)
    veh = log.veh[kk]                                                            # [K, N, 6]
    if veh.shape[1]:
        rel = veh[..., :2] - c[:, None]
        ahead = rel[..., 0] * np.cos(yaw)[:, None] + rel[..., 1] * np.sin(yaw)[:, None] > 0.0
        near = (veh[..., 5] > 0.5) & (np.sum(rel * rel, -1) < 100.0) & ahead
        if near.any():
            ov = _obb_overlap(c[:, None], yaw[:, None], half, veh[..., :2], veh[..., 2], log.veh_size[None, :, :2] / 2)
            hit |= (ov & near).any(1)
    if log.ped.shape[1]:
        ped = log.ped[kk]
        rel = ped[..., :2] - c[:, None]
        near = np.sum(rel * rel, -1) < 36.0
        if near.any():
            ov = _obb_overlap(c[:, None], yaw[:, None], half, ped[..., :2], 0.0, log.ped_size[None, :, :2] / 2)
            hit |= (ov & near).any(1)
    if len(barriers.kind):
        rel = barriers.centre[None, :, :2] - c[:, None]
        near = np.sum(rel * rel, -1) < 25.0
        if near.any():
            ov = _obb_overlap(c[:, None], yaw[:, None], half, barriers.centre[None, :, :2], barriers.yaw[None],
                              barriers.half[None, :, :2])
            hit |= (ov & near).any(1)
    j = _first(hit)
    return None if j is None else j * log.dt


@dataclass
class _OnRoute:
    """A candidate's poses in route coordinates: arc length and lateral offset of the rear axle and of the
    front bumper, whether it is still on the route, and its footprint's lateral half extent."""

    s: np.ndarray
    d: np.ndarray
    s_front: np.ndarray
    on: np.ndarray
    half_lat: np.ndarray


def _on_route(poses: np.ndarray, k: int, log: SimLog, world: World) -> _OnRoute:
    route = world.route
    s0 = float(log.ego[min(k, log.steps - 1), 5])
    reach = float(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1).sum())
    lo, hi = s0 - 10.0, s0 + reach + 15.0
    s, d = route.project(poses[:, :2], lo, hi)
    fwd = np.stack([np.cos(poses[:, 2]), np.sin(poses[:, 2])], -1)
    s_front, d_front = route.project(poses[:, :2] + EGO_FRONT * fwd, lo, hi + EGO_FRONT)
    off = LANE_WIDTH * (world.lanes - 1) + 5.0
    dpsi = np.angle(np.exp(1j * (poses[:, 2] - route.heading_at(s))))
    # off the route for good once beside the road, or heading another way at a junction (another branch turns
    # away before it is far off; only at a junction can the ego take another road)
    at_box = np.zeros(len(s), bool)
    for it in world.intersections:
        at_box |= (s + EGO_FRONT > it.s_entry - 2.0) & (s < it.s_exit + 20.0)
    on = np.logical_and.accumulate((np.abs(d) <= off) & (np.abs(d_front) <= off + 1.0) &
                                   ~(at_box & (np.abs(dpsi) >= OFF_HEADING)))
    half_lat = EGO_WIDTH / 2 * np.abs(np.cos(dpsi)) + EGO_FRONT * np.abs(np.sin(dpsi))   # footprint, rear-axle based
    return _OnRoute(s, d, s_front, on, half_lat)


def red_light_time(r: _OnRoute, k: int, log: SimLog, world: World) -> float | None:
    """Seconds until the front bumper first crosses a stop line while its light is red (on the route)."""
    both = r.on[1:] & r.on[:-1]
    for j in np.flatnonzero(both):
        for it in world.intersections:
            if it.light is not None and r.s_front[j] < it.s_stop <= r.s_front[j + 1] and \
                    it.light.state((k + j + 1) * log.dt) == 2:
                return (j + 1) * log.dt
    return None


def _speeds(poses: np.ndarray, dt: float) -> np.ndarray:
    return np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) / dt


def _limits(world: World, s: np.ndarray) -> np.ndarray:
    starts = np.array([z.s_start for z in world.zones])
    lim = np.array([z.limit for z in world.zones])
    return lim[np.clip(np.searchsorted(starts, s, side="right") - 1, 0, len(lim) - 1)]


# ------------------------------------------------------------------------------------------------ the rule


def _graded_cap(u: float, tau: float, horizon: float) -> float:
    """Cap of a graded violation of severity ``u`` (0..1) first committed at ``tau`` s: 2 (worst, at once) to 9."""
    return 9.0 - 7.0 * min(max(u, 0.0), 1.0) * (1.0 - tau / (2.0 * horizon))


def score_trajectory(poses: np.ndarray, ref_poses: np.ndarray, k: int, log: SimLog, world: World,
                     barriers: Boxes) -> tuple[float, str]:
    """Score of a candidate (the rule of the module docstring) against the good driver's ``ref_poses``, and
    what set it. ``poses``, ``ref_poses``: [101, 3] rear-axle x, y, yaw at 20 Hz from log step ``k``."""
    dt = log.dt
    horizon = (len(poses) - 1) * dt
    r = _on_route(poses, k, log, world)
    ref = _on_route(ref_poses, k, log, world)
    caps: list[tuple[float, str]] = []
    tau = collision_time(poses, k, log, barriers)
    if tau is not None:
        caps.append((3.0 * tau / horizon, "collision"))
    tau = red_light_time(r, k, log, world)
    if tau is not None:
        caps.append((3.0 * tau / horizon, "red_light"))
    if not r.on[-1]:
        j = _first(~r.on)
        caps.append((0.5 + 2.5 * j * dt / horizon, "wrong_route"))
    on = r.on
    # lane departure: the footprint over the centre line (d = -W/2 of a lane) or the edge line
    left = -LANE_WIDTH / 2 - (r.d - r.half_lat)
    right = (r.d + r.half_lat) - (world.half_width - LANE_WIDTH / 2)
    depth = np.where(on, np.maximum(left, right), 0.0)
    j = _first(depth > 0.1)
    if j is not None:
        caps.append((_graded_cap(float(depth.max()) / EGO_WIDTH, j * dt, horizon), "lane_departure"))
    speed = _speeds(poses, dt)
    s_lim = np.where(on[1:], r.s_front[1:], np.max(np.where(on, r.s_front, -np.inf)))
    excess = speed - _limits(world, s_lim) - 0.5
    j = _first(excess > 0.0)
    if j is not None:
        caps.append((_graded_cap(float(excess.max()) / 4.0, (j + 1) * dt, horizon), "speeding"))
    # quality
    length = float(speed.sum() * dt)
    ref_len = float(_speeds(ref_poses, dt).sum() * dt)
    norm = max(ref_len, 10.0)
    p_prog = (8.0 * max(0.0, ref_len - length) + 4.0 * max(0.0, length - ref_len)) / norm
    both = on & ref.on
    p_lat = min(3.0, 2.0 * max(0.0, float(np.abs(r.d - ref.d)[both].mean()) - 0.2)) if both.any() else 0.0
    v5 = np.linalg.norm(poses[5:, :2] - poses[:-5, :2], axis=1) / (5 * dt)     # 0.25 s speeds
    acc = np.abs(np.diff(v5[::5])) / (5 * dt) if len(v5) > 5 else np.zeros(1)
    yaw = np.unwrap(poses[:, 2])
    yaw_rate = np.abs(yaw[5:] - yaw[:-5]) / (5 * dt)
    lat = float((yaw_rate * v5).max(initial=0.0))
    p_comf = min(2.5, 0.5 * max(0.0, float(acc.max(initial=0.0)) - 2.5) + 0.3 * max(0.0, lat - 3.0))
    p_head = 3.0 * max(0.0, 1.0 - headway_min(poses, k, log) / 0.8)
    quality = float(np.clip(10.0 - p_prog - p_lat - p_comf - p_head, 3.0, 10.0))
    score, reason = min([(quality, "ok"), *caps], key=lambda c: c[0])
    return round(float(max(score, 0.0)), 3), reason


def headway_min(poses: np.ndarray, k: int, log: SimLog) -> float:
    """Smallest time headway (bumper gap / own speed, s) to a vehicle ahead in the ego's corridor while moving
    faster than 2 m/s; inf where there is none."""
    kk = np.minimum(k + np.arange(len(poses) - 1), log.steps - 1)
    speed = _speeds(poses, log.dt)
    veh = log.veh[kk]
    if not veh.shape[1]:
        return math.inf
    yaw = poses[:-1, 2]
    rel = veh[..., :2] - poses[:-1, None, :2]
    x = rel[..., 0] * np.cos(yaw)[:, None] + rel[..., 1] * np.sin(yaw)[:, None]
    y = -rel[..., 0] * np.sin(yaw)[:, None] + rel[..., 1] * np.cos(yaw)[:, None]
    gap = x - log.veh_size[None, :, 0] / 2 - EGO_FRONT
    same = np.cos(veh[..., 2] - yaw[:, None]) > 0.7
    ok = (veh[..., 5] > 0.5) & same & (np.abs(y) < 1.8) & (gap > -0.5) & (gap < 40.0) & (speed[:, None] > 2.0)
    if not ok.any():
        return math.inf
    thw = np.where(ok, np.maximum(gap, 0.0) / np.maximum(speed[:, None], 0.1), np.inf)
    return float(thw.min())


# ------------------------------------------------------------------------------------------------ candidates


def retime(poses: np.ndarray, factor) -> np.ndarray:
    """The same path driven with its arc length at every time scaled by ``factor`` (scalar or per pose;
    > 1 extends the path straight ahead along its last heading)."""
    seg = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    target = s * np.asarray(factor, np.float64)
    yaw = np.unwrap(poses[:, 2])
    extra = max(float(target.max()) - s[-1], 0.0) + 1.0
    s_ext = np.append(s, s[-1] + extra)
    x_ext = np.append(poses[:, 0], poses[-1, 0] + extra * math.cos(yaw[-1]))
    y_ext = np.append(poses[:, 1], poses[-1, 1] + extra * math.sin(yaw[-1]))
    return np.stack([np.interp(target, s_ext, x_ext), np.interp(target, s_ext, y_ext),
                     np.interp(target, s_ext, np.append(yaw, yaw[-1]))], -1)


def hesitate(poses: np.ndarray, delay: float, dt: float) -> np.ndarray:
    """The same path with time warped ``phi(t) = t - delay * smoothstep(t / 2 delay)``: the driver slows to a
    quarter of the speed for a moment, then follows ``delay`` s behind."""
    t = np.arange(len(poses)) * dt
    u = np.clip(t / (2.0 * delay), 0.0, 1.0)
    phi = np.maximum(t - delay * u * u * (3.0 - 2.0 * u), 0.0)
    seg = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    target = np.interp(phi, t, s)
    yaw = np.unwrap(poses[:, 2])
    return np.stack([np.interp(target, s, poses[:, 0]), np.interp(target, s, poses[:, 1]),
                     np.interp(target, s, yaw)], -1)


def lateral_offset(poses: np.ndarray, offset: float, blend: float = 25.0) -> np.ndarray:
    """The same progress shifted ``offset`` m to the right (< 0: left) of its heading, blended in over the
    first ``blend`` m covered (a smooth drift, turning by <= 1.5 offset / blend rad); a standing driver is not
    shifted, a slow one only partly."""
    seg = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    u = np.clip(s / blend, 0.0, 1.0)
    dd = offset * u * u * (3.0 - 2.0 * u)
    yaw = poses[:, 2]
    xy = poses[:, :2] + dd[:, None] * np.stack([np.sin(yaw), -np.cos(yaw)], -1)
    step = np.diff(xy, axis=0)
    moving = np.linalg.norm(step, axis=1) > 1e-3
    new_yaw = np.array(yaw, np.float64)
    new_yaw[1:][moving] = np.arctan2(step[moving, 1], step[moving, 0])
    return np.concatenate([xy, new_yaw[:, None]], -1)


def candidate_pool(k: int, log: SimLog, route: Route, params: DriverParams, branches: dict,
                   rng: np.random.Generator) -> list[tuple[str, np.ndarray]]:
    """The candidates of the frame at log step ``k`` (module docstring), ``good`` first. ``branches`` maps a
    WOD intent to the Route taking it at the junction ahead (empty when no choice is pending)."""
    st0: MoverState = log.ego_states[k]
    t0 = k * log.dt
    seen: dict = {}

    def run(r: Route, p: DriverParams, **kw) -> np.ndarray:
        if id(r.path) not in seen:
            seen[id(r.path)] = replay_seen(r.path, log, k, HORIZON_STEPS, log.ego[k, 5])
        return rollout(st0, r, t0, HORIZON_STEPS, lambda j: log.snapshot(k + j), p, log.dt,
                       seen=seen[id(r.path)], **kw)[:, :3]

    plan = route.lane_plan
    good_route = route if plan is None else replace(route, lane_plan=lambda s: plan(s + ANTICIPATE_M))
    good = run(good_route, GOOD_DRIVER)
    out = [("good", good), ("expert", run(good_route, perturbed(GOOD_DRIVER, rng, 0.15))),
           ("logged_like", run(route, perturbed(params, rng, 0.3)))]
    out.append(("conservative", retime(good, float(rng.uniform(0.5, 0.85)))))
    out.append(("hesitant", hesitate(good, float(rng.uniform(0.8, 2.0)), log.dt)))
    out.append(("aggressive", retime(good, float(rng.uniform(1.12, 1.4)))))
    out.append(("offset", lateral_offset(good, float(rng.choice([-1.0, 1.0]) * rng.uniform(0.6, 2.8)))))
    out.append(("ignore", run(route, params, ignore=("vehicles", "lights", "pedestrians", "closures", "limits"))))
    if branches:
        options = sorted(branches)
        out.append(("wrong_branch", run(branches[options[int(rng.integers(len(options)))]], params)))
    return out


def choose_rated(cands: list[Alternative], rng: np.random.Generator, frame_pose) -> list[Alternative]:
    """The three rated trajectories (module docstring), best first, pairwise distinct."""
    wps = [to_waypoints(c.poses, frame_pose) for c in cands]
    distinct: list[int] = []
    for i in range(len(cands)):
        if all(np.abs(wps[i] - wps[j]).max() > DUPLICATE_M for j in distinct):
            distinct.append(i)
    best = max(distinct, key=lambda i: (cands[i].score, -i))
    rest = [i for i in distinct if i != best]
    top = cands[best].score
    picked = [best]
    low = [i for i in rest if cands[i].score <= LOW_SCORE]
    branch = [i for i in low if cands[i].kind == "wrong_branch"]
    if branch and rng.uniform() < 0.6:
        picked.append(branch[0])
    elif low:
        picked.append(low[int(rng.integers(len(low)))])
    mid = [i for i in rest if LOW_SCORE < cands[i].score < top - MID_GAP and i not in picked]
    if mid:
        picked.append(mid[int(rng.integers(len(mid)))])
    while len(picked) < NUM_RATED:
        left = [i for i in rest if i not in picked]
        if not left:
            break
        # the remaining candidate whose score is furthest from those already picked
        picked.append(max(left, key=lambda i: (min(abs(cands[i].score - cands[j].score) for j in picked), -i)))
    return sorted((cands[i] for i in picked), key=lambda c: -c.score)


def rated_alternatives(k: int, log: SimLog, world: World, route: Route, params: DriverParams,
                       branches: dict, barriers: Boxes, rng: np.random.Generator) -> list[Alternative]:
    """The three scored, rated trajectories of the frame at log step ``k`` (best first).

    ``params`` are the logged driver's; ``branches`` maps a WOD intent to the Route that takes it at the
    junction ahead (empty when no choice is pending). When fewer than three candidates are distinct (every
    driver stands for 5 s), the one that ignores everything is added crawling (``creep``, 0.3 of its pace)."""
    pool = candidate_pool(k, log, route, params, branches, rng)
    ref = pool[0][1]
    cands = [Alternative(kind, poses, *score_trajectory(poses, ref, k, log, world, barriers)) for kind, poses in pool]
    out = choose_rated(cands, rng, tuple(log.ego[k, :3]))
    if len(out) < NUM_RATED:
        # every candidate stands still but the one that ignores everything: add it crawling
        ign = next(c for c in cands if c.kind == "ignore")
        creep = retime(ign.poses, 0.3)
        cands.append(Alternative("creep", creep, *score_trajectory(creep, ref, k, log, world, barriers)))
        out = choose_rated(cands, rng, tuple(log.ego[k, :3]))
    while len(out) < NUM_RATED:      # nothing moves at all: the official padding, by repetition
        out.append(out[-1])
    return out


def to_waypoints(poses: np.ndarray, frame_pose: tuple[float, float, float]) -> np.ndarray:
    """20 Hz rear-axle poses from the frame on -> 4 Hz waypoints [20, 2] in the frame's ego frame."""
    x0, y0, yaw0 = frame_pose
    p = poses[STATE_STEPS::STATE_STEPS][:20, :2] - np.array([x0, y0])
    c, s = math.cos(yaw0), math.sin(yaw0)
    return np.stack([c * p[:, 0] + s * p[:, 1], -s * p[:, 0] + c * p[:, 1]], -1)


def barrier_boxes(furniture_boxes: Boxes) -> Boxes:
    keep = furniture_boxes.kind == BARRIER
    b = furniture_boxes
    return Boxes(b.centre[keep], b.yaw[keep], b.half[keep], b.colour[keep], b.kind[keep], b.extra[keep], b.oid[keep])
