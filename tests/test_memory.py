"""Streaming memory: FIFO channel, motion-aware read, gradient flow through the scanned channel, ablations."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mindvla_jax import geometry as G
from mindvla_jax import nn
from mindvla_jax.config import ConfigError, MemoryConfig, get_model_config
from mindvla_jax.memory import (empty_channel, init_memory, push, read_memory, scan_frames, sequence_loss,
                                stream_step)
from mindvla_jax.memory.channel import MemoryChannel

CFG = get_model_config("tiny")
H, NM, NG = CFG.hidden, CFG.memory.num_tokens, CFG.memory.num_entries
B, W = 2, 4


def with_mode(mode, **kw):
    return CFG.replace(memory=dataclasses.replace(CFG.memory, mode=mode), **kw)


@pytest.fixture(scope="module")
def mem_params():
    params, _ = nn.unbox(jax.jit(init_memory, static_argnums=1)(jax.random.key(0), CFG))
    return params


def toy_params(key):
    k1, k2, k3 = jax.random.split(key, 3)
    return {"w_in": jax.random.normal(k1, (16 * 6, H)) / 10.0, "w_mix": jax.random.normal(k2, (H, H)) / 8.0,
            "w_out": jax.random.normal(k3, (H, 2)) / 8.0}


def make_frame_fn(tp):
    """A stand-in for the model's frame_loss: one frame token from the ego history, mixed with the memory."""
    def frame_fn(memory, frame, rng):
        b = memory.shape[0]
        x = jnp.tanh(frame["past_states"].reshape(b, -1) @ tp["w_in"])
        if rng is not None:
            x = x + 0.1 * jax.random.normal(rng, x.shape)
        mixed = jnp.tanh((memory + x[:, None]) @ tp["w_mix"])
        hidden = jnp.concatenate([mixed, x[:, None]], axis=1)
        # the last hidden token is marked invalid: the WRITE must ignore it
        hidden = jnp.concatenate([hidden, 100.0 * jnp.ones_like(x[:, None])], axis=1)
        hidden_valid = jnp.arange(hidden.shape[1])[None].repeat(b, 0) < hidden.shape[1] - 1
        pred = jnp.mean(hidden[:, :-1], axis=1) @ tp["w_out"]
        err = jnp.sum(jnp.square(pred - frame["future_xy"][:, -1]), -1)
        v = frame["valid"].astype(jnp.float32)
        loss = jnp.sum(err * v) / jnp.maximum(jnp.sum(v), 1.0)
        return {"loss": loss, "hidden": hidden, "hidden_valid": hidden_valid, "pred": pred}
    return frame_fn


FRAME_FN = make_frame_fn(toy_params(jax.random.key(1)))


def make_frames(key, valid=None):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    steps = jax.random.uniform(k3, (B, W), minval=0.1, maxval=0.9)  # non-uniform frame intervals
    return {
        "past_states": jax.random.normal(k1, (B, W, 16, 6)),
        "future_xy": jax.random.normal(k2, (B, W, 20, 2)),
        "pose": jnp.concatenate([jax.random.normal(k4, (B, W, 2)) * 5.0,
                                 jax.random.uniform(k4, (B, W, 1), minval=-3, maxval=3)], -1),
        "time": jnp.cumsum(steps, axis=1),
        "valid": jnp.ones((B, W), bool) if valid is None else jnp.asarray(valid),
    }


def random_channel(key, valid):
    k1, k2, k3 = jax.random.split(key, 3)
    return MemoryChannel(tokens=jax.random.normal(k1, (B, NG, NM, H)),
                         pose=jax.random.normal(k2, (B, NG, 3)) * 4.0,
                         time=-jax.random.uniform(k3, (B, NG)) * 2.0,
                         valid=jnp.asarray(valid, bool))


_READ_JIT = {}


