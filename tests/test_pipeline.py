import dataclasses
import io
import json
import os
import types

import grain
import numpy as np
import pytest

from _wod_fixtures import drive_pose, make_frame, make_sequence, tiny_tokenizer
from mindvla_jax import geometry
from mindvla_jax.config import DataConfig, TokenConfig
from mindvla_jax.data import pipeline, streams, wod
from mindvla_jax.data.labels import FrameLabels, LabelError, read_labels, write_labels
from mindvla_jax.data.prompt import DRIVING_QUESTION, PromptEncoder
from mindvla_jax.data.schema import META_FIELDS, SAMPLE_FIELDS
from mindvla_jax.data.skips import BAD_JPEG, count_skips
from mindvla_jax.data.submission import SubmissionError, SubmissionInfo, read_submission, write_submission

TOKENS = TokenConfig(num_views=2, image_size=(8, 8), question_len=8, answer_len=6, vision_start_id=1,
                     vision_end_id=2, image_pad_id=3, answer_start_id=4, eos_id=5, pad_id=0,
                     intent_token_ids=(6, 7, 8))
NO_SHARDING = grain.sharding.NoSharding()


def _true_poses(t):
    p = drive_pose(np.asarray(t))
    return geometry.relative_transform(p[:1], p)


@pytest.fixture(scope="module")
def tokenizer(tmp_path_factory):
    return tiny_tokenizer(tmp_path_factory.mktemp("tok"))


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    """Two train sequences (one split across two shards, out of order) at 2 Hz, and labels for some frames."""
    d = tmp_path_factory.mktemp("shards")
    a = make_sequence("seqA", 9, 0.5, start=2.0)
    b = make_sequence("seqB", 5, 0.5, start=20.0)
    wod.write_shard(d / "train.tfrecord-00000-of-00002", a[5:] + b[:2])
    wod.write_shard(d / "train.tfrecord-00001-of-00002", b[2:] + a[:5])
    qa = (("is there a pedestrian ?", "<|intent_straight|> no"), (DRIVING_QUESTION, "<|intent_left|> turn left"),
          ("is the light red ?", "<|intent_straight|> yes"))
    write_labels(d / "labels.jsonl", {
        "seqA-001": FrameLabels(cluster="intersection", probes={"ped": True}, intent20=7, qa=qa),
        "seqA-002": FrameLabels(probes={"light": False}, qa=qa[:1]),
        "seqB-000": FrameLabels(cluster="cut_in", intent20=3)})
    return d


# --------------------------------------------------------------------------------------------------- streams


def test_stitched_poses_recover_known_drive(data_dir):
    index = streams.WindowIndex(data_dir)
    assert [s.sequence_id for s in index.sequences] == ["seqA", "seqB"]
    for info, start, n in ((index.sequences[0], 2.0, 9), (index.sequences[1], 20.0, 5)):
        assert info.pose_source == "stitched"
        assert list(info.frame_index) == list(range(n))
        np.testing.assert_allclose(info.time, np.arange(n) * 0.5, atol=1e-9)
        true = _true_poses(start + np.arange(n) * 0.5)
        np.testing.assert_allclose(info.pose[:, :2], true[:, :2], atol=1e-6, rtol=0)
        np.testing.assert_allclose(info.pose[:, 2], true[:, 2], atol=1e-6, rtol=0)
        assert info.residual.max() < 1e-5
    # The table cache is reused: a second index reads `.frames.npz` and agrees.
    assert (data_dir / "train.tfrecord-00000-of-00002.frames.npz").exists()
    np.testing.assert_array_equal(streams.WindowIndex(data_dir).sequences[0].pose, index.sequences[0].pose)


