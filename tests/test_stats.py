"""The index over release-shaped shards: read in full, stitched through a standstill, the skip policy's
records, time gaps, and ``mindvla data stats``. Pure numpy and small shards (no model compiles)."""

import dataclasses
import json

import numpy as np
import pytest

from _wod_fixtures import StopDrive, drive_pose, make_frame, make_sequence
from mindvla_jax import geometry as G
from mindvla_jax.commands import data as cli
from mindvla_jax.data import skips, streams, wod
from mindvla_jax.data import tfrecord as tfr

HZ = 10.0
N_STOP = 150  # 15 s: 6 s of driving, the 6 s stop (with its 2 s ramps), and the drive away


def _stop_drive_frames(seq: str, n: int, noise: float, rated_every: int = 10, **kw):
    """A 10 Hz drive with a 6 s stop (starting at t = 6 s) and ``noise`` m of position noise, unrated frames
    carrying the release's score-only placeholders, no Frame.pose."""
    drive = StopDrive(6.0, 6.0)
    t = np.arange(n) / HZ
    frames = [make_frame(seq, i, ti, drive=drive, noise=noise, cameras=(1,), placeholders=i % rated_every != 0,
                         **kw) for i, ti in enumerate(t)]
    return frames, G.relative_transform(drive.pose(t[:1]), drive.pose(t))


def _errors(pose, truth):
    return (float(np.linalg.norm(pose[:, :2] - truth[:, :2], axis=-1).max()),
            float(np.abs(G.wrap_angle(pose[:, 2] - truth[:, 2])).max()))


@pytest.fixture(scope="module")
def flat_root(tmp_path_factory):
    """The official flat layout: training_* (the stop drive, split over two shards, out of order), val_* (a
    short drive) and test_* (test frames: no future, no ratings) in one folder."""
    root = tmp_path_factory.mktemp("wod_flat")
    train, truth = _stop_drive_frames("seqStop", N_STOP, 1e-3)
    wod.write_shard(root / "training_20250101.tfrecord-00000-of-00002", train[100:])
    wod.write_shard(root / "training_20250101.tfrecord-00001-of-00002", train[:100])
    wod.write_shard(root / "val_20250101.tfrecord-00000-of-00001", make_sequence("seqVal", 6, 0.5, cameras=(1, 2)))
    wod.write_shard(root / "test_20250101.tfrecord-00000-of-00001",
                    make_sequence("seqTest", 8, 0.1, with_future=False, raters=(), cameras=(1,)))
    return root, truth


def test_flat_release_layout_is_read_in_full_and_stitched_through_a_stop(flat_root):
    root, truth = flat_root
    index = streams.WindowIndex(wod.split_shards(root, "train"))  # on_corrupt="raise": nothing dropped
    assert [q.sequence_id for q in index.sequences] == ["seqStop"]
    info = index.sequences[0]
    assert len(info.names) == N_STOP and info.pose_source == "stitched" and index.skips == []
    assert int(info.rated.sum()) == N_STOP // 10 and bool(info.has_future.all())
    dxy, dyaw = _errors(info.pose, truth)
    assert dxy <= 0.1 and dyaw <= 0.01, (dxy, dyaw)
    assert (info.carried > 0.5).sum() >= 10  # the standstill joins carried the heading and say so
    test = streams.WindowIndex(wod.split_shards(root, "test"))
    assert len(test.sequences[0].names) == 8 and not test.sequences[0].has_future.any()
    assert [q.sequence_id for q in streams.WindowIndex(wod.split_shards(root, "val")).sequences] == ["seqVal"]
    with pytest.raises(ValueError, match="several splits"):
        streams.WindowIndex(root)


@pytest.mark.parametrize("hz, n, noise, bound", [(10.0, 180, 1e-3, (0.1, 0.01)), (2.0, 40, 1e-3, (0.1, 0.01)),
                                                  (2.0, 40, 0.0, (0.01, 1e-3))])
def test_sequence_poses_through_a_stop_with_noise(hz, n, noise, bound):
    """The 6 s stop with 1 mm of noise, at 10 Hz and at 2 Hz; without noise nearly exact."""
    drive = StopDrive(6.0, 6.0)
    t = np.arange(n) / hz
    frames = [make_frame("s", i, ti, drive=drive, noise=noise) for i, ti in enumerate(t)]
    pose, residual, _, info = streams.sequence_poses(t, np.stack([f.past_states for f in frames]),
                                                     [f.future_states for f in frames], details=True)
    dxy, dyaw = _errors(pose, G.relative_transform(drive.pose(t[:1]), drive.pose(t)))
    assert dxy <= bound[0] and dyaw <= bound[1], (hz, noise, dxy, dyaw)
    assert info["yaw_sigma"].max() < streams.MAX_YAW_SIGMA


