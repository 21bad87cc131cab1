"""Rated trajectories: three alternatives per rated frame and the rule that scores them (the raters' stand-in).

The alternatives, each run by the same planner against the logged road users:

* **expert**: another good driver: the planner under the true intent with its parameters perturbed by up to
  +-20 % (acceleration, comfortable deceleration, headway, preview, lateral acceleration);
* **conservative**: the expert's path driven slower: its arc length at every time scaled by 0.55-0.75;
* **unsafe**: the first of these that the rule scores <= 3: the planner *ignoring* vehicles, signals,
  pedestrians and closures; the planner taking *another option* at the junction ahead; the planner drifting
  into the oncoming lane.

The rule (:func:`score_trajectory`), on the 20 Hz poses of an alternative over 5 s:

1. a violation at time tau -- the ego's footprint overlapping a vehicle ahead of it, a pedestrian or a
   barrier, or its front bumper crossing a stop line on red -- scores ``3 tau / 5`` (0..3: sooner is worse);
2. ending more than 5 m off the logged route (another branch) scores 2;
3. the footprint crossing the centre line by >= 0.3 m scores 1.5;
4. driving faster than the limit in force by more than 1 m/s scores 2.5;
5. otherwise ``10 - 10 |1 - p| - comfort``, clipped to [4, 10], where ``p`` is the distance covered relative
   to the logged future (1 when the logged ego barely moves) and comfort is ``0.3`` per m/s^2 of longitudinal
   acceleration magnitude beyond 3.5 (at most 1.5).

So the expert lands at ~8.5-10, the conservative at ~5.5-7.5 and the unsafe at 0-3, and RFS on this data means
what it means on WOD-E2E: close to a good trajectory scores its rating, far from every rater decays to 4.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mindvla_jax.data.synthetic.planner import (EGO_FRONT, EGO_WIDTH, DriverParams, MoverState, Route, perturbed,
                                                replay_seen, rollout)
from mindvla_jax.data.synthetic.render import BARRIER, Boxes
from mindvla_jax.data.synthetic.road import LANE_WIDTH, World
from mindvla_jax.data.synthetic.simulate import STATE_STEPS, SimLog, obb_overlap, ego_box

RATED_EVERY = 10          # frames
HORIZON_STEPS = 100       # 5 s at 20 Hz


@dataclass
class Alternative:
    kind: str             # expert | conservative | unsafe
    poses: np.ndarray     # [101, 3] rear-axle x, y, yaw at 20 Hz from the frame on
    score: float
    reason: str


def violation(poses: np.ndarray, k: int, log: SimLog, world: World, barriers: Boxes,
              stride: int = 2) -> tuple[str, float] | None:
    """The first violation along ``poses [K, 3]`` starting at log step ``k``: (kind, seconds) or None."""
    route = world.route
    s_prev = None
    for j in range(0, len(poses), stride):
        x, y, yaw = poses[j]
        kk = min(k + j, log.steps - 1)
        c, h, half = ego_box(x, y, yaw)
        fwd = (math.cos(yaw), math.sin(yaw))
        for i in np.nonzero(log.veh[kk, :, 5] > 0.5)[0]:
            v = log.veh[kk, i]
            dx, dy = v[0] - c[0], v[1] - c[1]
            if dx * dx + dy * dy < 100.0 and dx * fwd[0] + dy * fwd[1] > 0.0 and obb_overlap(
                    c, h, half, v[:2], v[2], (log.veh_size[i, 0] / 2, log.veh_size[i, 1] / 2)):
                return "collision", j * log.dt
        for i in range(log.ped.shape[1]):
            p = log.ped[kk, i]
            if (p[0] - c[0]) ** 2 + (p[1] - c[1]) ** 2 < 36.0 and obb_overlap(
                    c, h, half, p[:2], 0.0, (log.ped_size[i, 0] / 2, log.ped_size[i, 1] / 2)):
                return "collision", j * log.dt
        for i in range(len(barriers.kind)):
            b = barriers.centre[i]
            if (b[0] - c[0]) ** 2 + (b[1] - c[1]) ** 2 < 25.0 and obb_overlap(
                    c, h, half, b[:2], barriers.yaw[i], barriers.half[i, :2]):
                return "collision", j * log.dt
        front = (x + EGO_FRONT * fwd[0], y + EGO_FRONT * fwd[1])
        guess = log.ego[min(k, log.steps - 1), 5] + j * log.dt * max(log.ego[k, 3], 1.0)
        s_front, _ = route.project(np.array([front]), guess - 40.0, guess + 60.0)
        s_front = float(s_front[0])
        if s_prev is not None:
            for it in world.intersections:
                if it.light is not None and s_prev < it.s_stop <= s_front and it.light.state(kk * log.dt) == 2:
                    return "red_light", j * log.dt
        _, d_front = route.project(np.array([(x, y)]), s_front - 5.0, s_front + 5.0)
        s_prev = s_front if abs(float(d_front[0])) < LANE_WIDTH * world.lanes else None
    return None


def score_trajectory(poses: np.ndarray, gt_poses: np.ndarray, k: int, log: SimLog, world: World,
                     barriers: Boxes) -> tuple[float, str]:
    """Score of an alternative (rules 1-5 of the module docstring) and the reason."""
    v = violation(poses, k, log, world, barriers)
    if v is not None:
        return round(3.0 * v[1] / 5.0, 3), v[0]
    s0 = log.ego[k, 5]
    s, d = world.route.project(poses[:, :2], s0 - 5.0, s0 + 120.0)
    if abs(d[-1]) > 5.0 + LANE_WIDTH * (world.lanes - 1):
        return 2.0, "wrong_route"
    if np.min(d - EGO_WIDTH / 2) < -LANE_WIDTH / 2 - 0.3:
        return 1.5, "lane_departure"
    speed = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1) / log.dt
    limit = np.array([world.limit_at(si + EGO_FRONT) for si in s[1:]])
    if np.any(speed > limit + 1.0):
        return 2.5, "speeding"
    length = float(np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1).sum())
    gt_len = float(np.linalg.norm(np.diff(gt_poses[:, :2], axis=0), axis=1).sum())
    p = 1.0 if gt_len < 1.0 else length / gt_len
    acc = np.abs(np.diff(speed)) / log.dt
    comfort = min(1.5, 0.3 * max(0.0, float(acc.max(initial=0.0)) - 3.5))
    score = 10.0 - 10.0 * abs(1.0 - p) - comfort
    return round(float(np.clip(score, 4.0, 10.0)), 3), "ok"


def retime(poses: np.ndarray, factor: float) -> np.ndarray:
    """The same path driven with its arc length at every time scaled by ``factor`` (< 1: slower)."""
    seg = np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    target = s * factor
    yaw = np.unwrap(poses[:, 2])
    return np.stack([np.interp(target, s, poses[:, 0]), np.interp(target, s, poses[:, 1]),
                     np.interp(target, s, yaw)], -1)


def rated_alternatives(k: int, log: SimLog, world: World, route: Route, params: DriverParams,
                       branches: dict, barriers: Boxes, rng: np.random.Generator) -> list[Alternative]:
    """Expert, conservative and unsafe alternatives for the frame at log step ``k``, scored.

    ``branches`` maps a WOD intent to the Route that takes it at the junction ahead (empty when no choice is
    pending)."""
    st0: MoverState = log.ego_states[k]
    snaps = lambda j: log.snapshot(k + j)
    t0 = k * log.dt
    gt = log.ego[k:k + HORIZON_STEPS + 1, :3]
    seen = {}

    def run(r: Route, p: DriverParams, **kw) -> np.ndarray:
        if id(r) not in seen:
            seen[id(r)] = replay_seen(r.path, log, k, HORIZON_STEPS, log.ego[k, 5])
        return rollout(st0, r, t0, HORIZON_STEPS, snaps, p, log.dt, seen=seen[id(r)], **kw)[:, :3]

    expert = run(route, perturbed(params, rng, 0.2))
    out = [Alternative("expert", expert, *score_trajectory(expert, gt, k, log, world, barriers))]
    slow = retime(expert, float(rng.uniform(0.55, 0.75)))
    out.append(Alternative("conservative", slow, *score_trajectory(slow, gt, k, log, world, barriers)))
    candidates = [lambda: run(route, params, ignore=("vehicles", "lights", "pedestrians", "closures", "limits"))]
    candidates += [(lambda r=r: run(r, params)) for _, r in sorted(branches.items())]
    candidates.append(lambda: run(route, params, d_force=-LANE_WIDTH))
    for make in candidates:
        poses = make()
        score, reason = score_trajectory(poses, gt, k, log, world, barriers)
        if score <= 3.0:
            out.append(Alternative("unsafe", poses, score, reason))
            break
    else:
        # nothing unsafe was reachable within 5 s: keep the last (drifting) one with its rule score
        out.append(Alternative("unsafe", poses, score, reason))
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
