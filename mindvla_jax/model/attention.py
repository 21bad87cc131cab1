"""Shared attention through ``jax.nn.dot_product_attention``, so a backend with a fused kernel (cuDNN flash
attention on NVIDIA GPUs) runs it fused.

Same contract as :func:`mindvla_jax.model.backbone.attend` (it is meant to replace it there):

* q [B, Tq, nq, d]; k, v [B, Tk, nkv, d]; mask [B, Tq, Tk] bool (True = visible); ``scale`` multiplies q.k.
* Grouped-query attention for nq >= nkv (query head h reads key/value head h // (nq / nkv), as Hugging Face's
  ``repeat_kv``); a narrow group with nq < nkv reads key/value head floor(h * nkv / nq).
* A query row with no visible key returns 0 (a padding query), not the uniform average a bare softmax over
  masked logits would give.
* The output has q's dtype; logits and softmax are fp32.

Backend choice (``implementation=None``): ``"cudnn"`` on a GPU for bf16/fp16 inputs, otherwise ``"xla"``
(JAX's einsum path). Shapes cuDNN refuses (it raises at trace time) fall back to ``"xla"``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

FUSED_DTYPES = (jnp.bfloat16, jnp.float16)


def choose_implementation(dtype, platform: str | None = None) -> str:
    """``"cudnn"`` where a fused kernel exists for this platform and dtype, else ``"xla"``."""
    platform = platform or jax.default_backend()
    return "cudnn" if platform == "gpu" and jnp.dtype(dtype) in [jnp.dtype(d) for d in FUSED_DTYPES] else "xla"


def dot_product_attention(q, k, v, mask, scale: float, implementation: str | None = None):
    """Masked multi-head attention: q [B,Tq,nq,d], k/v [B,Tk,nkv,d], mask [B,Tq,Tk] -> [B,Tq,nq,d] (q.dtype).

    ``implementation``: None (choose, see :func:`choose_implementation`), ``"xla"`` or ``"cudnn"`` (forced:
    errors are raised, not hidden)."""
    nq, nkv = q.shape[2], k.shape[2]
    if nq < nkv:  # narrow group: each query head reads an evenly strided key/value head
        idx = (np.arange(nq) * nkv) // nq
        k, v = k[:, :, idx], v[:, :, idx]
    k, v = k.astype(q.dtype), v.astype(q.dtype)
    m = jnp.asarray(mask, bool)[:, None]  # [B, 1, Tq, Tk]: one mask for every head
    impl = implementation or choose_implementation(q.dtype)
    call = lambda how: jax.nn.dot_product_attention(q, k, v, mask=m, scale=scale, implementation=how)
    if impl == "cudnn" and implementation is None:
        try:
            out = call("cudnn")
        except (ValueError, NotImplementedError, TypeError, RuntimeError):
            out = call("xla")
    else:
        out = call(impl)
    seen = jnp.any(mask, axis=-1)[:, :, None, None]  # [B, Tq, 1, 1]
    return jnp.where(seen, out, jnp.zeros((), out.dtype)).astype(q.dtype)
