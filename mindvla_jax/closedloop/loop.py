"""One closed-loop rollout: the world simulated at 20 Hz, the ego driven by a policy's plans.

Timeline of a scenario of ``frames`` frames (the world of the held-out sequence it is, built exactly as
``mindvla data synth`` builds that sequence, :func:`make_scenario`):

1. warm-up: the first ``simulate.WARMUP`` s are driven by the world's own driver, as when the data is
   generated, so frame 0 has the logged 4 s of past and starts from the sequence's own start state;
2. from frame 0 on, every ``replan``-th frame (10 Hz frames) the policy is asked for a plan from what that
   frame shows (:class:`Observation`: the rendered cameras where the policy reads images, the 16 past states,
   the navigation intent and cue, the pose and time in the first frame's ego frame); the
   :class:`~mindvla_jax.closedloop.control.Tracker` follows it on the world's vehicle model until the next one;
3. every other road user reacts to where the ego really is, with the world's own driver model, because the
   simulation is the generator's own :class:`~mindvla_jax.data.synthetic.simulate.Simulation`.

The expert (:class:`ExpertPolicy`) is the world's driver itself, stepped at 20 Hz with no plan and no
controller: its closed-loop rollout *is* the logged sequence (``tests/test_drive.py`` checks this to the
bit), the ceiling every other policy is measured against.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mindvla_jax.closedloop.control import Tracker
from mindvla_jax.data.schema import DrivingFrame
from mindvla_jax.data.synthetic.frames import (BASE_TIME_US, SPLITS, cluster_of, command, jpeg, observed_past,
                                               pose_matrix, scenario_of, sequence_id)
from mindvla_jax.data.synthetic.objects import Furniture, frame_boxes
from mindvla_jax.data.synthetic.planner import EGO_FRONT
from mindvla_jax.data.synthetic.render import CameraRig
from mindvla_jax.data.synthetic.scenario import Scenario
from mindvla_jax.data.synthetic.simulate import DT, FRAME_STEPS, SimLog, Simulation, frame_step, sequence_duration
from mindvla_jax.data.synthetic.texture import GroundTexture
from mindvla_jax.geometry import relative_transform
from mindvla_jax.metrics.baselines import constant_velocity

# Held-out scenarios start at this sequence index of the val split, so the clusters are dealt exactly as val's
# are (frames.cluster_of), and just past the benchmark's default 480 val sequences, so no open-loop score is
# computed on a closed-loop world. (It was 288, the old val size, until generator 4: every world changed then
# and the study's closed-loop table has to be redone anyway.)
FIRST_HELD_OUT = 480


@dataclass(frozen=True)
class ScenarioSpec:
    """Which world: sequence ``index`` of ``split`` for world seed ``seed``, driven for ``frames`` frames."""

    seed: int
    index: int
    frames: int = 100
    split: str = "val"

    @property
    def name(self) -> str:
        return sequence_id(self.seed, self.split, self.index)

    @property
    def cluster(self) -> str:
        return cluster_of(self.seed, self.split, self.index)


def held_out_scenarios(n: int, seed: int = 0, frames: int = 100, first: int = FIRST_HELD_OUT) -> list[ScenarioSpec]:
    """``n`` held-out val-cluster scenarios (module constant :data:`FIRST_HELD_OUT`)."""
    if n < 1:
        raise ValueError(f"closed loop: --scenarios must be >= 1, got {n}")
    if frames < 2:
        raise ValueError(f"closed loop: --frames must be >= 2, got {frames}")
    return [ScenarioSpec(int(seed), first + i, int(frames)) for i in range(n)]


def make_scenario(spec: ScenarioSpec) -> Scenario:
    """The scenario of ``spec``: the same world, road users and start state as the generated sequence
    (``generate_sequence`` draws it from the same seeded generator and duration)."""
    if spec.split not in SPLITS:
        raise ValueError(f"closed loop: split must be one of {list(SPLITS)}, got {spec.split!r}")
    return scenario_of(spec.seed, spec.split, spec.index, spec.frames)


@dataclass
class Observation:
    """What the ego knows at a planning frame (the inputs a WOD-E2E frame carries)."""

    frame_index: int
    past_states: np.ndarray         # [16, 6] ego frame
    intent: int                     # WOD navigation intent (1..3)
    pose: np.ndarray                # [3] x, y, yaw in the first frame's ego frame
    time: float                     # s since the first frame
    frame: DrivingFrame | None      # the rendered frame (JPEG cameras, calibrations), where the policy reads images
    scenario: ScenarioSpec
    world_pose: np.ndarray          # [3] the rear axle in the world frame: for oracles and tests, never a model input


class Policy:
    """A planner the closed loop drives with: ``plan(obs) -> [20, 2]`` ego-frame waypoints (0.25 .. 5 s).

    ``images``: whether it reads the cameras (the loop renders only then). :meth:`start` is called before
    each scenario (a streaming model resets its memory there)."""

    name = "policy"
    images = False

    def start(self, spec: ScenarioSpec) -> None:
        pass

    def plan(self, obs: Observation) -> np.ndarray:
        raise NotImplementedError


class ExpertPolicy(Policy):
    """The world's own driver (IDM + pure pursuit, obeying everything), at 20 Hz with no controller: the
    ceiling. The loop recognises it and steps the driver directly (:meth:`Simulation.expert`)."""

    name = "expert"


class ConstantVelocityPolicy(Policy):
    """Keeps the last measured velocity (:func:`mindvla_jax.metrics.baselines.constant_velocity`): replanned
    every few frames it drives straight on at its speed, through curves, lights and traffic."""

    name = "constant velocity"

    def plan(self, obs: Observation) -> np.ndarray:
        return constant_velocity(obs.past_states[None])[0]


class FixedPlanPolicy(Policy):
    """Always the same ego-frame plan (hand-built test planners: all zeros stands still)."""

    def __init__(self, plan_xy, name: str = "fixed plan"):
        self.plan_xy = np.asarray(plan_xy, np.float64)
        self.name = name

    def plan(self, obs: Observation) -> np.ndarray:
        return self.plan_xy


@dataclass
class Rollout:
    """One scenario driven by one policy: the world, the full 20 Hz log, the plans, the timing."""

    spec: ScenarioSpec
    policy: str
    scenario: Scenario
    log: SimLog
    k0: int                                  # log step of frame 0
    k_end: int                               # log step of the last frame
    replan: int
    plans: dict = field(default_factory=dict)          # log step -> world-frame plan [21, 2]
    seconds: dict = field(default_factory=dict)        # simulation, rendering, policy, control, total

    @property
    def steps(self) -> np.ndarray:
        return np.arange(self.k0, self.k_end + 1)


class _Renderer:
    """The world's cameras and ground raster for one scenario (built once per scenario, as generation does)."""

    def __init__(self, spec: ScenarioSpec, sc: Scenario, rig: CameraRig):
        key = [spec.seed, SPLITS[spec.split], spec.index]
        self.rig, self.sc = rig, sc
        self.texture = GroundTexture(sc.world, np.random.default_rng(key + [1]))
        self.furniture = Furniture(sc.world)
        self.calib = rig.calibrations()

    def frame(self, log: SimLog, k: int, f: int, name: str, past, intent: int, cue: bool) -> DrivingFrame:
        pose = tuple(float(v) for v in log.ego[k, :3])
        boxes = frame_boxes(self.furniture, log, k, pose[:2])
        images, _ = self.rig.render(self.texture, boxes, pose, nav=intent if cue else 0)
        return DrivingFrame(name=f"{name}-{f}", timestamp_micros=BASE_TIME_US + int(round(f * FRAME_STEPS * DT * 1e6)),
                            images={c.name: jpeg(images[i]) for i, c in enumerate(self.calib)},
                            calibrations=self.calib, past_states=past, future_states=None, intent=int(intent),
                            preference_trajectories=[], pose=pose_matrix(*pose))


