"""The one table between Hugging Face ``Qwen3VLForConditionalGeneration`` tensors and this project's tree.

:func:`weight_table` lists every tensor of a dense checkpoint with its project path, its layout
conversion, and the shape it has here. Loading and saving both walk this table, so a name or a transpose is
written once. Conversions:

* ``linear``: torch ``nn.Linear.weight`` is ``[out, in]``; our kernels are ``[in, out]`` -> transpose.
* ``conv3d``: the patch embedding is a ``Conv3d`` whose stride equals its kernel, i.e. one matmul per
  patch. Its weight ``[Dv, C, tp, p, p]`` flattened over ``(C, tp, p, p)`` matches the processor's patch
  layout, so the kernel is ``weight.reshape(Dv, -1).T``.
* ``copy``: biases, norm scales, embedding tables (``nn.Embedding.weight`` is already ``[rows, width]``).

Text layers map to MoT group 0 (the context group: the pretrained dense layer). ``lm_head.weight`` is absent
when ``tie_word_embeddings`` (logits are then ``h @ embed.T``).

Stacked layers. Our decoder layers and ViT blocks are stacked along a leading ``layers`` axis (they run under
``jax.lax.scan``), while Hugging Face names each layer: an entry of layer ``i`` carries ``layer=i`` and its
per-layer ``shape``, reading stacks the ``L`` slices of a path and writing takes slice ``i`` back out.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import numpy as np

from mindvla_jax.config import ModelConfig


class CheckpointError(ValueError):
    """A Hugging Face checkpoint does not match the model config: lists every problem at once."""


@dataclass(frozen=True)
class Entry:
    hf_name: str
    path: tuple[str, ...]
    kind: str  # "linear" | "conv3d" | "copy"
    shape: tuple[int, ...]  # shape in this project's tree (of one layer's slice for stacked entries)
    layer: int | None = None  # index along the leading ``layers`` axis of a stacked leaf

    def to_ours(self, x: np.ndarray) -> np.ndarray:
        if self.kind == "linear":
            return x.T
        if self.kind == "conv3d":
            return x.reshape(x.shape[0], -1).T
        return x

    def to_hf(self, x: np.ndarray, hf_shape: tuple[int, ...]) -> np.ndarray:
        if self.kind == "linear":
            return x.T
        if self.kind == "conv3d":
            return x.T.reshape(hf_shape)
        return x


def _hf_shape(e: Entry, cfg: ModelConfig) -> tuple[int, ...]:
    if e.kind == "linear":
        return tuple(reversed(e.shape))
    if e.kind == "conv3d":
        v = cfg.vision
        return (v.hidden_size, v.in_channels, v.temporal_patch_size, v.patch_size, v.patch_size)
    return e.shape


def weight_table(cfg: ModelConfig) -> list[Entry]:
    """Every tensor of the dense Hugging Face checkpoint for ``cfg`` (text group 0 + vision)."""
    t, v = cfg.text, cfg.vision
    out: list[Entry] = []

    def lin(hf, path, d_in, d_out, bias, layer=None):
        out.append(Entry(hf + ".weight", path + ("kernel",), "linear", (d_in, d_out), layer))
        if bias:
            out.append(Entry(hf + ".bias", path + ("bias",), "copy", (d_out,), layer))

    def vec(hf, path, n, leaf="scale", layer=None):
        out.append(Entry(hf, path + (leaf,), "copy", (n,), layer))

    def ln(hf, path, n, layer=None):
        vec(hf + ".weight", path, n, "scale", layer)
        vec(hf + ".bias", path, n, "bias", layer)

    # ---- text decoder
    H, d, F = t.hidden_size, t.head_dim, t.intermediate_size
    nq, nkv, b = t.num_heads * d, t.num_kv_heads * d, t.attention_bias
    lm = "model.language_model"
    out.append(Entry(f"{lm}.embed_tokens.weight", ("text", "embed", "embedding"), "copy", (t.vocab_size, H)))
    g = ("text", "layers", "group_0")
    for i in range(t.num_layers):
        hf = f"{lm}.layers.{i}"
        vec(f"{hf}.input_layernorm.weight", g + ("input_norm",), H, layer=i)
        lin(f"{hf}.self_attn.q_proj", g + ("q_proj",), H, nq, b, i)
        lin(f"{hf}.self_attn.k_proj", g + ("k_proj",), H, nkv, b, i)
        lin(f"{hf}.self_attn.v_proj", g + ("v_proj",), H, nkv, b, i)
        lin(f"{hf}.self_attn.o_proj", g + ("o_proj",), nq, H, b, i)
        vec(f"{hf}.self_attn.q_norm.weight", g + ("q_norm",), d, layer=i)
        vec(f"{hf}.self_attn.k_norm.weight", g + ("k_norm",), d, layer=i)
        vec(f"{hf}.post_attention_layernorm.weight", g + ("post_attn_norm",), H, layer=i)
        lin(f"{hf}.mlp.gate_proj", g + ("mlp", "gate"), H, F, False, i)
        lin(f"{hf}.mlp.up_proj", g + ("mlp", "up"), H, F, False, i)
        lin(f"{hf}.mlp.down_proj", g + ("mlp", "down"), F, H, False, i)
    vec(f"{lm}.norm.weight", ("text", "final_norm", "group_0"), H)
    if not t.tie_word_embeddings:
        lin("lm_head", ("text", "lm_head"), H, t.vocab_size, False)

    # ---- vision tower
    D, Fv, wide = v.hidden_size, v.intermediate_size, v.hidden_size * v.spatial_merge_size ** 2
    vis = "model.visual"
    pdim = v.in_channels * v.temporal_patch_size * v.patch_size ** 2
    out.append(Entry(f"{vis}.patch_embed.proj.weight", ("vision", "patch_embed", "kernel"), "conv3d", (pdim, D)))
    vec(f"{vis}.patch_embed.proj.bias", ("vision", "patch_embed"), D, "bias")
    out.append(Entry(f"{vis}.pos_embed.weight", ("vision", "pos_embed", "embedding"), "copy",
                     (v.num_position_embeddings, D)))
    g = ("vision", "blocks")
    for i in range(v.depth):
        hf = f"{vis}.blocks.{i}"
        ln(f"{hf}.norm1", g + ("norm1",), D, i)
        lin(f"{hf}.attn.qkv", g + ("attn", "qkv"), D, 3 * D, True, i)  # output layout [3, heads, head_dim]
        lin(f"{hf}.attn.proj", g + ("attn", "proj"), D, D, True, i)
        ln(f"{hf}.norm2", g + ("norm2",), D, i)
        lin(f"{hf}.mlp.linear_fc1", g + ("mlp", "fc1"), D, Fv, True, i)
        lin(f"{hf}.mlp.linear_fc2", g + ("mlp", "fc2"), Fv, D, True, i)
    mergers = [(f"{vis}.merger", ("vision", "merger"), D)]
    mergers += [(f"{vis}.deepstack_merger_list.{j}", ("vision", "deepstack", f"merger_{j}"), wide)
                for j in range(len(v.deepstack_visual_indexes))]
    for hf, g, norm_dim in mergers:
        ln(f"{hf}.norm", g + ("norm",), norm_dim)
        lin(f"{hf}.linear_fc1", g + ("fc1",), wide, wide, True)
        lin(f"{hf}.linear_fc2", g + ("fc2",), wide, v.out_hidden_size, True)
    return out


def leaf_shapes(cfg: ModelConfig) -> dict[tuple[str, ...], tuple[int, ...]]:
    """Shape of every leaf of our tree that the table fills (stacked leaves with their ``layers`` axis)."""
    depth: dict[tuple[str, ...], int] = {}
    shapes: dict[tuple[str, ...], tuple[int, ...]] = {}
    for e in weight_table(cfg):
        shapes[e.path] = e.shape
        if e.layer is not None:
            depth[e.path] = max(depth.get(e.path, 0), e.layer + 1)
    return {p: ((depth[p],) if p in depth else ()) + s for p, s in shapes.items()}


# ------------------------------------------------------------------------------------------------- reading
def checkpoint_files(path: str) -> dict[str, str]:
    """tensor name -> safetensors file, from ``model.safetensors`` or a sharded index."""
    index = os.path.join(path, "model.safetensors.index.json")
    single = os.path.join(path, "model.safetensors")
    if os.path.exists(index):
        with open(index) as f:
            weight_map = json.load(f)["weight_map"]
        return {k: os.path.join(path, v) for k, v in weight_map.items()}
    if os.path.exists(single):
        from safetensors import safe_open

        with safe_open(single, "np") as f:
            return {k: single for k in f.keys()}
    raise CheckpointError(f"{path}: no model.safetensors or model.safetensors.index.json")


def read_weights(path: str, cfg: ModelConfig, dtype) -> dict:
    """Read and convert every tensor of the table into a nested dict of jnp arrays in ``dtype``.

    All problems (missing, unexpected, mis-shaped tensors) are collected first and raised together as one
    :class:`CheckpointError` naming the files.
    """
    from safetensors import safe_open

    files = checkpoint_files(path)
    table = weight_table(cfg)
    expected = {e.hf_name for e in table}
    # A tied checkpoint may still store its lm_head: accepted if it equals the embedding (checked below).
    tied_head = cfg.text.tie_word_embeddings and "lm_head.weight" in files
    if tied_head:
        expected.add("lm_head.weight")
    problems = []
    shapes = {}
    by_file: dict[str, list[str]] = {}
    for name, file in files.items():
        by_file.setdefault(file, []).append(name)
    for file, names in by_file.items():
        if not os.path.exists(file):
            problems.append(f"shard file {file} (listed in the index) does not exist")
            continue
        with safe_open(file, "np") as f:
            present = set(f.keys())
            for name in names:
                if name not in present:
                    problems.append(f"{name}: listed in the index but absent from {os.path.basename(file)}")
                else:
                    shapes[name] = tuple(f.get_slice(name).get_shape())
    for name in sorted(set(files) - expected):
        problems.append(f"unexpected tensor {name} in {os.path.basename(files[name])}")
    for e in table:
        if e.hf_name not in files:
            problems.append(f"missing tensor {e.hf_name}")
        elif e.hf_name in shapes and shapes[e.hf_name] != _hf_shape(e, cfg):
            problems.append(f"tensor {e.hf_name} in {os.path.basename(files[e.hf_name])} has shape "
                            f"{shapes[e.hf_name]}, the config needs {_hf_shape(e, cfg)}")
    if problems:
        raise CheckpointError(f"checkpoint {path} does not match its config.json "
                              f"({len(problems)} problem(s)):\n  " + "\n  ".join(problems))

    import jax.numpy as jnp

    by_name = {e.hf_name: e for e in table}
    head = None
    leaves: dict[tuple[str, ...], dict] = {}  # path -> {layer (None if unstacked): value}
    for file, names in by_file.items():
        with safe_open(file, "flax") as f:  # "flax" reads bfloat16, which numpy cannot
            for name in names:
                if name not in by_name:  # the tied lm_head
                    head = f.get_tensor(name).astype(dtype)
                    continue
                e = by_name[name]
                leaves.setdefault(e.path, {})[e.layer] = e.to_ours(f.get_tensor(name)).astype(dtype)
    tree: dict = {}
    for path, parts in leaves.items():
        value = parts[None] if None in parts else jnp.stack([parts[i] for i in range(len(parts))])
        node = tree
        for k in path[:-1]:
            node = node.setdefault(k, {})
        node[path[-1]] = value
    if head is not None and bool((head != tree["text"]["embed"]["embedding"]).any()):
        raise CheckpointError(f"checkpoint {path}: tie_word_embeddings is true but lm_head.weight in "
                              f"{os.path.basename(files['lm_head.weight'])} differs from the token embedding")
    return tree


def write_weights(path: str, cfg: ModelConfig, params: dict, dtype=None) -> None:
    """Write ``params`` (group 0 of the text layers + vision) as ``model.safetensors`` in HF layout."""
    import ml_dtypes
    from safetensors.numpy import save_file

    tensors = {}
    for e in weight_table(cfg):
        node = params
        for k in e.path:
            node = node[k]
        x = np.asarray(node.astype("float32") if hasattr(node, "astype") else node, np.float32)
        where = f"params{''.join(f'[{k!r}]' for k in e.path)}"
        if e.layer is not None:
            if x.ndim != len(e.shape) + 1 or x.shape[0] <= e.layer:
                raise CheckpointError(f"{where} has shape {x.shape}, the config needs stacked layers "
                                      f"[{'L'}, {', '.join(map(str, e.shape))}] with layer {e.layer}")
            x, where = x[e.layer], f"{where}[{e.layer}]"
        if x.shape != e.shape:
            raise CheckpointError(f"{where} has shape {x.shape}, the config needs {e.shape}")
        x = np.ascontiguousarray(e.to_hf(x, _hf_shape(e, cfg)))
        if dtype == "bfloat16":
            x = x.astype(ml_dtypes.bfloat16)
        tensors[e.hf_name] = x
    save_file(tensors, os.path.join(path, "model.safetensors"), metadata={"format": "pt"})
