"""GRPO on the Rater Feedback Score with Flow-GRPO SDE rollouts: the rollouts, the objective and the one pure
RL step (paper "RL Post-Training" and its appendix; DESIGN.md section 6).

One RL step, ``rl_step(state, batch, rng) -> (state, metrics)``, for a batch of B rated frames, each with
the memory channel it read when the SFT model streamed its sequence (:mod:`mindvla_jax.rl.frames`):

1. READ. Each frame's memory tokens are read from its stored channel with the policy's own parameters (the
   channel's *content* is held fixed: it is what the SFT model wrote over the frame's past; the read side
   and everything after it are the policy's).
2. Rollouts. Every frame is planned G times by the deployed sampler (:func:`mindvla_jax.model.sampling.sample`:
   prefix cache, the answer decoded in ``vqa_first``, the predicted intent, Intent-CFG with the model's
   guidance), with the Euler steps replaced by Flow-GRPO SDE steps (:mod:`mindvla_jax.rl.sde`). The path
   x_1, ..., x_0 and each step's log-probability are kept. The policy is the guided velocity when CFG is on.
3. Reward: the official per-frame RFS (:func:`mindvla_jax.metrics.rfs.rater_feedback_score`, traced) of each
   rollout's trajectory against the frame's rated trajectories; the only reward, as in the paper.
4. Advantages, per group of G: (r - mean) / (std + eps); a group whose rewards are all equal (std = 0) has
   advantage 0 exactly (counted as ``adv_zero_frac``).
5. Reference: the log-probability of every stored step under the frozen SFT parameters (``state["ref_params"]``).
6. Updates. The B frames are cut into ``minibatches`` slices (whole groups); each slice is one AdamW update
   of the clipped surrogate plus the KL term, in order, so the first slice is on-policy (ratio 1, and KL 0
   while the policy still equals the reference) and the later ones are off-policy by the earlier updates,
   which is where the PPO clip acts (Flow-GRPO makes two optimizer steps per sampling round the same way).
   Per step j of a rollout: ratio_j = exp(logp_j - logp_old_j), surrogate -min(ratio_j A, clip(ratio_j,
   1 - eps, 1 + eps) A), k3 KL exp(d_j) - d_j - 1 with d_j = logp_ref_j - logp_j; the loss is the mean over
   rollouts and steps of surrogate + beta KL. The stored answer and intent are given, not decoded again,
   when the log-probabilities are recomputed: the action's density is conditioned on the context the rollout
   saw.
7. Non-finite guard, as in SFT training (:mod:`mindvla_jax.train.step`): an update whose loss, gradient norm
   or update norm is not finite is not applied; with ``on_nonfinite="stop"`` every later update is frozen too.

Which parameters update is :attr:`mindvla_jax.train.config.RLConfig.trainable` (:func:`trainable_mask`).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import optax

from mindvla_jax.config import ModelConfig
from mindvla_jax.memory import MemoryChannel, mode_of, read_memory
from mindvla_jax.metrics.rfs import rater_feedback_score
from mindvla_jax.model import model as M
from mindvla_jax.model import sampling
from mindvla_jax.rl.sde import flow_sde_step, gaussian_log_prob, sde_mean_std
from mindvla_jax.sharding import use_mesh
from mindvla_jax.train.config import RLConfig

# What a rollout reads of a frame: the sampler's inputs (model.check_batch's fields, the labels the
# non-deployed intent sources read), the frame's place (memory read), its raters (reward) and its channel.
CHANNEL_KEYS = tuple(f"channel_{f}" for f in MemoryChannel._fields)
FRAME_KEYS = ("images", "past_states", "question_ids", "question_mask", "answer_ids", "answer_mask", "intent",
              "intent20", "future_xy", "pose", "time", "valid", "rater_xy", "rater_scores") + CHANNEL_KEYS
OPTIONAL_KEYS = ("intent20",)
# The action-side modules of params["action"] (the state encoder is not one: its tokens are in the prefix).
ACTION_HEAD_KEYS = ("action_in", "time_mlp", "intent_embed", "intent_proj", "action_out")


# ------------------------------------------------------------------------------------------- settings
def rollout_settings(cfg: ModelConfig, rcfg: RLConfig) -> dict:
    """The sampler settings of the rollouts: the deployed ones unless the RL config overrides them."""
    return {"ordering": rcfg.ordering, "intent_source": rcfg.intent_source,
            "cfg_scale": float(cfg.action.cfg_scale if rcfg.cfg_scale is None else rcfg.cfg_scale),
            "steps": int(rcfg.euler_steps or cfg.action.euler_steps),
            "answer": "given" if rcfg.ordering == "action_only" else "decode"}


# ------------------------------------------------------------------------------------ the SDE integrators
def _grid_t(i, dt, b: int):
    """t of Euler step i from 1 (the sampler's own grid, :func:`mindvla_jax.model.sampling._euler`)."""
    return jnp.full((b,), 1.0 - i * dt, jnp.float32)


def sde_rollout(steps: int, a: float, key):
    """A ``denoise`` hook for :func:`sampling.sample`: ``steps`` Flow-GRPO SDE steps from the sampler's noise,
    keeping the path ``path`` [K + 1, B, N, D] (x_1 first) and each step's ``log_prob`` [K, B]."""
    dt = 1.0 / steps

    def run(v_fn, noise):
        b = noise.shape[0]
        zs = jax.random.normal(key, (steps,) + noise.shape, jnp.float32)

        def body(x, inp):
            i, z = inp
            t = _grid_t(i, dt, b)
            o = flow_sde_step(x, v_fn(x, t), t, dt, a, z)
            return o["x_next"], (o["x_next"], o["log_prob"])

        x0, (xs, lps) = jax.lax.scan(body, noise, (jnp.arange(steps), zs))
        return x0, {"path": jnp.concatenate([noise[None], xs]), "log_prob": lps}

    return run


def sde_path_log_prob(path, a: float):
    """A ``denoise`` hook that scores a stored path [K + 1, B, N, D] under the sampler's policy: the log-prob
    [K, B] of each stored transition (the sampler's own noise is ignored)."""
    steps = path.shape[0] - 1
    dt = 1.0 / steps

    def run(v_fn, noise):
        b = path.shape[1]

        def body(carry, inp):
            i, x_t, x_s = inp
            t = _grid_t(i, dt, b)
            mean, std = sde_mean_std(x_t, v_fn(x_t, t), t, dt, a)
            return carry, gaussian_log_prob(x_s, mean, std)

        _, lps = jax.lax.scan(body, None, (jnp.arange(steps), path[:-1], path[1:]))
        return path[-1], {"log_prob": lps}

    return run


# --------------------------------------------------------------------------------------------- the policy
def memory_tokens(params, cfg: ModelConfig, frames: dict):
    """The memory tokens [B, N_m, H] each frame reads from its stored channel, with ``params``' read side
    (none in ``single_frame`` mode)."""
    b = frames["pose"].shape[0]
    if mode_of(cfg) == "single_frame":
        return jnp.zeros((b, 0, cfg.hidden), jnp.dtype(cfg.dtype))
    channel = MemoryChannel(*(frames[k] for k in CHANNEL_KEYS))
    return read_memory(params["memory"], cfg, channel, frames["pose"], frames["time"])


def _sampler_batch(frames: dict) -> dict:
    return {k: v for k, v in frames.items() if k not in CHANNEL_KEYS and k not in ("rater_xy", "rater_scores")}


def tile_groups(tree, g: int):
    """Every frame's rows repeated G times, frame-major (row f * G + j is rollout j of frame f)."""
    return jax.tree.map(lambda x: jnp.repeat(x, g, axis=0), tree)


def rollout(params, cfg: ModelConfig, rcfg: RLConfig, frames: dict, rng) -> dict:
    """G SDE rollouts of each of the B frames (module docstring, steps 1-3), without gradient. Returns, over
    the B G rows (frame-major): ``path`` [K + 1, BG, N, D], ``log_prob`` [K, BG], ``trajectory`` [BG, N, 2],
    ``intent`` [BG] (the embedding row that conditioned the action), the decoded ``answer_ids`` /
    ``answer_mask`` where the ordering has an answer, ``reward`` [BG] (frame RFS), ``in_trust_region`` [BG]."""
    s = rollout_settings(cfg, rcfg)
    k_sample, k_sde = jax.random.split(rng)
    mem = tile_groups(memory_tokens(params, cfg, frames), rcfg.group_size)
    tiled = tile_groups(frames, rcfg.group_size)
    out = sampling.sample(params, cfg, _sampler_batch(tiled), mem, k_sample, ordering=s["ordering"],
                          intent_source=s["intent_source"], cfg_scale=s["cfg_scale"], steps=s["steps"],
                          answer=s["answer"], denoise=sde_rollout(s["steps"], rcfg.noise_level, k_sde))
    roll = {"path": out["denoise"]["path"], "log_prob": out["denoise"]["log_prob"],
            "trajectory": out["trajectory"], "intent": out["intent"]}
    if "answer_ids" in out and s["answer"] == "decode":
        roll.update(answer_ids=out["answer_ids"], answer_mask=out["answer_mask"])
    speed = jnp.linalg.norm(tiled["past_states"][:, -1, 2:4].astype(jnp.float32), axis=-1)
    rfs = rater_feedback_score(out["trajectory"][:, None], jnp.ones((speed.shape[0], 1), jnp.float32),
                               tiled["rater_xy"].astype(jnp.float32), tiled["rater_scores"].astype(jnp.float32),
                               speed)
    roll["reward"] = rfs["rfs"]
    roll["in_trust_region"] = rfs["in_trust_region"][:, 0]
    roll["rated"] = rfs["valid"] & tiled["valid"].astype(bool)
    return jax.lax.stop_gradient(roll)


def path_log_probs(params, cfg: ModelConfig, rcfg: RLConfig, frames_tiled: dict, roll: dict):
    """Log-probabilities [K, R] of the stored rollouts ``roll`` (R rows) under ``params``: the same sampler
    pass as :func:`rollout`, with the rollout's answer and intent given instead of decoded."""
    s = rollout_settings(cfg, rcfg)
    batch = _sampler_batch(frames_tiled)
    answer = "given"
    if "answer_ids" in roll:
        batch = dict(batch, answer_ids=roll["answer_ids"], answer_mask=roll["answer_mask"])
    rows = None if s["intent_source"] == "none" else roll["intent"]
    out = sampling.sample(params, cfg, batch, memory_tokens(params, cfg, frames_tiled), jax.random.PRNGKey(0),
                          ordering=s["ordering"], intent_source=s["intent_source"], cfg_scale=s["cfg_scale"],
                          steps=s["steps"], answer=answer, intent_rows=rows,
                          denoise=sde_path_log_prob(roll["path"], rcfg.noise_level))
    return out["denoise"]["log_prob"]


# ------------------------------------------------------------------------------------------- objective
def group_advantages(reward, group_size: int, valid=None, eps: float = 1e-4):
    """Group-normalised advantages [B G] of rewards [B G] (frame-major groups) and, per group [B], whether its
    rewards are all equal (its advantages are then exactly 0). ``valid`` [B G]: rows without a rating get 0."""
    r = reward.reshape(-1, group_size)
    mean = r.mean(-1, keepdims=True)
    std = r.std(-1, keepdims=True)
    flat = std[:, 0] <= 1e-6
    adv = jnp.where(flat[:, None], 0.0, (r - mean) / (std + eps)).reshape(-1)
    if valid is not None:
        adv = jnp.where(valid, adv, 0.0)
    return adv, flat


def clipped_objective(log_prob, log_prob_old, advantage, clip_eps: float):
    """The PPO clipped surrogate to *minimise*, elementwise: -min(ratio A, clip(ratio, 1 - eps, 1 + eps) A),
    ratio = exp(log_prob - log_prob_old). Outside the clip range on the side the advantage favours, the
    clipped branch is the minimum and is constant in ``log_prob``: its gradient is 0 there."""
    ratio = jnp.exp(log_prob - log_prob_old)
    return -jnp.minimum(ratio * advantage, jnp.clip(ratio, 1.0 - clip_eps, 1.0 + clip_eps) * advantage), ratio


def k3_kl(log_prob, log_prob_ref):
    """The k3 estimator of KL(policy || reference): exp(d) - d - 1 with d = logp_ref - logp (>= 0, 0 iff d = 0)."""
    d = log_prob_ref - log_prob
    return jnp.exp(d) - d - 1.0


def grpo_loss(params, cfg: ModelConfig, rcfg: RLConfig, frames_tiled, roll, adv, logp_old, logp_ref):
    """The mean over rollouts and SDE steps of the clipped surrogate + beta k3 KL, and its parts."""
    logp = path_log_probs(params, cfg, rcfg, frames_tiled, roll)              # [K, R]
    surrogate, ratio = clipped_objective(logp, logp_old, adv[None], rcfg.clip_eps)
    kl = k3_kl(logp, logp_ref)
    loss = jnp.mean(surrogate + rcfg.kl_beta * kl)
    clipped = jnp.abs(ratio - 1.0) > rcfg.clip_eps
    return loss, {"policy_loss": jnp.mean(surrogate), "kl": jnp.mean(kl),
                  "clip_frac": jnp.mean(clipped.astype(jnp.float32)),
                  "ratio_dev": jnp.max(jnp.abs(ratio - 1.0)), "log_prob": jnp.mean(logp)}


# ------------------------------------------------------------------------------- parameters and optimiser
def trainable_mask(cfg: ModelConfig, rcfg: RLConfig, params) -> dict:
    """Which leaves RL updates (``rcfg.trainable``):

    * ``sft`` (default, the paper's): every leaf supervised training updates (:func:`M.trainable_mask`:
      all but the frozen ViT and the dataset statistics). The paper post-trains "the SFT checkpoint ...
      without architectural change" with a KL "against a snapshot of the SFT weights" and freezes nothing
      beyond what SFT freezes.
    * ``action_expert``: the MoT group that holds the action tokens (its projections, FFN and final norm
      over all layers) and the action head; the context group, vision and memory stay at SFT.
    * ``action_head``: only the action-side modules of ``params["action"]`` (action-in MLP, time MLP, intent
      table and projection, velocity head); the backbone and its prefix stay at SFT."""
    sft = M.trainable_mask(cfg, params)
    if rcfg.trainable == "sft":
        return sft
    name = lambda k: k.key if hasattr(k, "key") else str(k)  # noqa: E731
    group = f"group_{cfg.mot.group_of('A')}"
    if rcfg.trainable == "action_expert" and len(cfg.mot.groups) == 1:
        raise ValueError("RLConfig.trainable 'action_expert' needs a Mixture-of-Transformers model (a dense model "
                         "has no separate action group); use 'sft' or 'action_head'")

    def flag(path, t):
        keys = [name(k) for k in path]
        head = keys[0] == "action" and len(keys) > 1 and keys[1] in ACTION_HEAD_KEYS
        expert = (rcfg.trainable == "action_expert" and keys[0] == "text" and len(keys) > 2
                  and keys[1] in ("layers", "final_norm") and keys[2] == group)
        return bool(t) and (head or expert)

    return jax.tree_util.tree_map_with_path(flag, sft)


def make_optimizer(cfg: ModelConfig, rcfg: RLConfig, params_like) -> optax.GradientTransformation:
    """The paper's RL optimiser: global-norm clip (0.3), then AdamW at a constant lr (5e-7, betas 0.9 / 0.999,
    weight decay 0.1 on matrices and embeddings, as in SFT) on the trainable leaves; nothing, and no state, on
    the others."""
    adamw = optax.chain(optax.clip_by_global_norm(rcfg.clip_norm),
                        optax.adamw(rcfg.lr, b1=rcfg.b1, b2=rcfg.b2, eps=rcfg.eps, weight_decay=rcfg.weight_decay,
                                    mask=lambda p: jax.tree.map(lambda x: x.ndim >= 2, p)))
    labels = jax.tree.map(lambda t: "train" if t else "frozen", trainable_mask(cfg, rcfg, params_like))
    return optax.multi_transform({"train": adamw, "frozen": optax.set_to_zero()}, labels)


def init_state(cfg: ModelConfig, rcfg: RLConfig, sft_params, key) -> dict:
    """The RL state: the policy (``params``, starting at SFT), its optimizer state, the frozen SFT copy
    (``ref_params``, never updated), the step, the base rng and the non-finite counters (as in SFT)."""
    opt = make_optimizer(cfg, rcfg, sft_params)
    return {"step": jnp.zeros((), jnp.int32), "params": sft_params, "opt_state": opt.init(sft_params),
            "ref_params": jax.tree.map(jnp.copy, sft_params), "rng": key,
            "nonfinite": {"count": jnp.zeros((), jnp.int32), "first": jnp.full((), -1, jnp.int32)}}


# ------------------------------------------------------------------------------------------- the RL step
def make_rl_step(cfg: ModelConfig, rcfg: RLConfig, abstract_params, mesh=None):
    """Build the pure ``rl_step(state, batch, rng) -> (state, metrics)`` (module docstring). ``batch`` holds
    :data:`FRAME_KEYS` with a leading frame axis B (a multiple of ``rcfg.minibatches``)."""
    opt = make_optimizer(cfg, rcfg, abstract_params)
    mask = trainable_mask(cfg, rcfg, abstract_params)
    g, m = rcfg.group_size, rcfg.minibatches

    def policy(params):  # frozen leaves carry no gradient (and their backward pass is never built)
        return jax.tree.map(lambda p, t: p if t else jax.lax.stop_gradient(p), params, mask)

    grad_fn = jax.value_and_grad(lambda p, *a: grpo_loss(policy(p), cfg, rcfg, *a), has_aux=True)

    def rl_step(state, batch, rng):
        with use_mesh(mesh):
            b = batch["pose"].shape[0]
            if b % m:
                raise ValueError(f"rl_step: {b} frames do not split into {m} minibatches")
            roll = rollout(state["params"], cfg, rcfg, batch, rng)
            adv, flat = group_advantages(roll["reward"], g, roll["rated"], rcfg.adv_eps)
            tiled = tile_groups(batch, g)
            logp_ref = jax.lax.stop_gradient(path_log_probs(state["ref_params"], cfg, rcfg, tiled, roll))
            rows = b * g // m

            def cut(x, axis=0):  # [.., BG, ..] -> [m, .., BG / m, ..]: minibatch j = frames [j B/m, (j+1) B/m)
                x = jnp.moveaxis(x, axis, 0)
                return jnp.moveaxis(x.reshape((m, rows) + x.shape[1:]), 1, axis + 1)

            per_row = {k: v for k, v in roll.items() if k not in ("path", "log_prob")}
            mb = {"frames": jax.tree.map(cut, tiled), "roll": jax.tree.map(cut, per_row),
                  "path": cut(roll["path"], 1), "adv": cut(adv), "old": cut(roll["log_prob"], 1),
                  "ref": cut(logp_ref, 1)}

            def update(carry, x):
                params, opt_state, nonfinite, step = carry
                r = dict(x["roll"], path=x["path"])
                (loss, aux), grads = grad_fn(params, x["frames"], r, x["adv"], x["old"], x["ref"])
                updates, new_opt = opt.update(grads, opt_state, params)
                grad_norm = optax.tree.norm(jax.tree.map(lambda gr, t: gr if t else jnp.zeros_like(gr), grads, mask))
                update_norm = optax.tree.norm(updates)
                finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & jnp.isfinite(update_norm)
                apply = finite & (nonfinite["count"] == 0) if rcfg.on_nonfinite == "stop" else finite
                keep = lambda new, old: jax.tree.map(lambda u, v: jnp.where(apply, u, v), new, old)  # noqa: E731
                params = keep(optax.apply_updates(params, updates), params)
                opt_state = keep(new_opt, opt_state)
                nonfinite = {"count": nonfinite["count"] + (~finite).astype(jnp.int32),
                             "first": jnp.where((nonfinite["first"] < 0) & ~finite, step + 1, nonfinite["first"])}
                out = dict(aux, loss=loss, grad_norm=grad_norm, update_norm=update_norm,
                           update_applied=apply.astype(jnp.float32))
                return (params, opt_state, nonfinite, step), out

            carry = (state["params"], state["opt_state"], state["nonfinite"], state["step"])
            (params, opt_state, nonfinite, _), per = jax.lax.scan(update, carry, mb)
            reward = roll["reward"]
            metrics = {k: jnp.mean(v) for k, v in per.items() if k not in ("ratio_dev", "update_applied")}
            metrics.update({
                "ratio_dev": jnp.max(per["ratio_dev"]), "update_applied": jnp.min(per["update_applied"]),
                "first_update/kl": per["kl"][0], "first_update/ratio_dev": per["ratio_dev"][0],
                "reward_mean": jnp.mean(reward), "reward_std": jnp.std(reward),
                "reward_group_std": jnp.mean(reward.reshape(-1, g).std(-1)),
                "trust_region": jnp.mean(roll["in_trust_region"].astype(jnp.float32)),
                "adv_zero_frac": jnp.mean(flat.astype(jnp.float32)),
                "rated_frac": jnp.mean(roll["rated"].astype(jnp.float32)),
                "lr": jnp.asarray(rcfg.lr, jnp.float32), "nonfinite_steps": nonfinite["count"]})
            new_state = {"step": state["step"] + 1, "params": params, "opt_state": opt_state,
                         "ref_params": state["ref_params"], "rng": state["rng"], "nonfinite": nonfinite}
        return new_state, metrics

    return rl_step


def check_frames(batch: dict, cfg: ModelConfig) -> None:
    """The RL step's contract on the host: every field of :data:`FRAME_KEYS`, one frame axis, named on error."""
    missing = [k for k in FRAME_KEYS if k not in batch and k not in OPTIONAL_KEYS]
    if missing:
        raise ValueError(f"RL frames lack field(s) {missing} (have {sorted(batch)})")
    b = np.shape(batch["pose"])[0]
    want = {"rater_xy": (b, None, cfg.action.horizon, 2), "rater_scores": (b, None), "pose": (b, 3), "time": (b,)}
    for k, shape in want.items():
        got = np.shape(batch[k])
        if len(got) != len(shape) or any(w is not None and w != s for w, s in zip(shape, got)):
            raise ValueError(f"RL frames field {k!r} has shape {got}, expected {shape} (None: any)")
    M.check_batch(cfg, _sampler_batch(dict(batch)))
