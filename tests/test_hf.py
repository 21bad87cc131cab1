"""Hugging Face checkpoint loading, export and logits parity against tiny random PyTorch Qwen3-VL models."""

import json
import os
import shutil

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mindvla_jax import hf
from mindvla_jax import config as C
from mindvla_jax.config import MoTConfig
from mindvla_jax.hf import prompt
from tests import hf_tiny

torch = pytest.importorskip("torch")

TOL = 1e-4
IMG, VS, VE = hf_tiny.IDS["image_token_id"], hf_tiny.IDS["vision_start_token_id"], hf_tiny.IDS["vision_end_token_id"]


@pytest.fixture(scope="module", params=sorted(hf_tiny.CONFIGS))
def tiny(request, tmp_path_factory):
    model = hf_tiny.build(request.param)
    path = hf_tiny.save(model, tmp_path_factory.mktemp(request.param))
    cfg, params = hf.load(path)
    return request.param, model, path, cfg, params


def _logits(cfg, params, *args, **kw):
    with jax.default_matmul_precision("highest"):
        return np.asarray(hf.vlm_logits(cfg, params, *args, **kw))


def _image_batch(cfg, rng):
    """Two rows, three images (6x10, 4x4, 2x6 patches), row 1 left-padded by 5."""
    def run(n):
        return [VS] + [IMG] * n + [VE]

    grid = np.array([[1, 6, 10], [1, 4, 4], [1, 2, 6]])
    n = [int(t * h * w // 4) for t, h, w in grid]
    text = lambda k: list(rng.integers(0, 140, k))
    row0 = text(3) + run(n[0]) + text(2) + run(n[1]) + text(4)
    row1 = text(2) + run(n[2]) + text(3)
    pad = len(row0) - len(row1)
    ids = np.array([row0, [0] * pad + row1])
    mask = np.array([[1] * len(row0), [0] * pad + [1] * len(row1)])
    pv = rng.standard_normal((int((grid[:, 0] * grid[:, 1] * grid[:, 2]).sum()),
                              cfg.vision.in_channels * cfg.vision.temporal_patch_size * cfg.vision.patch_size ** 2))
    return ids, pv.astype(np.float32), grid, mask


def test_config_translation(tiny):
    name, model, _, cfg, _ = tiny
    tc, vc = model.config.text_config, model.config.vision_config
    assert (cfg.text.hidden_size, cfg.text.num_heads, cfg.text.num_kv_heads, cfg.text.head_dim) == (
        tc.hidden_size, tc.num_attention_heads, tc.num_key_value_heads, tc.head_dim)
    assert cfg.text.mrope_section == tuple(tc.rope_parameters["mrope_section"])
    assert cfg.text.rope_theta == tc.rope_parameters["rope_theta"]
    assert cfg.text.tie_word_embeddings == model.config.tie_word_embeddings
    assert cfg.text.attention_bias == tc.attention_bias
    assert cfg.vision.deepstack_visual_indexes == tuple(vc.deepstack_visual_indexes)
    assert (cfg.tokens.image_pad_id, cfg.tokens.vision_start_id, cfg.tokens.vision_end_id) == (IMG, VS, VE)
    assert cfg.mot.groups == ("VLMSA",)


def test_logits_match_hf_images_and_padding(tiny):
    """Several images of different sizes in one row, a left-padded second row: vision embeds scattered into
    the image tokens, DeepStack, M-RoPE index and padding all as HF."""
    _, model, _, cfg, params = tiny
    ids, pv, grid, mask = _image_batch(cfg, np.random.default_rng(0))
    ref = hf_tiny.hf_forward(model, ids, pv, grid, mask)
    ours = _logits(cfg, params, ids, pv, grid, mask)
    valid = mask.astype(bool)
    assert hf_tiny.rel_err(ours[valid], ref[valid]) <= TOL

    ids_t = torch.as_tensor(ids)
    ref_pos, ref_delta = model.model.get_rope_index(ids_t, (ids_t == IMG).int(), torch.as_tensor(grid),
                                                    attention_mask=torch.as_tensor(mask))
    pos, delta = hf.rope_index(cfg, ids, grid, mask)
    np.testing.assert_array_equal(pos, ref_pos.numpy())
    np.testing.assert_array_equal(delta, ref_delta.numpy()[:, 0])


def test_logits_match_hf_text_only(tiny):
    """No image: HF positions are arange even over padding (no M-RoPE index is computed)."""
    _, model, _, cfg, params = tiny
    ids = np.random.default_rng(1).integers(0, 140, (2, 9))
    mask = np.ones_like(ids)
    mask[1, :3] = 0
    ref = hf_tiny.hf_forward(model, ids, attention_mask=mask)
    ours = _logits(cfg, params, ids, attention_mask=mask)
    valid = mask.astype(bool)
    assert hf_tiny.rel_err(ours[valid], ref[valid]) <= TOL


def test_export_round_trip(tiny, tmp_path):
    """save() -> transformers loads the same tensors and gives the same logits; load() gives the same config."""
    from transformers import Qwen3VLForConditionalGeneration

    name, model, _, cfg, params = tiny
    out = str(tmp_path / "export")
    hf.save(out, cfg, params)
    back = Qwen3VLForConditionalGeneration.from_pretrained(out, attn_implementation="eager").eval()
    ref_sd, got_sd = model.state_dict(), back.state_dict()
    assert set(ref_sd) == set(got_sd)
    for k in ref_sd:
        torch.testing.assert_close(got_sd[k], ref_sd[k], rtol=0, atol=0, msg=k)
    ids, pv, grid, mask = _image_batch(cfg, np.random.default_rng(2))
    np.testing.assert_array_equal(hf_tiny.hf_forward(back, ids, pv, grid, mask),
                                  hf_tiny.hf_forward(model, ids, pv, grid, mask))
    cfg2, _ = hf.load(out)
    assert cfg2 == cfg


def test_sharded_and_bfloat16_load(tiny, tmp_path):
    _, model, path, cfg, params = tiny
    model.save_pretrained(str(tmp_path), max_shard_size="40KB")
    assert os.path.exists(tmp_path / "model.safetensors.index.json")
    cfg2, sharded = hf.load(str(tmp_path))
    chex.assert_trees_all_equal(sharded, params)
    cfg16, p16 = hf.load(path, dtype="bfloat16")
    assert cfg16.dtype == cfg16.param_dtype == "bfloat16"
    assert {x.dtype for x in jax.tree.leaves(p16)} == {jnp.dtype(jnp.bfloat16)}


def test_corrupted_checkpoint_lists_every_problem(tiny, tmp_path):
    from safetensors.numpy import load_file, save_file

    _, _, path, _, _ = tiny
    for f in os.listdir(path):
        shutil.copy(os.path.join(path, f), tmp_path / f)
    tensors = load_file(str(tmp_path / "model.safetensors"))
    del tensors["model.visual.blocks.1.attn.qkv.weight"]
    tensors["model.language_model.layers.0.mlp.up_proj.weight"] = np.zeros((3, 3), np.float32)
    tensors["model.language_model.layers.0.self_attn.extra.weight"] = np.zeros((2,), np.float32)
    save_file(tensors, str(tmp_path / "model.safetensors"))
    with pytest.raises(hf.CheckpointError) as err:
        hf.load(str(tmp_path))
    msg = str(err.value)
    assert "3 problem(s)" in msg and "model.safetensors" in msg and str(tmp_path) in msg
    assert "missing tensor model.visual.blocks.1.attn.qkv.weight" in msg
    assert "model.language_model.layers.0.mlp.up_proj.weight" in msg and "(3, 3)" in msg
    assert "unexpected tensor model.language_model.layers.0.self_attn.extra.weight" in msg


def test_lm_head_tying(tiny, tmp_path):
    """Tied: a stored lm_head equal to the embedding is accepted, a different one rejected. Untied: required."""
    from safetensors.numpy import load_file, save_file

    _, _, path, cfg, params = tiny
    for f in os.listdir(path):
        shutil.copy(os.path.join(path, f), tmp_path / f)
    tensors = load_file(str(tmp_path / "model.safetensors"))
    emb = tensors["model.language_model.embed_tokens.weight"]
    if cfg.text.tie_word_embeddings:
        save_file(dict(tensors, **{"lm_head.weight": emb}), str(tmp_path / "model.safetensors"))
        _, loaded = hf.load(str(tmp_path))
        assert "lm_head" not in loaded["text"]
        save_file(dict(tensors, **{"lm_head.weight": emb + 1}), str(tmp_path / "model.safetensors"))
        with pytest.raises(hf.CheckpointError, match="differs from the token embedding"):
            hf.load(str(tmp_path))
    else:
        del tensors["lm_head.weight"]
        save_file(tensors, str(tmp_path / "model.safetensors"))
        with pytest.raises(hf.CheckpointError, match="missing tensor lm_head.weight"):
            hf.load(str(tmp_path))


BASE_HF = {"model_type": "qwen3_vl", "text_config": hf_tiny.CONFIGS["gqa2"]["text_config"],
           "vision_config": hf_tiny.CONFIGS["gqa2"]["vision_config"]}


def _with(sub: str, **fields):
    cfg = json.loads(json.dumps(BASE_HF))
    if sub == "rope":
        cfg["text_config"]["rope_parameters"].update(fields)
    else:
        cfg[sub].update(fields)
    return cfg


@pytest.mark.parametrize("cfg, field", [
    (_with("rope", mrope_interleaved=False), "mrope_interleaved"),
    (_with("rope", rope_type="yarn", factor=2.0), "rope_type"),
    (_with("rope", mrope_section=[4, 2, 1]), "mrope_section"),
    (_with("text_config", hidden_act="gelu"), "text_config.hidden_act"),
    (_with("vision_config", out_hidden_size=32), "vision_config.out_hidden_size"),
    (dict(BASE_HF, model_type="qwen2_vl"), "model_type"),
])
def test_unsupported_config_names_field(cfg, field):
    with pytest.raises(hf.HFConfigError, match=field):
        hf.config_from_hf(cfg, "some/config.json")


def test_legacy_rope_fields():
    """Older checkpoints: rope_theta beside rope_scaling (Qwen3-VL release format)."""
    cfg = json.loads(json.dumps(BASE_HF))
    tc = cfg["text_config"]
    del tc["rope_parameters"]
    tc["rope_theta"] = 5e6
    tc["rope_scaling"] = {"rope_type": "default", "mrope_section": [4, 2, 2], "mrope_interleaved": True}
    cfg["tie_word_embeddings"] = True
    out = hf.config_from_hf(cfg)
    assert out.text.rope_theta == 5e6 and out.text.mrope_section == (4, 2, 2) and out.text.tie_word_embeddings


# -------------------------------------------------------------------------------------- tokenizer and prompts
_tiny_tokenizer = hf_tiny.tokenizer


def test_processor_prompt_and_logits(tiny, tmp_path, monkeypatch):
    """The real Qwen3VLProcessor (tokenizer + image processor) expands the chat prompt as chat_prompt() does;
    its padded two-row batch gives the HF logits."""
    from PIL import Image
    from transformers import Qwen3VLProcessor, processing_utils
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    _, model, _, cfg, params = tiny
    _tiny_tokenizer(tmp_path)
    tok = prompt.load_tokenizer(str(tmp_path))
    v = cfg.vision
    improc = Qwen2VLImageProcessorPil(patch_size=v.patch_size, merge_size=v.spatial_merge_size,
                                      temporal_patch_size=v.temporal_patch_size, image_mean=list(v.image_mean),
                                      image_std=list(v.image_std), do_resize=False)
    # The processor insists on a video processor (torchvision, absent here); images do not need one.
    monkeypatch.setattr(processing_utils.ProcessorMixin, "check_argument_for_proper_class", lambda *a: None)
    proc = Qwen3VLProcessor(image_processor=improc, tokenizer=tok, video_processor=None)
    p = v.patch_size
    rng = np.random.default_rng(3)
    sizes = [(6 * p, 10 * p), (4 * p, 4 * p), (2 * p, 6 * p)]
    imgs = [Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)) for h, w in sizes]
    q0, q1 = "what should the car do ?", "turn left ."
    raw = [prompt.chat_prompt(q0, [1, 1]),  # one pad per image: the processor expands them
           prompt.chat_prompt(q1, [1])]
    batch = proc(text=raw, images=[imgs[:2], imgs[2:]], return_tensors="np", padding=True)
    grid = batch["image_grid_thw"]
    n_tok = [prompt.image_token_count(v, tuple(g)) for g in grid]
    ours0 = tok.encode(prompt.chat_prompt(q0, n_tok[:2]), add_special_tokens=False)
    ours1 = tok.encode(prompt.chat_prompt(q1, n_tok[2:]), add_special_tokens=False)
    mask = batch["attention_mask"].astype(bool)
    assert batch["input_ids"][0][mask[0]].tolist() == ours0
    assert batch["input_ids"][1][mask[1]].tolist() == ours1

    ref = hf_tiny.hf_forward(model, batch["input_ids"], batch["pixel_values"], grid, batch["attention_mask"])
    got = _logits(cfg, params, batch["input_ids"], batch["pixel_values"], grid, batch["attention_mask"])
    assert hf_tiny.rel_err(got[mask], ref[mask]) <= TOL


