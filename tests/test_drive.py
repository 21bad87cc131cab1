"""Closed-loop driving (``mindvla drive``): the loop adds no error, the metrics catch what they name, and a
trained model drives end to end.

Tiny worlds: 2-4 s of driving, no cameras except in the model smoke test (two 32 x 32 views)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mindvla_jax.closedloop.loop import (FIRST_HELD_OUT, ConstantVelocityPolicy, ExpertPolicy, FixedPlanPolicy,
                                         Policy, ScenarioSpec, make_scenario, run_scenario)
from mindvla_jax.closedloop.metrics import scenario_metrics
from mindvla_jax.data.synthetic.frames import _to_frame, ego_states, observed_past
from mindvla_jax.data.synthetic.planner import DriverParams, LaneShift, MoverState, route_for
from mindvla_jax.data.synthetic.road import (CORNER, GO_STRAIGHT, LANE_WIDTH, Intersection, LightCycle, SpeedZone,
                                             World, _box_turn, _Turtle, kmh_to_ms, left_normal)
from mindvla_jax.data.synthetic.scenario import EGO_START_S, Scenario
from mindvla_jax.data.synthetic.simulate import STATE_STEPS, frame_step, sequence_duration, simulate


def test_the_expert_in_the_loop_reproduces_its_logged_rollout():
    """The expert driven through the closed loop (warm-up, frames, policy hook) is the generator's own
    simulation step for step: every mover's log is bit-identical, and frame 0's observed past is the data's
    past (bar the last acceleration, a backward difference before the step after it exists)."""
    spec = ScenarioSpec(seed=0, index=290, frames=20)
    r = run_scenario(spec, ExpertPolicy())
    ref = simulate(make_scenario(spec))
    n = r.k_end + 1
    for field in ("ego", "veh", "ped", "veh_braking"):
        assert np.array_equal(getattr(r.log, field)[:n], getattr(ref, field)[:n]), field
    past, want = observed_past(r.log.ego, r.k0, r.log.dt), ego_states(ref, r.k0)[0]
    np.testing.assert_array_equal(past[:-1], want[:-1])
    np.testing.assert_array_equal(past[-1, :4], want[-1, :4])
    m = scenario_metrics(r, scenario_metrics(r)["progress_m"])
    assert m["events"] == [] and m["route_completion"] == 1.0 and m["score"] > 0.95


def test_the_loop_renders_the_frame_the_data_set_holds():
    """Frame 0 of a scenario (the ego still on its logged state) as the loop renders it for a policy is the
    generated sequence's frame 0: the same JPEG bytes in every camera, intent, calibration, pose, past."""
    from mindvla_jax.data.synthetic.frames import generate_sequence
    from mindvla_jax.data.synthetic.render import CameraRig

    rig = CameraRig(["FRONT", "REAR"], (16, 24), 1)
    spec = ScenarioSpec(seed=0, index=291, frames=2)
    want = generate_sequence(spec.seed, spec.split, spec.index, rig, spec.frames).frames[0]
    seen = []

    class Recorder(FixedPlanPolicy):
        images = True

        def plan(self, obs):
            seen.append(obs)
            return super().plan(obs)

    run_scenario(spec, Recorder(np.zeros((20, 2))), rig=rig)
    got = seen[0].frame
    assert got.name == want.name and got.images == want.images and got.intent == want.intent
    assert [c.name for c in got.calibrations] == [c.name for c in want.calibrations]
    np.testing.assert_array_equal(got.pose, want.pose)
    np.testing.assert_array_equal(got.past_states[:-1], want.past_states[:-1])
    np.testing.assert_allclose(got.past_states[-1], want.past_states[-1], atol=0.1)   # the backward acceleration
    np.testing.assert_allclose(seen[0].pose, np.zeros(3), atol=1e-9)
    assert seen[0].time == 0.0


class _LoggedFuture(Policy):
    """An oracle: the logged future of the world's own driver, expressed in the ego's actual frame."""

    name = "logged future"

    def __init__(self, log):
        self.ref = log

    def plan(self, obs):
        k = frame_step(obs.frame_index)
        return _to_frame(self.ref.ego[k + STATE_STEPS * np.arange(1, 21), :2], tuple(obs.world_pose))


