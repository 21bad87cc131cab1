"""``mindvla eval`` and ``mindvla submit``: the settings logic and stream coverage as pure functions, and one
end-to-end run (the tiny preset trained on tiny WOD-format shards, evaluated under every ordering, then
submitted and read back).

The end-to-end test trains the ``tiny`` preset unchanged except for its data (same model config, same batch
shapes), so its train step is the one other training tests compile, and the persistent compilation cache of
the session (conftest.py) serves it when they ran first.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import types

import numpy as np
import pytest

from _wod_fixtures import WORDS, make_sequence
from mindvla_jax import evaluation
from mindvla_jax.config import get_model_config

CFG = get_model_config("tiny")


# ------------------------------------------------------------------------------------------ pure functions
def test_settings_default_to_the_checkpoints_action_config_and_the_orderings_intent():
    cfg = dataclasses.replace(CFG, action=dataclasses.replace(CFG.action, cfg_scale=2.5, euler_steps=7))
    s = evaluation.resolve_settings(cfg, "vqa_first")
    assert (s["intent_source"], s["cfg_scale"], s["euler_steps"]) == ("predicted", 2.5, 7)
    s = evaluation.resolve_settings(cfg, "action_only", cfg_scale=1.0, steps=3)
    assert (s["intent_source"], s["cfg_scale"], s["euler_steps"], s["decodes_answer"]) == ("none", 1.0, 3, False)
    assert evaluation.resolve_settings(cfg, "action_first")["intent_source"] == "none"
    for source in ("gt", "trajectory"):  # action_first plans unconditionally: its answer reads the action
        with pytest.raises(ValueError, match="cannot condition action_first"):
            evaluation.resolve_settings(cfg, "action_first", source)
    s = evaluation.resolve_settings(cfg, "vqa_only")            # no action: no intent, guidance or steps apply
    assert (s["predicts_action"], s["intent_source"], s["cfg_scale"], s["euler_steps"]) == (False, None, None, None)
    for ordering in ("action_first", "action_only"):
        with pytest.raises(ValueError, match=f"'predicted' needs the intent decoded before the action; {ordering}"):
            evaluation.resolve_settings(cfg, ordering, "predicted")
    with pytest.raises(ValueError, match="unknown ordering"):
        evaluation.resolve_settings(cfg, "sideways")


def test_every_frame_is_in_exactly_one_stream_and_none_crosses_a_gap():
    seqs = [types.SimpleNamespace(names=[f"s{q}-{i}" for i in range(n)]) for q, n in enumerate((7, 1, 4))]
    runs = [(0, 0, 4), (0, 4, 7), (1, 0, 1), (2, 0, 4)]  # sequence 0 has frames missing after position 3
    streams = evaluation.eval_streams(types.SimpleNamespace(sequences=seqs, runs=runs), frame_step=3)
    seen = [seqs[q].names[i] for q, pos in streams for i in pos]
    assert sorted(seen) == sorted(n for s in seqs for n in s.names) and len(seen) == len(set(seen))
    assert all(np.all(np.diff(pos) == 3) for _, pos in streams)
    assert not any(q == 0 and pos.min() < 4 <= pos.max() for q, pos in streams)


def test_rated_streams_hold_every_rated_frame_and_only_streams_with_one():
    rated = np.zeros(30, bool)
    rated[::10] = True                                     # the synthetic world: every 10th frame
    rated[17] = True
    seqs = [types.SimpleNamespace(names=[f"s-{i}" for i in range(30)], rated=rated)]
    index = types.SimpleNamespace(sequences=seqs, runs=[(0, 0, 30)])
    streams = evaluation.eval_streams(index, frame_step=10, frames="rated")
    assert sorted(int(pos[0]) for _, pos in streams) == [0, 7]             # offsets 0 and 7 of ten
    covered = {int(i) for _, pos in streams for i in pos}
    assert set(np.flatnonzero(rated)) <= covered
    assert len(evaluation.eval_streams(index, frame_step=10)) == 10
    with pytest.raises(ValueError, match="frames must be one of"):
        evaluation.eval_streams(index, 10, frames="some")


def test_baseline_eval_needs_no_work_directory_and_carries_intervals_on_every_row(tmp_path, capsys):
    from mindvla_jax.commands import eval as eval_cmd
    from mindvla_jax.data import wod
    from mindvla_jax.data.labels import FrameLabels, write_labels
    from mindvla_jax.metrics.report import FRAME_SETS

    root = tmp_path / "wod"
    (root / "val").mkdir(parents=True)
    seqs = [make_sequence(f"s{i}", 3, 0.5, start=10.0 * i) for i in range(4)]
    wod.write_shard(root / "val" / "val.tfrecord-00000-of-00001", [f for s in seqs for f in s])
    write_labels(root / "val" / "labels.jsonl", {f.name: FrameLabels(cluster="ab"[i % 2], probes={"late": j == 2})
                                                  for i, s in enumerate(seqs) for j, f in enumerate(s)})
    out = tmp_path / "bl"
    for name in ("constant_velocity", "logged_future"):
        assert eval_cmd.cli(["--baseline", name, "--data", str(root), "--split", "val", "--out", str(out / name),
                             "--replicates", "200"]) == 0
    printed = capsys.readouterr().out
    assert "    95% CI" in printed and "over 4 sequences (200 replicates, seed 0)" in printed
    doc = json.loads((out / "constant_velocity" / "metrics_baseline.json").read_text())
    assert doc["eval"]["baseline"] == "constant_velocity" and doc["eval"]["frames"] == 12
    assert doc["bootstrap"]["replicates"] == 200 and doc["bootstrap"]["num_strata"] == 2
    row = doc["rows"]["constant velocity"]
    for sub in [row, *row["per_cluster"].values(), row["per_probe"]["late"]]:
        trajectory = [k for k in FRAME_SETS if k not in ("bleu4", "rouge_l", "intent_acc")]
        assert set(trajectory) <= set(sub["intervals"]) and sub["intervals"]["gt_ade_3s"]["value"] == sub["gt_ade_3s"]
    assert row["per_probe"]["late"]["num_frames"] == 4
    lf = json.loads((out / "logged_future" / "metrics_baseline.json").read_text())["rows"]["logged future"]
    assert lf["gt_ade_5s"] == pytest.approx(0.0, abs=1e-6) and lf["intervals"]["gt_ade_5s"]["half_width"] < 1e-6
    frames, probes, meta = evaluation.load_frames(out / "constant_velocity" / "frames_baseline.npz")
    assert probes == ["late"] and len(frames["frame_name"]) == 12 and meta["baseline"] == "constant_velocity"
    assert eval_cmd.cli(["--baseline", "constant_velocity", "--split", "val"]) == 2
    assert "--baseline needs --data ROOT" in capsys.readouterr().err


def test_language_per_question_type_has_intervals_and_n():
    qs = np.asarray(["What color is the traffic light?", "Describe the scene."] * 6)
    ref = np.asarray(["<|intent_straight|> the light ahead is green.", "<|intent_left|> a quiet road here."] * 6)
    pred = ref.copy()
    pred[1::4] = "<|intent_left|> a busy junction."        # half the scene answers are wrong
    frames = {"question": qs, "answer": ref, "answer_pred": pred, "sequence_id": np.repeat(np.arange(4), 3),
              "cluster": np.repeat(["a", "b"], 6)}
    rows = evaluation.question_rows(frames, {"What color is the traffic light?": "light"}, replicates=200)
    assert set(rows) == {"light", "Describe the scene."}
    light, scene = rows["light"], rows["Describe the scene."]
    assert light["question"] == qs[0] and light["num_frames"] == 6 and light["num_language"] == 6
    assert light["bleu4"] == pytest.approx(1.0, abs=1e-6) and light["rouge_l"] == pytest.approx(1.0)
    assert scene["rouge_l"] < 1.0 and scene["intervals"]["rouge_l"]["value"] == pytest.approx(scene["rouge_l"])
    assert scene["intervals"]["rouge_l"]["half_width"] > 0 and light["intervals"]["bleu4"]["half_width"] < 1e-6


# -------------------------------------------------------------------------------------------- end to end
def _tokenizer_for(tokens, out_dir):
    """A word-level tokenizer whose special ids are the ``tiny`` model's own (so the preset runs unchanged)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    from mindvla_jax.data.prompt import SPECIAL_TOKENS

    fixed = dict(zip(SPECIAL_TOKENS, (tokens.pad_id, tokens.vision_start_id, tokens.vision_end_id,
                                      tokens.image_pad_id, tokens.answer_start_id, tokens.eos_id,
                                      *tokens.intent_token_ids, *tokens.mindlabel_token_ids)))
    free = iter(i for i in range(CFG.text.vocab_size) if i not in fixed.values())
    vocab = {**fixed, "<|unk|>": next(free), **{w: next(free) for w in dict.fromkeys(WORDS)}}
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<|unk|>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.decoder = decoders.WordPiece(prefix="##")
    PreTrainedTokenizerFast(tokenizer_object=tok, unk_token="<|unk|>", pad_token="<|pad|>", eos_token="<|eos|>",
                            additional_special_tokens=[t for t in SPECIAL_TOKENS if t not in ("<|pad|>", "<|eos|>")]
                            ).save_pretrained(str(out_dir))


