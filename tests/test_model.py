"""Core model: orderings, masks, MoT equivalence, cached sampling, gradients, tracing, input checks."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mindvla_jax import config as C
from mindvla_jax.model import action as act
from mindvla_jax.model import backbone, masks, sampling, tokens
from mindvla_jax.model import model as M

CFG = C.get_model_config("tiny")
B = 2


def make_batch(cfg=CFG, seed=0, b=B):
    rng = np.random.default_rng(seed)
    tk = cfg.tokens
    h, w = tk.image_size
    qm = np.ones((b, tk.question_len), bool)
    qm[1, -2:] = False
    am = np.ones((b, tk.answer_len), bool)
    am[1, -2:] = False
    ans = rng.integers(10, 100, (b, tk.answer_len)).astype(np.int32)
    ans[:, 0] = tk.answer_start_id
    ans[:, 1] = np.asarray(tk.intent_token_ids)[[0, 1]]
    return dict(
        images=rng.integers(0, 255, (b, tk.num_views, h, w, 3), dtype=np.uint8),
        past_states=rng.normal(size=(b, 16, 6)).astype(np.float32),
        question_ids=rng.integers(10, 100, (b, tk.question_len)).astype(np.int32), question_mask=qm,
        answer_ids=ans, answer_mask=am,
        future_xy=np.cumsum(rng.normal(size=(b, 20, 2)), 1).astype(np.float32),
        intent=np.array([1, 2], np.int32)[:b], has_future=np.ones(b, bool))


@pytest.fixture(scope="module")
def setup():
    params, axes = M.init_params(jax.random.PRNGKey(0), CFG)
    mem = jnp.asarray(np.random.default_rng(1).normal(size=(B, CFG.memory.num_tokens, CFG.hidden)), jnp.float32)
    return params, axes, make_batch(), mem


@jax.jit
def _fwd_all(params, batch, mem, x_t, t, cls):
    return {o: M.frame_forward(params, CFG, batch, mem, o, x_t, t, cls) for o in C.ORDERINGS}


@pytest.mark.slow
def test_prefix_unchanged_by_actions_and_later_answer_tokens(setup):
    params, _, batch, mem = setup
    rng = np.random.default_rng(5)
    x1 = jnp.asarray(rng.normal(size=(B, 20, 6)), jnp.float32)
    x2 = jnp.asarray(rng.normal(size=(B, 20, 6)), jnp.float32)
    t = jnp.array([0.3, 0.8]); cls = jnp.array([0, 3])
    batch2 = dict(batch)
    ans = batch["answer_ids"].copy()
    ans[:, 3:] = 77  # change later answer tokens
    batch2["answer_ids"] = ans
    o1 = _fwd_all(params, batch, mem, x1, t, cls)
    o_act = _fwd_all(params, batch, mem, x2, t, cls)    # other action tokens
    o_ans = _fwd_all(params, batch2, mem, x1, t, cls)   # other later answer tokens
    for ordering in C.ORDERINGS:
        lay = tokens.build_layout(CFG, ordering)
        valid = np.asarray(o1[ordering]["valid"])
        pre = np.concatenate([lay.slots(r) for r in "MVSQ"])
        v = valid[:, pre]
        for other in (o_act, o_ans):
            np.testing.assert_allclose(np.asarray(o1[ordering]["hidden"])[:, pre][v],
                                       np.asarray(other[ordering]["hidden"])[:, pre][v], atol=1e-6, err_msg=ordering)
        if "R" in lay.segment:
            # answer slots 0..2 see only answer tokens 0..2, which did not change
            np.testing.assert_allclose(o1[ordering]["logits"][:, :3], o_ans[ordering]["logits"][:, :3], atol=1e-5,
                                       err_msg=ordering)
            d_act = np.abs(np.asarray(o1[ordering]["logits"]) - np.asarray(o_act[ordering]["logits"])).max()
            if ordering == "action_first":
                assert d_act > 1e-4  # the answer sees the trajectory
            else:
                assert d_act < 1e-5  # no answer token sees the action tokens
        if ordering == "vqa_first":
            # the action tokens see the whole answer
            assert np.abs(np.asarray(o_ans[ordering]["velocity"]) - np.asarray(o1[ordering]["velocity"])).max() > 1e-5


def test_action_only_removes_answer_tokens():
    lay_fast, lay_slow = tokens.build_layout(CFG, "action_only"), tokens.build_layout(CFG, "vqa_first")
    assert "R" not in lay_fast.segment
    assert lay_slow.length - lay_fast.length == CFG.tokens.answer_len
    assert not (lay_fast.roles == masks.ROLE["R"]).any()


@settings(max_examples=25, deadline=None)
@given(st.sampled_from(C.ORDERINGS), st.integers(1, CFG.tokens.question_len), st.integers(1, CFG.tokens.answer_len))
def test_mask_rules(ordering, nq, na):
    lay = tokens.build_layout(CFG, ordering)
    qm = np.arange(CFG.tokens.question_len) < nq
    am = np.arange(CFG.tokens.answer_len) < na
    valid = tokens.token_valid(lay, jnp.asarray(qm)[None], jnp.asarray(am)[None], 1)
    m = np.asarray(masks.attention_mask(lay.blocks, lay.blocks, valid, valid))[0]
    roles = lay.roles
    masks.check_no_prefix_sees_action(m, roles)
    x = roles == masks.ROLE["A"]
    v = np.asarray(valid[0])
    if x.any():
        # action tokens see each other (bidirectional) and every valid token before them
        assert m[np.ix_(x, x)].all()
        first_x = np.argmax(x)
        assert (m[np.ix_(x, np.arange(first_x))] == v[:first_x]).all()
    pre = ~x & v
    idx = np.flatnonzero(pre)
    if ordering != "action_first":
        # prefix is causal: lower triangular among valid prefix tokens
        sub = m[np.ix_(idx, idx)]
        assert (sub == np.tril(np.ones_like(sub))).all()
    # padding keys are never visible
    assert not m[:, ~v].any()



def test_branch_mask_keeps_branches_apart():
    """Two copies of a 2-token action block after a 3-token prefix: each branch sees the prefix and itself."""
    qb = np.array([3, 3, 3, 3]); kb = np.concatenate([np.arange(3), qb])
    branch = np.array([0, 0, 1, 1])
    m = np.asarray(masks.attention_mask(qb, kb, jnp.ones((1, 7), bool), q_branch=branch,
                                        k_branch=np.concatenate([[-1, -1, -1], branch])))[0]
    assert m[:, :3].all()
    np.testing.assert_array_equal(m[:, 3:], np.kron(np.eye(2, dtype=bool), np.ones((2, 2), bool)))
    with pytest.raises(ValueError, match="both"):
        masks.attention_mask(qb, kb, jnp.ones((1, 7), bool), q_branch=branch)

def test_positions_ignore_padding():
    lay = tokens.build_layout(CFG, "vqa_first")
    qa = np.ones((1, CFG.tokens.question_len), bool)
    qb = qa.copy(); qb[0, 4:] = False
    pa = np.asarray(tokens.positions(lay, tokens.token_valid(lay, jnp.asarray(qb), None, 1)))
    x = lay.slots("A")
    # the first action position is the count of valid tokens before it (with the image extents)
    pb = np.asarray(tokens.positions(lay, tokens.token_valid(lay, jnp.asarray(qa), None, 1)))
    assert (pb[:, 0, x] - pa[:, 0, x] == 2).all()
    assert (pa[0, 0, x] == pa[1, 0, x]).all()  # text-like slots share one position on all three axes


def test_mask_printer():
    lay = tokens.build_layout(CFG, "action_first")
    valid = jnp.ones((1, lay.length), bool)
    out = masks.render_mask(masks.attention_mask(lay.blocks, lay.blocks, valid), lay.roles)
    lines = out.splitlines()
    assert lines[0].strip().startswith("MMMM") and "A" in lines[0] and "R" in lines[0]
    assert lines[1].split()[0] == "M" and lines[1].split()[1].startswith("#.")


def _dense_from_mot(params):
    """Identical-weight MoT: copy group 0 into group 1 everywhere."""
    p = jax.tree.map(lambda x: x, params)
    p["text"]["layers"]["group_1"] = jax.tree.map(lambda x: x, p["text"]["layers"]["group_0"])
    p["text"]["final_norm"]["group_1"] = p["text"]["final_norm"]["group_0"]
    return p


def test_mot_with_identical_groups_reproduces_dense():
    mot_cfg = CFG.replace(mot=C.MoTConfig(groups=("VL", "MSA"), num_heads=(None, None),
                                          intermediate_size=(None, None)))
    dense_cfg = CFG.replace(mot=C.MoTConfig(groups=("VLMSA",), num_heads=(None,), intermediate_size=(None,)))
    params, _ = M.init_params(jax.random.PRNGKey(2), mot_cfg)
    params = _dense_from_mot(params)
    dense = jax.tree.map(lambda x: x, params)
    del dense["text"]["layers"]["group_1"]
    del dense["text"]["final_norm"]["group_1"]
    batch = make_batch()
    mem = jnp.ones((B, CFG.memory.num_tokens, CFG.hidden)) * 0.1
    x_t = jnp.ones((B, 20, 6)) * 0.5
    t, cls = jnp.array([0.5, 0.5]), jnp.array([0, 1])
    with jax.default_matmul_precision("highest"):
        a = jax.jit(lambda p: M.frame_forward(p, mot_cfg, batch, mem, "vqa_first", x_t, t, cls))(params)
        b = jax.jit(lambda p: M.frame_forward(p, dense_cfg, batch, mem, "vqa_first", x_t, t, cls))(dense)
    np.testing.assert_allclose(a["velocity"], b["velocity"], atol=1e-6)
    np.testing.assert_allclose(a["logits"], b["logits"], atol=1e-6)


def test_narrow_group_head_mapping():
    """A narrow group's query head h reads key/value head floor(h * nkv / nq)."""
    rng = np.random.default_rng(0)
    q = jnp.asarray(rng.normal(size=(1, 3, 2, 4)), jnp.float32)
    k = jnp.asarray(rng.normal(size=(1, 5, 4, 4)), jnp.float32)
    v = jnp.asarray(rng.normal(size=(1, 5, 4, 4)), jnp.float32)
    mask = jnp.ones((1, 3, 5), bool)
    out = backbone.attend(q, k, v, mask, 0.5)
    for h, kvh in ((0, 0), (1, 2)):
        ref = backbone.attend(q[:, :, h:h + 1], k[:, :, kvh:kvh + 1], v[:, :, kvh:kvh + 1], mask, 0.5)
        np.testing.assert_allclose(out[:, :, h], ref[:, :, 0], atol=1e-6)


