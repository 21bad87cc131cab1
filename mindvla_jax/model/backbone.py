"""The Qwen3-VL text decoder as a Mixture-of-Transformers (paper appendix "Mixture-of-Transformers Backbone").

Each layer holds one parameter set per *group* (norms, Q/K/V/O projections, per-head q/k RMSNorm, SwiGLU FFN)
and runs ONE shared self-attention over all tokens: every group projects its own tokens to queries, keys and
values, the keys/values of all tokens are put back in sequence order, and every query attends over all of
them under the mask. Dense is the special case of one group, and group 0 holds the Hugging Face checkpoint's
weights under the same structure.

Shared key/value layout. All groups emit keys and values in the context group's layout (``num_kv_heads``
heads of ``head_dim``), so every query head can read every token. A group with ``nq`` query heads reads key/value
head ``floor(h * num_kv_heads / nq)`` with its head ``h``: for ``nq >= num_kv_heads`` this is ordinary grouped-query
attention (``h // (nq / num_kv_heads)``, as Hugging Face's ``repeat_kv``); for a narrow group with fewer heads
(the paper's 4-head action group over 8 key/value heads) each query head reads an evenly strided subset.

Token-to-group routing is static (the token layout of an ordering is fixed), so groups gather their tokens with
constant indices: a narrow action group really costs less compute.

Scanned layers (MaxText's ``scan_layers``). Every parameter of a group is stacked over the decoder layers
along a leading axis with the logical name ``layers`` (``params["layers"]["group_g"]["q_proj"]["kernel"]`` is
``[L, H, nq*d]``), and :func:`forward` runs ONE layer body under ``jax.lax.scan``: XLA compiles one layer,
not ``L`` unrolled copies, whatever the depth. The remat policy (``cfg.remat``) wraps that body and nothing
else, so each layer's forward is recomputed at most once in the backward pass. ``cfg.scan_layers=False`` runs
the same stacked parameters in a Python loop (same numbers; for debugging and the scan-equivalence test).
"""

from __future__ import annotations

from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import nn
from mindvla_jax.config import ModelConfig
from mindvla_jax.model import attention, rope
from mindvla_jax.sharding import constrain

Groups = tuple[tuple[int, ...], ...] | None
# ------------------------------------------------------------------------------------------------------- init
def init_group(key, cfg: ModelConfig, g: int) -> nn.Params:
    t = cfg.text
    h, d, nkv = t.hidden_size, t.head_dim, t.num_kv_heads
    nq, f = cfg.mot.group_heads(g, t), cfg.mot.group_ffn(g, t)
    k = nn.keys(key, 7)
    b = t.attention_bias
    return {
        "input_norm": nn.init_rms_norm(h),
        "q_proj": nn.init_dense(k[0], h, nq * d, ("embed", "heads"), bias=b),
        "k_proj": nn.init_dense(k[1], h, nkv * d, ("embed", "kv_heads"), bias=b),
        "v_proj": nn.init_dense(k[2], h, nkv * d, ("embed", "kv_heads"), bias=b),
        "o_proj": nn.init_dense(k[3], nq * d, h, ("heads", "embed"), bias=b),
        "q_norm": nn.init_rms_norm(d),
        "k_norm": nn.init_rms_norm(d),
        "post_attn_norm": nn.init_rms_norm(h),
        "mlp": {
            "gate": nn.init_dense(k[4], h, f, ("embed", "mlp")),
            "up": nn.init_dense(k[5], h, f, ("embed", "mlp")),
            "down": nn.init_dense(k[6], f, h, ("mlp", "embed")),
        },
    }


def init_backbone(key, cfg: ModelConfig) -> nn.Params:
    """Boxed parameters of the text decoder (see module docstring for the tree)."""
    t = cfg.text
    n_groups = len(cfg.mot.groups)
    k_embed, k_head, k_layers = jax.random.split(key, 3)
    group_keys = jax.random.split(k_layers, n_groups)
    p = {
        "embed": {"embedding": nn.param(k_embed, (t.vocab_size, t.hidden_size), ("vocab", "embed"))},
        "layers": {f"group_{g}": nn.stacked(lambda k, g=g: init_group(k, cfg, g),
                                            jax.random.split(group_keys[g], t.num_layers))
                   for g in range(n_groups)},
        "final_norm": {f"group_{g}": nn.init_rms_norm(t.hidden_size) for g in range(n_groups)},
    }
    if not t.tie_word_embeddings:
        p["lm_head"] = {"kernel": nn.param(k_head, (t.hidden_size, t.vocab_size), ("embed", "vocab"))}
    return p