def _write_data(root):
    """train: two sequences; val: two sequences (one frame with UNKNOWN intent: no reference answer), a label
    sidecar with a cluster on some frames only; test: frames 0.25 s apart (two streams per sequence at the
    0.5 s frame step), no future, no raters."""
    from mindvla_jax.data import wod
    from mindvla_jax.data.labels import FrameLabels, write_labels

    for split in ("train", "val", "test"):
        (root / split).mkdir(parents=True)
    wod.write_shard(root / "train" / "train.tfrecord-00000-of-00001",
                    make_sequence("trA", 6, 0.5, start=1.0) + make_sequence("trB", 5, 0.5, start=30.0))
    val = make_sequence("valA", 5, 0.5, start=3.0) + make_sequence("valB", 4, 0.5, start=50.0)
    val[2] = dataclasses.replace(val[2], intent=0)
    wod.write_shard(root / "val" / "val.tfrecord-00000-of-00001", val)
    light = (("What color is the traffic light?", "<|intent_straight|> green light."),)   # a second question type
    # every val frame carries a turn-left alternative future (the fan-out's ground truth under "left")
    left = {"turning_left": np.stack([np.linspace(0.5, 10.0, 20), np.linspace(0.0, 4.0, 20) ** 1.5 / 2], -1)}
    sidecar = {f.name: FrameLabels(alternatives=left) for f in val}
    sidecar.update({"valA-000": FrameLabels(cluster="cruise", qa=light, alternatives=left),
                    "valA-001": FrameLabels(cluster="cruise", alternatives=left),
                    "valB-001": FrameLabels(cluster="merge", qa=light, alternatives=left)})
    write_labels(root / "val" / "labels.jsonl", sidecar)
    test = make_sequence("teA", 5, 0.25, start=5.0, with_future=False) + \
        make_sequence("teB", 3, 0.25, start=70.0, with_future=False)
    wod.write_shard(root / "test" / "test.tfrecord-00000-of-00002", test[:4])
    wod.write_shard(root / "test" / "test.tfrecord-00001-of-00002", test[4:])
    _tokenizer_for(CFG.tokens, root / "tokenizer")
    return val, test