@pytest.mark.slow
@pytest.mark.parametrize("ordering", ["vqa_first", "action_first"])
def test_cached_sampling_equals_uncached(setup, ordering):
    params, _, batch, mem = setup
    rng = jax.random.PRNGKey(7)
    with jax.default_matmul_precision("highest"):
        source = "gt" if ordering == "vqa_first" else "none"  # action_first plans unconditionally
        cached = jax.jit(lambda p, b, m, r: sampling.sample(p, CFG, b, m, r, ordering=ordering, intent_source=source,
                                                            answer="given" if ordering == "vqa_first" else "decode"))
        naive = jax.jit(lambda p, b, m, r: sampling.sample_naive(p, CFG, b, m, r, ordering=ordering,
                                                                 intent_source=source))
        a, n = cached(params, batch, mem, rng), naive(params, batch, mem, rng)
    scale = float(jnp.max(jnp.abs(n["action_norm"])))
    np.testing.assert_allclose(a["action_norm"], n["action_norm"], atol=1e-5 * scale)


@pytest.mark.slow
def test_decoded_answer_then_actions_equal_full_recompute(setup):
    """vqa_first: the incrementally decoded answer (KV cache) conditions the actions exactly like a full
    recompute on the same answer."""
    params, _, batch, mem = setup
    rng = jax.random.PRNGKey(3)
    with jax.default_matmul_precision("highest"):
        a = jax.jit(lambda p, b, m, r: sampling.sample(p, CFG, b, m, r, ordering="vqa_first",
                                                       intent_source="predicted"))(params, batch, mem, rng)
        # the naive sampler conditions on the row the decoded token selected (as a WOD label: row + 1, or 0 =
        # unknown for the unconditional row); its own "predicted" would re-predict from logits instead
        row = np.asarray(a["intent"])
        b2 = dict(batch, answer_ids=np.asarray(a["answer_ids"]), answer_mask=np.asarray(a["answer_mask"]),
                  intent=np.where(row < CFG.action.num_intents, row + 1, 0).astype(np.int32))
        n = jax.jit(lambda p, b, m, r: sampling.sample_naive(p, CFG, b, m, r, ordering="vqa_first",
                                                             intent_source="gt"))(params, b2, mem, rng)
        # greedy decoding reproduces itself: each decoded token is the argmax of the recomputed logits
        out = jax.jit(lambda p, b, m: M.frame_forward(p, CFG, b, m, "vqa_only"))(params, b2, mem)
    am = np.asarray(a["answer_mask"])
    greedy = np.argmax(np.asarray(out["logits"]), -1)
    ids = np.asarray(a["answer_ids"])
    for i in range(B):
        n_valid = am[i].sum()
        assert (ids[i, 1:n_valid] == greedy[i, :n_valid - 1]).all()
    np.testing.assert_allclose(a["action_norm"], n["action_norm"], atol=1e-5 * float(jnp.abs(n["action_norm"]).max()))



