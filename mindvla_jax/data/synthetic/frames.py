"""One sequence end to end: scenario -> simulation -> rendered, labelled ``DrivingFrame`` s and sidecar labels.

Per frame (10 Hz, after a 4 s warm-up that provides the first frame's past):

* states: 16 past (x, y, vx, vy, ax, ay) and 20 future (x, y) at 4 Hz in the frame's ego frame (x forward, y left,
  origin at the rear axle), velocities and accelerations are world vectors rotated into that frame;
* the WOD intent: the choice of the next junction from ``it.d_cue_start`` m before its box (when the cue
  appears) until leaving it, GO_STRAIGHT elsewhere; the navigation cue (FRONT view arrow) is shown from
  ``it.d_cue_start`` to ``it.d_cue_end`` m before the box, well before the driver acts on the choice (from
  ``it.d_lane`` / ``it.d_act``; all set from the approach's limit, :meth:`road.Intersection.set_timing`);
* three rated trajectories every ``rated_every`` frames (not on the test split, which also has no future);
* labels: QA (:mod:`.labels`), the 20-class MindLabel intent from the simulation's state
  (:func:`.labels.interaction_intent`), the alternative futures under other intents on rated and intent-probe
  frames (:mod:`.alternatives`), the cluster and the probes. Each probe names the one piece
  of information that decides the frame's future, where it is available and where it is checked not to be:

  - ``intent``: the choice at a crossing ahead. Available: the cue (now or earlier). Not available: the lane,
    the 16 past ego states, the road geometry -- every other option's planner, restarted before the cue
    against the logged road users, reproduces the logged motion up to this frame (:func:`undecided_until`);
    a crossing has all three options, so the junction's kind does not narrow them; no vehicle on the route
    near the box shows the way. And the futures under the three options do not all end within ``PROBE_SPLIT_M``
    of each other (:func:`_spread`), so the choice decides the future.
  - ``memory``: (a) the same conditions, with the cue absent now (visibility record) and last on screen at
    least ``MEMORY_GAP_S`` ago; or (b) the speed limit in force, whose plate was last readable (>=
    ``READABLE_PX``) at least ``MEMORY_GAP_S`` ago and has zero face pixels now, while all 16 past speeds are
    below the next lower limit (they do not tell the limit) and the future goes above it.
  - ``language``: an answer depends on something only the images show now and the ego's motion cannot have
    revealed yet: a signal head whose colour changed or that became readable within 2 s, a sign plate that
    became readable within 2 s, a pedestrian crossing or a vehicle ahead that appeared within 2 s.
  - ``occlusion``: a road user that matters (a vehicle ahead in the ego's lane, a walking pedestrian ahead in
    or reaching the ego's lane) was readable within ``OCCLUSION_RECENT_S`` and is hidden now: zero pixels in
    every camera, while the same box ray-cast alone covers >= ``READABLE_PX`` (:func:`_occluded`).
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass, field

import numpy as np
from PIL import Image

from mindvla_jax.intents import MINDLABEL_INTENTS
from mindvla_jax.data.roads import SequenceRoad
from mindvla_jax.data.schema import NUM_FUTURE, NUM_PAST, DrivingFrame
from mindvla_jax.data.synthetic import labels as L
from mindvla_jax.data.synthetic.alternatives import ALTERNATIVES, TURN_REACH_S, alternative_futures
from mindvla_jax.data.synthetic.objects import LIGHT_ID, PED_ID, SIGN_ID, Furniture, frame_boxes
from mindvla_jax.data.synthetic.planner import (CORRIDOR, EGO_FRONT, OBSTACLES, Route, ego_step, replay_seen, rollout,
                                               route_for)
from mindvla_jax.data.synthetic.rating import KINDS as RATED_KINDS
from mindvla_jax.data.synthetic.rating import (HORIZON_STEPS, RATED_EVERY, barrier_boxes, rated_alternatives,
                                               to_waypoints)
from mindvla_jax.data.synthetic.render import CameraRig
from mindvla_jax.data.synthetic.road import (GO_LEFT, GO_RIGHT, GO_STRAIGHT, LANE_WIDTH, Intersection, kmh_to_ms,
                                             road_lines)
from mindvla_jax.data.synthetic.scenario import CLUSTERS, Scenario, build_scenario
from mindvla_jax.data.synthetic.simulate import STATE_STEPS, SimLog, frame_step, sequence_duration, simulate
from mindvla_jax.data.synthetic.texture import GroundTexture

SPLITS = {"train": 0, "val": 1, "test": 2}
PROBE_SPLIT_M = 3.0
READABLE_PX = 3.0
VISIBLE_PX = 2.0
MEMORY_GAP_S = 3.0        # a memory probe's cue was last readable at least this long ago
OCCLUSION_RECENT_S = 3.0  # an occlusion probe's road user was readable at most this long ago
PAST_TOL_M = 0.25         # a counterfactual past "equals" the logged one: positions within this ...
PAST_TOL_V = 0.25         # ... and speeds within this (m/s) at every 20 Hz step
JPEG_QUALITY = 90
BASE_TIME_US = 1_700_000_000_000_000


def sequence_id(seed: int, split: str, index: int) -> str:
    return f"synth-{split}-s{seed}-{index:04d}"


def cluster_of(seed: int, split: str, index: int) -> str:
    """Clusters are dealt round-robin in a seeded order, so every cluster appears in small splits."""
    order = np.random.default_rng([seed, SPLITS[split], 99]).permutation(len(CLUSTERS))
    return CLUSTERS[int(order[index % len(CLUSTERS)])]


FIRST_CHOICES = (GO_STRAIGHT, GO_LEFT, GO_RIGHT)


@dataclass(frozen=True)
class SequencePlan:
    """What the sequence index deals (not drawn), so that small splits are balanced: the cluster, the option
    the route takes at the first box, and (``intersection`` cluster) whether the ego starts at a red light."""

    cluster: str
    first_choice: int
    red_start: bool


def sequence_plan(seed: int, split: str, index: int) -> SequencePlan:
    """The plan of sequence ``index = 6 j + p`` (the j-th of its cluster; p its place in the deal): option
    ``FIRST_CHOICES[(j + p) % 3]`` at the first box -- each cluster cycles through the three, and every six
    consecutive sequences hold two of each -- and in the ``intersection`` cluster every second one (odd j)
    starts at red, so j % 6 runs through all six (option, start) pairs. Why dealt: generator 3 drew the first
    option and a 24-sequence train split had no right turn at all (docs/synthetic.md, "Coverage")."""
    cluster = cluster_of(seed, split, index)
    j, p = divmod(index, len(CLUSTERS))
    return SequencePlan(cluster, FIRST_CHOICES[(j + p) % len(FIRST_CHOICES)],
                        cluster == "intersection" and j % 2 == 1)


def scenario_of(seed: int, split: str, index: int, frames: int) -> Scenario:
    """The scenario of sequence ``index`` of ``split``: one place for the generator, the road files and the
    closed loop, which must all see the same world (deterministic in (seed, split, index, frames))."""
    plan = sequence_plan(seed, split, index)
    rng = np.random.default_rng([seed, SPLITS[split], index, 0])
    return build_scenario(rng, plan.cluster, sequence_duration(frames), first_choice=plan.first_choice,
                          red_start=plan.red_start)


@dataclass
class SequenceResult:
    frames: list[DrivingFrame]
    labels: list[dict]
    metrics: dict                  # per-frame arrays for the report
    stats: dict
    # kept only with keep_world=True (tests and inspection)
    scenario: Scenario | None = None
    log: SimLog | None = None
    visibility: list[dict] = field(default_factory=list)
    steps: list[int] = field(default_factory=list)
    counterfactual: dict = field(default_factory=dict)    # frame -> {intent: waypoints [20, 2]}
    alternatives: dict = field(default_factory=dict)      # frame -> [Alternative]
    occluded: dict = field(default_factory=dict)          # frame -> object ids behind the occlusion probe
    # the painted road the sequence drove along, in its first ego frame (mindvla_jax.data.roads)
    road: SequenceRoad | None = None
    intent_futures: dict = field(default_factory=dict)    # frame -> {MindLabel class: waypoints [20, 2]}


def command(world, s_front: float) -> tuple[int, Intersection | None, bool]:
    """(WOD intent, the junction it refers to or None, whether the navigation cue is shown). The cue of a
    junction is shown only once the previous box is left (``next_intersection``), so a short approach shows
    it for less than planned. The intent names the choice from the moment the cue announces it."""
    it = world.next_intersection(s_front)
    if it is None or s_front < it.s_entry - it.d_cue_start:
        return GO_STRAIGHT, None, False
    return it.choice, it, s_front <= it.s_entry - it.d_cue_end


def _to_frame(xy: np.ndarray, pose) -> np.ndarray:
    x0, y0, yaw0 = pose
    c, s = math.cos(yaw0), math.sin(yaw0)
    d = xy - np.array([x0, y0])
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def _rotate_in(vec: np.ndarray, yaw0: float) -> np.ndarray:
    c, s = math.cos(yaw0), math.sin(yaw0)
    return np.stack([c * vec[..., 0] + s * vec[..., 1], -s * vec[..., 0] + c * vec[..., 1]], -1)


def ego_states(log: SimLog, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(past [16, 6], future [20, 2], future velocity [20, 2]) of the frame at log step ``k``, in its ego frame.
    The world knows the future velocities exactly, so the shards carry them (``future_states.vel_x/vel_y``) and
    the velocity targets need no finite differences."""
    pose = tuple(log.ego[k, :3])
    fut_k = k + STATE_STEPS * np.arange(1, NUM_FUTURE + 1)
    e = log.ego
    vel = np.stack([e[:, 3] * np.cos(e[:, 2]), e[:, 3] * np.sin(e[:, 2])], -1)
    past = _past(e, vel, np.gradient(vel, log.dt, axis=0), k)
    return past, _to_frame(e[fut_k, :2], pose), _rotate_in(vel[fut_k], pose[2])