def test_stitching_at_10hz_test_frames(tmp_path):
    # Test frames (no future) at 10 Hz: the 0.1 s step is off the 0.25 s grid, so frames 5 apart form exact
    # chains and only the links between them are interpolated.
    frames = make_sequence("seqT", 26, 0.1, start=1.0, with_future=False)
    wod.write_shard(tmp_path / "test.tfrecord", frames)
    info = streams.WindowIndex(tmp_path, window=3, stride=1, frame_step=5).sequences[0]
    true = _true_poses(1.0 + np.arange(26) * 0.1)
    np.testing.assert_allclose(info.pose, true, atol=1e-5, rtol=0)
    rel = geometry.relative_transform(info.pose[:-5], info.pose[5:])
    np.testing.assert_allclose(rel, geometry.relative_transform(true[:-5], true[5:]), atol=1e-6, rtol=0)


def test_frame_pose_is_used_when_present(tmp_path):
    frames = make_sequence("seqP", 4, 0.3, start=5.0, with_pose=True)
    # Corrupt the states: poses must come from Frame.pose, not from stitching.
    frames = [dataclasses.replace(f, past_states=f.past_states * 0 + i) for i, f in enumerate(frames)]
    wod.write_shard(tmp_path / "p.tfrecord", frames)
    info = streams.WindowIndex(tmp_path).sequences[0]
    assert info.pose_source == "frame.pose"
    np.testing.assert_allclose(info.pose, _true_poses(5.0 + np.arange(4) * 0.3), atol=1e-9)


def test_unstitchable_sequences_raise(tmp_path):
    gap = [make_frame("seqG", 0, 0.0, with_future=False), make_frame("seqG", 1, 6.0, with_future=False)]
    with pytest.raises(streams.PoseRecoveryError, match="seqG.*frame 1.*gap"):
        streams.sequence_poses(np.array([0.0, 6.0]), np.stack([f.past_states for f in gap]), [None, None],
                               name="seqG")
    mixed = [make_frame("seqM", 0, 1.0), make_frame("seqM", 1, 40.0)]  # same name, different places
    with pytest.raises(streams.PoseRecoveryError, match="residual"):
        streams.sequence_poses(np.array([0.0, 0.5]), np.stack([f.past_states for f in mixed]),
                               [f.future_states for f in mixed])
    dup = make_sequence("seqD", 2, 0.5)
    wod.write_shard(tmp_path / "d.tfrecord", dup + dup[1:])
    with pytest.raises(wod.FrameFormatError, match="seqD-1 appears more than once"):
        streams.WindowIndex(tmp_path)


def test_window_positions():
    assert [list(w) for w in streams.window_starts(7, 3, 2, 1, True)] == [[0, 1, 2], [2, 3, 4], [4, 5, 6]]
    assert [list(w) for w in streams.window_starts(9, 2, 3, 4, True)] == [[0, 4], [3, 7]]
    assert [list(w) for w in streams.window_starts(2, 3, 1, 1, True)] == [[0, 1, -1]]
    assert streams.window_starts(2, 3, 1, 1, False) == []


# -------------------------------------------------------------------------------------------------- pipeline


def _cfg(**kw):
    base = dict(window=3, stride=2, frame_step=1, batch_size=2, seed=7, shuffle=True, num_epochs=1,
                cameras=("FRONT", "FRONT_RIGHT"))
    base.update(kw)
    return DataConfig(**base)


def _loader(data_dir, tokenizer, cfg, shard=NO_SHARDING):
    return pipeline.make_loader(pipeline.make_source(data_dir, cfg), TOKENS, cfg, PromptEncoder(tokenizer, TOKENS),
                                shard_options=shard)