# ---------------------------------------------------------------------------------------------------- forward
def embed_tokens(params: nn.Params, ids, dtype=jnp.float32):
    return jnp.take(params["embed"]["embedding"], ids, axis=0).astype(dtype)


def lm_logits(params: nn.Params, cfg: ModelConfig, h):
    """Vocabulary logits of final hidden states (tied to the embedding when the checkpoint ties them)."""
    if "lm_head" in params:
        w = params["lm_head"]["kernel"]
    else:
        w = params["embed"]["embedding"].T
    return jnp.matmul(h, w.astype(h.dtype), preferred_element_type=jnp.float32)


def attend(q, k, v, mask, scale: float):
    """Shared attention for one group's queries. q [B,Tq,nq,d]; k, v [B,Tk,nkv,d]; mask [B,Tq,Tk]."""
    b, tq, nq, d = q.shape
    nkv = k.shape[2]
    if nq < nkv:  # narrow group: each query head reads an evenly strided key/value head
        idx = (np.arange(nq) * nkv) // nq
        k, v, nkv = k[:, :, idx], v[:, :, idx], nq
    r = nq // nkv
    qg = q.reshape(b, tq, nkv, r, d)
    logits = jnp.einsum("bqgrd,bkgd->bgrqk", qg, k, preferred_element_type=jnp.float32) * scale
    m = mask[:, None, None]
    logits = jnp.where(m, logits, nn.NEG_INF)
    probs = jax.nn.softmax(logits, axis=-1)
    probs = jnp.where(m.any(-1, keepdims=True), probs, 0.0)
    out = jnp.einsum("bgrqk,bkgd->bqgrd", probs.astype(v.dtype), v, preferred_element_type=jnp.float32)
    return out.reshape(b, tq, nq, d).astype(q.dtype)


def _attention(dtype):
    """The fused kernel (``jax.nn.dot_product_attention``, cuDNN) where the backend has one for ``dtype``
    (a GPU in bf16/fp16, :mod:`mindvla_jax.model.attention`), else :func:`attend`: same contract, same
    numbers (tests/test_attention.py)."""
    return attention.dot_product_attention if attention.choose_implementation(dtype) == "cudnn" else attend


def _split(x, groups: Groups):
    if groups is None:
        return [x]
    return [x[:, np.asarray(idx, np.int32)] if len(idx) else None for idx in groups]


def _merge(parts, groups: Groups, t: int):
    if groups is None:
        return parts[0]
    order = np.concatenate([np.asarray(idx, np.int64) for idx in groups if len(idx)])
    inv = np.empty(t, np.int64)
    inv[order] = np.arange(t)
    return jnp.concatenate([p for p in parts if p is not None], axis=1)[:, inv]


def _layer(lp: nn.Params, cfg: ModelConfig, x, cos, sin, mask, groups: Groups, prefix_kv):
    t = cfg.text
    eps, d = t.rms_norm_eps, t.head_dim
    b, tn, _ = x.shape
    xs = _split(x, groups)
    cs, ss = _split(cos, groups), _split(sin, groups)
    qs, ks, vs = [], [], []
    for g, xg in enumerate(xs):
        if xg is None:
            qs.append(None), ks.append(None), vs.append(None)
            continue
        p = lp[f"group_{g}"]
        hg = nn.rms_norm(p["input_norm"], xg, eps)
        q = nn.dense(p["q_proj"], hg).reshape(b, xg.shape[1], -1, d)
        k = nn.dense(p["k_proj"], hg).reshape(b, xg.shape[1], -1, d)
        v = nn.dense(p["v_proj"], hg).reshape(b, xg.shape[1], -1, d)
        q = rope.apply_rope(nn.rms_norm(p["q_norm"], q, eps), cs[g], ss[g])
        k = rope.apply_rope(nn.rms_norm(p["k_norm"], k, eps), cs[g], ss[g])
        qs.append(q), ks.append(k), vs.append(v)
    k_new, v_new = _merge(ks, groups, tn), _merge(vs, groups, tn)
    k_new = constrain(k_new, ("batch", "seq", "kv_heads", "head_dim"))
    v_new = constrain(v_new, ("batch", "seq", "kv_heads", "head_dim"))
    if prefix_kv is not None:
        k_all = jnp.concatenate([prefix_kv[0].astype(k_new.dtype), k_new], axis=1)
        v_all = jnp.concatenate([prefix_kv[1].astype(v_new.dtype), v_new], axis=1)
    else:
        k_all, v_all = k_new, v_new
    masks = _split(mask, groups)
    outs = []
    for g, xg in enumerate(xs):
        if xg is None:
            outs.append(None)
            continue
        p = lp[f"group_{g}"]
        o = _attention(qs[g].dtype)(qs[g], k_all, v_all, masks[g], d ** -0.5)
        xg = xg + nn.dense(p["o_proj"], o.reshape(b, xg.shape[1], -1))
        hg = nn.rms_norm(p["post_attn_norm"], xg, eps)
        mp = p["mlp"]
        ff = jax.nn.silu(nn.dense(mp["gate"], hg)) * nn.dense(mp["up"], hg)
        ff = constrain(ff, ("batch", "seq", "mlp"))
        outs.append(xg + nn.dense(mp["down"], ff))
    out = constrain(_merge(outs, groups, tn), ("batch", "seq", "act_embed"))
    return out, (k_new, v_new)


