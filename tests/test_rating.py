"""The graded rater rule of the synthetic world and the split's power report (docs/synthetic.md, "Rated
trajectories", "Split sizes and power"): ordering properties of the rule on real generated worlds, the spread
and distinctness of the three rated trajectories, and the report / MDE printing on a tiny split."""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest

from mindvla_jax.data.synthetic.frames import generate_sequence
from mindvla_jax.data.synthetic.objects import Furniture
from mindvla_jax.data.synthetic.planner import EGO_FRONT, rollout, route_for
from mindvla_jax.data.synthetic.rating import (DUPLICATE_M, HORIZON_STEPS, KINDS, NUM_RATED, barrier_boxes,
                                               lateral_offset, retime, score_trajectory, to_waypoints)
from mindvla_jax.data.synthetic.render import BARRIER, Boxes, CameraRig
from mindvla_jax.data.synthetic.road import LANE_WIDTH
from mindvla_jax.data.synthetic.scenario import build_scenario
from mindvla_jax.data.synthetic.simulate import sequence_duration, simulate
from mindvla_jax.metrics.rfs import NUM_RATERS

FRAMES, EVERY = 24, 4


@pytest.fixture(scope="module")
def seqs():
    """Two small val sequences (one camera, tiny images), every 4th frame rated, with their worlds."""
    rig = CameraRig(["FRONT"], (16, 16), supersample=1)
    return [generate_sequence(0, "val", i, rig, FRAMES, keep_world=True, rated_every=EVERY) for i in (0, 2)]


def _frame(res, f):
    k = res.steps[f]
    return k, res.log, res.scenario.world, barrier_boxes(Furniture(res.scenario.world).base)


def _moving_frame(res):
    """A rated frame whose good driver covers > 20 m in 5 s, with its good trajectory (re-run from the pool)."""
    from mindvla_jax.data.synthetic.rating import candidate_pool

    for f in sorted(res.alternatives):
        k = res.steps[f]
        pool = dict(candidate_pool(k, res.log, res.scenario.route, res.scenario.ego_params, {},
                                   np.random.default_rng(0)))
        good = pool["good"]
        if np.linalg.norm(good[-1, :2] - good[0, :2]) > 20.0:
            return f, good
    raise AssertionError("no rated frame where the good driver moves")


def _swerve_from(poses, step, offset):
    """``poses`` unchanged up to ``step``, then drifting sideways by ``offset`` over 30 m."""
    out = poses.copy()
    out[step:] = lateral_offset(poses[step:], offset, blend=30.0)
    return out


def test_rated_frames_carry_three_distinct_raters_best_first(seqs):
    n = 0
    for res in seqs:
        assert sorted(res.alternatives) == list(range(0, FRAMES, EVERY))
        for f, alts in res.alternatives.items():
            assert len(alts) == NUM_RATED == NUM_RATERS
            assert all(a.kind in KINDS for a in alts)
            scores = [a.score for a in alts]
            assert scores == sorted(scores, reverse=True) and all(0.0 <= s <= 10.0 for s in scores)
            wps = [to_waypoints(a.poses, tuple(res.log.ego[res.steps[f], :3])) for a in alts]
            for i in range(3):
                for j in range(i + 1, 3):
                    assert np.abs(wps[i] - wps[j]).max() > DUPLICATE_M, (f, alts[i].kind, alts[j].kind)
            n += 1
    assert n == 2 * FRAMES // EVERY


def test_scores_span_the_range(seqs):
    scores = np.array([a.score for res in seqs for alts in res.alternatives.values() for a in alts])
    bins = np.histogram(scores, bins=10, range=(0.0, 10.0))[0]
    assert scores.min() < 3.0 and scores.max() > 9.0
    assert (bins > 0).sum() >= 5, bins
    # graded, not three fixed bands: the middle of the range is populated
    assert ((scores > 3.5) & (scores < 8.5)).mean() > 0.2


def test_a_violation_scores_below_the_clean_run(seqs):
    res = seqs[0]
    f, good = _moving_frame(res)
    k, log, world, barriers = _frame(res, f)
    clean, why = score_trajectory(good, good, k, log, world, barriers)
    assert why == "ok" and clean >= 9.0
    over, why = score_trajectory(_swerve_from(good, 0, -1.5 * LANE_WIDTH), good, k, log, world, barriers)
    assert why in ("lane_departure", "collision", "wrong_route") and over < clean - 3.0
    fast, why = score_trajectory(retime(good, 1.4), good, k, log, world, barriers)
    assert fast < clean


def test_a_later_violation_scores_more_than_an_earlier_one(seqs):
    res = seqs[0]
    f, good = _moving_frame(res)
    k, log, world, barriers = _frame(res, f)
    early, why_e = score_trajectory(_swerve_from(good, 10, -LANE_WIDTH), good, k, log, world, barriers)
    late, why_l = score_trajectory(_swerve_from(good, 60, -LANE_WIDTH), good, k, log, world, barriers)
    assert why_e == why_l and why_e in ("lane_departure", "collision") and late > early
    # a barrier on the path: hit at ~1 s scores below hit at ~4 s, both at most 3
    hits = []
    for step in (20, 80):
        x, y, yaw = good[step]
        b = Boxes(np.array([[x + 3.0 * np.cos(yaw), y + 3.0 * np.sin(yaw), 0.5]]), np.array([yaw]),
                  np.array([[0.3, 0.3, 0.5]]), np.zeros((1, 3), np.float32), np.array([BARRIER]), np.zeros(1),
                  np.zeros(1, np.int64))
        hits.append(score_trajectory(good, good, k, log, world, b))
    assert hits[0][1] == hits[1][1] == "collision"
    assert hits[0][0] < hits[1][0] <= 3.0


