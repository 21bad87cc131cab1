"""experiments/study.py: the task graph covers every table, a saved evaluation decodes to the statistics it
was made from, the report finds a planted effect and not an absent one, and the scheduler runs a real task in
a subprocess, records it, and skips it on the rerun."""

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mindvla_jax.metrics import report

ROOT = Path(__file__).resolve().parents[1]


def _load(out: Path):
    os.environ["MINDVLA_STUDY_OUT"] = str(out)
    try:
        spec = importlib.util.spec_from_file_location(f"study_{abs(hash(out))}", ROOT / "experiments" / "study.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod          # dataclasses resolve their string annotations through it
        spec.loader.exec_module(mod)
    finally:
        del os.environ["MINDVLA_STUDY_OUT"]
    return mod


@pytest.fixture()
def study(tmp_path):
    return _load(tmp_path)


def test_every_table_row_is_an_evaluation_the_task_list_makes(study):
    names = {t.name for t in study.tasks(3)}
    made = set()
    for n in names:
        p = n.split("/")
        if p[0] == "eval":
            made.add((f"baseline:{p[2]}",) if p[1] == "baseline" else (p[1], p[3], p[4]))
    for t in study.TABLES:
        for r in (t.ref,) + t.rows:
            assert r.key in made, (t.key, r.label, r.key)
        for c in t.claims:
            assert any(r.label == c.row for r in t.rows), c
    by = {t.name: t for t in study.tasks(3)}
    for t in by.values():
        assert all(d in by for d in t.deps), t
    # seed 0 of every table comes before any seed 1
    order = [t.name for t in study.tasks(3)]
    assert max(i for i, n in enumerate(order) if "/s0" in n) < min(i for i, n in enumerate(order) if "/s1" in n)


T = np.arange(1, 21) * 0.25


def _frames(rng, n_seq=12, per=4):
    b = n_seq * per
    past = np.zeros((b, 16, 6))
    speed = rng.uniform(4, 10, b)
    past[:, :, 0] = speed[:, None] * (np.arange(16) - 15) * 0.25
    past[:, :, 2] = speed[:, None]
    future = np.stack([speed[:, None] * T, 0.05 * rng.normal(size=(b, 1)) * T ** 2], -1)
    raters = np.repeat(future[:, None], 3, 1)
    raters[:, 1, :, 1] += 2.5
    raters[:, 2, :, 1] -= 5.0
    return {"future_xy": future, "has_future": np.ones(b, bool), "rater_xy": raters,
            "rater_scores": np.tile([10.0, 6.0, 2.0], (b, 1)), "past_states": past,
            "cluster": np.asarray([f"c{(i // per) % 3}" for i in range(b)]),
            "probes": {"intent": np.arange(b) % 2 == 0, "memory": np.arange(b) % 3 == 0,
                       "occlusion": np.arange(b) % 5 == 0},
            "sequence_id": np.asarray([f"seq{i // per}" for i in range(b)]),
            "frame_name": np.asarray([f"seq{i // per}/{i % per}" for i in range(b)]),
            "answer_ref": ["go straight at the junction"] * b, "answer_pred": ["go straight at the light"] * b,
            "intent_gt": np.ones(b, int), "intent_pred": np.ones(b, int)}


def _fake_eval(study, base, name, offset_m, rng):
    f = dict(base)
    f["pred_xy"] = base["future_xy"] + np.stack([np.zeros(20), np.full(20, offset_m)], -1) + \
        0.2 * rng.normal(size=base["future_xy"].shape)
    stats = report.frame_statistics(f)
    index = {"frame_name": list(f["frame_name"]), "sequence_id": list(f["sequence_id"]),
             "cluster": list(f["cluster"]), "probes": {p: study._encode(m) for p, m in f["probes"].items()}}
    return {"index": index, **study.encode_statistics(stats)}


def test_saved_statistics_decode_to_the_same_replicates(study):
    rng = np.random.default_rng(0)
    base = _frames(rng)
    f = dict(base, pred_xy=base["future_xy"] + 1.0)
    stats = report.frame_statistics(f)
    doc = json.loads(json.dumps({"index": {}, **study.encode_statistics(stats)}))
    index = {"frame_name": list(f["frame_name"]), "clusters": np.asarray(f["cluster"], dtype=object),
             "probes": f["probes"]}
    back = study.decode_statistics(doc, index)
    rs = report.make_resampler(f["sequence_id"], f["cluster"], 100, 0)
    a, b = report.replicate_rows(stats, rs), report.replicate_rows(back, rs)
    assert set(a) == set(b)
    for row in a:
        for m in ("rfs", "gt_ade_3s", "matched_ade_5s", "bleu4", "intent_acc"):
            np.testing.assert_allclose(a[row][m][0], b[row][m][0], atol=1e-3)
            np.testing.assert_allclose(a[row][m][1], b[row][m][1], atol=1e-3)


def _write_fake_study(study, seeds=3):
    """Every result of a study: RL plans 1.5 m closer to the logged future than SFT (a planted effect); the
    intent sources and MoT groupings plan the same (no effect); seeds add their own noise."""
    rng = np.random.default_rng(1)
    base = _frames(rng)
    settings = study.Settings()
    offset = {"rl": 0.0, "ego": 3.0, "va": 1.5}
    for t in study.tasks(seeds):
        if t.kind == "eval":
            p = t.name.split("/")
            if p[1] == "baseline":
                doc = _fake_eval(study, base, t.name, 0.0 if p[2] == "logged_future" else 2.0, rng)
            else:
                seed_noise = 0.15 * rng.normal()
                doc = _fake_eval(study, base, t.name, offset.get(p[1], 1.5) + seed_noise, rng)
        elif t.kind in ("drive", "baselines"):
            sc = {"scenario": [f"s{i}" for i in range(12)], "cluster": [f"c{i % 3}" for i in range(12)]}

            def metrics(level):
                return {k: list(np.clip(level + 0.1 * rng.normal(size=12), 0, 1)) for k in study._DRIVE_KEYS}
            if t.kind == "baselines":
                doc = {"policies": {"expert": {**sc, **metrics(0.95)}, "constant velocity": {**sc, **metrics(0.1)}}}
            else:
                doc = {"policy": "model", "scenarios": {**sc, **metrics(0.4)}}
        elif t.kind == "fanout":
            frames = [f"seq{i}/0" for i in range(8)]
            doc = {"frames": frames, "scales": list(study.FANOUT_SCALES),
                   "sequence_id": [f"seq{i}" for i in range(8)], "cluster": [f"c{i % 2}" for i in range(8)],
                   "vocabularies": {v: {"intents": ["a"] * n, "hits": [list(rng.uniform(0, 1, 8) * j / 3)
                                                                        for j in range(4)],
                                        "spread_m": [list(rng.uniform(0, 5, 8)) for _ in range(4)],
                                        # ground truth on 6 of the 8 frames; none stored by an older result
                                        **({"gt_gain_m": [[None, None] + list(rng.normal(0.3 * j, 0.1, 6))
                                                          for j in range(4)]} if v == "mindlabel" else {})}
                                    for v, n in (("wod", 3), ("mindlabel", 20))}}
        else:
            doc = {}
        doc.update(task=t.name, kind=t.kind, settings=settings.key(t), wall_s=60.0, cpu_s=100.0)
        study._write_json(t.result, doc)
    study._write_json(study.LEDGER, {"sittings": [{"wall_s": 3600.0, "cpu_s": 7000.0, "tasks": []}]})
    return settings


def test_report_finds_the_planted_effect_and_not_the_absent_one(study, tmp_path):
    settings = _write_fake_study(study)
    (tmp_path / "README.md").write_text(f"intro\n{study.README_BEGIN}\nold\n{study.README_END}\nrest\n")
    assert study.write_report(settings, 3) == 0
    doc = json.loads((tmp_path / "study.json").read_text())
    claims = {c["text"]: c for t in doc["tables"] for c in t["claims"]}
    rl = claims["RL on RFS raises RFS"]
    assert rl["verdict"] == "confirmed" and rl["ours"]["value"] > 0 and rl["ours"]["seeds"] == 3, rl
    mot = claims["MoT (V,L,M,S)+(A) beats dense"]
    assert mot["verdict"].startswith("not resolved"), mot
    assert mot["ours"]["lo"] < 0 < mot["ours"]["hi"]
    page = (tmp_path / "results.md").read_text()
    for t in study.TABLES:
        assert t.title in page
    assert "## Closed loop" in page and "## Intent-CFG fan-out adherence" in page
    fan_rows = [line for line in page.splitlines() if line.startswith("| vla (") or line.startswith("| proto (")]
    assert fan_rows and all(line.rstrip(" |").endswith("--") for line in fan_rows if "| wod (3)" in line)
    assert all(line.rstrip(" |").endswith("]") for line in fan_rows if "| mindlabel (20)" in line), fan_rows
    for fig in ("study_effects.png", "study_closed_loop.png", "study_fanout.png"):
        assert (tmp_path / "figures" / fig).stat().st_size > 10_000
    readme = (tmp_path / "README.md").read_text()
    assert readme.startswith("intro\n") and readme.endswith("rest\n") and "old" not in readme
    assert "RL on RFS raises RFS" in readme


def test_a_null_claim_needs_an_equivalence_interval_and_levels_stay_in_their_range(study):
    m = study.EQUIVALENCE_MARGIN
    # zero inside a wide interval does not show "no effect"; an interval inside +-margin does; one that
    # excludes zero contradicts it
    assert study._verdict({"lo": -0.5, "hi": 0.8}, 0.0)[1].startswith("not resolved")
    assert study._verdict({"lo": -m / 2, "hi": m / 2}, 0.0)[1].startswith("consistent")
    assert study._verdict({"lo": 0.01, "hi": 0.3}, 0.0)[1].startswith("contradicted (better")
    # two seeds far apart: the t interval of an accuracy reaches past [0, 1]; the level is truncated to it,
    # the same numbers as a difference are not
    rng = np.random.default_rng(0)
    got = {0: (0.9, rng.normal(0.9, 0.05, 500)), 1: (0.5, rng.normal(0.5, 0.05, 500))}
    raw, level = study.seeds_value(got), study.seeds_value(got, "intent_acc")
    assert raw["lo"] < 0.0 and raw["hi"] > 1.0
    assert (level["lo"], level["hi"]) == (0.0, 1.0) and level["value"] == raw["value"]


def test_scheduler_runs_a_task_in_a_subprocess_records_it_and_skips_it_again(study, tmp_path):
    env = {**os.environ, "MINDVLA_STUDY_OUT": str(tmp_path), "PYTHONPATH": str(ROOT)}
    cmd = [sys.executable, str(ROOT / "experiments" / "study.py"), "--workdir", str(tmp_path / "runs"),
           "--only", "drive/baselines", "--scenarios", "2", "--jobs", "1"]
    got = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert got.returncode == 0, got.stdout + got.stderr
    res = json.loads((tmp_path / "study" / "drive__baselines.json").read_text())
    assert set(res["policies"]) == {"expert", "constant velocity"}
    assert len(res["policies"]["expert"]["score"]) == 2 and res["settings"]["scenarios"] == 2
    again = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0 and "0 tasks to run" in again.stdout, again.stdout
    ledger = json.loads((tmp_path / "study" / "ledger.json").read_text())
    assert len(ledger["sittings"]) == 2 and ledger["sittings"][0]["tasks"] == ["drive/baselines"]
    # other settings make the result stale: it is redone, not mixed in
    plan = subprocess.run(cmd[:-4] + ["--scenarios", "3", "--plan"], env=env, capture_output=True, text=True)
    assert "todo  drive/baselines" in plan.stdout, plan.stdout


def test_a_result_from_another_generator_version_is_stale(study):
    """A new synthetic world redoes every result: the generator's version is part of each task's key, and a
    result written before the key held it counts as made on version 3 (the version all of those were made on)."""
    train, drive = study.Task("train/vla/s0", "train"), study.Task("drive/baselines", "baselines")
    now = study.Settings()
    for task in (train, drive):
        key = now.key(task)
        assert key["generator_version"] == now.generator_version
        study._write_json(task.result, {"task": task.name, "kind": task.kind, "settings": key})
        assert study.load_result(task, now) is not None
        assert study.load_result(task, study.Settings(generator_version=now.generator_version + 1)) is None
        old = {k: v for k, v in key.items() if k != "generator_version"}
        study._write_json(task.result, {"task": task.name, "kind": task.kind, "settings": old})
        assert study.load_result(task, study.Settings(generator_version=3)) is not None
        assert study.load_result(task, study.Settings(generator_version=4)) is None


def test_more_eval_sequences_change_only_the_eval_keys_and_reach_every_task_process(study):
    from mindvla_jax.train.config import get_train_config

    default, big = study.Settings(), study.Settings(eval_sequences=480)
    all_tasks = study.tasks(2)
    for t in all_tasks:      # results stored at the default keep their keys; only evaluations depend on the split
        if t.kind == "eval":
            assert "eval_sequences" not in default.key(t) and big.key(t)["eval_sequences"] == 480
        else:
            assert big.key(t) == default.key(t)
    assert study.eval_data(default) is None and study.eval_data(big).name == "study-val-480"
    args = study.settings_args(big)
    assert args[args.index("--eval-sequences") + 1] == "480"
    # the default is the main job's own val split
    assert get_train_config("synth-tiny").synth_eval_sequences == study.MAIN_JOB_EVAL_SEQUENCES