def _same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_batches_match_sample_fields(data_dir, tokenizer):
    cfg = _cfg(shuffle=False)
    batch = next(iter(_loader(data_dir, tokenizer, cfg)))
    B, W = cfg.batch_size, cfg.window
    sizes = {"V": TOKENS.num_views, "H": 8, "W": 8, "Lq": TOKENS.question_len, "La": TOKENS.answer_len, "P": 2}
    for key, (dtype, shape) in {**SAMPLE_FIELDS, **META_FIELDS}.items():
        want = (B, W) + tuple(sizes.get(s, s) for s in shape)
        assert batch[key].shape == want, key
        assert batch[key].dtype.kind == "U" if dtype == "str" else batch[key].dtype == np.dtype(dtype), key
    # Window 0 of seqA: frames 0, 1, 2 with their stitched poses and sidecar labels.
    assert list(batch["frame_name"][0]) == ["seqA-000", "seqA-001", "seqA-002"]
    np.testing.assert_allclose(batch["pose"][0], _true_poses(2.0 + np.arange(3) * 0.5), atol=1e-5)
    np.testing.assert_allclose(batch["time"][0], [0.0, 0.5, 1.0])
    assert list(batch["cluster"][0]) == ["", "intersection", ""] and list(batch["intent20"][0]) == [-1, 7, -1]
    assert list(pipeline.WindowSource(data_dir).probe_names) == ["light", "ped"]
    assert batch["probes"][0].tolist() == [[False, False], [False, True], [False, False]]
    assert batch["probe_known"][0].tolist() == [[False, False], [False, True], [True, False]]
    # Driving QA: the sidecar's driving pair on frame 1, the templated answer from the WOD intent elsewhere.
    assert list(batch["answer"][0]) == ["<|intent_straight|> go straight",
                                        "<|intent_left|> turn left", "<|intent_right|> turn right"]
    assert batch["answer_ids"][0, 1, :2].tolist() == [TOKENS.answer_start_id, 7]
    assert batch["valid"].all() and batch["has_future"].all()
    assert batch["images"][0, 0].std() > 0


def test_short_sequence_is_padded(data_dir, tokenizer):
    cfg = _cfg(window=6, stride=6, shuffle=False, batch_size=1)
    batches = list(_loader(data_dir, tokenizer, cfg))
    seq_b = [b for b in batches if b["sequence_id"][0, 0] == "seqB"][0]
    assert seq_b["valid"][0].tolist() == [True] * 5 + [False]
    assert seq_b["frame_name"][0, 5] == "" and not seq_b["question_mask"][0, 5].any()
    assert not seq_b["answer_mask"][0, 5].any() and not seq_b["images"][0, 5].any()


def test_deterministic_for_a_seed_and_sharded(data_dir, tokenizer):
    cfg = _cfg(batch_size=1, qa_mode="random")
    names = lambda loader: [tuple(b["frame_name"][0]) + tuple(b["question"][0]) for b in loader]
    first = names(_loader(data_dir, tokenizer, cfg))
    assert first == names(_loader(data_dir, tokenizer, cfg))
    other = names(_loader(data_dir, tokenizer, dataclasses.replace(cfg, seed=8)))
    assert sorted(x[:3] for x in other) == sorted(x[:3] for x in first) and other != first
    shards = [names(_loader(data_dir, tokenizer, cfg, grain.sharding.ShardOptions(i, 2, drop_remainder=False)))
              for i in range(2)]
    assert not set(shards[0]) & set(shards[1])
    assert sorted(x[:3] for x in shards[0] + shards[1]) == sorted(x[:3] for x in first)


def test_random_qa_choice_uses_the_seeded_rng(data_dir, tokenizer):
    cfg = _cfg(batch_size=1, window=1, stride=1, shuffle=False, num_epochs=16, qa_mode="random")
    seen = {b["question"][0, 0] for b in _loader(data_dir, tokenizer, cfg) if b["frame_name"][0, 0] == "seqA-001"}
    assert seen == {"is there a pedestrian ?", DRIVING_QUESTION, "is the light red ?"}


def test_restored_iterator_resumes_exact_batches(data_dir, tokenizer):
    cfg = _cfg(batch_size=2, num_epochs=None, stride=1, qa_mode="random")
    it = iter(_loader(data_dir, tokenizer, cfg))
    first = [next(it) for _ in range(3)]
    state = it.get_state()
    expected = [next(it) for _ in range(4)]
    resumed = iter(_loader(data_dir, tokenizer, cfg))
    resumed.set_state(state)
    for want in expected:
        _same(want, next(resumed))
    assert list(expected[0]["frame_name"].ravel()) != list(first[0]["frame_name"].ravel())