def run_scenario(spec: ScenarioSpec, policy: Policy, *, replan: int = 10, rig: CameraRig | None = None,
                 scenario: Scenario | None = None) -> Rollout:
    """Drive scenario ``spec`` with ``policy`` (module docstring). ``rig``: the cameras, needed when the
    policy reads images. ``scenario``: a hand-built world to drive instead of ``spec``'s (it is advanced in
    place, so pass a fresh one per run). Deterministic: the world is a function of ``spec``, the policy's own
    randomness is its business (the model policy seeds it per scenario)."""
    if replan < 1:
        raise ValueError(f"closed loop: --replan must be >= 1 frame, got {replan}")
    if policy.images and rig is None:
        raise ValueError(f"closed loop: policy {policy.name!r} reads camera images; pass a CameraRig")
    t_start = time.perf_counter()
    secs = {"simulation": 0.0, "rendering": 0.0, "policy": 0.0, "control": 0.0}
    sc = make_scenario(spec) if scenario is None else scenario
    k0, k_end = frame_step(0), frame_step(spec.frames - 1)
    sim = Simulation(sc, steps=k_end + 1)
    log = sim.log()
    renderer = _Renderer(spec, sc, rig) if policy.images else None
    policy.start(spec)
    expert = isinstance(policy, ExpertPolicy)
    tracker: Tracker | None = None
    plans = {}
    first_pose = None
    for k in range(k_end + 1):
        t0 = time.perf_counter()
        snap = sim.record()
        secs["simulation"] += time.perf_counter() - t0
        if k == k0:
            first_pose = np.asarray(log.ego[k0, :3], np.float64)
        if k == k_end:
            break
        if k < k0 or expert:
            t0 = time.perf_counter()
            new = sim.expert(snap)
            secs["simulation" if k < k0 else "policy"] += time.perf_counter() - t0
        else:
            f, on_frame = divmod(k - k0, FRAME_STEPS)
            if on_frame == 0 and f % replan == 0:
                obs, dt_render = _observe(spec, sc, log, k, f, renderer, first_pose)
                secs["rendering"] += dt_render
                t0 = time.perf_counter()
                plan = np.asarray(policy.plan(obs), np.float64)
                secs["policy"] += time.perf_counter() - t0
                if plan.shape != (20, 2):
                    raise ValueError(f"closed loop: policy {policy.name!r} returned a plan of shape {plan.shape}, "
                                     "expected [20, 2] ego-frame waypoints")
                tracker = Tracker(plan, sim.ego, k * DT)
                plans[k] = tracker.world
            t0 = time.perf_counter()
            new = tracker.step(sim.ego, sc.route, k * DT, DT)
            secs["control"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        sim.advance(snap, new)
        secs["simulation"] += time.perf_counter() - t0
    secs["total"] = time.perf_counter() - t_start
    return Rollout(spec, policy.name, sc, log, k0, k_end, replan, plans, {k: round(v, 4) for k, v in secs.items()})


def _observe(spec: ScenarioSpec, sc: Scenario, log: SimLog, k: int, f: int, renderer: _Renderer | None,
             first_pose) -> tuple[Observation, float]:
    past = observed_past(log.ego, k, log.dt)
    intent, _, cue = command(sc.world, log.ego[k, 5] + EGO_FRONT)
    pose = np.asarray(relative_transform(first_pose, np.asarray(log.ego[k, :3], np.float64)), np.float64)
    t0 = time.perf_counter()
    frame = renderer.frame(log, k, f, spec.name, past, intent, cue) if renderer is not None else None
    dt = time.perf_counter() - t0
    return Observation(f, past, int(intent), pose.astype(np.float32), f * FRAME_STEPS * DT, frame, spec,
                       np.array(log.ego[k, :3], np.float64)), dt

