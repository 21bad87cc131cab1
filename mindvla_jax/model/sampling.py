"""Inference for every ordering: a prefix KV cache, Euler steps over the action tokens only, batched Intent-CFG,
and autoregressive answer decoding with a KV cache (paper: "Fast/Slow Systems", Intent-CFG).

Cached path (``sample``):

1. The prefix (every slot before the action segment: M V S Q, plus the answer in ``vqa_first``) runs through
   the backbone once; its keys/values are kept.
2. ``vqa_first``: the answer is decoded token by token into the answer slots (each step one token attending to
   the cache, its keys/values written back), unless a templated answer is given (``vqa_first`` fast mode).
   The first decoded token is the WOD intent token, which selects the intent embedding when
   ``intent_source="predicted"`` (the deployed path); the second, where the model emits one, is the MindLabel
   intent token (``vocabulary="mindlabel"``). With a given answer the predicted source first replaces the
   answer's intent tokens by the model's own (:func:`_predict_intents`): it never reads the label.
3. Euler steps from t = 1 to 0 run only the N action tokens against the immutable cache. With batched CFG
   the conditional and unconditional action tokens sit side by side in ONE sequence per row (2N query tokens,
   positions duplicated), and a branch mask (:func:`masks.attention_mask` ``q_branch``/``k_branch``) lets
   each branch see the prefix and its own tokens only: the math of two separate passes, one backbone pass per
   step, and the prefix cache keeps its batch size B instead of being duplicated per branch (what remains is
   ``backbone.forward``'s own join of cache and new keys, once per layer, as in every cached pass).
   v = v_u + s (v_c - v_u).
   ``batched_cfg=False`` runs the two branches as two passes over the same cache.
   Every action pass, and so its mask, goes through one function (:func:`_action_pass`).
4. ``action_first``: after denoising, the clean trajectory (x_0 at t = 0) is embedded and cached, and the
   answer is decoded after it, so the commentary sees the trajectory. The action is unconditional there
   (train and infer): an intent in the action tokens would be visible to the answer that predicts it.

:func:`plan_conditions` plans a batch under a list of (vocabulary, class) conditions and guidance scales (the
Intent-CFG fan-out).

``sample_naive`` is the paper's procedure and the reference for tests and ``mindvla bench sample``: the prefix
embeddings (vision tower included) once per frame, then the whole sequence through the backbone at every Euler
step, CFG as two passes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import nn
from mindvla_jax.config import INTENT_SOURCES, ModelConfig
from mindvla_jax.intents import VOCABULARIES, intent_index
from mindvla_jax.model import action as act
from mindvla_jax.model import backbone, tokens
from mindvla_jax.model import model as M
from mindvla_jax.model.masks import attention_mask


def _forward_slots(p, cfg, layout, x, lo, hi, valid, pos, cache=None, deepstack=None):
    """Run slots [lo, hi) of the layout, attending to ``cache`` (slots [0, lo)) and to themselves."""
    q_blocks = layout.blocks[lo:hi]
    k_blocks = layout.blocks[:hi]
    mask = attention_mask(q_blocks, k_blocks, valid[:, :hi], valid[:, lo:hi])
    groups = backbone.groups_for_modalities(cfg, layout.modalities[lo:hi])
    return backbone.forward(p["text"], cfg, x, pos[:, :, lo:hi], mask, groups, prefix_kv=cache,
                            deepstack=deepstack)


def _concat_cache(a, b):
    if a is None:
        return b
    return {k: jnp.concatenate([a[k], b[k]], axis=2) for k in ("k", "v")}


def _class_of_token(ids, token):
    """Class index of ``token`` [B] among the intent token ``ids`` of one vocabulary; -1 if it is none of them."""
    ids = jnp.asarray(ids or (-1,))
    hit = token[:, None] == ids[None]
    return jnp.where(hit.any(-1), jnp.argmax(hit, -1), -1).astype(jnp.int32)


def _intent_from_tokens(cfg: ModelConfig, token):
    """Decoded WOD intent token [B] -> embedding row (the unconditional row if it is not a WOD intent token)."""
    return act.class_rows(cfg, "wod", _class_of_token(cfg.tokens.intent_token_ids, token))


def _mindlabel_from_tokens(cfg: ModelConfig, token):
    """Decoded MindLabel intent token [B] -> embedding row (the unconditional row if it is none)."""
    return act.class_rows(cfg, "mindlabel", _class_of_token(cfg.tokens.mindlabel_token_ids, token))


def _predict_intents(cfg: ModelConfig, answer_logits, answer_ids, answer_mask):
    """The model's own intent tokens for a *given* answer, so that the ``predicted`` source never reads the
    label the given answer carries.

    ``answer_logits(ids)`` returns the LM logits [B, La, V] of the answer slots holding ``ids``. Slot 0 (the
    answer start) sees nothing of the answer, so its logits, restricted to the WOD intent tokens, give the
    predicted WOD token, which replaces the given one at slot 1; slot 1 then (seeing the predicted WOD token,
    not the label) gives the MindLabel prediction, restricted to the MindLabel tokens, which replaces the
    given MindLabel token at slot 2 where the answer has one. Returns (ids with the predicted intent tokens,
    WOD row [B], MindLabel row [B])."""
    tk = cfg.tokens
    wod_ids = jnp.asarray(tk.intent_token_ids)
    has = answer_mask[:, 1].astype(bool)
    wod_tok = wod_ids[jnp.argmax(answer_logits(answer_ids)[:, 0][:, wod_ids], -1)]
    ids = answer_ids.at[:, 1].set(jnp.where(has, wod_tok, answer_ids[:, 1]))
    wod_row = jnp.where(has, _intent_from_tokens(cfg, wod_tok), act.uncond_row(cfg))
    if not tk.mindlabel_token_ids:
        return ids, wod_row, jnp.full_like(wod_row, act.uncond_row(cfg))
    ml_ids = jnp.asarray(tk.mindlabel_token_ids)
    ml_tok = ml_ids[jnp.argmax(answer_logits(ids)[:, 1][:, ml_ids], -1)]
    given_ml = _class_of_token(tk.mindlabel_token_ids, answer_ids[:, 2]) >= 0
    ids = ids.at[:, 2].set(jnp.where(given_ml & answer_mask[:, 2], ml_tok, ids[:, 2]))
    ml_row = jnp.where(has, _mindlabel_from_tokens(cfg, ml_tok), act.uncond_row(cfg))
    return ids, wod_row, ml_row


def _pick(logits, rng, temperature: float):
    if temperature <= 0:
        return jnp.argmax(logits, -1).astype(jnp.int32)
    return jax.random.categorical(rng, logits / temperature, -1).astype(jnp.int32)


def _decode_answer(p, cfg, layout, cache, valid, rng, temperature, max_len):
    """Greedy/temperature decoding into the answer slots. ``cache`` covers slots [0, A_start); ``valid`` [B, T]
    is the full-layout validity (answer slots beyond the start are filled in here).

    ``max_len`` (None = La) may be a traced integer: one executable serves every length limit.

    Returns (answer_ids [B, La], answer_mask [B, La], cache over [0, A_end), valid)."""
    tk = cfg.tokens
    a0, la = layout.segment["R"]
    b = valid.shape[0]
    max_len = la if max_len is None else jnp.minimum(max_len, la)
    ids = jnp.full((b, la), tk.pad_id, jnp.int32).at[:, 0].set(tk.answer_start_id)
    amask = jnp.zeros((b, la), bool).at[:, 0].set(True)
    valid = valid.at[:, a0:a0 + la].set(amask)
    pos = tokens.positions(layout, valid)
    x = backbone.embed_tokens(p["text"], ids, nn.DTYPES[cfg.dtype])
    h, kv = _forward_slots(p, cfg, layout, x, a0, a0 + la, valid, pos, cache)
    cache = _concat_cache(cache, kv)
    first = backbone.lm_logits(p["text"], cfg, h[:, 0])
    rngs = jax.random.split(rng, la)
    tok = _pick(first, rngs[0], temperature)
    done = jnp.zeros((b,), bool)
    groups = backbone.groups_for_modalities(cfg, ("L",))

    def body(state):
        k, tok, ids, amask, valid, cache, done = state
        live = ~done
        ids = ids.at[:, k].set(jnp.where(live, tok, tk.pad_id))
        amask = amask.at[:, k].set(live)
        valid = jax.lax.dynamic_update_slice(valid, live[:, None], (0, a0 + k))
        pos = jax.lax.dynamic_slice_in_dim(tokens.positions(layout, valid), a0 + k, 1, axis=2)
        qb = jax.lax.dynamic_slice_in_dim(jnp.asarray(layout.blocks), a0 + k, 1)
        kb = jnp.concatenate([jnp.asarray(layout.blocks[:a0 + la]), qb])
        kvalid = jnp.concatenate([valid[:, :a0 + la].at[:, a0 + k].set(False), live[:, None]], axis=1)
        mask = attention_mask(qb, kb, kvalid, live[:, None])
        x = backbone.embed_tokens(p["text"], tok[:, None], nn.DTYPES[cfg.dtype])
        h, kv = backbone.forward(p["text"], cfg, x, pos, mask, groups, prefix_kv=cache)
        cache = {n: jax.lax.dynamic_update_slice_in_dim(cache[n], kv[n], a0 + k, axis=2) for n in ("k", "v")}
        nxt = _pick(backbone.lm_logits(p["text"], cfg, h[:, 0]), rngs[k], temperature)
        done = done | (tok == tk.eos_id)
        return k + 1, nxt, ids, amask, valid, cache, done

    def cond(state):
        k, *_, done = state
        return (k < max_len) & ~jnp.all(done)

    state = (jnp.int32(1), tok, ids, amask, valid, cache, done)
    _, _, ids, amask, valid, cache, _ = jax.lax.while_loop(cond, body, state)
    return ids, amask, cache, valid


def _select_intent(cfg, batch, intent_source, predicted=None, vocabulary: str = "wod"):
    """Embedding rows [B] that condition the action under ``intent_source`` (config.INTENT_SOURCES), read in
    ``vocabulary`` ('wod' or 'mindlabel'; the rows of :mod:`mindvla_jax.model.action`):

    * ``none``: the unconditional row;
    * ``trajectory``: the class of the GT future's geometry (WOD: :func:`act.trajectory_intent`; MindLabel:
      :func:`mindvla_jax.intents.mindlabel_from_trajectory`);
    * ``gt``: the label (WOD: ``batch["intent"]``; MindLabel: the sidecar's ``batch["intent20"]``; no label:
      unconditional);
    * ``predicted``: the model's own intent token, ``predicted[vocabulary]`` (rows the sampler produced)."""
    b = batch["past_states"].shape[0]
    act.vocabulary_size(cfg, vocabulary)  # a clear error for an unknown or absent vocabulary
    wod = vocabulary == "wod"
    if intent_source == "none":
        return jnp.full((b,), act.uncond_row(cfg), jnp.int32)
    if intent_source == "gt":
        if wod:
            return act.wod_rows(cfg, batch["intent"])
        if "intent20" not in batch:
            raise ValueError("intent_source='gt' with the mindlabel vocabulary needs batch field `intent20` [B] "
                             "(the label sidecar's MindLabel class, -1 for none)")
        return act.mindlabel_rows(cfg, batch["intent20"])
    if intent_source == "trajectory":
        if wod:
            return act.class_rows(cfg, "wod", act.trajectory_intent(batch["future_xy"]))
        return act.mindlabel_rows(cfg, act.trajectory_mindlabel(batch["future_xy"], batch["past_states"]))
    if intent_source == "predicted":
        if predicted is None:
            raise ValueError("intent_source='predicted' needs an ordering that decodes the answer before the "
                             "action (vqa_first)")
        ids = cfg.tokens.intent_token_ids if wod else cfg.tokens.mindlabel_token_ids
        if not ids:  # else every frame would silently fall back to unconditional
            field = "intent_token_ids" if wod else "mindlabel_token_ids"
            raise ValueError(f"intent_source='predicted' needs tokens.{field}, which this config does not set "
                             "(mindvla train --init-from resolves them from the tokenizer)")
        return predicted[vocabulary]
    raise ValueError(f"unknown intent_source {intent_source!r}; choose one of {INTENT_SOURCES}")