def observed_past(ego: np.ndarray, k: int, dt: float) -> np.ndarray:
    """The 16 past states [16, 6] of a frame at step ``k`` of an ego log ``[>= k + 1, 7]`` whose later steps
    are not known yet (the closed loop plans before it moves): :func:`ego_states`' past, except that the
    acceleration of the last state is a backward difference (the log's is central, it has step ``k + 1``)."""
    e = ego[:k + 1]
    vel = np.stack([e[:, 3] * np.cos(e[:, 2]), e[:, 3] * np.sin(e[:, 2])], -1)
    return _past(e, vel, np.gradient(vel, dt, axis=0), k)


def _past(e: np.ndarray, vel: np.ndarray, acc: np.ndarray, k: int) -> np.ndarray:
    pose = tuple(e[k, :3])
    past_k = k - STATE_STEPS * np.arange(NUM_PAST - 1, -1, -1)
    return np.concatenate([_to_frame(e[past_k, :2], pose), _rotate_in(vel[past_k], pose[2]),
                           _rotate_in(acc[past_k], pose[2])], -1)


def pose_matrix(x: float, y: float, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0, x], [s, c, 0, y], [0, 0, 1, 0], [0, 0, 0, 1]], np.float64)


def jpeg(img: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="JPEG", quality=JPEG_QUALITY)
    return buf.getvalue()


