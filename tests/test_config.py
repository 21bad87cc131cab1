import pytest

from mindvla_jax import config as C


@pytest.mark.parametrize("name", sorted(C.MODEL_PRESETS))
def test_presets_validate_and_round_trip(name):
    cfg = C.get_model_config(name)
    assert C.from_dict(C.ModelConfig, C.to_dict(cfg)) == cfg
    hash(cfg)  # usable as a static jit argument


def test_paper_dimensions():
    cfg = C.get_model_config("qwen3vl-2b")
    assert cfg.memory.num_tokens == 128 and cfg.memory.num_entries == 2
    assert (cfg.action.horizon, cfg.action.dim) == (20, 6)
    assert cfg.mot.intermediate_size[1] == 1024 and cfg.mot.num_heads[1] == 4
    assert cfg.text.hidden_size == 2048 and cfg.vision.frozen


def test_validation_names_field():
    with pytest.raises(C.ConfigError, match="text.mrope_section"):
        C.TextConfig(head_dim=64, mrope_section=(24, 20, 20)).validate()
    with pytest.raises(C.ConfigError, match="mot.groups"):
        C.get_model_config("tiny").replace(mot=C.MoTConfig(groups=("VL", "MS"), num_heads=(None, None),
                                                          intermediate_size=(None, None)))
    with pytest.raises(C.ConfigError, match="unknown model preset"):
        C.get_model_config("nope")


def test_mindvla_config_prints_every_preset(capsys):
    """`mindvla config NAME` for every model and training preset: exit 0 and JSON that rebuilds the config."""
    import json

    from mindvla_jax.commands.config import cli
    from mindvla_jax.train import config as TC

    for name in sorted(set(C.MODEL_PRESETS) - set(TC.TRAIN_PRESETS)):
        assert cli([name]) == 0
        assert C.from_dict(C.ModelConfig, json.loads(capsys.readouterr().out)) == C.get_model_config(name)
    for name in sorted(TC.TRAIN_PRESETS):
        assert cli([name]) == 0
        out = json.loads(capsys.readouterr().out)
        tcfg = TC.get_train_config(name)
        assert TC.from_dict(out["train"]) == tcfg
        assert C.from_dict(C.ModelConfig, out["model"]) == tcfg.model_config()
    assert cli(["no-such-preset"]) == 2
    assert "training presets" in capsys.readouterr().err


# ------------------------------------------------------------------------------------ command-line overrides
def test_cli_overrides_any_field_and_round_trip():
    """tyro sets any TrainConfig / nested ModelConfig field; the model's change is stored as model_overrides
    relative to the preset, so the saved config (to_dict -> from_dict) rebuilds the same model."""
    from mindvla_jax.train import config as TC

    base = TC.get_train_config("tiny")
    t = TC.cli_overrides(base, ["--model.text.num_layers", "4", "--train.lr", "3e-4", "--model.memory.mode",
                                "no_memory", "--model.mot.num-heads", "None", "1", "--train.orderings", "vqa_only",
                                "--model.vision.frozen", "True"])
    m = t.model_config()
    assert (m.text.num_layers, m.memory.mode, m.mot.num_heads, t.lr, t.orderings, m.vision.frozen) == (
        4, "no_memory", (None, 1), 3e-4, ("vqa_only",), True)
    assert m.text.hidden_size == base.model_config().text.hidden_size  # untouched fields keep the preset's
    assert dict(t.model_overrides)["text"] == (("num_layers", 4),)
    back = TC.from_dict(TC.to_dict(t))
    assert back == t and back.model_config() == m
    assert TC.cli_overrides(base, []) is base


def test_cli_overrides_name_unknown_and_invalid_fields(capsys):
    from mindvla_jax.commands import train as cmd
    from mindvla_jax.train import config as TC

    base = TC.get_train_config("tiny")
    with pytest.raises(SystemExit) as e:
        TC.cli_overrides(base, ["--model.text.num_layerz", "4"])
    assert e.value.code == 2 and "--model.text.num_layerz" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        TC.cli_overrides(base, ["--model.text.head_dim", "7"])  # validation runs on the overridden config
    assert "text.head_dim" in capsys.readouterr().err
    # Through `mindvla train`: usage errors exit 2 before anything is built; --help-fields lists the fields.
    assert cmd.cli(["--config", "tiny", "--train.no_such_field", "1"]) == 2
    assert "--train.no_such_field" in capsys.readouterr().err
    assert cmd.cli(["--config", "tiny", "--help-fields"]) == 0
    assert "--model.text.num_layers" in capsys.readouterr().out


def test_2b_preset_has_intent_ids_and_answer_room(tmp_path, capsys):
    """NTP-predicted Intent-CFG needs intent token ids (else it silently runs unconditional); without a
    tokenizer the real-data preset stops at the start with what to pass."""
    from mindvla_jax.commands import train as cmd

    cfg = C.get_model_config("qwen3vl-2b")
    assert cfg.tokens.intent_token_ids == C.QWEN3VL_INTENT_TOKEN_IDS == (151669, 151670, 151671)
    assert max(cfg.tokens.intent_token_ids) < cfg.text.vocab_size
    assert cfg.tokens.answer_len == 128 > 81  # the paper's mean answer length
    assert cmd.cli(["--config", "wod-qwen3vl-2b", "--workdir", str(tmp_path), "--data", str(tmp_path)]) == 2
    assert "--init-from" in capsys.readouterr().err


def test_train_batch_contract_is_checked_before_the_step():
    """The host-side chex check at the jit boundary names the field whose shape or dtype breaks the config's
    window spec (the compiled step itself would only report a positional argument mismatch)."""
    import numpy as np

    from mindvla_jax.train import config as TC
    from mindvla_jax.train.source import RandomSource, check_windows

    tcfg = TC.get_train_config("tiny")
    cfg = tcfg.model_config()
    batch = next(RandomSource(cfg, tcfg.batch_size, tcfg.frames_per_step, seed=0))
    assert check_windows(cfg, batch, tcfg.frames_per_step) is batch
    with pytest.raises(ValueError, match="`images`.*shape"):
        check_windows(cfg, dict(batch, images=batch["images"][:, :, :1]), tcfg.frames_per_step)
    with pytest.raises(ValueError, match="`time`.*float64"):
        check_windows(cfg, dict(batch, time=batch["time"].astype(np.float64)), tcfg.frames_per_step)
    with pytest.raises(ValueError, match="missing field `answer_ids`"):
        check_windows(cfg, {k: v for k, v in batch.items() if k != "answer_ids"}, tcfg.frames_per_step)