def test_driving_prompt_format(tmp_path):
    from mindvla_jax.config import TokenConfig

    _tiny_tokenizer(tmp_path)
    tok = prompt.load_tokenizer(str(tmp_path))
    tokens = prompt.token_config(tok, TokenConfig(question_len=8, answer_len=5), vocab_size=160)
    assert (tokens.image_pad_id, tokens.vision_start_id, tokens.vision_end_id) == (150, 152, 153)
    assert (tokens.pad_id, tokens.answer_start_id, tokens.eos_id) == (154, 155, 156)
    assert tokens.intent_token_ids == (157, 158, 159)
    assert prompt.image_placeholder_ids(tokens, 3) == [152, 150, 150, 150, 153]
    enc = prompt.prompt_encoder(tok, tokens)
    out = enc.encode("what should the car do ?", "<|intent_left|> turn left . slow down")
    assert out["question_ids"].tolist() == [1, 2, 3, 4, 5, 6, 154, 154] and out["question_mask"].sum() == 6
    assert out["answer_ids"].tolist() == [155, 158, 7, 8, 156] and out["answer_mask"].all()  # eos kept
    assert enc.decode_intent(out["answer_ids"]) == 1
    with pytest.raises(ValueError, match="embedding table"):
        prompt.add_intent_tokens(tok, vocab_size=158)


