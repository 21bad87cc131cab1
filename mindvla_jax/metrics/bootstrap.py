"""Bootstrap intervals over driving sequences, cluster-aware, and paired differences on the same frames.

Why over sequences: the frames of one sequence share a road, a driver and its traffic, so they are not
independent samples; resampling frames would make intervals several times too narrow. The unit of
resampling is the sequence.

Why stratified by cluster: the leaderboard's RFS is the mean over scenario clusters of the per-cluster means
(:func:`mindvla_jax.metrics.rfs.dataset_rfs`). Its sampling distribution keeps the cluster composition fixed,
so each replicate draws, within every cluster, as many sequences as that cluster has, with replacement. A
cluster with one sequence contributes no variance (nothing to resample); :attr:`Resampler.singleton_strata`
counts them so a report can say so.

How: every statistic here is a ratio of sums over frames (a mean over a frame set, a cluster mean, corpus
BLEU's n-gram counts). A replicate is a vector of sequence counts ``w [n_seq]``; the sum of a per-frame
quantity under that replicate is ``w @ per_sequence_sums``. All replicates at once are one matrix product
``W [R, n_seq] @ S [n_seq]``, so a thousand replicates of every metric cost milliseconds.

Paired differences: two runs scored on the same frames use the same ``W``, and the replicate difference is
the difference of the two replicate statistics. A run compared with itself therefore has a difference of
exactly zero in every replicate, an interval of zero width.

Intervals are percentile intervals (2.5 %, 97.5 % for 95 %). The minimum detectable effect of a paired
comparison at 95 % confidence and 80 % power is ``(z_0.975 + z_0.8) * se = 2.80 * se``, with ``se`` the
replicate standard deviation of the difference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

DEFAULT_REPLICATES = 2000
MDE_Z = 1.959964 + 0.841621      # two-sided 95 % confidence, 80 % power


@dataclass(frozen=True)
class Resampler:
    """Replicate weights for a fixed set of frames: ``seq_index [F]`` maps frames to sequences, ``weights
    [R, S]`` holds each replicate's count of every sequence (stratified by cluster)."""

    seq_index: np.ndarray
    sequences: tuple
    strata: np.ndarray          # [S] cluster code of each sequence
    weights: np.ndarray         # [R, S]
    singleton_strata: int

    @classmethod
    def make(cls, sequence_ids, clusters=None, replicates: int = DEFAULT_REPLICATES, seed: int = 0) -> "Resampler":
        seq = np.asarray(sequence_ids).reshape(-1)
        if seq.size == 0:
            raise ValueError("bootstrap: no frames")
        names, seq_index = np.unique(seq.astype(str), return_inverse=True)
        n = len(names)
        if clusters is None:
            strata = np.zeros(n, np.int64)
        else:
            cl = np.asarray(clusters, dtype=object).reshape(-1)
            if cl.shape != seq.shape:
                raise ValueError(f"bootstrap: clusters has shape {cl.shape}, sequence_ids {seq.shape}")
            per_seq = {}
            for s, c in zip(seq_index.tolist(), cl.tolist()):
                c = "" if c is None else str(c)
                if per_seq.setdefault(s, c) != c:
                    raise ValueError(f"bootstrap: sequence {names[s]!r} has frames in clusters {per_seq[s]!r} and {c!r}")
            _, strata = np.unique(np.asarray([per_seq[s] for s in range(n)], dtype=str), return_inverse=True)
        rng = np.random.default_rng(seed)
        weights = np.zeros((int(replicates), n), np.float64)
        singletons = 0
        for g in np.unique(strata):
            members = np.flatnonzero(strata == g)
            if len(members) == 1:
                singletons += 1
            draw = rng.integers(0, len(members), (int(replicates), len(members)))
            np.add.at(weights, (np.arange(int(replicates))[:, None], members[draw]), 1.0)
        return cls(seq_index, tuple(names.tolist()), strata, weights, singletons)

    @property
    def num_sequences(self) -> int:
        return len(self.sequences)

    def sums(self, values, mask=None) -> np.ndarray:
        """Per-sequence sums ``[S]`` of a per-frame quantity over the frames of ``mask`` (NaN frames must be
        masked out by the caller; a NaN that reaches here is an error, not a silent hole)."""
        v = np.asarray(values, np.float64).reshape(-1)
        if v.shape != self.seq_index.shape:
            raise ValueError(f"bootstrap: values have {v.shape[0]} frames, the resampler {self.seq_index.shape[0]}")
        m = np.ones(v.shape, bool) if mask is None else np.asarray(mask, bool).reshape(-1)
        if np.isnan(v[m]).any():
            raise ValueError("bootstrap: NaN values inside the frame set; mask them out")
        return np.bincount(self.seq_index, weights=np.where(m, v, 0.0), minlength=self.num_sequences)

    def replicate(self, per_seq: np.ndarray) -> np.ndarray:
        """``[R]`` (or ``[R, K]``) replicate totals of per-sequence sums ``[S]`` (or ``[S, K]``)."""
        return self.weights @ per_seq

    def mean(self, values, mask=None) -> tuple[float, np.ndarray]:
        """Point mean over the frame set and its replicates ``[R]`` (NaN where a replicate has no frame)."""
        return self.means({"mean": (values, mask)})["mean"]

    def means(self, items) -> dict:
        """:meth:`mean` of every ``{name: (values, mask)}`` at once: all numerators and denominators go
        through one replicate product (one matrix product instead of two matrix-vector products per metric,
        seconds instead of minutes for every metric of a full split)."""
        names = list(items)
        if not names:
            return {}
        cols = []
        for name in names:
            v, mask = items[name]
            m = np.ones(self.seq_index.shape, bool) if mask is None else np.asarray(mask, bool).reshape(-1)
            cols += [self.sums(v, m), self.sums(np.ones(m.shape), m)]
        per_seq = np.stack(cols, -1)
        totals, reps = per_seq.sum(0), self.replicate(per_seq)
        out = {}
        with np.errstate(invalid="ignore", divide="ignore"):
            for j, name in enumerate(names):
                num, den = totals[2 * j], totals[2 * j + 1]
                out[name] = (float(num / den) if den > 0 else float("nan"), reps[:, 2 * j] / reps[:, 2 * j + 1])
        return out

    def cluster_mean(self, values, clusters, mask=None) -> tuple[float, np.ndarray]:
        """The leaderboard's mean of per-cluster means over the frame set, and its replicates. Frames without
        a cluster (None or "") are left out, as in :func:`mindvla_jax.metrics.rfs.dataset_rfs`."""
        cl = np.asarray(clusters, dtype=object).reshape(-1)
        named = np.asarray([c is not None and c != "" for c in cl.tolist()], bool)
        m = (np.ones(cl.shape, bool) if mask is None else np.asarray(mask, bool).reshape(-1)) & named
        points, reps = [], []
        for c in sorted(set(cl[m].tolist()), key=str):
            p, r = self.mean(values, m & (cl == c))
            points.append(p)
            reps.append(r)
        if not points:
            return float("nan"), np.full(self.weights.shape[0], np.nan)
        return float(np.mean(points)), np.mean(np.stack(reps), axis=0)

    def ratio(self, stat: Callable[[np.ndarray], float], per_frame: np.ndarray, mask=None) -> tuple[float, np.ndarray]:
        """A statistic of summed per-frame count vectors (corpus BLEU: n-gram matches and totals), point and
        replicates. ``per_frame [F, K]``; ``stat`` maps a ``[K]`` total to a number."""
        x = np.asarray(per_frame, np.float64)
        m = np.ones(x.shape[0], bool) if mask is None else np.asarray(mask, bool).reshape(-1)
        per_seq = np.stack([self.sums(x[:, j], m) for j in range(x.shape[1])], -1)
        point = float(stat(per_seq.sum(0)))
        reps = np.asarray([stat(t) for t in self.replicate(per_seq)], np.float64)
        return point, reps