def _read_fn(params):
    if "f" not in _READ_JIT:
        _READ_JIT["f"] = jax.jit(lambda p, ch, pose, time: read_memory(p, CFG, ch, pose, time))
    return lambda ch, pose, time: _READ_JIT["f"](params, ch, pose, time)


def test_fifo_push_evicts_oldest_and_skips_padding():
    ch = empty_channel(CFG, batch=2)
    assert ch.tokens.shape == (2, NG, NM, H) and not ch.valid.any()
    entry = lambda k: jnp.full((2, NM, H), float(k))
    for k, valid_frame in enumerate([[True, True], [True, False], [True, True]], start=1):
        ch = push(ch, entry(k), jnp.full((2, 3), float(k)), jnp.full((2,), float(k)), jnp.array(valid_frame))
    # batch 0 saw pushes 1, 2, 3 -> keeps (2, 3), oldest first; batch 1 skipped push 2 -> keeps (1, 3)
    np.testing.assert_array_equal(ch.tokens[:, :, 0, 0], [[2.0, 3.0], [1.0, 3.0]])
    np.testing.assert_array_equal(ch.time, [[2.0, 3.0], [1.0, 3.0]])
    np.testing.assert_array_equal(ch.pose[:, :, 0], [[2.0, 3.0], [1.0, 3.0]])
    assert ch.valid.all()
    one = push(empty_channel(CFG, batch=2), entry(7), jnp.zeros((2, 3)), jnp.zeros(2), jnp.array([True, False]))
    np.testing.assert_array_equal(one.valid, [[False, True], [False, False]])  # newest entry is the last slot
    with pytest.raises(ValueError, match="push: tokens"):
        push(ch, jnp.zeros((2, NM + 1, H)), jnp.zeros((2, 3)), jnp.zeros(2), jnp.ones(2, bool))


def test_all_invalid_read_is_independent_of_channel_contents(mem_params):
    read = _read_fn(mem_params)
    pose, time = jnp.array([[1.0, 2.0, 0.3], [-4.0, 0.5, -1.0]]), jnp.array([3.0, 7.0])
    base = read(empty_channel(CFG, B), pose, time)
    assert base.shape == (B, NM, H) and bool(jnp.isfinite(base).all())
    junk = random_channel(jax.random.key(2), [[False, False], [False, False]])
    np.testing.assert_array_equal(read(junk, pose, time), base)
    # batch element 1 now has a valid entry: its read changes, element 0 (all invalid) does not
    mixed = read(junk._replace(valid=jnp.array([[False, False], [False, True]])), pose, time)
    np.testing.assert_array_equal(mixed[0], base[0])
    assert float(jnp.max(jnp.abs(mixed[1] - base[1]))) > 1e-3
    # ... and the all-invalid read is the same for every frame pose/time (a learned prefix)
    np.testing.assert_allclose(base[0], base[1], atol=1e-6)


def _boost_modulation(params, factor=50.0):
    """Init-scale modulation is tiny; scale its MLP so that the geometric tests see a strong signal."""
    mod = jax.tree.map(lambda x: x * factor, params["modulation"])
    return {**params, "modulation": mod}


coord = st.floats(-200.0, 200.0, allow_nan=False)
angle = st.floats(-7.0, 7.0, allow_nan=False)


@settings(max_examples=25, deadline=None)
@given(coord, coord, angle, st.floats(-100.0, 100.0, allow_nan=False))
def test_read_is_invariant_to_rigid_world_motion(gx, gy, gyaw, dt0):
    params = _boost_modulation(nn.unbox(jax.jit(init_memory, static_argnums=1)(jax.random.key(0), CFG))[0])
    read = _read_fn(params)
    ch = random_channel(jax.random.key(3), [[True, True], [False, True]])
    pose, time = jnp.array([[1.0, 2.0, 0.3], [-4.0, 0.5, -1.0]]), jnp.array([0.5, 1.0])
    g = jnp.array([gx, gy, gyaw], jnp.float32)
    moved = ch._replace(pose=G.compose(g, ch.pose), time=ch.time + dt0)
    np.testing.assert_allclose(read(moved, G.compose(g, pose), time + dt0), read(ch, pose, time), atol=2e-4)