@pytest.mark.slow
def test_train_eval_every_ordering_and_submit(tmp_path, capsys, monkeypatch):
    import jax

    from _train_helpers import compile_cache, straight_run
    from mindvla_jax.commands import eval as eval_cmd
    from mindvla_jax.commands import submit as submit_cmd
    from mindvla_jax.data.submission import format_num_parameters, read_submission
    from mindvla_jax.train.checkpoint import load_for_eval
    from mindvla_jax.train import trainer
    from mindvla_jax.train.config import get_train_config

    # The tiny preset unchanged but for its data: its train step (and parameter init) are then the programs
    # that straight_run compiles once per session for the training tests, and load from the persistent cache.
    straight_run()
    root, work = tmp_path / "wod", tmp_path / "run"
    val, test = _write_data(root)
    tcfg = get_train_config("tiny", data="wod", data_dir=str(root))
    trainer.train(tcfg, work, mesh_spec="fsdp=1", devices=jax.devices()[:1], progress=False,
                  compilation_cache=compile_cache())
    capsys.readouterr()
    step = tcfg.checkpoint_every        # an earlier checkpoint than the latest, to exercise --step
    assert step < tcfg.steps

    # every ordering, the checkpoint's action config unless a flag overrides it
    # (action_first reads answers and trajectories exactly as vqa_first does; its sampler is tested in
    # test_model, so one compile less here)
    docs = {}
    for ordering in ("vqa_first", "vqa_only", "action_only"):
        extra = {"action_only": ["--euler-steps", "1"], "vqa_only": ["--questions", "all"]}.get(ordering, [])
        assert eval_cmd.cli(["--workdir", str(work), "--step", str(step), "--ordering", ordering] + extra) == 0
        out = work / "eval" / "val" / f"step_{step}"
        tag = {"vqa_first": "predicted", "vqa_only": "noaction"}.get(ordering, "none")
        docs[ordering] = json.loads((out / f"metrics_{ordering}_{tag}.json").read_text())
    printed = capsys.readouterr().out
    assert "RFS frame" in printed and "N_L" in printed and "  cluster merge" in printed and "  no cluster" in printed
    for ordering, doc in docs.items():
        e, ours = doc["eval"], doc["rows"]["MindVLA-U1 (ours)"]
        assert (e["split"], e["step"], e["ordering"], e["frames"]) == ("val", step, ordering, len(val))
        assert ours["num_frames"] == len(val) and doc["frame_sets"]["bleu4"] == "num_language"
        if ordering == "vqa_only":
            assert e["euler_steps"] is None and "rfs" not in ours
        else:
            assert e["cfg_scale"] == CFG.action.cfg_scale
            assert e["euler_steps"] == (1 if ordering == "action_only" else CFG.action.euler_steps)
            assert ours["num_rated"] == len(val) and ours["num_clustered"] == 3 and ours["num_unclustered"] == 6
            assert np.isfinite(ours["rfs_frame_mean"]) and set(ours["per_cluster"]) == {"cruise", "merge"}
        if ordering == "action_only":
            assert "bleu4" not in ours and "intent_acc" not in ours
        else:   # the UNKNOWN-intent frame has no reference: left out of the language metrics and counted
            assert ours["num_language"] == len(val) - 1 and ours["num_no_reference"] == 1
            assert ours["num_intent"] == len(val) - 1
    # intervals on every row, the per-frame predictions saved next to them, language per question type
    ours = docs["vqa_first"]["rows"]["MindVLA-U1 (ours)"]
    assert docs["vqa_first"]["bootstrap"]["num_sequences"] == 2
    for sub in [ours, *ours["per_cluster"].values(), ours["no_cluster"]]:
        assert {"rfs", "gt_ade_3s", "bleu4", "intent_acc"} <= set(sub["intervals"])
    questions = docs["vqa_only"]["rows"]["MindVLA-U1 (ours)"]["per_question"]
    assert set(questions) == {"driving", "light"} and questions["light"]["num_frames"] == 2
    assert sum(q["num_frames"] for q in questions.values()) == len(val)
    assert all("bleu4" in q["intervals"] for q in questions.values())
    assert "  question light" in printed
    # a work directory compared with itself: the saved frames are reused, every difference is exactly zero
    from mindvla_jax.commands import compare as compare_cmd

    capsys.readouterr()
    cmp = tmp_path / "cmp"
    assert compare_cmd.cli([str(work), str(work), "--step", str(step), "--out", str(cmp), "--replicates", "100",
                            "--no-plot"]) == 0
    assert capsys.readouterr().out.count("reusing") == 2
    # a file saved by an evaluation on other data (--data) does not answer a request for the run's own data
    saved = sorted((work / "eval" / "val" / f"step_{step}").glob("frames_*.npz"))[0]
    _, _, meta = evaluation.load_frames(saved)
    req = meta["requested"]
    ns = argparse.Namespace(split="val", ordering=meta["ordering"], intent_source=None, cfg_scale=req["cfg_scale"],
                            euler_steps=req["euler_steps"], max_sequences=req["max_sequences"],
                            frames=req.get("frames", "all"), data=None)
    assert compare_cmd.saved_frames_match(meta, ns, step, str(work)) is None
    assert compare_cmd.saved_frames_match({**meta, "data": ["/elsewhere/val-00000-of-00001.tfrecord"]}, ns, step,
                                          str(work)) == "other data than the run's own"
    entries = [e for row in json.loads((cmp / "compare.json").read_text())["rows"].values() for e in row.values()]
    assert len(entries) > 40 and all(e["differences"]["run (2)"]["value"] == 0.0 for e in entries)
    # zero width wherever the row spans two sequences; a one-sequence row (each cluster here) has no interval
    assert all(e["differences"]["run (2)"]["half_width"] == (0.0 if e["sequences"] >= 2 else None) for e in entries)

    # the Intent-CFG fan-out: both vocabularies, the unconditional row last, one noise (scale 0: every intent
    # is the unconditional plan), adherence with intervals, the figure
    from mindvla_jax.commands import fanout as fanout_cmd
    from mindvla_jax.intents import MINDLABEL_INTENTS, WOD_INTENTS

    fan = tmp_path / "fan"
    assert fanout_cmd.cli(["--workdir", str(work), "--frames", "rated", "--max-frames", "2", "--scales", "0,1.5",
                           "--euler-steps", "1", "--replicates", "100", "--out", str(fan)]) == 0
    for vocab, classes in (("wod", WOD_INTENTS), ("mindlabel", MINDLABEL_INTENTS)):
        with np.load(fan / f"fanout_{vocab}.npz") as z:
            assert z["trajectory"].shape == (len(classes) + 1, 2, 2, 20, 2)
            assert z["intents"].tolist() == [*classes, "unconditional"] and z["scales"].tolist() == [0.0, 1.5]
            np.testing.assert_allclose(z["trajectory"][:, 0], np.broadcast_to(z["trajectory"][-1:, 0],
                                                                             z["trajectory"][:, 0].shape), atol=1e-4)
            assert np.abs(z["trajectory"][0, 1] - z["trajectory"][1, 1]).max() > 1e-5
            gt = z["ground_truth"]
            assert gt.shape == (len(classes), 2, 20, 2)
            if vocab == "wod":       # the logged future under the frame's class, the alternative under "left"
                for f, lab in enumerate(z["label"]):
                    assert np.isfinite(gt[WOD_INTENTS.index("left"), f]).all()
                    assert lab < 0 or np.allclose(gt[lab, f], z["future_xy"][f], atol=1e-5) or lab == 1
        assert (fan / f"fanout_{vocab}.png").stat().st_size > 20_000
    doc = json.loads((fan / "fanout.json").read_text())
    wod = doc["vocabularies"]["wod"]
    truth = wod["ground_truth"]
    assert truth["futures"] >= 2 and truth["per_class"]["left"] == 2
    assert {"ade_m", "gain_m", "match"} <= set(truth["scales"]["1.5"])
    # at s = 0 every plan is the unconditional one: no gain, and the match rate is the chance rate
    assert truth["scales"]["0"]["gain_m"]["value"] == pytest.approx(0.0, abs=1e-3)
    if truth["frames_with_alternatives"]:
        assert truth["scales"]["0"]["match"]["value"] == pytest.approx(truth["chance_match"])
    assert wod["chance"] == pytest.approx(1 / 3) and set(wod["scales"]) == {"0", "1.5"}
    assert {"value", "lo", "hi"} <= set(wod["scales"]["1.5"]["adherence"]) and len(doc["frames"]) == 2
    assert fanout_cmd.cli(["--workdir", str(work), "--frames", "probe:nothing", "--out", str(fan)]) == 2
    assert "no probe 'nothing'" in capsys.readouterr().err

    assert eval_cmd.cli(["--workdir", str(work), "--ordering", "action_first", "--intent-source", "predicted"]) == 2
    assert "decodes it after the action" in capsys.readouterr().err

    # submission: every test frame exactly once, read back with the protos
    meta = ["--account-name", "me@example.com", "--method-name", "mindvla-jax-tiny", "--authors", "A. One, B. Two",
            "--no-uses-public-model-pretraining", "--num-shards", "2"]
    archive = tmp_path / "sub" / "tiny.tar.gz"
    args = ["--workdir", str(work), "--data", str(root), "--split", "test", "--out", str(archive)] + meta
    real, recorded = evaluation.predict, []
    monkeypatch.setattr(evaluation, "predict", lambda *a, **kw: recorded.append(real(*a, **kw)) or recorded[-1])
    assert submit_cmd.cli(args) == 0
    preds, info = read_submission(archive)
    assert set(preds) == {f.name for f in test} and len(preds) == len(test)
    assert all(p.shape == (20, 2) and np.all(np.isfinite(p)) for p in preds.values())
    assert info.authors == ("A. One", "B. Two") and not info.uses_public_model_pretraining
    n_params = submit_cmd.parameter_count(load_for_eval(work).params)      # --num-model-parameters auto
    assert info.num_model_parameters == format_num_parameters(n_params) and n_params > 100_000
    summary = json.loads((work / "submission_test.json").read_text())
    assert summary["frames"] == len(test) and summary["shards"] == 2 and summary["step"] == tcfg.steps

    # a prediction that misses a frame and repeats another is refused before anything is written
    def broken(*a, **kw):            # the recorded prediction with frame 0's name replaced by frame 1's
        names = np.asarray(recorded[0]["frame_name"]).copy()
        names[0] = names[1]
        return {**recorded[0], "frame_name": names}

    monkeypatch.setattr(evaluation, "predict", broken)
    bad = tmp_path / "sub" / "bad.tar.gz"
    capsys.readouterr()
    assert submit_cmd.cli(["--workdir", str(work), "--data", str(root), "--split", "test", "--out", str(bad)] +
                          meta) == 2
    err = capsys.readouterr().err
    assert f"predicted more than once: '{test[1].name}'" in err and f"not predicted: '{test[0].name}'" in err
    assert not bad.exists() and not list((tmp_path / "sub").glob(".submit-*"))