def _guided(v_fn, x, t, cls, uncond, cfg_scale, use_cfg: bool, batched: bool):
    """Velocity with Intent-CFG. ``v_fn(xs, ts, cs)`` evaluates R branches stacked on a leading axis (xs
    [R, B, N, D], ts and cs [R, B]) and returns their velocities [R, B, N, D]; ``batched`` asks for the
    conditional and unconditional branches in one call, otherwise they are two calls."""
    one = lambda c: v_fn(x[None], t[None], c[None])[0]
    if not use_cfg:
        return one(cls)
    unc = jnp.full_like(cls, uncond)
    if batched:
        v_c, v_u = v_fn(jnp.stack([x, x]), jnp.stack([t, t]), jnp.stack([cls, unc]))
    else:
        v_c, v_u = one(cls), one(unc)
    return v_u + cfg_scale * (v_c - v_u)


def _euler(v_fn, x, steps: int):
    """Integrate dx/dt = v from t = 1 (noise) to t = 0 (data) with ``steps`` uniform Euler steps."""
    dt = 1.0 / steps
    b = x.shape[0]

    def step(i, x):
        t = jnp.full((b,), 1.0 - i * dt, jnp.float32)
        return x - dt * v_fn(x, t)

    return jax.lax.fori_loop(0, steps, step, x)