@pytest.mark.slow
def test_answer_length_limit_may_be_traced(setup):
    """One executable serves every decoding limit: limit 2 stops after one decoded token, limit La decodes
    what the static default decodes."""
    params, _, batch, mem = setup
    rng = jax.random.PRNGKey(3)
    f = jax.jit(lambda p, b, m, r, n: sampling.sample(p, CFG, b, m, r, ordering="vqa_only", intent_source="none",
                                                      max_answer_len=n))
    short, full = f(params, batch, mem, rng, 2), f(params, batch, mem, rng, CFG.tokens.answer_len)
    ref = jax.jit(lambda p, b, m, r: sampling.sample(p, CFG, b, m, r, ordering="vqa_only",
                                                     intent_source="none"))(params, batch, mem, rng)
    assert (np.asarray(short["answer_mask"]).sum(-1) <= 2).all()
    np.testing.assert_array_equal(full["answer_ids"], ref["answer_ids"])
    np.testing.assert_array_equal(full["answer_mask"], ref["answer_mask"])
    assert np.asarray(full["answer_mask"]).sum() > np.asarray(short["answer_mask"]).sum()

@pytest.mark.slow
def test_cfg_scale_one_and_batched_cfg(setup):
    params, _, batch, mem = setup
    rng = jax.random.PRNGKey(11)
    run = lambda **kw: jax.jit(lambda p, b, m, r: sampling.sample(p, CFG, b, m, r, ordering="action_only",
                                                                  **kw))(params, batch, mem, rng)
    with jax.default_matmul_precision("highest"):
        s1 = run(intent_source="gt", cfg_scale=1.0)
        # cfg_scale = 1 equals the purely conditional velocity: compare with a conditional naive pass; scale 4
        # (not 1.5) so that the untrained model's small intent effect clears the "guidance matters" check
        batched = run(intent_source="gt", cfg_scale=4.0, batched_cfg=True)
        two = run(intent_source="gt", cfg_scale=4.0, batched_cfg=False)
        cond = jax.jit(lambda p, b, m, r: sampling.sample_naive(p, CFG, b, m, r, ordering="action_only",
                                                                intent_source="gt", cfg_scale=1.0))(
            params, batch, mem, rng)
    np.testing.assert_allclose(batched["action_norm"], two["action_norm"], atol=1e-5)
    np.testing.assert_allclose(s1["action_norm"], cond["action_norm"], atol=1e-5)
    assert np.abs(np.asarray(batched["action_norm"]) - np.asarray(s1["action_norm"])).max() > 1e-4



