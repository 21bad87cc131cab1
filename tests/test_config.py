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