def _action_pass(p, cfg: ModelConfig, layout, cache, valid, pos, x, t, rows):
    """The one action pass of the sampler: R branches' action tokens against the prefix ``cache``.

    ``x`` [R, B, N, 6] (normalised actions), ``t`` and ``rows`` [R, B]. The R branches sit side by side in one
    sequence per row ([B, R*N], branch-major, positions repeated); the branch mask lets each branch see the
    prefix and its own tokens only, so R branches compute exactly what R separate passes would while the
    cache keeps batch B. Every action pass (the Euler steps, both CFG branches, the clean trajectory that
    ``action_first`` caches for its answer) goes through here, so its mask is built in one place.
    Returns (hidden [R, B, N, H], keys/values of the R*N tokens)."""
    dtype = nn.DTYPES[cfg.dtype]
    x0_slot, n = layout.segment["A"]
    xs = np.arange(x0_slot, x0_slot + n)
    r, b = x.shape[:2]
    branch = np.repeat(np.arange(r), n)
    mask = attention_mask(np.tile(layout.blocks[xs], r),
                          np.concatenate([layout.blocks[:x0_slot], np.tile(layout.blocks[xs], r)]),
                          jnp.concatenate([valid[:, :x0_slot], jnp.ones((b, r * n), bool)], axis=1),
                          q_branch=branch, k_branch=np.concatenate([np.full(x0_slot, -1), branch]))
    tok = act.embed_actions(p["action"], cfg, x.reshape((r * b,) + x.shape[2:]).astype(dtype), t.reshape(-1),
                            act.conditioning_rows(cfg, layout.ordering, rows.reshape(-1)))
    tok = tok.reshape(r, b, n, -1).transpose(1, 0, 2, 3).reshape(b, r * n, -1)
    groups = backbone.groups_for_modalities(cfg, ("A",) * (r * n))
    h, kv = backbone.forward(p["text"], cfg, tok, jnp.tile(pos[:, :, xs], (1, 1, r)), mask, groups, prefix_kv=cache)
    return h.reshape(b, r, n, -1).transpose(1, 0, 2, 3), kv


