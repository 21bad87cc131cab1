"""The propagation transformer: a Q-Former that reads the channel into m_i and writes h_i back into it.

Paper appendix: "N_m learnable query vectors cross-attend to the modulated channel via a Q-Former-style
transformer, producing m_i ... the same transformer symmetrically compresses the backbone outputs h_i into
N_m tokens that are written back".

Decisions (not fixed by the paper):

* **Shared trunk, per-role heads.** READ and WRITE run the same ``num_layers`` layers (one set of weights,
  which is what "the same transformer" says), but each role has its own N_m learnable queries, its own
  RMSNorm on the source tokens and its own output projection. The two roles compress different sources
  (motion-modulated memory tokens vs. raw backbone outputs of very different scale) into different targets
  (a backbone input prefix vs. a stored entry); separate query sets and source norms let one trunk serve
  both, at a cost of ~2 (N_m + H) H parameters next to the trunk's ~num_layers * (8 + 2 mlp_ratio) H^2.
* **Layer = pre-norm self-attention among the queries, cross-attention to the source, MLP** (BLIP-2's
  Q-Former order). Self-attention among N_m queries is cheap (N_m^2) and lets the queries coordinate which
  part of the source each one summarises.
* **Masking.** Source tokens with ``valid`` False are masked out of the cross-attention. A query row with no
  visible key gets exactly zero attention output (:func:`mindvla_jax.nn.masked_softmax_attention`), and the
  projections have no bias, so with an all-invalid channel the read is a function of the parameters alone:
  the first frame of every sequence sees the same learned prefix.
* The source is RMS-normed once per role (it does not change across layers, so a per-layer source norm
  would only be a diagonal scale that the key/value projections already absorb).

Shapes: queries [N_m, H]; ``propagate`` maps source [B, S, H] (+ valid [B, S]) to [B, N_m, H]. The number of
heads is ``MemoryConfig.num_heads``, the MLP width ``mlp_ratio * H``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from mindvla_jax import nn
from mindvla_jax.config import ModelConfig

ROLES = ("read", "write")


def _init_attention(key, h: int) -> nn.Params:
    kq, kk, kv, ko = nn.keys(key, 4)
    return {"q": nn.init_dense(kq, h, h, ("embed", "heads")), "k": nn.init_dense(kk, h, h, ("embed", "heads")),
            "v": nn.init_dense(kv, h, h, ("embed", "heads")), "o": nn.init_dense(ko, h, h, ("heads", "embed"))}


def _init_layer(key, cfg: ModelConfig) -> nn.Params:
    h = cfg.hidden
    k_self, k_cross, k_mlp = nn.keys(key, 3)
    return {
        "self_norm": nn.init_rms_norm(h), "self_attn": _init_attention(k_self, h),
        "cross_norm": nn.init_rms_norm(h),
        "cross_attn": _init_attention(k_cross, h),
        "mlp_norm": nn.init_rms_norm(h),
        "mlp": nn.init_mlp(k_mlp, (h, cfg.memory.mlp_ratio * h, h), ("embed", "mlp", "embed"), bias=False),
    }


def init_propagation(key, cfg: ModelConfig) -> nn.Params:
    m, h = cfg.memory, cfg.hidden
    k_layers, *k_roles = nn.keys(key, 1 + len(ROLES))
    roles = {}
    for role, k in zip(ROLES, k_roles):
        kq, ko = nn.keys(k, 2)
        roles[role] = {"queries": nn.param(kq, (m.num_tokens, h), ("memory_tokens", "embed")),
                       "source_norm": nn.init_rms_norm(h),
                       "out": nn.init_dense(ko, h, h, ("embed", "embed"))}
    return {
        **roles,
        "layers": {f"layer_{i}": _init_layer(k, cfg) for i, k in enumerate(nn.keys(k_layers, m.num_layers))},
        "final_norm": nn.init_rms_norm(h),
    }


def _attention(p: nn.Params, x, src, mask, num_heads: int):
    """Multi-head attention from x [B, Tq, H] to src [B, Tk, H] under mask [B, Tq, Tk]."""
    b, tq, h = x.shape
    d = h // num_heads
    q = nn.dense(p["q"], x).reshape(b, tq, num_heads, d)
    k = nn.dense(p["k"], src).reshape(b, src.shape[1], num_heads, d)
    v = nn.dense(p["v"], src).reshape(b, src.shape[1], num_heads, d)
    out = nn.masked_softmax_attention(q, k, v, mask, 1.0 / math.sqrt(d))
    return nn.dense(p["o"], out.reshape(b, tq, h))


def propagate(params: nn.Params, cfg: ModelConfig, role: str, source, source_valid):
    """Compress ``source`` [B, S, H] (``source_valid`` [B, S] bool) into N_m tokens [B, N_m, H] for ``role``."""
    if role not in ROLES:
        raise ValueError(f"propagate: role must be one of {ROLES}, got {role!r}")
    b, s, h = source.shape
    if h != cfg.hidden or source_valid.shape != (b, s):
        raise ValueError(f"propagate({role}): source {source.shape} must be [B, S, {cfg.hidden}] with "
                         f"source_valid [B, S], got source_valid {source_valid.shape}")
    eps, nh, n_m = cfg.text.rms_norm_eps, cfg.memory.num_heads, cfg.memory.num_tokens
    dtype = jnp.dtype(cfg.dtype)
    rp = params[role]
    src = nn.rms_norm(rp["source_norm"], source.astype(dtype), eps)
    x = jnp.broadcast_to(rp["queries"].astype(dtype)[None], (b, n_m, h))
    self_mask = jnp.ones((b, n_m, n_m), bool)
    cross_mask = jnp.broadcast_to(source_valid.astype(bool)[:, None, :], (b, n_m, s))
    for i in range(cfg.memory.num_layers):
        lp = params["layers"][f"layer_{i}"]
        y = nn.rms_norm(lp["self_norm"], x, eps)
        x = x + _attention(lp["self_attn"], y, y, self_mask, nh)
        x = x + _attention(lp["cross_attn"], nn.rms_norm(lp["cross_norm"], x, eps), src, cross_mask, nh)
        x = x + nn.mlp(lp["mlp"], nn.rms_norm(lp["mlp_norm"], x, eps), act=nn.gelu_exact)
    return nn.dense(rp["out"], nn.rms_norm(params["final_norm"], x, eps))
