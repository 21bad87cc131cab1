"""Translation between a Hugging Face ``Qwen3VLConfig`` (config.json) and this project's :class:`ModelConfig`.

Only the text, vision and token-id pieces come from the checkpoint; MoT is dense (one group), and the
memory, action and prompt-size pieces keep their defaults (adjusted only where the checkpoint's sizes force
it). Values the port cannot reproduce exactly raise :class:`HFConfigError` naming the config.json field.

Rotary parameters are read from ``rope_parameters`` (transformers >= 5) or from the older ``rope_theta`` +
``rope_scaling`` pair, with the same precedence and defaults as transformers: ``mrope_section`` defaults to
(24, 20, 20), the text ``rope_theta`` to 500000, the vision one to 10000.
"""

from __future__ import annotations

import json
import math
import os

from mindvla_jax.config import (ConfigError, MemoryConfig, ModelConfig, MoTConfig, TextConfig, TokenConfig,
                                VisionConfig)

HF_TEXT_DEFAULT_THETA = 500000.0
HF_VISION_DEFAULT_THETA = 10000.0


class HFConfigError(ConfigError):
    """A config.json field holds a value this port does not support."""


def _err(file: str, field: str, msg: str):
    raise HFConfigError(f"{file}: field `{field}` {msg}")


def _rope(sub: dict, file: str, prefix: str) -> dict:
    rp = sub.get("rope_parameters") or sub.get("rope_scaling") or {}
    if not isinstance(rp, dict):
        _err(file, f"{prefix}.rope_parameters", f"must be a dict, got {rp!r}")
    return rp


def config_from_hf(hf: dict, file: str = "config.json", dtype: str = "float32") -> ModelConfig:
    """ModelConfig from the parsed config.json of a ``Qwen3VLForConditionalGeneration`` checkpoint."""
    mt = hf.get("model_type")
    if mt != "qwen3_vl":
        _err(file, "model_type", f"must be 'qwen3_vl' (Qwen3VLForConditionalGeneration), got {mt!r}")
    tc, vc = hf.get("text_config") or {}, hf.get("vision_config") or {}

    # ---- text
    act = tc.get("hidden_act", "silu")
    if act != "silu":
        _err(file, "text_config.hidden_act", f"must be 'silu' (the gated MLP), got {act!r}")
    rp = _rope(tc, file, "text_config")
    rope_type = rp.get("rope_type", rp.get("type", "default"))
    if rope_type != "default":
        _err(file, "text_config.rope_parameters.rope_type",
             f"only 'default' (unscaled interleaved M-RoPE) is supported, got {rope_type!r}")
    if rp.get("mrope_interleaved", True) is not True:
        _err(file, "text_config.rope_parameters.mrope_interleaved",
             "must be true: Qwen3-VL interleaves the (t, h, w) frequencies; the chunked Qwen2-VL layout is "
             "not supported")
    for key in ("partial_rotary_factor", "factor"):
        if rp.get(key, 1.0) != 1.0:
            _err(file, f"text_config.rope_parameters.{key}", f"must be 1.0, got {rp[key]!r}")
    heads = tc.get("num_attention_heads", 32)
    head_dim = tc.get("head_dim") or tc.get("hidden_size", 4096) // heads
    section = tuple(int(s) for s in rp.get("mrope_section", (24, 20, 20)))
    if len(section) != 3 or sum(section) != head_dim // 2:
        _err(file, "text_config.rope_parameters.mrope_section",
             f"must have 3 entries summing to head_dim/2={head_dim // 2}, got {list(section)}")
    tie = hf.get("tie_word_embeddings", tc.get("tie_word_embeddings", False))
    text = TextConfig(
        vocab_size=tc.get("vocab_size", 151936),
        hidden_size=tc.get("hidden_size", 4096),
        intermediate_size=tc.get("intermediate_size", 22016),
        num_layers=tc.get("num_hidden_layers", 32),
        num_heads=heads,
        num_kv_heads=tc.get("num_key_value_heads") or heads,
        head_dim=head_dim,
        rms_norm_eps=float(tc.get("rms_norm_eps", 1e-6)),
        rope_theta=float(rp.get("rope_theta", tc.get("rope_theta", HF_TEXT_DEFAULT_THETA))),
        mrope_section=section,
        mrope_interleaved=True,
        tie_word_embeddings=bool(tie),
        attention_bias=bool(tc.get("attention_bias", False)),
    )

    # ---- vision
    vrp = _rope(vc, file, "vision_config")
    vrt = vrp.get("rope_type", vrp.get("type", "axial"))
    if vrt not in ("axial", "default"):
        _err(file, "vision_config.rope_parameters.rope_type", f"must be 'axial', got {vrt!r}")
    for key in ("patch_size", "temporal_patch_size"):
        if isinstance(vc.get(key), (list, tuple)):
            _err(file, f"vision_config.{key}", f"must be one integer, got {vc[key]!r}")
    vact = vc.get("hidden_act", "gelu_pytorch_tanh")
    if vact not in ("gelu_pytorch_tanh", "gelu", "silu"):
        _err(file, "vision_config.hidden_act", f"gelu_pytorch_tanh, gelu or silu, got {vact!r}")
    vision = VisionConfig(
        depth=vc.get("depth", 27),
        hidden_size=vc.get("hidden_size", 1152),
        intermediate_size=vc.get("intermediate_size", 4304),
        num_heads=vc.get("num_heads", 16),
        in_channels=vc.get("in_channels", 3),
        patch_size=vc.get("patch_size", 16),
        temporal_patch_size=vc.get("temporal_patch_size", 2),
        spatial_merge_size=vc.get("spatial_merge_size", 2),
        out_hidden_size=vc.get("out_hidden_size", 3584),
        num_position_embeddings=vc.get("num_position_embeddings", 2304),
        deepstack_visual_indexes=tuple(vc.get("deepstack_visual_indexes", (8, 16, 24))),
        hidden_act=vact,
        rope_theta=float(vrp.get("rope_theta", vc.get("rope_theta", HF_VISION_DEFAULT_THETA))),
        frozen=True,
    )
    if vision.out_hidden_size != text.hidden_size:
        _err(file, "vision_config.out_hidden_size",
             f"must equal text_config.hidden_size={text.hidden_size}, got {vision.out_hidden_size}")

    # ---- token ids and sizes that must fit the checkpoint
    unit = vision.patch_size * vision.spatial_merge_size
    defaults = TokenConfig()
    image_size = tuple(max(unit, math.ceil(s / unit) * unit) for s in defaults.image_size)
    tokens = TokenConfig(
        image_size=image_size,
        vision_start_id=hf.get("vision_start_token_id", 151652),
        vision_end_id=hf.get("vision_end_token_id", 151653),
        image_pad_id=hf.get("image_token_id", 151655),
        video_pad_id=hf.get("video_token_id", 151656),
    )
    mem_heads = max(h for h in range(1, MemoryConfig().num_heads + 1) if text.hidden_size % h == 0)
    try:
        return ModelConfig(text=text, vision=vision, mot=MoTConfig(), tokens=tokens,
                           memory=MemoryConfig(num_heads=mem_heads), dtype=dtype, param_dtype=dtype)
    except ConfigError as e:
        raise HFConfigError(f"{file}: {e}") from e


