"""The procedural driving world: determinism, driving safety, the reader's checks, rated trajectories, the
probes' meaning, camera/calibration consistency, the 20-class intent rules and the tokenizer."""

from __future__ import annotations

import math
import shutil

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mindvla_jax.intents import MINDLABEL_INTENTS
from mindvla_jax.data.prompt import DRIVING_QUESTION, INTENT_TOKENS, SPECIAL_TOKENS, wod_intent_to_class
from mindvla_jax.data.synthetic import labels as L
from mindvla_jax.data.synthetic.frames import (PROBE_SPLIT_M, READABLE_PX, cluster_of, command,
                                               generate_sequence, red_light_runs)
from mindvla_jax.data.synthetic.generate import generate
from mindvla_jax.data.synthetic.objects import SIGN_ID
from mindvla_jax.data.synthetic.planner import EGO_FRONT, replay_seen, rollout, route_for
from mindvla_jax.data.synthetic.rating import HORIZON_STEPS, to_waypoints
from mindvla_jax.data.synthetic.render import CAMERA_YAW_DEG, VEHICLE, Boxes, CameraRig
from mindvla_jax.data.synthetic.scenario import CLUSTERS, build_scenario
from mindvla_jax.data.synthetic.simulate import collisions, frame_step, sequence_duration, simulate
from mindvla_jax.data.synthetic.texture import GroundTexture

CAMS = ["FRONT", "FRONT_LEFT", "REAR"]
SIZE = (24, 32)
FRAMES = 30


def _tiny(tmp, seed=0, split="train", sequences=2, workers=1):
    return generate(tmp, sequences=sequences, seed=seed, split=split, cameras=CAMS, image_size=SIZE,
                    frames_per_sequence=FRAMES, sequences_per_shard=1, workers=workers, supersample=1,
                    report=False)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    stats = _tiny(root)
    return root, stats


@pytest.fixture(scope="module")
def rig():
    return CameraRig(CAMS, SIZE, supersample=1)


def _files(d):
    """Shards, sidecar and tokenizer files (not the reader's index caches, which hold file stamps)."""
    return {p.name: p.read_bytes() for p in sorted(d.iterdir())
            if p.is_file() and p.suffix not in (".json", ".idx") or p.name.startswith("tokenizer")}


def test_same_seed_is_byte_identical_other_seed_differs(data, tmp_path):
    root, _ = data
    _tiny(tmp_path / "again")
    assert _files(root / "train") == _files(tmp_path / "again" / "train")
    assert _files(root / "tokenizer") == _files(tmp_path / "again" / "tokenizer")
    other = build_scenario(np.random.default_rng([1, 0, 0, 0]), cluster_of(1, "train", 0), 12.0).world
    same = build_scenario(np.random.default_rng([0, 0, 0, 0]), cluster_of(0, "train", 0), 12.0).world
    assert other.route.n != same.route.n or not np.allclose(other.route.xy, same.route.xy)


@pytest.mark.slow
def test_worker_count_does_not_change_the_bytes(data, tmp_path):
    root, _ = data
    _tiny(tmp_path / "pool", workers=2)
    assert _files(root / "train") == _files(tmp_path / "pool" / "train")


def test_frames_pass_the_reader(data):
    from mindvla_jax.data.labels import read_labels
    from mindvla_jax.data.wod import read_shard, shard_paths

    root, stats = data
    labels = read_labels(root / "train" / "labels.jsonl")
    corpus = set(L.language_corpus())
    assert all(q in corpus and a.split(" ", 1)[1] in corpus for lab in labels.values() for q, a in lab.qa)
    frames = [f for p in shard_paths(root / "train") for f in read_shard(p)]
    assert len(frames) == stats["frames"] == 2 * FRAMES == len(labels)
    for f in frames:
        assert sorted(f.images) == sorted(c.name for c in f.calibrations) and len(f.images) == len(CAMS)
        assert f.intent in (1, 2, 3) and f.past_states.shape == (16, 6) and f.future_states.shape == (20, 2)
        assert f.pose is not None and f.pose.shape == (4, 4)
        lab = labels[f.name]
        assert lab.qa[0][0] == DRIVING_QUESTION
        token = INTENT_TOKENS[wod_intent_to_class(f.intent)]
        assert all(a.startswith(token + " ") for _, a in lab.qa)
        assert lab.cluster in CLUSTERS and set(lab.probes) == {"intent", "memory", "language", "occlusion"}
        assert 0 <= lab.intent20 < len(MINDLABEL_INTENTS)
        assert all(name in MINDLABEL_INTENTS and wp.shape == (20, 2) for name, wp in lab.alternatives.items())
        if f.frame_index % 10 == 0:
            assert len(f.preference_trajectories) == 3
            assert all(0.0 <= s <= 10.0 for _, s in f.preference_trajectories)
        else:
            assert not f.preference_trajectories
    # The written future velocities are the positions' derivative, in the same (ego) frame: central differences
    # of the positions agree to well under the velocities' spread (a rotation or frame slip would not).
    from mindvla_jax.model.action import action_targets
    fut = np.stack([f.future_states for f in frames]).astype(np.float32)
    logged = np.stack([f.future_vel for f in frames])
    est = np.asarray(action_targets(fut, np.stack([f.past_states for f in frames]).astype(np.float32)))[..., 2:4]
    assert logged.shape == fut.shape and np.abs(logged).max() > 1.0
    assert np.abs(est - logged).max() < 0.1 * np.abs(logged).max(), np.abs(est - logged).max()
    # frame times are 10 Hz within a sequence
    seq0 = sorted((f for f in frames if f.sequence_id == frames[0].sequence_id), key=lambda f: f.frame_index)
    assert np.all(np.diff([f.timestamp_micros for f in seq0]) == 100_000)


