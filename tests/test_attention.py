"""mindvla_jax.model.attention (jax.nn.dot_product_attention) computes what backbone.attend computes."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mindvla_jax.model import attention, backbone


def _inputs(nq, nkv, b=2, tq=5, tk=9, d=16, dtype=jnp.float32, seed=0):
    rng = np.random.default_rng(seed)
    q, k, v = (jnp.asarray(rng.normal(size=s), dtype) for s in ((b, tq, nq, d), (b, tk, nkv, d), (b, tk, nkv, d)))
    mask = rng.random((b, tq, tk)) < 0.6
    mask[0, 1] = False  # a query that sees nothing -> 0
    mask[1, :, 0] = True
    return q, k, v, jnp.asarray(mask)


@pytest.mark.parametrize("nq,nkv", [(4, 4), (4, 2), (6, 1), (2, 6), (3, 8)])
def test_matches_backbone_attend(nq, nkv):
    q, k, v, mask = _inputs(nq, nkv)
    with jax.default_matmul_precision("highest"):
        ref = backbone.attend(q, k, v, mask, 0.3)
        out = attention.dot_product_attention(q, k, v, mask, 0.3, implementation="xla")
        auto = attention.dot_product_attention(q, k, v, mask, 0.3)
    assert out.shape == ref.shape and out.dtype == q.dtype
    np.testing.assert_allclose(out, ref, atol=1e-6)
    np.testing.assert_array_equal(out, auto)  # on CPU the automatic choice is the XLA path
    assert not np.asarray(out[0, 1]).any()  # no visible key -> exactly 0


def test_gradients_match_backbone_attend():
    q, k, v, mask = _inputs(4, 2)
    loss = lambda f: lambda q, k, v: jnp.sum(jnp.sin(f(q, k, v, mask, 0.25)))
    with jax.default_matmul_precision("highest"):
        g_ref = jax.grad(loss(backbone.attend), argnums=(0, 1, 2))(q, k, v)
        g_new = jax.grad(loss(attention.dot_product_attention), argnums=(0, 1, 2))(q, k, v)
    for a, b in zip(g_new, g_ref):
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_bfloat16_close_to_backbone_attend():
    q, k, v, mask = _inputs(4, 2, dtype=jnp.bfloat16)
    out = attention.dot_product_attention(q, k, v, mask, 0.25)
    ref = backbone.attend(q, k, v, mask, 0.25)
    assert out.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(out, np.float32), np.asarray(ref, np.float32), atol=3e-2)


def test_choose_implementation():
    assert attention.choose_implementation(jnp.bfloat16, "gpu") == "cudnn"
    assert attention.choose_implementation(jnp.float16, "gpu") == "cudnn"
    assert attention.choose_implementation(jnp.float32, "gpu") == "xla"
    assert attention.choose_implementation(jnp.bfloat16, "cpu") == "xla"
