"""Scanned layers: the stacked decoder / ViT run under ``jax.lax.scan`` equals the same stack unrolled, in values
and in gradients; remat changes neither; a checkpoint of the old unscanned layout gets a clear error."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mindvla_jax import config as C
from mindvla_jax import nn
from mindvla_jax.model import backbone, vision
from mindvla_jax.train.checkpoint import tree_diff

CFG = C.get_model_config("tiny", scan_layers=True)
B, T, NV = 2, 7, 3


def _inputs(cfg):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(B, T, cfg.hidden)), jnp.float32)
    pos = jnp.broadcast_to(jnp.arange(T), (3, B, T))
    mask = jnp.tril(jnp.ones((B, T, T), bool)).at[1, :, 5:].set(False)
    vidx = jnp.asarray([[1, 2, 3], [0, 2, 4]])
    feats = jnp.asarray(rng.normal(size=(len(cfg.vision.deepstack_visual_indexes), B, NV, cfg.hidden)), jnp.float32)
    return x, pos, mask, (vidx, jnp.asarray([[True, True, False], [True, True, True]]), feats)


@pytest.fixture(scope="module")
def text_params():
    return nn.unbox(backbone.init_backbone(jax.random.key(0), CFG))[0]


def test_stacked_layout():
    boxed = jax.eval_shape(lambda k: backbone.init_backbone(k, CFG), jax.random.key(0))
    q = boxed["layers"]["group_1"]["q_proj"]["kernel"]
    assert q.value.shape == (CFG.text.num_layers, CFG.hidden, 2 * CFG.text.head_dim)
    assert q.names == ("layers", "embed", "heads")
    blocks = jax.eval_shape(lambda k: vision.init_vision(k, CFG.vision), jax.random.key(0))["blocks"]
    assert blocks["attn"]["qkv"]["kernel"].names[0] == "layers"
    assert blocks["attn"]["qkv"]["kernel"].value.shape[0] == CFG.vision.depth


def test_scanned_equals_unrolled_decoder(text_params):
    """Logits, keys/values and parameter gradients of the MoT decoder (groups, DeepStack, a prefix cache):
    scanned under full remat versus unrolled without remat."""
    x, pos, mask, deep = _inputs(CFG)
    groups = ((0, 1, 2, 3, 4), (5, 6))
    pk = {"k": jnp.ones((CFG.text.num_layers, B, 2, CFG.text.num_kv_heads, CFG.text.head_dim)) * 0.1}
    pk["v"] = pk["k"] * -2.0
    full_mask = jnp.concatenate([jnp.ones((B, T, 2), bool), mask], axis=2)

    def run(cfg):
        def loss(p):
            h, kv = backbone.forward(p, cfg, x, pos, full_mask, groups, prefix_kv=pk, deepstack=deep)
            logits = backbone.lm_logits(p, cfg, h)
            return jnp.sum(jnp.square(logits)) + jnp.sum(kv["k"] * kv["v"]), (logits, kv)
        return jax.jit(jax.value_and_grad(loss, has_aux=True))(text_params)

    with jax.default_matmul_precision("highest"):
        (_, (la, kva)), ga = run(CFG.replace(remat="full"))
        (_, (lb, kvb)), gb = run(CFG.replace(remat="none", scan_layers=False))
    np.testing.assert_allclose(la, lb, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(kva["k"], kvb["k"], rtol=1e-5, atol=1e-6)
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-5)


def test_scanned_equals_unrolled_vision():
    """The ViT scan writes the DeepStack taps into a carried buffer: same taps, hidden states and gradients."""
    cfg = CFG.vision
    params = nn.unbox(vision.init_vision(jax.random.key(1), cfg))[0]
    images = jnp.asarray(np.random.default_rng(1).integers(0, 255, (2, 32, 32, 3)), jnp.float32)

    def run(scan):
        def loss(p):
            emb, ds = vision.encode_images(p, cfg, images, scan=scan, remat="full" if scan else "none")
            return jnp.sum(jnp.square(emb)) + jnp.sum(jnp.square(ds)), (emb, ds)
        return jax.jit(jax.value_and_grad(loss, has_aux=True))(params)

    with jax.default_matmul_precision("highest"):
        (_, (ea, da)), ga = run(True)
        (_, (eb, db)), gb = run(False)
    np.testing.assert_allclose(ea, eb, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(da, db, rtol=1e-5, atol=1e-5)
    assert float(jnp.abs(da).sum()) > 0  # the taps were written
    for a, b in zip(jax.tree.leaves(ga), jax.tree.leaves(gb)):
        np.testing.assert_allclose(a, b, rtol=2e-4, atol=1e-5)


def test_old_unscanned_checkpoint_is_named():
    leaf = jax.ShapeDtypeStruct((4, 4), jnp.float32)
    saved = {"text": {"layers": {"layer_0": {"group_0": {"q_proj": {"kernel": leaf}}}}},
             "vision": {"blocks": {"block_0": {"norm1": {"scale": leaf}}}}}
    target = {"text": {"layers": {"group_0": {"q_proj": {"kernel": jax.ShapeDtypeStruct((2, 4, 4), jnp.float32)}}}},
              "vision": {"blocks": {"norm1": {"scale": jax.ShapeDtypeStruct((2, 4), jnp.float32)}}}}
    problems = tree_diff(saved, target)
    assert "UNSCANNED" in problems[0] and "layers.layer_<i>" in problems[0] and "blocks.block_<i>" in problems[0]
    assert any("missing in checkpoint: text.layers.group_0.q_proj.kernel" in p for p in problems)
    assert not any("UNSCANNED" in p for p in tree_diff(target, target))


def _window_loss_flops(cfg):
    """XLA FLOPs of a training window's loss and of its value-and-grad (the ``tiny`` preset unrolls its
    layers and frames, so cost analysis, which counts a while body once, sees all of them)."""

    from mindvla_jax import memory as mem
    from mindvla_jax import streaming
    from mindvla_jax.train import step as ST
    from mindvla_jax.train.source import random_windows

    assert not cfg.scan_layers
    params = jax.eval_shape(lambda k: streaming.init_params(k, cfg)[0], jax.random.PRNGKey(0))
    w = jax.tree.map(jnp.asarray, random_windows(cfg, np.random.default_rng(0), 2, 2))
    w.pop("reset", None)
    w["rng"] = ST.frame_keys(jax.random.PRNGKey(0), 2, 2)
    ch = mem.empty_channel(cfg, 2)

    def loss(p):
        s, _ = streaming.window_loss(p, cfg, w, ch, "vqa_first")
        return s["ar_sum"] + s["fm_sum"]

    def flops(fn):
        c = jax.jit(fn).lower(params).compile().cost_analysis()
        return float((c[0] if isinstance(c, list) else c)["flops"])

    return flops(loss), flops(jax.value_and_grad(loss))


@pytest.mark.slow
def test_full_remat_recomputes_each_layer_at_most_once():
    """A property of the compiled program, not a timing: with the paper's frozen ViT, the gradient program of
    a memory-on training window costs at most 3.5 forwards under ``remat="full"``, and full remat adds at
    most one forward over no remat (each layer body is recomputed once; the nested per-frame checkpoint this
    replaced cost 4.24 forwards at 2B)."""
    tiny = C.get_model_config("tiny")
    frozen = tiny.replace(vision=dataclasses.replace(tiny.vision, frozen=True))
    fwd_none, grad_none = _window_loss_flops(frozen)
    fwd_full, grad_full = _window_loss_flops(frozen.replace(remat="full"))
    assert abs(fwd_full / fwd_none - 1) < 1e-6
    assert 3.0 < grad_full / fwd_full <= 3.5, (grad_full / fwd_full, grad_none / fwd_none)
    assert 0 < grad_full - grad_none <= fwd_full
