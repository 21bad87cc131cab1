"""The RL loop of ``mindvla rl``: the rated frames with their memory, the sharded RL step, checkpoints with exact
resume, metrics.jsonl and TensorBoard (the command line is :mod:`mindvla_jax.commands.rl`).

Frames. RL trains on a fixed set of rated frames (:class:`FramePool`), each with the memory channel it read
when the SFT model streamed its sequence (built from above, by the command, with the evaluator's streaming
loop). Step s takes the frames at positions [s B, (s + 1) B) of a sequence of seeded permutations of the set
(one per pass), a pure function of the seed and the step: resuming needs nothing but the step.

Randomness. Step s draws its rollouts from ``fold_in(state["rng"], s)`` (:func:`mindvla_jax.train.step.step_rng`),
so a resumed run repeats exactly the rollouts, rewards and updates it would have made.

Work directory. ``<workdir>/checkpoints/<step>/`` is the SFT trainer's layout (:mod:`mindvla_jax.train.checkpoint`):
``params`` is the policy, so ``mindvla eval --workdir W`` and ``mindvla compare SFT_W W`` read an RL run like
any other; ``train_state`` holds the optimizer state, the frozen SFT copy, the step and the rng; ``assets``
the SFT run's model and train configs (the latter's data root made absolute), the RL config under ``"rl"``,
the SFT run it started from under ``"rl_from"``, the dataset statistics and the tokenizer.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import jax
import numpy as np
from jax.sharding import NamedSharding, PartitionSpec as P

from mindvla_jax.config import ModelConfig
from mindvla_jax.rl import grpo
from mindvla_jax.sharding import tree_shardings
from mindvla_jax.train import state as S
from mindvla_jax.train.config import RLConfig
from mindvla_jax.train.step import BATCH_AXES, step_rng
from mindvla_jax.train.trainer import _host, param_bytes, raise_nonfinite, resolve_mesh


class FramePool:
    """The rated frames RL trains on (numpy arrays with a leading frame axis, :data:`grpo.FRAME_KEYS`) and the
    schedule that hands B of them to every step (module docstring). ``get_state``/``set_state`` make it a
    checkpointable source for :class:`mindvla_jax.train.checkpoint.Checkpointer` (the state is the step)."""

    def __init__(self, frames: dict, batch: int, seed: int = 0):
        missing = [k for k in grpo.FRAME_KEYS if k not in frames and k not in grpo.OPTIONAL_KEYS]
        if missing:
            raise ValueError(f"RL frames lack field(s) {missing}")
        self.frames = {k: np.asarray(frames[k]) for k in grpo.FRAME_KEYS if k in frames}
        self.size = int(self.frames["pose"].shape[0])
        if self.size < batch:
            raise ValueError(f"RL needs at least frames_per_step={batch} rated frames, the set holds {self.size}")
        self.batch, self.seed, self.step = batch, seed, 0

    def indices(self, step: int) -> np.ndarray:
        pos = step * self.batch + np.arange(self.batch)
        out = np.empty(self.batch, np.int64)
        for epoch in np.unique(pos // self.size):
            sel = pos // self.size == epoch
            out[sel] = np.random.default_rng([self.seed, int(epoch)]).permutation(self.size)[pos[sel] % self.size]
        return out

    def batch_at(self, step: int) -> dict:
        idx = self.indices(step)
        return {k: v[idx] for k, v in self.frames.items()}

    def get_state(self) -> dict:
        return {"step": int(self.step)}

    def set_state(self, state: dict) -> None:
        self.step = int(state["step"])


def batch_sharding(mesh) -> NamedSharding:
    return NamedSharding(mesh, P(BATCH_AXES))


@functools.lru_cache(maxsize=8)
def _setup(cfg: ModelConfig, rcfg: RLConfig, mesh, abstract_params):
    """(abstract state, shardings, jitted step) for one (model, RL config, mesh): built once per process."""
    abstract_params = abstract_params.tree
    n = int(np.prod([mesh.shape[a] for a in BATCH_AXES]))
    if rcfg.frames_per_step % (n * rcfg.minibatches):
        raise ValueError(f"frames_per_step={rcfg.frames_per_step} must be divisible by minibatches="
                         f"{rcfg.minibatches} x the batch-parallel devices (data x fsdp = {n})")
    rep = NamedSharding(mesh, P())
    axes = S.param_axes(cfg)
    sharded = tree_shardings(mesh, axes, abstract_params)
    p_sh = sharded if rcfg.sharding == "fsdp" else tree_shardings(mesh, axes, abstract_params, replicate=("fsdp",))
    abstract = jax.eval_shape(lambda p, k: grpo.init_state(cfg, rcfg, p, k), abstract_params,
                              jax.ShapeDtypeStruct((2,), np.uint32))
    shardings = {"step": rep, "params": p_sh, "opt_state": S._follow_params(abstract["opt_state"], abstract_params,
                                                                           sharded, rep),
                 "ref_params": p_sh, "rng": rep, "nonfinite": jax.tree.map(lambda _: rep, abstract["nonfinite"])}
    step = jax.jit(grpo.make_rl_step(cfg, rcfg, abstract_params, mesh),
                   in_shardings=(shardings, batch_sharding(mesh), rep), out_shardings=(shardings, rep),
                   donate_argnums=(0,))
    return abstract, shardings, step


class _Frozen:
    """A hashable holder of an abstract tree (so the setup can be cached per parameter shapes)."""

    def __init__(self, tree):
        self.tree = tree
        self._key = tuple((jax.tree_util.keystr(p), tuple(x.shape), str(x.dtype))
                          for p, x in jax.tree_util.tree_leaves_with_path(tree))

    def __hash__(self):
        return hash(self._key)

    def __eq__(self, other):
        return isinstance(other, _Frozen) and self._key == other._key


def setup(cfg: ModelConfig, rcfg: RLConfig, mesh, params_like):
    """(abstract state, shardings, jitted step) for parameters shaped like ``params_like``."""
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params_like)
    return _setup(cfg, rcfg, mesh, _Frozen(abstract))


@functools.lru_cache(maxsize=8)
def _compiled(cfg: ModelConfig, rcfg: RLConfig, mesh, params: _Frozen, batch: _Frozen):
    abstract, shardings, step = _setup(cfg, rcfg, mesh, params)
    bsh, rep = batch_sharding(mesh), NamedSharding(mesh, P())
    t0 = time.perf_counter()
    compiled = step.lower(S.with_shardings(abstract, shardings),
                          jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=bsh), batch.tree),
                          jax.ShapeDtypeStruct((2,), np.uint32, sharding=rep)).compile()
    return compiled, time.perf_counter() - t0


def compile_step(cfg: ModelConfig, rcfg: RLConfig, mesh, params_like, batch_like):
    """The RL step compiled ahead of time for the state of ``params_like`` and a batch shaped like
    ``batch_like`` (host arrays), once per process and shapes: (executable, seconds, shardings). It takes
    the state with those shardings (it donates it), the batch over the batch axes and a raw uint32[2] key."""
    spec = lambda t: _Frozen(jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), x.dtype), t))  # noqa: E731
    _, shardings, _ = setup(cfg, rcfg, mesh, params_like)
    compiled, seconds = _compiled(cfg, rcfg, mesh, spec(params_like), spec(batch_like))
    return compiled, seconds, shardings


def train_rl(rcfg: RLConfig, cfg: ModelConfig, sft_params, pool: FramePool, workdir, *, assets: dict,
             tokenizer_dir: str | None = None, mesh_spec: str | None = None, devices=None,
             stop_after: int | None = None, progress: bool = True) -> dict:
    """Run (or resume) RL in ``workdir`` from the SFT parameters ``sft_params`` on the frames of ``pool``.
    ``assets``: the JSON files every checkpoint carries (:mod:`mindvla_jax.train.checkpoint`), written as given.
    ``stop_after`` ends this invocation after that many steps with a checkpoint (as a preemption would).
    Returns the summary (also ``<workdir>/rl_summary.json``)."""
    from mindvla_jax.train.checkpoint import Checkpointer
    from mindvla_jax.train.logging import RunLogger

    workdir = Path(workdir)
    mesh = resolve_mesh(rcfg.mesh if mesh_spec is None else mesh_spec, devices)
    abstract, shardings, _ = setup(cfg, rcfg, mesh, sft_params)
    ckpt = Checkpointer(workdir / "checkpoints", keep=rcfg.keep_checkpoints, async_save=rcfg.async_checkpointing)
    notes: list[str] = []
    restored = ckpt.restore_latest(S.with_shardings(abstract, shardings), pool, report=notes.append)
    if restored is not None:
        start, state, _ = restored
        if pool.step != start:
            raise ValueError(f"{ckpt.directory / str(start)}: its frame schedule is at step {pool.step}")
    else:
        init = jax.jit(lambda p, k: grpo.init_state(cfg, rcfg, p, k), out_shardings=shardings)
        state = init(sft_params, jax.random.fold_in(jax.random.PRNGKey(rcfg.seed), 1))
        start = 0
    base_rng = _host(state["rng"])
    logger = RunLogger(workdir, rcfg.steps, start, 0, progress=progress)
    for note in notes:
        logger.message(note)
    if start:
        logger.message(f"resumed from {ckpt.directory / str(start)} (step {start})")
    bsh = batch_sharding(mesh)
    compiled, compile_s, _ = compile_step(cfg, rcfg, mesh, sft_params, pool.batch_at(start))
    logger.message(f"compiled the RL step in {compile_s:.1f} s")

    def save(step):
        pool.step = step
        ckpt.save(step, state, pool, assets, tokenizer_dir)

    def check_finite(metrics, step):
        if int(_host(metrics["nonfinite_steps"])) and rcfg.on_nonfinite == "stop":
            raise_nonfinite(ckpt, state, lambda first: (
                f"RL step {first}: the GRPO loss, gradient norm or update is not finite, so the update was not "
                f"applied and the policy was frozen (stopped at step {step}; last loss="
                f"{float(_host(metrics['loss']))}, grad_norm={float(_host(metrics['grad_norm']))}, kl="
                f"{float(_host(metrics['kl']))})"))

    step, saved, reason, metrics = start, start if restored is not None else -1, "done", None
    last_t, last_step = time.perf_counter(), start
    try:
        while step < rcfg.steps:
            batch = {k: jax.make_array_from_process_local_data(bsh, v) for k, v in pool.batch_at(step).items()}
            state, metrics = compiled(state, batch, step_rng(base_rng, step))
            step += 1
            logger.advance()
            log_now = step % rcfg.log_every == 0 or step == rcfg.steps
            ckpt_now = bool(rcfg.checkpoint_every) and step % rcfg.checkpoint_every == 0
            if log_now:
                host = {k: _host(v) for k, v in metrics.items()}
                now = time.perf_counter()
                logger.step(step, host, (now - last_t) / max(step - last_step, 1))
                last_t, last_step = now, step
            if log_now or ckpt_now:
                check_finite(metrics, step)
            if ckpt_now:
                save(step)
                saved = step
            if stop_after is not None and step - start >= stop_after:
                reason = "stop_after"
                break
        if metrics is not None:
            check_finite(metrics, step)
        if saved != step:
            save(step)
        ckpt.wait()
        summary = {"step": step, "stopped": reason, "checkpoint": str(ckpt.directory / str(step)),
                   "workdir": str(workdir), "mesh": dict(mesh.shape), "frames": pool.size,
                   "nonfinite_steps": int(_host(state["nonfinite"]["count"])), **param_bytes(state["params"])}
        if jax.process_index() == 0:
            (workdir / "rl_summary.json").write_text(json.dumps(summary, indent=2))
    finally:
        logger.close()
        ckpt.close()
    return summary