def test_mot_from_dense_keeps_group0(tmp_path):
    """Group 0 is the loaded layer: tokens routed to it give the dense logits; the action group is new with its
    own widths. (Config-independent: one config, the one with attention biases.)"""
    from mindvla_jax.model import backbone

    cfg, params = hf.load(hf_tiny.save(hf_tiny.build("gqa6_tied_bias"), tmp_path))
    mot = MoTConfig(groups=("VL", "MSA"), num_heads=(None, 2), intermediate_size=(None, 24))
    mcfg, mparams = hf.mot_from_dense(cfg, params, jax.random.key(0), mot)
    t, d = cfg.text, cfg.text.head_dim
    g0, g1 = mparams["text"]["layers"]["group_0"], mparams["text"]["layers"]["group_1"]
    assert g0 is params["text"]["layers"]["group_0"]
    L = t.num_layers
    assert g1["q_proj"]["kernel"].shape == (L, t.hidden_size, 2 * d) and g1["mlp"]["up"]["kernel"].shape[2] == 24
    assert g1["k_proj"]["kernel"].shape == (L, t.hidden_size, t.num_kv_heads * d)

    ids = np.random.default_rng(4).integers(0, 140, (1, 6))
    x = backbone.embed_tokens(params["text"], jnp.asarray(ids))
    pos = jnp.broadcast_to(jnp.arange(6), (3, 1, 6))
    mask = jnp.tril(jnp.ones((1, 6, 6), bool))
    fwd = jax.jit(backbone.forward, static_argnums=(1, 5))
    with jax.default_matmul_precision("highest"):
        dense, _ = fwd(params["text"], cfg, x, pos, mask, None)
        mixed, _ = fwd(mparams["text"], mcfg, x, pos, mask, backbone.groups_for_modalities(mcfg, "LLLLLA"))
    np.testing.assert_allclose(mixed[:, :5], dense[:, :5], rtol=1e-6, atol=1e-6)
    assert not np.allclose(mixed[:, 5], dense[:, 5])
    # Export writes the dense VLM (group 0 + vision); the action group has no HF counterpart.
    hf.save(str(tmp_path / "export"), mcfg, mparams)
    _, back = hf.load(str(tmp_path / "export"))
    chex.assert_trees_all_equal(back, params)


