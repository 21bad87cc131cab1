"""Intent-CFG on one checkpoint with two vocabularies (issue 15): embedding rows of the four sources, guidance
identities for both vocabularies, no label leak in action_first, and a predicted source that never reads the
label of a given answer."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mindvla_jax import config as C
from mindvla_jax.intents import MINDLABEL_INTENTS, WOD_INTENTS, mindlabel_from_trajectory
from mindvla_jax.model import action as act
from mindvla_jax.model import model as M
from mindvla_jax.model import sampling

CFG = C.get_model_config("tiny")
B = 2
UNCOND = 3 + 20


def _batch(b=B, seed=0):
    rng = np.random.default_rng(seed)
    tk = CFG.tokens
    h, w = tk.image_size
    ans = rng.integers(10, 100, (b, tk.answer_len)).astype(np.int32)
    ans[:, 0] = tk.answer_start_id
    ans[:, 1] = np.asarray(tk.intent_token_ids)[[0, 1]][:b]
    ans[:, 2] = np.asarray(tk.mindlabel_token_ids)[[4, 12]][:b]
    t = np.arange(1, 21) * 0.25
    fut = np.stack([np.stack([8.0 * t, 0.0 * t], -1), np.stack([8.0 * t, 0.4 * t ** 2], -1)])[:b]
    past = np.zeros((b, 16, 6), np.float32)
    past[:, :, 2] = 8.0
    return dict(images=rng.integers(0, 255, (b, tk.num_views, h, w, 3), dtype=np.uint8), past_states=past,
                question_ids=rng.integers(10, 100, (b, tk.question_len)).astype(np.int32),
                question_mask=np.ones((b, tk.question_len), bool), answer_ids=ans,
                answer_mask=np.ones((b, tk.answer_len), bool), future_xy=fut.astype(np.float32),
                intent=np.array([1, 2], np.int32)[:b], intent20=np.array([4, -1], np.int32)[:b],
                has_future=np.ones(b, bool))


@pytest.fixture(scope="module")
def setup():
    params, _ = M.init_params(jax.random.PRNGKey(0), CFG)
    mem = jnp.asarray(np.random.default_rng(1).normal(size=(B, CFG.memory.num_tokens, CFG.hidden)), jnp.float32)
    return params, _batch(), mem


def test_row_layout_wod_then_mindlabel_then_unconditional():
    assert act.num_rows(CFG) == 24 and act.uncond_row(CFG) == UNCOND
    shapes = jax.eval_shape(lambda k: M.init_params(k, CFG)[0], jax.random.PRNGKey(0))
    assert shapes["action"]["intent_embed"].shape == (24, CFG.hidden)
    np.testing.assert_array_equal(act.wod_rows(CFG, jnp.array([1, 2, 3, 0])), [0, 1, 2, UNCOND])
    np.testing.assert_array_equal(act.mindlabel_rows(CFG, jnp.array([0, 7, 19, -1, 20])), [3, 10, 22, UNCOND, UNCOND])
    wod_only = CFG.replace(action=dataclasses.replace(CFG.action, mindlabel_intents=0),
                           tokens=dataclasses.replace(CFG.tokens, mindlabel_token_ids=()))
    assert act.uncond_row(wod_only) == 3  # the former 3 + 1 table
    with pytest.raises(ValueError, match="no mindlabel intents"):
        act.mindlabel_rows(wod_only, jnp.array([0]))


def test_each_source_maps_to_the_right_row_for_both_vocabularies():
    batch = _batch()
    sel = lambda src, voc, pred=None: np.asarray(sampling._select_intent(CFG, batch, src, pred, voc))
    # none: the unconditional row, whatever the vocabulary
    assert (sel("none", "wod") == UNCOND).all() and (sel("none", "mindlabel") == UNCOND).all()
    # gt: WOD label (EgoIntent 1 straight, 2 left) and the sidecar's MindLabel class (-1 none)
    np.testing.assert_array_equal(sel("gt", "wod"), [0, 1])
    np.testing.assert_array_equal(sel("gt", "mindlabel"), [3 + 4, UNCOND])
    # trajectory: class indices of the geometry (straight; a left turn of 0.4 * t^2 = 10 m to the left)
    np.testing.assert_array_equal(sel("trajectory", "wod"), [WOD_INTENTS.index("straight"), WOD_INTENTS.index("left")])
    ml = mindlabel_from_trajectory(batch["future_xy"], np.hypot(*batch["past_states"][:, -1, 2:4].T))
    np.testing.assert_array_equal(jax.jit(lambda b: sampling._select_intent(CFG, b, "trajectory", None,
                                                                            "mindlabel"))(batch), 3 + ml)
    assert MINDLABEL_INTENTS[ml[0]] == "cruising"
    # predicted: the model's own tokens, read in each vocabulary (a non-intent token: unconditional)
    wod_tok = jnp.array([CFG.tokens.intent_token_ids[2], 50])
    ml_tok = jnp.array([CFG.tokens.mindlabel_token_ids[19], CFG.tokens.intent_token_ids[0]])
    pred = {"wod": sampling._intent_from_tokens(CFG, wod_tok),
            "mindlabel": sampling._mindlabel_from_tokens(CFG, ml_tok)}
    np.testing.assert_array_equal(sel("predicted", "wod", pred), [2, UNCOND])
    np.testing.assert_array_equal(sel("predicted", "mindlabel", pred), [22, UNCOND])
    with pytest.raises(ValueError, match="intent20"):
        sampling._select_intent(CFG, {k: v for k, v in batch.items() if k != "intent20"}, "gt", None, "mindlabel")
    with pytest.raises(ValueError, match="unknown intent vocabulary"):
        sampling._select_intent(CFG, batch, "gt", None, "klingon")


def test_training_rows_follow_both_vocabularies_dropout_and_the_no_intent_baseline():
    batch = {"intent": jnp.array([1, 2, 3, 0] * 64), "intent20": jnp.array([4, -1, 19, 7] * 64)}
    keys = jax.random.split(jax.random.PRNGKey(0), 256)
    always_ml = CFG.replace(action=dataclasses.replace(CFG.action, mindlabel_prob=1.0, intent_dropout=0.0))
    np.testing.assert_array_equal(act.training_rows(always_ml, batch, keys)[:4], [3 + 4, 1, 3 + 19, 3 + 7])
    rows = np.asarray(act.training_rows(CFG, batch, keys))  # p = 0.5 MindLabel, 0.15 dropout
    ml_share = np.mean((rows[0::4] >= 3) & (rows[0::4] < UNCOND))
    assert 0.3 < ml_share < 0.6 and 0.05 < np.mean(rows == UNCOND) < 0.3
    assert (np.asarray(act.training_rows(CFG, batch, keys, train=False))[1::4] == 1).all()  # no label: WOD row
    nointent = C.get_model_config("synth-tiny-nointent")
    assert (np.asarray(act.training_rows(nointent, batch, keys)) == act.uncond_row(nointent)).all()
    # the no-intent preset costs what synth-tiny costs: only the conditioning switch differs
    base = C.get_model_config("synth-tiny")
    assert nointent.replace(action=base.action) == base


def test_action_first_answer_does_not_read_the_conditioning_intent(setup):
    """The leak test: in action_first the answer logits do not change when only the conditioning intent
    changes (before the fix they did: the intent embedded in the action tokens reached the answer), while
    they do change with the trajectory (the answer reads the action) and the intent does steer the action in
    vqa_first (so the two intents are really different conditions)."""
    params, batch, mem = setup
    rng = np.random.default_rng(3)
    x_t = jnp.asarray(rng.normal(size=(B, 20, 6)), jnp.float32)
    t = jnp.array([0.4, 0.7])
    f = jax.jit(lambda x, c, o: M.frame_forward(params, CFG, batch, mem, o, x, t, c), static_argnums=2)
    left, right = jnp.array([1, 1]), jnp.array([2, 3 + 12])
    a, b = f(x_t, left, "action_first"), f(x_t, right, "action_first")
    np.testing.assert_array_equal(a["logits"], b["logits"])
    assert np.abs(np.asarray(f(x_t * 2, left, "action_first")["logits"]) - np.asarray(a["logits"])).max() > 1e-4
    v1, v2 = f(x_t, left, "vqa_first")["velocity"], f(x_t, right, "vqa_first")["velocity"]
    assert np.abs(np.asarray(v1) - np.asarray(v2)).max() > 1e-4
    # the sampler refuses to condition action_first rather than silently ignoring the source
    with pytest.raises(ValueError, match="action_first"):
        sampling.sample(params, CFG, batch, mem, jax.random.PRNGKey(0), ordering="action_first", intent_source="gt")


def test_predicted_with_a_given_answer_does_not_read_the_gt_intent(setup):
    """vqa_first, answer given: changing only the label (the answer's intent tokens and the intent fields)
    changes nothing the predicted source produces; the answer the action reads carries the model's own
    intent tokens (the restricted argmax of the answer-start logits for WOD, then the MindLabel one)."""
    params, batch, mem = setup
    tk = CFG.tokens
    other = dict(batch, intent=np.array([3, 3], np.int32), intent20=np.array([0, 0], np.int32))
    other["answer_ids"] = batch["answer_ids"].copy()
    other["answer_ids"][:, 1] = tk.intent_token_ids[2]
    other["answer_ids"][:, 2] = tk.mindlabel_token_ids[0]
    run = jax.jit(lambda b: sampling.sample(params, CFG, b, mem, jax.random.PRNGKey(1), ordering="vqa_first",
                                            intent_source="predicted", answer="given", vocabulary="mindlabel",
                                            steps=1))
    a, b = run(batch), run(other)
    np.testing.assert_array_equal(a["intent"], b["intent"])
    np.testing.assert_array_equal(a["answer_ids"], b["answer_ids"])
    np.testing.assert_allclose(a["action_norm"], b["action_norm"], atol=1e-6)
    logits = jax.jit(lambda b: M.frame_forward(params, CFG, b, mem, "vqa_only")["logits"])(batch)
    want = np.asarray(tk.intent_token_ids)[np.argmax(np.asarray(logits)[:, 0][:, list(tk.intent_token_ids)], -1)]
    np.testing.assert_array_equal(a["answer_ids"][:, 1], want)
    np.testing.assert_array_equal(a["intent"], sampling._mindlabel_from_tokens(CFG, a["answer_ids"][:, 2]))
    np.testing.assert_array_equal(a["answer_ids"][:, 3:], batch["answer_ids"][:, 3:])  # the words stay given


@pytest.mark.slow
def test_guidance_identities_for_the_mindlabel_vocabulary(setup):
    """Scale 1 with the conditional branch equals conditional sampling (the naive sampler at scale 1), and
    batched CFG equals two passes, with the MindLabel rows conditioning (the WOD case: test_model)."""
    params, batch, mem = setup
    rng = jax.random.PRNGKey(11)
    run = lambda **kw: jax.jit(lambda p, b, m, r: sampling.sample(p, CFG, b, m, r, ordering="action_only",
                                                                  intent_source="gt", vocabulary="mindlabel",
                                                                  **kw))(params, batch, mem, rng)
    with jax.default_matmul_precision("highest"):
        s1 = run(cfg_scale=1.0)
        batched, two = run(cfg_scale=4.0, batched_cfg=True), run(cfg_scale=4.0, batched_cfg=False)
        cond = jax.jit(lambda p, b, m, r: sampling.sample_naive(p, CFG, b, m, r, ordering="action_only",
                                                                intent_source="gt", vocabulary="mindlabel",
                                                                cfg_scale=1.0))(params, batch, mem, rng)
    np.testing.assert_array_equal(s1["intent"], [3 + 4, UNCOND])
    np.testing.assert_allclose(batched["action_norm"], two["action_norm"], atol=1e-5)
    np.testing.assert_allclose(s1["action_norm"], cond["action_norm"], atol=1e-5)
    assert np.abs(np.asarray(batched["action_norm"][0]) - np.asarray(s1["action_norm"][0])).max() > 1e-4


@pytest.mark.slow
def test_plan_conditions_shapes_rows_and_scale_zero(setup):
    """The fan-out function: [I, S, B, 20, 2]; at scale 0 every condition is the unconditional plan, at scale 1
    the plan of ``intent_rows`` equals the gt source's plan on the same row."""
    params, batch, mem = setup
    conds = [("wod", "left"), ("mindlabel", 12), ("mindlabel", None)]
    f = jax.jit(lambda b: sampling.plan_conditions(params, CFG, b, mem, jax.random.PRNGKey(0), conds,
                                                   scales=(0.0, 1.0), steps=1))
    traj = np.asarray(f(batch))
    assert traj.shape == (3, 2, B, 20, 2)
    np.testing.assert_allclose(traj[0, 0], traj[2, 0], atol=1e-5)
    np.testing.assert_allclose(traj[1, 0], traj[2, 0], atol=1e-5)
    assert np.abs(traj[0, 1] - traj[1, 1]).max() > 1e-4
    gt = jax.jit(lambda b: sampling.sample(params, CFG, b, mem, jax.random.PRNGKey(0), ordering="action_only",
                                           intent_source="gt", vocabulary="mindlabel", cfg_scale=1.0, steps=1))
    np.testing.assert_allclose(traj[1, 1], gt(dict(batch, intent20=np.array([12, 12], np.int32)))["trajectory"],
                               atol=1e-5)
    with pytest.raises(ValueError, match="not a mindlabel intent"):
        sampling.plan_conditions(params, CFG, batch, mem, jax.random.PRNGKey(0), [("mindlabel", 20)])
    with pytest.raises(ValueError, match="action_first"):
        sampling.plan_conditions(params, CFG, batch, mem, jax.random.PRNGKey(0), conds, ordering="action_first")


def test_eval_frames_carry_the_decoded_mindlabel_class():
    """``mindvla eval`` keeps the answer's second token as ``intent20_pred`` (beside the ``intent20`` label),
    so the MindLabel prediction of any ordering can be scored from the saved frames."""
    from mindvla_jax import evaluation

    tk = CFG.tokens
    frames = {"intent_pred_token": np.array([tk.intent_token_ids[1], 3]),
              "intent20_pred_token": np.array([tk.mindlabel_token_ids[7], tk.intent_token_ids[0]])}
    out = evaluation.with_intent_classes(frames, CFG)
    np.testing.assert_array_equal(out["intent_pred"], [2, 0])
    np.testing.assert_array_equal(out["intent20_pred"], [7, -1])
    assert {"intent20", "intent20_pred"} <= set(evaluation.FRAME_FIELDS)


def test_prototypes_are_normalised_shrunk_class_means_and_the_unconditional_row_is_empty():
    """prototype_moments adds each frame to its WOD row and its MindLabel row; intent_prototypes normalises
    the class means with the dataset statistics and shrinks them by n / (n + 1); rows without frames and the
    unconditional row are 0, so they carry no class information."""
    from mindvla_jax.train import state as S

    batch = _batch()
    window = {k: np.asarray(v)[:, None] for k, v in batch.items()}   # [B, W=1, ...]
    sums, counts = S.prototype_moments([window], CFG)
    assert sums.shape == (24, 20, 6)
    np.testing.assert_array_equal(np.nonzero(counts)[0], [0, 1, 3 + 4])   # straight, left; MindLabel 4
    raw = np.asarray(act.action_targets(jnp.asarray(batch["future_xy"]), jnp.asarray(batch["past_states"])))
    np.testing.assert_allclose(sums[1], raw[1], rtol=1e-6)             # the left-turn frame alone
    np.testing.assert_allclose(sums[3 + 4], raw[0], rtol=1e-6)         # the frame with MindLabel class 4
    mean, std = raw.reshape(-1, 6).mean(0), raw.reshape(-1, 6).std(0) + 0.1
    protos = act.intent_prototypes(sums, counts, mean, std)
    np.testing.assert_allclose(protos[1].reshape(20, 6), 0.5 * (raw[1] - mean) / std, rtol=1e-5, atol=1e-6)
    assert not protos[UNCOND].any() and not protos[2].any()


def test_prototype_rows_condition_the_action_and_are_never_trained(setup):
    """With action.intent_prototypes a row's embedding is its table row plus prototype_in of its prototype:
    changing one class's prototype moves the plans conditioned on that class and no other, the prototypes
    sit in the statistics outside the optimizer, and the frame loss trains prototype_in."""
    _, batch, mem = setup
    cfg = CFG.replace(action=dataclasses.replace(CFG.action, intent_prototypes=True))
    params, _ = M.init_params(jax.random.PRNGKey(0), cfg)
    protos = np.zeros(params["action_stats"]["prototypes"].shape, np.float32)
    protos[:3] = np.random.default_rng(2).normal(size=(3, protos.shape[1]))
    params["action_stats"] = {**params["action_stats"], "prototypes": jnp.asarray(protos)}
    assert not M.trainable_mask(cfg, params)["action_stats"]["prototypes"]
    rows = jnp.array([0, 1])
    x, t = jnp.ones((B, 20, 6)), jnp.full((B,), 0.5)

    def tokens(ps):
        return M.compute_params({**params, "action_stats": {**params["action_stats"], "prototypes": ps}}, cfg)

    base = act.embed_actions(tokens(jnp.asarray(protos))["action"], cfg, x, t, rows)
    moved = protos.copy()
    moved[1] += 1.0
    after = act.embed_actions(tokens(jnp.asarray(moved))["action"], cfg, x, t, rows)
    np.testing.assert_array_equal(after[0], base[0])                  # row 0 untouched
    assert float(jnp.abs(after[1] - base[1]).max()) > 1e-4            # row 1 follows its prototype
    grads = jax.grad(lambda p: M.frame_loss(p, cfg, batch, mem, "vqa_first", jax.random.PRNGKey(3))[0])(params)
    assert float(jnp.abs(grads["action"]["prototype_in"]["kernel"]).sum()) > 0


def _straight(speed, lateral=0.0):
    t = np.arange(1, 21)[:, None] / 4.0
    return np.concatenate([speed * t, lateral * t], -1)


def test_fanout_ground_truth_takes_the_logged_future_for_the_own_class_and_alternatives_for_the_others():
    from mindvla_jax.commands.fanout import ground_truth_futures

    logged, left, lane = _straight(8.0), _straight(6.0, 2.0), _straight(8.0, 0.5)
    alts = [{"turning_left": left, "lane_change_left": lane}, {}, {"turning_right": left}]
    label20 = np.array([MINDLABEL_INTENTS.index("following"), -1, MINDLABEL_INTENTS.index("turning_right")])
    gt = ground_truth_futures("mindlabel", 20, np.stack([logged] * 3), np.array([True, True, False]), label20, alts)
    has = np.isfinite(gt).all((-2, -1))
    assert has[:, 0].sum() == 3 and np.array_equal(gt[MINDLABEL_INTENTS.index("following"), 0], logged)
    assert np.array_equal(gt[MINDLABEL_INTENTS.index("turning_left"), 0], left)
    assert not has[:, 1].any()                       # no class and no alternative: nothing to measure against
    # an alternative under the frame's own class is not its ground truth (the logged one is, when present)
    assert not has[:, 2].any()
    # WOD reads the turn alternatives only, and the logged future under the WOD class
    wod = ground_truth_futures("wod", 3, np.stack([logged] * 3), np.array([True, True, True]), np.array([0, -1, 2]),
                               alts)
    assert np.isfinite(wod).all((-2, -1)).sum(0).tolist() == [2, 0, 1]
    assert np.array_equal(wod[WOD_INTENTS.index("left"), 0], left) and np.array_equal(wod[2, 2], logged)


def test_fanout_ground_truth_scores_a_perfect_a_swapped_and_an_intent_blind_fanout():
    from mindvla_jax.commands.fanout import ground_truth_scores

    futures = np.stack([_straight(8.0), _straight(6.0, 2.0), _straight(6.0, -2.0)])      # [I=3, 20, 2]
    gt = np.repeat(futures[:, None], 2, 1)                                              # 2 frames
    gt[2, 1] = np.nan                                                                   # frame 1: 2 futures
    uncond = _straight(7.0)
    perfect = np.concatenate([futures, uncond[None]])[:, None, None].repeat(2, 2)       # [I+1, S=1, F=2, 20, 2]
    sc = ground_truth_scores(perfect, gt)
    assert np.allclose(sc["ade"], 0.0) and np.allclose(sc["match"], 1.0) and (sc["gain"] > 0).all()
    assert sc["chance"].tolist() == [1 / 3, 1 / 2] and sc["futures"].tolist() == [3, 2]
    swapped = perfect[[1, 0, 2, 3]]
    assert np.allclose(ground_truth_scores(swapped, gt)["match"], [1 / 3, 0.0])
    blind = np.repeat(uncond[None, None, None], 4, 0).repeat(2, 2)                      # every intent plans alike
    sb = ground_truth_scores(blind, gt)
    assert np.allclose(sb["gain"], 0.0) and np.allclose(sb["match"], sb["chance"])


def test_fanout_frames_pick_one_frame_per_sequence_by_probe_rating_or_alternatives():
    from mindvla_jax.evaluation import fanout_frames

    frames = {"frame_name": np.array([f"s{q}-{i}" for q in range(3) for i in range(4)]),
              "sequence_id": np.repeat(["s0", "s1", "s2"], 4),
              "probes": np.zeros((12, 1), bool), "rater_scores": np.full((12, 3), -1.0)}
    frames["probes"][[1, 2, 3, 9], 0] = True
    frames["rater_scores"][[0, 4, 8]] = 5.0
    alts = np.zeros(12, int)
    alts[[5, 6, 11]] = [1, 2, 1]
    assert fanout_frames(frames, ("intent",), "probe:intent", 6).tolist() == [2, 9]     # the middle of a run
    assert fanout_frames(frames, ("intent",), "rated", 2).tolist() == [0, 4]
    assert fanout_frames(frames, ("intent",), "alternatives", 6, alternatives=alts).tolist() == [6, 11]
    assert fanout_frames(frames, ("intent",), "s2-3,s0-0", 6).tolist() == [11, 0]
    with pytest.raises(ValueError, match="no frame of this data has an alternative future"):
        fanout_frames(frames, ("intent",), "alternatives", 6, alternatives=np.zeros(12))
    with pytest.raises(ValueError, match="no probe 'memory'"):
        fanout_frames(frames, ("intent",), "probe:memory", 6)


def test_fanout_ground_truth_ignores_a_plan_without_a_future_and_refuses_a_nan_one_with_a_future():
    from mindvla_jax.commands.fanout import ground_truth, ground_truth_scores

    futures = np.stack([_straight(8.0), _straight(6.0, 2.0), _straight(6.0, -2.0)])
    gt = np.repeat(futures[:, None], 2, 1)
    gt[2] = np.nan                                                  # class 2 has no future on either frame
    plans = np.concatenate([futures, _straight(7.0)[None]])[:, None, None].repeat(2, 2)
    clean = ground_truth_scores(plans, gt)
    plans_nan = plans.copy()
    plans_nan[2] = np.nan                                           # the plan of the class without a future
    np.testing.assert_array_equal(ground_truth_scores(plans_nan, gt)["ade"], clean["ade"])
    plans_nan[0, 0, 1] = np.nan                                     # a class with a future, frame 1
    args = ([0.0], np.full(2, 8.0), ["s0", "s1"], ["c", "c"], 50, 0)
    with pytest.raises(ValueError, match="NaN"):
        ground_truth("wod", plans_nan, gt, *args)
    assert ground_truth("wod", plans, gt, *args)["scales"]["0"]["ade_m"]["value"] == pytest.approx(0.0)
