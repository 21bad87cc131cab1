"""The full metrics report, the results table, the baselines and the bird's-eye view."""

import json
import math
import re

import numpy as np
import pytest
from PIL import Image

from mindvla_jax.metrics import baselines, bev, report

T = np.arange(1, 21) * 0.25


def _frames(b=8):
    """A consistent straight 8 m/s drive, one frame per second; the past says 0.2 m/s of lateral velocity."""
    past = np.zeros((b, 16, 6))
    past[:, :, 0] = 8.0 * (np.arange(16) - 15) * 0.25
    past[:, :, 2:4] = [8.0, 0.2]
    future = np.repeat(np.stack([8.0 * T, np.zeros(20)], -1)[None], b, 0)
    raters = np.repeat(future[:, None], 3, 1)
    raters[:, 1, :, 1] += 3.0
    scores = np.tile([10.0, 5.0, -1.0], (b, 1))
    scores[0, 0] = -1.0                                   # one unrated frame
    time = np.arange(b, dtype=float)
    return {"pred_xy": baselines.constant_velocity(past), "future_xy": future, "has_future": np.ones(b, bool),
            "rater_xy": raters, "rater_scores": scores, "past_states": past,
            "cluster": np.array(["cruise", "turn"] * (b // 2)),
            "probes": {"late": time >= 4},
            "answer_pred": ["the road ahead is clear"] * b, "answer_ref": ["the road ahead is clear"] * b,
            "intent_pred": np.ones(b, int), "intent_gt": np.array([1, 2, 1, 0] * (b // 4)),
            "sequence_id": np.zeros(b, int), "pose": np.stack([8.0 * time, 0 * time, 0 * time], -1),
            "time": time}


def test_constant_velocity_extrapolates_the_last_state():
    past = np.zeros((1, 16, 6))
    past[0, -1] = [1.0, 2.0, 4.0, -2.0, 9.0, 9.0]
    out = baselines.constant_velocity(past)
    assert out.shape == (1, 20, 2)
    np.testing.assert_allclose(out[0, 0], [2.0, 1.5])            # t = 0.25 s
    np.testing.assert_allclose(out[0, -1], [21.0, -8.0])         # t = 5 s
    with pytest.raises(ValueError, match="past_states"):
        baselines.constant_velocity(np.zeros((16, 6)))


def test_compute_metrics_is_json_and_scores_the_logged_future():
    frames = _frames()
    cv = report.compute_metrics(frames)
    json.dumps(cv, allow_nan=False)
    logged, has = baselines.logged_future(frames["future_xy"], frames["has_future"])
    lf = report.compute_metrics({**frames, "pred_xy": logged})
    assert lf["gt_ade_3s"] == pytest.approx(0.0) and lf["gt_fde_5s"] == pytest.approx(0.0)
    # the logged future is the score-10 rater on every rated frame: inside, RFS 10, matched ADE 0
    assert lf["rfs"] == pytest.approx(10.0) and lf["trust_region_rate"] == pytest.approx(1.0)
    assert lf["matched_ade_5s"] == pytest.approx(0.0) and lf["num_rated"] == 7
    # constant velocity drifts 0.2 m/s sideways: gt FDE at 5 s = 1.0 m, ADE at 3 s = 0.2 * mean(t_1..t_12)
    assert cv["gt_fde_5s"] == pytest.approx(1.0) and cv["gt_ade_3s"] == pytest.approx(0.2 * 1.625)
    assert cv["seq_ade_3s"] == pytest.approx(0.2 * 1.625) and cv["seq_count_3s"] == 1
    assert cv["bleu4"] == pytest.approx(1.0, abs=1e-9) and cv["rouge_l"] == pytest.approx(1.0)
    assert cv["intent_acc"] == pytest.approx(4 / 6)               # label 0 (UNKNOWN) ignored
    assert set(cv["per_cluster"]) == {"cruise", "turn"} and cv["per_cluster"]["cruise"]["num_rated"] == 3
    assert cv["per_probe"]["late"]["num_frames"] == 4
    assert lf["seq_ade_3s"] == pytest.approx(0.0) and lf["num_sequences"] == 1
    assert lf["seq_ade_25s"] is None                               # 8 s of frames never reach 25 s
    with pytest.raises(ValueError, match="rater_xy"):
        report.compute_metrics({"pred_xy": frames["pred_xy"]})


def test_format_table_has_paper_columns_and_sub_rows():
    frames = _frames()
    table = report.format_table({"constant velocity": report.compute_metrics(frames),
                                 "no language": report.compute_metrics({**frames, "answer_pred": None})})
    lines = table.splitlines()
    assert all(c in lines[0] for c in ("L B/R", "RFS-GT ADE 3/5", "RFS-matched ADE 3/5", "RFS", "TR rate",
                                       "Intent acc"))
    assert any(l.startswith("  cluster turn") for l in lines) and any(l.startswith("  probe late") for l in lines)
    row = next(l for l in lines if l.startswith("no language"))
    assert row.split()[2] == "--"                                   # L B/R missing
    assert "1.00/1.00" in next(l for l in lines if l.startswith("constant velocity"))


def test_draw_bev_writes_a_png_with_every_layer(tmp_path):
    frames = _frames()
    one = {k: frames[k][3] for k in ("past_states", "future_xy", "has_future", "rater_xy", "rater_scores")}
    path = tmp_path / "bev.png"
    road = [("edge", np.array([[-20.0, 3.0], [60.0, 3.0]])), ("centre", np.array([[-20.0, 8.0], [60.0, 8.0]])),
            ("lane", np.array([[-20.0, -0.5], [60.0, -0.5]]))]
    img = bev.draw_bev(path, {**one, "road": road}, frames["pred_xy"][3] + [0.0, 1.0], size=256, title="frame 3")
    loaded = np.asarray(Image.open(path).convert("RGB"))
    assert loaded.shape == (256 + 24 + 32, 256, 3) and img.size == (256, 256 + 24 + 32)   # title, view, legend
    colours = {tuple(c) for c in loaded.reshape(-1, 3)}
    view = {tuple(c) for c in loaded[24:256 + 24].reshape(-1, 3)}
    legend = {tuple(c) for c in loaded[256 + 24:].reshape(-1, 3)}
    for c in (bev.PRED, bev.FUTURE, bev.PAST, bev.score_colour(10.0), bev.score_colour(5.0), *bev.ROAD.values()):
        assert tuple(c) in view and tuple(c) in legend, c   # drawn, and named in the legend
    assert bev.score_colour(0.0)[0] > bev.score_colour(0.0)[1] and bev.score_colour(10.0)[1] > 150


def _cell(table: str, row: str, column: str) -> str:
    """The text under ``column`` in the line that starts with ``row`` (cells are right-aligned under their
    header, headers are separated by two spaces)."""
    lines = table.splitlines()
    spans = {m.group(): m.span() for m in re.finditer(r"\S+(?: \S+)*", lines[0])}
    ends = sorted(e for _, e in spans.values())
    end = spans[column][1]
    start = max([e for e in ends if e < end], default=0)
    return next(l for l in lines if l.startswith(row))[start:end].strip()


def test_unclustered_frames_are_reported_apart_and_every_column_has_its_n():
    frames = _frames()
    frames["cluster"] = np.array(["cruise", "turn", "", "turn", "cruise", "", "turn", "turn"])
    frames["rater_scores"][1, 0] = -1.0                  # frames 0 and 1 unrated
    frames["has_future"][5] = False                      # one frame without a logged future
    frames["answer_ref"] = ["the road ahead is clear"] * 6 + ["<|intent_straight|>", ""]
    per_frame = np.linspace(1.0, 8.0, 8)                 # a prediction whose frame RFS differs per frame
    frames["pred_xy"] = frames["future_xy"] + per_frame[:, None, None] * [0.0, 0.4]
    m = report.compute_metrics(frames)
    from mindvla_jax.metrics.rfs import rater_feedback_score
    r = rater_feedback_score(frames["pred_xy"][:, None], np.ones((8, 1)), frames["rater_xy"],
                             frames["rater_scores"], np.full(8, np.hypot(8.0, 0.2)))["rfs"]
    rated = np.arange(2, 8)
    assert m["num_rated"] == 6 and m["rfs_frame_mean"] == pytest.approx(r[rated].mean())
    # cluster mean over named clusters only: cruise {4}, turn {3, 6, 7}; frames 2 and 5 are unclustered
    assert m["num_unclustered"] == 2 and m["num_clustered"] == 4 and m["num_clusters"] == 2
    assert m["rfs"] == pytest.approx((r[4] + r[[3, 6, 7]].mean()) / 2)
    assert set(m["per_cluster"]) == {"cruise", "turn"}
    assert m["no_cluster"]["num_frames"] == 2 and m["no_cluster"]["rfs"] == pytest.approx(r[[2, 5]].mean())
    assert m["num_gt"] == 7 and m["num_language"] == 6 and m["num_no_reference"] == 2 and m["num_intent"] == 6
    for key, n_key in report.FRAME_SETS.items():
        assert key in m and n_key in m, key
    table = report.format_table({"model": m})
    assert _cell(table, "model", "RFS frame") == f"{m['rfs_frame_mean']:.2f}"
    assert _cell(table, "model", "RFS") == f"{m['rfs']:.2f}" and m["rfs"] != pytest.approx(m["rfs_frame_mean"])
    assert [_cell(table, "model", c) for c in ("N_L", "N_GT", "N_cl", "N_rated", "N_int", "N")] == \
        ["6", "7", "4", "6", "6", "8"]
    assert any(l.startswith("  no cluster") for l in table.splitlines())
    assert not any(l.startswith("  cluster  ") or l.rstrip() == "  cluster" for l in table.splitlines())


def test_a_row_without_trajectories_reports_language_only():
    frames = _frames()
    row = {k: frames[k] for k in ("answer_pred", "answer_ref", "intent_pred", "intent_gt", "cluster")}
    m = report.compute_metrics(row)
    assert m["num_frames"] == 8 and m["num_language"] == 8 and "rfs" not in m and "num_rated" not in m
    assert m["bleu4"] == pytest.approx(1.0, abs=1e-9) and m["intent_acc"] == pytest.approx(4 / 6)
    line = next(l for l in report.format_table({"vqa": m}).splitlines() if l.startswith("vqa"))
    assert "1.00/1.00" in line and line.count("--") >= 4


def test_every_row_carries_intervals_that_bootstrap_its_own_definition():
    frames = _frames(16)
    frames["sequence_id"] = np.repeat(np.arange(8), 2)
    frames["answer_pred"] = ["the road ahead is clear", "turn left now"] * 8
    frames["pred_xy"] = frames["pred_xy"] + np.random.default_rng(0).normal(0, 0.3, (16, 1, 2))
    m = report.compute_metrics(frames, replicates=300, seed=3)
    json.dumps(m, allow_nan=False)
    assert m["bootstrap"]["replicates"] == 300 and m["bootstrap"]["seed"] == 3 and m["bootstrap"]["num_sequences"] == 8
    rows = [m, *m["per_cluster"].values(), *m["per_probe"].values()]
    for row in rows:
        assert set(report.FRAME_SETS) <= set(row["intervals"]), sorted(row["intervals"])
        for key, iv in row["intervals"].items():
            # the interval is about the row's own number: same value, same frames
            assert iv["value"] == pytest.approx(row[key], rel=1e-12, abs=1e-15), key
            assert iv["lo"] <= iv["value"] + 1e-12 and iv["value"] <= iv["hi"] + 1e-12, key
    assert m["intervals"]["gt_ade_3s"]["half_width"] > 0 and m["intervals"]["bleu4"]["half_width"] >= 0
    # the batched replicates are the shared resampler's own statistics
    stats = report.frame_statistics(frames)
    rs = report.make_resampler(frames["sequence_id"], frames["cluster"], 300, 3)
    reps = report.replicate_rows(stats, rs)
    per = stats["per"]
    np.testing.assert_allclose(reps["all"]["rfs"][1], rs.cluster_mean(per["rfs"], stats["clusters"], per["valid"])[1])
    np.testing.assert_allclose(reps["probe late"]["gt_ade_3s"][1],
                               rs.mean(per["gt_ade_3s"], per["gt_valid"] & frames["probes"]["late"])[1])
    # the same seed draws the same replicates; another seed others
    again = report.compute_metrics(frames, replicates=300, seed=3)
    assert again["intervals"]["gt_ade_5s"] == m["intervals"]["gt_ade_5s"]
    assert report.compute_metrics(frames, replicates=300, seed=4)["intervals"]["gt_ade_5s"] != m["intervals"]["gt_ade_5s"]
    # the table keeps its value line and adds the half-widths under it
    lines = report.format_table({"cv": m}).splitlines()
    i = next(j for j, l in enumerate(lines) if l.startswith("cv "))
    assert lines[i + 1].startswith("    95% CI") and f"+-{m['intervals']['rfs']['half_width']:.2f}" in lines[i + 1]
    assert lines[-1].startswith("95% CI: percentile bootstrap over 8 sequences (300 replicates, seed 3)")
    with pytest.raises(ValueError, match="sequence_id"):
        report.compute_metrics({**frames, "sequence_id": None}, replicates=10)


def test_the_bleu_interval_comes_from_summed_counts_not_sentence_scores():
    """Corpus BLEU of every replicate is BLEU of the replicate's summed n-gram counts: with one sequence
    holding the only matching answers, a replicate without it scores ~0, one with it twice scores more."""
    from mindvla_jax.metrics import bootstrap, language

    hyps = ["turn left at the next junction", "stop", "stop", "stop"]
    refs = ["turn left at the next junction", "go straight on", "go straight on", "go straight on"]
    counts = language.bleu_counts(hyps, refs)
    assert language.bleu_from_counts(counts.sum(0))[3] == pytest.approx(language.bleu4(hyps, refs))
    rs = bootstrap.Resampler.make(np.arange(4), None, replicates=200, seed=0)
    point, reps = rs.ratio(lambda t: language.bleu_from_counts(t)[3], counts)
    for w, r in zip(rs.weights, reps):
        assert r == pytest.approx(language.bleu_from_counts(w @ counts)[3])
    assert point == pytest.approx(language.bleu4(hyps, refs)) and reps.min() < 1e-3 < reps.max()


def test_clusters_with_one_sequence_are_pooled_so_intervals_do_not_collapse():
    seq = np.repeat(["s0", "s1", "s2", "s3", "s4", "s5"], 2)
    cl = np.repeat(["a", "b", "c", "d", "d", "d"], 2)            # a, b, c: one sequence each; d: three
    assert report.sequence_strata(seq, cl).tolist() == [report.POOLED] * 6 + ["d"] * 6
    assert report.sequence_strata(seq[4:], cl[4:]).tolist() == ["c"] * 2 + ["d"] * 6   # one singleton: kept
    frames = _frames(12)
    frames.update(sequence_id=seq, cluster=cl, pred_xy=frames["pred_xy"] + np.arange(12)[:, None, None] * 0.1)
    m = report.compute_metrics(frames, replicates=300)
    assert m["bootstrap"]["num_strata"] == 2 and m["bootstrap"]["singleton_strata"] == 0
    assert m["bootstrap"]["pooled_sequences"] == 3
    assert m["intervals"]["gt_ade_3s"]["half_width"] > 0 and np.isfinite(m["intervals"]["rfs"]["lo"])
    # a row of one sequence has a value but no interval (its replicates cannot disagree)
    a = m["per_cluster"]["a"]
    assert a["interval_sequences"] == 1 and a["intervals"]["gt_ade_3s"]["value"] == a["gt_ade_3s"]
    assert a["intervals"]["gt_ade_3s"]["lo"] is None and m["per_cluster"]["d"]["intervals"]["gt_ade_3s"]["lo"] is not None
    line = report.format_table({"m": m}).splitlines()
    assert "n/a" in line[line.index(next(l for l in line if l.startswith("  cluster a"))) + 1]
