"""RL post-training (mindvla_jax.rl): the Flow-GRPO SDE step against Euler and an independent Gaussian density,
the clipped objective's gradient, the first update (KL 0, ratio 1), learning on a fixed batch, reproducible
rollouts, and exact resume through ``train_rl``'s checkpoints (which ``mindvla eval`` reads).

One RL step program is compiled for the whole file (the tiny model, the ``tiny-rl`` preset: 4 frames x 8
rollouts, two updates per round, lr 1e-3 instead of the paper's 5e-7 so that a few steps move a random tiny
model measurably) and shared by every step-level test and by ``train_rl`` (its setup is cached per
configuration). That compile is most of the file's time, so the four step-level tests are marked slow."""

from __future__ import annotations

import functools
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from mindvla_jax.config import get_model_config
from mindvla_jax.config import to_dict as model_to_dict
from mindvla_jax.memory import empty_channel
from mindvla_jax.rl import flow_sde_step, grpo
from mindvla_jax.train import state as S
from mindvla_jax.train.config import get_rl_config, get_train_config, to_dict

CFG = get_model_config("tiny")
RCFG = get_rl_config("tiny-rl")


# ----------------------------------------------------------------------------------------------- the SDE
def _sde_inputs(b=5, n=20, d=6, seed=0):
    r = np.random.default_rng(seed)
    x, v, z = (r.normal(size=(b, n, d)).astype(np.float32) for _ in range(3))
    t = np.asarray([1.0, 0.75, 0.5, 0.25, 0.1], np.float32)[:b]
    return x, v, z, t


def test_sde_step_becomes_the_euler_step_as_the_noise_vanishes():
    x, v, z, t = _sde_inputs()
    dt = 0.25
    euler = x - dt * v
    for a in (1e-3, 1e-5, 1e-7):
        o = flow_sde_step(x, v, t, dt, a, z)
        err = float(np.abs(np.asarray(o["x_next"]) - euler).max())
        assert err < 50 * a + 1e-6, (a, err)   # the drift correction is O(a^2), the noise O(a)
    o = flow_sde_step(x, v, t, dt, 0.7, z)     # and with noise it is not the Euler step
    assert float(np.abs(np.asarray(o["x_next"]) - euler).max()) > 0.1


def _numpy_sde(x, v, z, t, dt, a):
    """DESIGN.md section 6 written out in float64, the density from scipy."""
    x, v, z = (np.asarray(u, np.float64) for u in (x, v, z))
    t = np.asarray(t, np.float64)[:, None, None]
    denom = np.where(t == 1.0, 1.0 - dt, t)          # at t = 1 the next grid time
    sigma = a * np.sqrt(t / (1.0 - denom))
    mean = x - dt * (v + sigma ** 2 / (2 * t) * (x + (1 - t) * v))
    std = sigma * np.sqrt(dt)
    x_next = mean + std * z
    return x_next, norm.logpdf(x_next, loc=mean, scale=np.broadcast_to(std, x.shape)).sum(axis=(1, 2)), std


@pytest.mark.parametrize("dt", [0.5, 0.1])
def test_log_prob_is_the_gaussian_density_including_t_equal_one(dt):
    x, v, z, t = _sde_inputs()
    o = flow_sde_step(x, v, t, dt, 0.7, z)
    x_next, logp, std = _numpy_sde(x, v, z, t, dt, 0.7)
    np.testing.assert_allclose(np.asarray(o["x_next"]), x_next, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(o["log_prob"]), logp, rtol=1e-5)
    assert o["log_prob"].shape == (5,) and np.all(np.isfinite(np.asarray(o["log_prob"])))
    # the t = 1 rule: sigma_1 = a sqrt(1 / dt), so the step's std is a itself (finite, not 1 / 0)
    assert float(o["std"][0, 0, 0]) == pytest.approx(0.7, rel=1e-6) == float(std[0, 0, 0])
    # and the density of a point that is not the sample is lower than at the mean
    far = grpo.gaussian_log_prob(np.asarray(o["mean"]) + 1.0, o["mean"], o["std"])
    assert np.all(np.asarray(far) < np.asarray(grpo.gaussian_log_prob(o["mean"], o["mean"], o["std"])))