def config_to_hf(cfg: ModelConfig) -> dict:
    """config.json content that transformers reads back into the same Qwen3-VL model (dense group 0)."""
    t, v, k = cfg.text, cfg.vision, cfg.tokens
    return {
        "architectures": ["Qwen3VLForConditionalGeneration"],
        "model_type": "qwen3_vl",
        "dtype": cfg.param_dtype,
        "image_token_id": k.image_pad_id,
        "video_token_id": k.video_pad_id,
        "vision_start_token_id": k.vision_start_id,
        "vision_end_token_id": k.vision_end_id,
        "tie_word_embeddings": t.tie_word_embeddings,
        "text_config": {
            "model_type": "qwen3_vl_text",
            "vocab_size": t.vocab_size,
            "hidden_size": t.hidden_size,
            "intermediate_size": t.intermediate_size,
            "num_hidden_layers": t.num_layers,
            "num_attention_heads": t.num_heads,
            "num_key_value_heads": t.num_kv_heads,
            "head_dim": t.head_dim,
            "hidden_act": "silu",
            "rms_norm_eps": t.rms_norm_eps,
            "attention_bias": t.attention_bias,
            "tie_word_embeddings": t.tie_word_embeddings,
            "rope_parameters": {"rope_type": "default", "rope_theta": t.rope_theta,
                                "mrope_section": list(t.mrope_section), "mrope_interleaved": True},
        },
        "vision_config": {
            "model_type": "qwen3_vl_vision",
            "depth": v.depth,
            "hidden_size": v.hidden_size,
            "intermediate_size": v.intermediate_size,
            "num_heads": v.num_heads,
            "in_channels": v.in_channels,
            "patch_size": v.patch_size,
            "temporal_patch_size": v.temporal_patch_size,
            "spatial_merge_size": v.spatial_merge_size,
            "out_hidden_size": v.out_hidden_size,
            "num_position_embeddings": v.num_position_embeddings,
            "deepstack_visual_indexes": list(v.deepstack_visual_indexes),
            "hidden_act": v.hidden_act,
            "rope_parameters": {"rope_type": "axial", "rope_theta": v.rope_theta},
        },
    }


def preprocessor_from_hf(pre: dict, vision: VisionConfig, file: str) -> VisionConfig:
    """Pixel normalisation from preprocessor_config.json; its patch sizes must agree with the model's."""
    for key, ours in (("patch_size", vision.patch_size), ("temporal_patch_size", vision.temporal_patch_size),
                      ("merge_size", vision.spatial_merge_size)):
        if key in pre and pre[key] != ours:
            _err(file, key, f"is {pre[key]!r} but the model's vision_config says {ours}")
    from dataclasses import replace

    return replace(vision, image_mean=tuple(float(x) for x in pre.get("image_mean", vision.image_mean)),
                   image_std=tuple(float(x) for x in pre.get("image_std", vision.image_std)))


def read_config(path: str, dtype: str = "float32") -> ModelConfig:
    """ModelConfig of a local HF model directory (config.json, and preprocessor_config.json when present)."""
    file = os.path.join(path, "config.json")
    if not os.path.exists(file):
        raise HFConfigError(f"{path}: no config.json")
    with open(file) as f:
        cfg = config_from_hf(json.load(f), file, dtype)
    pre_file = os.path.join(path, "preprocessor_config.json")
    if os.path.exists(pre_file):
        with open(pre_file) as f:
            cfg = cfg.replace(vision=preprocessor_from_hf(json.load(f), cfg.vision, pre_file))
    return cfg
