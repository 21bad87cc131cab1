"""MindVLA-U1: one frame-step through the unified backbone, and its losses.

``frame_forward`` assembles the tokens of one frame-step (memory, vision, ego-state, question, answer, noisy
action) in the layout of an ordering, runs the shared MoT backbone once and reads out LM logits at the answer
slots and the flow-matching velocity at the action slots. ``frame_loss`` adds L = L_AR + L_FM. Both are pure
functions of ``(params, batch, memory_tokens, rng)``; ``cfg`` and ``ordering`` are static.

Parameter tree::

    {"text": backbone params, "vision": vision tower (ViT + merger; with ``vision.frozen`` only the merger
     trains), "action": state encoder + action head + intent table,
     "action_stats": {"mean", "std"} (dataset statistics, never trained),
     "memory": propagation transformer (added by mindvla_jax.streaming, which composes model and memory)}
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import nn
from mindvla_jax.config import ModelConfig
from mindvla_jax.model import action as act
from mindvla_jax.model import backbone, tokens, vision
from mindvla_jax.model.masks import ROLE, attention_mask

# Parameter subtrees that are not trained by the optimizer (dataset statistics).
NON_TRAINABLE = ("action_stats",)


def init_boxed(key, cfg: ModelConfig) -> nn.Params:
    """Boxed parameters of the frame model (backbone, vision, action modules, statistics) without the
    streaming memory, which :func:`mindvla_jax.streaming.init_params` adds from the layer above."""
    k_text, k_vis, k_act = jax.random.split(key, 3)
    return {
        "text": backbone.init_backbone(k_text, cfg),
        "vision": vision.init_vision(k_vis, cfg.vision),
        "action": act.init_action_modules(k_act, cfg),
        "action_stats": act.init_action_stats(cfg.action.dim, cfg),
    }


def compute_params(params, cfg: ModelConfig):
    """The parameters a forward pass computes with: everything but the dataset statistics, cast to the
    compute dtype; with ``action.intent_prototypes`` the statistics' class prototypes ride along in the
    action subtree (``action/intent_prototypes``), since the intent table is built from them. One function
    for the training forward and every sampler."""
    dtype = nn.DTYPES[cfg.dtype]
    p = nn.cast({k: v for k, v in params.items() if k != "action_stats"}, dtype)
    if cfg.action.intent_prototypes:
        p["action"] = {**p["action"], "intent_prototypes": params["action_stats"]["prototypes"]}
    return p


def init_params(key, cfg: ModelConfig):
    """Return (params, logical_axes) of the frame model alone (no ``memory`` subtree)."""
    return nn.unbox(init_boxed(key, cfg))


# ------------------------------------------------------------------------------------------ input checking
def expected_shapes(cfg: ModelConfig, batch: int) -> dict[str, tuple[tuple[int, ...], str]]:
    tk, a = cfg.tokens, cfg.action
    h, w = tk.image_size
    return {
        "images": ((batch, tk.num_views, h, w, 3), "uint8|float"),
        "past_states": ((batch, a.num_past, 6), "float"),
        "question_ids": ((batch, tk.question_len), "int"),
        "question_mask": ((batch, tk.question_len), "bool"),
        "answer_ids": ((batch, tk.answer_len), "int"),
        "answer_mask": ((batch, tk.answer_len), "bool"),
        "future_xy": ((batch, a.horizon, 2), "float"),
        "future_vel": ((batch, a.horizon, 2), "float"),
        "has_future_vel": ((batch,), "bool"),
        "intent": ((batch,), "int"),
        "intent20": ((batch,), "int"),
    }


def check_batch(cfg: ModelConfig, batch: dict, required=("images", "past_states", "question_ids",
                                                          "question_mask")) -> int:
    """Validate a frame batch before jit: raises ValueError naming the field, the expected and the actual shape
    or dtype. Returns the batch size."""
    if "past_states" not in batch:
        raise ValueError("batch is missing field `past_states`")
    b = int(np.shape(batch["past_states"])[0])
    spec = expected_shapes(cfg, b)
    for name in set(required) | (set(spec) & set(batch)):
        if name not in batch:
            raise ValueError(f"batch is missing field `{name}` (expected shape {spec[name][0]})")
        shape, kinds = spec[name]
        x = batch[name]
        got = tuple(np.shape(x))
        if got != shape:
            raise ValueError(f"batch field `{name}` has shape {got}, expected {shape}")
        dt = np.dtype(getattr(x, "dtype", np.asarray(x).dtype))
        ok = any((k == "float" and np.issubdtype(dt, np.floating)) or (k == "int" and np.issubdtype(dt, np.integer))
                 or (k == "bool" and dt == np.bool_) or (k == "uint8" and dt == np.uint8) for k in kinds.split("|"))
        if not ok:
            raise ValueError(f"batch field `{name}` has dtype {dt}, expected {kinds}")
    return b


# -------------------------------------------------------------------------------------------- token inputs
def prefix_embeddings(params, cfg: ModelConfig, batch, memory_tokens, dtype):
    """Embeddings of the non-action segments: dict role -> [B, n, H], plus DeepStack features of the views."""
    tk = cfg.tokens
    b = batch["past_states"].shape[0]
    text = params["text"]
    images = batch["images"]
    v = tk.num_views
    flat = images.reshape((b * v,) + images.shape[2:])
    # Frozen: the ViT gets no gradient; the mergers train either way.
    emb, ds = vision.encode_images(params["vision"], cfg.vision, flat, dtype, freeze_vit=cfg.vision.frozen,
                                   remat=cfg.remat, scan=cfg.scan_layers)
    n_tok = emb.shape[1]
    emb = emb.reshape(b, v, n_tok, -1)
    vs = backbone.embed_tokens(text, jnp.full((b, v, 1), tk.vision_start_id), dtype)
    ve = backbone.embed_tokens(text, jnp.full((b, v, 1), tk.vision_end_id), dtype)
    seg = {
        "V": jnp.concatenate([vs, emb.astype(dtype), ve], axis=2).reshape(b, v * (n_tok + 2), -1),
        "S": act.encode_state(params["action"], batch["past_states"]).astype(dtype),
        "Q": backbone.embed_tokens(text, batch["question_ids"], dtype),
    }
    if tokens.memory_len(cfg):
        if memory_tokens is None:
            raise ValueError(f"memory tokens [B, {tokens.memory_len(cfg)}, {cfg.hidden}] are required "
                             "(memory is enabled in the config)")
        want = (b, tokens.memory_len(cfg), cfg.hidden)
        if tuple(memory_tokens.shape) != want:
            raise ValueError(f"memory_tokens has shape {tuple(memory_tokens.shape)}, expected {want}")
        seg["M"] = memory_tokens.astype(dtype)
    if "answer_ids" in batch:
        seg["R"] = backbone.embed_tokens(text, batch["answer_ids"], dtype)
    deep = ds.reshape(ds.shape[0], b, v * n_tok, -1).astype(dtype)
    return seg, deep


def assemble(layout: tokens.Layout, segments: dict, lo: int = 0, hi: int | None = None):
    """Concatenate, in the layout's order, the segment embeddings that lie in slots [lo, hi) -> [B, T, H]."""
    hi = layout.length if hi is None else hi
    parts = [segments[role] for role, (start, n) in sorted(layout.segment.items(), key=lambda kv: kv[1][0])
             if n and start >= lo and start + n <= hi]
    return jnp.concatenate(parts, axis=1)