@pytest.mark.slow
def test_batched_cfg_equals_two_passes_after_decoding(setup):
    """vqa_first with a decoded answer (the cache and validity grow during decoding) and a padded row: the
    branch-folded batched CFG computes the two-pass CFG exactly."""
    params, _, batch, mem = setup
    rng = jax.random.PRNGKey(5)
    run = lambda bc: jax.jit(lambda p, b, m, r: sampling.sample(p, CFG, b, m, r, ordering="vqa_first",
                                                                intent_source="gt", cfg_scale=2.0,
                                                                batched_cfg=bc))(params, batch, mem, rng)
    with jax.default_matmul_precision("highest"):
        batched, two = run(True), run(False)
    np.testing.assert_array_equal(batched["answer_ids"], two["answer_ids"])
    np.testing.assert_allclose(batched["action_norm"], two["action_norm"], atol=1e-5)


def _avals(jaxpr):
    """Every intermediate abstract value of a jaxpr, sub-jaxprs (loops, conds, jit calls) included."""
    out = []
    for eqn in jaxpr.eqns:
        out += [v.aval for v in eqn.outvars]
        for val in eqn.params.values():
            for sub in val if isinstance(val, (tuple, list)) else (val,):
                if isinstance(sub, jax.extend.core.ClosedJaxpr):
                    out += _avals(sub.jaxpr)
                elif isinstance(sub, jax.extend.core.Jaxpr):
                    out += _avals(sub)
    return out


