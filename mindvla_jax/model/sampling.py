"""Inference for every ordering: a prefix KV cache, Euler steps over the action tokens only, batched Intent-CFG,
and autoregressive answer decoding with a KV cache (paper: "Fast/Slow Systems", Intent-CFG).

Cached path (``sample``):

1. The prefix (every slot before the action segment: M V S Q, plus the answer in ``vqa_first``) runs through
   the backbone once; its keys/values are kept.
2. ``vqa_first``: the answer is decoded token by token into the answer slots (each step one token attending to
   the cache, its keys/values written back), unless a templated answer is given (``vqa_first`` fast mode).
   The first decoded token is the intent token, which selects the intent embedding when
   ``intent_source="predicted"``.
3. Euler steps from t = 1 to 0 run only the N action tokens against the immutable cache. With batched CFG
   the conditional and unconditional action tokens sit side by side in ONE sequence per row (2N query tokens,
   positions duplicated), and a branch mask (:func:`masks.attention_mask` ``q_branch``/``k_branch``) lets
   each branch see the prefix and its own tokens only: the math of two separate passes, one backbone pass per
   step, and the prefix cache keeps its batch size B instead of being duplicated per branch (what remains is
   ``backbone.forward``'s own join of cache and new keys, once per layer, as in every cached pass).
   v = v_u + s (v_c - v_u).
   ``batched_cfg=False`` runs the two branches as two passes over the same cache.
4. ``action_first``: after denoising, the clean trajectory (x_0 at t = 0) is embedded and cached, and the
   answer is decoded after it, so the commentary sees the trajectory.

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


def _intent_from_tokens(cfg: ModelConfig, token):
    """Decoded intent token -> intent class (num_intents = unconditional if it is not an intent token)."""
    ids = jnp.asarray(cfg.tokens.intent_token_ids or (-1,) * cfg.action.num_intents)
    hit = token[:, None] == ids[None]
    return jnp.where(hit.any(-1), jnp.argmax(hit, -1), cfg.action.num_intents).astype(jnp.int32)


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
    a0, la = layout.segment["A"]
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


def _select_intent(cfg, batch, intent_source, predicted=None):
    b = batch["past_states"].shape[0]
    n = cfg.action.num_intents
    if intent_source == "none":
        return jnp.full((b,), n, jnp.int32)
    if intent_source == "gt":
        return act.intent_classes(cfg, batch["intent"])
    if intent_source == "trajectory":
        return act.intent_classes(cfg, act.trajectory_intent(batch["future_xy"]))
    if intent_source == "predicted":
        if predicted is None:
            raise ValueError("intent_source='predicted' needs an ordering that decodes the answer before the "
                             "action (vqa_first)")
        if not cfg.tokens.intent_token_ids:  # else every frame would silently fall back to unconditional
            raise ValueError("intent_source='predicted' needs tokens.intent_token_ids, which this config does "
                             "not set (mindvla train --init-from resolves them from the tokenizer)")
        return predicted
    raise ValueError(f"unknown intent_source {intent_source!r}; choose one of {INTENT_SOURCES}")


def _guided(v_fn, x, t, cls, n_uncond, cfg_scale, use_cfg: bool, batched: bool):
    """Velocity with Intent-CFG. ``v_fn(xs, ts, cs)`` evaluates R branches stacked on a leading axis (xs
    [R, B, N, D], ts and cs [R, B]) and returns their velocities [R, B, N, D]; ``batched`` asks for the
    conditional and unconditional branches in one call, otherwise they are two calls."""
    one = lambda c: v_fn(x[None], t[None], c[None])[0]
    if not use_cfg:
        return one(cls)
    unc = jnp.full_like(cls, n_uncond)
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


def sample(params, cfg: ModelConfig, batch, memory_tokens, rng, ordering: str = "vqa_first",
           intent_source: str = "predicted", cfg_scale: float | None = None, steps: int | None = None,
           temperature: float = 0.0, answer: str = "decode", max_answer_len: int | None = None,
           batched_cfg: bool = True):
    """Cached sampling. Returns a dict with ``action`` [B, N, 6] (raw units), ``trajectory`` [B, N, 2],
    ``intent`` [B] (the class used; num_intents = unconditional) and, with an answer, ``answer_ids`` /
    ``answer_mask`` [B, La]. ``answer="given"`` embeds ``batch["answer_ids"]`` instead of decoding it (the
    paper's ``vqa_first_fast`` with a templated answer)."""
    steps = steps or cfg.action.euler_steps
    cfg_scale = cfg.action.cfg_scale if cfg_scale is None else cfg_scale
    layout = tokens.build_layout(cfg, ordering)
    dtype = nn.DTYPES[cfg.dtype]
    p = nn.cast({k: v for k, v in params.items() if k != "action_stats"}, dtype)
    stats = params["action_stats"]
    b = batch["past_states"].shape[0]
    k_dec, k_noise, k_dec2 = jax.random.split(rng, 3)
    seg, deep = M.prefix_embeddings(p, cfg, batch, memory_tokens, dtype)
    has_x, has_a = "X" in layout.segment, "A" in layout.segment
    answer_mask = batch.get("answer_mask") if answer == "given" else None
    valid = tokens.token_valid(layout, batch["question_mask"], answer_mask, b)
    pos = tokens.positions(layout, valid)
    decode_first = has_a and ordering in ("vqa_first", "vqa_only") and answer == "decode"
    if decode_first:
        first = layout.segment["A"][0]          # cache M V S Q; the answer is decoded next
    elif has_x:
        first = layout.segment["X"][0]          # cache everything before the action tokens
    else:
        first = sum(layout.segment["A"])        # vqa_only with a given answer: the whole sequence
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
        predicted = _intent_from_tokens(cfg, ids[:, 1])
    elif answer == "given" and has_a:
        out.update(answer_ids=batch["answer_ids"], answer_mask=batch["answer_mask"])
        predicted = _intent_from_tokens(cfg, batch["answer_ids"][:, 1])
    if not has_x:
        return out
    pos = tokens.positions(layout, valid)
    x0_slot, n = layout.segment["X"]
    xs = np.arange(x0_slot, x0_slot + n)
    groups = backbone.groups_for_modalities(cfg, ("A",) * n)
    cls = _select_intent(cfg, batch, intent_source, predicted)
    use_cfg = intent_source != "none" and cfg_scale != 1.0

    def v_branches(x, t, c):
        # R branches' action tokens side by side in one sequence per row ([B, R*N], branch-major, positions
        # repeated): the cache keeps batch B and each branch sees the prefix and its own tokens only.
        r = x.shape[0]
        branch = np.repeat(np.arange(r), n)
        mask = attention_mask(np.tile(layout.blocks[xs], r),
                              np.concatenate([layout.blocks[:x0_slot], np.tile(layout.blocks[xs], r)]),
                              jnp.concatenate([valid[:, :x0_slot], jnp.ones((b, r * n), bool)], axis=1),
                              q_branch=branch, k_branch=np.concatenate([np.full(x0_slot, -1), branch]))
        tok = act.embed_actions(p["action"], cfg, x.reshape((r * b,) + x.shape[2:]).astype(dtype),
                                t.reshape(-1), c.reshape(-1))
        tok = tok.reshape(r, b, n, -1).transpose(1, 0, 2, 3).reshape(b, r * n, -1)
        g = groups if r == 1 else backbone.groups_for_modalities(cfg, ("A",) * (r * n))
        h, _ = backbone.forward(p["text"], cfg, tok, jnp.tile(pos[:, :, xs], (1, 1, r)), mask, g, prefix_kv=cache)
        return act.velocity(p["action"], h.reshape(b, r, n, -1).transpose(1, 0, 2, 3))

    v_fn = lambda x, t: _guided(v_branches, x, t, cls, cfg.action.num_intents, cfg_scale, use_cfg, batched_cfg)
    noise = jax.random.normal(k_noise, (b, n, cfg.action.dim), jnp.float32)
    x0 = _euler(v_fn, noise, steps)
    raw = act.denormalize(stats, x0)
    out.update(action=raw, trajectory=act.trajectory(raw), intent=cls, action_norm=x0)
    if ordering == "action_first":
        # Cache the clean trajectory's action tokens, then decode the commentary after them.
        tok = act.embed_actions(p["action"], cfg, x0.astype(dtype), jnp.zeros((b,), jnp.float32), cls)
        mask = attention_mask(layout.blocks[xs], layout.blocks[:x0_slot + n], valid[:, :x0_slot + n])
        _, kv = backbone.forward(p["text"], cfg, tok, pos[:, :, xs], mask, groups, prefix_kv=cache)
        cache = _concat_cache(cache, kv)
        if answer == "decode":
            ids, amask, _, _ = _decode_answer(p, cfg, layout, cache, valid, k_dec2, temperature, max_answer_len)
            out.update(answer_ids=ids, answer_mask=amask)
    return out


def sample_naive(params, cfg: ModelConfig, batch, memory_tokens, rng, ordering: str = "vqa_first",
                 intent_source: str = "gt", cfg_scale: float | None = None, steps: int | None = None):
    """Reference sampler, the paper's procedure: the prefix embeddings (the vision tower included) are computed
    once, then the full frame-step sequence runs through the backbone at every Euler step, and CFG runs as two
    passes. The answer (for orderings that have one) is taken from ``batch`` as given."""
    steps = steps or cfg.action.euler_steps
    cfg_scale = cfg.action.cfg_scale if cfg_scale is None else cfg_scale
    dtype = nn.DTYPES[cfg.dtype]
    p = nn.cast({k: v for k, v in params.items() if k != "action_stats"}, dtype)
    seg, deep = M.prefix_embeddings(p, cfg, batch, memory_tokens, dtype)
    b = batch["past_states"].shape[0]
    _, k_noise, _ = jax.random.split(rng, 3)
    predicted = _intent_from_tokens(cfg, batch["answer_ids"][:, 1]) if "answer_ids" in batch else None
    cls = _select_intent(cfg, batch, intent_source, predicted)
    use_cfg = intent_source != "none" and cfg_scale != 1.0

    def v_branches(x, t, c):  # one full backbone pass per branch
        return jnp.stack([M.embedded_forward(p, cfg, batch, ordering, seg, deep, x[i], t[i], c[i])["velocity"]
                          for i in range(x.shape[0])])

    v_fn = lambda x, t: _guided(v_branches, x, t, cls, cfg.action.num_intents, cfg_scale, use_cfg, False)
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


def intent_fanout(params, cfg: ModelConfig, batch, memory_tokens, rng, scales=(0.0, 1.0, 1.5, 3.0),
                  ordering: str = "action_only", steps: int | None = None):
    """Intent-CFG fan-out: trajectories of the same frames and noise under every intent class and guidance
    scale. Returns ``trajectory`` [I, S, B, N, 2] (I intent classes, S scales). At scale 0 only the
    unconditional velocity is used, so all intents coincide; larger scales pull the plans apart."""
    n = cfg.action.num_intents
    out = []
    for cls in range(n):
        # The 3-class vocabulary is fed as WOD EgoIntent ids (class + 1); larger vocabularies as class ids.
        intent = jnp.full_like(jnp.asarray(batch["intent"]), cls + 1 if n == 3 else cls)
        b = dict(batch, intent=intent)
        out.append(jnp.stack([sample(params, cfg, b, memory_tokens, rng, ordering=ordering, intent_source="gt",
                                     cfg_scale=s, steps=steps, answer="given")["trajectory"] for s in scales]))
    return jnp.stack(out)