def test_sde_step_names_a_wrong_shape():
    x, v, z, t = _sde_inputs()
    with pytest.raises(ValueError, match="x_t and v must both be"):
        flow_sde_step(x, v[:, :3], t, 0.5, 0.7, z)
    with pytest.raises(ValueError, match="z must be"):
        flow_sde_step(x, v, t, 0.5, 0.7, z[:2])


# ------------------------------------------------------------------------------------------- objective
def test_clipped_objective_gradient_vanishes_outside_the_clip_range():
    def grad(ratio, adv):
        f = lambda lp: grpo.clipped_objective(lp, 0.0, adv, 0.2)[0]  # noqa: E731
        return float(jax.grad(f)(jnp.log(ratio)))

    # outside the range on the side the advantage favours: constant, no gradient
    assert grad(1.3, 1.0) == 0.0 and grad(0.7, -1.0) == 0.0
    # inside the range, and outside on the other side: the unclipped gradient -A * ratio
    assert grad(1.1, 1.0) == pytest.approx(-1.1) and grad(0.7, 1.0) == pytest.approx(-0.7)
    assert grad(1.1, -2.0) == pytest.approx(2.2) and grad(1.3, -1.0) == pytest.approx(1.3)


def test_group_advantages_normalise_each_group_and_zero_a_flat_one():
    r = jnp.asarray([1.0, 2.0, 3.0, 6.0, 4.0, 4.0, 4.0, 4.0])
    adv, flat = grpo.group_advantages(r, 4)
    a = np.asarray(adv).reshape(2, 4)
    np.testing.assert_allclose(a[0].mean(), 0.0, atol=1e-6)
    np.testing.assert_allclose(a[0].std(), 1.0, rtol=1e-3)
    assert np.all(a[1] == 0.0) and np.asarray(flat).tolist() == [False, True]
    kl = grpo.k3_kl(jnp.asarray([0.0, 0.0, 0.0]), jnp.asarray([0.0, 0.5, -0.5]))
    np.testing.assert_allclose(np.asarray(kl), [0.0, np.exp(0.5) - 1.5, np.exp(-0.5) - 0.5], rtol=1e-6)


# ------------------------------------------------------------------------------------------ the RL step
def _frames(b: int = 4, seed: int = 0, nan: bool = False) -> dict:
    """B frames for the tiny model: driving straight at 5 m/s, two raters curving gently left (so the
    untrained policy scores low and the reward has room), one channel entry of random memory."""
    r = np.random.default_rng(seed)
    tk = CFG.tokens
    h, w = tk.image_size
    past = np.zeros((b, 16, 6), np.float32)
    past[:, :, 0], past[:, :, 2] = (np.arange(16) - 15) * 1.25, 5.0
    if nan:
        past[:] = np.nan
    k = np.arange(1, 21)
    raters = np.stack([np.stack([1.25 * k, 0.04 * k ** 1.5], -1), np.stack([1.15 * k, 0.03 * k ** 1.5], -1),
                       np.zeros((20, 2))]).astype(np.float32)
    ch = empty_channel(CFG, b)
    channel = {f"channel_{f}": np.array(getattr(ch, f)) for f in ch._fields}
    channel["channel_tokens"][:, -1] = r.normal(size=channel["channel_tokens"].shape[2:])
    channel["channel_valid"][:, -1] = True
    channel["channel_time"][:, -1] = -1.0
    return {"images": r.integers(0, 255, (b, tk.num_views, h, w, 3), dtype=np.uint8), "past_states": past,
            "question_ids": r.integers(30, 100, (b, tk.question_len)).astype(np.int32),
            "question_mask": np.ones((b, tk.question_len), bool),
            "answer_ids": r.integers(30, 100, (b, tk.answer_len)).astype(np.int32),
            "answer_mask": np.ones((b, tk.answer_len), bool), "intent": np.ones(b, np.int32),
            "intent20": np.full(b, -1, np.int32), "future_xy": np.repeat(raters[:1], b, 0),
            "pose": np.zeros((b, 3), np.float32), "time": np.zeros(b, np.float32), "valid": np.ones(b, bool),
            "rater_xy": np.repeat(raters[None], b, 0),
            "rater_scores": np.tile([10.0, 6.0, -1.0], (b, 1)).astype(np.float32),
            **channel}