def test_test_split_has_no_future(tmp_path):
    from mindvla_jax.data.labels import read_labels
    from mindvla_jax.data.wod import read_shard, shard_paths

    generate(tmp_path, sequences=1, split="test", cameras=["FRONT"], image_size=(16, 16), frames_per_sequence=12,
             workers=1, supersample=1, report=False)
    frames = [f for p in shard_paths(tmp_path / "test") for f in read_shard(p)]
    assert frames and all(f.future_states is None and not f.preference_trajectories for f in frames)
    assert all(lab.intent20 is None for lab in read_labels(tmp_path / "test" / "labels.jsonl").values())


def test_pose_agrees_with_past_states(data):
    from mindvla_jax.data.wod import read_shard, shard_paths

    root, _ = data
    frames = {f.name: f for p in shard_paths(root / "train") for f in read_shard(p)}
    f = frames[next(iter(frames)).rsplit("-", 1)[0] + "-25"]
    g = frames[f.sequence_id + "-20"]                 # 0.5 s earlier = past index 13
    rel = np.linalg.inv(f.pose) @ g.pose
    np.testing.assert_allclose(rel[:2, 3], f.past_states[13, :2], atol=1e-6)


@pytest.mark.parametrize("cluster", CLUSTERS)
def test_planner_is_safe(cluster):
    """No collision, no red light run, never above the limit in force (checked on the world-state log)."""
    for seed in (3, 4):
        sc = build_scenario(np.random.default_rng([seed, 0, 7, 0]), cluster, 18.0)
        log = simulate(sc)
        e = log.ego
        assert not collisions(e[:, :3], np.arange(log.steps), log)
        assert not red_light_runs(log, sc.world, 0, log.steps - 1)
        limit = np.array([sc.world.limit_at(s + EGO_FRONT) for s in e[:, 5]])
        assert np.all(e[:, 3] <= limit + 1e-6)
        assert e[-1, 5] - e[0, 5] > 20.0          # and it does drive


def test_generated_stats_record_clean_driving(data):
    _, stats = data
    assert stats["collisions"] == 0 and stats["red_light_runs"] == 0 and stats["max_over_limit"] <= 1e-6


def _probe_sequence(rig, max_frames=150):
    """A train sequence of the intersection cluster that drives through a crossing: the first seed whose first
    box is a crossing the ego enters within ``max_frames`` frames (found by simulating only)."""
    for seed in range(60):
        if cluster_of(seed, "train", 0) != "intersection":
            continue
        sc = build_scenario(np.random.default_rng([seed, 0, 0, 0]), "intersection", sequence_duration(max_frames))
        it = sc.world.intersections[0]
        if it.kind != "cross":
            continue
        log = simulate(sc)
        inside = np.nonzero(log.ego[:, 5] + EGO_FRONT >= it.s_entry)[0]
        if len(inside) and inside[0] < frame_step(max_frames - 15):
            return generate_sequence(seed, "train", 0, rig, max_frames, keep_world=True)
    raise AssertionError("no intersection sequence driving through a crossing in 60 seeds")


@pytest.fixture(scope="module")
def probe_seq(rig):
    return _probe_sequence(rig)


