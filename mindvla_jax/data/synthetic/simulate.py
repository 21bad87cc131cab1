"""The joint simulation of one sequence at 20 Hz and its log (the world-state record every later stage reads).

20 Hz divides both the 10 Hz frame rate and the 4 Hz state rate of WOD-E2E. All movers read one snapshot of
the previous step (a simultaneous update), so the order of the agents does not matter. The log keeps, per
step, the ego's pose and planner state (so that a counterfactual rollout can restart from any frame), every
vehicle's box and every pedestrian's position: rendering, labels, rated trajectories and the tests' checks
(no collision, no red light run, no speeding) all work from it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mindvla_jax.data.synthetic.agents import KIND_CODES, agent_step, make_snapshot
from mindvla_jax.data.synthetic.planner import EGO_FRONT, EGO_LENGTH, EGO_WIDTH, OBSTACLES, MoverState, Snapshot, ego_step
from mindvla_jax.data.synthetic.scenario import WARMUP, Scenario  # noqa: F401 (WARMUP: re-exported)

DT = 0.05
FRAME_STEPS = 2           # 10 Hz frames
STATE_STEPS = 5           # 4 Hz states
HORIZON = 5.0             # s simulated after the last frame (its future)


@dataclass
class SimLog:
    dt: float
    ego: np.ndarray               # [T, 7] x, y, yaw, v, a, s, d_ref (rear axle, route arc length)
    ego_binding: np.ndarray       # [T] index into planner.OBSTACLES
    ego_states: list[MoverState]  # [T] full planner state (for rollouts)
    veh: np.ndarray               # [T, N, 6] x, y, yaw, v, a, alive (box centre)
    veh_braking: np.ndarray       # [T, N] brake lights on
    veh_id: np.ndarray            # [N]
    veh_kind: np.ndarray          # [N] agents.KIND_CODES
    veh_size: np.ndarray          # [N, 3] length, width, height
    veh_colour: np.ndarray        # [N, 3]
    veh_cross: np.ndarray         # [N] bool
    ped: np.ndarray               # [T, M, 4] x, y, vx, vy
    ped_size: np.ndarray          # [M, 3]
    ped_colour: np.ndarray        # [M, 3]
    # snapshots built so far: every rated frame's candidates and every counterfactual replay the same steps
    _snapshots: dict = field(default_factory=dict, repr=False, compare=False)
    # gap to the vehicle ahead per step, shared by the state labels of overlapping frame windows
    _lead_gaps: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def steps(self) -> int:
        return len(self.ego)

    def time(self, k: int) -> float:
        return k * self.dt

    def snapshot(self, k: int) -> Snapshot:
        """The other road users at step ``k`` as the ego's planner sees them (for replayed rollouts; built once
        per step and shared, so callers must not write into it)."""
        k = min(k, self.steps - 1)
        snap = self._snapshots.get(k)
        if snap is None:
            alive = self.veh[k, :, 5] > 0.5
            v = self.veh[k, alive]
            snap = Snapshot(k * self.dt, self.veh_id[alive], v[:, :2], v[:, 2], v[:, 3], self.veh_size[alive, 0],
                            self.veh_size[alive, 1], self.veh_cross[alive], self.ped[k, :, :2], self.ped[k, :, 2:])
            self._snapshots[k] = snap
        return snap


class Simulation:
    """The joint 20 Hz simulation, one step at a time: :func:`simulate` runs it with the world's own driver
    for the ego, and the closed loop (:mod:`mindvla_jax.closedloop`) runs the same steps with the ego moved
    by a tracking controller instead. One step is :meth:`record` (log step ``k``, return what the movers see)
    then :meth:`advance` (move everyone to ``k + 1``), so there is one simulation loop, not two.

    The log arrays are allocated for ``steps`` steps up front; rows after :attr:`k` are zero until reached, so
    :meth:`log` can be read (rendered, scored) while the simulation runs."""

    def __init__(self, sc: Scenario, steps: int | None = None):
        self.sc = sc
        self.steps = int(round(sc.duration / DT)) + 1 if steps is None else int(steps)
        n, m = len(sc.agents), len(sc.peds)
        self._ego_log = np.zeros((self.steps, 7))
        self._binding = np.zeros(self.steps, np.int8)
        self._states: list[MoverState] = []
        self._veh = np.zeros((self.steps, n, 6))
        self._braking = np.zeros((self.steps, n), bool)
        self._ped = np.zeros((self.steps, m, 4))
        self.ego = sc.ego
        self.k = 0
        self._log: SimLog | None = None

    def record(self) -> Snapshot:
        """Log step :attr:`k` (the ego, every alive vehicle, every pedestrian) and return the snapshot of all
        road users at that instant (the ego included, as id 0)."""
        k, t, ego, sc = self.k, self.k * DT, self.ego, self.sc
        if k >= self.steps:
            raise IndexError(f"Simulation: step {k} is past the {self.steps} steps allocated")
        snap = make_snapshot(t, ego, sc.agents, sc.peds)
        self._ego_log[k] = ego.x, ego.y, ego.yaw, ego.v, ego.a, ego.s, ego.d_ref()
        self._binding[k] = OBSTACLES.index(ego.binding)
        self._states.append(ego.copy())
        for j, ag in enumerate(sc.agents):
            if ag.alive:
                self._veh[k, j] = ag.st.x, ag.st.y, ag.st.yaw, ag.st.v, ag.st.a, 1.0
                self._braking[k, j] = ag.st.a < -1.0 or ag._braking or (ag.st.v < 0.1 and ag.kind != "parked")
        for j, p in enumerate(sc.peds):
            self._ped[k, j, :2], self._ped[k, j, 2:] = p.position(t), p.velocity(t)
        return snap

    def expert(self, snap: Snapshot) -> MoverState:
        """The ego's next state under the world's own driver (what the logged rollout does)."""
        return ego_step(self.ego, self.sc.route, self.k * DT, snap.without(0), self.sc.ego_params, DT)

    def advance(self, snap: Snapshot, new_ego: MoverState) -> None:
        """Move the other road users from :attr:`k` to ``k + 1`` (reacting to the ego as it was at ``k``, as
        every mover reads the same snapshot) and put the ego at ``new_ego``."""
        sc, ego, t = self.sc, self.ego, self.k * DT
        front = ego.s + EGO_FRONT
        groups = _frenet_groups(sc, ego)
        for ag in sc.agents:
            g = groups.get(id(ag.route.path))
            agent_step(ag, t, snap, g[g[:, 4] != ag.id] if g is not None else _EMPTY, ego, front, DT)
        for p in sc.peds:
            if p.t_start is None and front >= p.trigger_s:
                p.t_start = t
        self.ego = new_ego
        self.k += 1

    def log(self) -> SimLog:
        """The log (full-length arrays; rows up to :attr:`k` - 1 are filled). Built once and shared."""
        if self._log is None:
            sc = self.sc
            self._log = SimLog(
                dt=DT, ego=self._ego_log, ego_binding=self._binding, ego_states=self._states, veh=self._veh,
                veh_braking=self._braking, veh_id=np.array([a.id for a in sc.agents], np.int64),
                veh_kind=np.array([KIND_CODES[a.kind] for a in sc.agents], np.int64),
                veh_size=np.array([(a.length, a.width, a.height) for a in sc.agents], np.float64).reshape(-1, 3),
                veh_colour=np.array([a.colour for a in sc.agents], np.float32).reshape(-1, 3),
                veh_cross=np.array([a.is_cross for a in sc.agents], bool),
                ped=self._ped, ped_size=np.array([p.size for p in sc.peds], np.float64).reshape(-1, 3),
                ped_colour=np.array([p.colour for p in sc.peds], np.float32).reshape(-1, 3))
        return self._log


def simulate(sc: Scenario) -> SimLog:
    """Run the scenario for its duration with the world's own driver; the scenario's movers are advanced in
    place."""
    sim = Simulation(sc)
    for _ in range(sim.steps):
        snap = sim.record()
        sim.advance(snap, sim.expert(snap))
    return sim.log()


_EMPTY = np.zeros((0, 5))


def _frenet_groups(sc: Scenario, ego: MoverState) -> dict[int, np.ndarray]:
    """Per path: the alive movers on it as rows (s of the box centre, d, v, length, id); the ego is on the route."""
    rows: dict[int, list] = {id(sc.route.path): [(ego.s + EGO_FRONT - EGO_LENGTH / 2, ego.d_ref(), ego.v,
                                                  EGO_LENGTH, 0)]}
    for ag in sc.agents:
        if ag.alive:
            rows.setdefault(id(ag.route.path), []).append((ag.st.s, ag.st.d_ref(), ag.st.v, ag.length, ag.id))
    return {k: np.array(v, np.float64) for k, v in rows.items()}


def frame_step(frame_index: int) -> int:
    """Simulation step of frame ``frame_index``."""
    return int(round(WARMUP / DT)) + FRAME_STEPS * frame_index


def sequence_duration(frames: int) -> float:
    return WARMUP + (frames - 1) * FRAME_STEPS * DT + HORIZON + 0.5


# ------------------------------------------------------------------------------------------------ safety checks


def obb_overlap(c1, yaw1, half1, c2, yaw2, half2) -> bool:
    """Separating-axis test of two oriented rectangles (centre, heading, half extents)."""
    axes = [(math.cos(yaw1), math.sin(yaw1)), (-math.sin(yaw1), math.cos(yaw1)),
            (math.cos(yaw2), math.sin(yaw2)), (-math.sin(yaw2), math.cos(yaw2))]
    d = (c2[0] - c1[0], c2[1] - c1[1])
    for ax in axes:
        r1 = half1[0] * abs(ax[0] * math.cos(yaw1) + ax[1] * math.sin(yaw1)) + \
            half1[1] * abs(-ax[0] * math.sin(yaw1) + ax[1] * math.cos(yaw1))
        r2 = half2[0] * abs(ax[0] * math.cos(yaw2) + ax[1] * math.sin(yaw2)) + \
            half2[1] * abs(-ax[0] * math.sin(yaw2) + ax[1] * math.cos(yaw2))
        if abs(d[0] * ax[0] + d[1] * ax[1]) > r1 + r2:
            return False
    return True


def ego_box(x: float, y: float, yaw: float):
    """Ego footprint from its rear-axle pose: centre, yaw, half extents."""
    c = EGO_FRONT - EGO_LENGTH / 2
    return (x + c * math.cos(yaw), y + c * math.sin(yaw)), yaw, (EGO_LENGTH / 2, EGO_WIDTH / 2)


def collisions(poses: np.ndarray, steps: np.ndarray, log: SimLog) -> list[tuple[int, str, int]]:
    """(step, 'vehicle'|'pedestrian', id) for every step where the ego footprint at ``poses [K, 3]`` (rear axle
    x, y, yaw at log steps ``steps``) overlaps a vehicle box or a pedestrian."""
    hits = []
    for (x, y, yaw), k in zip(poses, steps):
        k = min(int(k), log.steps - 1)
        c, h, half = ego_box(x, y, yaw)
        for j in np.nonzero(log.veh[k, :, 5] > 0.5)[0]:
            v = log.veh[k, j]
            if math.hypot(v[0] - c[0], v[1] - c[1]) < 10.0 and obb_overlap(
                    c, h, half, v[:2], v[2], (log.veh_size[j, 0] / 2, log.veh_size[j, 1] / 2)):
                hits.append((int(k), "vehicle", int(log.veh_id[j])))
        for j in range(log.ped.shape[1]):
            p = log.ped[k, j]
            if math.hypot(p[0] - c[0], p[1] - c[1]) < 6.0 and obb_overlap(
                    c, h, half, p[:2], 0.0, (log.ped_size[j, 0] / 2, log.ped_size[j, 1] / 2)):
                hits.append((int(k), "pedestrian", j))
    return hits