# ------------------------------------------------------------------------------ mindvla train --init-from
def _hf_dir(tmp_path, name="gqa2", extra=0):
    """A tiny random HF Qwen3-VL directory with its tokenizer: what a user downloads."""
    model = hf_tiny.build(name)
    path = hf_tiny.save(model, tmp_path / "hf")
    hf_tiny.tokenizer(path, extra=extra)
    return model, path


def test_init_resolution_takes_the_backbone_from_the_checkpoint(tmp_path):
    """Dims from config.json, the rest from the preset; the tokenizer gains the intent tokens, and the
    vocabulary grows only when they do not fit. A command-line backbone field that disagrees is an error
    naming both fields; a tokenizer whose image token is not config.json's is refused."""
    from mindvla_jax.config import get_model_config
    from mindvla_jax.hf import init as hfinit

    model, path = _hf_dir(tmp_path)
    preset = get_model_config("tiny")
    res = hfinit.resolve(preset, path)
    cfg, tc = res.config, model.config.text_config
    assert (cfg.text.intermediate_size, cfg.text.tie_word_embeddings) == (tc.intermediate_size, False)
    assert cfg.mot == preset.mot and cfg.memory == preset.memory and cfg.vision.frozen == preset.vision.frozen
    assert cfg.tokens.intent_token_ids == (157, 158, 159)  # the WOD intents fit the 160 rows ...
    # ... the 20 MindLabel intents follow them and grow the table
    assert cfg.tokens.mindlabel_token_ids == tuple(range(160, 180)) and cfg.text.vocab_size == 180
    assert (cfg.tokens.answer_start_id, cfg.tokens.eos_id, cfg.tokens.image_pad_id) == (155, 156, IMG)
    assert res.report["from_checkpoint"]["text.intermediate_size"] == [128, 96]
    with pytest.raises(hf.HFConfigError, match=r"--model.text.intermediate_size 128.*text_config.intermediate_size"):
        hfinit.resolve(preset, path, user_set=("text.intermediate_size",))
    tok_cfg = json.loads(open(os.path.join(path, "config.json")).read())
    tok_cfg["image_token_id"] = 149
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump(tok_cfg, f)
    with pytest.raises(hf.HFConfigError, match="image_token_id"):
        hfinit.resolve(preset, path)