class _Branches:
    """Routes that leave the route at a junction by another option (cached per junction and intent)."""

    def __init__(self, sc: Scenario):
        self.sc, self.cache = sc, {}

    def routes(self, it: Intersection) -> dict[int, Route]:
        out = {}
        for o in it.options:
            if o == it.choice:
                continue
            if (it.index, o) not in self.cache:
                self.cache[(it.index, o)] = route_for(self.sc.world, self.sc.world.branch(it, o), branch_at=it,
                                                      intent=o)
            out[o] = self.cache[(it.index, o)]
        return out


def _counterfactual(log: SimLog, k: int, routes: dict[int, Route], sc: Scenario, future: np.ndarray,
                    choice: int) -> dict[int, np.ndarray]:
    pose = tuple(log.ego[k, :3])
    out = {choice: future}
    if np.linalg.norm(future[-1]) < 0.5:
        # the ego stays put for 5 s: every constraint before the box holds for all options alike
        return {o: future for o in [choice, *routes]}
    for o, r in routes.items():
        seen = replay_seen(r.path, log, k, HORIZON_STEPS, log.ego[k, 5])
        poses = rollout(log.ego_states[k], r, k * log.dt, HORIZON_STEPS, lambda j: log.snapshot(k + j),
                        sc.ego_params, log.dt, seen=seen)
        out[o] = to_waypoints(poses[:, :3], pose)
    return out