def test_batched_cfg_reads_the_prefix_cache_at_batch_size(setup):
    """The CFG branches share one prefix cache: no key/value array as long as the prefix ever carries more
    rows than the batch (copying the cache once per branch would give [2B, S, nkv, d] arrays)."""
    params, _, batch, mem = setup
    lay = tokens.build_layout(CFG, "action_only")
    s = lay.segment["A"][0]
    tail = (CFG.text.num_kv_heads, CFG.text.head_dim)
    jaxpr = jax.make_jaxpr(lambda p, b, m, r: sampling.sample(p, CFG, b, m, r, ordering="action_only",
                                                              intent_source="gt", cfg_scale=1.5))(
        params, batch, mem, jax.random.PRNGKey(0))
    kv = [a.shape for a in _avals(jaxpr.jaxpr)
          if len(getattr(a, "shape", ())) >= 4 and a.shape[-2:] == tail and a.shape[-3] >= s]
    assert kv, "no prefix-length key/value arrays found: the check would hold by construction"
    assert all(shape[-4] == B for shape in kv), sorted(set(kv))


def _loop_avals(jaxpr):
    """Abstract values computed inside loop bodies (scan / while) of a jaxpr, at any depth."""
    out = []
    for eqn in jaxpr.eqns:
        for val in eqn.params.values():
            for sub in val if isinstance(val, (tuple, list)) else (val,):
                inner = getattr(sub, "jaxpr", sub)
                if isinstance(inner, jax.extend.core.Jaxpr):
                    out += _avals(inner) if eqn.primitive.name in ("scan", "while") else _loop_avals(inner)
    return out


def test_naive_sampler_runs_the_vision_tower_once(setup):
    """The paper's naive procedure: no patch array ([.., patches, C*tp*p*p]) inside the Euler loop."""
    params, _, batch, mem = setup
    v = CFG.vision
    patch_dim = v.in_channels * v.temporal_patch_size * v.patch_size ** 2
    jaxpr = jax.make_jaxpr(lambda p, b, m, r: sampling.sample_naive(p, CFG, b, m, r, ordering="action_only",
                                                                    intent_source="gt"))(
        params, batch, mem, jax.random.PRNGKey(0))
    inside = _loop_avals(jaxpr.jaxpr)
    assert inside, "no Euler loop found"
    assert not [a.shape for a in inside if getattr(a, "shape", ())[-1:] == (patch_dim,)]
    assert [a for a in _avals(jaxpr.jaxpr) if getattr(a, "shape", ())[-1:] == (patch_dim,)]

FROZEN = CFG.replace(vision=dataclasses.replace(CFG.vision, frozen=True))


def _grads(cfg, batch, mem):
    params, _ = M.init_params(jax.random.PRNGKey(0), cfg)
    loss = lambda p: M.frame_loss(p, cfg, batch, mem, "vqa_first", jax.random.PRNGKey(1))[0]
    return params, jax.jit(jax.grad(loss))(params)


def _dead_trainable(cfg, params, grads):
    mask = M.trainable_mask(cfg, params)
    flat_g = jax.tree_util.tree_leaves_with_path(grads)
    return [jax.tree_util.keystr(p) for (p, g), m in zip(flat_g, jax.tree.leaves(mask)) if m and not np.any(g)]


def _is_vit(path) -> bool:
    keys = [getattr(k, "key", None) for k in path]
    return keys[0] == "vision" and keys[1] not in ("merger", "deepstack")


@pytest.mark.slow
def test_every_trainable_parameter_gets_gradient(setup):
    _, _, batch, mem = setup
    params, grads = _grads(CFG, batch, mem)
    assert not _dead_trainable(CFG, params, grads), "no gradient reaches these leaves"
    mask = M.trainable_mask(CFG, params)
    assert all(jax.tree.leaves(mask["vision"])) and not any(jax.tree.leaves(mask["action_stats"]))


@pytest.mark.slow
def test_frozen_vit_trains_only_the_merger(setup):
    """Paper appendix: the vision encoder is frozen, the visual merger trains. Every merger and DeepStack
    merger leaf gets a gradient, every ViT leaf (patch embedding, position table, blocks) exactly none."""
    _, _, batch, mem = setup
    params, grads = _grads(FROZEN, batch, mem)
    assert not _dead_trainable(FROZEN, params, grads)
    flat = jax.tree_util.tree_leaves_with_path(grads["vision"])
    head = [(p, g) for p, g in flat if getattr(p[0], "key") in ("merger", "deepstack")]
    assert {getattr(p[0], "key") for p, _ in head} == {"merger", "deepstack"}
    assert all(np.any(g) for _, g in head), [jax.tree_util.keystr(p) for p, g in head if not np.any(g)]
    vit = [(p, g) for p, g in jax.tree_util.tree_leaves_with_path(grads) if _is_vit(p)]
    assert {getattr(p[1], "key") for p, _ in vit} == {"patch_embed", "pos_embed", "blocks"}
    assert not [jax.tree_util.keystr(p) for p, g in vit if np.any(g)], "gradient reaches the frozen ViT"
    mask = M.trainable_mask(FROZEN, params)
    assert all(m == (not _is_vit(p)) for p, m in jax.tree_util.tree_leaves_with_path(mask)
               if getattr(p[0], "key") == "vision")


