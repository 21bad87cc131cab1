"""The learned baselines of the title claim (docs/training.md "Baselines"): the ego-only MLP planner
(``planner="ego_mlp"``, presets ``synth-tiny-ego``) and the VA model (``synth-tiny-va``: the model trained with
``action_only`` alone). Both go through the one trainer, checkpoint and evaluator; these tests pin that they
do, that their configs refuse what they cannot run, and that the VA step has no language term.
"""

from __future__ import annotations

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mindvla_jax import evaluation
from mindvla_jax.config import ConfigError, get_model_config, runnable_orderings
from mindvla_jax.train import config as TC

EGO_OVERRIDES = (("planner", "ego_mlp"), ("memory", {"enabled": False}))


def ego_tiny(**kw) -> TC.TrainConfig:
    """The ``tiny`` preset with the ego-only planner (its data shapes are tiny's)."""
    return TC.get_train_config("tiny", model_overrides=EGO_OVERRIDES, orderings=("action_only",),
                               eval_ordering="action_only", eval_intent_source="none", **kw)


# --------------------------------------------------------------------------------------------- configs
def test_presets_and_their_validation(capsys):
    ego = TC.get_train_config("synth-tiny-ego")
    st = TC.get_train_config("synth-tiny")
    cfg = ego.model_config()
    assert cfg.planner == "ego_mlp" and not cfg.memory.enabled and cfg.ego.hidden == (256, 256)
    # the same data stream and schedule as synth-tiny: only the planner (and its one ordering) differ
    same = ("cache_dir", "batch_size", "window", "frame_step_s", "steps", "lr", "warmup_steps", "stats_windows")
    assert all(getattr(ego, f) == getattr(st, f) for f in same)
    assert cfg.tokens == st.model_config().tokens and cfg.action == st.model_config().action
    va = TC.get_train_config("synth-tiny-va")
    assert va.model_config() == st.model_config() and va.orderings == ("action_only",)
    assert (va.eval_ordering, va.eval_intent_source) == ("action_only", "none")

    with pytest.raises(ConfigError, match="`planner`"):
        get_model_config("tiny", planner="transformer")
    with pytest.raises(ConfigError, match="`memory.enabled`.*no streaming memory"):
        get_model_config("synth-tiny-ego").replace(memory=get_model_config("synth-tiny").memory)
    with pytest.raises(ConfigError, match="`ego.hidden`"):
        get_model_config("synth-tiny-ego").replace(ego=type(cfg.ego)(hidden=(256, 0)))
    with pytest.raises(ConfigError, match="`orderings`.*ego-only"):
        ego.replace(orderings=("vqa_first",))
    with pytest.raises(ConfigError, match="`eval_intent_source`"):
        ego.replace(eval_intent_source="gt")
    # a VA run that would evaluate an answer it never learned is refused before training starts
    with pytest.raises(ConfigError, match="`eval_ordering`.*evaluates under \\('action_only',\\)"):
        va.replace(eval_ordering="vqa_first")

    # the config print and the round trip through the checkpoint's config.json
    from mindvla_jax.commands import config as config_cmd
    from mindvla_jax.config import ModelConfig, from_dict, to_dict

    assert config_cmd.cli(["synth-tiny-ego"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["model"]["planner"] == "ego_mlp" and printed["train"]["orderings"] == ["action_only"]
    assert from_dict(ModelConfig, json.loads(json.dumps(to_dict(cfg)))) == cfg
    assert TC.from_dict(json.loads(json.dumps(TC.to_dict(ego)))) == ego


def test_eval_settings_follow_what_the_model_was_trained_for():
    ego, vla = get_model_config("synth-tiny-ego"), get_model_config("tiny")
    s = evaluation.resolve_settings(ego)
    assert (s["ordering"], s["intent_source"], s["cfg_scale"], s["euler_steps"]) == ("action_only", "none", None, None)
    for bad in ("vqa_first", "action_first"):
        with pytest.raises(ValueError, match="ego-only planner .* has no answer; use --ordering action_only"):
            evaluation.resolve_settings(ego, bad)
    with pytest.raises(ValueError, match="takes no intent, guidance or Euler steps .*--intent-source gt"):
        evaluation.resolve_settings(ego, None, "gt")
    with pytest.raises(ValueError, match="drop --euler-steps 3"):
        evaluation.resolve_settings(ego, None, None, None, 3)
    # VA: action_only by default, an answer ordering is an error naming what it can run
    va = ("action_only",)
    assert evaluation.resolve_settings(vla, trained_orderings=va)["ordering"] == "action_only"
    with pytest.raises(ValueError, match="language head never learned an answer; use --ordering action_only"):
        evaluation.resolve_settings(vla, "vqa_first", trained_orderings=va)
    # trained on answers alone: no action ordering
    with pytest.raises(ValueError, match="action head never learned an action; use --ordering vqa_only"):
        evaluation.resolve_settings(vla, "action_only", trained_orderings=("vqa_only",))
    # the full model and one trained on a single answer ordering run everything, vqa_first by default
    for trained in (TC.ORDERINGS, ("vqa_first",)):
        assert runnable_orderings("vla", trained) == TC.ORDERINGS
        assert evaluation.resolve_settings(vla, trained_orderings=trained)["ordering"] == "vqa_first"
    names = {evaluation.model_row_name(ego), evaluation.model_row_name(vla, va), evaluation.model_row_name(vla)}
    assert names == {"ego-only MLP", "VA (action_only)", "MindVLA-U1 (ours)"}


# ---------------------------------------------------------------------------------------- the VA step
def test_va_orderings_count_no_answer_token():
    """The fast half of the check below: the step's loss normaliser counts no answer token under the VA
    preset's orderings (it would under any ordering with an answer segment)."""
    from mindvla_jax.model import model as M
    from mindvla_jax.train.source import RandomSource

    cfg = get_model_config("tiny")
    frames = next(RandomSource(cfg, 2, 1, seed=3))
    va = TC.get_train_config("synth-tiny-va")
    counts = [M.loss_counts(cfg, frames, o) for o in va.orderings]
    assert all(float(ar) == 0 and float(fm) > 0 for ar, fm in counts)
    assert float(M.loss_counts(cfg, frames, "vqa_first")[0]) > 0         # the same batch has answer tokens


@pytest.mark.slow
def test_va_step_has_no_language_term():
    """The VA step's gradient does not depend on the answer tokens at all (no answer segment, so no language
    loss): a VA preset whose orderings kept any answer would fail here. Slow: one compile of the tiny
    model's gradient: 33 s on a quiet machine, 65-95 s with the 2 cores shared."""
    from mindvla_jax import memory as mem
    from mindvla_jax.train import state as S
    from mindvla_jax.train import step as ST
    from mindvla_jax.train.source import RandomSource

    va = TC.get_train_config("synth-tiny-va")
    cfg = get_model_config("tiny")
    tcfg = TC.get_train_config("tiny", batch_size=2, window=1, orderings=va.orderings)
    batch = {k: jnp.asarray(v) for k, v in next(RandomSource(cfg, 2, 1, seed=3)).items()}
    params = S.init_params(jax.random.PRNGKey(0), cfg)[0]
    fn = jax.jit(ST.make_grad_fn(cfg, tcfg))      # one compile, called twice

    def grads(answer_ids):
        g, sums, _ = fn(params, dict(batch, answer_ids=answer_ids), mem.empty_channel(cfg, 2), jax.random.PRNGKey(1))
        return g, sums["action_only"]

    g, sums = grads(batch["answer_ids"])
    assert float(sums["ar_count"]) == 0 and float(sums["ar_sum"]) == 0 and float(sums["fm_count"]) > 0
    g2, _ = grads((batch["answer_ids"] + 7) % cfg.text.vocab_size)
    assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(g), jax.tree.leaves(g2)))
    # the tied embedding (the LM head) still learns from the question tokens, never from an answer
    assert float(jnp.abs(g["text"]["embed"]["embedding"]).sum()) > 0