def sequence_inputs(cfg: ModelConfig, layout: tokens.Layout, batch):
    """(valid [B,T], positions [3,B,T], mask [B,T,T]) of a full frame-step sequence."""
    b = batch["past_states"].shape[0]
    valid = tokens.token_valid(layout, batch.get("question_mask"), batch.get("answer_mask"), b)
    pos = tokens.positions(layout, valid)
    mask = attention_mask(layout.blocks, layout.blocks, valid, valid)
    return valid, pos, mask


def frame_forward(params, cfg: ModelConfig, batch, memory_tokens, ordering: str, x_t=None, t=None,
                  intent_cls=None):
    """One pass of the unified backbone over a frame-step.

    Returns a dict with ``hidden`` [B, T, H] (final-normed), ``valid`` [B, T], ``logits`` [B, La, V] (answer
    slots, if the ordering has an answer) and ``velocity`` [B, N, 6] (if it has action tokens).
    """
    dtype = nn.DTYPES[cfg.dtype]
    p = compute_params(params, cfg)
    seg, deep = prefix_embeddings(p, cfg, batch, memory_tokens, dtype)
    return embedded_forward(p, cfg, batch, ordering, seg, deep, x_t, t, intent_cls)


def embedded_forward(p, cfg: ModelConfig, batch, ordering: str, segments: dict, deep, x_t=None, t=None,
                     intent_cls=None):
    """The backbone part of :func:`frame_forward`, from the prefix embeddings that :func:`prefix_embeddings`
    returned (``p`` already cast to the compute dtype). Split out so that a caller running several passes over
    one frame (the naive sampler's Euler steps) runs the vision tower once."""
    layout = tokens.build_layout(cfg, ordering)
    dtype = nn.DTYPES[cfg.dtype]
    b = batch["past_states"].shape[0]
    seg = dict(segments)
    if "A" in layout.segment:
        rows = act.conditioning_rows(cfg, ordering, intent_cls)   # action_first: unconditional (no label leak)
        seg["A"] = act.embed_actions(p["action"], cfg, x_t.astype(dtype), t, rows)
    x = assemble(layout, seg)
    valid, pos, mask = sequence_inputs(cfg, layout, batch)
    groups = backbone.groups_for_modalities(cfg, layout.modalities)
    vidx = jnp.broadcast_to(jnp.asarray(layout.vision_index), (b, len(layout.vision_index)))
    h, _ = backbone.forward(p["text"], cfg, x, pos, mask, groups,
                            deepstack=(vidx, jnp.ones(vidx.shape, bool), deep))
    out = {"hidden": h, "valid": valid}
    if "R" in layout.segment:
        out["logits"] = backbone.lm_logits(p["text"], cfg, h[:, layout.slots("R")])
    if "A" in layout.segment:
        out["velocity"] = act.velocity(p["action"], h[:, layout.slots("A")])
    return out


