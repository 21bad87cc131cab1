import dataclasses
import filecmp
import importlib.util

import numpy as np
import pytest

from _wod_fixtures import assert_frames_equal, float32_frame, make_frame, make_sequence, repack, wire_types
from mindvla_jax.data import tfrecord as tfr
from mindvla_jax.data import wod
from mindvla_jax.data.protos import end_to_end_driving_data_pb2 as e2e_pb2
from mindvla_jax.data.protos import end_to_end_driving_submission_pb2 as sub_pb2

E2E = e2e_pb2.E2EDFrame.DESCRIPTOR


def wod_protos_dir():
    from mindvla_jax.data import protos
    return protos.PROTO_DIR


def test_official_field_numbers():
    f = E2E.fields_by_name
    assert E2E.full_name == "waymo.open_dataset.E2EDFrame" and E2E.file.package == "waymo.open_dataset"
    assert "syntax = \"proto2\"" in (wod_protos_dir() / "end_to_end_driving_data.proto").read_text()
    assert {n: f[n].number for n in ("frame", "future_states", "past_states", "intent",
                                      "preference_trajectories")} == {
        "frame": 1, "future_states": 5, "past_states": 6, "intent": 7, "preference_trajectories": 8}
    s = e2e_pb2.EgoTrajectoryStates.DESCRIPTOR.fields_by_name
    assert [s[n].number for n in ("pos_x", "pos_y", "pos_z", "vel_x", "vel_y", "accel_x", "accel_y",
                                  "preference_score")] == list(range(1, 9))
    frame = f["frame"].message_type
    assert [frame.fields_by_name[n].number for n in ("context", "timestamp_micros", "pose", "images")] == [1, 2, 3, 4]
    cal = frame.fields_by_name["context"].message_type.fields_by_name["camera_calibrations"].message_type
    assert [cal.fields_by_name[n].number for n in ("name", "intrinsic", "extrinsic", "width", "height")] == [1, 2, 3,
                                                                                                             4, 5]
    assert frame.fields_by_name["images"].message_type.fields_by_name["image"].number == 2
    sub = sub_pb2.E2EDChallengeSubmission.DESCRIPTOR.fields_by_name
    assert {n: sub[n].number for n in sub} == {
        "predictions": 1, "submission_type": 2, "account_name": 3, "unique_method_name": 4, "authors": 5,
        "affiliation": 6, "description": 7, "method_link": 8, "uses_public_model_pretraining": 11,
        "num_model_parameters": 12, "public_model_names": 13}
    assert e2e_pb2.EgoIntent.GO_LEFT == 2 and sub_pb2.E2EDChallengeSubmission.E2ED_SUBMISSION == 1


@pytest.mark.skipif(importlib.util.find_spec("grpc_tools") is None,
                    reason="grpcio-tools (the protoc compiler) is not installed; `pip install grpcio-tools`")
def test_regenerated_protos_are_identical(tmp_path):
    from mindvla_jax.data import protos

    for new in protos.generate(tmp_path):
        committed = protos.PROTO_DIR / new.name
        assert filecmp.cmp(new, committed, shallow=False), (
            f"{committed.name} is stale: run `python -m mindvla_jax.data.protos` and commit the result")


@pytest.mark.parametrize("kind", ["train", "test", "posed"])
def test_roundtrip_every_field(tmp_path, kind):
    frames = make_sequence("seqA", 3, 0.5, with_future=kind != "test", with_pose=kind == "posed")
    path = tmp_path / "s.tfrecord"
    assert wod.write_shard(path, frames) == 3
    got = list(wod.read_shard(path))
    for a, b in zip(frames, got):
        assert_frames_equal(float32_frame(a), b)
        assert b.sequence_id == "seqA"
    assert [g.frame_index for g in got] == [0, 1, 2]
    if kind == "test":
        assert got[0].future_states is None and got[0].preference_trajectories == []
    else:
        assert [s for _, s in got[0].preference_trajectories] == [7.5, 3.0, -1.0]