def test_frame_pose_is_checked_against_the_stitching(tmp_path):
    frames = make_sequence("seqQ", 6, 0.5, with_pose=True)
    ok = streams.sequence_poses(np.arange(6) * 0.5, np.stack([f.past_states for f in frames]),
                                [f.future_states for f in frames], np.stack([f.pose for f in frames]))
    np.testing.assert_allclose(ok[0], G.relative_transform(drive_pose(np.zeros(1)), drive_pose(np.arange(6) * .5)),
                               atol=1e-6)
    bad = frames[3].pose.copy()
    bad[0, 3] += 1.0  # one logged pose 1 m off
    frames[3] = dataclasses.replace(frames[3], pose=bad)
    wod.write_shard(tmp_path / "p.tfrecord", frames)
    with pytest.raises(streams.PoseMismatchError, match=r"sequence 'seqQ'.*seqQ-003 relative to seqQ-002.*1\.0"):
        streams.WindowIndex(tmp_path)
    index = streams.WindowIndex(tmp_path, on_corrupt="skip")
    assert index.sequences == [] and [s.reason for s in index.skips] == [skips.POSE_MISMATCH]
    assert index.skips[0].frames == 6 and index.skips[0].source == "sequence seqQ"


def _skip_root(tmp_path):
    """One shard with a corrupt record (CRC), an invalid frame, a good sequence and an inconsistent one."""
    good = make_sequence("seqGood", 4, 0.5, cameras=(1,))
    mixed = [make_frame("seqMixed", 0, 1.0, cameras=(1,)), make_frame("seqMixed", 1, 40.0, cameras=(1,))]
    mixed[1] = dataclasses.replace(mixed[1], timestamp_micros=mixed[0].timestamp_micros + 500_000)
    bad = wod.frame_to_proto(make_frame("seqGood", 9, 0.0, cameras=(1,)))
    bad.past_states.ClearField("accel_y")
    records = [wod.encode_frame(f) for f in good[:2]] + [bad.SerializeToString()] + \
        [wod.encode_frame(f) for f in good[2:] + mixed]
    path = tmp_path / "train-00000-of-00001.tfrecord"
    tfr.write_tfrecord(path, records)
    data = bytearray(path.read_bytes())
    data[16 + len(records[0]) + 40] ^= 0xFF  # inside record 1's payload
    path.write_bytes(bytes(data))
    return path


def test_skip_policy_records_every_failure_and_the_cache_keeps_them(tmp_path):
    path = _skip_root(tmp_path)
    with pytest.raises(tfr.CorruptRecordError, match="offset"):
        streams.WindowIndex(tmp_path)
    index = streams.WindowIndex(tmp_path, on_corrupt="skip")
    assert [q.sequence_id for q in index.sequences] == ["seqGood"]
    assert list(index.sequences[0].frame_index) == [0, 2, 3]
    reasons = sorted(s.reason for s in index.skips)
    assert reasons == [skips.CORRUPT_RECORD, skips.INCONSISTENT_SEQUENCE, skips.INVALID_FRAME]
    counted = index.summary()["skips"]
    assert counted["by_shard"] == {str(path): {r: 1 for r in reasons}} and counted["frames"] == 4
    msg = {s.reason: s.message for s in index.skips}
    assert "past_states.accel_y" in msg[skips.INVALID_FRAME] and "residual" in msg[skips.INCONSISTENT_SEQUENCE]
    # A cached reopen (.idx and .frames.npz) reports the same skips; "raise" still raises on the cached data.
    assert (tmp_path / (path.name + streams.TABLE_SUFFIX)).exists()
    again = streams.WindowIndex(tmp_path, on_corrupt="skip")
    assert [dataclasses.astuple(s) for s in again.skips] == [dataclasses.astuple(s) for s in index.skips]
    with pytest.raises(tfr.CorruptRecordError):
        streams.WindowIndex(tmp_path)


