"""Start a training run from a Hugging Face Qwen3-VL directory (``mindvla train --init-from HF_DIR``).

Three steps, each a function here, composed by :mod:`mindvla_jax.commands.train`:

1. :func:`resolve` -- the model config. **The backbone's architecture comes from the checkpoint** (its
   ``text`` and ``vision`` pieces: the weights are what they are, a preset cannot resize them); everything
   the checkpoint does not describe comes from the preset (MoT grouping and the action group's widths,
   memory, action head, token segment sizes, dtypes, remat, and whether the ViT is frozen). Preset values
   that the checkpoint replaces are listed in the report (``from_checkpoint``); a backbone field the user set
   explicitly on the command line (``--model.text.num_layers 4``) that disagrees with the checkpoint is an
   :class:`~mindvla_jax.hf.config.HFConfigError` naming both fields. Token ids: the vision ids come from
   config.json (and must agree with the tokenizer), the answer-start (``<|im_start|>``), eos
   (``<|im_end|>``), pad and the three intent tokens from the tokenizer, which gets whichever of them it
   lacks added as special tokens (:func:`extend_tokenizer`). The vocabulary grows when the added ids do not
   fit the checkpoint's embedding table (Qwen3-VL-2B has 267 spare rows, so it does not grow there).
2. :func:`extend_tokenizer` -- the tokenizer training encodes prompts with (saved into the work directory,
   so a prompt encodes with exactly the ids of the config).
3. :func:`load_params` -- the initial parameters: a fresh initialisation from the run's seed (the project's
   own modules: state MLPs, memory, action head, intent table, and MoT groups 1..) with every tensor of the
   checkpoint put in place of its counterpart: text group 0 (the context group *is* the pretrained layer,
   as in :func:`mindvla_jax.hf.mot_from_dense` and the paper's appendix on MoT), the final norm's group 0,
   the embedding, the LM head and the whole vision tower. Rows of the embedding (and columns of an untied
   LM head) for tokens the tokenizer did not have are the mean of the pretrained rows: a new token then
   starts as an "average" input and with an average logit (``h . mean``), not as an untrained outlier that
   dominates or vanishes from the softmax. Spare rows that no token uses are left as stored.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from mindvla_jax.config import ModelConfig, TokenConfig
import mindvla_jax.hf.prompt as prompt
from mindvla_jax.hf.config import HFConfigError, read_config
from mindvla_jax.hf.weights import CheckpointError, read_weights

RECORD = "init_from.json"  # in the work directory: the resolution, so a resume rebuilds the same config

# Our backbone field -> config.json field, for error messages that name what the user will find in the file.
_HF_FIELDS = {
    "text.vocab_size": "text_config.vocab_size", "text.hidden_size": "text_config.hidden_size",
    "text.intermediate_size": "text_config.intermediate_size", "text.num_layers": "text_config.num_hidden_layers",
    "text.num_heads": "text_config.num_attention_heads", "text.num_kv_heads": "text_config.num_key_value_heads",
    "text.head_dim": "text_config.head_dim", "text.rms_norm_eps": "text_config.rms_norm_eps",
    "text.rope_theta": "text_config.rope_parameters.rope_theta",
    "text.mrope_section": "text_config.rope_parameters.mrope_section",
    "text.tie_word_embeddings": "tie_word_embeddings", "text.attention_bias": "text_config.attention_bias",
    "vision.depth": "vision_config.depth", "vision.hidden_size": "vision_config.hidden_size",
    "vision.intermediate_size": "vision_config.intermediate_size", "vision.num_heads": "vision_config.num_heads",
    "vision.patch_size": "vision_config.patch_size", "vision.out_hidden_size": "vision_config.out_hidden_size",
    "vision.num_position_embeddings": "vision_config.num_position_embeddings",
    "vision.deepstack_visual_indexes": "vision_config.deepstack_visual_indexes",
    "vision.image_mean": "preprocessor_config.json image_mean", "vision.image_std": "preprocessor_config.json image_std",
}


@dataclasses.dataclass
class Resolution:
    """What :func:`resolve` found: the model config, the extended tokenizer, and a JSON-able report."""

    config: ModelConfig
    checkpoint_config: ModelConfig  # the checkpoint's own (dense) config: what its tensors are read with
    tokenizer: object
    report: dict


def extend_tokenizer(tokenizer, base: TokenConfig, checkpoint_tokens: TokenConfig, where: str) -> TokenConfig:
    """Add the answer-start, eos and intent tokens the tokenizer lacks (as special tokens) and return
    ``base`` with every special id resolved from it. The vision ids must equal the checkpoint's config.json
    ids (``where`` names it): the vision embeddings are scattered into exactly those positions."""
    vocab = tokenizer.get_vocab()
    missing = [t for t in (prompt.ANSWER_START, prompt.EOS) if t not in vocab]
    if missing:
        tokenizer.add_special_tokens({"extra_special_tokens": missing}, replace_extra_special_tokens=False)
    tokens = prompt.token_config(tokenizer, base, vocab_size=None)
    for ours, hf_field in (("vision_start_id", "vision_start_token_id"), ("vision_end_id", "vision_end_token_id"),
                           ("image_pad_id", "image_token_id"), ("video_pad_id", "video_token_id")):
        if getattr(tokens, ours) != getattr(checkpoint_tokens, ours):
            raise HFConfigError(f"{where}: field `{hf_field}` is {getattr(checkpoint_tokens, ours)} but the "
                                f"tokenizer gives that token id {getattr(tokens, ours)}")
    return tokens


def _fields(cfg, prefix: str) -> dict[str, object]:
    return {f"{prefix}.{f.name}": getattr(cfg, f.name) for f in dataclasses.fields(cfg)}


def resolve(preset: ModelConfig, hf_dir: str, user_set: tuple[str, ...] = ()) -> Resolution:
    """The model config of a run initialised from ``hf_dir`` (see the module docstring for which piece comes
    from where). ``user_set`` names the fields the command line set (``"text.num_layers"``...): those must
    agree with the checkpoint. Nothing is written; the tokenizer is extended in memory."""
    if not os.path.isdir(hf_dir):
        raise CheckpointError(f"--init-from {hf_dir}: not a directory")
    where = os.path.join(hf_dir, "config.json")
    ckpt = read_config(hf_dir, preset.param_dtype)
    tokenizer = prompt.load_tokenizer(hf_dir)
    n_before = len(tokenizer)
    tokens = extend_tokenizer(tokenizer, preset.tokens, ckpt.tokens, where)
    n_after = len(tokenizer)
    rows = max(ckpt.text.vocab_size, n_after)
    text = dataclasses.replace(ckpt.text, vocab_size=rows)
    # Whether the ViT trains is the recipe's choice (the preset's), not a fact of the checkpoint.
    vision = dataclasses.replace(ckpt.vision, frozen=preset.vision.frozen)
    before = {**_fields(preset.text, "text"), **_fields(preset.vision, "vision")}
    after = {**_fields(text, "text"), **_fields(vision, "vision")}
    changed = {k: (before[k], after[k]) for k in before if before[k] != after[k]}
    bad = [k for k in user_set if k in changed]
    if bad:
        raise HFConfigError(f"{where}: the backbone comes from the checkpoint, but the command line sets " + "; ".join(
            f"`--model.{k} {changed[k][0]}` where `{_HF_FIELDS.get(k, k)}` is {changed[k][1]}" for k in bad))
    cfg = dataclasses.replace(preset, text=text, vision=vision, tokens=tokens)  # validates (names the field)
    report = {
        "hf_dir": os.path.abspath(hf_dir),
        "from_checkpoint": {k: [_json(a), _json(b)] for k, (a, b) in changed.items()},
        "tokens": {"answer_start_id": tokens.answer_start_id, "eos_id": tokens.eos_id, "pad_id": tokens.pad_id,
                   "intent_token_ids": list(tokens.intent_token_ids),
                   "mindlabel_token_ids": list(tokens.mindlabel_token_ids),
                   "added": sorted(t for t, i in tokenizer.get_vocab().items() if i >= n_before)},
        "vocab": {"tokenizer_before": n_before, "tokenizer_after": n_after,
                  "checkpoint_rows": ckpt.text.vocab_size, "model_rows": rows,
                  "mean_initialised_rows": [min(n_before, ckpt.text.vocab_size), n_after]},
    }
    return Resolution(cfg, ckpt, tokenizer, report)


def _json(x):
    return list(x) if isinstance(x, tuple) else x


def grow_rows(table: np.ndarray, rows: int, lo: int, hi: int, axis: int = 0) -> np.ndarray:
    """``table`` with ``rows`` entries along ``axis`` (appending), entries ``[lo, hi)`` (the tokens the
    tokenizer did not have) set to the mean of entries ``[0, lo)`` (the pretrained ones)."""
    x = np.moveaxis(np.asarray(table), axis, 0)
    if rows < x.shape[0]:
        raise ValueError(f"cannot shrink a vocabulary of {x.shape[0]} rows to {rows}")
    out = np.concatenate([x, np.zeros((rows - x.shape[0],) + x.shape[1:], x.dtype)]) if rows > x.shape[0] else x.copy()
    if hi > lo:
        out[lo:hi] = x[:lo].mean(0, dtype=np.float64).astype(x.dtype)
    return np.moveaxis(out, 0, axis)


def pretrained_params(res: Resolution) -> dict:
    """The checkpoint's tensors ``{"text", "vision"}`` as host (numpy) arrays in our layout, the vocabulary
    grown to the run's size with mean-initialised rows for the added tokens."""
    import jax

    cfg, ckpt = res.config, res.checkpoint_config
    with jax.default_device(jax.devices("cpu")[0]):  # host memory: the accelerators get only their shards
        loaded = jax.tree.map(np.asarray, read_weights(res.report["hf_dir"], ckpt, _dtype(cfg.param_dtype)))
    lo, hi = res.report["vocab"]["mean_initialised_rows"]
    text = loaded["text"]
    text["embed"]["embedding"] = grow_rows(text["embed"]["embedding"], cfg.text.vocab_size, lo, hi, 0)
    if "lm_head" in text:
        text["lm_head"]["kernel"] = grow_rows(text["lm_head"]["kernel"], cfg.text.vocab_size, lo, hi, 1)
    return loaded


