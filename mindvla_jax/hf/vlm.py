"""The Hugging Face ``Qwen3VLForConditionalGeneration`` forward pass, in this project's modules.

:func:`vlm_logits` gives the logits HF gives for the same ``input_ids``, ``pixel_values``, ``image_grid_thw``
and ``attention_mask``: image-pad tokens replaced by the vision tower's merged embeddings, DeepStack features
added to the visual positions after the first ``n_deepstack`` decoder layers, M-RoPE positions from
:func:`rope_index`. It is the parity reference for the loader and a zero-shot VLM evaluator.

HF conventions reproduced here (transformers 5.x):

* Positions. With images, :func:`rope_index` (HF ``get_rope_index``): text tokens advance all three axes by one;
  an image of ``(t, h, w)`` patches occupies ``t * h/m * w/m`` tokens whose (t, h, w) ids are
  ``start + (t_i, h_i, w_i)``; the next text starts at ``max + 1``. Padded tokens (``attention_mask == 0``)
  are skipped and get position 0. Without any image HF's model does *not* call it: positions are
  ``arange(T)`` for every row, padding or not.
* Padding only masks keys (causal & key-valid); outputs at padded query positions are not meaningful in
  either implementation.
* Images are consumed in order, row by row: the k-th image-pad run in the row-major flattening of
  ``input_ids`` is the k-th entry of ``image_grid_thw``.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax.config import ModelConfig
from mindvla_jax.model import backbone, vision


def _grids(grid_thw) -> tuple[tuple[int, int, int], ...]:
    if grid_thw is None:
        return ()
    return tuple(tuple(int(v) for v in g) for g in np.asarray(grid_thw).reshape(-1, 3))


def rope_index(cfg: ModelConfig, input_ids, image_grid_thw=None, attention_mask=None, video_grid_thw=None):
    """M-RoPE position ids as HF ``Qwen3VLModel.get_rope_index``.

    input_ids [B, T] (numpy or concrete array); image_grid_thw [N_img, 3] in patches; attention_mask [B, T]
    (1 = token, 0 = padding); video_grid_thw [N_vid, 3] (each frame becomes its own (1, h, w) image, as HF
    separates frames with timestamps). Returns (positions [3, B, T] int32, deltas [B] int32) where
    ``deltas = max position + 1 - number of valid tokens`` (the offset HF adds when decoding further tokens).
    """
    ids = np.asarray(input_ids)
    b, t = ids.shape
    valid = np.ones((b, t), bool) if attention_mask is None else np.asarray(attention_mask).astype(bool)
    m = cfg.vision.spatial_merge_size
    image_id, video_id = cfg.tokens.image_pad_id, cfg.tokens.video_pad_id
    grids = {image_id: list(_grids(image_grid_thw)),
             video_id: [(1, h, w) for tt, h, w in _grids(video_grid_thw) for _ in range(tt)]}
    used = {image_id: 0, video_id: 0}
    pos = np.zeros((3, b, t), np.int64)
    deltas = np.zeros((b,), np.int64)
    for r in range(b):
        row = ids[r][valid[r]]
        out = np.zeros((3, len(row)), np.int64)
        cur, i = 0, 0
        while i < len(row):
            tok = row[i]
            if tok in grids:
                if used[tok] >= len(grids[tok]):
                    kind = "image" if tok == image_id else "video"
                    raise ValueError(f"input_ids row {r}: more {kind} placeholder runs than {kind}_grid_thw entries "
                                     f"({len(grids[tok])})")
                gt, gh, gw = grids[tok][used[tok]]
                used[tok] += 1
                n = gt * (gh // m) * (gw // m)
                if not np.all(row[i:i + n] == tok):
                    raise ValueError(f"input_ids row {r}: the placeholder run at valid token {i} is shorter than the "
                                     f"{n} tokens of its grid {(gt, gh, gw)}")
                tt, hh, ww = np.meshgrid(np.arange(gt), np.arange(gh // m), np.arange(gw // m), indexing="ij")
                out[:, i:i + n] = np.stack([tt.ravel(), hh.ravel(), ww.ravel()]) + cur
                cur = int(out[:, i:i + n].max()) + 1
                i += n
            else:
                out[:, i] = cur
                cur += 1
                i += 1
        pos[:, r, valid[r]] = out
        deltas[r] = (out.max() + 1 if len(row) else 0) - len(row)
    for tok, name in ((image_id, "image"), (video_id, "video")):
        if used[tok] != len(grids[tok]):
            raise ValueError(f"{name}_grid_thw has {len(grids[tok])} entries but input_ids hold {used[tok]} "
                             f"{name} placeholder runs")
    return pos.astype(np.int32), deltas.astype(np.int32)


def _visual_layout(cfg: ModelConfig, ids: np.ndarray, n_visual: int):
    """Where the merged vision embeddings go: per row, the image-pad positions (padded to the longest row) and
    the index of the embedding that lands there, in HF's row-major scatter order."""
    is_img = ids == cfg.tokens.image_pad_id
    if int(is_img.sum()) != n_visual:
        raise ValueError(f"input_ids hold {int(is_img.sum())} image tokens but the images give {n_visual} "
                         f"embeddings (image_grid_thw)")
    nv = max(1, int(is_img.sum(1).max()))
    b = ids.shape[0]
    index = np.zeros((b, nv), np.int32)
    valid = np.zeros((b, nv), bool)
    source = np.zeros((b, nv), np.int32)
    k = 0
    for r in range(b):
        cols = np.nonzero(is_img[r])[0]
        index[r, :len(cols)] = cols
        valid[r, :len(cols)] = True
        source[r, :len(cols)] = np.arange(k, k + len(cols))
        k += len(cols)
    return index, valid, source


