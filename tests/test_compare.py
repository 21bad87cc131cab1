"""``mindvla compare`` on saved per-frame predictions (no model): a run against itself differs by zero with a
zero-width interval everywhere, a real difference is found, different frame sets are refused naming the
frame, baselines are scored on the work directory's frames, and the plot is written."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mindvla_jax import evaluation
from mindvla_jax.commands import compare as compare_cmd
from mindvla_jax.metrics import report

STEP = 5
TAG = "vqa_first_predicted"


def _frames(b=24, shift=0.0):
    """predict()-like per-frame arrays of 8 sequences of 3 frames in two clusters, one probe, answers."""
    rng = np.random.default_rng(0)
    t = np.arange(1, 21) * 0.25
    past = np.zeros((b, 16, 6))
    past[:, :, 0] = 8.0 * (np.arange(16) - 15) * 0.25
    past[:, :, 2] = 8.0
    past[:, -1, 3] = rng.normal(0, 0.3, b)                    # a lateral velocity per frame
    future = np.repeat(np.stack([8.0 * t, np.zeros(20)], -1)[None], b, 0)
    raters = np.repeat(future[:, None], 3, 1)
    raters[:, 1, :, 1] += 3.0
    pred = future + rng.normal(0, 0.4, (b, 1, 1)) * t[None, :, None] * [0.0, 1.0] + shift
    seq = np.repeat([f"seq{i}" for i in range(b // 3)], 3)
    words = np.array(["keep the lane", "slow down for the light", "turn left at the junction"])
    return {"frame_name": np.asarray([f"{s}-{i % 3:03d}" for i, s in enumerate(seq)]), "sequence_id": seq,
            "frame_index": np.tile(np.arange(3), b // 3), "cluster": np.where(np.arange(b) // 3 % 2, "cruise", "merge"),
            "probes": (np.arange(b) % 4 == 0)[:, None], "probe_known": np.ones((b, 1), bool), "past_states": past,
            "future_xy": future, "has_future": np.ones(b, bool), "rater_xy": raters,
            "rater_scores": np.tile([10.0, 5.0, -1.0], (b, 1)), "pose": np.zeros((b, 3)),
            "time": np.tile(np.arange(3.0), b // 3), "intent": np.tile([1, 2, 3], b // 3),
            "question": np.full(b, "q"), "answer": words[np.arange(b) % 3], "pred_xy": pred,
            "answer_pred": words[(np.arange(b) // 2) % 3], "intent_pred": np.tile([1, 2, 2], b // 3)}


def _workdir(root, name, frames, ordering="vqa_first", intent_source="predicted"):
    w = root / name
    meta = {"split": "val", "step": STEP, "ordering": ordering, "intent_source": intent_source,
            "requested": {"cfg_scale": None, "euler_steps": None, "max_sequences": None}}
    tag = f"{ordering}_{intent_source}"
    evaluation.save_frames(w / "eval" / "val" / f"step_{STEP}" / f"frames_{tag}.npz", frames, ["late"], meta)
    return str(w)


def test_a_run_compared_with_itself_differs_by_zero_with_zero_width(tmp_path, capsys):
    w = _workdir(tmp_path, "a", _frames())
    out = tmp_path / "cmp"
    assert compare_cmd.cli([w, w, "--step", str(STEP), "--out", str(out), "--replicates", "200"]) == 0
    doc = json.loads((out / "compare.json").read_text())
    assert doc["runs"] == ["a", "a (2)"] and doc["bootstrap"]["replicates"] == 200
    assert {"all", "cluster cruise", "cluster merge", "probe late"} <= set(doc["rows"])
    n = 0
    for row in doc["rows"].values():
        for metric, e in row.items():
            d = e["differences"]["a (2)"]
            assert d["value"] == 0.0 and d["lo"] == 0.0 and d["hi"] == 0.0 and d["half_width"] == 0.0, metric
            n += 1
    assert n > 60 and "bleu4" in doc["rows"]["all"] and "intent_acc" in doc["rows"]["probe late"]
    assert (out / "compare.png").stat().st_size > 10_000 and "reusing" in capsys.readouterr().out


def test_a_real_difference_is_found_and_baselines_use_the_workdirs_frames(tmp_path):
    f = _frames()
    a = _workdir(tmp_path, "a", f)
    b = _workdir(tmp_path, "b", {**f, "pred_xy": f["pred_xy"] + [0.0, 0.5]})   # 0.5 m sideways everywhere
    out = tmp_path / "cmp"
    assert compare_cmd.cli([a, b, "baseline:logged_future", "--step", str(STEP), "--out", str(out),
                            "--replicates", "300", "--no-plot"]) == 0
    doc = json.loads((out / "compare.json").read_text())
    gt = doc["rows"]["all"]["gt_ade_5s"]
    assert gt["n"] == 24 and gt["differences"]["b"]["lo"] > 0.0            # b is worse, surely
    assert gt["values"]["baseline:logged_future"]["value"] == pytest.approx(0.0)
    assert "bleu4" not in doc["rows"]["all"] or "baseline:logged_future" not in doc["rows"]["all"]["bleu4"]["differences"]
    assert doc["runs_info"]["baseline:logged_future"]["kind"] == "baseline"
    assert "run - ref [95% CI]" in (out / "compare.txt").read_text() and not (out / "compare.png").exists()


def test_one_checkpoint_under_two_orderings_is_compared_by_spec(tmp_path, capsys):
    # W:ORDERING reads that ordering's saved frames; the bare W the default's (vqa_first)
    f = _frames()
    w = _workdir(tmp_path, "a", f)
    _workdir(tmp_path, "a", {**f, "pred_xy": f["pred_xy"] + [0.0, 0.5]}, ordering="action_only", intent_source="none")
    out = tmp_path / "cmp"
    assert compare_cmd.cli([w, f"{w}:action_only", "--step", str(STEP), "--out", str(out), "--replicates", "200",
                            "--no-plot"]) == 0
    doc = json.loads((out / "compare.json").read_text())
    assert doc["runs"] == ["a", "a:action_only"]
    assert doc["runs_info"]["a:action_only"]["eval"]["ordering"] == "action_only"
    assert doc["rows"]["all"]["gt_ade_5s"]["differences"]["a:action_only"]["lo"] > 0.0
    assert compare_cmd.cli([w, f"{w}:sideways", "--step", str(STEP), "--out", str(out)]) == 2
    assert "not a work directory" in capsys.readouterr().err


def test_compare_refuses_different_frames_naming_the_first(tmp_path, capsys):
    f = _frames()
    a = _workdir(tmp_path, "a", f)
    names = f["frame_name"].astype(object)
    names[7] = "elsewhere-007"
    b = _workdir(tmp_path, "b", {**f, "frame_name": names})
    assert compare_cmd.cli([a, b, "--step", str(STEP), "--out", str(tmp_path / "cmp")]) == 2
    err = capsys.readouterr().err
    assert "different frames: frame 7 is 'seq2-001' vs 'elsewhere-007'" in err
    short = _workdir(tmp_path, "c", {k: v[:21] for k, v in f.items()})
    assert compare_cmd.cli([a, short, "--step", str(STEP), "--out", str(tmp_path / "cmp")]) == 2
    assert "24 vs 21 frames" in capsys.readouterr().err
    assert not (tmp_path / "cmp" / "compare.json").exists()


def test_compare_runs_is_paired():
    f = _frames()
    inputs = evaluation.metric_inputs(f, ["late"])
    res = report.compare_runs({"x": inputs, "y": {**inputs, "pred_xy": inputs["pred_xy"] + 0.3}}, replicates=400)
    d = res["rows"]["all"]["gt_ade_3s"]
    # a constant shift moves every frame's error alike: the paired interval is far narrower than the one two
    # independent runs with these intervals would give
    hx, hy = d["values"]["x"]["half_width"], d["values"]["y"]["half_width"]
    assert 0 < d["differences"]["y"]["half_width"] < 0.6 * np.hypot(hx, hy)
    with pytest.raises(ValueError, match="other cluster values"):
        report.compare_runs({"x": inputs, "y": {**inputs, "cluster": inputs["cluster"][::-1]}}, replicates=10)
