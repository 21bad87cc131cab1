"""The module system: parameters are plain pytrees, modules are pure functions.

Every module is a pair of functions::

    init_<name>(key, ...) -> boxed params   # a dict tree whose leaves are `flax.core.meta.Partitioned`
    <name>(params, x, ...) -> y              # pure; params already unboxed

``Partitioned`` leaves carry the *logical* axis names of each parameter (``embed``, ``mlp``, ``heads``...).
:func:`unbox` splits a boxed tree into ``(params, logical_axes)``; the sharding rules table in
:mod:`mindvla_jax.sharding` maps logical names to mesh axes. Keeping parameters as plain dicts makes the
Hugging Face weight mapping, ``jax.lax.scan`` over frames, and orbax checkpoints straightforward: the jit
boundary is always a pure function of ``(params, batch, rng)``.

Matmuls go through :func:`dot`, which accumulates in fp32 (``preferred_element_type``): on CPU a bf16 matmul
with fp32 accumulation uses the fast AMX path, and on accelerators it is the standard mixed-precision recipe.
"""

from __future__ import annotations

import math
from typing import Any, Sequence

import jax
import jax.numpy as jnp
from flax.core import meta

Params = dict[str, Any]
Partitioned = meta.Partitioned

DTYPES = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


# ----------------------------------------------------------------------------------------------- parameters
def param(key, shape: Sequence[int], axes: Sequence[str | None], init: str | float = "normal",
          dtype=jnp.float32) -> Partitioned:
    """One parameter with its logical axis names.

    ``init``: "normal" (std 0.02, the Qwen initializer range), "zeros", "ones", "lecun" (fan-in scaled), or a
    float std.
    """
    shape = tuple(int(s) for s in shape)
    if len(axes) != len(shape):
        raise ValueError(f"param of shape {shape} needs {len(shape)} axis names, got {tuple(axes)}")
    if init == "zeros":
        value = jnp.zeros(shape, dtype)
    elif init == "ones":
        value = jnp.ones(shape, dtype)
    elif init == "lecun":
        value = jax.random.normal(key, shape, dtype) / math.sqrt(max(shape[0], 1))
    else:
        std = 0.02 if init == "normal" else float(init)
        value = std * jax.random.normal(key, shape, dtype)
    return Partitioned(value, names=tuple(axes))


def unbox(boxed: Params) -> tuple[Params, Params]:
    """Split a boxed tree into (values, logical axis names); both trees have the same structure."""
    is_box = lambda x: isinstance(x, Partitioned)
    values = jax.tree.map(lambda p: p.value if is_box(p) else p, boxed, is_leaf=is_box)
    axes = jax.tree.map(lambda p: p.names if is_box(p) else (None,) * jnp.ndim(p), boxed, is_leaf=is_box)
    return values, axes


def stacked(init_fn, keys, axis: str = "layers") -> Params:
    """Boxed parameters of ``len(keys)`` identical layers stacked along a new leading axis named ``axis``.

    ``init_fn(key)`` returns one layer's boxed tree. The layers are initialised under ``jax.vmap`` (one trace,
    whatever the depth) and every leaf gets ``axis`` prepended to its logical names, so the stack shards
    like its layers and ``jax.lax.scan`` can run one layer body over it."""
    names = unbox(jax.eval_shape(init_fn, keys[0]))[1]
    values = jax.vmap(lambda k: unbox(init_fn(k))[0])(keys)
    return jax.tree.map(lambda v, n: Partitioned(v, names=(axis,) + tuple(n)), values, names,
                        is_leaf=lambda x: isinstance(x, tuple))


def keys(key, n: int):
    return list(jax.random.split(key, n))


def cast(tree, dtype):
    """Cast floating leaves to the compute dtype (fp32 master weights stay untouched outside)."""
    return jax.tree.map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, tree)


def count(tree) -> int:
    return int(sum(x.size for x in jax.tree.leaves(tree)))


# ------------------------------------------------------------------------------------------------- remat
# The one remat table (``ModelConfig.remat``): what a layer body saves for the backward pass.
#   none -- everything (no recomputation; most memory)
#   full -- nothing but the layer's input: the layer forward is recomputed once in the backward pass
#   dots -- the outputs of the weight matmuls (no batch dims): only the cheap element-wise work is redone
REMAT_POLICIES = {
    "none": None,
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}


def remat(fn, name: str):
    """``fn`` under the remat policy ``name`` of :data:`REMAT_POLICIES` (``fn`` itself for ``none``).

    Applied to the body of a layer scan and nowhere else, so no computation sits under two checkpoints
    (nested remat would recompute the inner layers once per enclosing level). ``prevent_cse=False`` is safe
    inside a scan, which already keeps XLA from merging the recomputation with the forward."""
    if name == "none":
        return fn
    return jax.checkpoint(fn, policy=REMAT_POLICIES[name], prevent_cse=False)


