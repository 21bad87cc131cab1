"""Hugging Face Qwen3-VL checkpoints: load, export, logits parity, tokenizer, MoT initialisation.

Everything reads or writes a *local* model directory; nothing is fetched from a hub.

* :func:`load` ``(path, dtype) -> (ModelConfig, {"text", "vision"})`` -- config.json (+ preprocessor_config.json)
  and one ``model.safetensors`` or shards with ``model.safetensors.index.json``. Strict: every problem with
  the tensors is reported in one :class:`CheckpointError`.
* :func:`save` ``(path, config, params)`` -- config.json + model.safetensors (+ preprocessor_config.json) that
  ``transformers`` loads as ``Qwen3VLForConditionalGeneration``. Only the dense part is exported: text
  group 0 (the context group) and the vision tower.
* :func:`vlm_logits`, :func:`rope_index` -- the HF forward pass (see :mod:`mindvla_jax.hf.vlm`).
* :func:`mot_from_dense` -- Mixture-of-Transformers initialisation from a dense checkpoint.
* :func:`dense_view` -- the dense VLM (text group 0 + vision) inside a MoT model: what is exported.
* :mod:`mindvla_jax.hf.init` -- ``mindvla train --init-from``: config resolution, tokenizer extension,
  initial parameters.
* :mod:`mindvla_jax.hf.prompt` -- tokenizer loading and the driving prompt format.

The tensor-name table lives in :mod:`mindvla_jax.hf.weights`, the config translation in
:mod:`mindvla_jax.hf.config`.
"""

from __future__ import annotations

import json
import os

import jax

from mindvla_jax import nn
from mindvla_jax.config import ConfigError, ModelConfig, MoTConfig
from mindvla_jax.hf.config import HFConfigError, config_from_hf, config_to_hf, read_config
from mindvla_jax.hf.init import dense_view
from mindvla_jax.hf.weights import CheckpointError, read_weights, weight_table, write_weights

__all__ = ["load", "save", "vlm_logits", "rope_index", "mot_from_dense", "dense_view", "CheckpointError",
           "HFConfigError", "config_from_hf", "config_to_hf", "weight_table"]


def __getattr__(name):
    # The forward pass needs the decoder; loading and saving do not, so it is imported on first use.
    if name in ("vlm_logits", "rope_index"):
        from mindvla_jax.hf import vlm

        return getattr(vlm, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def load(path: str, dtype: str = "float32") -> tuple[ModelConfig, dict]:
    """Read a local HF ``Qwen3VLForConditionalGeneration`` directory.

    Returns (config, params) with params = {"text": backbone tree (group 0), "vision": vision tree}, unboxed,
    every tensor cast to ``dtype`` ("float32" or "bfloat16"). The config is dense (one MoT group) and its
    compute and parameter dtypes are ``dtype``.
    """
    if dtype not in nn.DTYPES:
        raise ValueError(f"dtype must be one of {sorted(nn.DTYPES)}, got {dtype!r}")
    if not os.path.isdir(path):
        raise CheckpointError(f"{path}: not a directory")
    cfg = read_config(path, dtype)
    return cfg, read_weights(path, cfg, nn.DTYPES[dtype])


def _unboxed(params):
    is_box = lambda x: isinstance(x, nn.Partitioned)
    return jax.tree.map(lambda p: p.value if is_box(p) else p, params, is_leaf=is_box)


def save(path: str, config: ModelConfig, params: dict, tokenizer=None, dtype: str | None = None) -> None:
    """Export the dense VLM to a HF directory (config.json, model.safetensors, preprocessor_config.json, and
    the tokenizer's files when one is given). ``dtype`` of the stored tensors defaults to the config's
    ``param_dtype``. MoT groups other than 0 (the action expert) have no HF counterpart and are not written.
    """
    dtype = dtype or config.param_dtype
    os.makedirs(path, exist_ok=True)
    hf = config_to_hf(config)
    hf["dtype"] = dtype
    with open(os.path.join(path, "config.json"), "w") as f:
        json.dump(hf, f, indent=2)
    v = config.vision
    pre = {"image_processor_type": "Qwen2VLImageProcessor", "processor_class": "Qwen3VLProcessor",
           "patch_size": v.patch_size, "temporal_patch_size": v.temporal_patch_size,
           "merge_size": v.spatial_merge_size, "image_mean": list(v.image_mean), "image_std": list(v.image_std),
           "do_rescale": True, "rescale_factor": 1 / 255, "do_normalize": True, "do_convert_rgb": True}
    with open(os.path.join(path, "preprocessor_config.json"), "w") as f:
        json.dump(pre, f, indent=2)
    write_weights(path, config, _unboxed(params), dtype)
    if tokenizer is not None:
        tokenizer.save_pretrained(path)


def mot_from_dense(config: ModelConfig, params: dict, key, mot: MoTConfig = MoTConfig(
        groups=("VL", "MSA"), num_heads=(None, 4), intermediate_size=(None, 1024))) -> tuple[ModelConfig, dict]:
    """Mixture-of-Transformers initialisation from a dense checkpoint (paper: the context group *is* the
    pretrained layer, the action group is new and narrow).

    Group 0 of every layer and of the final norm keeps the loaded weights; groups 1.. are freshly initialised
    with their own widths (``mot.num_heads[g]`` query heads, ``mot.intermediate_size[g]`` FFN), in the dtype of
    the loaded weights. Returns (config with ``mot``, params); other top-level entries of ``params`` are kept.
    """
    from mindvla_jax.model import backbone

    if len(config.mot.groups) != 1:
        raise ConfigError(f"config field `mot.groups`: mot_from_dense needs a dense config, got {config.mot.groups}")
    if mot.num_heads[0] not in (None, config.text.num_heads) or mot.intermediate_size[0] not in (
            None, config.text.intermediate_size):
        raise ConfigError("config field `mot.num_heads`/`mot.intermediate_size`: group 0 is the pretrained layer "
                          f"and keeps its widths ({config.text.num_heads} heads, FFN {config.text.intermediate_size})"
                          f", got {mot.num_heads[0]}, {mot.intermediate_size[0]}")
    new_cfg = config.replace(mot=mot)
    text = params["text"]
    dtype = text["embed"]["embedding"].dtype
    # Each new group is initialised for all layers at once, stacked like group 0 (one compiled initialiser).
    layers = {"group_0": text["layers"]["group_0"]}
    gkeys = jax.random.split(key, len(mot.groups))
    for g in range(1, len(mot.groups)):
        init = jax.jit(lambda k, g=g: nn.cast(_unboxed(nn.stacked(lambda kk: backbone.init_group(kk, new_cfg, g),
                                                                  jax.random.split(k, config.text.num_layers))),
                                              dtype))
        layers[f"group_{g}"] = init(gkeys[g])
    final_norm = {"group_0": text["final_norm"]["group_0"]}
    for g in range(1, len(mot.groups)):
        final_norm[f"group_{g}"] = nn.cast(_unboxed(nn.init_rms_norm(config.text.hidden_size)), dtype)
    new_text = dict(text, layers=layers, final_norm=final_norm)
    return new_cfg, dict(params, text=new_text)