def _dtype(name: str):
    from mindvla_jax import nn

    return nn.DTYPES[name]


def load_params(res: Resolution, params: dict) -> dict:
    """``params`` (a fresh initialisation of ``res.config``, possibly sharded) with every checkpoint tensor
    in place of its counterpart, placed with the counterpart's sharding and dtype. Every leaf the checkpoint
    fills must exist with the same shape: all mismatches are raised together as one CheckpointError."""
    import jax

    pre = pretrained_params(res)
    flat_pre = {tuple(str(k.key) for k in p): v for p, v in jax.tree_util.tree_leaves_with_path(pre)}
    problems, out = [], params
    for path, x in flat_pre.items():
        node = out
        for k in path[:-1]:
            node = node.get(k) if isinstance(node, dict) else None
        leaf = node.get(path[-1]) if isinstance(node, dict) else None
        if leaf is None:
            problems.append(f"params/{'/'.join(path)}: not in the model")
        elif tuple(leaf.shape) != tuple(x.shape):
            problems.append(f"params/{'/'.join(path)}: checkpoint {tuple(x.shape)}, model {tuple(leaf.shape)}")
    if problems:
        raise CheckpointError(f"--init-from {res.report['hf_dir']}: the checkpoint does not fit the model "
                              f"({len(problems)} problem(s)):\n  " + "\n  ".join(problems))

    def place(path, leaf):
        x = flat_pre.get(tuple(str(k.key) for k in path))
        if x is None:
            return leaf
        x = np.asarray(x, leaf.dtype)
        sharding = getattr(leaf, "sharding", None)
        if sharding is None:
            return jax.numpy.asarray(x)
        # Every process holds the whole host value; each device takes its shard (safe on many hosts).
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    return jax.tree_util.tree_map_with_path(place, params)


def dense_view(cfg: ModelConfig, params: dict) -> tuple[ModelConfig, dict]:
    """The dense VLM inside a (possibly MoT) model: config with one group and ``{"text", "vision"}`` with text
    group 0 only (the context group, which holds the pretrained weights). This is what
    :func:`mindvla_jax.hf.save` exports and what :func:`mindvla_jax.hf.vlm_logits` runs."""
    from mindvla_jax.config import MoTConfig

    text = dict(params["text"])
    text["layers"] = {"group_0": text["layers"]["group_0"]}
    text["final_norm"] = {"group_0": text["final_norm"]["group_0"]}
    return cfg.replace(mot=MoTConfig()), {"text": text, "vision": params["vision"]}