def interval(point: float, reps: np.ndarray, level: float = 0.95) -> dict:
    """``{"value", "lo", "hi", "half_width", "se"}``: a percentile interval of the replicates. Replicates
    without a value (NaN: the frame set was empty in that draw) are dropped; none left gives NaN bounds."""
    r = np.asarray(reps, np.float64)
    r = r[np.isfinite(r)]
    if not r.size or not math.isfinite(point):
        nan = float("nan")
        return {"value": float(point), "lo": nan, "hi": nan, "half_width": nan, "se": nan}
    a = (1.0 - level) / 2.0
    lo, hi = np.quantile(r, [a, 1.0 - a])
    return {"value": float(point), "lo": float(lo), "hi": float(hi), "half_width": float((hi - lo) / 2.0),
            "se": float(r.std(ddof=1)) if r.size > 1 else 0.0}


def mde(se: float) -> float:
    """Minimum detectable effect of a paired comparison (95 % two-sided, 80 % power) given its ``se``."""
    return float(MDE_Z * se)


def paired(resampler: Resampler, a: tuple[float, np.ndarray], b: tuple[float, np.ndarray],
           level: float = 0.95) -> dict:
    """Paired difference ``a - b`` of two statistics computed with the same resampler (same frames, same
    replicate weights): its interval (:func:`interval`) and ``mde``."""
    out = interval(a[0] - b[0], np.asarray(a[1]) - np.asarray(b[1]), level)
    out["mde"] = mde(out["se"]) if math.isfinite(out["se"]) else float("nan")
    return out