def test_tracking_the_logged_future_stays_on_the_logged_path():
    """The tracking controller on the world's vehicle model follows the expert's plans (replanned once a
    second, as the model is) to within 0.4 m of the logged path, 0.22 m on average, and 0.2 m/s of its speed."""
    # construction: a merge around the closure (3.4 m sideways in these 4 s). Generator 4's index 288 holds an
    # 8 m/s^2 stop-guard brake instead, which a plan replanned once a second follows 1 m/s late; the claim here
    # is tracking a manoeuvre, not an emergency stop
    spec = ScenarioSpec(seed=0, index=300, frames=40)
    ref = simulate(make_scenario(spec))
    r = run_scenario(spec, _LoggedFuture(ref), replan=10)
    sl = slice(r.k0, r.k_end + 1)
    err = np.linalg.norm(r.log.ego[sl, :2] - ref.ego[sl, :2], axis=1)
    assert err.max() < 0.4 and err.mean() < 0.22, (err.max(), err.mean())
    assert np.abs(r.log.ego[sl, 3] - ref.ego[sl, 3]).max() < 0.2
    assert len(r.plans) == 4                                 # frames 0, 10, 20, 30


def _signal_scenario(light_red: bool) -> Scenario:
    """A hand-built world: 150 m of straight single-lane road, a signalised crossing (red from t = 0 for a
    minute, or green for a minute), 200 m beyond; no other road users."""
    t = _Turtle()
    t.straight(150.0)
    half = LANE_WIDTH + CORNER
    centre = t.xy + half * np.array([1.0, 0.0]) + (LANE_WIDTH / 2) * left_normal(0.0)
    light = LightCycle(green=60.0, yellow=3.0, all_red=1.0, cross_green=5.0, offset=0.0)
    if light_red:
        light.offset = light.green + light.yellow          # red for the route from t = 0 for 65 s
    it = Intersection(index=0, kind="cross", choice=GO_STRAIGHT, centre=centre, heading_in=0.0, half_size=half,
                      s_entry=150.0, s_exit=0.0, light=light, op_index=len(t.ops))
    _box_turn(t, half, GO_STRAIGHT)
    it.s_exit = t.length
    t.straight(200.0)
    world = World(lanes=1, route=t.path(), ops=t.ops, intersections=[it],
                  stretches=[(0.0, 150.0), (it.s_exit, t.length)],
                  zones=[SpeedZone(0.0, kmh_to_ms(50), 50, None)])
    it.set_timing(world.limit_at(149.0))
    v0 = kmh_to_ms(50) * 0.95
    ego = MoverState(float(world.route.xy[0, 0]) + EGO_START_S, 0.0, 0.0, v0, 0.0, EGO_START_S,
                     LaneShift(0.0, 0.0, 0.0, 1.0))
    return Scenario("intersection", world, route_for(world), ego, DriverParams(speed_factor=0.95), [], [],
                    sequence_duration(60))


def _drive(policy, light_red: bool, frames: int = 60):
    spec = ScenarioSpec(seed=0, index=0, frames=frames)
    expert = run_scenario(spec, ExpertPolicy(), scenario=_signal_scenario(light_red))
    ref = scenario_metrics(expert)["progress_m"]
    r = run_scenario(spec, policy, replan=10, scenario=_signal_scenario(light_red))
    return scenario_metrics(r, ref), scenario_metrics(expert, ref)


def test_a_planner_that_stands_still_fails_route_completion_without_a_collision():
    m, expert = _drive(FixedPlanPolicy(np.zeros((20, 2)), "stand still"), light_red=False)
    assert expert["progress_m"] > 60.0 and expert["route_completed"] == 1.0
    # (it brakes from 13 m/s at the controller's full 8 m/s^2: ~11 m, then stays put)
    assert m["progress_m"] < 12.0 and m["route_completion"] < 0.2 and m["route_completed"] == 0.0
    assert m["collided"] == 0.0 and m["terms"]["nc"] == 1.0 and m["red_light_runs"] == 0
    assert m["score"] < expert["score"] - 0.3


def test_a_planner_that_drives_through_a_red_light_is_a_violation():
    """Constant velocity drives on through the stop line: a red-light run on red (score gate 0) and none
    when the same light is green; the expert stops for the red one."""
    m, expert = _drive(ConstantVelocityPolicy(), light_red=True)
    assert m["red_light_runs"] == 1 and m["terms"]["rl"] == 0.0 and m["score"] == 0.0
    assert [e["kind"] for e in m["events"]].count("red_light") == 1
    assert expert["red_light_runs"] == 0 and expert["progress_m"] < m["progress_m"]
    green, _ = _drive(ConstantVelocityPolicy(), light_red=False)
    assert green["red_light_runs"] == 0 and green["terms"]["rl"] == 1.0 and green["progress_m"] > 60.0