def context_slots(layout: tokens.Layout) -> np.ndarray:
    """[T] bool: the slots the streaming memory compresses after the pass (memory, vision, ego-state,
    question). Answer and noisy action slots are left out, so that training (answers given, random t) and
    inference (answers decoded later, actions not yet denoised) write the same context."""
    return np.isin(layout.roles, [ROLE[r] for r in "MVSQ"])


def ar_loss_sum(logits, answer_ids, weight):
    """Cross-entropy on answer tokens only, summed: slot k predicts answer token k+1 (slot 0 is the answer
    start); ``weight`` [B, La - 1] marks the target tokens. Returns (sum, number of target tokens)."""
    lg = logits[:, :-1].astype(jnp.float32)
    tgt = answer_ids[:, 1:]
    nll = -jnp.take_along_axis(jax.nn.log_softmax(lg, -1), tgt[..., None], axis=-1)[..., 0]
    return jnp.sum(nll * weight), jnp.sum(weight)


def ar_loss(logits, answer_ids, answer_mask):
    """Token-mean answer cross-entropy and the number of target tokens."""
    s, n = ar_loss_sum(logits, answer_ids, answer_mask[:, 1:].astype(jnp.float32))
    return s / jnp.maximum(n, 1.0), n


def fm_loss_sum(cfg: ModelConfig, v, target, weight):
    """Weighted MSE of the velocity (per-component weights position 1.0, velocity 0.5, acceleration 0.5),
    averaged over a sample's waypoints and channels and summed over the samples ``weight`` [B] keeps.
    Returns (sum, number of samples)."""
    err = jnp.square(v - target) * act.loss_weights(cfg)
    per = jnp.mean(err, axis=(1, 2))
    return jnp.sum(per * weight), jnp.sum(weight)


def fm_loss(cfg: ModelConfig, v, target, weight=None):
    """Sample-mean flow-matching loss (over the samples ``weight`` keeps, all if None)."""
    w = jnp.ones(v.shape[:1], jnp.float32) if weight is None else weight
    s, n = fm_loss_sum(cfg, v, target, w)
    return s / jnp.maximum(n, 1.0)


def row_keys(rng, b: int):
    """One key per batch element: ``rng`` is a single key (split into ``b``) or already ``[b]`` keys (raw
    ``[b, 2]`` uint32 or typed). Per-row keys make a sample's noise independent of which microbatch, device or
    ordering slice it is computed in."""
    r = jnp.asarray(rng)
    typed = jax.dtypes.issubdtype(r.dtype, jax.dtypes.prng_key)
    return jax.random.split(r, b) if r.ndim == (0 if typed else 1) else r


def loss_masks(batch):
    """(flow-matching weight [..., B], answer-token weight [..., B, La - 1]) of a batch: a sample's action loss
    counts where it has a logged future and is a real frame; an answer token counts where it is a real token
    of a real frame (slot k predicts token k + 1, so token 0, the answer start, is never a target)."""
    lead = batch["past_states"].shape[:-2]
    ok = batch["valid"].astype(bool) if "valid" in batch else jnp.ones(lead, bool)
    fm = batch["has_future"].astype(bool) & ok if "has_future" in batch else ok
    ar = batch["answer_mask"][..., 1:].astype(bool) & ok[..., None]
    return fm.astype(jnp.float32), ar.astype(jnp.float32)