def test_windows_never_bridge_a_gap(tmp_path):
    frames = make_sequence("seqGap", 12, 0.5)
    wod.write_shard(tmp_path / "g.tfrecord", frames[:5] + frames[7:])  # frames 5 and 6 are missing
    index = streams.WindowIndex(tmp_path, window=3, stride=1)
    info = index.sequences[0]
    assert info.runs.tolist() == [[0, 5], [5, 10]] and index.summary()["gaps"] == 1
    got = [list(info.frame_index[p]) for _, p in index.windows]
    assert got == [[0, 1, 2], [1, 2, 3], [2, 3, 4], [7, 8, 9], [8, 9, 10], [9, 10, 11]]
    assert index.runs == [(0, 0, 5), (0, 5, 10)]
    # Training streams the runs: a row never carries its memory over the missing frames (it resets instead).
    from mindvla_jax.config import DataConfig, get_model_config
    from mindvla_jax.train.source import StreamSource

    cfg = get_model_config("tiny")
    src = StreamSource(tmp_path, cfg, DataConfig(window=2, stride=2, batch_size=1, seed=0, shuffle=False,
                                                 cameras=("FRONT",)), None, global_batch=1)
    frames_seen = []
    for _ in range(6):
        b = next(src)
        t = b["time"][0][b["valid"][0]]
        if not b["reset"][0] and frames_seen:
            t = np.concatenate([[frames_seen[-1]], t])
        assert np.all(np.diff(t) < 0.75), t  # consecutive frames 0.5 s apart, never the 1.5 s jump
        frames_seen += list(b["time"][0][b["valid"][0]])
    assert len(set(np.round(frames_seen, 3))) == 10  # both runs were streamed, every frame once per pass
    # A jump in time without a jump in the index is a gap too.
    t = np.array([0, 0.1, 0.2, 0.3, 0.7, 0.8])
    assert streams.contiguous_runs(np.arange(6), t).tolist() == [[0, 4], [4, 6]]


def test_data_stats_command(flat_root, tmp_path, capsys):
    root, _ = flat_root
    out = tmp_path / "stats.json"
    assert cli.cli(["stats", str(root), "--split", "train", "--json", str(out), "--no-action-stats"]) == 0
    table = capsys.readouterr().out
    st = json.loads(out.read_text())
    assert (st["frames"], st["sequences"], st["rated_frames"], st["frames_with_future"]) == (
        N_STOP, 1, N_STOP // 10, N_STOP)
    assert st["cameras"]["FRONT"] == N_STOP and st["cameras"]["REAR"] == 0
    assert st["pose_source"] == {"stitched": 1} and st["skipped"]["total"] == 0
    assert st["join_residual_m"]["n"] == N_STOP - 1 and st["join_residual_m"]["max"] < 0.02
    assert st["standstill_joins"] >= 10 and st["gaps"] == 0 and st["split"] == "train"
    assert "rated frames" in table and "join residual" in table
    # The flat folder with no split is refused, naming the prefixes; so is a split it does not have.
    assert cli.cli(["stats", str(root)]) == 2
    assert "training" in capsys.readouterr().err
    assert cli.cli(["stats", str(tmp_path), "--split", "test"]) == 2


def test_data_stats_action_normalisation_is_trainings(flat_root, tmp_path, capsys):
    """The normalisation is the one training computes (train.state), over every frame with a future."""
    from mindvla_jax.train import state as S

    root, _ = flat_root
    out = tmp_path / "stats.json"
    assert cli.cli(["stats", str(root), "--split", "validation", "--json", str(out)]) == 0
    assert "action normalisation" in capsys.readouterr().out
    st = json.loads(out.read_text())
    frames = [f for p in wod.split_shards(root, "val") for f in wod.read_shard(p)]
    batch = {"future_xy": np.stack([f.future_states for f in frames])[None],
             "past_states": np.stack([f.past_states for f in frames])[None]}
    want = S.action_statistics(S.action_moments([batch]))
    np.testing.assert_allclose(st["action_normalisation"]["mean"], want["mean"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st["action_normalisation"]["std"], want["std"], rtol=1e-5, atol=1e-6)
    assert st["action_normalisation"]["frames"] == 6 and st["cameras"]["FRONT_LEFT"] == 6


def test_inspect_finds_frames_in_the_flat_layout(flat_root):
    from mindvla_jax.data.frame_view import find_frame

    root, _ = flat_root
    frame, shard_dir = find_frame(root, "seqTest-005")
    assert frame.future_states is None and shard_dir == root
    assert find_frame(root)[0].preference_trajectories  # the first rated frame, whichever split