def test_read_depends_on_relative_motion(mem_params):
    read = _read_fn(_boost_modulation(mem_params))
    ch = random_channel(jax.random.key(3), [[True, True], [True, True]])
    pose, time = jnp.array([[1.0, 2.0, 0.3], [-4.0, 0.5, -1.0]]), jnp.array([0.5, 1.0])
    base = read(ch, pose, time)
    for p2, t2 in [(pose.at[:, 2].add(0.5), time), (pose.at[:, 0].add(3.0), time), (pose, time + 0.5)]:
        assert float(jnp.max(jnp.abs(read(ch, p2, t2) - base))) > 1e-3


def _per_frame_losses(params, cfg, frames, rng=None):
    _, out = scan_frames(params, cfg, empty_channel(cfg, B), frames, FRAME_FN, rng)
    return out["loss"]


def _losses_of(mem_params, cfg, frames):
    """Per-frame losses as a function of the frames' inputs and of the WRITE queries."""
    def losses(past, write_queries):
        prop = {**mem_params["propagation"], "write": {**mem_params["propagation"]["write"],
                                                        "queries": write_queries}}
        return _per_frame_losses({**mem_params, "propagation": prop}, cfg, {**frames, "past_states": past})
    return losses


JAC_FRAMES = make_frames(jax.random.key(4))


@pytest.fixture(scope="module")
def jacobians(mem_params):
    """d loss_i / d (frame inputs, WRITE queries) for the stream, detached and no_memory modes (one compile
    each)."""
    out = {}
    for mode in ("stream", "detached", "no_memory"):
        f = _losses_of(mem_params, with_mode(mode), JAC_FRAMES)
        out[mode] = jax.jit(jax.jacrev(f, argnums=(0, 1)))(JAC_FRAMES["past_states"],
                                                            mem_params["propagation"]["write"]["queries"])
    return out


@pytest.mark.parametrize("mode", ["stream", "detached", "no_memory"])
def test_loss_at_frame_i_reaches_earlier_frames_only(jacobians, mode):
    """In ``stream`` the loss at frame i reaches frames < i and the WRITE; in ``detached`` (gradient stopped
    at every write) and ``no_memory`` it reaches neither, only its own frame."""
    jac_x, jac_q = jacobians[mode]
    mag = np.asarray(jnp.sum(jnp.abs(jac_x), axis=(1, 3, 4)))  # [W(loss), W(input frame)]
    assert np.all(np.diag(mag) > 0)
    assert np.all(mag[np.triu_indices(W, 1)] == 0.0), "a loss depends on a later frame"
    below = mag[np.tril_indices(W, -1)]
    write = np.asarray(jnp.sum(jnp.abs(jac_q), axis=(1, 2)))  # [W(loss)]: d loss_i / d WRITE queries
    assert write[0] == 0.0  # frame 0 reads an empty channel
    if mode == "stream":  # the memory written at frame i-1 (and, through the FIFO, earlier) is supervised
        assert np.all(below > 1e-6), mag
        assert np.all(write[1:] > 0.0), write
    else:
        assert np.all(below == 0.0), mag
        assert np.all(write == 0.0), write