@pytest.mark.parametrize("packed", [False, True])
def test_repeated_scalars_packed_or_not(packed):
    frame = float32_frame(make_frame("seqB", 4, 1.0, with_pose=True))
    data = wod.encode_frame(frame)
    other = repack(data, E2E, packed=packed)
    assert other != data
    types = wire_types(other, E2E)
    # Floats: 5 = fixed32 (unpacked), 2 = length-delimited (packed); doubles: 1 = fixed64 (unpacked).
    if packed:
        assert ("past_states.pos_x", 2) in types and ("frame.pose.transform", 2) in types
        assert ("frame.context.camera_calibrations.intrinsic", 1) not in types
    else:
        assert ("past_states.pos_x", 5) in types and ("past_states.pos_x", 2) not in types
        assert ("frame.pose.transform", 1) in types
        assert ("preference_trajectories.pos_y", 5) in types
    assert_frames_equal(frame, wod.decode_frame(other, "x"))


def _mutated(mutate) -> bytes:
    msg = wod.frame_to_proto(make_frame("seqC", 7, 2.0))
    mutate(msg)
    return msg.SerializeToString()


@pytest.mark.parametrize("mutate, field, what", [
    (lambda m: m.ClearField("past_states"), "past_states", "missing"),
    (lambda m: m.past_states.vel_x.pop(), "past_states.vel_x", "15 values, expected 16"),
    (lambda m: m.future_states.pos_y.append(1.0), "future_states.pos_y", "21 values"),
    (lambda m: m.future_states.vel_x.append(1.0), "future_states.vel_x", "1 values, expected 20"),
    (lambda m: m.past_states.pos_x.__setitem__(3, float("nan")), "past_states.pos_x", "NaN"),
    (lambda m: m.frame.context.ClearField("name"), "frame.context.name", "missing"),
    (lambda m: setattr(m.frame.context, "name", "noindex"), "frame.context.name", "not of the form"),
    (lambda m: m.frame.ClearField("timestamp_micros"), "frame.timestamp_micros", "missing"),
    (lambda m: m.ClearField("intent"), "intent", "missing"),
    (lambda m: setattr(m.frame.images[0], "image", b"PNG..."), "frame.images[0].image", "not a JPEG"),
    (lambda m: m.frame.images.add(name=1, image=b"\xff\xd8"), "frame.images[3].name", "appears twice"),
    (lambda m: m.frame.context.camera_calibrations[1].intrinsic.pop(), "camera_calibrations[1].intrinsic",
     "expected 9"),
    (lambda m: m.preference_trajectories[0].ClearField("preference_score"),
     "preference_trajectories[0].preference_score", "missing"),
    (lambda m: setattr(m.preference_trajectories[1], "preference_score", 11.0),
     "preference_trajectories[1].preference_score", "neither in [0, 10]"),
])
def test_invalid_frames_name_source_and_field(mutate, field, what):
    with pytest.raises(wod.FrameFormatError) as e:
        wod.decode_frame(_mutated(mutate), source="shard-7:1234")
    msg = str(e.value)
    assert msg.startswith("shard-7:1234: field `") and field in msg and what in msg