def test_the_wrong_branch_scores_low():
    """At a junction 5-20 m ahead that the ego drives through within 5 s, the planner taking another option
    than the route's scores <= 3."""
    for seed in range(20):
        sc = build_scenario(np.random.default_rng([seed, 1, 0, 0]), "intersection", sequence_duration(80))
        log = simulate(sc)
        world = sc.world
        it = world.intersections[0]
        front = log.ego[:, 5] + EGO_FRONT
        ks = np.flatnonzero((front > it.s_entry - 20.0) & (front < it.s_entry - 5.0) & (log.ego[:, 3] > 3.0))
        ks = ks[ks + HORIZON_STEPS < log.steps]
        ks = ks[front[ks + HORIZON_STEPS] > it.s_exit + 5.0]      # the logged ego is through the box in 5 s
        if not len(ks):
            continue
        k = int(ks[0])
        run = lambda r: rollout(log.ego_states[k], r, k * log.dt, HORIZON_STEPS, lambda j: log.snapshot(k + j),
                                sc.ego_params, log.dt)[:, :3]
        good = run(sc.route)
        barriers = barrier_boxes(Furniture(world).base)
        scores = []
        for o in it.options:
            if o != it.choice:
                scores.append(score_trajectory(run(route_for(world, world.branch(it, o), branch_at=it)), good, k,
                                               log, world, barriers))
        assert scores and all(why in ("wrong_route", "collision", "red_light") and sc <= 3.0 for sc, why in scores), scores
        assert any(why == "wrong_route" for _, why in scores)
        return
    raise AssertionError("no intersection sequence with the ego 5-20 m before a box in 20 seeds")


TINY = dict(sequences=2, frames=12, rated_every=4)


@pytest.fixture(scope="module")
def tiny_val(tmp_path_factory):
    """A tiny val split (2 sequences x 12 frames, every 4th rated) under ROOT/seed0, and its stats."""
    from mindvla_jax.data.synthetic.generate import generate

    root = tmp_path_factory.mktemp("bp")
    stats = generate(root / "seed0", sequences=TINY["sequences"], split="val", cameras=["FRONT"], image_size=(16, 16),
                     frames_per_sequence=TINY["frames"], sequences_per_shard=1, workers=1, supersample=1,
                     rated_every=TINY["rated_every"])
    return root, stats


def test_report_prints_the_histogram_and_the_power(tiny_val, tmp_path, capsys):
    from mindvla_jax.commands.data import cli
    from mindvla_jax.data.synthetic.report import format_report

    _, stats = tiny_val
    rep = stats["report"]
    h = rep["rater_histogram"]
    assert sum(h["all"]) == 3 * rep["rated_frames"] == 3 * 6 and set(h["rank"]) == {"best", "second", "third"}
    pw = rep["power"]
    assert pw["sequences"] == 2 and pw["rated_frames"] == 6
    assert pw["paired"]["mde"] == pytest.approx(2.801585 * pw["paired"]["se"], rel=1e-4)
    assert np.isfinite(pw["cv"]["value"]) and pw["cv"]["half_width"] >= 0.0
    text = format_report(rep)
    assert "MDE" in text and "rater score histogram" in text
    assert stats["rated_every"] == 4 and stats["cpu_seconds_per_sequence"] > 0
    # the CLI prints the same block
    assert cli(["synth", "--out", str(tmp_path / "cli"), "--split", "val", "--sequences", "1", "--frames", "8",
                "--rated-every", "4", "--cameras", "FRONT", "--image-size", "16x16", "--workers", "1",
                "--supersample", "1", "--report"]) == 0
    out = capsys.readouterr().out
    assert "MDE" in out and "rater score histogram" in out
    assert json.loads((tmp_path / "cli" / "val" / "stats.json").read_text())["rated_frames"] == 2


def test_benchmark_power_reads_the_shards_like_a_user(tiny_val):
    """experiments/benchmark_power.py reads the shards with the project's reader; on the same split its numbers
    equal the generator's report (which works from its in-memory arrays)."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "benchmark_power.py"
    spec = importlib.util.spec_from_file_location("benchmark_power", path)
    bp = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(bp)
    tmp_path, stats = tiny_val
    frames = bp.read_split(tmp_path / "seed0", "val")
    assert len(frames["sequence"]) == 24 and len(set(frames["sequence"].tolist())) == 2
    from mindvla_jax.data.synthetic.report import benchmark_power

    pw = benchmark_power(frames["sequence"], frames["cluster"], frames["past"], frames["rater_xy"],
                         frames["rater_scores"])
    ref = stats["report"]["power"]
    for key in ("cv", "cv_faster", "paired"):
        assert pw[key]["value"] == pytest.approx(ref[key]["value"], abs=1e-4)
    # the script end to end on two tiny seeds, the first reused from the cache above
    out = tmp_path / "bp.json"
    assert bp.main(["--root", str(tmp_path), "--sequences", "2", "--frames", "12", "--rated-every", "4",
                    "--cameras", "FRONT", "--image-size", "16x16", "--supersample", "1", "--workers", "1",
                    "--replicates", "200",
                    "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert set(res["seeds"]) == {"0", "1"} and "mde" in res["seeds"]["1"]["paired"]
    assert res["seed_difference"] == pytest.approx(res["seeds"]["0"]["cv"]["value"] - res["seeds"]["1"]["cv"]["value"])