def test_frozen_vit_has_no_optimizer_moments():
    """The optimizer holds Adam moments for the merger and none for the ViT (``set_to_zero`` keeps no state)."""
    from mindvla_jax.train.config import TrainConfig
    from mindvla_jax.train.state import make_optimizer

    params = _abstract_params(FROZEN)
    opt_state = jax.eval_shape(make_optimizer(FROZEN, TrainConfig(), params).init, params)
    # Every array leaf of the optimizer state, by its trailing dict keys (mu/nu mirror the parameter tree).
    state_paths = [tuple(k.key for k in p if isinstance(k, jax.tree_util.DictKey))
                   for p, _ in jax.tree_util.tree_leaves_with_path(opt_state)]
    vision_leaves = [tuple(k.key for k in p) for p, _ in jax.tree_util.tree_leaves_with_path(params["vision"])]

    def moments(leaf):
        return sum(1 for sp in state_paths if sp[-len(leaf) - 1:] == ("vision",) + leaf)

    vit = [leaf for leaf in vision_leaves if leaf[0] not in ("merger", "deepstack")]
    head = [leaf for leaf in vision_leaves if leaf[0] in ("merger", "deepstack")]
    assert vit and head
    assert all(moments(leaf) == 0 for leaf in vit), [leaf for leaf in vit if moments(leaf)]
    assert all(moments(leaf) == 2 for leaf in head), [(leaf, moments(leaf)) for leaf in head]  # mu and nu


def _abstract_params(cfg):
    return jax.eval_shape(lambda k: M.init_params(k, cfg)[0], jax.random.PRNGKey(0))


@pytest.mark.slow
def test_frozen_vit_forward_is_not_recomputed_in_backward():
    """The frozen ViT runs once in the value-and-grad program, even under ``remat="full"`` (which
    checkpoints every ViT block body): it has no tangents, so there is neither a ViT backward nor a
    recomputation. Measured as XLA FLOPs on unrolled blocks (``scan_layers=False``; cost analysis counts a
    while body once): the blocks added by doubling the ViT depth cost as much in value-and-grad as in the
    forward (a trainable ViT under the same policy costs ~4x: forward, recompute, backward)."""
    def flops(fn, params):
        cost = jax.jit(fn).lower(params).compile().cost_analysis()
        return float((cost[0] if isinstance(cost, list) else cost)["flops"])

    batch = make_batch()
    mem = jnp.zeros((B, CFG.memory.num_tokens, CFG.hidden))
    cost = {}
    for depth in (2, 4):
        cfg = FROZEN.replace(vision=dataclasses.replace(FROZEN.vision, depth=depth), remat="full",
                             scan_layers=False)
        params = _abstract_params(cfg)

        def loss(p, cfg=cfg):
            seg, deep = M.prefix_embeddings(p, cfg, batch, mem, jnp.float32)
            return jnp.sum(jnp.square(seg["V"])) + jnp.sum(jnp.square(deep))

        cost[depth] = {"forward": flops(loss, params), "grad": flops(jax.value_and_grad(loss), params)}
    extra = {k: cost[4][k] - cost[2][k] for k in ("forward", "grad")}
    assert extra["forward"] > 0
    assert abs(extra["grad"] / extra["forward"] - 1.0) < 0.1, (extra, cost)


def test_losses_are_answer_only_and_weighted():
    logits = jnp.zeros((1, 4, 10)).at[0, 0, 3].set(100.0)  # slot 0 predicts token 3 with certainty
    ids = jnp.array([[0, 3, 5, 6]])
    l_one, n = M.ar_loss(logits, ids, jnp.array([[1, 1, 0, 0]], bool))
    assert float(l_one) < 1e-6 and float(n) == 1
    l_two, n = M.ar_loss(logits, ids, jnp.array([[1, 1, 1, 0]], bool))
    assert abs(float(l_two) - np.log(10) / 2) < 1e-5 and float(n) == 2
    v = jnp.zeros((1, 20, 6)); tgt = jnp.zeros((1, 20, 6)).at[..., 2].set(1.0)
    assert abs(float(M.fm_loss(CFG, v, tgt)) - 0.5 / 6) < 1e-7  # velocity weight 0.5 on 1 of 6 channels