def test_skip_policy_in_pipeline(tmp_path, tokenizer):
    frames = make_sequence("seqS", 4, 0.5)
    path = tmp_path / "s.tfrecord"
    wod.write_shard(path, frames)
    data = bytearray(path.read_bytes())
    data[40] ^= 0xFF  # inside record 0's payload
    path.write_bytes(bytes(data))
    with pytest.raises(Exception, match=r"s.tfrecord.*offset 0"):
        pipeline.make_source(tmp_path, _cfg())
    src = pipeline.make_source(tmp_path, _cfg(on_corrupt="skip", window=2, stride=1))
    assert [list(src.index.sequences[0].frame_index)] == [[1, 2, 3]] and len(src) == 2


# ------------------------------------------------------- decoding: corrupt JPEGs, worker processes, resume
BAD = 4  # seqJ's frame with an undecodable FRONT_LEFT image
STREAM_CFG = dict(window=2, stride=2, frame_step_s=0.2, batch_size=2, seed=3, cameras=("FRONT", "FRONT_LEFT"),
                  on_corrupt="skip", worker_count=0)


@pytest.fixture(scope="module")
def jpeg_shard(tmp_path_factory):
    """Two 10 Hz sequences in one shard; frame 4 of seqJ has a FRONT_LEFT JPEG that starts like one (so the
    index accepts it) but does not decode."""
    d = tmp_path_factory.mktemp("bad_jpeg")
    frames = make_sequence("seqJ", 12, 0.1, start=3.0)
    frames[BAD] = dataclasses.replace(frames[BAD], images={**frames[BAD].images, 2: b"\xff\xd8" + b"\x07" * 64})
    wod.write_shard(d / "train.tfrecord-00000-of-00001", frames + make_sequence("seqK", 8, 0.1, start=9.0))
    return d


def _stream(d, tokenizer, **kw):
    from mindvla_jax.train.source import StreamSource

    cfg = DataConfig(**{**STREAM_CFG, **kw})
    return StreamSource(d, types.SimpleNamespace(tokens=TOKENS), cfg, PromptEncoder(tokenizer, TOKENS),
                        global_batch=cfg.batch_size)


