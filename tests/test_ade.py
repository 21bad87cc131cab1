"""ADE/FDE variants on constructed frames, and sequence-level ADE over stitched clips with known poses."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mindvla_jax import geometry
from mindvla_jax.metrics import ade as A

T = np.arange(1, 21) * 0.25


def straight(speed=8.0, lateral=0.0):
    return np.stack([speed * T, np.full(20, lateral)], -1)


def test_displacement_errors_windows():
    ref = straight()[None]
    np.testing.assert_allclose(A.displacement_errors(ref + [3.0, 4.0], ref)["ade_5s"], [5.0])
    growing = ref + np.stack([np.zeros(20), np.arange(20.0)], -1)   # error k at waypoint k
    out = A.displacement_errors(growing, ref)
    assert out["ade_3s"][0] == pytest.approx(5.5) and out["fde_3s"][0] == pytest.approx(11.0)
    assert out["ade_5s"][0] == pytest.approx(9.5) and out["fde_5s"][0] == pytest.approx(19.0)
    with pytest.raises(ValueError, match="must both be"):
        A.displacement_errors(ref, ref[:, :10])


def test_gt_ade_uses_the_logged_future_and_its_mask():
    pred = np.stack([straight(8.0), straight(8.0)])
    fut = np.stack([straight(8.0, 1.0), np.zeros((20, 2))])
    out = A.gt_ade(pred, fut, [True, False])
    assert out["ade_3s"][0] == pytest.approx(1.0) and list(out["valid"]) == [True, False]


def test_top_rater_and_matched_and_min_references():
    pred = straight(8.0)[None]
    # rater 0: the top score but 6 m to the side (far outside); rater 1: an exact copy scored 6;
    # rater 2: 0.5 m to the side, scored 3.
    raters = np.stack([straight(8.0, 6.0), straight(8.0), straight(8.0, 0.5)])[None]
    scores = np.array([[10.0, 6.0, 3.0]])
    top = A.top_rater_ade(pred, raters, scores)
    assert top["rater"][0] == 0 and top["ade_5s"][0] == pytest.approx(6.0)
    matched = A.rfs_matched_ade(pred, raters, scores, np.array([11.0]))
    assert matched["rater"][0] == 1 and matched["ade_3s"][0] == pytest.approx(0.0)
    # min over raters, per horizon: the exact copy
    assert A.min_rater_ade(pred, raters, scores)["ade_5s"][0] == pytest.approx(0.0)

    # when the copy's rater is absent (score -1) the matched reference moves on and min ignores it
    scores = np.array([[10.0, -1.0, 3.0]])
    m = A.rfs_matched_ade(pred, raters, scores, np.array([11.0]))
    assert m["rater"][0] == 2 and m["ade_5s"][0] == pytest.approx(0.5)
    assert A.min_rater_ade(pred, raters, scores)["fde_3s"][0] == pytest.approx(0.5)
    assert not A.top_rater_ade(pred, raters, np.array([[-1.0, 5.0, 5.0]]))["valid"][0]


def test_matched_rater_weighs_score_against_distance():
    # v = 11 (thresholds 1.0 / 1.8 m lateral). Rater 0: 2.5 m to the side, score 10 -> per-rater score
    # (10 * 0.1**1.5 + 10 * 0.1**(2.5/1.8 - 1)) / 2 = 2.20. Rater 1: 1.5 m to the side, score 2 ->
    # (2 * 0.1**0.5 + 2) / 2 = 1.32. The matched reference is the farther rater 0; minADE takes rater 1.
    pred = straight(8.0)[None]
    raters = np.stack([straight(8.0, 2.5), straight(8.0, -1.5), straight(8.0, -1.5)])[None]
    scores = np.array([[10.0, 2.0, 2.0]])
    out = A.rfs_matched_ade(pred, raters, scores, np.array([11.0]))
    assert out["rater"][0] == 0 and out["ade_5s"][0] == pytest.approx(2.5)
    assert A.min_rater_ade(pred, raters, scores)["ade_5s"][0] == pytest.approx(1.5)


# -------------------------------------------------------------------------------------------- sequences
def circle_drive(speed, yaw_rate, t):
    """Global pose (x, y, yaw) of a constant-speed, constant-yaw-rate drive from the origin."""
    t = np.asarray(t, np.float64)
    if abs(yaw_rate) < 1e-9:
        return np.stack([speed * t, np.zeros_like(t), np.zeros_like(t)], -1)
    r = speed / yaw_rate
    yaw = yaw_rate * t
    return np.stack([r * np.sin(yaw), r * (1 - np.cos(yaw)), yaw], -1)


def frames_of(speed, yaw_rate, frame_times):
    """Per-frame poses and the exact logged futures in each frame's ego frame."""
    poses = circle_drive(speed, yaw_rate, frame_times)
    futures = np.stack([geometry.apply_inverse(p, circle_drive(speed, yaw_rate, t0 + T)[:, :2])
                        for p, t0 in zip(poses, frame_times)])
    return poses, futures