def undecided_until(log: SimLog, sc: Scenario, it: Intersection, routes: dict[int, Route]) -> int:
    """The last log step up to which the ego's logged motion is what it would have been under *every* option
    of junction ``it``: each other option's planner, restarted before the cue from the logged state against
    the logged road users, keeps the logged position within ``PAST_TOL_M`` and speed within ``PAST_TOL_V``.

    Why: a frame whose 16 past states (and lane) equal those of every other option cannot reveal the choice
    through the ego's motion; only the cue can. Each option is one rollout from before the cue to the box
    (perception replayed in 5 s chunks), stopped at its first deviation."""
    front = log.ego[:, 5] + EGO_FRONT
    k0 = int(np.searchsorted(front, it.s_entry - it.d_cue_start - 10.0))
    k_end = min(int(np.searchsorted(front, it.s_entry)), log.steps - 1)
    if k0 >= k_end:
        return k0 - 1
    until = k_end
    for r in routes.values():
        st = log.ego_states[k0].copy()
        k = k0
        while k < until:
            n = min(HORIZON_STEPS, until - k)
            seen = replay_seen(r.path, log, k, n, st.s)
            for j in range(n):
                st = ego_step(st, r, (k + j) * log.dt, log.snapshot(k + j), sc.ego_params, log.dt, seen=seen[j])
                e = log.ego[k + j + 1]
                if math.hypot(st.x - e[0], st.y - e[1]) > PAST_TOL_M or abs(st.v - e[3]) > PAST_TOL_V:
                    until = k + j
                    break
            else:
                k += n
                continue
            break
    return until


def _route_user_shows_choice(log: SimLog, k: int, sc: Scenario, it: Intersection) -> bool:
    """Whether a moving vehicle driving the ego's route is near or past junction ``it`` (from d_act before its
    box to 60 m after it): its turn or its braking for the turn shows the route's choice in the images. At the
    first box the traffic ahead draws its own option (scenario._vehicles), so only later boxes can have one."""
    if it.index == 0:
        return False
    on_route = [j for j, ag in enumerate(sc.agents) if ag.route is sc.route and ag.kind != "parked"]
    for j in on_route:
        if log.veh[k, j, 5] < 0.5:
            continue
        sj = sc.world.route.project1(float(log.veh[k, j, 0]), float(log.veh[k, j, 1]), log.ego[k, 5] - 10.0,
                                     it.s_exit + 80.0)
        if it.s_entry - it.d_act <= sj + log.veh_size[j, 0] / 2 and sj - log.veh_size[j, 0] / 2 <= it.s_exit + 60.0:
            return True
    return False


def _spread(futures: dict[int, np.ndarray]) -> float:
    """Largest pairwise distance between the end points of the futures: above PROBE_SPLIT_M the cue decides
    where the ego is in 5 s (some option leads elsewhere). A function of the set of options' futures, not of
    which one was logged, so selecting frames by it says nothing about the choice."""
    ends = [f[-1] for f in futures.values()]
    if len(ends) < 2:
        return 0.0
    return max(float(np.linalg.norm(a - b)) for i, a in enumerate(ends) for b in ends[i + 1:])


def _lead(log: SimLog, k: int, sc: Scenario) -> tuple[float | None, bool]:
    e = log.ego[k]
    alive = np.nonzero(log.veh[k, :, 5] > 0.5)[0]
    if not len(alive):
        return None, False
    xy = log.veh[k, alive, :2]
    near = np.linalg.norm(xy - e[:2], axis=1) < 60.0
    if not np.any(near):
        return None, False
    idx = alive[near]
    s, d = sc.world.route.project(log.veh[k, idx, :2], e[5], e[5] + 60.0)
    aligned = np.cos(log.veh[k, idx, 2] - sc.world.route.heading_at(s)) > 0.7
    gap = s - log.veh_size[idx, 0] / 2 - (e[5] + EGO_FRONT)
    ok = aligned & (np.abs(d - e[6]) < CORRIDOR) & (gap > -1.0) & (gap <= 50.0)
    if not np.any(ok):
        return None, False
    j = int(np.argmin(np.where(ok, gap, np.inf)))
    return max(float(gap[j]), 0.0), bool(log.veh_braking[k, idx[j]])


def _road(world, s_front: float) -> str:
    for it in world.intersections:
        if it.s_entry - 50.0 <= s_front < it.s_entry:
            return "cross" if it.kind == "cross" else "tee"
    h = world.route.heading_at(np.array([s_front, s_front + 40.0]))
    turn = math.degrees(h[1] - h[0])
    return "curve_left" if turn > 10.0 else "curve_right" if turn < -10.0 else "straight"


def _pedestrian(log: SimLog, k: int, sc: Scenario, vis: dict) -> str | None:
    world = sc.world
    e = log.ego[k]
    left, right = -LANE_WIDTH / 2 - world.half_width - 0.5, world.half_width - LANE_WIDTH / 2 + 0.5
    seen = {o for cam, v in vis.items() if isinstance(v, dict) and cam != "faces" for o in v}
    for j, ped in enumerate(sc.peds):
        p = log.ped[k, j]
        if PED_ID + j not in seen or not np.any(p[2:]):
            continue
        s, d = world.route.project(p[None, :2], e[5], e[5] + 50.0)
        if 0.0 <= s[0] - (e[5] + EGO_FRONT) <= 50.0 and left <= d[0] <= right:
            return "left" if ped.from_left else "right"
    return None


