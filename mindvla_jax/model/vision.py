"""The Qwen3-VL vision tower: patch embedding, ViT blocks with 2-D rotary attention, 2x2 patch merger and
DeepStack mergers.

Layout. Patches are always kept in *merge order*: the ``spatial_merge_size**2`` (2x2) patches that the
merger fuses into one language token are consecutive, windows in raster order over the image (this is the
Hugging Face processor's ``pixel_values`` layout). The merger is then a plain reshape ``[L, D] -> [L/4, 4D]``,
and the position tables (learned position embedding, rotary angles) are permuted once, at trace time, into
the same order.

Two entry points share one tower:

* :func:`encode_packed` -- the Hugging Face layout: flattened patches of several images of different sizes
  packed along one axis, attention block-diagonal per image (and per temporal frame), from a static grid.
* :func:`encode_images` -- the driving model: same-size camera views as a batch ``[N, H, W, 3]``; the batch axis
  is the block diagonal, so no mask is materialised. Preprocessing is the Qwen3-VL image processor's.

Frozen ViT, trained merger (paper appendix "Architectural and Optimization Details": the vision encoder is
frozen, the visual merger trains). The tower is two functions: :func:`_vit` (patch embedding, position
embedding, blocks) returns the last hidden states and the DeepStack taps (the hidden states after the blocks in
``deepstack_visual_indexes``); :func:`merge_features` (``merger``, ``deepstack/merger_j``) maps them to the
language-model embeddings and the DeepStack features. With ``freeze_vit`` the ViT parameters go through
``stop_gradient``: the ViT has no tangents, so autodiff keeps only its outputs (the mergers' inputs) and the
backward pass never re-runs it.

Numerics follow Hugging Face ``Qwen3VLVisionModel``: LayerNorms (eps 1e-6) in fp32, tanh-GELU in the blocks
(``hidden_act``) but *exact* GELU in the mergers, rotary embedding applied in fp32, attention logits and softmax in
fp32. Everything else computes in the dtype of the input; matmuls accumulate in fp32 (:func:`nn.dot`).

The ViT blocks are stacked along a leading ``layers`` axis and run as one ``jax.lax.scan`` body (as the
decoder's layers, :mod:`mindvla_jax.model.backbone`), under the model's one remat policy. The DeepStack taps
are written into a carried ``[n_ds, ...]`` buffer at the tapped blocks, so one body serves every block.

Parameter tree (kernels are ``[in, out]``); the first three subtrees are the ViT, the last two
(``TRAINED_KEYS``) the merger::

    patch_embed   {kernel [C*tp*p*p, Dv], bias [Dv]}      # Conv3d with stride = kernel, as a matmul
    pos_embed     {embedding [num_position_embeddings, Dv]}
    blocks        {norm1, attn: {qkv [depth, Dv, 3Dv] (+bias), proj}, norm2, mlp: {fc1, fc2}}  # stacked
    merger        {norm [Dv], fc1 [4Dv, 4Dv], fc2 [4Dv, out]}
    deepstack     {merger_j: {norm [4Dv], fc1, fc2}}      # post-shuffle norm, one per deepstack index
"""

from __future__ import annotations

from functools import lru_cache

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import nn
from mindvla_jax.config import VisionConfig
from mindvla_jax.sharding import constrain

Grid = tuple[tuple[int, int, int], ...]

# Top-level parameter subtrees that train when the ViT is frozen (the paper's "visual merger").
TRAINED_KEYS = ("merger", "deepstack")


# --------------------------------------------------------------------------------------------------- params
def _init_ln(dim: int):
    return nn.init_layer_norm(dim, "norm")


def _init_merger(key, cfg: VisionConfig, postshuffle: bool):
    k1, k2 = jax.random.split(key)
    wide = cfg.hidden_size * cfg.spatial_merge_size ** 2
    return {
        "norm": _init_ln(wide if postshuffle else cfg.hidden_size),
        "fc1": nn.init_dense(k1, wide, wide, ("vision_embed", "vision_mlp"), bias=True),
        "fc2": nn.init_dense(k2, wide, cfg.out_hidden_size, ("vision_mlp", "embed"), bias=True),
    }


