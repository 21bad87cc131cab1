"""RL post-training: GRPO on the Rater Feedback Score with the Flow-GRPO SDE (paper "RL Post-Training";
DESIGN.md section 6; docs/rl.md).

A layer beside :mod:`mindvla_jax.train`: it builds on the model, the memory, the official metric and the
trainer's pieces (mesh, checkpoints, logging); only :mod:`mindvla_jax.commands` imports it.

* :mod:`mindvla_jax.rl.sde` -- :func:`flow_sde_step`, the stochastic denoising step and its log-probability.
* :mod:`mindvla_jax.rl.grpo` -- rollouts, rewards, advantages, the clipped objective with the k3 KL, and the
  pure RL step.
* :mod:`mindvla_jax.rl.trainer` -- the loop of ``mindvla rl``: frames with their memory, checkpoints with
  exact resume, metrics.jsonl and TensorBoard.
"""

from mindvla_jax.rl.sde import flow_sde_step, gaussian_log_prob, sde_mean_std

__all__ = ["flow_sde_step", "gaussian_log_prob", "sde_mean_std"]