def test_new_token_rows_are_the_mean_of_the_pretrained_rows():
    from mindvla_jax.hf import init as hfinit

    x = np.arange(12, dtype=np.float32).reshape(4, 3)
    out = hfinit.grow_rows(x, 6, lo=3, hi=6)  # rows 0-2 pretrained, 3 an unused-until-now row, 4-5 appended
    np.testing.assert_array_equal(out[:3], x[:3])
    np.testing.assert_allclose(out[3:], np.broadcast_to(x[:3].mean(0), (3, 3)))
    head = hfinit.grow_rows(x.T, 5, lo=4, hi=5, axis=1)  # an untied LM head kernel [H, V]
    np.testing.assert_array_equal(head[:, :4], x.T)
    np.testing.assert_allclose(head[:, 4], x.mean(0))


@pytest.mark.slow
def test_init_from_train_export_round_trip(tmp_path, capsys):
    """The user path end to end: `mindvla train --init-from` a tiny random HF model whose tokenizer has no room
    for the intent tokens (the table grows, new rows = mean), a few steps, `mindvla export`, transformers.

    * Step 0 (written at once) is the checkpoint: its dense VLM gives transformers' logits (1e-4) for the same
      model resized the same way, and holds exactly the checkpoint's tensors.
    * The export after training loads in transformers with our logits at the trained params (1e-4), and its
      tokenizer has the intent tokens at the config's ids; training did change the backbone.
    * The same command without --init-from resumes from the record (nothing re-initialised)."""
    from transformers import AutoTokenizer, Qwen3VLForConditionalGeneration

    from mindvla_jax.commands import export as export_cmd
    from mindvla_jax.commands import train as train_cmd
    from mindvla_jax.data.prompt import INTENT_TOKENS
    from mindvla_jax.hf import init as hfinit
    from mindvla_jax.train import checkpoint as ckpt

    model, path = _hf_dir(tmp_path, extra=3)  # tokenizer of 160 = the table's rows: intents at 160..162
    work, out = str(tmp_path / "work"), str(tmp_path / "export")
    # One frame per step keeps the (unrolled) compile small; the ViT frozen as in the 2B preset.
    args = ["--config", "tiny", "--workdir", work, "--steps", "2", "--checkpoint-every", "0", "--no-progress",
            "--train.window", "1", "--model.vision.frozen", "True"]
    assert train_cmd.cli(args + ["--init-from", path]) == 0
    record = json.loads(open(os.path.join(work, "init_from.json")).read())
    assert record["vocab"]["model_rows"] == 183 and record["tokens"]["intent_token_ids"] == [160, 161, 162]
    assert record["tokens"]["mindlabel_token_ids"] == list(range(163, 183))  # MindLabel after the WOD intents

    # Step 0 against transformers, resized and mean-initialised the same way.
    first = ckpt.load_for_eval(work, step=0)
    cfg0, p0 = hf.dense_view(first.model_cfg, first.params)
    res = hfinit.resolve(C.get_model_config("tiny"), path)
    chex.assert_trees_all_close(p0, hfinit.pretrained_params(res), rtol=0, atol=0)
    model.resize_token_embeddings(183)
    with torch.no_grad():
        for w in (model.get_input_embeddings().weight, model.lm_head.weight):
            w[160:] = w[:160].double().mean(0).float()
    ids, pv, grid, mask = _image_batch(cfg0, np.random.default_rng(5))
    ids[0, :3] = [160, 161, 162]  # the new tokens as inputs too
    valid = mask.astype(bool)
    ref = hf_tiny.hf_forward(model, ids, pv, grid, mask)
    assert hf_tiny.rel_err(_logits(cfg0, p0, ids, pv, grid, mask)[valid], ref[valid]) <= TOL

    # Export after training: transformers loads it and agrees with our backbone at the trained params.
    assert export_cmd.cli(["--workdir", work, "--out", out]) == 0
    report = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert report["step"] == 2 and report["exported_group"] == {"index": 0, "modalities": "VL"}
    assert "text/layers/group_1" in report["left_out"] and "action" in report["left_out"]
    cfg2, p2 = hf.dense_view(ckpt.load_for_eval(work).model_cfg, ckpt.load_for_eval(work).params)
    back = Qwen3VLForConditionalGeneration.from_pretrained(out, attn_implementation="eager").eval()
    ours = _logits(cfg2, p2, ids, pv, grid, mask)
    assert hf_tiny.rel_err(ours[valid], hf_tiny.hf_forward(back, ids, pv, grid, mask)[valid]) <= TOL
    assert not np.allclose(ours[valid], ref[valid], atol=1e-3)  # the steps trained the backbone
    chex.assert_trees_all_equal(p2["vision"]["blocks"], p0["vision"]["blocks"])  # ... but not the frozen ViT
    tok = AutoTokenizer.from_pretrained(out)
    assert tok.convert_tokens_to_ids(list(INTENT_TOKENS)) == list(cfg2.tokens.intent_token_ids) == [160, 161, 162]

    # Resume without --init-from: the record rebuilds the config, the checkpoint is restored as it is.
    assert train_cmd.cli(args) == 0
    assert json.loads(open(os.path.join(work, "train_summary.json")).read())["step"] == 2