def _facts(log: SimLog, k: int, sc: Scenario, vis: dict, intent: int, it: Intersection | None) -> L.FrameFacts:
    world = sc.world
    e = log.ego[k]
    s_front = e[5] + EGO_FRONT
    t = k * log.dt
    faces = vis["faces"]
    light = None
    for x in world.intersections:
        if x.light is not None and -2.0 <= x.s_stop - s_front <= 100.0:
            if faces.get(LIGHT_ID + x.index, 0.0) >= VISIBLE_PX:
                light = x.light.state(t)
            break
    sign = None
    for z, zone in enumerate(world.zones):
        if zone.sign_xy is not None and zone.s_start > s_front - 2.0 and faces.get(SIGN_ID + z, 0.0) >= VISIBLE_PX:
            sign = zone.limit_kmh
            break
    gap, braking = _lead(log, k, sc)
    st = log.ego_states[k]
    lane_change = 0 if st.shift.done(st.s) else (1 if st.shift.d_to > st.shift.d_from else -1)
    turning = it.choice if it is not None and it.s_entry <= s_front < it.s_exit else 0
    return L.FrameFacts(intent=intent, binding=OBSTACLES[log.ego_binding[k]], light=light, lead_gap=gap,
                        lead_braking=braking, road=_road(world, s_front), limit_kmh=world.zone_at(s_front).limit_kmh,
                        sign_kmh=sign, ped_side=_pedestrian(log, k, sc, vis), lane_change=lane_change,
                        turning=turning, approaching=it is not None and s_front < it.s_entry, stopped=e[3] < 0.3)