def test_future_velocities_roundtrip(tmp_path):
    """Logged future velocities survive encode -> shard -> decode -> sample; frames without them (the official
    release) decode with none and samples say so."""
    logged = make_sequence("seqV", 2, 0.5, with_future_vel=True)
    plain = make_sequence("seqW", 1, 0.5)
    path = tmp_path / "v.tfrecord"
    wod.write_shard(path, logged + plain)
    got = list(wod.read_shard(path))
    for a, b in zip(logged + plain, got):
        assert_frames_equal(float32_frame(a), b)
    assert got[0].future_vel.shape == (20, 2) and got[2].future_vel is None
    msg = e2e_pb2.E2EDFrame.FromString(wod.encode_frame(logged[0]))
    assert len(msg.future_states.vel_x) == len(msg.future_states.vel_y) == 20
    s_logged = wod.frame_to_sample(got[0], (1,), (8, 8))
    s_plain = wod.frame_to_sample(got[2], (1,), (8, 8))
    assert s_logged["has_future_vel"] and not s_plain["has_future_vel"] and not s_plain["future_vel"].any()
    np.testing.assert_array_equal(s_logged["future_vel"], got[0].future_vel)
    assert s_logged["future_vel"].dtype == np.float32
    with pytest.raises(wod.FrameFormatError, match="future_vel.*without future_states"):
        wod.encode_frame(dataclasses.replace(logged[0], future_states=None))


def test_garbage_bytes_and_shard_offsets(tmp_path):
    with pytest.raises(wod.FrameFormatError, match="not a valid serialized E2EDFrame"):
        wod.decode_frame(b"\x0a\xff\xff", "here")
    # An invalid frame inside a shard names the shard and the record's byte offset; skip drops and counts it.
    good = [wod.encode_frame(f) for f in make_sequence("seqD", 3, 0.5)]
    bad = _mutated(lambda m: m.past_states.ClearField("accel_y"))
    p = tmp_path / "d.tfrecord"
    tfr.write_tfrecord(p, [good[0], bad, good[2]])
    off = 16 + len(good[0])
    with pytest.raises(wod.FrameFormatError, match=rf"d.tfrecord:{off}: field `past_states.accel_y`"):
        list(wod.read_shard(p))
    stats = tfr.ReadStats()
    assert [f.frame_index for f in wod.read_shard(p, on_corrupt="skip", stats=stats)] == [0, 2]
    assert stats.corrupt[0][0] == off and stats.records == 2


def test_writer_validates(tmp_path):
    f = make_frame("seqE", 0, 0.0)
    with pytest.raises(wod.FrameFormatError, match="past_states.*shape \\[15, 6\\]"):
        wod.write_shard(tmp_path / "w.tfrecord", [dataclasses.replace(f, past_states=f.past_states[1:])])
    with pytest.raises(wod.FrameFormatError, match="intent"):
        wod.encode_frame(dataclasses.replace(f, intent=9))
    assert not (tmp_path / "w.tfrecord").exists()


def test_frame_to_sample():
    f = float32_frame(make_frame("seqF", 2, 1.0, cameras=(1, 2, 3, 4)))
    s = wod.frame_to_sample(f, wod.camera_ids(["FRONT", "SIDE_LEFT"]), (8, 12))
    assert s["images"].shape == (2, 8, 12, 3) and s["images"].dtype == np.uint8
    assert s["images"][0].mean() != s["images"][1].mean()
    np.testing.assert_array_equal(s["past_states"], f.past_states)
    assert s["has_future"] and s["intent"] == f.intent and s["frame_index"] == 2
    # The -1 rating is dropped, the two rated ones kept in order, padded with score -1.
    np.testing.assert_array_equal(s["rater_scores"], [7.5, 3.0, -1.0])
    np.testing.assert_array_equal(s["rater_xy"][1], f.preference_trajectories[1][0])
    np.testing.assert_array_equal(s["rater_xy"][2], 0)
    cal = f.calibrations[3]  # SIDE_LEFT
    np.testing.assert_allclose(s["intrinsics"][1, :4], [cal.intrinsic[0] * 12 / 16, cal.intrinsic[1] * 8 / 16,
                                                        cal.intrinsic[2] * 12 / 16, cal.intrinsic[3] * 8 / 16],
                               rtol=1e-6)
    np.testing.assert_allclose(s["extrinsics"][1], cal.extrinsic, rtol=1e-6)
    test = wod.frame_to_sample(dataclasses.replace(f, future_states=None), (1,), (8, 8))
    assert not test["has_future"] and not test["future_xy"].any()
    with pytest.raises(wod.FrameFormatError, match="REAR missing"):
        wod.frame_to_sample(f, (7,), (8, 8))
    with pytest.raises(ValueError, match="unknown camera"):
        wod.camera_ids(["TOP"])


