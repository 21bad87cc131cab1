"""Alternative futures of a frame under other MindLabel intents: the ground truth of an Intent-CFG fan-out.

The fan-out plans one frame under every intent; to tell whether a planned trajectory is *right* for an
intent (not only that it carries the intent's shape) a frame needs the future the logged driver would have
driven under that intent. Where the road allows one, the logged driver's planner (its own parameters,
:func:`planner.rollout`) is restarted from the frame's logged state against the logged road users, as the
rated candidates are (:func:`rating.candidate_pool`), under:

* ``turning_left`` / ``turning_right``: the other turn options of the junction ahead
  (:meth:`road.World.branch`);
* ``u_turn``: turning back inside the box of the junction ahead, on two-lane roads
  (:meth:`road.World.u_turn_branch`);
* ``lane_change_left`` / ``lane_change_right``: the adjacent lane of the same direction (a lane plan held on
  it; the planner changes only into a clear lane);
* ``stopping``: a stop ``v^2 / (2 B_STOP) + 3`` m ahead in the ego's lane (the planner's stop-line term; a
  stop that could have been a go), only at 2-10 m/s (``STOP_MAX_V``); from higher speeds the ego does not
  stand within 5 s (the judge says ``decelerating``).

Each rollout is kept only where its *own* label equals the intent it was rolled out under: the geometry label
(:func:`mindvla_jax.intents.mindlabel_from_trajectory`, the fan-out's judge) or the state rules of
:mod:`.labels` applied to the rollout -- a turn option executed into the box, its final heading >=
``TURN_DEG`` from the heading entering the box (the logged ego's rule 6), the u-turn option executed and
turned by >= ``U_TURN_MIN_DEG`` (more than any left turn; the whole 180 deg take ~6 s at the 3.2 m/s the turn
allows, so the judge's 150 deg are rarely reached in 5 s), a lane change by :func:`state_class` on its planner
states (geometry reads a lane change on a curve as the curve) -- and where that intent is not the frame's own
label (whose future is the logged one): an option the ego cannot reach within 5 s, a lane change that never
finds a gap, is not stored as something it is not. Only the frames that need them carry them (rated and
intent-probe frames, and the turns at 2 Hz where the box is within reach; ``frames.generate_sequence``), which
keeps the generation cost in check; the intent-probe frames reuse the counterfactual rollouts they already
have for the turns.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from mindvla_jax.intents import MINDLABEL_INTENTS, mindlabel_from_trajectory
from mindvla_jax.data.synthetic.labels import TURN_DEG, interaction_class
from mindvla_jax.data.synthetic.planner import EGO_FRONT, OBSTACLES, Route, replay_seen, rollout, route_for
from mindvla_jax.data.synthetic.rating import HORIZON_STEPS, to_waypoints
from mindvla_jax.data.synthetic.road import GO_LEFT, GO_RIGHT, GO_STRAIGHT, Intersection
from mindvla_jax.data.synthetic.simulate import SimLog

STOP_MAX_V = 10.0          # m/s: from faster the planner does not stand within 5 s
B_STOP = 1.5               # m/s^2: the ``stopping`` alternative's stop is v^2 / (2 B_STOP) + 3 m ahead
TURN_CLASS = {GO_LEFT: "turning_left", GO_RIGHT: "turning_right"}
ALTERNATIVES = ("turning_left", "turning_right", "u_turn", "lane_change_left", "lane_change_right", "stopping")


def geometry_class(waypoints: np.ndarray, v0: float) -> str:
    """The fan-out judge's class name of one future ``[20, 2]`` with initial speed ``v0``."""
    return MINDLABEL_INTENTS[int(mindlabel_from_trajectory(waypoints[None], np.array([v0]))[0])]


def _u_turn_route(sc, it: Intersection) -> Route | None:
    path = sc.world.u_turn_branch(it)
    if path is None:
        return None
    # the straight option's lane plan: the ego stays in the right lane up to the box
    return route_for(sc.world, path, branch_at=it, intent=GO_STRAIGHT)


TURN_REACH_S = 4.0        # turns are rolled out where the box is within this many seconds at the current pace
U_TURN_REACH_M = 25.0     # u-turns are tried on every frame whose front bumper is this close to the box
U_TURN_MIN_DEG = 100.0    # a u-turn rollout that turned more than any left turn can (90 deg) is a u-turn