@functools.lru_cache(maxsize=None)
def _sft_params():
    """Random tiny parameters whose statistics put plans around a straight 5 m/s drive (a 'trained' scale)."""
    params, _ = S.init_params(jax.random.PRNGKey(0), CFG)
    params["action_stats"] = {"mean": jnp.asarray([1.25, 0, 5, 0, 0, 0], jnp.float32),
                              "std": jnp.asarray([0.3, 0.3, 1, 1, 1, 1], jnp.float32)}
    return params


@functools.lru_cache(maxsize=None)
def _step():
    """The ahead-of-time compiled RL step that train_rl runs (one compile for the file)."""
    from mindvla_jax.rl.trainer import compile_step, resolve_mesh

    mesh = resolve_mesh("fsdp=1", jax.devices()[:1])
    compiled, _, shardings = compile_step(CFG, RCFG, mesh, _sft_params(), _frames())
    return mesh, shardings, compiled


def _state():
    _, shardings, _ = _step()
    init = jax.jit(lambda p, k: grpo.init_state(CFG, RCFG, p, k), out_shardings=shardings)
    return init(_sft_params(), jax.random.PRNGKey(1))


def _run(state, frames, key):
    """One RL step on copies (the step donates its state)."""
    from mindvla_jax.rl.trainer import batch_sharding

    mesh, _, step = _step()
    batch = {k: jax.device_put(v, batch_sharding(mesh)) for k, v in frames.items()}
    return step(jax.tree.map(jnp.copy, state), batch, np.asarray(jax.random.PRNGKey(key)))


@pytest.mark.slow  # the first of these pays the one RL-step compile (~30-75 s on 2 shared CPUs)
def test_first_update_has_kl_zero_and_ratio_one_and_fixed_seed_rollouts_repeat():
    frames = _frames()
    grpo.check_frames(frames, CFG)
    state = _state()
    _, m = _run(state, frames, 7)
    assert float(m["first_update/kl"]) == pytest.approx(0.0, abs=1e-6)
    assert float(m["first_update/ratio_dev"]) < 1e-4          # rollout and re-scored log-probs agree
    assert float(m["update_applied"]) == 1.0 and 0 < float(m["reward_std"])
    # the second update is off-policy: its ratio moved (and the KL with it)
    assert float(m["ratio_dev"]) > 1e-3 and float(m["kl"]) > 0
    _, again = _run(state, frames, 7)
    _, other = _run(state, frames, 8)
    for k in ("reward_mean", "reward_std", "loss", "kl", "log_prob"):
        assert float(again[k]) == float(m[k]), k
    assert float(other["reward_mean"]) != float(m["reward_mean"])


@pytest.mark.slow  # the first of these pays the one RL-step compile (~30-75 s on 2 shared CPUs)
def test_a_few_rl_steps_raise_the_mean_reward_of_a_fixed_batch():
    frames = _frames()
    probe = (101, 102, 103, 104)   # the same rollout noise before and after: a paired measurement

    def reward(state):
        return np.mean([float(_run(state, frames, k)[1]["reward_mean"]) for k in probe])

    state = _state()
    before = reward(state)
    for i in range(8):
        state, m = _run(state, frames, 10 + i)
    after = reward(state)
    assert after > before + 0.8, (before, after)
    assert float(m["kl"]) > 0 and int(m["nonfinite_steps"]) == 0


def _pool(tmp_path, nan=False):
    from mindvla_jax.rl.trainer import FramePool

    return FramePool(_frames(8, seed=3, nan=nan), RCFG.frames_per_step, seed=0)


def _assets():
    tcfg = get_train_config("tiny")
    return {"config.json": {"model": model_to_dict(CFG), "train": to_dict(tcfg), "rl": {"name": RCFG.name}},
            "action_stats.json": {k: [float(x) for x in v] for k, v in _sft_params()["action_stats"].items()}}


