"""Ego-state encoder, the flow-matching action head and Intent-CFG conditioning (paper: "Joint AR + Flow
Matching", "Language-to-Action Bridge via Intent-CFG"; DESIGN.md section 1).

Action representation (20 x 6 at 4 Hz): per-step position displacements (the delta channel), then absolute
velocity and acceleration (the paper's "auxiliary absolute channels"). Velocities are the logged future
velocities where a frame has them, otherwise central differences of the positions at 4 Hz; accelerations
are central differences of the velocities, anchored on the current velocity (:func:`action_targets`,
docs/training.md "Action targets"). All six channels are normalised with
dataset statistics (``params["action_stats"]``, saved with every checkpoint and never trained).

Flow matching (t = 1 is noise): x_t = t * eps + (1 - t) * x0, target u = eps - x0, t ~ Beta(1.5, 1).
Inference integrates dx/dt = v from t = 1 to t = 0 with Euler steps.

Intent conditioning: one embedding table serves both intent vocabularies (mindvla_jax.intents):

    rows [0, 3)      WOD-E2E classes straight, left, right               (:func:`wod_rows`)
    rows [3, 23)     MindLabel classes cruising .. reversing             (:func:`mindlabel_rows`)
    row  23          unconditional                                       (:func:`uncond_row`)

(3 = ``action.num_intents``, 20 = ``action.mindlabel_intents``; with ``mindlabel_intents = 0`` the table is the
former 3 + 1 rows.) The selected row is projected and added to the sinusoidal time embedding, which the
action-in MLP fuses with the noisy action. Training (:func:`training_rows`) conditions a sample on its WOD row,
or with p = ``action.mindlabel_prob`` on its MindLabel row where it has a MindLabel label, then drops it to the
unconditional row with p = 0.15 (the paper's intent dropout). In ``action_first`` the action is always
unconditional (:func:`conditioning_rows`): the answer reads the action tokens there, and an intent embedded in
them would hand the answer its own intent label.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mindvla_jax import nn
from mindvla_jax.config import ModelConfig
from mindvla_jax.intents import mindlabel_from_trajectory

STATE_HZ = 4.0
# Fixed scales that bring raw ego states to O(1) before the state MLPs (metres, m/s, m/s^2).
STATE_SCALE = np.array([20.0, 20.0, 10.0, 10.0, 3.0, 3.0], np.float32)


def init_action_modules(key, cfg: ModelConfig) -> nn.Params:
    h = cfg.hidden
    a = cfg.action
    hid = a.head_hidden or h
    k = nn.keys(key, 8)
    return {
        # Three MLPs over the 16 past states: position, velocity, acceleration -> one token each.
        "state_encoder": {name: nn.init_mlp(k[i], (2 * a.num_past, h, h), ("state", "mlp", "embed"))
                          for i, name in enumerate(("position", "velocity", "acceleration"))},
        "action_in": nn.init_dense(k[3], a.dim, h, ("action", "embed"), bias=True),
        "time_mlp": nn.init_mlp(k[4], (2 * h, h, h), ("mlp", "mlp", "embed")),
        "intent_embed": nn.param(k[5], (num_rows(cfg), h), ("intent", "embed")),
        "intent_proj": nn.init_dense(k[6], h, h, ("mlp", "embed"), bias=True),
        **({"prototype_in": nn.init_dense(jax.random.fold_in(k[5], 1), a.horizon * a.dim, h, ("action", "embed"))}
           if a.intent_prototypes else {}),
        # The thin velocity head: 2-layer SiLU MLP.
        "action_out": nn.init_mlp(k[7], (h, hid, a.dim), ("embed", "mlp", "action")),
    }


def init_action_stats(dim: int = 6, cfg: ModelConfig | None = None) -> nn.Params:
    """Dataset statistics (never trained): the per-channel ``mean`` and ``std`` of the raw action and, with
    ``action.intent_prototypes``, the ``prototypes`` [rows, horizon * dim] of :func:`intent_prototypes`."""
    out = {"mean": nn.param(None, (dim,), ("action",), "zeros"), "std": nn.param(None, (dim,), ("action",), "ones")}
    if cfg is not None and cfg.action.intent_prototypes:
        out["prototypes"] = nn.param(None, (num_rows(cfg), cfg.action.horizon * dim), ("intent", None), "zeros")
    return out


def intent_prototypes(sums: np.ndarray, counts: np.ndarray, mean, std, shrink: float = 1.0) -> np.ndarray:
    """Class prototypes [rows, N * 6] from per-row sums of the raw action [rows, N, 6] and frame counts
    [rows]: the class mean, normalised with the dataset statistics, shrunk towards the dataset mean (0) by
    ``count / (count + shrink)`` so that a class seen once does not get a prototype as large as a common one.
    Rows without frames (and the unconditional row) get 0: no class information."""
    counts = np.asarray(counts, np.float64)
    raw = np.asarray(sums, np.float64) / np.maximum(counts, 1.0)[:, None, None]
    z = (raw - np.asarray(mean, np.float64)) / np.asarray(std, np.float64)
    z = z * (counts / (counts + shrink))[:, None, None]
    z[counts == 0] = 0.0
    return z.reshape(z.shape[0], -1).astype(np.float32)


# ------------------------------------------------------------------------------------------------ ego state
def encode_state(p: nn.Params, past_states):
    """past_states [B, 16, 6] (x, y, vx, vy, ax, ay) -> [B, 3, H] state tokens."""
    s = past_states.astype(jnp.float32) / jnp.asarray(STATE_SCALE)
    b = s.shape[0]
    toks = [nn.mlp(p["state_encoder"][name], s[:, :, 2 * i:2 * i + 2].reshape(b, -1))
            for i, name in enumerate(("position", "velocity", "acceleration"))]
    return jnp.stack(toks, axis=1)


# -------------------------------------------------------------------------------------- action representation
def _central(x, x0):
    """d/dt of a 4 Hz sequence x [..., N, 2] (x_1 .. x_N) given x_0 [..., 1, 2] at t = 0: central differences
    (x_{k+1} - x_{k-1}) / 2dt for k < N, the second-order backward difference (3 x_N - 4 x_{N-1} + x_{N-2}) / 2dt
    at the last point. Exact for quadratics in t."""
    full = jnp.concatenate([x0, x], axis=-2)                     # x_0 .. x_N
    inner = (full[..., 2:, :] - full[..., :-2, :]) * (STATE_HZ / 2)
    last = (3 * full[..., -1:, :] - 4 * full[..., -2:-1, :] + full[..., -3:-2, :]) * (STATE_HZ / 2)
    return jnp.concatenate([inner, last], axis=-2)


def action_targets(future_xy, past_states, future_vel=None, has_future_vel=None):
    """Raw 20 x 6 action (dx, dy, vx, vy, ax, ay) of the 4 Hz future (dt = 0.25 s, p_k at t = k dt, p_0 = 0
    the origin, v_0 = the current velocity ``past_states[..., -1, 2:4]``):

    * delta  d_k = p_k - p_{k-1};
    * velocity: the logged ``future_vel`` [..., 20, 2] on samples with ``has_future_vel`` [...] (all samples
      if only ``future_vel`` is given), elsewhere v_k = (p_{k+1} - p_{k-1}) / 2dt for k = 1..19 and
      v_20 = (3 p_20 - 4 p_19 + p_18) / 2dt;
    * acceleration  a_k = (v_{k+1} - v_{k-1}) / 2dt for k = 1..19, a_20 = (3 v_20 - 4 v_19 + v_18) / 2dt.

    Why not v_k = d_k / dt (the backward difference): after per-channel normalisation that velocity is the
    delta channel again, so the velocity loss would carry no signal of its own. The central difference is the
    velocity at t_k itself (exact for constant acceleration), it mixes two displacements, and the acceleration
    built on it is exact for constant acceleration too.
    """
    p = future_xy.astype(jnp.float32)
    origin = jnp.zeros_like(p[..., :1, :])
    delta = p - jnp.concatenate([origin, p[..., :-1, :]], axis=-2)
    vel = _central(p, origin)
    if future_vel is not None:
        logged = jnp.asarray(future_vel, jnp.float32)
        if has_future_vel is None:
            vel = logged
        else:
            vel = jnp.where(jnp.asarray(has_future_vel, bool)[..., None, None], logged, vel)
    v0 = past_states[..., -1:, 2:4].astype(jnp.float32)
    acc = _central(vel, v0)
    return jnp.concatenate([delta, vel, acc], axis=-1)


def normalize(stats, a):
    return (a - jax.lax.stop_gradient(stats["mean"])) / jax.lax.stop_gradient(stats["std"])


def denormalize(stats, x):
    return x * stats["std"] + stats["mean"]


def trajectory(action):
    """Raw action [..., N, 6] -> positions [..., N, 2] by integrating the delta channel."""
    return jnp.cumsum(action[..., :2], axis=-2)


def sample_time(rng, shape, cfg: ModelConfig):
    a, b = cfg.action.time_beta
    return jax.random.beta(rng, a, b, shape).astype(jnp.float32)


def loss_weights(cfg: ModelConfig):
    wp, wv, wa = cfg.action.loss_weights
    return jnp.asarray([wp, wp, wv, wv, wa, wa], jnp.float32)


# -------------------------------------------------------------------------------------------- action tokens
VOCABULARY_NAMES = ("wod", "mindlabel")


def num_rows(cfg: ModelConfig) -> int:
    """Rows of the intent embedding: WOD classes, MindLabel classes, the unconditional row."""
    return cfg.action.num_intents + cfg.action.mindlabel_intents + 1


def uncond_row(cfg: ModelConfig) -> int:
    """The unconditional row (the last one)."""
    return cfg.action.num_intents + cfg.action.mindlabel_intents


def vocabulary_size(cfg: ModelConfig, vocabulary: str) -> int:
    """Number of classes of ``vocabulary`` in ``cfg``; a clear error for an unknown or absent one."""
    if vocabulary not in VOCABULARY_NAMES:
        raise ValueError(f"unknown intent vocabulary {vocabulary!r}; choose one of {VOCABULARY_NAMES}")
    n = cfg.action.num_intents if vocabulary == "wod" else cfg.action.mindlabel_intents
    if n == 0:
        raise ValueError(f"this config has no {vocabulary} intents (action.mindlabel_intents = 0)")
    return n


def class_rows(cfg: ModelConfig, vocabulary: str, cls):
    """Class indices ``cls`` [B] of ``vocabulary`` ('wod' or 'mindlabel') -> embedding rows [B]; an index
    outside the vocabulary (-1: unknown, no label) maps to the unconditional row."""
    n = vocabulary_size(cfg, vocabulary)
    cls = jnp.asarray(cls, jnp.int32)
    off = 0 if vocabulary == "wod" else cfg.action.num_intents
    return jnp.where((cls >= 0) & (cls < n), cls + off, uncond_row(cfg)).astype(jnp.int32)


def wod_rows(cfg: ModelConfig, intent):
    """WOD EgoIntent ids [B] (1 straight, 2 left, 3 right; 0 unknown) -> embedding rows [B] (unknown: the
    unconditional row)."""
    return class_rows(cfg, "wod", jnp.asarray(intent, jnp.int32) - 1)


def mindlabel_rows(cfg: ModelConfig, intent20):
    """MindLabel class indices [B] (-1 none) -> embedding rows [B] (none: the unconditional row)."""
    return class_rows(cfg, "mindlabel", intent20)


def intent_classes(cfg: ModelConfig, intent):
    """Batch WOD intent (EgoIntent 0..3) -> embedding rows in [0, num_intents) or the unconditional row. Kept
    for the callers that only know the WOD vocabulary; :func:`wod_rows`."""
    return wod_rows(cfg, intent)


def training_rows(cfg: ModelConfig, batch, keys, train: bool = True):
    """The embedding row each training sample is conditioned on [B]. ``keys`` [B, 2] are per-row keys.

    The WOD row of the sample's intent; with probability ``action.mindlabel_prob``, where the sample has a
    MindLabel label (``batch["intent20"] >= 0``), its MindLabel row instead, so the one action head learns
    both vocabularies; then, when training, intent dropout to the unconditional row with p =
    ``action.intent_dropout`` (the paper's 0.15). The no-intent baseline (``intent_conditioning=False``) is
    always unconditional. The three draws use independent folds of each row's key."""
    a = cfg.action
    rows = wod_rows(cfg, batch["intent"])
    if not a.intent_conditioning:
        return jnp.full_like(rows, uncond_row(cfg))
    if a.mindlabel_intents and a.mindlabel_prob > 0 and "intent20" in batch:
        ml = mindlabel_rows(cfg, batch["intent20"])
        pick = jax.vmap(lambda r: jax.random.bernoulli(jax.random.fold_in(r, 1), a.mindlabel_prob))(keys)
        rows = jnp.where(pick & (ml != uncond_row(cfg)), ml, rows)
    if train and a.intent_dropout > 0:
        drop = jax.vmap(lambda r: jax.random.bernoulli(jax.random.fold_in(r, 2), a.intent_dropout))(keys)
        rows = jnp.where(drop, uncond_row(cfg), rows)
    return rows


def conditioning_rows(cfg: ModelConfig, ordering: str, rows):
    """The rows the action tokens are actually built with under ``ordering``: ``action_first`` (and the
    no-intent baseline) are always unconditional. Why: in ``action_first`` the answer attends to the action
    tokens, so an intent embedded in them would be visible to the answer, whose first token *is* the intent:
    it could copy its label instead of predicting it. The answer comes after the action there, so at
    deployment no predicted intent exists before the action anyway. One function, used by training and by
    every sampler, so the two can never disagree."""
    if ordering == "action_first" or not cfg.action.intent_conditioning:
        return jnp.full_like(jnp.asarray(rows, jnp.int32), uncond_row(cfg))
    return jnp.asarray(rows, jnp.int32)


def intent_table(p: nn.Params, cfg: ModelConfig):
    """The intent embedding [rows, H] that conditions the action tokens. Plain: the learned table. With
    ``action.intent_prototypes`` each row adds ``prototype_in`` applied to its class prototype (``p`` carries
    the statistics' ``prototypes`` as ``intent_prototypes``, :func:`mindvla_jax.model.model.compute_params`).
    Why: the 20 MindLabel rows are trained on few frames each and, with the action also visible through
    vision and ego state, a free row has little reason to move; a row tied to what its class's trajectories
    look like starts apart from the others and shares one learned map with every class, so a rare class is
    placed by its prototype rather than by its handful of frames. The unconditional row's prototype is 0."""
    table = p["intent_embed"]
    if cfg.action.intent_prototypes:
        protos = p["intent_prototypes"].astype(table.dtype)
        table = table + nn.dense(p["prototype_in"], protos)
    return table


def embed_actions(p: nn.Params, cfg: ModelConfig, x_t, t, intent_cls):
    """Action tokens: x_t [B, N, 6] normalised noisy action, t [B], intent_cls [B] embedding rows
    (:func:`class_rows`; :func:`uncond_row` = unconditional)."""
    h = cfg.hidden
    dtype = x_t.dtype
    time_emb = nn.sinusoidal_embedding(t, h)  # [B, H]
    cond = time_emb + nn.dense(p["intent_proj"], jnp.take(intent_table(p, cfg), intent_cls, axis=0))
    a = nn.dense(p["action_in"], x_t)
    cond = jnp.broadcast_to(cond[:, None, :].astype(a.dtype), a.shape)
    return nn.mlp(p["time_mlp"], jnp.concatenate([a, cond], axis=-1)).astype(dtype)


def velocity(p: nn.Params, h_action):
    """Velocity field at the action slots: [B, N, H] -> [B, N, 6] (fp32)."""
    return nn.mlp(p["action_out"], h_action).astype(jnp.float32)


def trajectory_intent(future_xy, lateral_threshold: float = 4.0):
    """Trajectory-derived WOD intent class [B] from the future's geometry (the ``trajectory`` conditioning
    source): a final lateral offset beyond ``lateral_threshold`` metres is a turn (left positive y), else
    straight. Returns class indices of :data:`mindvla_jax.intents.WOD_INTENTS` (0 straight, 1 left,
    2 right), not WOD EgoIntent ids: rows come from :func:`class_rows` whatever the vocabulary size."""
    y = future_xy[..., -1, 1]
    return jnp.where(y > lateral_threshold, 1, jnp.where(y < -lateral_threshold, 2, 0)).astype(jnp.int32)


def trajectory_mindlabel(future_xy, past_states):
    """Trajectory-derived MindLabel class [B] of futures [B, 20, 2] (ego frame): the geometry labeller
    :func:`mindvla_jax.intents.mindlabel_from_trajectory`, at the current speed ``|v|`` of the last past
    state. A host callback, so it runs inside a jitted sampler (numpy rules, one labeller everywhere)."""
    v0 = jnp.linalg.norm(past_states[:, -1, 2:4].astype(jnp.float32), axis=-1)
    out = jax.ShapeDtypeStruct(future_xy.shape[:1], jnp.int32)
    return jax.pure_callback(lambda xy, v: np.asarray(mindlabel_from_trajectory(xy, v), np.int32), out,
                             future_xy.astype(jnp.float32), v0)