# ------------------------------------------------------------------------------------ the release's own forms


def _release_shard_records(packed: bool) -> tuple[list[bytes], dict]:
    """One sequence as the release writes it: rated frames, unrated frames with score-only -1 placeholders,
    unrated frames with no preference_trajectories at all, no Frame.pose; plus test frames, half with no
    future_states and half with an empty one. Repeated scalars packed or unpacked."""
    rated = [make_frame("seqR", i, 0.5 * i) for i in range(2)]
    placeholders = [make_frame("seqR", i, 0.5 * i, placeholders=True) for i in range(2, 5)]
    none = [make_frame("seqR", i, 0.5 * i, raters=()) for i in range(5, 7)]
    test = [make_frame("seqT", i, 0.5 * i, with_future=False, raters=()) for i in range(4)]
    msgs = [wod.frame_to_proto(f) for f in rated + placeholders + none + test]
    for m in msgs[-2:]:
        m.future_states.SetInParent()  # present but empty: still "no future"
    records = [repack(m.SerializeToString(), E2E, packed=packed) for m in msgs]
    return records, {"frames": 11, "rated": 2, "placeholder": 3, "test": 4}


@pytest.mark.parametrize("packed", [False, True])
def test_release_shaped_shard_is_read_in_full(tmp_path, packed):
    records, want = _release_shard_records(packed)
    raw = e2e_pb2.E2EDFrame.FromString(records[2])
    assert [t.preference_score for t in raw.preference_trajectories] == [-1.0] * 3
    assert not any(len(t.pos_x) for t in raw.preference_trajectories)  # the placeholder has no positions
    assert (("preference_trajectories.preference_score", 5) in wire_types(records[2], E2E))
    path = tmp_path / "training_000.tfrecord-00000-of-00001"
    tfr.write_tfrecord(path, records)
    got = list(wod.read_shard(path))  # on_corrupt="raise": nothing may be dropped
    assert len(got) == want["frames"]
    assert sum(any(s >= 0 for _, s in f.preference_trajectories) for f in got) == want["rated"]
    assert all(f.preference_trajectories == [] for f in got[2:])  # placeholders read as "no rating"
    assert sum(f.future_states is None for f in got) == want["test"]
    assert all(f.pose is None for f in got)
    sample = wod.frame_to_sample(got[3], (1,), (8, 8))
    np.testing.assert_array_equal(sample["rater_scores"], [-1.0, -1.0, -1.0])  # RFS skips the frame


def test_placeholder_encoding_and_malformed_ratings():
    msg = wod.frame_to_proto(make_frame("seqP", 0, 0.0, placeholders=True))
    assert [(len(t.pos_x), t.preference_score) for t in msg.preference_trajectories] == [(0, -1.0)] * 3
    with pytest.raises(wod.FrameFormatError, match="without points must have score -1"):
        wod.frame_to_proto(dataclasses.replace(make_frame("seqP", 0, 0.0), preference_trajectories=[(None, 5.0)]))
    # A rating with no trajectory, or a trajectory of the wrong length, is still an error.
    with pytest.raises(wod.FrameFormatError, match=r"preference_trajectories\[0\].pos_x.*no points.*rating of 5"):
        wod.decode_frame(_mutated(lambda m: (m.preference_trajectories[0].ClearField("pos_x"),
                                             m.preference_trajectories[0].ClearField("pos_y"),
                                             setattr(m.preference_trajectories[0], "preference_score", 5.0))))
    with pytest.raises(wod.FrameFormatError, match=r"pos_y`: has 19 values, expected 20"):
        wod.decode_frame(_mutated(lambda m: m.preference_trajectories[1].pos_y.pop()))