def test_a_corrupt_jpeg_is_an_invalid_frame_under_skip_and_an_error_naming_the_camera(jpeg_shard, tokenizer):
    src = pipeline.make_source(jpeg_shard, _cfg(on_corrupt="skip"))
    w = src.window_at(0, np.arange(12))
    where = w["sources"][BAD]
    assert where.startswith(str(jpeg_shard / "train.tfrecord-00000-of-00001") + ":")
    cams = ("FRONT", "FRONT_LEFT")
    with pytest.raises(wod.FrameFormatError, match=rf"^{where}: field `frame.images\[FRONT_LEFT\]`: cannot decode"):
        pipeline.DecodeWindow(cams, (8, 8)).map(w)
    out = pipeline.DecodeWindow(cams, (8, 8), on_corrupt="skip").map(w)
    assert out["valid"].tolist() == [i != BAD for i in range(12)]
    assert out["frame_name"][BAD] == "" and not out["images"][BAD].any() and not out["has_future"][BAD]
    assert out["time"][BAD] == pytest.approx(0.4)  # pose and time stay: only the content is gone
    [skip] = pipeline.batch_skips(out["skipped"])
    assert (skip.reason, skip.source, skip.shard, skip.frames) == (BAD_JPEG, where, where.rsplit(":", 1)[0], 1)
    assert "FRONT_LEFT" in skip.message and out["images"][BAD - 1].std() > 0

    # Training reads on past it: the frame is padding in its batch, counted once however often it is read,
    # logged and summarised, and carried through a checkpoint of the data state.
    from mindvla_jax.train import trainer
    from mindvla_jax.train.logging import RunLogger, read_jsonl

    stream = _stream(jpeg_shard, tokenizer)
    batches = [next(stream) for _ in range(8)]
    hit = [(i, r) for i, b in enumerate(batches) for r in range(2) if not b["valid"][r].all()
           and b["time"][r][~b["valid"][r]].min() > 0]
    assert hit, "the schedule never read the bad frame"
    counts = trainer.skip_counts(stream)
    assert counts == count_skips([skip]) and counts["by_reason"] == {BAD_JPEG: 1}
    assert "skipped" not in batches[0] and "decoded_by" not in batches[0]
    from mindvla_jax.train.source import check_windows

    for b in batches:  # what the trainer checks of the first batch: the train step's fields, shapes, dtypes
        check_windows(types.SimpleNamespace(tokens=TOKENS), b, 2)
    assert stream.decoded_by == {os.getpid()}
    logger = RunLogger(tmp := jpeg_shard / "run", 8, 0, 1, progress=False)
    logger.step(8, {"loss": 1.0}, 0.5, skips=counts)
    logger.close()
    assert read_jsonl(tmp / "metrics.jsonl")[-1]["skips"]["by_shard"] == counts["by_shard"]
    state = json.loads(json.dumps(stream.get_state()))
    resumed = _stream(jpeg_shard, tokenizer)
    resumed.set_state(state)
    assert trainer.skip_counts(resumed) == counts
    want = [next(stream) for _ in range(2)]
    for a in want:
        _same(a, next(resumed))
    # Under "raise" training stops at the step that reads it, with the reader's error (carried from the row as
    # data, the way it crosses from a worker process, and raised again as the same class).
    strict = _stream(jpeg_shard, tokenizer, on_corrupt="raise")
    with pytest.raises(wod.FrameFormatError, match=rf"^{where}: field `frame.images\[FRONT_LEFT\]`") as err:
        for _ in range(8):
            next(strict)
    assert err.value.source == where and err.value.field == "frame.images[FRONT_LEFT]"


@pytest.mark.slow
def test_decoding_in_worker_processes_gives_the_same_batches_and_brings_skips_back(jpeg_shard, tokenizer):
    """The one multiprocessing test (one round of 2 spawned workers, restored at step 2 before its first read):
    step for step the batches of in-process decoding, decoded in other processes, and the bad frame's Skip
    comes back from the worker that met it."""
    ref = _stream(jpeg_shard, tokenizer)
    want = [next(ref) for _ in range(6)]
    first_skip = ref.skip_counts()
    ref.set_state(ref.get_state() | {"next_step": 2, "rows": ref.rows_at(2), "decode_skips": []})
    [next(ref) for _ in range(4)]
    assert ref.skip_counts() == first_skip and first_skip["total"] == 1  # steps 2..5 read the bad frame
    mp = _stream(jpeg_shard, tokenizer, worker_count=2)
    assert mp.workers == 2
    try:
        mp.set_state(mp.get_state() | {"next_step": 2, "rows": mp.rows_at(2)})
        for a in want[2:]:
            _same(a, next(mp))
        assert len(mp.decoded_by) == 2 and os.getpid() not in mp.decoded_by
        assert mp.skip_counts() == first_skip
    finally:
        mp.close()


def test_auto_workers_decode_real_size_jpegs_off_the_main_process(tmp_path):
    from PIL import Image

    small = pipeline.make_source(_write_one(tmp_path / "small", None), _cfg())
    assert pipeline.resolve_workers(None, small, cpus=16) == 0  # 16 x 16 JPEGs: the synthetic case
    assert pipeline.resolve_workers(3, small) == 3 and pipeline.resolve_workers(0, small) == 0
    buf = io.BytesIO()
    Image.new("RGB", (1920, 1280), (90, 120, 30)).save(buf, format="JPEG")
    big = pipeline.make_source(_write_one(tmp_path / "big", buf.getvalue()), _cfg())
    assert pipeline.source_image_pixels(big) == 1920 * 1280
    assert pipeline.resolve_workers(None, big, cpus=16) == 8
    assert pipeline.resolve_workers(None, big, cpus=2) == 1
    assert pipeline.resolve_workers(None, big, cpus=256) == pipeline.AUTO_MAX_WORKERS