def test_sampler_traces_once(setup):
    params, _, batch, mem = setup
    count = {"n": 0}
    cfg2 = CFG.replace(action=dataclasses.replace(CFG.action, euler_steps=1))

    def fn(p, b, m, r):
        count["n"] += 1
        return sampling.sample(p, cfg2, b, m, r, ordering="action_only", intent_source="none")

    f = jax.jit(fn)
    f(params, batch, mem, jax.random.PRNGKey(0))
    b2 = dict(batch, past_states=batch["past_states"] + 1)
    f(params, b2, mem, jax.random.PRNGKey(1))
    assert count["n"] == 1


def test_wrong_shapes_and_dtypes_raise_before_jit():
    batch = make_batch()
    with pytest.raises(ValueError, match=r"`images` has shape \(2, 1, 32, 32, 3\), expected \(2, 2, 32, 32, 3\)"):
        M.check_batch(CFG, dict(batch, images=batch["images"][:, :1]))
    with pytest.raises(ValueError, match="`question_mask` has dtype int64, expected bool"):
        M.check_batch(CFG, dict(batch, question_mask=batch["question_mask"].astype(np.int64)))
    with pytest.raises(ValueError, match="missing field `question_ids`"):
        M.check_batch(CFG, {k: v for k, v in batch.items() if k != "question_ids"})
    assert M.check_batch(CFG, batch) == B


@pytest.mark.slow
def test_intent_fanout_coincides_at_scale_zero(setup):
    params, _, batch, mem = setup
    f = jax.jit(lambda p, b, m, r: sampling.intent_fanout(p, CFG, b, m, r, scales=(0.0, 3.0), steps=1))
    traj = np.asarray(f(params, batch, mem, jax.random.PRNGKey(0)))
    assert traj.shape == (3, 2, B, 20, 2)
    np.testing.assert_allclose(traj[0, 0], traj[1, 0], atol=1e-6)
    np.testing.assert_allclose(traj[0, 0], traj[2, 0], atol=1e-6)
    assert np.abs(traj[0, 1] - traj[1, 1]).max() > 1e-4  # guidance separates the intents


# ------------------------------------------------------------------------------------------- action targets
DT = 1.0 / act.STATE_HZ
T_FUT = np.arange(1, 21) * DT


def _past_with_velocity(v0):
    past = np.zeros((len(v0), 16, 6), np.float32)
    past[:, -1, 2:4] = v0
    return past


def test_central_differences_exact_for_constant_acceleration():
    """p(t) = v0 t + a t^2 / 2: velocity v0 + a t_k and acceleration a at every point (central differences inside,
    second-order one-sided at the end, v_0 from the current state); the delta channel is p_k - p_{k-1}."""
    rng = np.random.default_rng(0)
    v0, a = rng.uniform(-10, 10, (4, 1, 2)), rng.uniform(-3, 3, (4, 1, 2))
    t = T_FUT[None, :, None]
    xy = v0 * t + 0.5 * a * t ** 2
    with jax.default_matmul_precision("highest"):
        raw = np.asarray(act.action_targets(jnp.asarray(xy, jnp.float32), _past_with_velocity(v0[:, 0])))
    np.testing.assert_allclose(raw[..., :2], np.diff(xy, axis=1, prepend=0.0), atol=1e-4)
    np.testing.assert_allclose(raw[..., 2:4], v0 + a * t, atol=2e-3)
    np.testing.assert_allclose(raw[..., 4:6], np.broadcast_to(a, raw[..., 4:6].shape), atol=2e-2)


