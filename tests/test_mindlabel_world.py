"""MindLabel intents from the synthetic world's own state, their coverage, and the alternative futures."""

from __future__ import annotations

import collections
import json
import math
from dataclasses import replace

import numpy as np
import pytest

from mindvla_jax.intents import MINDLABEL_INTENTS, mindlabel_from_trajectory
from mindvla_jax.data.labels import FrameLabels, LabelError, read_labels, write_labels
from mindvla_jax.data.synthetic import labels as L
from mindvla_jax.data.synthetic.frames import SPLITS, cluster_of, generate_sequence
from mindvla_jax.data.synthetic.alternatives import state_class
from mindvla_jax.data.synthetic.planner import EGO_FRONT, OBSTACLES, LaneShift, replay_seen, rollout
from mindvla_jax.data.synthetic.rating import HORIZON_STEPS
from mindvla_jax.data.synthetic.render import CameraRig
from mindvla_jax.data.synthetic.road import LANE_WIDTH, Closure, World, path_from_points
from mindvla_jax.data.synthetic.scenario import build_scenario
from mindvla_jax.data.synthetic.simulate import DT, frame_step, sequence_duration, simulate

W = L.WINDOW_STEPS + 1
# classes the logged ego can produce (labels module docstring): all but u_turn, pulling_over, reversing
PRODUCIBLE = tuple(c for c in MINDLABEL_INTENTS if c not in ("u_turn", "pulling_over", "reversing"))


def _world(closures=()):
    """A straight two-lane road 400 m long, no junctions."""
    route = path_from_points(np.stack([np.linspace(0.0, 400.0, 1601), np.zeros(1601)], -1))
    return World(lanes=2, route=route, ops=[], intersections=[], stretches=[(0.0, 400.0)], zones=[],
                 closures=list(closures))


def _window(speeds, d=LANE_WIDTH):
    """An ego window [W, 7] along the straight road from speeds per 20 Hz step."""
    v = np.broadcast_to(np.asarray(speeds, np.float64), (W,)).copy()
    s = 50.0 + np.concatenate([[0.0], np.cumsum(0.5 * (v[1:] + v[:-1]) * DT)])
    ego = np.zeros((W, 7))
    ego[:, 0], ego[:, 1], ego[:, 3], ego[:, 5], ego[:, 6] = s, -d, v, s, d
    ego[1:, 4] = np.diff(v) / DT
    return ego


def _bind(name, steps=W):
    b = np.zeros(W, np.int64)
    b[:steps] = OBSTACLES.index(name)
    return b


KEEP = [LaneShift(0.0, LANE_WIDTH, LANE_WIDTH, 1.0)]


def test_state_rules_on_hand_built_scenes():
    world, cls = _world(), L.interaction_class
    still = _window(0.0)
    # a queue at a red light: standing, the light (or the stopped car ahead) binds -> waiting
    assert cls(still, _bind("light"), KEEP, world, DT) == "waiting"
    assert cls(still, _bind("vehicle"), KEEP, world, DT) == "waiting"
    # the same standstill for a pedestrian on the crosswalk is yielding, not waiting
    assert cls(still, _bind("pedestrian"), KEEP, world, DT) == "yielding"
    # a lead vehicle binds the ego at a steady 10 m/s -> following; the same motion with nothing ahead cruises
    assert cls(_window(10.0), _bind("vehicle"), KEEP, world, DT) == "following"
    assert cls(_window(10.0), _bind("free"), KEEP, world, DT) == "cruising"
    # ... and only within car-following range: a leader 45 m (4.5 s) ahead that still slows the IDM is cruising
    assert cls(_window(10.0), _bind("vehicle"), KEEP, world, DT, np.array([18.0, 20.0, np.nan])) == "following"
    assert cls(_window(10.0), _bind("vehicle"), KEEP, world, DT, np.array([45.0, 45.0, 45.0])) == "cruising"
    # slowing from 8 to 3 m/s: for a crossing pedestrian or an occupied box -> yielding, for nothing -> decelerating
    slow = _window(np.linspace(8.0, 3.0, W))
    assert cls(slow, _bind("pedestrian", 40), KEEP, world, DT) == "yielding"
    assert cls(slow, _bind("box", 40), KEEP, world, DT) == "yielding"
    assert cls(slow, _bind("free"), KEEP, world, DT) == "decelerating"
    # a closure binds (the ego stops before the blocked lane) -> avoiding_obstacle
    assert cls(slow, _bind("closure", 20), KEEP, world, DT) == "avoiding_obstacle"
    # a lane shift out of the closed right lane -> avoiding_obstacle; the same shift on an open road is a lane
    # change to the left (d grows to the right)
    shift = [LaneShift(60.0, LANE_WIDTH, 0.0, 25.0)]
    closed = _world([Closure(120.0, 160.0, 1)])
    assert cls(_window(10.0), _bind("free"), shift, closed, DT) == "avoiding_obstacle"
    assert cls(_window(10.0), _bind("free"), shift, world, DT) == "lane_change_left"
    assert cls(_window(10.0, d=0.0), _bind("free"), [LaneShift(60.0, 0.0, LANE_WIDTH, 25.0)], world,
               DT) == "lane_change_right"
    # hard braking: 2.5 m/s lost in 0.5 s, whatever binds; a single-step IDM spike is not one
    brake = np.full(W, 12.0)
    brake[30:40] = np.linspace(12.0, 9.5, 10)
    brake[40:] = 9.5
    assert cls(_window(brake), _bind("vehicle"), KEEP, world, DT) == "braking"
    spike = np.full(W, 12.0)
    spike[30:] = 11.8
    assert cls(_window(spike), _bind("free"), KEEP, world, DT) == "cruising"
    # stopping, starting, accelerating, creeping
    assert cls(_window(np.linspace(8.0, 0.0, W)), _bind("light"), KEEP, world, DT) == "stopping"
    assert cls(_window(np.linspace(0.0, 6.0, W)), _bind("free"), KEEP, world, DT) == "starting"
    assert cls(_window(np.linspace(8.0, 12.0, W)), _bind("free"), KEEP, world, DT) == "accelerating"
    assert cls(_window(2.0), _bind("free"), KEEP, world, DT) == "creeping"
    with pytest.raises(ValueError, match="ego must be"):
        cls(np.zeros((W, 6)), _bind("free"), KEEP, world, DT)