def test_unrolled_frame_scan_matches_scan(mem_params, jacobians):
    """``scan_layers`` decides whether the frame scan is a loop or unrolled (for FLOP counting): same
    gradients either way (the jacobians fixture runs the tiny preset's setting)."""
    f = _losses_of(mem_params, CFG.replace(scan_layers=not CFG.scan_layers), JAC_FRAMES)
    gx, gq = jax.jit(jax.grad(lambda x, q: jnp.sum(f(x, q)), argnums=(0, 1)))(
        JAC_FRAMES["past_states"], mem_params["propagation"]["write"]["queries"])
    jac_x, jac_q = jacobians["stream"]
    np.testing.assert_allclose(gx, jac_x.sum(0), rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(gq, jac_q.sum(0), rtol=1e-4, atol=1e-6)


def test_stream_step_loop_equals_scan(mem_params):
    valid = np.ones((B, W), bool)
    valid[1, 1] = False      # a padding frame in the middle of one sequence: not pushed
    valid[:, W - 1] = False  # an all-padding frame: loss 0
    frames = make_frames(jax.random.key(6), valid)
    rng = jax.random.key(7)
    ch_scan, out_scan = jax.jit(lambda p, f, r: scan_frames(p, CFG, empty_channel(CFG, B), f, FRAME_FN, r))(
        mem_params, frames, rng)
    step = jax.jit(lambda p, ch, f, r: stream_step(p, CFG, ch, f, FRAME_FN, r))
    ch, keys, losses, preds = empty_channel(CFG, B), jax.random.split(rng, W), [], []
    for w in range(W):
        ch, out = step(mem_params, ch, {k: v[:, w] for k, v in frames.items()}, keys[w])
        losses.append(out["loss"] if valid[:, w].any() else 0.0)
        preds.append(out["pred"])
    np.testing.assert_allclose(out_scan["loss"], np.array(losses), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out_scan["pred"], np.stack(preds), rtol=1e-5, atol=1e-5)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5), ch_scan, ch)
    assert out_scan["loss"][W - 1] == 0.0 and "hidden" not in out_scan
    assert out_scan["frame_valid"].shape == (W, B)
    # batch element 1 skipped frame 1 and frames 3 is padding: its channel holds frames 0 and 2
    np.testing.assert_allclose(ch.time[1], frames["time"][1, jnp.array([0, 2])])
    np.testing.assert_allclose(ch.time[0], frames["time"][0, jnp.array([1, 2])])
    # the memory changes the loss: the scanned loss differs from the no-memory ablation
    nm = with_mode("no_memory")
    ch_nm, out_nm = jax.jit(lambda p, f, r: scan_frames(p, nm, empty_channel(nm, B), f, FRAME_FN, r))(
        mem_params, frames, rng)
    assert float(jnp.abs(out_nm["loss"][1:W - 1] - out_scan["loss"][1:W - 1]).max()) > 0
    np.testing.assert_allclose(out_nm["loss"][0], out_scan["loss"][0], rtol=1e-6)  # both read an empty channel
    assert not ch_nm.valid.any()  # no_memory never writes


def test_single_frame_mode_has_no_memory_tokens(mem_params):
    frames = make_frames(jax.random.key(9))
    rng = jax.random.key(10)
    seen = []

    def spy(memory, frame, key):
        seen.append(memory.shape)
        return FRAME_FN(memory, frame, key)

    sf = with_mode("single_frame")
    ch_sf, out_sf = jax.jit(lambda p, f, r: scan_frames(p, sf, empty_channel(sf, B), f, spy, r))(
        mem_params, frames, rng)
    assert seen == [(B, 0, H)] and not ch_sf.valid.any()  # no memory tokens; traced once under vmap
    keys = jax.random.split(rng, W)
    ref = jax.jit(FRAME_FN)
    for w in range(W):  # every frame is an independent sample
        loss = ref(jnp.zeros((B, 0, H)), {k: v[:, w] for k, v in frames.items()}, keys[w])["loss"]
        np.testing.assert_allclose(out_sf["loss"][w], loss, rtol=1e-5)


def test_bad_inputs_name_the_field(mem_params):
    frames = make_frames(jax.random.key(11))
    with pytest.raises(ValueError, match="'time'"):
        scan_frames(mem_params, CFG, empty_channel(CFG, B), {**frames, "time": frames["time"][:, :2]}, FRAME_FN)
    with pytest.raises(KeyError, match="'pose'"):
        stream_step(mem_params, CFG, empty_channel(CFG, B), {"valid": jnp.ones(B, bool)}, FRAME_FN)
    with pytest.raises(ValueError, match="'hidden'"):
        jax.eval_shape(lambda: stream_step(mem_params, CFG, empty_channel(CFG, B),
                                           {k: v[:, 0] for k, v in frames.items()},
                                           lambda m, f, r: {"loss": jnp.zeros(())}))
    with pytest.raises(ConfigError, match="memory.pos_scale"):
        MemoryConfig(pos_scale=0.0).validate(64)


