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


# --------------------------------------------------------------------------- over seeds (experiments/study.py)
def _seeded_runs(rng, k, sigma_seed, effect=0.0, n_seq=30, frames=10):
    """K training seeds of one run on the same frames: a shared frame difficulty, a per-seed offset of sd
    ``sigma_seed`` (training noise), frame noise; the truth (the mean over seeds and worlds) is 5 + effect."""
    seq = np.repeat(np.arange(n_seq), frames)
    difficulty = rng.normal(0, 0.6, n_seq)[seq] + rng.normal(0, 0.5, seq.size)
    return seq, [5.0 + effect + difficulty + rng.normal(0, sigma_seed) + rng.normal(0, 0.3, seq.size)
                 for _ in range(k)]


@pytest.mark.parametrize("sigma_seed", [0.4, 0.05])
def test_over_seeds_covers_the_truth_with_three_seeds(sigma_seed):
    # 0.4: training noise larger than the frames' spread, where the sequence bootstrap alone covers far too
    # rarely; 0.05: the frames dominate. The t interval at K - 1 degrees of freedom covers at least the
    # nominal rate in both (Satterthwaite's degrees of freedom covered 0.89 in the first).
    rng = np.random.default_rng(5)
    hits, naive = [], []
    for trial in range(200):
        seq, runs = _seeded_runs(rng, 3, sigma_seed=sigma_seed)
        r = B.Resampler.make(seq, None, replicates=300, seed=trial)
        pr = [r.mean(v) for v in runs]
        ci = B.over_seeds([p for p, _ in pr], np.stack([x for _, x in pr]))
        hits.append(ci["lo"] <= 5.0 <= ci["hi"])
        only_frames = B.interval(float(np.mean([p for p, _ in pr])), np.stack([x for _, x in pr]).mean(0))
        naive.append(only_frames["lo"] <= 5.0 <= only_frames["hi"])
    assert np.mean(hits) >= 0.93, np.mean(hits)
    if sigma_seed > 0.1:
        assert np.mean(naive) < 0.8, np.mean(naive)


def test_over_seeds_of_a_run_against_itself_is_exactly_zero():
    rng = np.random.default_rng(6)
    seq, runs = _seeded_runs(rng, 3, sigma_seed=0.3)
    r = B.Resampler.make(seq, None, replicates=200)
    pr = [r.mean(v) for v in runs]
    d = B.over_seeds([p - p for p, _ in pr], np.stack([x - x for _, x in pr]))
    assert d["value"] == 0.0 and d["lo"] == 0.0 and d["hi"] == 0.0 and d["mde"] == 0.0 and d["seeds"] == 3


def test_over_seeds_with_one_seed_is_the_sequence_interval_and_more_seeds_narrow_it():
    rng = np.random.default_rng(7)
    seq, runs = _seeded_runs(rng, 8, sigma_seed=0.5)
    r = B.Resampler.make(seq, None, replicates=500)
    pr = [r.mean(v) for v in runs]
    one = B.over_seeds([pr[0][0]], pr[0][1][None])
    ref = B.interval(*pr[0])
    assert one["lo"] == ref["lo"] and one["hi"] == ref["hi"] and np.isnan(one["sd_seeds"])
    three = B.over_seeds([p for p, _ in pr[:3]], np.stack([x for _, x in pr[:3]]))
    eight = B.over_seeds([p for p, _ in pr], np.stack([x for _, x in pr]))
    assert eight["half_width"] < three["half_width"] and three["df"] == 2 and eight["df"] == 7
    assert three["per_seed"] == [float(p) for p, _ in pr[:3]]
    with pytest.raises(ValueError, match="reps must be"):
        B.over_seeds([1.0, 2.0], np.zeros((3, 10)))