def test_rollout_under_the_logged_intent_reproduces_the_log(probe_seq):
    res = probe_seq
    log, sc = res.log, res.scenario
    for f in (0, 20, 40):
        k = res.steps[f]
        seen = replay_seen(sc.route.path, log, k, HORIZON_STEPS, log.ego[k, 5])
        poses = rollout(log.ego_states[k], sc.route, k * log.dt, HORIZON_STEPS, lambda j: log.snapshot(k + j),
                        sc.ego_params, log.dt, seen=seen)
        np.testing.assert_allclose(poses[:, :2], log.ego[k:k + HORIZON_STEPS + 1, :2], atol=0.3)


def test_intent_probes_mean_different_futures(probe_seq):
    res = probe_seq
    log, sc = res.log, res.scenario
    probes = [lab["probes"]["intent"] for lab in res.labels]
    assert any(probes), "expected intent-probe frames in front of the crossing"
    for f, is_probe in enumerate(probes):
        k = res.steps[f]
        intent, it, _ = command(sc.world, log.ego[k, 5] + EGO_FRONT)
        if not is_probe:
            continue
        assert it is not None and it.kind == "cross" and len(it.options) == 3
        ends = []
        for o in it.options:            # run the planner under each intent, independently of the labels
            r = sc.route if o == it.choice else route_for(sc.world, sc.world.branch(it, o), branch_at=it)
            poses = rollout(log.ego_states[k], r, k * log.dt, HORIZON_STEPS, lambda j: log.snapshot(k + j),
                            sc.ego_params, log.dt)
            ends.append(to_waypoints(poses[:, :3], tuple(log.ego[k, :3]))[-1])
        gaps = [np.linalg.norm(a - b) for i, a in enumerate(ends) for b in ends[i + 1:]]
        assert max(gaps) > PROBE_SPLIT_M * 0.8


def test_memory_probes_have_the_cue_only_in_earlier_frames(probe_seq):
    res = probe_seq
    world = res.scenario.world
    n = 0
    for f, lab in enumerate(res.labels):
        if not lab["probes"]["memory"]:
            continue
        n += 1
        vis = res.visibility[f]
        k = res.steps[f]
        s_front = res.log.ego[k, 5] + EGO_FRONT
        z = max(i for i, zone in enumerate(world.zones) if zone.s_start <= s_front)
        nav_earlier = not vis["nav"] and any(v["nav"] for v in res.visibility[:f])
        sign_earlier = z > 0 and vis["faces"].get(SIGN_ID + z, 0.0) == 0.0 and \
            max(v["faces"].get(SIGN_ID + z, 0.0) for v in res.visibility[:f]) >= READABLE_PX
        assert nav_earlier or sign_earlier
    assert n > 0


def test_language_probes_point_at_image_facts(probe_seq):
    for lab in probe_seq.labels:
        if lab["probes"]["language"]:
            answers = " ".join(p["a"] for p in lab["qa"][2:])
            assert any(w in answers for w in ("red.", "green.", "yellow.", "km/h.", "yes,"))


def _point_pixel(calib, p_vehicle):
    """Project a vehicle-frame point with a written calibration (WOD camera convention)."""
    ext = calib.extrinsic
    pc = np.linalg.inv(ext) @ np.append(p_vehicle, 1.0)
    f_u, f_v, c_u, c_v = calib.intrinsic[:4]
    return c_u - f_u * pc[1] / pc[0], c_v - f_v * pc[2] / pc[0], pc[0]


class _FlatTexture:
    def lookup(self, xy):
        out = np.empty(xy.shape[:-1] + (3,), np.uint8)
        out[...] = (80, 80, 80)
        return out


@settings(max_examples=12, deadline=None)
@given(cam=st.sampled_from(list(CAMERA_YAW_DEG)), bearing=st.floats(-0.4, 0.4), dist=st.floats(6.0, 30.0),
       height=st.floats(0.5, 3.0))
def test_renderer_agrees_with_the_calibrations(cam, bearing, dist, height):
    rig = CameraRig([cam], (24, 32), supersample=1)
    yaw = math.radians(CAMERA_YAW_DEG[cam]) + bearing
    p = np.array([1.4 + dist * math.cos(yaw), dist * math.sin(yaw), height])
    u, v, depth = _point_pixel(rig.calibrations()[0], p)
    assert depth > 0
    half = 0.05 * dist                                 # ~1.2 px either side of the centre's pixel
    boxes = Boxes(p[None], np.zeros(1), np.full((1, 3), half), np.array([[255, 0, 255]], np.float32),
                  np.array([VEHICLE]), np.zeros(1), np.array([7]))
    pose = (0.0, 0.0, 0.0)
    empty = Boxes(*(a[:0] for a in (boxes.centre, boxes.yaw, boxes.half, boxes.colour, boxes.kind, boxes.extra,
                                    boxes.oid)))
    with_box, vis = rig.render(_FlatTexture(), boxes, pose)
    without, _ = rig.render(_FlatTexture(), empty, pose)
    iu, iv = int(u), int(v)
    if 0 <= iu < 32 and 0 <= iv < 24:
        assert np.abs(with_box[0, iv, iu].astype(int) - without[0, iv, iu]).sum() > 30
        assert vis[cam].get(7, 0) > 0