def test_init_from_qwen3vl_2b_resolves_to_the_2b_preset(tmp_path):
    """Qwen3-VL-2B-Instruct's config.json and a tokenizer of the stock length (151669: its added tokens end
    at ``</think>`` = 151668) resolve to exactly the ``qwen3vl-2b`` preset: no dimension differs, the intent
    tokens land on the preset's ids inside the 151936-row table, and nothing grows. (No weights are read.)"""
    from tokenizers import Tokenizer, models
    from transformers import PreTrainedTokenizerFast

    from mindvla_jax.hf import init as hfinit

    text = dict(attention_bias=False, head_dim=128, hidden_act="silu", hidden_size=2048, intermediate_size=6144,
                model_type="qwen3_vl_text", num_attention_heads=16, num_hidden_layers=28, num_key_value_heads=8,
                rms_norm_eps=1e-6, rope_scaling=dict(mrope_interleaved=True, mrope_section=[24, 20, 20],
                                                     rope_type="default"),
                rope_theta=5000000, tie_word_embeddings=True, vocab_size=151936)
    vision = dict(deepstack_visual_indexes=[5, 11, 17], depth=24, hidden_act="gelu_pytorch_tanh", hidden_size=1024,
                  in_channels=3, intermediate_size=4096, model_type="qwen3_vl", num_heads=16,
                  num_position_embeddings=2304, out_hidden_size=2048, patch_size=16, spatial_merge_size=2,
                  temporal_patch_size=2)
    with open(tmp_path / "config.json", "w") as f:
        json.dump(dict(architectures=["Qwen3VLForConditionalGeneration"], model_type="qwen3_vl", text_config=text,
                       vision_config=vision, tie_word_embeddings=True, image_token_id=151655,
                       video_token_id=151656, vision_start_token_id=151652, vision_end_token_id=151653), f)
    specials = {151643: prompt.PAD, 151644: prompt.ANSWER_START, 151645: prompt.EOS, 151652: prompt.VISION_START,
                151653: prompt.VISION_END, 151655: prompt.IMAGE_PAD, 151656: prompt.VIDEO_PAD}
    vocab = {specials.get(i, f"t{i}"): i for i in range(151669)}
    tok = PreTrainedTokenizerFast(tokenizer_object=Tokenizer(models.WordLevel(vocab, unk_token="t0")),
                                  pad_token=prompt.PAD, eos_token=prompt.EOS,
                                  extra_special_tokens=list(specials.values()))
    tok.save_pretrained(str(tmp_path))
    preset = C.get_model_config("qwen3vl-2b")
    res = hfinit.resolve(preset, str(tmp_path))
    assert res.report["from_checkpoint"] == {} and res.report["vocab"]["model_rows"] == 151936
    assert res.config.tokens.intent_token_ids == C.QWEN3VL_INTENT_TOKEN_IDS
    assert res.config.tokens.mindlabel_token_ids == C.QWEN3VL_MINDLABEL_TOKEN_IDS == tuple(range(151672, 151692))
    assert res.config == preset