def _answer_logits_fn(p, cfg, layout, cache, valid, pos):
    """``ids [B, La] -> logits [B, La, V]`` of the answer slots holding ``ids`` after the cached prefix (the
    answer segment starts where ``cache`` ends)."""
    a0, la = layout.segment["R"]

    def logits(ids):
        x = backbone.embed_tokens(p["text"], ids, nn.DTYPES[cfg.dtype])
        h, _ = _forward_slots(p, cfg, layout, x, a0, a0 + la, valid, pos, cache)
        return backbone.lm_logits(p["text"], cfg, h)

    return logits


def sample(params, cfg: ModelConfig, batch, memory_tokens, rng, ordering: str = "vqa_first",
           intent_source: str = "predicted", cfg_scale: float | None = None, steps: int | None = None,
           temperature: float = 0.0, answer: str = "decode", max_answer_len: int | None = None,
           batched_cfg: bool = True, vocabulary: str = "wod", intent_rows=None, fanout=None, denoise=None):
    """Cached sampling. Returns a dict with ``action`` [B, N, 6] (raw units), ``trajectory`` [B, N, 2],
    ``intent`` [B] (the embedding row used, :mod:`mindvla_jax.model.action`; ``act.uncond_row`` =
    unconditional) and, with an answer, ``answer_ids`` / ``answer_mask`` [B, La]. ``answer="given"`` embeds
    ``batch["answer_ids"]`` instead of decoding it (the paper's ``vqa_first_fast`` with a templated answer);
    with ``intent_source="predicted"`` its intent tokens are replaced by the model's own predictions first
    (:func:`_predict_intents`), so neither the conditioning nor the action's view of the answer reads the
    label.

    ``vocabulary`` ('wod', the deployed path, or 'mindlabel') is the vocabulary ``intent_source`` is read in.
    ``intent_rows`` [B] (embedding rows) overrides the source: the fan-out plans under chosen intents that way.
    ``action_first`` plans unconditionally whatever is asked (:func:`act.conditioning_rows`: its answer reads
    the action tokens), so there any source but ``none`` is an error.

    ``fanout`` = (rows [I], scales [S]) adds ``fanout_trajectory`` [I, S, B, N, 2]: the plan under every
    (embedding row, guidance scale) pair from the same prefix (memory, vision, question and, in ``vqa_first``,
    the decoded answer: computed once) and the same noise, so the plans differ only by their condition.
    One Euler body is traced for all pairs (``lax.map``), whatever I x S.

    ``denoise(v_fn, noise) -> (x0, extra)`` replaces the Euler integration: ``v_fn(x, t)`` is the policy's
    velocity (guided where CFG is on), ``noise`` [B, N, 6] the start at t = 1; ``extra`` is returned as
    ``out["denoise"]``. RL post-training (:mod:`mindvla_jax.rl`) integrates the Flow-GRPO SDE through it and
    scores stored paths through it, so its rollouts and log-probabilities run exactly this prefix, cache,
    mask and guidance."""
    if fanout is not None and ordering not in FANOUT_ORDERINGS:
        raise ValueError(f"fanout: ordering must be one of {FANOUT_ORDERINGS} (action_first plans "
                         f"unconditionally, vqa_only has no action), got {ordering!r}")
    if ordering == "action_first" and intent_source != "none" and intent_rows is None:
        raise ValueError(f"ordering 'action_first' plans unconditionally (its answer reads the action tokens, "
                         f"so a conditioning intent would leak into it); intent_source must be 'none', got "
                         f"{intent_source!r}")
    steps = steps or cfg.action.euler_steps
    cfg_scale = cfg.action.cfg_scale if cfg_scale is None else cfg_scale
    layout = tokens.build_layout(cfg, ordering)
    dtype = nn.DTYPES[cfg.dtype]
    p = M.compute_params(params, cfg)
    stats = params["action_stats"]
    b = batch["past_states"].shape[0]
    k_dec, k_noise, k_dec2 = jax.random.split(rng, 3)
    seg, deep = M.prefix_embeddings(p, cfg, batch, memory_tokens, dtype)
    has_act, has_ans = "A" in layout.segment, "R" in layout.segment
    answer_mask = batch.get("answer_mask") if answer == "given" else None
    valid = tokens.token_valid(layout, batch["question_mask"], answer_mask, b)
    pos = tokens.positions(layout, valid)
    decode_first = has_ans and ordering in ("vqa_first", "vqa_only") and answer == "decode"
    # vqa_first with a given answer and the predicted source: the answer's intent tokens are predicted first
    predict_given = (has_ans and has_act and ordering == "vqa_first" and answer == "given"
                     and intent_source == "predicted" and intent_rows is None)
    if decode_first or predict_given:
        first = layout.segment["R"][0]          # cache M V S Q; the answer is decoded (or predicted) next
    elif has_act:
        first = layout.segment["A"][0]          # cache everything before the action tokens
    else:
        first = sum(layout.segment["R"])        # vqa_only with a given answer: the whole sequence
    vidx = jnp.broadcast_to(jnp.asarray(layout.vision_index), (b, len(layout.vision_index)))
    x_pre = M.assemble(layout, seg, 0, first)
    h_pre, cache = _forward_slots(p, cfg, layout, x_pre, 0, first, valid, pos,
                                  deepstack=(vidx, jnp.ones(vidx.shape, bool), deep))
    # What the streaming memory writes back: the context slots of the prefix pass (see M.context_slots).
    out = {"hidden": h_pre, "hidden_valid": valid[:, :first] & jnp.asarray(M.context_slots(layout)[:first])[None]}
    predicted = None
    if decode_first:
        ids, amask, cache, valid = _decode_answer(p, cfg, layout, cache, valid, k_dec, temperature, max_answer_len)
        out.update(answer_ids=ids, answer_mask=amask)
        ml_tok = ids[:, 2] if ids.shape[1] > 2 else jnp.full((b,), -1, jnp.int32)
        predicted = {"wod": _intent_from_tokens(cfg, ids[:, 1]), "mindlabel": _mindlabel_from_tokens(cfg, ml_tok)}
    elif predict_given:
        ids, wod_row, ml_row = _predict_intents(cfg, _answer_logits_fn(p, cfg, layout, cache, valid, pos),
                                                batch["answer_ids"], batch["answer_mask"])
        a0, la = layout.segment["R"]
        _, kv = _forward_slots(p, cfg, layout, backbone.embed_tokens(p["text"], ids, dtype), a0, a0 + la, valid,
                               pos, cache)
        cache = _concat_cache(cache, kv)
        out.update(answer_ids=ids, answer_mask=batch["answer_mask"])
        predicted = {"wod": wod_row, "mindlabel": ml_row}
    elif answer == "given" and has_ans:
        out.update(answer_ids=batch["answer_ids"], answer_mask=batch["answer_mask"])
    if not has_act:
        return out
    pos = tokens.positions(layout, valid)
    n = layout.segment["A"][1]
    if intent_rows is not None:
        cls = jnp.broadcast_to(jnp.asarray(intent_rows, jnp.int32), (b,))
    else:
        cls = _select_intent(cfg, batch, intent_source, predicted, vocabulary)
    cls = act.conditioning_rows(cfg, ordering, cls)
    use_cfg = (intent_source != "none" or intent_rows is not None) and cfg_scale != 1.0 \
        and ordering != "action_first" and cfg.action.intent_conditioning

    def v_branches(x, t, c):
        h, _ = _action_pass(p, cfg, layout, cache, valid, pos, x, t, c)
        return act.velocity(p["action"], h)

    v_fn = lambda x, t: _guided(v_branches, x, t, cls, act.uncond_row(cfg), cfg_scale, use_cfg, batched_cfg)
    noise = jax.random.normal(k_noise, (b, n, cfg.action.dim), jnp.float32)
    if denoise is None:
        x0 = _euler(v_fn, noise, steps)
    else:
        x0, out["denoise"] = denoise(v_fn, noise)
    raw = act.denormalize(stats, x0)
    out.update(action=raw, trajectory=act.trajectory(raw), intent=cls, action_norm=x0)
    if fanout is not None:
        f_rows, f_scales = (jnp.asarray(a) for a in fanout)
        n_i, n_s = f_rows.shape[0], f_scales.shape[0]

        def plan(pair):
            row, scale = pair
            c = jnp.full((b,), row, jnp.int32)
            vf = lambda x, t: _guided(v_branches, x, t, c, act.uncond_row(cfg), scale, True, batched_cfg)
            return act.trajectory(act.denormalize(stats, _euler(vf, noise, steps)))

        pairs = (jnp.repeat(f_rows.astype(jnp.int32), n_s), jnp.tile(f_scales.astype(jnp.float32), n_i))
        out["fanout_trajectory"] = jax.lax.map(plan, pairs).reshape(n_i, n_s, b, n, 2)
    if ordering == "action_first":
        # Cache the clean trajectory's action tokens (t = 0), then decode the commentary after them.
        _, kv = _action_pass(p, cfg, layout, cache, valid, pos, x0[None], jnp.zeros((1, b), jnp.float32), cls[None])
        cache = _concat_cache(cache, kv)
        if answer == "decode":
            ids, amask, _, _ = _decode_answer(p, cfg, layout, cache, valid, k_dec2, temperature, max_answer_len)
            out.update(answer_ids=ids, answer_mask=amask)
    return out