def forward(params: nn.Params, cfg: ModelConfig, x, positions, mask, groups: Groups = None,
            prefix_kv=None, deepstack=None):
    """Run the decoder over new tokens.

    x [B, T, H] input embeddings; positions [3, B, T] M-RoPE ids; mask [B, T, S + T] (S = prefix cache length,
    0 without a cache); groups: static per-group token indices (None = dense); prefix_kv: None or a dict
    ``{"k": [L, B, S, nkv, d], "v": ...}`` of cached keys/values that the new tokens also attend to;
    deepstack: None or ``(visual_index [B, Nv] int, visual_valid [B, Nv] bool, feats [n_ds, B, Nv, H])``, added
    at the visual positions after each of the first ``n_ds`` layers (Qwen3-VL DeepStack).

    Returns (h [B, T, H] after each group's final norm, kv {"k": [L, B, T, nkv, d], "v": ...} of the new tokens).
    """
    t = cfg.text
    x = constrain(x, ("batch", "seq", "act_embed"))
    cos, sin = rope.mrope_cos_sin(t, positions, x.dtype)
    rows = jnp.arange(x.shape[0])[:, None]

    def body(x, xs):
        lp, i, pk = xs
        x, kv = _layer(lp, cfg, x, cos, sin, mask, groups, pk)
        if deepstack is not None and deepstack[2].shape[0]:
            # Layer i < n_ds adds DeepStack feature i at the visual positions (a select, so one body serves
            # every layer of the scan).
            vidx, vvalid, feats = deepstack
            n_ds = feats.shape[0]
            f = jax.lax.dynamic_index_in_dim(feats, jnp.minimum(i, n_ds - 1), keepdims=False)
            keep = vvalid & (i < n_ds)
            x = x.at[rows, vidx].add(f.astype(x.dtype) * keep[..., None].astype(x.dtype))
        return x, kv

    body = nn.remat(body, cfg.remat)
    pk = None if prefix_kv is None else (prefix_kv["k"], prefix_kv["v"])
    xs = (params["layers"], jnp.arange(t.num_layers), pk)
    if cfg.scan_layers:
        x, (ks, vs) = jax.lax.scan(body, x, xs)
    else:
        kvs = []
        for i in range(t.num_layers):
            x, kv = body(x, jax.tree.map(lambda a: a[i], xs))
            kvs.append(kv)
        ks, vs = jnp.stack([k for k, _ in kvs]), jnp.stack([v for _, v in kvs])
    parts = _split(x, groups)
    normed = [None if p is None else nn.rms_norm(params["final_norm"][f"group_{g}"], p, t.rms_norm_eps)
              for g, p in enumerate(parts)]
    h = _merge(normed, groups, x.shape[1])
    return h, {"k": ks, "v": vs}


def groups_for_modalities(cfg: ModelConfig, modalities: Sequence[str]) -> Groups:
    """Static per-group token indices for a sequence whose token i has modality letter ``modalities[i]``."""
    if len(cfg.mot.groups) == 1:
        return None
    buckets: list[list[int]] = [[] for _ in cfg.mot.groups]
    for i, m in enumerate(modalities):
        buckets[cfg.mot.group_of(m)].append(i)
    return tuple(tuple(b) for b in buckets)