def init_vision(key, cfg: VisionConfig):
    """Boxed parameters of the tower (see the module docstring for the tree)."""
    d, f = cfg.hidden_size, cfg.intermediate_size
    k_patch, k_pos, k_blocks, k_merger, k_ds = jax.random.split(key, 5)

    def init_block(kb):
        kq, kp, k1, k2 = jax.random.split(kb, 4)
        return {
            "norm1": _init_ln(d),
            "attn": {"qkv": nn.init_dense(kq, d, 3 * d, ("vision_embed", "vision_mlp"), bias=True),
                     "proj": nn.init_dense(kp, d, d, ("vision_mlp", "vision_embed"), bias=True)},
            "norm2": _init_ln(d),
            "mlp": {"fc1": nn.init_dense(k1, d, f, ("vision_embed", "vision_mlp"), bias=True),
                    "fc2": nn.init_dense(k2, f, d, ("vision_mlp", "vision_embed"), bias=True)},
        }

    blocks = nn.stacked(init_block, jax.random.split(k_blocks, cfg.depth))
    n_ds = len(cfg.deepstack_visual_indexes)
    return {
        "patch_embed": nn.init_dense(k_patch, patch_dim(cfg), d, ("vision_patch", "vision_embed"), bias=True),
        "pos_embed": {"embedding": nn.param(k_pos, (cfg.num_position_embeddings, d), ("pos", "vision_embed"))},
        "blocks": blocks,
        "merger": _init_merger(k_merger, cfg, postshuffle=False),
        "deepstack": {f"merger_{j}": _init_merger(k, cfg, postshuffle=True)
                      for j, k in enumerate(jax.random.split(k_ds, n_ds))} if n_ds else {},
    }


def patch_dim(cfg: VisionConfig) -> int:
    """Width of one flattened patch: channels x temporal_patch x patch x patch (the processor's layout)."""
    return cfg.in_channels * cfg.temporal_patch_size * cfg.patch_size ** 2