def test_the_score_and_table_aggregate_over_scenarios_with_paired_intervals():
    from mindvla_jax.closedloop import suite

    specs = [ScenarioSpec(0, FIRST_HELD_OUT + i, frames=20) for i in range(3)]
    _, metrics = suite.run_suite(specs, [ConstantVelocityPolicy()], replan=10)
    doc = suite.aggregate(metrics, replicates=200)
    cv, ex = doc["rows"]["constant velocity"], doc["rows"]["expert"]
    assert cv["scenarios"] == 3 and ex["score"]["value"] > cv["score"]["value"]
    scores = [m["score"] for m in metrics["constant velocity"]]
    assert math.isclose(cv["score"]["value"], float(np.mean(scores)))
    d = doc["differences"]["constant velocity"]["vs expert"]["score"]
    assert d["lo"] <= d["value"] <= d["hi"] and math.isclose(d["value"], cv["score"]["value"] - ex["score"]["value"])
    assert "constant velocity vs expert" in suite.format_table(doc)


@pytest.mark.slow
def test_a_trained_tiny_model_drives_end_to_end(tmp_path, capsys):
    """The `tiny` preset trained for its 6 steps (the session's shared run) drives one scenario through
    `mindvla drive`: cameras rendered, memory streamed, the table, JSON, strip and GIF written; a second run
    gives the same numbers (deterministic for a seed)."""
    from _train_helpers import straight_run
    from mindvla_jax.commands import drive as drive_cmd

    work, _, _ = straight_run()
    runs = []
    for i in range(2):
        out = tmp_path / f"drive{i}"
        args = ["--workdir", str(work), "--scenarios", "1", "--frames", "12", "--replan", "5", "--seed", "3",
                "--out", str(out), "--replicates", "50"] + (["--no-figures"] if i else [])
        assert drive_cmd.cli(args) == 0
        runs.append(json.loads((out / "drive.json").read_text()))
    printed = capsys.readouterr().out
    doc = runs[0]
    model = doc["drive"]["models"][0]
    assert model["ordering"] == "vqa_first" and doc["drive"]["replan_frames"] == 5
    assert set(doc["rows"]) == {"expert", "MindVLA-U1 (ours)", "constant velocity"} and "MindVLA-U1 (ours)" in printed
    ours = doc["per_scenario"]["MindVLA-U1 (ours)"][0]
    assert ours["seconds"]["rendering"] > 0.0 and ours["seconds"]["policy"] > 0.0
    assert np.isfinite(ours["score"]) and 0.0 <= ours["score"] <= 1.0
    figs = doc["drive"]["figures"]["MindVLA-U1 (ours)"]
    assert (tmp_path / "drive0" / figs["strip"].split("/")[-1]).is_file() and figs["gif"].endswith(".gif")
    strip = lambda d: [{k: v for k, v in m.items() if k != "seconds"} for m in d["per_scenario"]["MindVLA-U1 (ours)"]]
    assert strip(runs[0]) == strip(runs[1])


def test_drive_command_without_a_model_writes_the_table_json_and_figures(tmp_path, capsys):
    from mindvla_jax.commands import drive as drive_cmd

    out = tmp_path / "drive"
    assert drive_cmd.cli(["--scenarios", "2", "--frames", "12", "--out", str(out), "--replicates", "50"]) == 0
    doc = json.loads((out / "drive.json").read_text())
    assert list(doc["rows"]) == ["expert", "constant velocity"] and doc["drive"]["replan_frames"] == 10
    assert [m["scenario"] for m in doc["per_scenario"]["expert"]] == doc["drive"]["scenarios"]
    assert doc["bootstrap"]["num_scenarios"] == 2 and "score" in doc["differences"]["constant velocity"]["vs expert"]
    for name in ("expert", "constant velocity"):
        figs = doc["drive"]["figures"][name]
        assert (out / figs["strip"].split("/")[-1]).is_file() and (out / figs["gif"].split("/")[-1]).is_file()
    assert "constant velocity" in capsys.readouterr().out and (out / "table.txt").is_file()
    assert drive_cmd.cli(["--scenarios", "1", "--replan", "0", "--out", str(out)]) == 2
    assert "--replan must be >= 1" in capsys.readouterr().err