def same_frames(names_a: Sequence, names_b: Sequence, what: str = "runs") -> None:
    """A paired comparison is only defined on identical frame lists; name the first difference otherwise."""
    a, b = list(map(str, names_a)), list(map(str, names_b))
    if a == b:
        return
    if len(a) != len(b):
        raise ValueError(f"{what} were evaluated on different frames: {len(a)} vs {len(b)} frames")
    i = next(i for i, (x, y) in enumerate(zip(a, b)) if x != y)
    raise ValueError(f"{what} were evaluated on different frames: frame {i} is {a[i]!r} vs {b[i]!r}")


def over_seeds(points, reps, level: float = 0.95) -> dict:
    """Interval of a statistic averaged over ``K`` training seeds, each scored on the same frames.

    ``points [K]``: the statistic of each seed's run; ``reps [K, R]``: its replicates, drawn with one shared
    resampler (the same sequence draws for every seed), so ``reps.mean(0)`` are the replicates of the
    seed-averaged statistic. Two sources of spread add up:

    * the frames: which sequences the benchmark happens to hold, ``se_sequences`` = the replicate standard
      deviation of the seed average;
    * the training seed: how far another seed's run would land, ``sd_seeds`` = the standard deviation of the
      ``K`` points (on fixed frames only training noise moves them), contributing ``sd_seeds**2 / K``.

    The interval is ``value +- t * se`` with ``se**2 = se_sequences**2 + sd_seeds**2 / K`` and Student's t at
    ``K - 1`` degrees of freedom, the floor of the Welch-Satterthwaite value. Why the floor: with three seeds
    the seed variance is a chi-square with 2 degrees of freedom; when it comes out small by chance the
    Satterthwaite degrees of freedom grow and the t quantile shrinks with it, and a simulation where training
    noise dominates covers the truth 89 % of the time instead of 95 % (tests/test_bootstrap.py). At the floor
    the interval covers at least the nominal rate whichever source dominates; the price is width where the
    frames dominate. Why not a bootstrap over seeds as well: a resample of three seeds has ten distinct values
    and underestimates their variance by a third. With one seed this is :func:`interval` of the sequence
    replicates (no seed variance measured).

    For a paired difference pass ``points_a - points_b`` and ``reps_a - reps_b`` (seed k of one run against
    seed k of the other, same frames, same resampler): a run against itself gives exactly zero, zero width.
    Returns :func:`interval`'s keys plus ``mde`` (95 % two-sided, 80 % power, at the same degrees of
    freedom), ``se_sequences``, ``sd_seeds``, ``df``, ``seeds`` and ``per_seed``.
    """
    from scipy import stats

    p = np.asarray(points, np.float64).reshape(-1)
    r = np.asarray(reps, np.float64)
    if r.ndim != 2 or r.shape[0] != p.shape[0]:
        raise ValueError(f"over_seeds: reps must be [K={p.shape[0]}, R], got {r.shape}")
    k = p.shape[0]
    if k == 0:
        raise ValueError("over_seeds: no seeds")
    base = {"seeds": int(k), "per_seed": [float(x) for x in p]}
    if not np.isfinite(p).all():
        nan = float("nan")
        return {"value": nan, "lo": nan, "hi": nan, "half_width": nan, "se": nan, "mde": nan, "se_sequences": nan,
                "sd_seeds": nan, "df": nan, **base}
    mean_reps = r.mean(0)
    if k == 1:
        out = interval(float(p[0]), mean_reps, level)
        out.update(mde=mde(out["se"]) if math.isfinite(out["se"]) else float("nan"), se_sequences=out["se"],
                   sd_seeds=float("nan"), df=float("inf"), **base)
        return out
    finite = mean_reps[np.isfinite(mean_reps)]
    se_seq = float(finite.std(ddof=1)) if finite.size > 1 else 0.0
    sd_seed = float(p.std(ddof=1))
    seed_var = sd_seed ** 2 / k
    se = math.sqrt(se_seq ** 2 + seed_var)
    df = float(k - 1)
    a = (1.0 - level) / 2.0
    t_ci, t_pow = float(stats.t.ppf(1.0 - a, df)), float(stats.t.ppf(0.8, df))
    value = float(p.mean())
    return {"value": value, "lo": value - t_ci * se, "hi": value + t_ci * se, "half_width": t_ci * se, "se": se,
            "mde": (t_ci + t_pow) * se, "se_sequences": se_seq, "sd_seeds": sd_seed, "df": df, **base}