@partial(jax.jit, static_argnames=("cfg", "grid"))
def _forward(params, cfg: ModelConfig, grid, ids, pixel_values, positions, key_valid, vis_index, vis_valid,
             vis_source):
    dtype = jnp.dtype(cfg.dtype)
    x = backbone.embed_tokens(params["text"], ids, dtype)
    b, t, _ = x.shape
    deepstack = None
    if grid:
        embeds, ds = vision.encode_packed(params["vision"], cfg.vision, pixel_values.astype(dtype), grid)
        feats = jnp.take(embeds, vis_source, axis=0)  # [B, Nv, H]
        rows = jnp.arange(b)[:, None]
        # Unused slots (rows with fewer image tokens) point past the end and are dropped.
        x = x.at[rows, jnp.where(vis_valid, vis_index, t)].set(feats.astype(dtype), mode="drop")
        deepstack = (vis_index, vis_valid, jnp.take(ds, vis_source, axis=1))
    mask = jnp.tril(jnp.ones((t, t), bool))[None] & key_valid[:, None, :]
    h, _ = backbone.forward(params["text"], cfg, x, positions, mask, deepstack=deepstack)
    return backbone.lm_logits(params["text"], cfg, h)


def vlm_logits(config: ModelConfig, params, input_ids, pixel_values=None, image_grid_thw=None,
               attention_mask=None):
    """Logits [B, T, vocab] of HF ``Qwen3VLForConditionalGeneration`` for the same inputs.

    input_ids [B, T]; pixel_values [N_patches, C*tp*p*p] and image_grid_thw [N_img, 3] as the HF processor
    returns them (or None for text only); attention_mask [B, T] (1 token, 0 padding) or None.
    Computes in ``config.dtype``; ``params`` = {"text": ..., "vision": ...} (unboxed).
    """
    ids = np.asarray(input_ids)
    if ids.ndim != 2:
        raise ValueError(f"input_ids must be [B, T], got shape {ids.shape}")
    b, t = ids.shape
    grid = _grids(image_grid_thw)
    if (pixel_values is None) != (not grid):
        raise ValueError("pass pixel_values and image_grid_thw together")
    key_valid = np.ones((b, t), bool) if attention_mask is None else np.asarray(attention_mask).astype(bool)
    if grid:
        positions, _ = rope_index(config, ids, grid, attention_mask)
        m2 = config.vision.spatial_merge_size ** 2
        vis_index, vis_valid, vis_source = _visual_layout(config, ids, sum(a * h * w for a, h, w in grid) // m2)
        pixel_values = jnp.asarray(pixel_values)
    else:
        # HF computes no M-RoPE index without images: plain arange on all three axes, padding included.
        positions = np.broadcast_to(np.arange(t, dtype=np.int32), (3, b, t))
        vis_index = vis_valid = vis_source = None
    return _forward(params, config, grid, jnp.asarray(ids, jnp.int32), pixel_values, jnp.asarray(positions),
                    jnp.asarray(key_valid), vis_index, vis_valid, vis_source)