def test_params_carry_logical_axes():
    boxed = jax.eval_shape(lambda k: init_memory(k, CFG), jax.random.key(0))
    values, axes = nn.unbox(boxed)
    names = {n for ax in jax.tree.leaves(axes, is_leaf=lambda x: isinstance(x, tuple)) for n in ax}
    assert names <= {"embed", "mlp", "heads", "memory_tokens", "norm", None}, names
    assert values["propagation"]["read"]["queries"].shape == (NM, H)
    assert len(values["propagation"]["layers"]) == CFG.memory.num_layers


def make_model_window(cfg, b, w, seed=0):
    """A window of W frames in the SAMPLE_FIELDS layout the model's frame_loss reads ([B, W, ...])."""
    rng = np.random.default_rng(seed)
    tk = cfg.tokens
    h, wd = tk.image_size
    ans = rng.integers(10, 100, (b, w, tk.answer_len)).astype(np.int32)
    ans[..., 0] = tk.answer_start_id
    ans[..., 1] = tk.intent_token_ids[0]
    yaw = np.cumsum(rng.uniform(-0.2, 0.2, (b, w)), 1)
    return dict(
        images=rng.integers(0, 255, (b, w, tk.num_views, h, wd, 3), dtype=np.uint8),
        past_states=rng.normal(size=(b, w, 16, 6)).astype(np.float32),
        question_ids=rng.integers(10, 100, (b, w, tk.question_len)).astype(np.int32),
        question_mask=np.ones((b, w, tk.question_len), bool),
        answer_ids=ans, answer_mask=np.ones((b, w, tk.answer_len), bool),
        future_xy=np.cumsum(rng.normal(size=(b, w, 20, 2)), 2).astype(np.float32),
        intent=np.ones((b, w), np.int32), has_future=np.ones((b, w), bool),
        pose=np.stack([np.cumsum(rng.uniform(0, 3, (b, w)), 1), rng.normal(size=(b, w)), yaw], -1).astype(np.float32),
        time=np.cumsum(rng.uniform(0.2, 0.6, (b, w)), 1).astype(np.float32),
        valid=np.ones((b, w), bool))


@pytest.mark.slow
def test_tiny_model_trains_memory_through_the_scan():
    """Integration with mindvla_jax.model.model.frame_loss: every memory parameter is trained by the scanned
    sequence loss, and the no_memory / single_frame ablations trace with the same model."""
    from mindvla_jax import streaming

    params, _ = streaming.init_params(jax.random.key(0), CFG)
    frames = {k: jnp.asarray(v) for k, v in make_model_window(CFG, B, 3).items()}

    def loss(p, cfg):
        _, out = scan_frames(p["memory"], cfg, empty_channel(cfg, B), frames,
                             streaming.training_frame_fn(p, cfg, "vqa_first"), jax.random.key(1))
        return sequence_loss(out), out

    (total, out), grads = jax.jit(jax.value_and_grad(lambda p: loss(p, CFG), has_aux=True))(params)
    assert out["loss"].shape == (3,) and bool(jnp.isfinite(total))
    dead = [jax.tree_util.keystr(path) for path, g in jax.tree_util.tree_leaves_with_path(grads["memory"])
            if not np.any(np.asarray(g))]
    assert not dead, f"no gradient reaches memory parameters {dead}"
    for mode in ("no_memory", "single_frame"):
        cfg = with_mode(mode)
        assert jax.eval_shape(lambda p: loss(p, cfg)[0], params).shape == ()