@pytest.mark.slow  # the first of these pays the one RL-step compile (~30-75 s on 2 shared CPUs)
def test_resume_repeats_the_next_losses_and_eval_reads_the_work_directory(tmp_path):
    from mindvla_jax.rl.trainer import train_rl
    from mindvla_jax.train.checkpoint import load_for_eval
    from mindvla_jax.train.logging import read_jsonl

    mesh, _, _ = _step()
    kw = dict(assets=_assets(), devices=jax.devices()[:1], mesh_spec="fsdp=1", progress=False)
    straight = train_rl(RCFG, CFG, _sft_params(), _pool(tmp_path), tmp_path / "a", **kw)
    assert straight["step"] == RCFG.steps
    first = train_rl(RCFG, CFG, _sft_params(), _pool(tmp_path), tmp_path / "b", stop_after=1, **kw)
    assert first["stopped"] == "stop_after" and first["step"] == 1
    train_rl(RCFG, CFG, _sft_params(), _pool(tmp_path), tmp_path / "b", **kw)
    a, b = read_jsonl(tmp_path / "a" / "metrics.jsonl"), read_jsonl(tmp_path / "b" / "metrics.jsonl")
    assert [r["step"] for r in b] == [1, 2, 3]
    for ra, rb in zip(a[1:], b[1:]):
        for k in ("loss", "reward_mean", "kl", "clip_frac", "grad_norm"):
            assert rb[k] == pytest.approx(ra[k], rel=1e-6, abs=1e-9), (ra["step"], k)
    assert {"reward_std", "trust_region", "adv_zero_frac", "clip_frac", "kl"} <= set(a[0])
    # the layout mindvla eval reads: the policy under params, the configs beside it
    loaded = load_for_eval(tmp_path / "a")
    assert loaded.step == RCFG.steps and loaded.model_cfg == CFG
    assert any(float(jnp.abs(x - y).max()) > 0 for x, y in zip(jax.tree.leaves(loaded.params["text"]),
                                                                  jax.tree.leaves(_sft_params()["text"])))
    assert json.loads((tmp_path / "a" / "rl_summary.json").read_text())["frames"] == 8


@pytest.mark.slow  # the first of these pays the one RL-step compile (~30-75 s on 2 shared CPUs)
def test_a_non_finite_loss_stops_the_run_with_a_message(tmp_path):
    from mindvla_jax.rl.trainer import train_rl
    from mindvla_jax.train.trainer import NonFiniteLossError

    with pytest.raises(NonFiniteLossError, match="RL step 1: the GRPO loss"):
        train_rl(RCFG, CFG, _sft_params(), _pool(tmp_path, nan=True), tmp_path / "nan", assets=_assets(),
                 devices=jax.devices()[:1], mesh_spec="fsdp=1", progress=False)
    assert not (tmp_path / "nan" / "checkpoints" / "1").exists()


def test_trainable_choices_and_bad_rl_fields():
    from mindvla_jax.config import ConfigError

    p = _sft_params()
    for choice, want in (("sft", {"text", "vision", "action", "memory"}), ("action_expert", {"text", "action"}),
                         ("action_head", {"action"})):
        mask = grpo.trainable_mask(CFG, get_rl_config("tiny-rl", trainable=choice), p)
        on = {jax.tree_util.keystr(path[:1])[2:-2] for path, t in jax.tree_util.tree_leaves_with_path(mask) if t}
        assert on == want, choice
    head = grpo.trainable_mask(CFG, get_rl_config("tiny-rl", trainable="action_head"), p)
    assert not head["action"]["state_encoder"]["position"]["layer_0"]["kernel"]
    assert not any(jax.tree.leaves(head["action_stats"]))
    expert = grpo.trainable_mask(CFG, get_rl_config("tiny-rl", trainable="action_expert"), p)
    assert all(jax.tree.leaves(expert["text"]["layers"]["group_1"]))
    assert not any(jax.tree.leaves(expert["text"]["layers"]["group_0"]))
    with pytest.raises(ConfigError, match="trainable"):
        get_rl_config("rl", trainable="everything")
    with pytest.raises(ConfigError, match="minibatches"):
        get_rl_config("rl", frames_per_step=7)
    with pytest.raises(ConfigError, match="intent_source"):
        get_rl_config("rl", ordering="action_only")


def test_mindvla_config_prints_every_rl_preset(capsys):
    from mindvla_jax.commands.config import cli
    from mindvla_jax.train.config import RL_PRESETS, rl_from_dict

    for name in sorted(RL_PRESETS):
        assert cli([name]) == 0
        assert rl_from_dict(json.loads(capsys.readouterr().out)["rl"]) == get_rl_config(name)
    assert get_rl_config("rl").lr == 5e-7 and get_rl_config("rl").kl_beta == 0.008   # the paper's recipe