def test_stitching_rule_segments_and_anchors():
    times = np.array([0.0, 1.0, 2.5])
    poses = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, math.pi / 2], [10.0, 5.0, math.pi]])
    pred = np.repeat(straight(4.0)[None], 3, 0)
    t, xy, clip = A.stitch_predictions(pred, poses, times)
    # frame 0 covers (0, 1] (4 points), frame 1 (1, 2.5] (6 points), frame 2 its whole 5 s (20 points)
    assert list(np.bincount(clip)) == [4, 6, 20]
    np.testing.assert_allclose(t[:4], [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(t[4:10], 1.0 + T[:6])
    np.testing.assert_allclose(xy[4], [10.0, 1.0])                     # facing +y: forward is +y
    np.testing.assert_allclose(xy[10], [9.0, 5.0], atol=1e-12)         # facing -x
    assert list(A.select_clip_frames(np.arange(10.0), 4.0)) == [0, 4, 8]


@pytest.mark.parametrize("yaw_rate", [0.0, 0.12])
def test_exact_predictions_stitch_to_zero_error(yaw_rate):
    times = np.arange(0.0, 26.0, 1.0)
    poses, futures = frames_of(9.0, yaw_rate, times)
    gt_t, gt_xy = A.logged_global_trajectory(futures, poses, times)
    out = A.sequence_ade(futures, poses, times, gt_t, gt_xy)
    for h in A.SEQUENCE_HORIZONS_S:
        assert out[f"ade_{h}s"] == pytest.approx(0.0, abs=1e-9), h
        assert out[f"fde_{h}s"] == pytest.approx(0.0, abs=1e-9), h
    # clips every 4 s (frames at 0, 4, ..., 24 s), the last one followed for its whole 5 s
    assert out["stitched_t"][-1] == pytest.approx(29.0)


def test_lateral_offset_in_every_ego_frame_gives_that_error():
    times = np.arange(0.0, 18.0, 0.5)
    poses, futures = frames_of(7.0, 0.1, times)
    gt_t, gt_xy = A.logged_global_trajectory(futures, poses, times)
    out = A.sequence_ade(futures + [0.0, 1.0], poses, times, gt_t, gt_xy, clip_interval_s=4.25)
    for h in (3, 5, 10, 15):
        assert out[f"ade_{h}s"] == pytest.approx(1.0, abs=1e-6)
    # clip frames at 0, 4.5, 9 and 13.5 s: the last one ends at 18.5 s, so 20 s and 25 s are not reached
    assert math.isnan(out["ade_20s"]) and math.isnan(out["fde_25s"])


def test_prediction_drift_grows_with_horizon():
    # the predicted speed is 10 % slow: inside each 4 s clip the error grows, then resets at the next anchor
    times = np.arange(0.0, 30.0, 1.0)
    poses, futures = frames_of(10.0, 0.0, times)
    gt_t, gt_xy = A.logged_global_trajectory(futures, poses, times)
    out = A.sequence_ade(futures * 0.9, poses, times, gt_t, gt_xy, clip_interval_s=4.0)
    assert out["fde_3s"] == pytest.approx(0.1 * 10 * 3)
    assert out["ade_3s"] == pytest.approx(np.mean(0.1 * 10 * T[:12]))
    assert out["ade_10s"] == pytest.approx(out["ade_20s"], rel=0.1)   # bounded by re-anchoring


@settings(max_examples=25, deadline=None)
@given(x=st.floats(-50, 50), y=st.floats(-50, 50), yaw=st.floats(-math.pi, math.pi),
       speed=st.floats(1.0, 20.0), yaw_rate=st.floats(-0.3, 0.3))
def test_sequence_ade_is_invariant_to_the_global_frame(x, y, yaw, speed, yaw_rate):
    times = np.arange(0.0, 12.0, 1.0)
    poses, futures = frames_of(speed, yaw_rate, times)
    pred = futures + np.array([0.3, -0.2]) * T[:, None]
    g = np.array([x, y, yaw])
    moved = geometry.compose(np.broadcast_to(g, poses.shape), poses)
    a = A.sequence_ade(pred, poses, times, *A.logged_global_trajectory(futures, poses, times))
    b = A.sequence_ade(pred, moved, times, *A.logged_global_trajectory(futures, moved, times))
    for h in (3, 5, 10):
        assert a[f"ade_{h}s"] == pytest.approx(b[f"ade_{h}s"], abs=1e-6)