def sample_naive(params, cfg: ModelConfig, batch, memory_tokens, rng, ordering: str = "vqa_first",
                 intent_source: str = "gt", cfg_scale: float | None = None, steps: int | None = None,
                 vocabulary: str = "wod"):
    """Reference sampler, the paper's procedure: the prefix embeddings (the vision tower included) are computed
    once, then the full frame-step sequence runs through the backbone at every Euler step, and CFG runs as two
    passes. The answer (for orderings that have one) is taken from ``batch`` as given; with the ``predicted``
    source its intent tokens are the model's own predictions (:func:`_predict_intents`), as in :func:`sample`."""
    if ordering == "action_first" and intent_source != "none":
        raise ValueError(f"ordering 'action_first' plans unconditionally; intent_source must be 'none', got "
                         f"{intent_source!r}")
    steps = steps or cfg.action.euler_steps
    cfg_scale = cfg.action.cfg_scale if cfg_scale is None else cfg_scale
    dtype = nn.DTYPES[cfg.dtype]
    p = M.compute_params(params, cfg)
    seg, deep = M.prefix_embeddings(p, cfg, batch, memory_tokens, dtype)
    b = batch["past_states"].shape[0]
    _, k_noise, _ = jax.random.split(rng, 3)
    predicted = None
    if intent_source == "predicted" and "answer_ids" in batch and ordering == "vqa_first":
        def answer_logits(ids):  # the full vqa_only sequence: the answer slots never see what follows them
            s2 = dict(seg, R=backbone.embed_tokens(p["text"], ids, dtype))
            return M.embedded_forward(p, cfg, batch, "vqa_only", s2, deep)["logits"]

        ids, wod_row, ml_row = _predict_intents(cfg, answer_logits, batch["answer_ids"], batch["answer_mask"])
        seg = dict(seg, R=backbone.embed_tokens(p["text"], ids, dtype))
        predicted = {"wod": wod_row, "mindlabel": ml_row}
    cls = act.conditioning_rows(cfg, ordering, _select_intent(cfg, batch, intent_source, predicted, vocabulary))
    use_cfg = intent_source != "none" and cfg_scale != 1.0 and ordering != "action_first" \
        and cfg.action.intent_conditioning

    def v_branches(x, t, c):  # one full backbone pass per branch
        return jnp.stack([M.embedded_forward(p, cfg, batch, ordering, seg, deep, x[i], t[i], c[i])["velocity"]
                          for i in range(x.shape[0])])

    v_fn = lambda x, t: _guided(v_branches, x, t, cls, act.uncond_row(cfg), cfg_scale, use_cfg, False)
    noise = jax.random.normal(k_noise, (b, cfg.action.horizon, cfg.action.dim), jnp.float32)
    x0 = _euler(v_fn, noise, steps)
    raw = act.denormalize(params["action_stats"], x0)
    return {"action": raw, "trajectory": act.trajectory(raw), "intent": cls, "action_norm": x0}