def test_velocity_channel_is_not_the_delta_channel():
    """The velocity target carries its own signal. Exactly: two straight drives with the same first
    displacement (2.5 m) but different velocity at t = 0.25 s (10 m/s cruising; 9.5 m/s + 4 m/s^2 reaches
    10.5 m/s), so no function of the delta channel, normalised or not, gives the velocity. Statistically: over
    accelerating, curving drives the best affine fit of velocity on delta leaves a residual (the old target,
    delta x 4 Hz, left none)."""
    t = T_FUT[:, None]
    cruise = np.concatenate([10.0 * t, 0 * t], -1)
    accel = np.concatenate([9.5 * t + 2.0 * t ** 2, 0 * t], -1)
    raw = np.asarray(act.action_targets(jnp.asarray(np.stack([cruise, accel]), jnp.float32),
                                        _past_with_velocity(np.array([[10.0, 0], [9.5, 0]]))))
    np.testing.assert_allclose(raw[:, 0, 0], [2.5, 2.5], atol=1e-5)
    np.testing.assert_allclose(raw[:, 0, 2], [10.0, 10.5], atol=1e-4)

    rng = np.random.default_rng(1)
    n = 64
    fine = np.linspace(0.0, 5.0, 2001)[None]
    speed = np.maximum(rng.uniform(2, 15, (n, 1)) + rng.uniform(-4, 3, (n, 1)) * fine
                       + rng.uniform(-0.8, 0.8, (n, 1)) * fine ** 2, 0.0)
    yaw = rng.uniform(-0.3, 0.3, (n, 1)) * fine + rng.uniform(-0.05, 0.05, (n, 1)) * fine ** 2
    vel = np.stack([speed * np.cos(yaw), speed * np.sin(yaw)], -1)                    # [n, 2001, 2]
    step = fine[0, 1]
    xy = np.concatenate([np.zeros((n, 1, 2)), np.cumsum((vel[:, 1:] + vel[:, :-1]) / 2 * step, 1)], 1)[:, 100::100]
    raw = np.asarray(act.action_targets(jnp.asarray(xy, jnp.float32), _past_with_velocity(vel[:, 0])))
    flat = raw.reshape(-1, 6)
    for c in range(2):
        d, v = flat[:, c], flat[:, 2 + c]
        fit = np.polyfit(d, v, 1)
        resid = np.std(v - np.polyval(fit, d)) / np.std(v)
        assert resid > 0.01, (c, resid)
    # and the targets are the better velocity: closer to the true one than delta x 4 Hz
    true = vel[:, 100::100]
    assert np.abs(raw[..., 2:4] - true).max() < 0.5 * np.abs(raw[..., :2] * act.STATE_HZ - true).max()


def test_logged_velocities_are_used_where_present():
    """Per sample: logged velocities where has_future_vel, central differences elsewhere; the acceleration is
    the central difference of whichever velocity is used."""
    rng = np.random.default_rng(2)
    xy = jnp.asarray(np.cumsum(rng.normal(size=(2, 20, 2)), 1), jnp.float32)
    logged = rng.normal(size=(2, 20, 2)).astype(np.float32)
    past = _past_with_velocity(rng.normal(size=(2, 2)))
    mixed = np.asarray(act.action_targets(xy, past, logged, np.array([True, False])))
    estimated = np.asarray(act.action_targets(xy, past))
    all_logged = np.asarray(act.action_targets(xy, past, logged))
    np.testing.assert_array_equal(mixed[0, :, 2:4], logged[0])
    np.testing.assert_array_equal(mixed[1], estimated[1])
    np.testing.assert_array_equal(mixed[0], all_logged[0])
    np.testing.assert_array_equal(mixed[:, :, :2], estimated[:, :, :2])
    v = np.concatenate([past[0, -1:, 2:4], logged[0]])
    np.testing.assert_allclose(mixed[0, :-1, 4:6], (v[2:] - v[:-2]) * act.STATE_HZ / 2, rtol=1e-5, atol=1e-5)
    # the dataset statistics see the same targets as the loss
    from mindvla_jax.train.state import action_moments
    window = {"future_xy": np.asarray(xy)[:, None], "past_states": past[:, None], "future_vel": logged[:, None],
              "has_future_vel": np.array([[True], [False]])}
    m = action_moments([window])
    np.testing.assert_allclose(m[1:7], mixed.reshape(-1, 6).sum(0), rtol=1e-5)


def test_predicted_intent_without_intent_token_ids_is_an_error():
    """A config with no intent token ids cannot read the predicted intent: an error, not unconditional CFG
    on every frame (what the 2B preset silently did before it had ids)."""
    no_ids = CFG.replace(tokens=dataclasses.replace(CFG.tokens, intent_token_ids=()))
    batch = {"past_states": np.zeros((2, 16, 6), np.float32)}
    predicted = {"wod": jnp.zeros((2,), jnp.int32), "mindlabel": jnp.full((2,), 3, jnp.int32)}
    assert sampling._select_intent(CFG, batch, "predicted", predicted) is predicted["wod"]
    assert sampling._select_intent(CFG, batch, "predicted", predicted, "mindlabel") is predicted["mindlabel"]
    with pytest.raises(ValueError, match="intent_token_ids"):
        sampling._select_intent(no_ids, batch, "predicted", predicted)
    no_ml = CFG.replace(tokens=dataclasses.replace(CFG.tokens, mindlabel_token_ids=()))
    with pytest.raises(ValueError, match="mindlabel_token_ids"):
        sampling._select_intent(no_ml, batch, "predicted", predicted, "mindlabel")
