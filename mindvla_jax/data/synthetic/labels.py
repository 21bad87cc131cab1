"""Labels of the label sidecar: templated QA grounded in the world state, the 20-class intent, the probe rules.

QA (``qa`` in ``labels.jsonl``; the first pair is always the DRIVING question,
:data:`mindvla_jax.data.prompt.DRIVING_QUESTION`). Every answer begins with the frame's intent token
(``mindvla_jax.data.prompt.INTENT_TOKENS``), the answer format of the prompt encoder, so any pair can be
trained on:

=========  =====================================  ==========================================================
name       question                               answer is grounded in
=========  =====================================  ==========================================================
driving    What should the ego vehicle do next?   intent token + the planner's binding constraint / manoeuvre
motion     Should the ego proceed, yield or stop? the binding constraint (light, pedestrian, vehicle, box)
light      What color is the traffic light?       the signal head ahead, if its lit face is in the images
lead       Is there a vehicle ahead?              the nearest vehicle in the ego's lane within 50 m
road       What is the road shape ahead?          the route geometry over the next 50 m
limit      What is the speed limit?               the zone the ego is in (its sign may be long passed)
sign       What does the speed sign show?         the sign plate ahead, if its face is in the images
pedestrian Is a pedestrian crossing?              a pedestrian on the road ahead, in the images
=========  =====================================  ==========================================================

The language is closed: :func:`language_corpus` enumerates every question and every answer the templates can
produce, which is what the tokenizer is trained on.

The 20-class intent (``intent20`` in the sidecar: an index into
:data:`mindvla_jax.intents.MINDLABEL_INTENTS`) is labelled by :func:`interaction_intent` from the
simulation's own state over the frame's next 5 s (log steps ``k .. k + 100``), not from the trajectory's
geometry: the logged ego's planner binding (``planner.OBSTACLES``: what its IDM reacts to), its logged
acceleration and speed, its lane shifts (``MoverState.shift``) and why they happen (a closure ahead in its
lane or not), the junction option it executes, and the route's own heading change. Why state and not geometry:
geometry cannot see *why* the ego slows -- a queue, a lead car, a pedestrian or a red light look alike -- and
the paper's interaction classes are exactly those reasons. First matching rule wins:

1. ``braking``: the logged speed drops by >= 2 m/s within 0.5 s (>= 4 m/s^2 hard braking) somewhere in the
   window.
2. ``avoiding_obstacle``: a lane closure binds the ego for >= 0.5 s (it stops or slows before the blocked
   lane), or a lane shift away from a closed lane moves the ego >= 1 m sideways in the window.
3. ``yielding``: a pedestrian on or stepping into its lane, or a box still occupied by cross traffic, binds
   for >= 0.5 s while the ego slows (its lowest speed is >= 1 m/s below the first, or below 0.5 m/s).
4. ``waiting``: it moves < 1.5 m in 5 s (standing at a red light, in a queue behind a stopped vehicle).
5. ``lane_change_left/right``: any other lane shift (before a left turn, back after a closure) moves it
   >= 1 m sideways in the window (d grows to the right).
6. ``turning_left/right``: the route turns by >= 20 deg inside a junction box over the arc length the ego
   covers in the window (the junction option it executes; a u-turn option, were the route to take one, is
   ``u_turn``).
7. ``stopping`` (first speed >= 1 m/s, last < 0.5 m/s); 8. ``starting`` (first < 1 m/s, and it moves).
9. ``following``: a vehicle ahead binds the ego for >= 60 % of the window, it keeps moving (> 1 m/s), and the
   vehicle is in its lane within a 2.5 s time headway at two of the window's start, middle and end (a leader
   far ahead still slows the IDM a little; that is cruising).
10. ``curve_left/right``: the route turns by >= 12 deg outside junction boxes over the covered arc length.
11. ``accelerating`` / ``decelerating`` (last minus first speed >= +2 / <= -2 m/s); 12. ``creeping``
    (never above 3 m/s); 13. otherwise ``cruising``.

Never produced by the logged ego: ``u_turn`` (the route never takes one; u-turn *alternatives* are rolled
out on two-lane crossings, :mod:`.alternatives`), ``pulling_over`` and ``reversing`` (the driver model has no
parking or reverse gear; no label is faked for them).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from mindvla_jax.intents import MINDLABEL_INTENTS
from mindvla_jax.data.prompt import DRIVING_QUESTION, INTENT_TOKENS, wod_intent_to_class
from mindvla_jax.data.synthetic.planner import CORRIDOR, EGO_FRONT, OBSTACLES
from mindvla_jax.data.synthetic.road import GO_LEFT, GO_RIGHT, LANE_WIDTH

QUESTIONS = {
    "driving": DRIVING_QUESTION,
    "motion": "Should the ego proceed, yield or stop?",
    "light": "What color is the traffic light?",
    "lead": "Is there a vehicle ahead?",
    "road": "What is the road shape ahead?",
    "limit": "What is the speed limit?",
    "sign": "What does the speed sign show?",
    "pedestrian": "Is a pedestrian crossing?",
}
LIGHT_WORDS = ("green", "yellow", "red")
ROAD_ANSWERS = {"straight": "straight road.", "curve_left": "curve to the left.", "curve_right": "curve to the right.",
                "cross": "intersection ahead.", "tee": "t junction ahead."}
GAP_BUCKETS = tuple(range(5, 55, 5))
LIMITS = (30, 40, 50, 60)


WINDOW_STEPS = 100        # 5 s at 20 Hz: the future the label describes
HARD_BRAKE = 4.0          # m/s^2
BIND_MIN_S = 0.5          # an obstacle "binds" the window when it binds this long
FOLLOW_SHARE = 0.6        # share of the window a vehicle ahead binds for ``following``
FOLLOW_HEADWAY_S = 2.5    # ... and it is within this time headway (at two of the window's start, middle, end)
SHIFT_M = 1.0             # sideways motion of a lane shift inside the window
TURN_DEG, CURVE_DEG = 20.0, 12.0


def interaction_intent(log, k: int, world) -> int:
    """The MindLabel class index (:data:`MINDLABEL_INTENTS`) of the frame at log step ``k`` of ``log``
    (:class:`~mindvla_jax.data.synthetic.simulate.SimLog`) on ``world``, from the state over its next 5 s
    (rules in the module docstring)."""
    j = np.arange(k, min(k + WINDOW_STEPS, log.steps - 1) + 1)
    shifts = {}
    for i in j[::5]:
        sh = log.ego_states[i].shift
        shifts[(sh.s_start, sh.d_from, sh.d_to)] = sh
    gaps = np.array([lead_gap(log, int(i), world) for i in (k, k + WINDOW_STEPS // 2, j[-1])])
    return MINDLABEL_INTENTS.index(interaction_class(log.ego[j], log.ego_binding[j], list(shifts.values()), world,
                                                     log.dt, gaps))


def lead_gap(log, k: int, world) -> float:
    """Bumper gap (m) from the ego to the nearest same-direction vehicle ahead in its lane corridor within 60 m
    at log step ``k``, NaN if none (cached on the log: the windows of neighbouring frames overlap)."""
    if k in log._lead_gaps:
        return log._lead_gaps[k]
    e = log.ego[k]
    gap = math.nan
    alive = np.nonzero(log.veh[k, :, 5] > 0.5)[0]
    near = alive[np.linalg.norm(log.veh[k, alive, :2] - e[:2], axis=1) < 70.0] if len(alive) else alive
    if len(near):
        s, d = world.route.project(log.veh[k, near, :2], e[5], e[5] + 70.0)
        aligned = np.cos(log.veh[k, near, 2] - world.route.heading_at(s)) > 0.7
        g = s - log.veh_size[near, 0] / 2 - (e[5] + EGO_FRONT)
        ok = aligned & (np.abs(d - e[6]) < CORRIDOR) & (g > -1.0) & (g <= 60.0)
        if np.any(ok):
            gap = max(float(g[ok].min()), 0.0)
    log._lead_gaps[k] = gap
    return gap


def _close(gaps, v: np.ndarray) -> bool:
    """The vehicle ahead is within car-following range: present at two of the three samples and at a time
    headway <= FOLLOW_HEADWAY_S there (a leader far ahead still slows the IDM a little, but that is cruising)."""
    if gaps is None:
        return True
    g = np.asarray(gaps, np.float64)
    speed = np.maximum(v[np.linspace(0, len(v) - 1, len(g)).round().astype(int)], 1.0)
    near = np.isfinite(g) & (g <= FOLLOW_HEADWAY_S * speed)
    return int(near.sum()) >= 2


def _heading_change(route, lo: float, hi: float) -> float:
    """Signed heading change of the route path (deg, left positive) from arc length ``lo`` to ``hi``."""
    if hi <= lo:
        return 0.0
    h = route.heading_at(np.array([lo, hi]))
    return math.degrees(math.remainder(float(h[1] - h[0]), 2 * math.pi))


def interaction_class(ego: np.ndarray, binding: np.ndarray, shifts, world, dt: float,
                      lead_gaps: np.ndarray | None = None) -> str:
    """The MindLabel class name of a window of the logged ego: ``ego [W, 7]`` (x, y, yaw, v, a, s, d_ref per
    20 Hz step, :class:`SimLog` layout), ``binding [W]`` (indices into ``planner.OBSTACLES``), the lane shifts
    (``planner.LaneShift``) in force during it, the ``world`` it drives (closures, junctions, route) and the
    gaps to the vehicle ahead at the window's start, middle and end (NaN: none; None: not known, the binding
    alone decides ``following``). Separate from :func:`interaction_intent` so that a hand-built state can be
    labelled."""
    ego = np.asarray(ego, np.float64)
    if ego.ndim != 2 or ego.shape[1] != 7 or len(ego) < 2:
        raise ValueError(f"interaction_class: ego must be [W >= 2, 7] (x, y, yaw, v, a, s, d_ref), got {ego.shape}")
    names = np.asarray(OBSTACLES)[np.asarray(binding, np.int64)]
    bound = lambda *kinds: float(np.isin(names, kinds).sum()) * dt
    v, s = ego[:, 3], ego[:, 5]
    v0, v1 = float(v[0]), float(v[-1])
    travelled = float(np.linalg.norm(np.diff(ego[:, :2], axis=0), axis=1).sum())
    closed = [c.lane * LANE_WIDTH for c in world.closures]

    def moved(sh) -> float:            # sideways motion of a shift inside the window (> 0: to the right)
        return sh.d(float(s[-1])) - sh.d(float(s[0]))

    def avoids(sh) -> bool:            # a shift out of a lane that a closure ahead blocks
        return sh.d_to < sh.d_from and any(
            abs(sh.d_from - d) < 0.1 and c.s_start - 100.0 <= sh.s_start <= c.s_end
            for c, d in zip(world.closures, closed))

    n = min(10, len(v) - 1)               # 0.5 s: a one-step IDM spike is not a hard brake
    if float((v[:-n] - v[n:]).max()) >= HARD_BRAKE * n * dt:
        return "braking"
    if bound("closure") >= BIND_MIN_S or any(avoids(sh) and abs(moved(sh)) >= SHIFT_M for sh in shifts):
        return "avoiding_obstacle"
    if bound("pedestrian", "box") >= BIND_MIN_S and (float(v.min()) <= v0 - 1.0 or float(v.min()) < 0.5):
        return "yielding"
    if travelled < 1.5:
        return "waiting"
    lateral = [moved(sh) for sh in shifts if abs(moved(sh)) >= SHIFT_M]
    if lateral:
        return "lane_change_right" if max(lateral, key=abs) > 0 else "lane_change_left"
    lo, hi = float(s[0]), float(s[-1])
    in_boxes = 0.0
    for it in world.intersections:
        a, b = max(lo, it.s_entry), min(hi, it.s_exit)
        turn = _heading_change(world.route, a, b)
        in_boxes += turn
        if it.choice in (GO_LEFT, GO_RIGHT) and abs(turn) >= TURN_DEG:
            return "turning_left" if turn > 0 else "turning_right"
    if v0 >= 1.0 and v1 < 0.5:
        return "stopping"
    if v0 < 1.0:
        return "starting"
    if bound("vehicle") >= FOLLOW_SHARE * (len(v) - 1) * dt and float(v.min()) > 1.0 and _close(lead_gaps, v):
        return "following"
    curve = _heading_change(world.route, lo, hi) - in_boxes
    if abs(curve) >= CURVE_DEG:
        return "curve_left" if curve > 0 else "curve_right"
    if v1 - v0 >= 2.0:
        return "accelerating"
    if v0 - v1 >= 2.0:
        return "decelerating"
    if float(v.max()) < 3.0:
        return "creeping"
    return "cruising"


@dataclass
class FrameFacts:
    """What the QA of one frame is grounded in (all from the world state and the visibility record)."""

    intent: int                    # WOD intent of the frame
    binding: str                   # planner.OBSTACLES entry that binds the ego now
    light: int | None              # state of the signal head ahead whose face is visible, else None
    lead_gap: float | None         # gap to the vehicle ahead in the ego's lane (<= 50 m), else None
    lead_braking: bool
    road: str                      # ROAD_ANSWERS key for the next 50 m
    limit_kmh: int
    sign_kmh: int | None           # the plate ahead whose face is visible
    ped_side: str | None           # "left"/"right": a visible pedestrian crossing ahead comes from that side
    lane_change: int               # -1 to the left, +1 to the right, 0 none
    turning: int                   # the intent being executed inside a box (0 outside)
    approaching: bool              # inside the intent window before a box
    stopped: bool


def _bucket(gap: float) -> int:
    return int(min(GAP_BUCKETS, key=lambda b: abs(b - gap)))


def _motion(f: FrameFacts) -> str:
    if f.binding == "light":
        if f.light is None:
            return "stop at the stop line."
        return "stop, the light is red." if f.light == 2 else "stop, the light is yellow."
    if f.binding == "pedestrian":
        return "yield to the pedestrian." if f.ped_side else "slow down."
    if f.binding == "box":
        return "yield to cross traffic."
    if f.binding == "closure":
        return "stop, the lane is closed."
    if f.binding == "vehicle" and (f.stopped or (f.lead_gap is not None and f.lead_gap <= 10.0)):
        return "stop behind the vehicle."
    return "proceed."


def _action(f: FrameFacts) -> str:
    turn = {1: "straight", 2: "left", 3: "right"}
    if f.binding == "light":
        if f.light is None:
            return "stop at the stop line."
        return "stop for the red light." if f.light == 2 else "stop for the yellow light."
    if f.binding == "pedestrian":
        return "yield to the pedestrian." if f.ped_side else "slow down."
    if f.binding == "box":
        return "wait for cross traffic."
    if f.binding == "closure":
        return "wait to merge left."
    if f.binding == "vehicle":
        return "slow down behind the vehicle." if f.lead_braking or f.stopped else "follow the vehicle ahead."
    if f.lane_change:
        return f"change to the {'left' if f.lane_change < 0 else 'right'} lane."
    if f.turning:
        return "go straight across." if f.turning == 1 else f"turn {turn[f.turning]} now."
    if f.approaching:
        return "go straight at the intersection." if f.intent == 1 else \
            f"turn {turn[f.intent]} at the intersection."
    if f.binding == "curve":
        return "slow down for the curve."
    if f.binding == "limit":
        return "slow down for the limit."
    return "keep the lane."


def qa_pairs(f: FrameFacts) -> list[dict]:
    """The frame's QA, DRIVING first; every answer starts with the frame's intent token."""
    token = INTENT_TOKENS[max(wod_intent_to_class(f.intent), 0)]
    if f.lead_gap is None:
        lead = "no."
    else:
        lead = f"yes, braking, about {_bucket(f.lead_gap)} m ahead." if f.lead_braking else \
            f"yes, about {_bucket(f.lead_gap)} m ahead."
    answers = {
        "driving": _action(f),
        "motion": _motion(f),
        "light": "no traffic light." if f.light is None else f"{LIGHT_WORDS[f.light]}.",
        "lead": lead,
        "road": ROAD_ANSWERS[f.road],
        "limit": f"{f.limit_kmh} km/h.",
        "sign": "no speed sign." if f.sign_kmh is None else f"{f.sign_kmh} km/h.",
        "pedestrian": "no." if f.ped_side is None else f"yes, from the {f.ped_side}.",
    }
    return [{"q": QUESTIONS[k], "a": f"{token} {answers[k]}"} for k in QUESTIONS]


def language_corpus() -> list[str]:
    """Every question and every answer the templates can produce (the tokenizer's training text)."""
    out = list(QUESTIONS.values())
    bindings = ("free", "curve", "limit", "vehicle", "light", "pedestrian", "box", "closure")
    for intent, binding, light, lane_change, turning, approaching, stopped, braking, ped in itertools.product(
            (1, 2, 3), bindings, (None, 0, 1, 2), (-1, 0, 1), (0, 1, 2, 3), (False, True), (False, True),
            (False, True), (None, "left")):
        f = FrameFacts(intent, binding, light, 5.0, braking, "straight", 30, None, ped, lane_change, turning,
                       approaching, stopped)
        out += [qa["a"].split(" ", 1)[1] for qa in qa_pairs(f)[:2]]
    for light in (None, 0, 1, 2):
        out.append("no traffic light." if light is None else f"{LIGHT_WORDS[light]}.")
    for g in GAP_BUCKETS:
        out += [f"yes, about {g} m ahead.", f"yes, braking, about {g} m ahead."]
    out += ["no.", "no speed sign."] + list(ROAD_ANSWERS.values())
    out += [f"{v} km/h." for v in LIMITS] + ["yes, from the left.", "yes, from the right."]
    return sorted(set(out))