def loss_counts(cfg: ModelConfig, batch, ordering: str):
    """(answer tokens, flow-matching samples) that ``frame_loss`` sums over ``batch`` (any leading axes) under
    ``ordering``: the normalisers of a step's loss, known before any forward pass."""
    layout = tokens.build_layout(cfg, ordering)
    fm, ar = loss_masks(batch)
    zero = jnp.zeros((), jnp.float32)
    return (jnp.sum(ar) if "R" in layout.segment else zero), (jnp.sum(fm) if "A" in layout.segment else zero)


def frame_loss(params, cfg: ModelConfig, batch, memory_tokens, ordering: str, rng, train: bool = True):
    """L = L_AR + L_FM for one frame-step. Returns (loss, aux): ``loss`` is the frame's mean (token-mean
    cross-entropy plus sample-mean flow matching); aux holds the parts (``loss_ar``, ``loss_fm``), their sums
    and counts (``ar_sum`` / ``ar_count`` over answer tokens, ``fm_sum`` / ``fm_count`` over samples, from
    which a step builds its exact mean over any split of the batch), the hidden states and their validity
    (which the streaming memory writes back). ``rng``: one key, or one key per batch element."""
    layout = tokens.build_layout(cfg, ordering)
    b = batch["past_states"].shape[0]
    k = jax.vmap(lambda r: jax.random.split(r, 3))(row_keys(rng, b))
    k_noise, k_time, k_drop = k[:, 0], k[:, 1], k[:, 2]
    x_t = t = cls = target = None
    # Frames without a logged future (test frames) and padding frames of a short window carry no action loss;
    # padding frames carry no answer loss either.
    weight, ar_weight = loss_masks(batch)
    if "A" in layout.segment:
        raw = act.action_targets(batch["future_xy"], batch["past_states"], batch.get("future_vel"),
                                 batch.get("has_future_vel"))
        x0 = act.normalize(params["action_stats"], raw)
        eps = jax.vmap(lambda r: jax.random.normal(r, x0.shape[1:], jnp.float32))(k_noise)
        t = jax.vmap(lambda r: act.sample_time(r, (), cfg))(k_time)
        x_t = t[:, None, None] * eps + (1 - t[:, None, None]) * x0
        target = eps - x0
        cls = act.training_rows(cfg, batch, k_drop, train)
    out = frame_forward(params, cfg, batch, memory_tokens, ordering, x_t, t, cls)
    zero = jnp.zeros((), jnp.float32)
    ar_sum = ar_count = fm_sum = fm_count = zero
    if "logits" in out:
        ar_sum, ar_count = ar_loss_sum(out["logits"], batch["answer_ids"], ar_weight)
    if "velocity" in out:
        fm_sum, fm_count = fm_loss_sum(cfg, out["velocity"], target, weight)
    l_ar, l_fm = ar_sum / jnp.maximum(ar_count, 1.0), fm_sum / jnp.maximum(fm_count, 1.0)
    aux = {"loss_ar": l_ar, "loss_fm": l_fm, "answer_tokens": ar_count, "ar_sum": ar_sum, "ar_count": ar_count,
           "fm_sum": fm_sum, "fm_count": fm_count, "hidden": out["hidden"],
           "hidden_valid": out["valid"] & jnp.asarray(context_slots(layout))[None]}
    return l_ar + l_fm, aux


def trainable_mask(cfg: ModelConfig, params) -> dict:
    """Pytree of bools: which leaves the optimizer updates. The dataset statistics never train. With
    ``cfg.vision.frozen`` (the paper's setup: "the vision encoder is frozen; the visual merger ... [is] jointly
    trained") only ``vision/merger`` and ``vision/deepstack`` of the vision tower train; the ViT leaves
    (patch embedding, position table, blocks) stay outside the optimizer."""
    def key(k):
        return k.key if hasattr(k, "key") else str(k)

    def flag(path, _):
        top = key(path[0])
        if top in NON_TRAINABLE:
            return False
        if top == "vision" and cfg.vision.frozen:
            return len(path) > 1 and key(path[1]) in vision.TRAINED_KEYS
        return True

    return jax.tree_util.tree_map_with_path(flag, params)
