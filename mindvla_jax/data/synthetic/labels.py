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

The 20-class intent (the paper's MindLabel extended vocabulary, :data:`INTENT20`) is derived from the future
trajectory's geometry alone by :func:`intent20` (first matching rule wins):

1. ``stationary``: the vehicle moves < 1.5 m in 5 s.
2. ``emergency_brake``: the speed profile (4 Hz step lengths) decelerates at >= 4 m/s^2 somewhere.
3. ``u_turn_left/right``: the final heading differs from the initial one by >= 150 deg.
4. ``turn_left/right_from_stop``: >= 45 deg with an initial speed < 1 m/s; 5. ``turn_left/right``: >= 45 deg.
6. ``curve_left/right``: 12-45 deg.
7. ``lane_change_left/right``: the end heading is within 5 deg of the start, the heading (detrended by the
   line from the initial to the final heading along the path) swerves >= 2 deg towards one side and comes
   back, and the lateral offset not explained by a circular arc through the end pose,
   ``y_end - x_end tan(dpsi / 2)``, is >= 2 m to that side; 8. ``nudge_left/right``: the same with 1-2 m.
   Geometry alone cannot tell a lane change from a change of curvature (a curve running into a straight), so
   on curved roads these two classes are approximate; rules 3-6 come first, so a lane change that ends in a
   turn is labelled by the turn.
9. ``starting`` (initial speed < 1 m/s), ``stopping`` (final < 0.5 m/s), ``accelerating`` / ``decelerating``
   (final minus initial speed >= +2 / <= -2 m/s), ``creeping`` (never above 3 m/s), otherwise ``cruising``.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np

from mindvla_jax.data.prompt import DRIVING_QUESTION, INTENT_TOKENS, wod_intent_to_class

INTENT20 = ("stationary", "emergency_brake", "u_turn_left", "u_turn_right", "turn_left_from_stop",
            "turn_right_from_stop", "turn_left", "turn_right", "curve_left", "curve_right", "lane_change_left",
            "lane_change_right", "nudge_left", "nudge_right", "starting", "stopping", "accelerating",
            "decelerating", "creeping", "cruising")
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


def intent20(future_xy: np.ndarray, v0: float, dt: float = 0.25) -> int:
    """The 20-class intent of a future ``[20, 2]`` (ego frame) with initial speed ``v0``; rules in the module doc."""
    pts = np.concatenate([np.zeros((1, 2)), np.asarray(future_xy, np.float64)])
    step = np.diff(pts, axis=0)
    dist = np.linalg.norm(step, axis=1)
    if dist.sum() < 1.5:
        return INTENT20.index("stationary")
    speed = dist / dt
    acc = np.diff(np.concatenate([[v0], speed])) / dt
    if -acc.min() >= 4.0:
        return INTENT20.index("emergency_brake")
    moving = np.nonzero(dist > 0.05)[0]
    heads = np.unwrap(np.concatenate([[0.0], np.arctan2(step[moving, 1], step[moving, 0])]))
    dpsi = float(heads[-1])
    side = "left" if dpsi > 0 else "right"
    a = abs(math.degrees(dpsi))
    if a >= 150.0:
        return INTENT20.index(f"u_turn_{side}")
    if a >= 45.0:
        return INTENT20.index(f"turn_{side}_from_stop" if v0 < 1.0 else f"turn_{side}")
    if a >= 12.0:
        return INTENT20.index(f"curve_{side}")
    x_end, y_end = pts[-1]
    shift = y_end - x_end * math.tan(dpsi / 2)
    lside = "left" if shift > 0 else "right"
    # a lane change is a heading excursion towards the side of the shift that comes back (detrended by the
    # straight line from the initial to the final heading along the path)
    s_cum = np.concatenate([[0.0], np.cumsum(dist[moving])])
    excursion = (heads - dpsi * s_cum / max(s_cum[-1], 1e-6)) * (1.0 if shift > 0 else -1.0)
    swerve = a < 5.0 and math.degrees(float(excursion.max())) >= 2.0
    if swerve and abs(shift) >= 2.0:
        return INTENT20.index(f"lane_change_{lside}")
    if swerve and abs(shift) >= 1.0:
        return INTENT20.index(f"nudge_{lside}")
    if v0 < 1.0:
        return INTENT20.index("starting")
    if speed[-1] < 0.5:
        return INTENT20.index("stopping")
    if speed[-1] - v0 >= 2.0:
        return INTENT20.index("accelerating")
    if v0 - speed[-1] >= 2.0:
        return INTENT20.index("decelerating")
    if speed.max() < 3.0:
        return INTENT20.index("creeping")
    return INTENT20.index("cruising")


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