def _touch_shards(d, names):
    d.mkdir(parents=True, exist_ok=True)
    for n in names:
        wod.write_shard(d / n, [make_frame("seqL", 0, 0.0)])


def test_split_shards_both_layouts(tmp_path):
    flat = tmp_path / "flat"
    _touch_shards(flat, ["training_2025_a.tfrecord-00000-of-00002", "training_2025_a.tfrecord-00001-of-00002",
                         "val_2025_b.tfrecord-00000-of-00001", "test_2025_c.tfrecord-00000-of-00001"])
    names = lambda ps: [p.name for p in ps]  # noqa: E731
    assert names(wod.split_shards(flat, "train")) == ["training_2025_a.tfrecord-00000-of-00002",
                                                       "training_2025_a.tfrecord-00001-of-00002"]
    assert names(wod.split_shards(flat, "validation")) == ["val_2025_b.tfrecord-00000-of-00001"]
    assert names(wod.split_shards(flat, "test")) == ["test_2025_c.tfrecord-00000-of-00001"]
    # The flat folder as one data set would mix splits: refused, naming the prefixes.
    with pytest.raises(ValueError, match=r"several splits.*'test': 1, 'training': 2, 'val': 1"):
        wod.shard_paths(flat)
    with pytest.raises(ValueError, match="several splits"):
        wod.split_shards(flat)
    with pytest.raises(ValueError, match="unknown split"):
        wod.split_shards(flat, "dev")
    # ROOT/<split>/ directories (the synthetic world's names), an alias directory, and a missing split.
    tree = tmp_path / "tree"
    _touch_shards(tree / "train", ["train-00000-of-00001.tfrecord"])
    _touch_shards(tree / "validation", ["val_x.tfrecord-00000-of-00001"])
    assert names(wod.split_shards(tree, "train")) == ["train-00000-of-00001.tfrecord"]
    assert names(wod.split_shards(tree, "val")) == ["val_x.tfrecord-00000-of-00001"]
    with pytest.raises(FileNotFoundError, match=r"no shards of split 'test'.*directories: \['train', 'validation'\]"):
        wod.split_shards(tree, "test")
    assert wod.shard_split("validation_1.tfrecord-0") == "val" and wod.shard_split("s.tfrecord") is None


def test_intrinsics_scale_with_the_jpegs_own_size():
    """The calibration says 16 x 16, the JPEG is 40 wide and 24 high: the intrinsics describe the JPEG."""
    from _wod_fixtures import tiny_jpeg

    f = make_frame("seqK", 0, 0.0, cameras=(1,))
    f = dataclasses.replace(f, images={1: tiny_jpeg(3, size=(24, 40))})
    s = wod.frame_to_sample(f, (1,), (12, 10))
    k = f.calibrations[0].intrinsic
    np.testing.assert_allclose(s["intrinsics"][0, :4], [k[0] * 10 / 40, k[1] * 12 / 24, k[2] * 10 / 40,
                                                        k[3] * 12 / 24], rtol=1e-6)
    np.testing.assert_allclose(s["intrinsics"][0, 4:], k[4:], rtol=1e-6)
    assert s["images"].shape == (1, 12, 10, 3)


def test_format_errors_cross_process_boundaries_intact():
    """Errors raised in a grain worker are pickled back to the training process: class, fields and message
    survive (a plain ValueError subclass with a 3-argument __init__ would arrive as a TypeError)."""
    import pickle

    from mindvla_jax.data.tfrecord import CorruptRecordError

    for e in (wod.FrameFormatError("s.tfrecord:12", "frame.images[FRONT]", "cannot decode JPEG"),
              CorruptRecordError("s.tfrecord", 12, "data crc mismatch")):
        back = pickle.loads(pickle.dumps(e))
        assert type(back) is type(e) and str(back) == str(e) and vars(back) == vars(e)