def _write_one(d, jpeg):
    d.mkdir()
    f = make_frame("seqO", 0, 1.0)
    if jpeg is not None:  # the first camera's JPEG is corrupt: the size comes from the next one
        f = dataclasses.replace(f, images={c: jpeg if c > 1 else b"\xff\xd8" + b"\x07" * 64 for c in f.images})
    wod.write_shard(d / "o.tfrecord", [f])
    return d


# ------------------------------------------------------------------------------------------- prompt encoding


def test_prompt_encoder(tokenizer):
    enc = PromptEncoder(tokenizer, TOKENS)
    q, qm = enc.encode_question("is there a pedestrian ?")
    assert qm.tolist() == [True] * 5 + [False] * 3 and (q[5:] == TOKENS.pad_id).all()
    a, am = enc.encode_answer("<|intent_right|> turn right")
    assert a.tolist() == [4, 8, tokenizer.convert_tokens_to_ids("turn"), tokenizer.convert_tokens_to_ids("right"),
                          5, 0]
    assert am.tolist() == [True] * 5 + [False]
    long, lm = enc.encode_answer("<|intent_left|> turn left at the intersection slow down")
    assert len(long) == TOKENS.answer_len and long[-1] == TOKENS.eos_id and lm.all()
    assert enc.decode(a) == "<|intent_right|> turn right" and enc.decode_intent(a) == 2
    w = tokenizer.convert_tokens_to_ids("turn")
    assert enc.decode([8, w, 5, w, w]) == "<|intent_right|> " + tokenizer.decode([w])
    assert not enc.encode_answer(None)[1].any()
    with pytest.raises(ValueError, match="does not begin with an intent token"):
        enc.encode_answer("turn left")
    with pytest.raises(ValueError, match="disagree"):
        PromptEncoder(tokenizer, dataclasses.replace(TOKENS, intent_token_ids=(7, 6, 8)))


def test_prompt_encoder_places_the_mindlabel_token_after_the_wod_token(tokenizer):
    """With MindLabel ids the label sidecar's intent20 becomes the answer's second token (its NTP target is
    the WOD token's slot); without a label (-1) it is left out, so nothing is learned about it."""
    from mindvla_jax.config import SYNTH_MINDLABEL_TOKEN_IDS
    from mindvla_jax.data.prompt import MINDLABEL_TOKENS

    tokens = dataclasses.replace(TOKENS, mindlabel_token_ids=SYNTH_MINDLABEL_TOKEN_IDS)
    assert tokenizer.convert_tokens_to_ids(list(MINDLABEL_TOKENS)) == list(SYNTH_MINDLABEL_TOKEN_IDS)
    enc = PromptEncoder(tokenizer, tokens)
    turn = tokenizer.convert_tokens_to_ids("turn")
    a, am = enc.encode_answer("<|intent_left|> turn", intent20=12)
    assert a.tolist() == [4, 7, 9 + 12, turn, 5, 0] and am.sum() == 5
    assert enc.decode_intent(a) == 1 and enc.decode_mindlabel(a) == 12
    assert enc.decode(a) == "<|intent_left|> turn"  # the text keeps the sidecar's answer format
    b, _ = enc.encode_answer("<|intent_left|> turn", intent20=-1)
    assert b.tolist() == [4, 7, turn, 5, 0, 0] and enc.decode_mindlabel(b) == -1
    with pytest.raises(ValueError, match="not a MindLabel class"):
        enc.encode_answer("<|intent_left|> turn", intent20=20)
    with pytest.raises(ValueError, match="mindlabel_token_ids"):
        PromptEncoder(tokenizer, dataclasses.replace(tokens, mindlabel_token_ids=tuple(range(10, 30))))


