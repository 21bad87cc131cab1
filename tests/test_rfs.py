"""The official Rater Feedback Score on hand-computed frames, against a loop-by-loop reference, and numpy vs
jitted JAX."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mindvla_jax.metrics.rfs import (dataset_rfs, pad_rater_batch, pad_raters, rater_feedback_score,
                                     rater_headings, threshold_scale)

T = np.arange(1, 21) * 0.25          # waypoint times, 0.25 s ... 5 s
I3, I5 = 11, 19                       # 3 s and 5 s waypoints


def straight(speed=8.0):
    """[20, 2] constant-speed drive along x."""
    return np.stack([speed * T, np.zeros(20)], -1)


def rfs1(pred, raters, scores, speed, probs=None):
    """One frame: pred [K, 20, 2] or [20, 2], raters [R, 20, 2], scores [R]."""
    pred = np.asarray(pred, np.float64)
    if pred.ndim == 2:
        pred = pred[None]
    probs = np.ones(len(pred)) / len(pred) if probs is None else np.asarray(probs)
    out = rater_feedback_score(pred[None], probs[None], np.asarray(raters)[None], np.asarray(scores)[None],
                               np.asarray([speed], np.float64))
    return {k: v[0] for k, v in out.items()}


def shifted(traj, d3=(0.0, 0.0), d5=(0.0, 0.0)):
    out = np.array(traj, np.float64)
    out[I3] += d3
    out[I5] += d5
    return out


# ------------------------------------------------------------------------------------------ hand-computed
def test_exact_copy_of_best_rater_scores_its_rating():
    a, b = straight(8.0), straight(4.0)
    r = rfs1(a, [a, b, b], [9.0, 5.0, 5.0], speed=8.0)
    assert r["rfs"] == pytest.approx(9.0) and r["in_trust_region"] and r["valid"]
    assert r["score_3s"] == pytest.approx(9.0) and r["score_5s"] == pytest.approx(9.0)


def test_inside_region_at_both_horizons_keeps_the_rating():
    # v = 0: scale 0.5, lateral thresholds 0.5 / 0.9 m, longitudinal 2.0 / 3.6 m.
    a = straight(8.0)
    pred = shifted(a, d3=(1.9, 0.0), d5=(0.0, -0.85))
    r = rfs1(pred, [a] * 3, [7.0] * 3, speed=0.0)
    assert r["in_trust_region"] and r["rfs"] == pytest.approx(7.0)
    np.testing.assert_allclose(r["normalized_distance"][0, 0], [1.9 / 2.0, 0.85 / 0.9])


def test_outside_with_decay_above_the_floor():
    # v = 11: thresholds lateral 1.0 / 1.8, longitudinal 4.0 / 7.2. nd_3s = 1.2 (lateral), nd_5s = 0.5.
    a = straight(10.0)
    pred = shifted(a, d3=(0.0, 1.2), d5=(3.6, 0.0))
    r = rfs1(pred, [a] * 3, [10.0] * 3, speed=11.0)
    expected = (10.0 * 0.1 ** 0.2 + 10.0) / 2          # 8.1548
    assert not r["in_trust_region"]
    assert r["score_3s"] == pytest.approx(10.0 * 0.1 ** 0.2) and r["score_5s"] == pytest.approx(10.0)
    assert r["rfs"] == pytest.approx(expected) and expected == pytest.approx(8.15479, abs=1e-5)


def test_floor_of_four_outside():
    # nd_3s = 1.5, nd_5s = 2.0 -> (10 * 0.1**0.5 + 10 * 0.1) / 2 = 2.08 -> floored to 4.
    a = straight(10.0)
    pred = shifted(a, d3=(0.0, -1.5), d5=(0.0, 3.6))
    r = rfs1(pred, [a] * 3, [10.0] * 3, speed=11.0)
    assert r["score_raw"] == pytest.approx((10 * 0.1 ** 0.5 + 1.0) / 2)
    assert not r["in_trust_region"] and r["rfs"] == pytest.approx(4.0)


def test_low_rated_rater_matched_inside_has_no_floor():
    a = straight(6.0)
    r = rfs1(a, [a] * 3, [2.0] * 3, speed=5.0)
    assert r["in_trust_region"] and r["rfs"] == pytest.approx(2.0)
    far = shifted(a, d3=(0, 20.0), d5=(0, 20.0))
    assert rfs1(far, [a] * 3, [2.0] * 3, speed=5.0)["rfs"] == pytest.approx(4.0)


def test_trust_region_needs_one_rater_at_both_horizons():
    # Inside rater A at 3 s only and inside rater B at 5 s only: not in the trust region, though both
    # per-horizon maxima are the full rating.
    a = straight(8.0)
    b = shifted(a, d3=(0, 5.0), d5=(0, 0.0))
    b[I5] += (0, 5.0)
    pred = a.copy()
    pred[I5] = b[I5]
    r = rfs1(pred, [a, b, b], [8.0, 8.0, 8.0], speed=11.0)
    assert r["score_3s"] == pytest.approx(8.0) and r["score_5s"] == pytest.approx(8.0)
    assert not r["in_trust_region"] and r["rfs"] == pytest.approx(8.0)
    # the per-horizon max may come from different raters: rater 0 gives 8 at 3 s, rater 1 gives 8 at 5 s
    assert r["per_rater_score"][0, 0] < 8.0 and r["per_rater_score"][1, 0] < 8.0


@pytest.mark.parametrize("speed,scale", [(0.0, 0.5), (1.4, 0.5), (6.2, 0.75), (11.0, 1.0), (25.0, 1.0)])
def test_speed_scaling_of_thresholds(speed, scale):
    assert 0.5 + 0.5 * (6.2 - 1.4) / 9.6 == pytest.approx(0.75)
    assert float(threshold_scale(speed)) == pytest.approx(scale)
    a = straight(8.0)
    r = rfs1(a, [a] * 3, [10.0] * 3, speed=speed)
    np.testing.assert_allclose(r["lat_threshold"], scale * np.array([1.0, 1.8]))
    np.testing.assert_allclose(r["lng_threshold"], 4 * scale * np.array([1.0, 1.8]))
    # a 0.8 m lateral offset at both horizons: inside only once the 3 s lateral threshold exceeds 0.8 m
    pred = shifted(a, d3=(0, 0.8), d5=(0, 0.8))
    assert bool(rfs1(pred, [a] * 3, [10.0] * 3, speed=speed)["in_trust_region"]) == (scale > 0.8)


def test_zero_length_steps_inherit_the_previous_heading():
    steps = np.array([[0, 0], [0, 1], [0, 0], [2, 0], [0, 0]], np.float64)
    heads = rater_headings(np.cumsum(steps, 0))
    np.testing.assert_allclose(heads, [[1, 0], [0, 1], [0, 1], [1, 0], [1, 0]])

    # A rater driving at 45 deg that stops after 2 s: its 3 s / 5 s axes stay at 45 deg.
    d = np.array([1.0, 1.0]) / math.sqrt(2)
    rater = np.array([min(t, 2.0) * 4.0 * d for t in T])
    along = shifted(rater, d3=2.0 * d, d5=2.0 * d)          # 2 m longitudinal: inside (threshold 4 m)
    r = rfs1(along, [rater] * 3, [9.0] * 3, speed=11.0)
    assert r["in_trust_region"] and r["rfs"] == pytest.approx(9.0)
    # with an x-axis heading the same offset would be 1.41 m lateral: outside. Check the metric sees it:
    across = shifted(rater, d3=2.0 * np.array([-d[1], d[0]]), d5=(0, 0))
    assert not rfs1(across, [rater] * 3, [9.0] * 3, speed=11.0)["in_trust_region"]


def test_standing_rater_uses_the_forward_axis():
    rater = np.zeros((20, 2))
    ok = shifted(rater, d3=(3.0, 0.5), d5=(3.0, -0.5))      # v=11: lng thr 4 / 7.2, lat 1 / 1.8
    bad = shifted(rater, d3=(0.5, 3.0), d5=(0.0, 0.0))
    assert rfs1(ok, [rater] * 3, [10.0] * 3, speed=11.0)["in_trust_region"]
    assert not rfs1(bad, [rater] * 3, [10.0] * 3, speed=11.0)["in_trust_region"]


def test_two_predictions_are_weighted_by_probability():
    a = straight(8.0)
    far = shifted(a, d3=(0, 30.0), d5=(0, 30.0))
    r = rfs1(np.stack([a, far]), [a] * 3, [10.0] * 3, speed=8.0, probs=[0.7, 0.3])
    np.testing.assert_allclose(r["score"], [10.0, 4.0])
    assert list(r["in_trust_region"]) == [True, False]
    assert r["rfs"] == pytest.approx(0.7 * 10 + 0.3 * 4)


def test_frames_without_rating_are_invalid_and_absent_raters_ignored():
    a, other = straight(8.0), straight(2.0)
    r = rfs1(a, [a] * 3, [-1.0, 10.0, 10.0], speed=8.0)
    assert not r["valid"] and r["rfs"] == 0.0 and not r["in_trust_region"]
    # the pipeline pads with score -1: a copy of the padded trajectory must not count as inside
    r = rfs1(other, [a, other, other], [10.0, -1.0, -1.0], speed=8.0)
    assert r["valid"] and not r["in_trust_region"] and r["rfs"] == pytest.approx(4.0)
    assert r["per_rater_score"][1, 0] == -np.inf and r["matched_rater"][0] == 0


def test_matched_rater_prefers_score_then_closeness():
    a = straight(8.0)
    near = shifted(a, d3=(0, 0.1), d5=(0, 0.1))
    nearer = shifted(a, d3=(0, 0.05), d5=(0, 0.05))
    r = rfs1(a, [near, nearer, straight(3.0)], [8.0, 8.0, 10.0], speed=11.0)
    assert r["matched_rater"][0] == 1                      # tie at 8 -> the closer rater
    r = rfs1(a, [near, straight(3.0), a], [9.0, 10.0, 6.0], speed=11.0)
    assert r["matched_rater"][0] == 0


def test_pad_raters_truncates_and_repeats():
    r20 = [straight(1.0 + i) for i in range(4)]
    xy, s = pad_raters(r20, [1, 2, 3, 4])
    assert xy.shape == (3, 20, 2) and list(s) == [1, 2, 3]
    np.testing.assert_array_equal(xy, np.stack(r20[:3]))

    long = np.stack([np.arange(25.0), np.zeros(25)], -1)
    short = np.stack([np.arange(18.0), np.ones(18)], -1)
    xy, s = pad_raters([long, short], [7.0, 5.0])
    np.testing.assert_array_equal(xy[0], long[:20])
    np.testing.assert_array_equal(xy[1, :18], short)
    np.testing.assert_array_equal(xy[1, 18:], [[17.0, 1.0], [17.0, 1.0]])
    np.testing.assert_array_equal(xy[2], xy[1])
    assert list(s) == [7.0, 5.0, 5.0]

    xy, s = pad_raters([], [])
    assert list(s) == [-1, -1, -1]
    bx, bs = pad_rater_batch([[long], [short, long]], [[3.0], [4.0, 6.0]])
    assert bx.shape == (2, 3, 20, 2) and bs.tolist() == [[3, 3, 3], [4, 6, 6]]
    with pytest.raises(ValueError, match="2 trajectories but 1 scores"):
        pad_raters([long, short], [1.0])


def test_shape_errors_name_the_argument():
    a = straight()[None, None]
    with pytest.raises(ValueError, match="pred_xy must be"):
        rater_feedback_score(a[0], np.ones((1, 1)), a, np.ones((1, 1)), np.ones(1))
    with pytest.raises(ValueError, match="rater_scores must be"):
        rater_feedback_score(a, np.ones((1, 1)), a, np.ones((1, 2)), np.ones(1))
    with pytest.raises(ValueError, match="do not reach"):
        rater_feedback_score(a[:, :, :10], np.ones((1, 1)), a[:, :, :10], np.ones((1, 1)), np.ones(1))


# ----------------------------------------------------------------------------- reference and namespaces
def _reference_rfs(pred, probs, raters, scores, speed):
    """A literal, loop-by-loop reading of DESIGN.md section 5 for one frame (independent of the vectorised
    implementation)."""
    if scores[0] < 0:
        return 0.0
    s = min(max(0.5 + 0.5 * (speed - 1.4) / 9.6, 0.5), 1.0)
    lat_thr = [s * 1.0, s * 1.8]
    lng_thr = [4 * x for x in lat_thr]
    total = 0.0
    for p, prob in zip(pred, probs):
        best = [-math.inf, -math.inf]
        inside = False
        for traj, score in zip(raters, scores):
            if score < 0:
                continue
            heading = (1.0, 0.0)
            heads = []
            prev = (0.0, 0.0)
            for pt in traj:
                step = (pt[0] - prev[0], pt[1] - prev[1])
                if step != (0.0, 0.0):
                    n = math.hypot(*step)
                    heading = (step[0] / n, step[1] / n)
                heads.append(heading)
                prev = (pt[0], pt[1])
            nds = []
            for j, idx in enumerate((I3, I5)):
                fx, fy = heads[idx]
                dx, dy = p[idx][0] - traj[idx][0], p[idx][1] - traj[idx][1]
                lng, lat = abs(dx * fx + dy * fy), abs(-dx * fy + dy * fx)
                nd = max(lng / lng_thr[j], lat / lat_thr[j])
                nds.append(nd)
                best[j] = max(best[j], score * 0.1 ** max(nd - 1.0, 0.0))
            inside |= all(nd <= 1.0 for nd in nds)
        sc = (best[0] + best[1]) / 2
        total += prob * (sc if inside else max(4.0, sc))
    return total


def _random_frames(seed, b=16, k=2):
    rng = np.random.default_rng(seed)
    base = np.cumsum(rng.normal([1.5, 0.0], 0.6, (b, 1, 20, 2)), axis=2)
    raters = base + np.cumsum(rng.normal(0, 0.25, (b, 3, 20, 2)), axis=2)
    stop = rng.random((b, 3, 20)) < 0.2                     # some zero-length steps
    steps = np.diff(np.concatenate([np.zeros((b, 3, 1, 2)), raters], 2), axis=2)
    raters = np.cumsum(np.where(stop[..., None], 0.0, steps), axis=2)
    pred = base + np.cumsum(rng.normal(0, 0.3, (b, k, 20, 2)), axis=2)
    probs = rng.dirichlet(np.ones(k), b)
    scores = rng.integers(0, 11, (b, 3)).astype(np.float64)
    scores[rng.random((b, 3)) < 0.15] = -1.0
    speed = rng.uniform(0, 14, b)
    return pred, probs, raters, scores, speed


def test_matches_loop_reference_on_random_frames():
    pred, probs, raters, scores, speed = _random_frames(1, b=48)
    out = rater_feedback_score(pred, probs, raters, scores, speed)
    ref = [_reference_rfs(pred[i], probs[i], raters[i], scores[i], speed[i]) for i in range(len(pred))]
    np.testing.assert_allclose(out["rfs"], ref, rtol=1e-12, atol=1e-12)
    tr = out["in_trust_region"]
    assert 0 < tr.mean() < 1 and not out["valid"].all()    # the sample exercises both branches


def test_numpy_and_jitted_jax_agree():
    pred, probs, raters, scores, speed = _random_frames(2)
    ref = rater_feedback_score(pred, probs, raters, scores, speed)
    assert all(isinstance(v, np.ndarray) for v in ref.values())
    fn = jax.jit(rater_feedback_score)
    out = fn(*(jnp.asarray(x, jnp.float32) for x in (pred, probs, raters, scores, speed)))
    assert isinstance(out["rfs"], jax.Array)
    np.testing.assert_allclose(np.asarray(out["rfs"]), ref["rfs"], rtol=2e-5, atol=2e-5)
    np.testing.assert_array_equal(np.asarray(out["in_trust_region"]), ref["in_trust_region"])
    np.testing.assert_array_equal(np.asarray(out["matched_rater"]), ref["matched_rater"])
    np.testing.assert_allclose(np.asarray(out["score_3s"]), ref["score_3s"], rtol=2e-5, atol=2e-5)


@settings(max_examples=40, deadline=None)
@given(theta=st.floats(-math.pi, math.pi), seed=st.integers(0, 2 ** 16))
def test_rfs_is_invariant_to_rotating_the_whole_frame(theta, seed):
    # Only while no rater starts standing still (the (1, 0) default heading is tied to the ego frame).
    pred, probs, raters, scores, speed = _random_frames(seed, b=4)
    raters[..., 0, :] = raters[..., 0, :] + np.array([0.5, 0.0])
    c, s = math.cos(theta), math.sin(theta)
    rot = lambda x: x @ np.array([[c, s], [-s, c]])
    a = rater_feedback_score(pred, probs, raters, scores, speed)["rfs"]
    b = rater_feedback_score(rot(pred), probs, rot(raters), scores, speed)["rfs"]
    np.testing.assert_allclose(a, b, atol=1e-9)


# ----------------------------------------------------------------------------------------- data set level
def test_dataset_rfs_averages_clusters_then_frames():
    rfs = np.array([10.0, 6.0, 4.0, 9.0])
    valid = np.array([True, True, True, False])
    out = dataset_rfs(rfs, np.array(["turn", "turn", "stop", "stop"]), valid,
                      in_trust_region=np.array([[True], [False], [True], [True]]))
    assert out["per_cluster"] == {"stop": 4.0, "turn": 8.0}
    assert out["rfs"] == pytest.approx(6.0) and out["rfs_frame_mean"] == pytest.approx(20 / 3)
    assert out["trust_region_rate"] == pytest.approx(2 / 3) and out["num_frames"] == 3
    assert dataset_rfs(rfs)["rfs"] == pytest.approx(rfs.mean())


def test_frames_without_a_cluster_are_not_pooled_into_one():
    rfs = np.array([10.0, 6.0, 4.0, 0.0, 2.0])
    clusters = np.array(["turn", "turn", "stop", "", None], dtype=object)
    out = dataset_rfs(rfs, clusters)
    # pooled, "" and None would be a third cluster (mean 1) and the cluster mean would read (8 + 4 + 1) / 3
    assert out["per_cluster"] == {"stop": 4.0, "turn": 8.0} and out["rfs"] == pytest.approx(6.0)
    assert out["rfs_frame_mean"] == pytest.approx(22 / 5) and out["num_unclustered"] == 2
    assert math.isnan(dataset_rfs(rfs, np.array([""] * 5))["rfs"])
    assert dataset_rfs(rfs, np.array([""] * 5))["rfs_frame_mean"] == pytest.approx(22 / 5)
