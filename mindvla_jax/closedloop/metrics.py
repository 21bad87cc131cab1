"""What a closed-loop rollout did: safety events, rule violations, progress, comfort, and a PDM-style score.

Every quantity is computed from the rollout's 20 Hz log over its frames (frame 0 to the last; the warm-up,
driven by the world's own driver, is not scored) against the world's own geometry and rules. Route
coordinates are those of the route's lane-0 centreline (``s`` along it, ``d`` to the right); the ego's
footprint centre is 1.4 m ahead of its rear axle. docs/closed_loop.md lists every metric with its rule.

The score follows NAVSIM's PDM score: multiplicative gates for the failures that make a drive unacceptable,
times a weighted average of how well it drove otherwise::

    score = NC * DAC * DDC * RL * YLD * (5 EP + 5 TTC + 2 C + 2 SL) / 14

=====  ====================================================================================================
NC     no at-fault collision: 0 after hitting a vehicle ahead of the ego or a pedestrian, 0.5 after hitting
       only obstacles (construction barriers, parked cars), else 1 (a vehicle running into the ego from
       behind is not the ego's fault: counted, not gated)
DAC    drivable area: 0 if the footprint centre ever left the paved road (carriageways + shoulders, boxes)
DDC    driving direction: wrong-lane distance (centre over the centre line, outside boxes) < 2 m: 1, < 6 m:
       0.5, else 0 (NAVSIM's thresholds)
RL     red light: 0 if the front bumper crossed a stop line on red
YLD    yield: 0.5 if the front bumper crossed a crosswalk while a walking pedestrian was in the ego's lane
       corridor there (the world's own driver yields by the same corridor), else 1
EP     ego progress: the route distance covered over the expert's on the same scenario, clipped to [0, 1]
       (1 where the expert itself covers under 5 m: nothing to make)
TTC    time to collision: 0 if, at 10 Hz while moving, the ego (at its speed and yaw rate) and a road user ahead
       (at its velocity) overlap within 0.9 s (checked at 0.3, 0.6, 0.9 s), else 1
C      comfort: the share of 20 Hz steps within NAVSIM's bounds (longitudinal acceleration in [-4.05, 2.4],
       |lateral| <= 4.89 m/s^2, |jerk| <= 4.13 m/s^3; accelerations smoothed over 0.25 s)
SL     speed limit: the share of steps not more than 0.5 m/s over the limit in force at the front bumper
=====  ====================================================================================================

EP, TTC and C are NAVSIM's weights (5, 5, 2); SL and YLD are this world's additions (its signs and
crosswalks are what the paper's world has and NAVSIM's metric does not check). The world has no stop signs:
a stop line exists only at signalised boxes, so "stop violations" are the red-light runs (RL) and the
crosswalk yields (YLD).
"""

from __future__ import annotations

import math

import numpy as np

from mindvla_jax.data.synthetic.objects import Furniture
from mindvla_jax.data.synthetic.planner import CORRIDOR, EGO_FRONT, EGO_LENGTH
from mindvla_jax.data.synthetic.rating import barrier_boxes
from mindvla_jax.data.synthetic.road import LANE_WIDTH, SHOULDER
from mindvla_jax.data.synthetic.simulate import ego_box, obb_overlap

# NAVSIM's comfort bounds (m/s^2, m/s^3) and its DDC thresholds (m)
A_LON_MIN, A_LON_MAX, A_LAT_MAX, JERK_MAX = -4.05, 2.4, 4.89, 4.13
DDC_FULL_M, DDC_HALF_M = 2.0, 6.0
TTC_S = (0.3, 0.6, 0.9)
SPEED_TOL = 0.5            # m/s over the limit before it counts (the rated trajectories' tolerance)
MIN_EXPERT_PROGRESS = 5.0  # m: below this the expert made no progress to compare with
LEFT_ROUTE_HEADING = math.radians(60.0)
LEFT_ROUTE_BEYOND = 5.0    # m beyond the paved band: the ego is no longer on this road
WEIGHTS = {"ep": 5.0, "ttc": 5.0, "comfort": 2.0, "speed": 2.0}
GATES = ("nc", "dac", "ddc", "rl", "yld")
_PARKED = 3                # agents.KIND_CODES["parked"]


