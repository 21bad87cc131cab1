"""The Qwen3-VL vision tower against Hugging Face (tiny random models built locally, fp32, eager attention)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mindvla_jax import nn
from mindvla_jax.config import VisionConfig
from mindvla_jax.hf import load
from mindvla_jax.hf.weights import leaf_shapes
from mindvla_jax.model import vision as V
from mindvla_jax.sharding import RULES
from tests import hf_tiny

torch = pytest.importorskip("torch")

TOL = 1e-4
# Whole-tower jit: one compile per shape instead of op-by-op dispatch.
encode_packed = jax.jit(V.encode_packed, static_argnums=(1, 3))
encode_images = jax.jit(V.encode_images, static_argnums=(1,))


@pytest.fixture(scope="module", params=sorted(hf_tiny.CONFIGS))
def tiny(request, tmp_path_factory):
    model = hf_tiny.build(request.param)
    path = hf_tiny.save(model, tmp_path_factory.mktemp(request.param))
    cfg, params = load(path)
    return model, cfg, params


def _hf_vision(model, pixel_values, grid):
    with torch.no_grad():
        out = model.model.visual(torch.as_tensor(np.asarray(pixel_values)), grid_thw=torch.as_tensor(grid),
                                 return_dict=True)
    return out.pooler_output.numpy(), np.stack([d.numpy() for d in out.deepstack_features])


def test_packed_matches_hf(tiny):
    """Several images of different (odd) sizes plus a 2-frame clip in one packed call: block-diagonal
    attention, per-image position interpolation, merger and every DeepStack merger."""
    model, cfg, params = tiny
    grid = ((1, 6, 10), (1, 4, 4), (2, 2, 6))
    n = sum(t * h * w for t, h, w in grid)
    pv = np.random.default_rng(0).standard_normal((n, V.patch_dim(cfg.vision))).astype(np.float32)
    ref, ref_ds = _hf_vision(model, pv, grid)
    with jax.default_matmul_precision("highest"):
        emb, ds = encode_packed(params["vision"], cfg.vision, jnp.asarray(pv), grid)
    assert ds.shape[0] == len(cfg.vision.deepstack_visual_indexes)
    assert hf_tiny.rel_err(emb, ref) <= TOL
    assert hf_tiny.rel_err(ds, ref_ds) <= TOL


def test_encode_images_matches_processor_and_packed(tiny):
    """uint8 camera views: our preprocessing equals the HF image processor (mean/std 0.5, no resize), and the
    batched path equals the packed path and HF."""
    from PIL import Image
    from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

    model, cfg, params = tiny
    v = cfg.vision
    p = v.patch_size
    images = np.random.default_rng(1).integers(0, 256, (2, 6 * p, 10 * p, 3), dtype=np.uint8)
    proc = Qwen2VLImageProcessorPil(patch_size=p, merge_size=v.spatial_merge_size,
                                    temporal_patch_size=v.temporal_patch_size, image_mean=[0.5] * 3,
                                    image_std=[0.5] * 3, do_resize=False)
    feats = proc([Image.fromarray(x) for x in images], return_tensors="np")
    grid = tuple(tuple(int(a) for a in g) for g in feats["image_grid_thw"])
    assert grid == ((1, 6, 10),) * 2
    patches = V.preprocess(v, jnp.asarray(images))
    np.testing.assert_allclose(np.asarray(patches).reshape(-1, patches.shape[-1]), feats["pixel_values"], atol=1e-6)

    ref, ref_ds = _hf_vision(model, feats["pixel_values"].astype(np.float32), grid)
    with jax.default_matmul_precision("highest"):
        emb, ds = encode_images(params["vision"], v, jnp.asarray(images))
        pemb, pds = encode_packed(params["vision"], v, jnp.asarray(feats["pixel_values"], jnp.float32), grid)
    n_tok = 6 * 10 // v.spatial_merge_size ** 2
    assert emb.shape == (2, n_tok, v.out_hidden_size) and ds.shape[1:] == (2, n_tok, v.out_hidden_size)
    np.testing.assert_allclose(np.asarray(emb).reshape(pemb.shape), pemb, atol=1e-5 * float(jnp.abs(pemb).max()))
    np.testing.assert_allclose(np.asarray(ds).reshape(pds.shape), pds, atol=1e-5 * float(jnp.abs(pds).max()))
    assert hf_tiny.rel_err(np.asarray(emb).reshape(ref.shape), ref) <= TOL
    assert hf_tiny.rel_err(np.asarray(ds).reshape(ref_ds.shape), ref_ds) <= TOL


def test_bfloat16_input_computes_in_bfloat16(tiny):
    _, cfg, params = tiny
    if cfg.vision.patch_size != 8:
        return  # dtype handling does not depend on the config; one compile is enough
    images = np.random.default_rng(2).integers(0, 256, (1, 4 * cfg.vision.patch_size, 4 * cfg.vision.patch_size, 3))
    f32, _ = encode_images(params["vision"], cfg.vision, jnp.asarray(images, jnp.float32))
    bf16, ds = encode_images(params["vision"], cfg.vision, jnp.asarray(images, jnp.bfloat16))
    assert bf16.dtype == jnp.bfloat16 and ds.dtype == jnp.bfloat16
    assert hf_tiny.rel_err(bf16.astype(jnp.float32), f32) < 0.1


def test_init_matches_checkpoint_layout():
    """init_vision builds exactly the tree the HF table fills, with valid logical axis names."""
    from mindvla_jax.config import get_model_config

    cfg = get_model_config("tiny")
    boxed = jax.eval_shape(lambda k: V.init_vision(k, cfg.vision), jax.random.key(0))
    values, axes = nn.unbox(boxed)
    ours = {k: v.shape for k, v in _flatten(values).items()}
    table = {p[1:]: shape for p, shape in leaf_shapes(cfg).items() if p[0] == "vision"}
    assert ours == table
    known = {name for name, _ in RULES}
    for path, names in _flatten(axes, is_leaf=lambda x: isinstance(x, tuple)).items():
        assert len(names) == len(ours[path]) and set(names) <= known, (path, names)


def _flatten(tree, prefix=(), is_leaf=None):
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict) and not (is_leaf and is_leaf(v)):
            out.update(_flatten(v, prefix + (k,), is_leaf))
        else:
            out[prefix + (k,)] = v
    return out


@settings(max_examples=25, deadline=None)
@given(hb=st.integers(1, 6), wb=st.integers(1, 6), side=st.sampled_from([4, 6, 48]), t=st.integers(1, 2))
def test_grid_tables_match_hf_helpers(hb, wb, side, t):
    """Position-embedding taps/weights and rotary positions, in merge order, for any grid, equal HF's helpers."""
    from transformers.vision_utils import get_vision_interpolation_indices_and_weights, get_vision_position_ids

    cfg = VisionConfig(depth=1, hidden_size=16, intermediate_size=16, num_heads=1, num_position_embeddings=side ** 2,
                       deepstack_visual_indexes=())
    h, w = 2 * hb, 2 * wb
    grid = torch.tensor([[t, h, w]])
    ref_idx, ref_wgt = get_vision_interpolation_indices_and_weights(grid, side, "bilinear", True, 2)
    ref_pos = get_vision_position_ids(grid, 2)
    idx, wgt, pos = V._grid_tables(cfg, t, h, w)
    np.testing.assert_array_equal(idx, ref_idx.numpy())
    np.testing.assert_allclose(wgt, ref_wgt.numpy(), atol=1e-6)
    np.testing.assert_array_equal(pos, ref_pos.numpy())


def test_bad_shapes_are_named():
    from mindvla_jax.config import get_model_config

    cfg = get_model_config("tiny").vision
    params, _ = nn.unbox(jax.eval_shape(lambda k: V.init_vision(k, cfg), jax.random.key(0)))
    with pytest.raises(ValueError, match="grid_thw"):
        V.encode_packed(params, cfg, jnp.zeros((10, V.patch_dim(cfg))), ((1, 4, 4),))
    with pytest.raises(ValueError, match="multiples of patch_size"):
        V.encode_images(params, cfg, jnp.zeros((1, 20, 32, 3)))