def test_logged_states_label_a_generated_sequence():
    """On a simulated construction sequence the merge before the closure is labelled avoiding_obstacle and
    every frame gets a class of the vocabulary (the labeller runs on the log, not on the geometry)."""
    for i in range(12):
        if cluster_of(0, "val", i) == "construction":
            break
    sc = build_scenario(np.random.default_rng([0, SPLITS["val"], i, 0]), "construction", sequence_duration(100))
    log = simulate(sc)
    names = [MINDLABEL_INTENTS[L.interaction_intent(log, frame_step(f), sc.world)] for f in range(100)]
    assert "avoiding_obstacle" in names
    # the frames labelled avoiding_obstacle are the ones where a closure binds or the merge away from it runs
    for f, n in enumerate(names):
        if n == "avoiding_obstacle":
            k = frame_step(f)
            j = slice(k, k + W)
            closure = (log.ego_binding[j] == OBSTACLES.index("closure")).any()
            merging = np.ptp(log.ego[j, 6]) >= L.SHIFT_M
            assert closure or merging, f


@pytest.mark.slow
def test_histogram_covers_the_producible_classes():
    """12 train sequences (simulation only, ~19 s on the loaded shared machine): at least 16 of the 17
    producible classes occur, none takes more than a quarter of the frames, and the unproducible ones never
    do (docs/synthetic.md, "Balance")."""
    counts = collections.Counter()
    for i in range(12):
        sc = build_scenario(np.random.default_rng([0, SPLITS["train"], i, 0]), cluster_of(0, "train", i),
                            sequence_duration(200))
        log = simulate(sc)
        counts.update(MINDLABEL_INTENTS[L.interaction_intent(log, frame_step(f), sc.world)] for f in range(200))
    total = sum(counts.values())
    assert sum(counts[c] > 0 for c in PRODUCIBLE) >= 16, counts
    assert max(counts.values()) <= 0.25 * total, counts
    assert not counts["pulling_over"] and not counts["reversing"] and not counts["u_turn"]


@pytest.fixture(scope="module")
def multi_lane_seq():
    """Val sequence 1 (seed 0, generator 4; was 7 before): two lanes, a box reached within its 10 s --
    lane-change, turn and u-turn alternatives (~6 s to generate with one 16x16 camera)."""
    assert cluster_of(0, "val", 1) == "multi_lane_maneuver"
    return generate_sequence(0, "val", 1, CameraRig(["FRONT"], (16, 16), 1), 100, keep_world=True)


def _lane_change_state_class(res, f: int) -> str:
    """Roll the logged driver out again into the adjacent lane from frame ``f`` and label it by its states."""
    log, sc = res.log, res.scenario
    k = res.steps[f]
    st0 = log.ego_states[k]
    other = 1 - st0.target_lane
    route = replace(sc.route, lane_plan=lambda s: other)
    states = [st0]
    rollout(st0, route, k * log.dt, HORIZON_STEPS, lambda j: log.snapshot(k + j), sc.ego_params, log.dt,
            seen=replay_seen(route.path, log, k, HORIZON_STEPS, log.ego[k, 5]), states=states)
    return state_class(states, sc.world, log.dt)