def alternative_futures(k: int, log: SimLog, sc, it: Intersection | None, branches: dict[int, Route],
                        logged: int, known: dict[int, np.ndarray] | None = None,
                        which: tuple[str, ...] = ALTERNATIVES) -> dict[str, np.ndarray]:
    """{MindLabel class name: waypoints [20, 2] (the frame's ego frame, metres)} of the frame at log step ``k``.

    ``it``: the junction ahead whose choice is still pending (None if none); ``branches``: {WOD option: Route}
    of its other options; ``logged``: the frame's own class index (never returned); ``known``: futures already
    rolled out per option (the intent probe's counterfactuals), reused instead of rolling out again;
    ``which``: the classes to try (a subset of :data:`ALTERNATIVES`)."""
    pose = tuple(log.ego[k, :3])
    v0 = float(log.ego[k, 3])
    st0 = log.ego_states[k]
    seen: dict = {}

    def run(r: Route, states: list | None = None) -> np.ndarray:
        if id(r.path) not in seen:
            seen[id(r.path)] = replay_seen(r.path, log, k, HORIZON_STEPS, log.ego[k, 5])
        poses = rollout(st0, r, k * log.dt, HORIZON_STEPS, lambda j: log.snapshot(k + j), sc.ego_params, log.dt,
                        seen=seen[id(r.path)], states=states)
        return to_waypoints(poses[:, :3], pose)

    cands: list[tuple[str, object]] = []
    # rollouts that cannot reach their class within 5 s are not run (the cost, docs/synthetic.md): a turn
    # needs the box within 4 s at the current pace, a u-turn needs it within U_TURN_REACH_M, a stop within 5 s
    # needs a moderate speed
    to_box = it.s_entry - (float(log.ego[k, 5]) + EGO_FRONT) if it is not None else np.inf
    if it is not None:
        for o, r in sorted(branches.items()):
            if o in TURN_CLASS and (known and o in known or to_box <= TURN_REACH_S * max(v0, 3.0)):
                cands.append((TURN_CLASS[o], known[o] if known and o in known else r))
        if to_box <= U_TURN_REACH_M:
            cands.append(("u_turn", _u_turn_route(sc, it)))
    if sc.world.lanes == 2:
        lane = st0.target_lane
        other = 1 - lane
        side = "lane_change_left" if other < lane else "lane_change_right"
        cands.append((side, replace(sc.route, lane_plan=lambda s, other=other: other)))
    if 2.0 <= v0 <= STOP_MAX_V:
        s_stop = float(log.ego[k, 5]) + EGO_FRONT + v0 * v0 / (2.0 * B_STOP) + 3.0
        cands.append(("stopping", replace(sc.route, closures=[*sc.route.closures, (s_stop, s_stop + 5.0,
                                                                                    st0.shift.d_to)])))
    out: dict[str, np.ndarray] = {}
    for name, how in cands:
        if how is None or name not in which or name in out or MINDLABEL_INTENTS.index(name) == logged:
            continue
        states = [st0] if name.startswith("lane_change") else None
        wp = how if isinstance(how, np.ndarray) else run(how, states)
        # a branch rollout that drove into the box (its rear axle past the entry) and turned there: its final
        # heading against the route's heading entering the box (a curve before the box does not count)
        in_box = float(np.linalg.norm(np.diff(np.concatenate([np.zeros((1, 2)), wp]), axis=0), axis=1).sum()) \
            >= to_box + EGO_FRONT
        turned = 0.0 if it is None else math.degrees(math.remainder(
            pose[2] + math.radians(turned_deg(wp)) - it.heading_in, 2 * math.pi))
        if name == "u_turn" and turned < -90.0:
            turned += 360.0              # past 180 deg the remainder wraps
        state_says = ((name == "u_turn" and in_box and turned >= U_TURN_MIN_DEG) or
                      (name == "turning_left" and in_box and turned >= TURN_DEG) or
                      (name == "turning_right" and in_box and -turned >= TURN_DEG) or
                      (states is not None and state_class(states, sc.world, log.dt) == name))
        if geometry_class(wp, v0) == name or state_says:
            out[name] = np.asarray(wp, np.float64)
    return out


def turned_deg(waypoints: np.ndarray) -> float:
    """Heading change (deg, left > 0) of a future from its start to its last moving step (its final heading
    in the frame's ego frame)."""
    pts = np.concatenate([np.zeros((1, 2)), np.asarray(waypoints, np.float64)])
    step = np.diff(pts, axis=0)
    moving = np.linalg.norm(step, axis=1) > 0.05
    if not moving.any():
        return 0.0
    return math.degrees(float(np.unwrap(np.concatenate([[0.0], np.arctan2(step[moving, 1], step[moving, 0])]))[-1]))


def state_class(states: list, world, dt: float) -> str:
    """The state labeller's class (:func:`labels.interaction_class`) of a rollout on the route from its planner
    states. Why for lane changes: on a curved road the geometry judge reads a lane change as a curve (its
    curve rule comes first), while the rollout's own lane shift says what the driver did."""
    ego = np.array([(st.x, st.y, st.yaw, st.v, st.a, st.s, st.d_ref()) for st in states])
    binding = np.array([OBSTACLES.index(st.binding) for st in states])
    shifts = {(st.shift.s_start, st.shift.d_from, st.shift.d_to): st.shift for st in states[::5]}
    return interaction_class(ego, binding, list(shifts.values()), world, dt)