def test_nav_cue_is_drawn_in_the_front_view_only(rig):
    sc = build_scenario(np.random.default_rng([0, 0, 0, 0]), "intersection", 8.0)
    tex = GroundTexture(sc.world, np.random.default_rng(0))
    empty = Boxes(np.zeros((0, 3)), np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3), np.float32),
                  np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64))
    pose = (sc.ego.x, sc.ego.y, sc.ego.yaw)
    plain, v0 = rig.render(tex, empty, pose, nav=0)
    cued, v1 = rig.render(tex, empty, pose, nav=2)
    changed = [bool(np.any(plain[i] != cued[i])) for i in range(len(CAMS))]
    assert changed == [c == "FRONT" for c in CAMS]
    assert v1["nav"] and not v0["nav"]


def test_tokenizer(data):
    from transformers import AutoTokenizer

    from mindvla_jax.data.synthetic.tokenizer import train_tokenizer

    root, _ = data
    tok = AutoTokenizer.from_pretrained(str(root / "tokenizer"))
    assert [tok.convert_tokens_to_ids(t) for t in SPECIAL_TOKENS] == list(range(len(SPECIAL_TOKENS)))
    assert len(tok) <= 512
    for text in L.language_corpus():
        ids = tok(text, add_special_tokens=False)["input_ids"]
        assert len(ids) <= 9 and tok.decode(ids) == text     # answers fit synth-tiny's 12-slot answer
    ids = tok(f"{INTENT_TOKENS[1]} turn left now.", add_special_tokens=False)["input_ids"]
    assert ids[0] == 7
    assert train_tokenizer().backend_tokenizer.to_str() == train_tokenizer().backend_tokenizer.to_str()


def test_report_and_cli(data, tmp_path):
    from mindvla_jax.commands.data import cli
    from mindvla_jax.data.synthetic.report import reference_report

    assert cli(["synth", "--out", str(tmp_path), "--sequences", "1", "--frames", "12", "--cameras", "FRONT",
                "--image-size", "16x16", "--workers", "1", "--supersample", "1"]) == 0
    rep = __import__("json").loads((tmp_path / "train" / "report.json").read_text())
    assert rep["logged_future"]["all"]["gt_ade_5s"] == 0.0
    assert rep["logged_future"]["all"]["rfs"] >= rep["constant_velocity"]["all"]["rfs"] - 1e-9
    assert cli(["inspect", str(tmp_path / "train"), "--out", str(tmp_path / "f.png")]) == 0
    assert (tmp_path / "f.png").stat().st_size > 1000
    assert cli(["inspect", str(tmp_path / "train"), "--frame", "nope-3", "--out", str(tmp_path / "g.png")]) == 2
    with pytest.raises(SystemExit):
        cli(["synth", "--out", str(tmp_path), "--image-size", "48by64"])
    assert reference_report  # the API the CLI uses


def test_pipeline_reads_the_synthetic_data(data):
    """The project's loader reads the shards, the sidecar and the tokenizer with the synth-tiny preset."""
    from transformers import AutoTokenizer

    from mindvla_jax.config import DataConfig, get_model_config
    from mindvla_jax.data.pipeline import DecodeWindow, EncodePrompt, make_source
    from mindvla_jax.data.prompt import PromptEncoder

    root, _ = data
    tokens = get_model_config("synth-tiny").tokens
    source = make_source(root / "train", DataConfig(window=4, stride=4, cameras=tuple(CAMS)))
    assert source.probe_names == ("intent", "language", "memory", "occlusion")
    encoder = PromptEncoder(AutoTokenizer.from_pretrained(str(root / "tokenizer")), tokens)
    w = DecodeWindow(CAMS, tokens.image_size, source.probe_names).map(source[0])
    for mode in ("driving", "random"):
        s = EncodePrompt(encoder, mode).random_map(dict(w), np.random.default_rng(0))
        assert s["images"].shape == (4, len(CAMS), *tokens.image_size, 3)
        am = s["answer_mask"]
        assert am.any(1).all() and (s["answer_ids"][:, 1] == np.asarray(tokens.intent_token_ids)[
            np.array([wod_intent_to_class(i) for i in s["intent"]])]).all()
        # every answer fits synth-tiny's answer length uncut: decoding gives the sidecar text back
        assert [encoder.decode(ids) for ids in s["answer_ids"]] == list(s["answer"])