def generate_sequence(seed: int, split: str, index: int, rig: CameraRig, frames: int,
                      keep_world: bool = False, rated_every: int = RATED_EVERY) -> SequenceResult:
    """Simulate, render and label sequence ``index`` of ``split`` (deterministic in (seed, split, index));
    every ``rated_every``-th frame carries rated trajectories (not on the test split)."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {list(SPLITS)}, got {split!r}")
    if frames < 1:
        raise ValueError(f"frames per sequence must be >= 1, got {frames}")
    if rated_every < 1:
        raise ValueError(f"rated_every must be >= 1, got {rated_every}")
    key = [seed, SPLITS[split], index]
    sc = scenario_of(seed, split, index, frames)
    cluster = sc.cluster
    log = simulate(sc)
    world = sc.world
    texture = GroundTexture(world, np.random.default_rng(key + [1]))
    furniture = Furniture(world)
    barriers = barrier_boxes(furniture.base)
    rate_rng = np.random.default_rng(key + [2])
    branches = _Branches(sc)
    calib = rig.calibrations()
    seq = sequence_id(seed, split, index)
    with_future = split != "test"
    k0 = frame_step(0)
    out_frames, out_labels, visibility, steps = [], [], [], []
    cf_all, alt_all, occ_all, fut_all = {}, {}, {}, {}
    seen = _Sightings()
    history: list[L.FrameFacts] = []
    undecided: dict[int, int] = {}
    m = {k: [] for k in ("past", "future", "rater_xy", "rater_scores", "rater_kind", "probes", "intent20",
                         "alternatives")}
    for f in range(frames):
        k = frame_step(f)
        pose = tuple(float(v) for v in log.ego[k, :3])
        s_front = log.ego[k, 5] + EGO_FRONT
        intent, it, cue = command(world, s_front)
        boxes = frame_boxes(furniture, log, k, pose[:2])
        images, vis = rig.render(texture, boxes, pose, nav=intent if cue else 0)
        past, future, future_vel = ego_states(log, k)
        pending = it is not None and s_front < it.s_entry
        # counterfactual futures under the other options, where the ego's motion so far is the same under all
        # of them (only there can the probes use them; elsewhere the past already tells the options apart)
        cf = {}
        # (a future can only split if it reaches d_act: 5 s at the current speed plus 1.5 m/s^2 of acceleration)
        reach = 5.0 * log.ego[k, 3] + 0.5 * 1.5 * 25.0 + 5.0
        if pending and it.kind == "cross" and it.s_entry - s_front - it.d_act <= reach:
            if it.index not in undecided:
                undecided[it.index] = undecided_until(log, sc, it, branches.routes(it))
            if k + 1 <= undecided[it.index]:
                cf = _counterfactual(log, k, branches.routes(it), sc, future, it.choice)
        facts = _facts(log, k, sc, vis, intent, it)
        hidden = _occluded(f, log, k, sc, rig, boxes, pose, vis, seen)
        probes = _probes(f, log, k, sc, vis, facts, history, it, cf, future, past, seen, hidden)
        history.append(facts)
        seen.update(f, vis, it)
        prefs, kinds = [], [-1] * 3
        if with_future and f % rated_every == 0:
            alts = rated_alternatives(k, log, world, sc.route, sc.ego_params, branches.routes(it) if pending else {},
                                      barriers, rate_rng)
            prefs = [(to_waypoints(a.poses, pose), float(a.score)) for a in alts]
            kinds = [RATED_KINDS.index(a.kind) for a in alts]
            if keep_world:
                alt_all[f] = alts
        intent20 = L.interaction_intent(log, k, world) if with_future else None
        # fan-out ground truth (alternatives.py): every alternative on rated and intent-probe frames (the
        # fan-out's default frames; their turn options come from the counterfactual futures), and the turns
        # at 2 Hz on the frames whose future can reach into a pending box (the probe frames lie before the
        # driver acts, where no option has turned yet)
        which = ()
        if with_future and (f % rated_every == 0 or probes["intent"]):
            which = ALTERNATIVES
        elif with_future and pending and f % 5 == 0 and it.s_entry - s_front <= TURN_REACH_S * max(log.ego[k, 3], 3.0):
            which = ("turning_left", "turning_right", "u_turn")
        futures = alternative_futures(k, log, sc, it if pending else None, branches.routes(it) if pending else {},
                                      intent20, known=cf or None, which=which) if which else {}
        name = f"{seq}-{f}"
        out_frames.append(DrivingFrame(
            name=name, timestamp_micros=BASE_TIME_US + index * 3_600_000_000 + int(round((k - k0) * log.dt * 1e6)),
            images={c.name: jpeg(images[i]) for i, c in enumerate(calib)}, calibrations=calib,
            past_states=past, future_states=future if with_future else None, intent=int(intent),
            preference_trajectories=prefs, pose=pose_matrix(*pose), future_vel=future_vel if with_future else None))
        label = {"frame": name, "cluster": cluster, "probes": probes,
                 "qa": L.qa_pairs(facts)}
        if with_future:
            label["intent20"] = intent20
        if futures:
            label["alternatives"] = futures
        out_labels.append(label)
        m["past"].append(past)
        m["future"].append(future)
        m["rater_xy"].append(np.stack([p[0] for p in prefs]) if prefs else np.zeros((3, NUM_FUTURE, 2)))
        m["rater_scores"].append(np.array([p[1] for p in prefs]) if prefs else -np.ones(3))
        m["rater_kind"].append(kinds)
        m["probes"].append([probes[p] for p in PROBES])
        m["intent20"].append(label.get("intent20", -1))
        m["alternatives"].append([c in futures for c in MINDLABEL_INTENTS])
        if keep_world:
            visibility.append(vis)
            steps.append(k)
            if cf:
                cf_all[f] = cf
            if hidden:
                occ_all[f] = hidden
            if futures:
                fut_all[f] = futures
    metrics = {k: np.asarray(v) for k, v in m.items()}
    metrics["cluster"] = np.array([cluster] * frames)
    metrics["has_future"] = np.full(frames, with_future)
    stats = _sequence_stats(sc, log, frames, metrics)
    res = SequenceResult(out_frames, out_labels, metrics, stats)
    res.road = _sequence_road(world, log, frames)
    if keep_world:
        res.scenario, res.log, res.visibility, res.steps = sc, log, visibility, steps
        res.counterfactual, res.alternatives, res.occluded = cf_all, alt_all, occ_all
        res.intent_futures = fut_all
    return res


def _sequence_road(world, log: SimLog, frames: int) -> SequenceRoad:
    """The road along the stretch the sequence drove (``ROAD_BEHIND_M`` behind its first frame to
    ``ROAD_AHEAD_M`` past its last), in its first ego frame (mindvla_jax.data.roads)."""
    k0, k1 = frame_step(0), frame_step(frames - 1)
    first = tuple(float(v) for v in log.ego[k0, :3])
    lines = road_lines(world, float(log.ego[k0, 5]) - ROAD_BEHIND_M, float(log.ego[k1, 5]) + ROAD_AHEAD_M)
    return SequenceRoad([(kind, _to_frame(xy, first)) for kind, xy in lines], first)


def sequence_road(seed: int, split: str, index: int, frames: int) -> SequenceRoad:
    """The road of sequence ``index`` of ``split`` without rendering it: the same scenario and simulation as
    :func:`generate_sequence` (both deterministic in (seed, split, index)), for a cache written before
    ``roads.jsonl`` existed (``mindvla data roads``)."""
    sc = scenario_of(seed, split, index, frames)
    return _sequence_road(sc.world, simulate(sc), frames)


PROBES = ("intent", "memory", "language", "occlusion")
# How much road around the driven stretch a sequence's road file keeps: the BEV's reach behind the first frame
# and ahead of the last (a 5 s future at motorway speed, plus margin).
ROAD_BEHIND_M, ROAD_AHEAD_M = 30.0, 150.0


class _Sightings:
    """What earlier frames showed: the last frame each junction's cue was on screen, each object's readable
    (>= READABLE_PX) frames, the most pixels of each face so far."""

    def __init__(self):
        self.nav_last: dict[int, int] = {}
        self.first: dict[int, int] = {}          # object id -> first frame its face was readable
        self.face_last: dict[int, int] = {}      # object id -> last frame its face was readable
        self.obj_last: dict[int, int] = {}       # object id -> last frame it had >= READABLE_PX pixels

    def update(self, f: int, vis: dict, it: Intersection | None) -> None:
        if vis["nav"] and it is not None:
            self.nav_last[it.index] = f
        for o, px in vis["faces"].items():
            if px >= READABLE_PX:
                self.first.setdefault(o, f)
                self.face_last[o] = f
        total: dict[int, float] = {}
        for cam, v in vis.items():
            if isinstance(v, dict) and cam != "faces":
                for o, px in v.items():
                    total[o] = total.get(o, 0.0) + px
        for o, px in total.items():
            if px >= READABLE_PX:
                self.obj_last[o] = f


def _probes(f, log, k, sc: Scenario, vis, facts: L.FrameFacts, history, it, cf, future, past, seen: _Sightings,
            hidden: list[int]) -> dict:
    world = sc.world
    e = log.ego[k]
    s_front = e[5] + EGO_FRONT
    gap = int(round(MEMORY_GAP_S * 10))
    # intent / memory of the navigation cue: a crossing ahead (all three options: the junction's kind does
    # not narrow them), the ego's motion so far the same under every option (cf is only computed then), no
    # vehicle on the route showing the way, and futures that still split
    open_choice = bool(it is not None and it.kind == "cross" and len(cf) == 3 and _spread(cf) > PROBE_SPLIT_M
                       and not _route_user_shows_choice(log, k, sc, it))
    intent_probe = open_choice
    memory = open_choice and not vis["nav"] and f - seen.nav_last.get(it.index, f) >= gap
    # memory of the speed limit: the plate of the zone in force was last readable >= MEMORY_GAP_S ago, the
    # whole past window is below the next lower limit (so past speeds do not tell the limit) and the future
    # goes above it (so the remembered limit decides the future)
    z = max(i for i, zone in enumerate(world.zones) if zone.s_start <= s_front)
    zone = world.zones[z]
    if zone.sign_xy is not None and vis["faces"].get(SIGN_ID + z, 0.0) == 0.0 and \
            f - seen.face_last.get(SIGN_ID + z, f) >= gap:
        lower = zone.limit - kmh_to_ms(10)
        past_speed = np.hypot(past[:, 2], past[:, 3])
        fut_speed = np.linalg.norm(np.diff(np.concatenate([np.zeros((1, 2)), future]), axis=0), axis=1) / 0.25
        if past_speed.max() < lower and fut_speed.max() > lower + 0.5:
            memory = True
    # language: something only the images show now, that changed within the last 2 s
    before = history[f - 20] if f >= 20 else None
    language = False
    if facts.sign_kmh is not None:
        z = next(i for i, zone in enumerate(world.zones) if zone.limit_kmh == facts.sign_kmh and
                 zone.sign_xy is not None and zone.s_start > s_front - 2.0)
        language |= f - seen.first.get(SIGN_ID + z, f) < 20
    if facts.light is not None:
        light_obj = next(LIGHT_ID + x.index for x in world.intersections
                         if x.light is not None and -2.0 <= x.s_stop - s_front <= 100.0)
        language |= before is None or before.light != facts.light or f - seen.first.get(light_obj, f) < 20
    if facts.ped_side is not None:
        language |= before is None or before.ped_side is None
    if facts.lead_gap is not None and before is not None and before.lead_gap is None:
        language = True
    return {"intent": intent_probe, "memory": bool(memory), "language": bool(language), "occlusion": bool(hidden)}


def _occluded(f, log, k, sc: Scenario, rig: CameraRig, boxes, pose, vis, seen: _Sightings) -> list[int]:
    """Road users that matter for the ego's next seconds but are hidden behind another object now, having
    been readable within ``OCCLUSION_RECENT_S``: a vehicle ahead in the ego's lane (gap <= 50 m), or a walking
    pedestrian ahead (<= 50 m) inside the ego's lane corridor or reaching it within 2 s.

    "Hidden" is decided by the renderer itself: zero pixels in every camera of this frame's visibility record,
    while the same box ray-cast alone (same rays) covers >= READABLE_PX pixels in some camera -- in view and
    large enough, so something in front of it must cover it (not out of view, not too small)."""
    world = sc.world
    e = log.ego[k]
    s_front = e[5] + EGO_FRONT
    recent = int(round(OCCLUSION_RECENT_S * 10))
    shown = {o for cam, v in vis.items() if isinstance(v, dict) and cam != "faces" for o in v}
    cands = []
    alive = np.nonzero(log.veh[k, :, 5] > 0.5)[0]
    if len(alive):
        xy = log.veh[k, alive, :2]
        near = np.linalg.norm(xy - e[:2], axis=1) < 70.0
        idx = alive[near]
        if len(idx):
            sv, dv = world.route.project(log.veh[k, idx, :2], e[5], e[5] + 70.0)
            aligned = np.cos(log.veh[k, idx, 2] - world.route.heading_at(sv)) > 0.7
            gapv = sv - log.veh_size[idx, 0] / 2 - s_front
            ok = aligned & (np.abs(dv - e[6]) < CORRIDOR) & (gapv > 0.0) & (gapv <= 50.0)
            cands += [int(log.veh_id[j]) for j in idx[ok]]
    for j in range(log.ped.shape[1]):
        p = log.ped[k, j]
        if not np.any(p[2:]):
            continue
        pts = np.stack([p[:2], p[:2] + 2.0 * p[2:]])
        sp, dp = world.route.project(pts, e[5], e[5] + 60.0)
        ahead = 0.0 < sp[0] - s_front <= 50.0
        lo, hi = min(dp), max(dp)
        if ahead and lo <= e[6] + CORRIDOR and hi >= e[6] - CORRIDOR:
            cands.append(PED_ID + j)
    out = []
    for o in cands:
        if o in shown or f - seen.obj_last.get(o, -10 ** 9) > recent:
            continue
        i = np.nonzero(boxes.oid == o)[0]
        if len(i) and rig.solo_pixels(boxes, int(i[0]), pose) >= READABLE_PX:
            out.append(o)
    return out


def _sequence_stats(sc: Scenario, log: SimLog, frames: int, metrics: dict) -> dict:
    """Self-checks of the driving (from the log over the frames' span) and label counts."""
    from mindvla_jax.data.synthetic.simulate import collisions
    k0, k1 = frame_step(0), frame_step(frames - 1) + HORIZON_STEPS
    e = log.ego[k0:k1 + 1]
    world = sc.world
    limit = np.array([world.limit_at(s + EGO_FRONT) for s in e[:, 5]])
    hits = collisions(e[:, :3], np.arange(k0, k0 + len(e)), log)
    red = red_light_runs(log, world, k0, k0 + len(e) - 1)
    return {"cluster": sc.cluster, "frames": frames, "lanes": world.lanes,
            "rated": int((metrics["rater_scores"][:, 0] >= 0).sum()),
            "probes": {p: int(metrics["probes"][:, i].sum()) for i, p in enumerate(PROBES)},
            "intent20": np.bincount(metrics["intent20"][metrics["intent20"] >= 0],
                                    minlength=len(MINDLABEL_INTENTS)).tolist(),
            "alternatives": metrics["alternatives"].sum(0).astype(int).tolist(),
            "collisions": len(hits), "red_light_runs": len(red),
            "max_over_limit": float(np.max(e[:, 3] - limit)), "distance_m": float(e[-1, 5] - e[0, 5])}


def red_light_runs(log: SimLog, world, k0: int, k1: int) -> list[tuple[int, int]]:
    """(step, junction) wherever the ego's front bumper crosses a stop line while the light is red."""
    out = []
    front = log.ego[:, 5] + EGO_FRONT
    for k in range(max(k0, 1), k1 + 1):
        for it in world.intersections:
            if it.light is not None and front[k - 1] < it.s_stop <= front[k] and it.light.state(k * log.dt) == 2:
                out.append((k, it.index))
    return out