# ----------------------------------------------------------------------------- the ego-only planner
def test_ego_planner_trains_checkpoints_and_resumes(tmp_path, capsys):
    from mindvla_jax.train import trainer
    from mindvla_jax.train.logging import read_jsonl

    tcfg = ego_tiny(steps=16, checkpoint_every=8, lr=3e-3)
    dev = jax.devices()[:1]
    a = trainer.train(tcfg, tmp_path / "a", mesh_spec="fsdp=1", devices=dev, progress=False)
    recs = [r for r in read_jsonl(tmp_path / "a" / "metrics.jsonl") if "loss" in r]
    loss = np.array([r["loss"] for r in recs])
    assert a["step"] == 16 and len(loss) == 16
    assert loss[-4:].mean() < 0.6 * loss[:4].mean(), loss          # it learns
    assert all(r["loss_ar"] == 0 and r["answer_tokens"] == 0 for r in recs)   # no language term
    assert "tokens_per_s" not in recs[-1]                            # no backbone tokens to count
    # the parameter tree is the MLP and the statistics only: no vision, text, action head or memory
    from mindvla_jax.train.checkpoint import load_for_eval

    params = load_for_eval(tmp_path / "a").params
    assert set(params) == {"ego", "action_stats"} and float(params["action_stats"]["std"][0]) != 1.0
    # no backbone to export, nor to initialise from a Hugging Face checkpoint: said, not a KeyError
    from mindvla_jax.commands import export as export_cmd
    from mindvla_jax.commands import train as train_cmd

    assert export_cmd.cli(["--workdir", str(tmp_path / "a"), "--out", str(tmp_path / "hf")]) == 2
    assert train_cmd.cli(["--config", "synth-tiny-ego", "--workdir", str(tmp_path / "c"),
                          "--init-from", str(tmp_path / "no-such-hf-dir")]) == 2
    err = capsys.readouterr().err
    assert "'ego_mlp' planner, which has no backbone" in err and "--init-from loads a Qwen3-VL backbone" in err
    # stopped after 8 steps and resumed: the same numbers as the straight run
    trainer.train(tcfg, tmp_path / "b", mesh_spec="fsdp=1", devices=dev, progress=False, stop_after=8)
    b = trainer.train(tcfg, tmp_path / "b", mesh_spec="fsdp=1", devices=dev, progress=False)
    resumed = [r for r in read_jsonl(tmp_path / "b" / "metrics.jsonl") if "loss" in r]
    assert b["step"] == 16 and [r["step"] for r in resumed][-8:] == list(range(9, 17))
    np.testing.assert_allclose([r["loss"] for r in resumed][-8:], loss[-8:], rtol=1e-5)