def _smooth(x: np.ndarray, n: int = 5) -> np.ndarray:
    if len(x) < n:
        return x
    pad = np.concatenate([np.full(n // 2, x[0]), x, np.full(n - 1 - n // 2, x[-1])])
    return np.convolve(pad, np.ones(n) / n, mode="valid")


def _route_coords(r):
    """Per scored step: route s and d of the footprint centre, the heading error to the route, in a box."""
    world, e = r.scenario.world, r.log.ego[r.k0:r.k_end + 1]
    route = world.route
    c = EGO_FRONT - EGO_LENGTH / 2
    centres = e[:, :2] + c * np.stack([np.cos(e[:, 2]), np.sin(e[:, 2])], -1)
    s = np.empty(len(e))
    d = np.empty(len(e))
    for i in range(len(e)):
        si, di = route.project(centres[i:i + 1], e[i, 5] - 5.0, e[i, 5] + 10.0)
        s[i], d[i] = si[0], di[0]
    herr = np.abs(np.angle(np.exp(1j * (e[:, 2] - route.heading_at(s)))))
    in_box = np.zeros(len(e), bool)
    for it in world.intersections:
        rel = centres - it.centre
        ch, sh = math.cos(it.heading_in), math.sin(it.heading_in)
        lx, ly = rel[:, 0] * ch + rel[:, 1] * sh, -rel[:, 0] * sh + rel[:, 1] * ch
        in_box |= (np.abs(lx) <= it.half_size) & (np.abs(ly) <= it.half_size)
    return centres, s, d, herr, in_box


def scenario_metrics(r, expert_progress: float | None = None) -> dict:
    """The metrics of rollout ``r`` (:class:`mindvla_jax.closedloop.loop.Rollout`) as plain numbers, with the
    score and its terms (module docstring), and ``events``: the first step, time and kind of every collision
    and violation (what the failure snapshot shows). ``expert_progress``: the expert's route progress on the
    same scenario (m; None: EP is not defined and the score uses EP = 1)."""
    world, log = r.scenario.world, r.log
    steps = r.steps
    e = log.ego[r.k0:r.k_end + 1]
    dt = log.dt
    t = (steps - r.k0) * dt
    centres, s, d, herr, in_box = _route_coords(r)
    hw = world.half_width
    lo, hi = -LANE_WIDTH / 2 - hw - SHOULDER, -LANE_WIDTH / 2 + hw + SHOULDER
    gone = ((~in_box) & (herr > LEFT_ROUTE_HEADING)) | (d < lo - LEFT_ROUTE_BEYOND) | (d > hi + LEFT_ROUTE_BEYOND)
    on = ~np.logical_or.accumulate(gone)
    events: list[dict] = []

    def event(i: int, kind: str, what: str) -> None:
        events.append({"step": int(steps[i]), "t": round(float(t[i]), 2), "kind": kind, "what": what})

    # off-road: outside the paved band and no box (after leaving the route other than through a box: off-road)
    off = (~in_box) & ((d < lo) | (d > hi))
    left_via_box = bool((~on).any()) and bool(in_box[max(int(np.argmax(~on)) - 40, 0):int(np.argmax(~on)) + 1].any())
    off_road = np.where(on, off, not left_via_box)
    if off_road.any():
        event(int(np.argmax(off_road)), "off_road", f"d = {d[int(np.argmax(off_road))]:.1f} m")
    # wrong lane: the centre over the centre line, on the road, outside boxes
    step_len = np.concatenate([[0.0], np.linalg.norm(np.diff(e[:, :2], axis=0), axis=1)])
    wrong = on & ~in_box & ~off & (d < -LANE_WIDTH / 2)
    if wrong.any():
        event(int(np.argmax(wrong)), "wrong_lane", "over the centre line")
    wrong_m = float(step_len[wrong].sum())
    # collisions
    collisions = _collisions(r, centres, event)
    # red lights (front bumper over a stop line on red, while on the route)
    front = e[:, 5] + EGO_FRONT
    red = 0
    for i in range(1, len(e)):
        if not on[i]:
            break
        for it in world.intersections:
            if it.light is not None and front[i - 1] < it.s_stop <= front[i] and it.light.state(steps[i] * dt) == 2:
                red += 1
                event(i, "red_light", f"junction {it.index}")
    yields = _yields(r, front, on, event)
    # speed
    limit = np.array([world.limit_at(x) for x in front])
    excess = np.where(on, e[:, 3] - limit, -np.inf)
    speeding = excess > SPEED_TOL
    if speeding.any():
        event(int(np.argmax(speeding)), "speeding", f"{excess[int(np.argmax(speeding))]:.1f} m/s over")
    # progress along the route (rear axle arc length while on it)
    progress = float(np.max(e[on, 5]) - e[0, 5]) if on.any() else 0.0
    if expert_progress is None:
        ep = 1.0
        ratio = float("nan")
    else:
        ratio = progress / expert_progress if expert_progress >= MIN_EXPERT_PROGRESS else 1.0
        ep = float(np.clip(ratio, 0.0, 1.0))
    # comfort
    a_lon = _smooth(e[:, 4])
    yaw_rate = np.gradient(np.unwrap(e[:, 2]), dt)
    a_lat = _smooth(e[:, 3] * yaw_rate)
    jerk = np.gradient(a_lon, dt)
    comfortable = ((a_lon >= A_LON_MIN) & (a_lon <= A_LON_MAX) & (np.abs(a_lat) <= A_LAT_MAX)
                   & (np.abs(jerk) <= JERK_MAX))
    ttc_steps = _ttc_violations(r)
    veh_hits = sum(c["kind"] == "vehicle" and c["at_fault"] for c in collisions)
    ped_hits = sum(c["kind"] == "pedestrian" for c in collisions)
    obs_hits = sum(c["kind"] == "obstacle" for c in collisions)
    terms = {
        "nc": 0.0 if veh_hits or ped_hits else 0.5 if obs_hits else 1.0,
        "dac": 0.0 if off_road.any() else 1.0,
        "ddc": 1.0 if wrong_m < DDC_FULL_M else 0.5 if wrong_m < DDC_HALF_M else 0.0,
        "rl": 0.0 if red else 1.0,
        "yld": 0.5 if yields else 1.0,
        "ep": ep, "ttc": 0.0 if ttc_steps else 1.0, "comfort": float(comfortable.mean()),
        "speed": float(1.0 - speeding.mean()),
    }
    gate = float(np.prod([terms[g] for g in GATES]))
    score = gate * sum(WEIGHTS[k] * terms[k] for k in WEIGHTS) / sum(WEIGHTS.values())
    events.sort(key=lambda ev: ev["step"])
    return {
        "scenario": r.spec.name, "cluster": r.spec.cluster, "policy": r.policy, "seconds_driven": float(t[-1]),
        "collisions_vehicle": int(veh_hits), "collisions_pedestrian": int(ped_hits),
        "collisions_obstacle": int(obs_hits),
        "collisions_from_behind": int(sum(c["kind"] == "vehicle" and not c["at_fault"] for c in collisions)),
        "collided": float(bool(veh_hits or ped_hits or obs_hits)),
        "red_light_runs": int(red), "yield_violations": int(yields),
        "off_road_s": float(off_road.sum() * dt), "off_road_frac": float(off_road.mean()),
        "wrong_lane_s": float(wrong.sum() * dt), "wrong_lane_m": wrong_m,
        "left_route": float(not on[-1]),
        "speeding_frac": float(speeding.mean()), "max_over_limit": float(max(excess.max(), 0.0)),
        "progress_m": progress,
        "expert_progress_m": float("nan") if expert_progress is None else float(expert_progress),
        "progress_ratio": float(ratio), "route_completion": ep,
        "route_completed": float(ep >= 0.9 and bool(on[-1])),
        "max_abs_jerk": float(np.abs(jerk).max()), "max_abs_lat_acc": float(np.abs(a_lat).max()),
        "comfort": terms["comfort"], "ttc_violation_steps": int(ttc_steps),
        "score": float(score), "terms": terms, "collision_list": collisions, "events": events,
        "seconds": dict(r.seconds),
    }


def _collisions(r, centres, event) -> list[dict]:
    """Every object the footprint overlapped (first step each): vehicles (at fault when the other is ahead
    of the ego's centre), parked cars and barriers (obstacles), pedestrians."""
    log, steps = r.log, r.steps
    e = log.ego[r.k0:r.k_end + 1]
    barriers = barrier_boxes(Furniture(r.scenario.world).base)
    seen: dict[tuple, dict] = {}
    for i, k in enumerate(steps):
        c, yaw, half = ego_box(*e[i, :3])
        fwd = (math.cos(yaw), math.sin(yaw))
        for j in np.nonzero(log.veh[k, :, 5] > 0.5)[0]:
            v = log.veh[k, j]
            if math.hypot(v[0] - c[0], v[1] - c[1]) < 10.0 and obb_overlap(
                    c, yaw, half, v[:2], v[2], (log.veh_size[j, 0] / 2, log.veh_size[j, 1] / 2)):
                parked = int(log.veh_kind[j]) == _PARKED
                key = ("obstacle" if parked else "vehicle", int(log.veh_id[j]))
                if key not in seen:
                    ahead = (v[0] - c[0]) * fwd[0] + (v[1] - c[1]) * fwd[1] > 0.0
                    seen[key] = {"kind": key[0], "id": key[1], "step": int(k), "at_fault": bool(ahead or parked)}
                    event(i, "collision", f"{'parked car' if parked else 'vehicle'} {key[1]}"
                          + ("" if ahead or parked else " (from behind)"))
        for j in range(log.ped.shape[1]):
            p = log.ped[k, j]
            if math.hypot(p[0] - c[0], p[1] - c[1]) < 6.0 and obb_overlap(
                    c, yaw, half, p[:2], 0.0, (log.ped_size[j, 0] / 2, log.ped_size[j, 1] / 2)):
                key = ("pedestrian", j)
                if key not in seen:
                    seen[key] = {"kind": "pedestrian", "id": j, "step": int(k), "at_fault": True}
                    event(i, "collision", f"pedestrian {j}")
        for b in range(len(barriers.kind)):
            bc = barriers.centre[b]
            if math.hypot(bc[0] - c[0], bc[1] - c[1]) < 5.0 and obb_overlap(
                    c, yaw, half, bc[:2], barriers.yaw[b], barriers.half[b, :2]):
                key = ("obstacle", int(barriers.oid[b]) * 1000 + b)
                if key not in seen:
                    seen[key] = {"kind": "obstacle", "id": key[1], "step": int(k), "at_fault": True}
                    event(i, "collision", "construction barrier")
    return sorted(seen.values(), key=lambda c: c["step"])


def _yields(r, front, on, event) -> int:
    """Crossings of a crosswalk (front bumper) while a walking pedestrian is within the ego's lane corridor
    there (|d_ped - d_ego| < CORRIDOR + 0.3, within 4 m of the crosswalk along the route)."""
    world, log, steps = r.scenario.world, r.log, r.steps
    e = log.ego[r.k0:r.k_end + 1]
    n = 0
    for cw in world.crosswalks:
        cross = np.nonzero(on[1:] & (front[:-1] < cw.s) & (front[1:] >= cw.s))[0] + 1
        for i in cross:
            k = steps[i]
            p = log.ped[k]
            walking = np.hypot(p[:, 2], p[:, 3]) > 0.05
            if not walking.any():
                continue
            sp, dp = world.route.project(p[walking, :2], cw.s - 10.0, cw.s + 10.0)
            _, d_ego = world.route.project(e[i:i + 1, :2], e[i, 5] - 2.0, e[i, 5] + 2.0)
            if np.any((np.abs(sp - cw.s) < 4.0) & (np.abs(dp - d_ego[0]) < CORRIDOR + 0.3)):
                n += 1
                event(int(i), "yield", "crosswalk with a pedestrian in the ego's lane")
    return n


def _ttc_violations(r) -> int:
    """10 Hz steps, while the ego moves, at which it and a road user ahead overlap within 0.9 s when both
    keep their velocity (not counting a step already in contact)."""
    log, steps = r.log, r.steps
    e = log.ego[r.k0:r.k_end + 1]
    n = 0
    for i in range(0, len(e), 2):
        if e[i, 3] < 0.5:
            continue
        k = steps[i]
        c, yaw, half = ego_box(*e[i, :3])
        u = np.array([math.cos(yaw), math.sin(yaw)])
        others = []
        for j in np.nonzero(log.veh[k, :, 5] > 0.5)[0]:
            v = log.veh[k, j]
            if math.hypot(v[0] - c[0], v[1] - c[1]) < 30.0 and (v[:2] - c) @ u > 0.0:
                others.append((v[:2], v[2], v[3] * np.array([math.cos(v[2]), math.sin(v[2])]),
                               (log.veh_size[j, 0] / 2, log.veh_size[j, 1] / 2)))
        for j in range(log.ped.shape[1]):
            p = log.ped[k, j]
            if math.hypot(p[0] - c[0], p[1] - c[1]) < 20.0 and (p[:2] - c) @ u > 0.0:
                others.append((p[:2], 0.0, p[2:], (log.ped_size[j, 0] / 2, log.ped_size[j, 1] / 2)))
        if not others:
            continue
        if any(obb_overlap(c, yaw, half, o[0], o[1], o[3]) for o in others):
            continue
        ce = np.asarray(c, np.float64)
        w = float(np.angle(np.exp(1j * (e[i, 2] - e[max(i - 1, 0), 2])))) / log.dt if i else 0.0
        hit = False
        for tau in TTC_S:
            # the ego keeps its speed and yaw rate (on a curve a straight extrapolation leaves the road and
            # "hits" the parked cars on the shoulder); the others keep their velocity
            if abs(w) > 1e-4:
                r_turn = e[i, 3] / w
                ct = ce + r_turn * np.array([math.sin(yaw + w * tau) - math.sin(yaw),
                                             math.cos(yaw) - math.cos(yaw + w * tau)])
            else:
                ct = ce + e[i, 3] * tau * u
            if any(obb_overlap(ct, yaw + w * tau, half, o[0] + tau * o[2], o[1], o[3]) for o in others):
                hit = True
                break
        n += hit
    return n


# The per-scenario numbers that are aggregated over scenarios (with intervals), in table order.
SUMMARY = ("score", "route_completion", "route_completed", "progress_m", "collided", "collisions_vehicle",
           "collisions_pedestrian", "collisions_obstacle", "red_light_runs", "yield_violations", "off_road_frac",
           "wrong_lane_m", "left_route", "speeding_frac", "max_over_limit", "comfort", "max_abs_jerk",
           "max_abs_lat_acc", "ttc_violation_steps")