# -------------------------------------------------------------------------------------- static grid tables
def _merge_order(h: int, w: int, m: int) -> np.ndarray:
    """Raster index of each patch listed in merge order (m x m windows consecutive, windows in raster)."""
    return np.arange(h * w).reshape(h // m, m, w // m, m).transpose(0, 2, 1, 3).reshape(-1)


def _interp_axis(n: int, side: int) -> tuple[np.ndarray, np.ndarray]:
    """Bilinear taps (2 per target) into a ``side``-long table for ``n`` targets, align_corners=True:
    target i sits at i*(side-1)/(n-1) in the table; the upper tap is clamped to the border."""
    src = np.arange(n, dtype=np.float32) * np.float32(side - 1) / np.float32(max(n - 1, 1))
    lo = np.floor(src)
    frac = (src - lo).astype(np.float32)
    taps = np.stack([lo, lo + 1], -1).astype(np.int64).clip(0, side - 1)
    weights = np.stack([1 - frac, frac], -1).astype(np.float32)
    return taps, weights


@lru_cache(maxsize=64)
def _grid_tables(cfg: VisionConfig, t: int, h: int, w: int):
    """Per-patch tables of one (t, h, w) grid, in merge order: learned-position gather indices and bilinear
    weights [t*h*w, 4] (the four taps ordered (h0 w0, h0 w1, h1 w0, h1 w1)), and the (row, col) rotary
    positions [t*h*w, 2]. Frames of a video repeat the same spatial tables."""
    m = cfg.spatial_merge_size
    if h % m or w % m:
        raise ValueError(f"vision grid (h={h}, w={w}) patches must be a multiple of spatial_merge_size={m}")
    side = int(round(cfg.num_position_embeddings ** 0.5))
    ht, hw_ = _interp_axis(h, side)
    wt, ww = _interp_axis(w, side)
    idx = (ht[:, None, :, None] * side + wt[None, :, None, :]).reshape(h * w, 4)
    wgt = (hw_[:, None, :, None] * ww[None, :, None, :]).reshape(h * w, 4)
    rows, cols = np.meshgrid(np.arange(h), np.arange(w), indexing="ij")
    pos = np.stack([rows.reshape(-1), cols.reshape(-1)], -1)
    order = _merge_order(h, w, m)
    return (np.tile(idx[order], (t, 1)), np.tile(wgt[order], (t, 1)), np.tile(pos[order], (t, 1)))


def _rotary(cfg: VisionConfig, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cos, sin [L, head_dim] of the axial 2-D rotary: a quarter of the frequencies rotate with the patch
    row, a quarter with the column, and the rotate-half layout duplicates the half."""
    hd = cfg.hidden_size // cfg.num_heads
    half = hd // 2
    inv = 1.0 / (cfg.rope_theta ** (np.arange(0, half, 2, dtype=np.float32) / np.float32(half)))
    inv = inv.astype(np.float32)
    ang = (pos[:, :, None].astype(np.float32) * inv).reshape(len(pos), half)
    ang = np.concatenate([ang, ang], -1)
    return np.cos(ang).astype(np.float32), np.sin(ang).astype(np.float32)


def _pos_embed(params, idx: np.ndarray, wgt: np.ndarray, dtype):
    """Learned position embedding bilinearly resampled to the grid: a weighted sum of 4 gathered rows."""
    rows = jnp.take(params["pos_embed"]["embedding"], jnp.asarray(idx), axis=0)  # [L, 4, D]
    return jnp.sum(rows * jnp.asarray(wgt)[:, :, None], axis=1).astype(dtype)


# ---------------------------------------------------------------------------------------------------- tower
def _rotate_half(x):
    x1, x2 = jnp.split(x, 2, axis=-1)
    return jnp.concatenate([-x2, x1], axis=-1)


def _block(p, cfg: VisionConfig, x, cos, sin, mask):
    """One pre-norm ViT block. x [B, L, D]; cos/sin [L, hd] fp32; mask [1, L, L] bool or None."""
    b, n, d = x.shape
    nh = cfg.num_heads
    hd = d // nh
    h = nn.layer_norm(p["norm1"], x, cfg.layer_norm_eps)
    qkv = nn.dense(p["attn"]["qkv"], h).reshape(b, n, 3, nh, hd)
    q, k, v = qkv[:, :, 0], qkv[:, :, 1], qkv[:, :, 2]
    c, s = cos[None, :, None, :], sin[None, :, None, :]
    qf, kf = q.astype(jnp.float32), k.astype(jnp.float32)
    q = (qf * c + _rotate_half(qf) * s).astype(x.dtype)
    k = (kf * c + _rotate_half(kf) * s).astype(x.dtype)
    if mask is None:
        mask = jnp.ones((1, n, n), bool)
    a = nn.masked_softmax_attention(q, k, v, mask, hd ** -0.5).reshape(b, n, d)
    x = x + nn.dense(p["attn"]["proj"], a)
    h = nn.layer_norm(p["norm2"], x, cfg.layer_norm_eps)
    h = nn.dense(p["mlp"]["fc2"], nn.ACTIVATIONS[cfg.hidden_act](nn.dense(p["mlp"]["fc1"], h)))
    return constrain(x + h, ("batch", "seq", "vision_embed"))


def _merge(p, cfg: VisionConfig, x, postshuffle: bool):
    """Fuse each m x m window (consecutive in merge order) into one token: [B, L, D] -> [B, L/m^2, out].
    The final merger normalises each patch before the shuffle; DeepStack mergers normalise after it."""
    b, n, d = x.shape
    unit = cfg.spatial_merge_size ** 2
    if postshuffle:
        x = nn.layer_norm(p["norm"], x.reshape(b, n // unit, unit * d), cfg.layer_norm_eps)
    else:
        x = nn.layer_norm(p["norm"], x, cfg.layer_norm_eps).reshape(b, n // unit, unit * d)
    return nn.dense(p["fc2"], nn.gelu_exact(nn.dense(p["fc1"], x)))


def _vit(params, cfg: VisionConfig, patches, pos, cos, sin, mask, remat: str = "none", scan: bool = True):
    """The frozen part: patches [B, L, patch_dim] in merge order, pos [L, D] -> (hidden [B, L, D] after the last
    block, taps [n_ds, B, L, D] after each block in ``deepstack_visual_indexes``, in block order).
    ``remat`` names the block body's policy (:data:`mindvla_jax.nn.REMAT_POLICIES`); ``scan=False`` loops."""
    x = nn.dense(params["patch_embed"], patches) + pos[None]
    cos, sin = jnp.asarray(cos), jnp.asarray(sin)
    tapped = sorted(set(cfg.deepstack_visual_indexes))
    slot = np.full(cfg.depth, -1, np.int32)  # block i -> its tap slot, -1 if untapped
    slot[tapped] = np.arange(len(tapped))
    slot = jnp.asarray(slot)

    def body(carry, xs):
        x, taps = carry
        bp, i = xs
        x = _block(bp, cfg, x, cos, sin, mask)
        if tapped:
            s = slot[i]
            taps = jnp.where(s >= 0, jax.lax.dynamic_update_index_in_dim(taps, x, jnp.maximum(s, 0), 0), taps)
        return (x, taps), None

    body = nn.remat(body, remat)
    taps = jnp.zeros((len(tapped),) + x.shape, x.dtype)
    xs = (params["blocks"], jnp.arange(cfg.depth))
    if scan:
        (x, taps), _ = jax.lax.scan(body, (x, taps), xs)
    else:
        for i in range(cfg.depth):
            (x, taps), _ = body((x, taps), jax.tree.map(lambda a: a[i], xs))
    return x, taps


def merge_features(params, cfg: VisionConfig, hidden, taps):
    """The trained part: the final merger on ``hidden`` [B, L, D] and one DeepStack merger per tap
    [n_ds, B, L, D] -> (embeds [B, L/4, out], deepstack [n_ds, B, L/4, out]). Reads only
    ``params["merger"]`` and ``params["deepstack"]``."""
    embeds = _merge(params["merger"], cfg, hidden, postshuffle=False)
    # Taps come in block order; merger_j belongs to the j-th entry of deepstack_visual_indexes.
    blocks = sorted(set(cfg.deepstack_visual_indexes))
    ds = [_merge(params["deepstack"][f"merger_{cfg.deepstack_visual_indexes.index(i)}"], cfg, taps[k],
                 postshuffle=True) for k, i in enumerate(blocks)]
    return embeds, (jnp.stack(ds) if ds else jnp.zeros((0,) + embeds.shape, embeds.dtype))


def split_params(params) -> tuple[dict, dict]:
    """(ViT params, merger params): everything outside ``TRAINED_KEYS`` is the ViT."""
    vit = {k: v for k, v in params.items() if k not in TRAINED_KEYS}
    return vit, {k: v for k, v in params.items() if k in TRAINED_KEYS}


def _tower(params, cfg: VisionConfig, patches, pos_fn, cos, sin, mask, freeze_vit: bool, remat: str = "none",
           scan: bool = True):
    """ViT then mergers. ``pos_fn(vit_params)`` builds the position embedding from the (possibly stopped) ViT
    parameters, so that with ``freeze_vit`` no gradient reaches any ViT leaf, the learned position table
    included, while the mergers still train."""
    vit, head = split_params(params)
    if freeze_vit:
        vit = jax.lax.stop_gradient(vit)
    hidden, taps = _vit(vit, cfg, patches, pos_fn(vit), cos, sin, mask, remat, scan)
    return merge_features(head, cfg, hidden, taps)


def encode_packed(params, cfg: VisionConfig, pixel_values, grid_thw: Grid, freeze_vit: bool = False,
                  remat: str = "none", scan: bool = True):
    """Encode images packed in the Hugging Face processor layout.

    pixel_values [N_patches, C*tp*p*p] (each image's patches in merge order, images concatenated);
    grid_thw: static ((t, h, w), ...) in patches per image. Attention is block-diagonal per image and frame.
    Returns (embeds [N_merged, out_hidden], deepstack [n_deepstack, N_merged, out_hidden]),
    N_merged = N_patches / spatial_merge_size^2. ``freeze_vit``, ``remat``, ``scan``: as in :func:`encode_images`.
    """
    grid_thw = tuple(tuple(int(v) for v in g) for g in grid_thw)
    total = sum(t * h * w for t, h, w in grid_thw)
    if pixel_values.ndim != 2 or pixel_values.shape != (total, patch_dim(cfg)):
        raise ValueError(f"pixel_values shape {tuple(pixel_values.shape)} does not match grid_thw {grid_thw}: "
                         f"expected ({total}, {patch_dim(cfg)})")
    tables = [_grid_tables(cfg, t, h, w) for t, h, w in grid_thw]
    idx = np.concatenate([tb[0] for tb in tables])
    wgt = np.concatenate([tb[1] for tb in tables])
    cos, sin = _rotary(cfg, np.concatenate([tb[2] for tb in tables]))
    # One segment per frame of each image/video: attention never crosses a segment.
    seg = np.repeat(np.arange(sum(t for t, _, _ in grid_thw)),
                    [h * w for t, h, w in grid_thw for _ in range(t)])
    mask = None if len(grid_thw) == 1 and grid_thw[0][0] == 1 else jnp.asarray(seg[:, None] == seg[None, :])[None]
    dtype = pixel_values.dtype
    embeds, ds = _tower(params, cfg, pixel_values[None], lambda p: _pos_embed(p, idx, wgt, dtype), cos, sin, mask,
                        freeze_vit, remat, scan)
    return embeds[0], ds[:, 0]


def preprocess(cfg: VisionConfig, images, dtype=None):
    """Qwen3-VL image processing of already-resized images, without the resize.

    images [N, H, W, C] uint8 or float in [0, 255], H and W multiples of patch_size * spatial_merge_size.
    Rescale by 1/255, normalise with ``image_mean``/``image_std``, repeat the frame ``temporal_patch_size``
    times and patchify in merge order. Returns patches [N, (H/p)*(W/p), C*tp*p*p] in ``dtype`` (default:
    the input's float dtype, float32 for integer input).
    """
    if dtype is None:
        dtype = images.dtype if jnp.issubdtype(images.dtype, jnp.floating) else jnp.float32
    n, hh, ww, c = images.shape
    p, m, tp = cfg.patch_size, cfg.spatial_merge_size, cfg.temporal_patch_size
    if c != cfg.in_channels or hh % (p * m) or ww % (p * m):
        raise ValueError(f"images shape {tuple(images.shape)}: need {cfg.in_channels} channels and H, W multiples "
                         f"of patch_size*spatial_merge_size={p * m} (resize in the data pipeline)")
    x = images.astype(jnp.float32) * (1.0 / 255.0)
    x = (x - jnp.asarray(cfg.image_mean, jnp.float32)) / jnp.asarray(cfg.image_std, jnp.float32)
    gh, gw = hh // p, ww // p
    x = x.reshape(n, gh // m, m, p, gw // m, m, p, c)
    # -> [N, gh/m, gw/m, m, m, C, p, p]: merge windows, then patches within a window, then (C, p, p).
    x = x.transpose(0, 1, 4, 2, 5, 7, 3, 6)
    x = jnp.broadcast_to(x[:, :, :, :, :, :, None], x.shape[:6] + (tp, p, p))
    return x.reshape(n, gh * gw, c * tp * p * p).astype(dtype)


def encode_images(params, cfg: VisionConfig, images, dtype=None, freeze_vit: bool = False, remat: str = "none",
                  scan: bool = True):
    """Encode same-size camera views: images [N, H, W, 3] (uint8 or float in [0, 255], already resized to a
    multiple of patch_size * spatial_merge_size). Each view attends only to itself (the batch axis).
    Returns (embeds [N, n_tok, out_hidden], deepstack [n_deepstack, N, n_tok, out_hidden]),
    n_tok = (H / (p m)) * (W / (p m)). Equals :func:`encode_packed` on the same images.

    ``freeze_vit`` (the paper's training setup): no gradient flows into the ViT parameters (patch embedding,
    position table, blocks) while the mergers train. The values are the same either way. ``remat``: the
    block body's remat policy (the model's ``cfg.remat``); ``scan=False`` unrolls the blocks in Python.
    """
    patches = preprocess(cfg, images, dtype)
    gh, gw = images.shape[1] // cfg.patch_size, images.shape[2] // cfg.patch_size
    idx, wgt, pos = _grid_tables(cfg, 1, gh, gw)
    cos, sin = _rotary(cfg, pos)
    return _tower(params, cfg, patches, lambda p: _pos_embed(p, idx, wgt, patches.dtype), cos, sin, None,
                  freeze_vit, remat, scan)