def test_ego_planner_train_and_eval_commands(tmp_path, capsys):
    """``mindvla train`` (with the in-training evaluation) and ``mindvla eval`` on a work directory of the
    ego-only planner, on tiny WOD-format shards: its row has trajectory columns only."""
    from test_eval import _write_data

    from mindvla_jax.commands import eval as eval_cmd
    from mindvla_jax.commands import train as train_cmd

    root, work = tmp_path / "wod", tmp_path / "run"
    val, _ = _write_data(root)
    args = ["--config", "tiny", "--workdir", str(work), "--no-progress", "--steps", "3", "--checkpoint-every", "3",
            "--model.planner", "ego_mlp", "--model.memory.enabled", "False", "--train.orderings", "action_only",
            "--train.eval_ordering", "action_only", "--train.eval_intent_source", "none",
            "--train.data", "wod", "--train.data_dir", str(root), "--train.eval_sequences", "2",
            "--train.stats_windows", "4"]
    assert train_cmd.cli(args) == 0
    assert "ego-only MLP" in capsys.readouterr().out                  # the in-training evaluation's table
    assert eval_cmd.cli(["--workdir", str(work)]) == 0                # default ordering: action_only
    out = work / "eval" / "val" / "step_3"
    doc = json.loads((out / "metrics_action_only_none.json").read_text())
    e, row = doc["eval"], doc["rows"]["ego-only MLP"]
    assert (e["ordering"], e["planner"], e["model_row"], e["frames"]) == ("action_only", "ego_mlp", "ego-only MLP",
                                                                       len(val))
    assert e["cfg_scale"] is None and e["euler_steps"] is None and e["trained_orderings"] == ["action_only"]
    assert np.isfinite(row["rfs_frame_mean"]) and row["num_rated"] == len(val) and np.isfinite(row["gt_ade_3s"])
    lang = [k for k in row if k.startswith(("bleu", "rouge", "intent", "num_language", "num_intent"))]
    assert not lang, lang
    assert set(doc["rows"]) == {"ego-only MLP", "constant velocity", "logged future"}
    capsys.readouterr()
    assert eval_cmd.cli(["--workdir", str(work), "--ordering", "vqa_first"]) == 2
    assert "ego-only planner" in capsys.readouterr().err