def _turned_in_box(res, f: int, wp: np.ndarray) -> float:
    """The final heading (deg, left > 0) of a future against the route's heading entering the box ahead, or
    -inf where the future does not reach into that box (the state rule of a rolled-out turn)."""
    log, world = res.log, res.scenario.world
    k = res.steps[f]
    s_front = log.ego[k, 5] + EGO_FRONT
    it = world.next_intersection(s_front)
    pts = np.concatenate([np.zeros((1, 2)), wp])
    step = np.diff(pts, axis=0)
    if it is None or np.linalg.norm(step, axis=1).sum() < it.s_entry - s_front + EGO_FRONT:
        return -np.inf
    last = step[np.linalg.norm(step, axis=1) > 0.05][-1]
    return math.degrees(math.remainder(log.ego[k, 2] + math.atan2(last[1], last[0]) - it.heading_in, 2 * math.pi))


def test_alternatives_adhere_to_their_intent(multi_lane_seq):
    """Every stored alternative is the intent it was rolled out under -- by the fan-out's geometry judge, or
    for a lane change by the state rules of its own rollout -- differs from the frame's own class, and is a
    real different future (not the logged one)."""
    res = multi_lane_seq
    assert res.intent_futures, "no frame carries an alternative"
    labels = {lab["frame"]: lab for lab in res.labels}
    judged = collections.Counter()
    for f, futures in res.intent_futures.items():
        lab = labels[res.frames[f].name]
        assert lab["alternatives"] is futures
        v0 = float(np.hypot(*res.frames[f].past_states[-1, 2:4]))
        for name, wp in futures.items():
            assert wp.shape == (20, 2) and np.all(np.isfinite(wp))
            geometry = MINDLABEL_INTENTS[int(mindlabel_from_trajectory(wp[None], [v0])[0])]
            if geometry != name and name.startswith("lane_change"):
                assert _lane_change_state_class(res, f) == name, (f, name)
            elif geometry != name:
                turned = _turned_in_box(res, f, wp)
                if name == "u_turn":          # past 180 deg the heading wraps
                    assert (turned + 360.0 if turned < -90.0 else turned) >= 100.0, f
                else:
                    assert turned * (-1.0 if name == "turning_right" else 1.0) >= L.TURN_DEG, (f, name)
            judged["geometry" if geometry == name else "state"] += 1
            assert MINDLABEL_INTENTS.index(name) != lab["intent20"]
            assert np.abs(wp - res.frames[f].future_states).max() > 0.5
    assert judged["geometry"] > 0, judged
    kinds = {name for futures in res.intent_futures.values() for name in futures}
    assert {"u_turn", "turning_right", "lane_change_right"} <= kinds, kinds
    assert res.stats["alternatives"] and sum(res.stats["alternatives"]) == sum(map(len, res.intent_futures.values()))


def test_alternatives_round_trip_and_validate(tmp_path):
    wp = np.cumsum(np.full((20, 2), 0.5), 0)
    path = tmp_path / "labels.jsonl"
    write_labels(path, {"s-1": FrameLabels(intent20=3, alternatives={"turning_left": wp, "stopping": wp * 0.5})})
    back = read_labels(path)["s-1"]
    assert back.intent20 == 3 and set(back.alternatives) == {"turning_left", "stopping"}
    np.testing.assert_allclose(back.alternatives["turning_left"], wp, atol=1e-3)
    good = json.loads(path.read_text())
    # each error names the file, the line (2: after a blank line) and the field
    bad_cases = [({"turn_left": good["alternatives"]["stopping"]}, "`alternatives` has unknown intent 'turn_left'"),
                 ({"stopping": good["alternatives"]["stopping"][:19]}, r"`alternatives.stopping` must have shape"),
                 ({"stopping": [[1.0, "x"]] * 20}, r"`alternatives.stopping` must be a list of \[x, y\] number"),
                 ({"stopping": [[1.0, 2.0, 3.0]] * 20}, r"`alternatives.stopping` must have shape"),
                 ([1, 2], "`alternatives` must map MindLabel class names")]
    for alt, msg in bad_cases:
        path.write_text("\n" + json.dumps({"frame": "s-1", "alternatives": alt}) + "\n")
        with pytest.raises(LabelError, match=f"labels.jsonl:2: field {msg}"):
            read_labels(path)
    path.write_text(json.dumps({"frame": "s-1", "alternatives": {"stopping": [[1e400, 0.0]] * 20}}) + "\n")
    with pytest.raises(LabelError, match="labels.jsonl:1: .*non-finite"):
        read_labels(path)
    path.write_text(json.dumps({"frame": "s-1", "intent20": 20}) + "\n")
    with pytest.raises(LabelError, match="index into MINDLABEL_INTENTS"):
        read_labels(path)
