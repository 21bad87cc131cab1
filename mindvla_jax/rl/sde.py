"""The Flow-GRPO SDE: the flow ODE made stochastic so that every denoising step has a Gaussian log-probability
(DESIGN.md section 6; Flow-GRPO, Liu et al. 2025).

Convention (the model's, :mod:`mindvla_jax.model.action`): t = 1 is noise, t = 0 data, x_t = t eps + (1 - t) x0,
v = eps - x0. One step goes from t to s = t - dt:

    x0_hat  = x_t - t v                    eps_hat = x_t + (1 - t) v
    sigma_t = a sqrt(t / (1 - t'))         t' = t, except at t = 1: t' = 1 - dt (the next grid time)
    mean    = x_t - dt [v + sigma_t^2 / (2 t) (x_t + (1 - t) v)]
    x_s     = mean + sigma_t sqrt(dt) z,   z ~ N(0, I)

Why this drift: the reverse-time SDE dx = [v + sigma^2 / (2t) eps_hat] (-dt) + sigma dw has the marginals of
the ODE dx/dt = v for any sigma, so the stochastic policy samples the same distribution as the deployed Euler
sampler while giving each step a density. At t = 1 the formula's 1 / (1 - t) diverges; Flow-GRPO evaluates
the denominator at the next grid time there, and so do we. ``a`` (the noise level) -> 0 gives the Euler
step x_t - dt v exactly.

Why the log-probability is summed over every waypoint and channel (not averaged): it is the log-density of
the whole action x_s [N, D] given x_t, so exp(logp_new - logp_old) is the true likelihood ratio of the step.
"""

from __future__ import annotations

import math

import jax.numpy as jnp

LOG_2PI = math.log(2.0 * math.pi)


def _per_row(x, b: int):
    """A scalar or [B] array as [B, 1, 1] (broadcast over the N, D axes of an action)."""
    return jnp.broadcast_to(jnp.asarray(x, jnp.float32), (b,)).reshape(b, 1, 1)


def sde_mean_std(x_t, v, t, dt, a):
    """Mean [B, N, D] and standard deviation [B, 1, 1] of x_{t - dt} given x_t under the Flow-GRPO SDE.

    x_t, v [B, N, D]; t [B] (or a scalar) in (0, 1]; dt scalar or [B] > 0; a >= 0 the noise level."""
    x_t = jnp.asarray(x_t, jnp.float32)
    v = jnp.asarray(v, jnp.float32)
    if x_t.ndim != 3 or v.shape != x_t.shape:
        raise ValueError(f"flow_sde_step: x_t and v must both be [B, N, D], got {x_t.shape} and {v.shape}")
    b = x_t.shape[0]
    t, dt = _per_row(t, b), _per_row(dt, b)
    t_den = jnp.where(t >= 1.0, 1.0 - dt, t)            # the t = 1 rule: the next grid time
    sigma = a * jnp.sqrt(t / (1.0 - t_den))
    eps_hat = x_t + (1.0 - t) * v
    mean = x_t - dt * (v + sigma ** 2 / (2.0 * t) * eps_hat)
    return mean, sigma * jnp.sqrt(dt)


def gaussian_log_prob(x, mean, std):
    """log N(x; mean, std^2 I) summed over every axis but the first: [B]. ``std`` broadcasts against ``x``."""
    x = jnp.asarray(x, jnp.float32)
    std = jnp.broadcast_to(std, x.shape)
    lp = -0.5 * ((x - mean) / std) ** 2 - jnp.log(std) - 0.5 * LOG_2PI
    return jnp.sum(lp.reshape(x.shape[0], -1), axis=-1)


def flow_sde_step(x_t, v, t, dt, a, z):
    """One Flow-GRPO SDE step from t to t - dt (module docstring; public API, DESIGN.md section 7).

    x_t, v, z [B, N, D] (z standard normal); t [B]; dt, a scalars (or [B]). Returns a dict with ``x_next``
    [B, N, D] (the sampled x_{t - dt}), ``mean`` [B, N, D], ``std`` [B, 1, 1] and ``log_prob`` [B], the Gaussian
    log-density of ``x_next`` summed over N and D."""
    mean, std = sde_mean_std(x_t, v, t, dt, a)
    z = jnp.asarray(z, jnp.float32)
    if z.shape != mean.shape:
        raise ValueError(f"flow_sde_step: z must be [B, N, D] = {mean.shape}, got {z.shape}")
    x_next = mean + std * z
    return {"x_next": x_next, "mean": mean, "std": std, "log_prob": gaussian_log_prob(x_next, mean, std)}