# ------------------------------------------------------------------------------------ labels and submissions


def test_labels_roundtrip_and_errors(tmp_path):
    labels = {"s-1": FrameLabels(cluster="c", probes={"x": True}, intent20=4, qa=(("q", "a"),)),
              "s-2": FrameLabels()}
    write_labels(tmp_path / "labels.jsonl", labels)
    assert read_labels(tmp_path / "labels.jsonl") == labels
    for bad, msg in (('{"frame": "s-1", "colour": 1}', "unknown keys"), ('{"frame": "s-1", "intent20": "x"}',
                                                                           "intent20"),
                     ('{"frame": "s-1", "qa": [{"q": "x"}]}', "qa\\[0\\]"), ("[1]", "JSON object")):
        (tmp_path / "bad.jsonl").write_text('{"frame": "s-0"}\n' + bad + "\n")
        with pytest.raises(LabelError, match=rf"bad.jsonl:2: .*{msg}"):
            read_labels(tmp_path / "bad.jsonl")


def test_submission_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    preds = {f"seq{i}-{j:03d}": rng.normal(size=(20, 2)).astype(np.float32) for i in range(3) for j in range(4)}
    info = SubmissionInfo(account_name="me@example.com", unique_method_name="mindvla-jax",
                          uses_public_model_pretraining=True, num_model_parameters="2B", authors=("A", "B"),
                          public_model_names=("Qwen3-VL-2B",))
    members = write_submission(tmp_path / "sub.tar.gz", preds, info, num_shards=3)
    assert members == [f"sub.binproto-{i:05d}-of-00003" for i in range(3)]
    got, got_info = read_submission(tmp_path / "sub.tar.gz")
    assert got_info == info and got.keys() == preds.keys()
    for k in preds:
        np.testing.assert_array_equal(got[k], preds[k])
    with pytest.raises(SubmissionError, match="shape \\[19, 2\\]"):
        write_submission(tmp_path / "x.tar.gz", {"a-1": np.zeros((19, 2))}, info)
    with pytest.raises(SubmissionError, match="num_model_parameters"):
        write_submission(tmp_path / "x.tar.gz", preds, dataclasses.replace(info, num_model_parameters="2 billion"))


def test_mixed_qa_keeps_the_driving_question_for_about_half_the_frames():
    cands = [(DRIVING_QUESTION, "<d> keep the lane."), ("is the light red ?", "<d> no."),
             ("is there a pedestrian ?", "<d> yes.")]
    rng = np.random.default_rng(0)
    picks = [pipeline.choose_qa(cands, 1, "mixed", rng)[0] for _ in range(2000)]
    share = np.mean([q == DRIVING_QUESTION for q in picks])
    assert abs(share - pipeline.MIXED_DRIVING_SHARE) < 0.04, share
    grounded = [q for q in picks if q != DRIVING_QUESTION]
    assert abs(np.mean([q == "is the light red ?" for q in grounded]) - 0.5) < 0.05
    # a frame with only the driving pair, or none, keeps the driving question
    assert pipeline.choose_qa(cands[:1], 1, "mixed", rng)[0] == DRIVING_QUESTION
    assert pipeline.choose_qa([], 2, "mixed", rng)[0] == DRIVING_QUESTION


def test_evaluation_splits_ask_the_driving_question_whatever_the_training_mix():
    from mindvla_jax.train.config import get_train_config
    tcfg = get_train_config("synth-tiny").replace(qa_mode="mixed")
    assert tcfg.data_config("train").qa_mode == "mixed"
    assert tcfg.data_config("val").qa_mode == "driving" and tcfg.data_config("test").qa_mode == "driving"
