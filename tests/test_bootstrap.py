"""The bootstrap over sequences: nominal coverage on a simulated metric, zero-width self comparison,
stratification by cluster, and the vectorised ratio statistics."""

import numpy as np
import pytest

from mindvla_jax.metrics import bootstrap as B


def _simulated(rng, n_seq=40, frames=20, sigma_seq=0.6, sigma_frame=1.0, clusters=4):
    """A metric with a known mean (5.0): a random effect per sequence plus frame noise."""
    seq = np.repeat(np.arange(n_seq), frames)
    cl = np.asarray([f"c{s % clusters}" for s in seq], dtype=object)
    values = 5.0 + rng.normal(0, sigma_seq, n_seq)[seq] + rng.normal(0, sigma_frame, seq.size)
    return seq, cl, values


def test_interval_covers_the_truth_at_about_the_nominal_rate():
    rng = np.random.default_rng(0)
    hits = []
    for trial in range(200):
        seq, cl, v = _simulated(rng)
        r = B.Resampler.make(seq, cl, replicates=400, seed=trial)
        ci = B.interval(*r.mean(v))
        hits.append(ci["lo"] <= 5.0 <= ci["hi"])
    # 200 trials: a 95 % interval covers 190 +- 6 times; percentile intervals run slightly narrow
    assert 0.88 <= np.mean(hits) <= 0.99, np.mean(hits)


def test_half_width_scales_like_the_between_sequence_spread():
    rng = np.random.default_rng(1)
    seq, cl, v = _simulated(rng, n_seq=100, frames=10, sigma_seq=1.0, sigma_frame=0.0)
    ci = B.interval(*B.Resampler.make(seq, None, replicates=2000).mean(v))
    # se of a mean of 100 sequence effects of sd 1 is 0.1: the half-width is about 1.96 * 0.1
    assert 0.15 < ci["half_width"] < 0.25, ci


def test_a_run_compared_with_itself_has_zero_difference_and_zero_width():
    rng = np.random.default_rng(2)
    seq, cl, v = _simulated(rng)
    r = B.Resampler.make(seq, cl, replicates=500)
    d = B.paired(r, r.cluster_mean(v, cl), r.cluster_mean(v.copy(), cl))
    assert d["value"] == 0.0 and d["lo"] == 0.0 and d["hi"] == 0.0 and d["half_width"] == 0.0 and d["mde"] == 0.0


def test_paired_difference_is_tighter_than_either_interval():
    rng = np.random.default_rng(3)
    seq, cl, v = _simulated(rng, sigma_seq=1.0)
    w = v + 0.1 + rng.normal(0, 0.05, v.size)          # the same frames, a small shift
    r = B.Resampler.make(seq, cl, replicates=1000)
    d = B.paired(r, r.mean(w), r.mean(v))
    assert d["lo"] > 0.0 and d["half_width"] < 0.2 * B.interval(*r.mean(v))["half_width"]


def test_strata_keep_their_size_and_a_single_sequence_cluster_adds_no_variance():
    seq = np.repeat(np.arange(5), 3)
    cl = np.asarray(["a"] * 12 + ["b"] * 3, dtype=object)          # 4 sequences in a, 1 in b
    r = B.Resampler.make(seq, cl, replicates=300)
    assert r.singleton_strata == 1
    np.testing.assert_array_equal(r.weights[:, :4].sum(1), 4.0)
    np.testing.assert_array_equal(r.weights[:, 4], 1.0)


def test_cluster_mean_matches_dataset_rfs_and_masks_unclustered_frames():
    from mindvla_jax.metrics.rfs import dataset_rfs
    rng = np.random.default_rng(4)
    seq, cl, v = _simulated(rng, n_seq=12, clusters=3)
    cl[:20] = ""                                                    # sequence 0 has no cluster
    point, _ = B.Resampler.make(seq, cl, replicates=10).cluster_mean(v, cl)
    assert point == pytest.approx(dataset_rfs(v, cl)["rfs"])


def test_ratio_statistic_is_recomputed_from_summed_counts():
    seq = np.repeat(np.arange(6), 4)
    counts = np.stack([np.arange(24) % 3, np.ones(24)], -1)        # matches, totals
    r = B.Resampler.make(seq, replicates=50)
    point, reps = r.ratio(lambda t: t[0] / t[1], counts)
    assert point == pytest.approx(counts[:, 0].sum() / 24)
    w = r.weights[7][seq]
    assert reps[7] == pytest.approx((w * counts[:, 0]).sum() / (w * counts[:, 1]).sum())


def test_errors_name_the_problem():
    with pytest.raises(ValueError, match="NaN"):
        B.Resampler.make([0, 0, 1]).mean(np.array([1.0, np.nan, 2.0]))
    with pytest.raises(ValueError, match="clusters"):
        B.Resampler.make([0, 0], ["a", "b"])
    with pytest.raises(ValueError, match="frame 1"):
        B.same_frames(["x", "y"], ["x", "z"])