def test_generate_dataset_writes_the_splits_the_trainer_reads(tmp_path):
    from mindvla_jax.data.synthetic import generate_dataset
    from mindvla_jax.train.data import split_data

    out = generate_dataset(tmp_path, seed=2, sequences={"train": 1, "val": 1}, cameras=["FRONT"], image_size=(16, 16),
                           frames_per_sequence=10, workers=1, supersample=1, report=False)
    assert set(out) == {"train", "val"} and all(v["frames"] == 10 for v in out.values())
    assert split_data(tmp_path, "val") and (tmp_path / "tokenizer" / "tokenizer.json").is_file()


def test_every_frame_sits_on_its_road_between_the_edges(data):
    """roads.jsonl places the road in each sequence's first ego frame: moved to any frame by WindowIndex's
    pose -- or by the record's own world pose, the same lines -- the ego stands between a left and a right
    edge line of its road, the centre line on its left (right-hand traffic), the lanes 3.5 m apart."""
    from mindvla_jax.data.roads import frame_roads, read_roads
    from mindvla_jax.data.streams import WindowIndex
    from mindvla_jax.data.wod import list_shards, read_shard

    root, _ = data
    split = root / "train"
    roads = read_roads(split)
    index = WindowIndex(list_shards(split))
    assert set(roads) == {s.sequence_id for s in index.sequences}
    records = {fr.name: fr for shard in list_shards(split) for fr in read_shard(shard)}
    for seq in index.sequences:
        names = list(seq.names)
        around = frame_roads(split, index, names)
        for name, lines in zip(names, around):
            by_world = roads[seq.sequence_id].around_world(records[name].pose)
            for (k1, a), (k2, b) in zip(lines, by_world):
                assert k1 == k2 and np.abs(a - b).max() < 0.05
            # the lateral offsets of each kind of line where it passes the ego (|x| < 2 m)
            ys = {k: np.concatenate([xy[np.abs(xy[:, 0]) < 2.0, 1] for kk, xy in lines if kk == k] or [[]])
                  for k in ("edge", "centre", "lane")}
            assert (ys["edge"] > 0).any() and (ys["edge"] < 0).any(), name
            assert (ys["centre"] > 0).all() and len(ys["centre"]), name
            assert ys["edge"][ys["edge"] > 0].min() > ys["centre"].max(), name   # both carriageways inside


def test_a_damaged_road_record_names_its_file_and_line(tmp_path):
    from mindvla_jax.data.roads import SequenceRoad, read_roads, write_roads

    road = SequenceRoad([("edge", np.array([[0.0, 1.0], [5.0, 1.0]]))], (10.0, -2.0, 0.5))
    write_roads(tmp_path / "roads.jsonl", {"seq-a": road, "seq-b": road})
    back = read_roads(tmp_path)
    assert set(back) == {"seq-a", "seq-b"} and back["seq-a"].origin == (10.0, -2.0, 0.5)
    np.testing.assert_allclose(back["seq-b"].lines[0][1], road.lines[0][1])
    lines = (tmp_path / "roads.jsonl").read_text().splitlines()
    (tmp_path / "roads.jsonl").write_text(lines[0] + "\n" + lines[1].replace('"edge"', '"kerb"') + "\n")
    with pytest.raises(ValueError, match=r"roads.jsonl:2: bad road record .*lines\[0\].*'kerb'"):
        read_roads(tmp_path)
    assert read_roads(tmp_path / "nowhere") == {}


def test_roads_can_be_added_to_a_split_written_without_them(data, tmp_path):
    """``mindvla data roads`` simulates (does not render) the split's sequences again and writes the same
    roads.jsonl that generation wrote."""
    from mindvla_jax.commands import data as data_cmd

    root, _ = data
    split = tmp_path / "copy" / "train"
    split.mkdir(parents=True)
    shutil.copy(root / "train" / "stats.json", split / "stats.json")
    assert data_cmd.cli(["roads", str(tmp_path / "copy"), "--split", "train"]) == 0
    assert (split / "roads.jsonl").read_bytes() == (root / "train" / "roads.jsonl").read_bytes()
    assert data_cmd.cli(["roads", str(tmp_path / "nothing"), "--split", "val"]) == 2