@functools.lru_cache(maxsize=None)
def make_sampler(cfg: ModelConfig, ordering: str, intent_source: str = "predicted", naive: bool = False,
                 **kw):
    """A jitted sampler for one (config, ordering, intent source): traced once per input shape."""
    kw = dict(kw)
    fn = sample_naive if naive else sample

    @jax.jit
    def run_jit(params, batch, memory_tokens, rng):
        return fn(params, cfg, batch, memory_tokens, rng, ordering=ordering, intent_source=intent_source, **kw)

    def run(params, batch, memory_tokens, rng):
        M.check_batch(cfg, batch)  # shape and dtype errors name the field, before tracing
        return run_jit(params, batch, memory_tokens, rng)

    return run


FANOUT_ORDERINGS = ("action_only", "vqa_first")


def plan_conditions(params, cfg: ModelConfig, batch, memory_tokens, rng, conditions, scales=(1.0, 1.5, 3.0),
                    ordering: str = "action_only", steps: int | None = None):
    """Plan one batch of frames under each of ``conditions`` and guidance ``scales``: trajectories
    [I, S, B, N, 2] (I = len(conditions), ego frame, metres), the same noise for every plan, so plans differ
    only by their condition. The function the Intent-CFG fan-out calls.

    ``conditions``: (vocabulary, class) pairs, vocabulary 'wod' or 'mindlabel' and class an index into
    :data:`mindvla_jax.intents.VOCABULARIES` (or a name in it); class None is the unconditional row.
    ``ordering``: ``action_only`` (no answer) or ``vqa_first`` (the answer decoded by the model first, then
    the action forced onto each condition). At scale s the velocity is v_u + s (v_c - v_u): s = 0 is the
    unconditional plan for every condition, s = 1 the conditional one. The prefix (and a decoded answer) is
    computed once for all plans (``sample(..., fanout=...)``)."""
    if ordering not in FANOUT_ORDERINGS:
        raise ValueError(f"plan_conditions: ordering must be one of {FANOUT_ORDERINGS} (action_first plans "
                         f"unconditionally, vqa_only has no action), got {ordering!r}")
    rows = []
    for vocabulary, cls in conditions:
        if cls is None:
            rows.append(act.uncond_row(cfg))
            continue
        if isinstance(cls, str):
            cls = intent_index(vocabulary, cls)
        n = act.vocabulary_size(cfg, vocabulary)
        if not 0 <= int(cls) < n:
            raise ValueError(f"plan_conditions: class {cls} is not a {vocabulary} intent (0..{n - 1}: "
                             f"{list(VOCABULARIES[vocabulary])[:n]})")
        rows.append(int(cls) + (0 if vocabulary == "wod" else cfg.action.num_intents))  # act.class_rows' layout
    out = sample(params, cfg, batch, memory_tokens, rng, ordering=ordering, intent_source="none", steps=steps,
                 fanout=(jnp.asarray(rows, jnp.int32), jnp.asarray(scales, jnp.float32)))
    return out["fanout_trajectory"]


def intent_fanout(params, cfg: ModelConfig, batch, memory_tokens, rng, scales=(0.0, 1.0, 1.5, 3.0),
                  ordering: str = "action_only", steps: int | None = None, vocabulary: str = "wod"):
    """Intent-CFG fan-out over every class of ``vocabulary``: trajectories [I, S, B, N, 2] (I classes, S
    scales; :func:`plan_conditions`). At scale 0 only the unconditional velocity is used, so all intents
    coincide; larger scales pull the plans apart."""
    n = act.vocabulary_size(cfg, vocabulary)
    return plan_conditions(params, cfg, batch, memory_tokens, rng, [(vocabulary, c) for c in range(n)], scales,
                           ordering, steps)