# ------------------------------------------------------------------------------------------------ primitives
def dot(x, w, spec: str | None = None):
    """``x @ w`` (or an einsum ``spec``) accumulated in fp32, returned in x's dtype."""
    if spec is None:
        y = jnp.matmul(x, w.astype(x.dtype), preferred_element_type=jnp.float32)
    else:
        y = jnp.einsum(spec, x, w.astype(x.dtype), preferred_element_type=jnp.float32)
    return y.astype(x.dtype)


def init_dense(key, d_in: int, d_out: int, axes: tuple[str | None, str | None], bias: bool = False,
               init: str | float = "normal") -> Params:
    k1, _ = jax.random.split(key)
    p = {"kernel": param(k1, (d_in, d_out), axes, init)}
    if bias:
        p["bias"] = param(None, (d_out,), (axes[1],), "zeros")
    return p


def dense(p: Params, x):
    y = dot(x, p["kernel"])
    if "bias" in p:
        y = y + p["bias"].astype(y.dtype)
    return y


def init_rms_norm(dim: int, axis: str | None = "norm") -> Params:
    return {"scale": param(None, (dim,), (axis,), "ones")}


def rms_norm(p: Params, x, eps: float):
    """RMSNorm computed in fp32 and cast back before the scale, as Hugging Face Qwen3 does."""
    xf = x.astype(jnp.float32)
    xf = xf * jax.lax.rsqrt(jnp.mean(xf * xf, axis=-1, keepdims=True) + eps)
    return p["scale"].astype(x.dtype) * xf.astype(x.dtype)


def init_layer_norm(dim: int, axis: str | None = "norm") -> Params:
    return {"scale": param(None, (dim,), (axis,), "ones"), "bias": param(None, (dim,), (axis,), "zeros")}


def layer_norm(p: Params, x, eps: float):
    xf = x.astype(jnp.float32)
    mu = jnp.mean(xf, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(xf - mu), axis=-1, keepdims=True)
    y = (xf - mu) * jax.lax.rsqrt(var + eps)
    return (y * p["scale"].astype(jnp.float32) + p["bias"].astype(jnp.float32)).astype(x.dtype)


def gelu_tanh(x):
    return jax.nn.gelu(x, approximate=True)


def gelu_exact(x):
    return jax.nn.gelu(x, approximate=False)


ACTIVATIONS = {"gelu_pytorch_tanh": gelu_tanh, "gelu": gelu_exact, "silu": jax.nn.silu}


def init_mlp(key, dims: Sequence[int], axes: Sequence[str | None], bias: bool = True) -> Params:
    """A plain MLP ``dims[0] -> ... -> dims[-1]``; ``axes`` names each width (len(dims) entries)."""
    ks = keys(key, len(dims) - 1)
    return {f"layer_{i}": init_dense(ks[i], dims[i], dims[i + 1], (axes[i], axes[i + 1]), bias=bias)
            for i in range(len(dims) - 1)}


def mlp(p: Params, x, act=jax.nn.silu):
    n = len(p)
    for i in range(n):
        x = dense(p[f"layer_{i}"], x)
        if i < n - 1:
            x = act(x)
    return x


def sinusoidal_embedding(t, dim: int, min_period: float = 4e-3, max_period: float = 4.0):
    """Sine-cosine embedding of a scalar time in [0, 1] (pi0 convention), shape [..., dim]."""
    if dim % 2:
        raise ValueError(f"sinusoidal embedding width must be even, got {dim}")
    frac = jnp.linspace(0.0, 1.0, dim // 2, dtype=jnp.float32)
    period = min_period * (max_period / min_period) ** frac
    ang = (2 * jnp.pi / period) * jnp.asarray(t, jnp.float32)[..., None]
    return jnp.concatenate([jnp.sin(ang), jnp.cos(ang)], axis=-1)


NEG_INF = float(jnp.finfo(jnp.float32).min)


def masked_softmax_attention(q, k, v, mask, scale: float):
    """Dot-product attention in fp32 logits.

    q [B, Tq, Hq, D], k/v [B, Tk, Hq, D] (already expanded to the query heads), mask [B, Tq, Tk] bool.
    Rows with no visible key (padding queries) produce zeros rather than NaN.
    """
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k, preferred_element_type=jnp.float32) * scale
    logits = jnp.where(mask[:, None], logits, NEG_INF)
    probs = jax.nn.softmax(logits, axis=-1)
    probs = jnp.where(mask[:, None].any(-1, keepdims=True), probs, 0.0)
    return jnp.einsum("bhqk,bkhd->bqhd", probs.astype(v.dtype), v, preferred_element_type=jnp.float32
                      ).astype(q.dtype)
