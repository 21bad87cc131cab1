"""The training loop and the ahead-of-time dry run (the command line is :mod:`mindvla_jax.commands.train`).

    mindvla train --config synth-tiny --workdir runs/synth-tiny            # the CPU main job
    mindvla train --config wod-qwen3vl-2b --mesh fsdp=8 --dry-run          # compile the 2B step, print memory

Running the same command again on the same work directory resumes from the latest complete checkpoint and
continues exactly as if it had never stopped (parameters, optimizer, step, rng and the data iterator's
position are all restored; the step's randomness is a pure function of the state's key and the step).

Failure handling: a non-finite loss, gradient norm or update is never applied (the step's guard,
:mod:`mindvla_jax.train.step`). With ``on_nonfinite="stop"`` the run stops at the next log or checkpoint step
with a message naming the first bad step and the last good checkpoint (nothing after the bad step is ever
saved); with ``"skip"`` the step is dropped, counted (``nonfinite_steps`` in the log) and training goes on.
SIGTERM saves a checkpoint at the current step and exits; after a SIGKILL the next run resumes from the last
complete checkpoint (orbax never lists a half-written step); a newest checkpoint that fails its checksums is
reported (``checkpoint step N in DIR is damaged: <array>; falling back to step M``), renamed ``N.damaged`` and
the run resumes from the newest step that verifies.

No per-step host sync. The step is compiled ahead of time (so the compile is timed apart from the first
step), steps are dispatched back to back, and the host reads metrics only at log steps (``log_every``) and
checkpoint steps; the time between two such reads over the steps in between is the step time, exact from
the first logged step on. The SIGTERM flag is a host flag; with several processes it is agreed on (an
all-gather) only at those same steps.

Many hosts: :func:`maybe_initialize_distributed` calls ``jax.distributed.initialize`` when the environment
configures it (``MINDVLA_COORDINATOR`` / ``MINDVLA_NUM_PROCESSES`` / ``MINDVLA_PROCESS_ID``, or a cluster JAX
detects itself: ``JAX_COORDINATOR_ADDRESS``, SLURM, Open MPI); every process reads its own shard of each batch
and the global batch is assembled with ``jax.make_array_from_process_local_data``.

jax is imported lazily so that ``--dry-run`` can ask for simulated host devices before it is loaded.
"""

from __future__ import annotations

import functools
import json
import math
import os
import signal
import time
from pathlib import Path

from mindvla_jax.config import to_dict as model_to_dict
from mindvla_jax.train.config import TrainConfig
from mindvla_jax.train.config import to_dict as train_to_dict
from mindvla_jax.train.data import make_source, tokenizer_dir
from mindvla_jax.train.source import check_windows


class NonFiniteLossError(RuntimeError):
    """A step's loss, gradient or update was NaN or Inf (``on_nonfinite="stop"``); nothing after it was saved."""


# --------------------------------------------------------------------------------------------- processes
def raise_nonfinite(ckpt, state, describe, tail: str = ""):
    """Stop a run whose step was refused as non-finite (``on_nonfinite="stop"``): wait for pending saves and
    raise :class:`NonFiniteLossError` with ``describe(first bad step)``, the last good checkpoint, then
    ``tail``. One message shape for SFT and RL."""
    ckpt.wait()
    good = ckpt.latest_step()
    first = int(_host(state["nonfinite"]["first"]))
    raise NonFiniteLossError(describe(first) + ". The last good checkpoint is "
                             + (f"step {good} in {ckpt.directory}" if good is not None else "none (no checkpoint yet)")
                             + tail)


def maybe_initialize_distributed() -> bool:
    """Start ``jax.distributed`` if the environment describes a multi-process job. Returns True if it did."""
    import jax

    if getattr(maybe_initialize_distributed, "_done", False):
        return True
    coord = os.environ.get("MINDVLA_COORDINATOR")
    auto = "JAX_COORDINATOR_ADDRESS" in os.environ or int(os.environ.get("OMPI_COMM_WORLD_SIZE", "1")) > 1 or \
        int(os.environ.get("SLURM_NTASKS", "1")) > 1
    if not coord and not auto:
        return False
    # CPU collectives across processes need gloo; the option only affects the CPU backend.
    jax.config.update("jax_cpu_collectives_implementation", "gloo")
    if coord:
        jax.distributed.initialize(coordinator_address=coord,
                                   num_processes=int(os.environ["MINDVLA_NUM_PROCESSES"]),
                                   process_id=int(os.environ["MINDVLA_PROCESS_ID"]))
    else:
        jax.distributed.initialize()
    maybe_initialize_distributed._done = True
    return True


def _enable_compilation_cache(path: str | None) -> None:
    path = path or os.environ.get("MINDVLA_COMPILATION_CACHE")
    if not path:
        return
    import jax
    from jax.experimental.compilation_cache import compilation_cache

    if jax.config.jax_compilation_cache_dir == str(path):
        return
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
    compilation_cache.reset_cache()  # re-read the setting even if an earlier compile already checked it


def _host(x):
    """Host value of a replicated (possibly multi-process) array."""
    import numpy as np

    return np.asarray(x.addressable_data(0)) if hasattr(x, "addressable_data") else np.asarray(x)


def _any_process(flag: bool) -> bool:
    import jax
    import numpy as np

    if jax.process_count() == 1:
        return flag
    from jax.experimental import multihost_utils

    return bool(np.any(multihost_utils.process_allgather(np.asarray(flag))))


# -------------------------------------------------------------------------------------------------- data
def compute_action_stats(tcfg: TrainConfig, cfg) -> dict:
    """Dataset statistics over ``stats_windows`` training windows, from a separate iterator (the training
    iterator's position is untouched); moments are summed over processes so every process agrees."""
    import jax
    import numpy as np

    from mindvla_jax.train import state as S

    src = make_source(tcfg, cfg, "train", seed_offset=104729)
    per_proc = max(1, math.ceil(tcfg.stats_windows / tcfg.batch_size))
    moments, protos = np.zeros(13), None
    for _ in range(per_proc):     # one batch in memory at a time: a large preset's batches of images are big
        wb = next(src)
        moments += S.action_moments([wb])
        if cfg.action.intent_prototypes:
            sums, counts = S.prototype_moments([wb], cfg)
            protos = (sums, counts) if protos is None else (protos[0] + sums, protos[1] + counts)
    if hasattr(src, "close"):
        src.close()  # its decode workers
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        moments = np.asarray(multihost_utils.process_allgather(moments)).sum(0)
        if protos is not None:
            protos = tuple(np.asarray(multihost_utils.process_allgather(x)).sum(0) for x in protos)
    stats = S.action_statistics(moments)
    if protos is not None:
        from mindvla_jax.model import action as act

        stats["prototypes"] = act.intent_prototypes(*protos, stats["mean"], stats["std"])
    return stats


def skip_counts(source) -> dict | None:
    """What the source's skip policy dropped so far (index and decoding), by reason and shard, or None for a
    source that skips nothing (the random source). In a multi-process run each process counts its own
    decoding (the rows it reads); the index part is the same everywhere."""
    counts = getattr(source, "skip_counts", None)
    return counts() if callable(counts) else None


def to_global(batch: dict, sharding):
    import jax

    return {k: jax.make_array_from_process_local_data(sharding, v) for k, v in batch.items()}


# ------------------------------------------------------------------------------------------------- setup
def resolve_mesh(spec: str, devices=None):
    from mindvla_jax.sharding import make_mesh, parse_mesh

    shape = parse_mesh(spec)
    return make_mesh(**shape, devices=devices) if spec else make_mesh(fsdp=_device_count(devices), devices=devices)


def _device_count(devices) -> int:
    import jax

    return len(devices) if devices is not None else jax.device_count()


@functools.lru_cache(maxsize=8)
def _setup(tcfg: TrainConfig, mesh):
    """Abstract state, shardings and the jitted step for one (config, mesh): built once per process, so
    a second run in the same process (tests, resume) reuses the compiled executable."""
    import jax

    from mindvla_jax.train import state as S
    from mindvla_jax.train import step as ST

    cfg = tcfg.model_config()
    abstract = S.abstract_state(cfg, tcfg)
    shardings = S.state_shardings(cfg, tcfg, mesh, abstract)
    step_fn = ST.jit_train_step(cfg, tcfg, mesh, shardings, abstract["params"])
    init_fn = jax.jit(lambda k: S.init_state(cfg, tcfg, k), out_shardings=shardings)
    return cfg, abstract, shardings, step_fn, init_fn


def _abstract_args(cfg, tcfg: TrainConfig, mesh, abstract, shardings):
    """(state, batch, rng) of the train step as sharded ShapeDtypeStructs: what it is lowered for."""
    import jax
    import numpy as np
    from jax.sharding import NamedSharding, PartitionSpec as P

    from mindvla_jax.train import state as S
    from mindvla_jax.train import step as ST
    from mindvla_jax.train.source import window_spec

    bsh = ST.batch_sharding(mesh)
    batch = {k: jax.ShapeDtypeStruct(shape, dtype, sharding=bsh)
             for k, (shape, dtype) in window_spec(cfg, tcfg.batch_size, tcfg.frames_per_step).items()}
    rng = jax.ShapeDtypeStruct((2,), np.uint32, sharding=NamedSharding(mesh, P()))
    return S.with_shardings(abstract, shardings), batch, rng


@functools.lru_cache(maxsize=8)
def _compiled_step(tcfg: TrainConfig, mesh):
    """The train step compiled ahead of time for its abstract arguments: (executable, seconds)."""
    cfg, abstract, shardings, step_fn, _ = _setup(tcfg, mesh)
    t0 = time.perf_counter()
    compiled = step_fn.lower(*_abstract_args(cfg, tcfg, mesh, abstract, shardings)).compile()
    return compiled, time.perf_counter() - t0


def param_bytes(params) -> dict:
    """Total parameter bytes and the bytes held by this process's first device (sharding at a glance)."""
    import jax

    dev = jax.local_devices()[0]
    total = sum(x.nbytes for x in jax.tree.leaves(params))
    local = sum(s.data.nbytes for x in jax.tree.leaves(params) for s in x.addressable_shards if s.device == dev)
    return {"param_bytes_total": int(total), "param_bytes_device0": int(local)}


def _assets(cfg, tcfg: TrainConfig, stats: dict) -> dict:
    import numpy as np

    return {"config.json": {"model": model_to_dict(cfg), "train": train_to_dict(tcfg)},
            "action_stats.json": {k: np.asarray(v, np.float64).tolist() for k, v in stats.items()}}


# -------------------------------------------------------------------------------------------------- train
def train(tcfg: TrainConfig, workdir: str | Path, *, mesh_spec: str | None = None, devices=None, source=None,
          stop_after: int | None = None, evaluate_fn=None, progress: bool = True,
          compilation_cache: str | None = None, init_params=None) -> dict:
    """Train (or resume) ``tcfg`` in ``workdir``. Returns a summary dict (also written to
    ``<workdir>/train_summary.json``).

    ``source`` replaces the configured data source (tests inject faults through it); ``stop_after`` ends
    this invocation after that many steps with a checkpoint, as a preemption would; ``evaluate_fn(state,
    step) -> dict`` is the evaluation hook (run every ``eval_every`` steps and after the last; the command
    line builds it from :mod:`mindvla_jax.evaluation`, the trainer itself knows nothing of evaluation).
    ``init_params(params) -> params`` replaces the fresh parameters of a run that restores nothing (``mindvla
    train --init-from`` puts a Hugging Face checkpoint in, keeping shardings); such a run saves step 0 at
    once, so a resume never initialises again."""
    import jax

    from mindvla_jax.train import state as S
    from mindvla_jax.train import step as ST
    from mindvla_jax.train.checkpoint import Checkpointer
    from mindvla_jax.train.logging import RunLogger

    _enable_compilation_cache(compilation_cache)
    workdir = Path(workdir)
    mesh = resolve_mesh(tcfg.mesh if mesh_spec is None else mesh_spec, devices)
    cfg, abstract, shardings, step_fn, init_fn = _setup(tcfg, mesh)
    ckpt = Checkpointer(workdir / "checkpoints", keep=tcfg.keep_checkpoints, async_save=tcfg.async_checkpointing)
    own_source = source is None
    source = make_source(tcfg, cfg, "train") if own_source else source
    tok_dir = tokenizer_dir(tcfg)
    notes: list[str] = []  # a damaged newest step, and the fallback (printed once the logger exists)
    restored = ckpt.restore_latest(S.with_shardings(abstract, shardings), source, report=notes.append)
    if restored is not None:
        start, state, _ = restored
    else:
        state = init_fn(jax.random.PRNGKey(tcfg.seed))
        if init_params is not None:  # the optimizer state (zero moments) does not depend on the values
            state = {**state, "params": init_params(state["params"])}
        state = S.set_action_stats(state, compute_action_stats(tcfg, cfg), shardings)
        start = 0
    stats = {k: _host(v) for k, v in state["params"]["action_stats"].items()}
    assets = _assets(cfg, tcfg, stats)
    base_rng = _host(state["rng"])
    logger = RunLogger(workdir, tcfg.steps, start, ST.tokens_per_step(cfg, tcfg), progress=progress)
    for note in notes:
        logger.message(note)
    if start:
        logger.message(f"resumed from {ckpt.directory / str(start)} (step {start})")
    bsh = ST.batch_sharding(mesh)

    stop = {"sigterm": False}
    prev_handler = None
    try:
        prev_handler = signal.signal(signal.SIGTERM, lambda *_: stop.update(sigterm=True))
    except ValueError:  # not the main thread
        pass

    step, saved, reason = start, start if restored is not None else -1, "done"
    if restored is None and init_params is not None:
        ckpt.save(0, state, source, assets, tok_dir)
        saved = 0
    compiled, compile_s = _compiled_step(tcfg, mesh)
    logger.message(f"compiled the train step in {compile_s:.1f} s")
    last_log_t, last_log_step = time.perf_counter(), start
    summary: dict = {}

    def check_finite(metrics):
        """At a sync point: with on_nonfinite="stop", raise if any step so far was refused."""
        if int(_host(metrics["nonfinite_steps"])) and tcfg.on_nonfinite == "stop":
            raise_nonfinite(ckpt, state, lambda first: (
                f"step {first}: the loss, gradient norm or update is not finite, so the update was not applied"
                f" and the state was frozen (stopped at step {step}; last step's loss="
                f"{float(_host(metrics['loss']))}, grad_norm={float(_host(metrics['grad_norm']))})"),
                " (no update after the bad step was applied or saved)")

    try:
        while step < tcfg.steps:
            # the jit boundary's contract, on the host: a missing or misshapen field is named here, not as
            # an argument mismatch deep inside the compiled step
            batch = to_global(check_windows(cfg, next(source), tcfg.frames_per_step), bsh)
            state, metrics = compiled(state, batch, ST.step_rng(base_rng, step))
            step += 1
            logger.advance()
            log_now = step % tcfg.log_every == 0 or step == tcfg.steps
            ckpt_now = bool(tcfg.checkpoint_every) and step % tcfg.checkpoint_every == 0
            if log_now:  # a sync point: the host reads the metrics
                host = {k: _host(v) for k, v in metrics.items()}
                now = time.perf_counter()
                dt = (now - last_log_t) / max(step - last_log_step, 1)
                last_log_t, last_log_step = now, step
                logger.step(step, host, dt, skips=skip_counts(source))
            if log_now or ckpt_now:
                check_finite(metrics)
            if ckpt_now:
                ckpt.save(step, state, source, assets, tok_dir)
                saved = step
            if evaluate_fn is not None and tcfg.eval_every and step % tcfg.eval_every == 0 and step < tcfg.steps:
                logger.eval(step, evaluate_fn(state, step))
                last_log_t = time.perf_counter()  # evaluation time is not step time
            # One process: a host flag, no device sync. Several: agreed on at the sync points only.
            if (stop["sigterm"] if jax.process_count() == 1 else (log_now or ckpt_now) and _any_process(
                    stop["sigterm"])):
                reason = "sigterm"
                break
            if stop_after is not None and step - start >= stop_after:
                reason = "stop_after"
                break
        if step > start:
            check_finite(metrics)  # before the final save
        if saved != step:
            ckpt.save(step, state, source, assets, tok_dir)
        ckpt.wait()
        if reason == "sigterm":
            logger.message(f"SIGTERM: saved checkpoint at step {step} in {ckpt.directory}; exiting")
        summary = {"step": step, "stopped": reason, "checkpoint": str(ckpt.directory / str(step)),
                   "workdir": str(workdir), "mesh": dict(mesh.shape), "sharding": tcfg.sharding,
                   "nonfinite_steps": int(_host(state["nonfinite"]["count"])), **param_bytes(state["params"])}
        if (skips := skip_counts(source)) is not None:
            summary["skips"] = skips
        if reason == "done" and evaluate_fn is not None:
            results = evaluate_fn(state, step)
            logger.eval(step, results)
            summary["eval"] = results
        if jax.process_index() == 0:
            (workdir / "train_summary.json").write_text(json.dumps(summary, indent=2))
    finally:
        logger.close()
        ckpt.close()
        if own_source and hasattr(source, "close"):
            source.close()  # its decode worker processes
        if prev_handler is not None:
            signal.signal(signal.SIGTERM, prev_handler)
    return summary


# ------------------------------------------------------------------------------------------------ dry run
def dry_run(tcfg: TrainConfig, mesh_spec: str | None = None, workdir: str | Path | None = None,
            compilation_cache: str | None = None, shardings: tuple[str, ...] | None = None) -> dict:
    """Compile the train step ahead of time for the mesh (abstract state, nothing allocated) and report
    per-device memory from the compiled executable's ``memory_analysis()``, once per sharding mode in
    ``shardings`` (default: ``fsdp`` and ``zero2``, side by side). With a compilation cache the executable
    is stored, so a training run on the same mesh loads it instead of compiling again.

    Returns ``{"config", "model", "mesh", "devices", "platform", "parameters", "modes": {mode: report}}``."""
    import jax
    import numpy as np

    from mindvla_jax.sharding import parse_mesh
    from mindvla_jax.train import state as S
    from mindvla_jax.train import step as ST
    from mindvla_jax.train.config import SHARDING_MODES

    _enable_compilation_cache(compilation_cache)
    spec = tcfg.mesh if mesh_spec is None else mesh_spec
    n = int(np.prod(list(parse_mesh(spec).values())))
    devices = jax.devices()
    if len(devices) < n:
        devices = jax.devices("cpu")
    mesh = resolve_mesh(spec, devices[:n] if spec else devices)
    cfg = tcfg.model_config()
    modes = tuple(shardings or SHARDING_MODES)
    report = {"config": tcfg.name, "model": tcfg.model, "mesh": dict(mesh.shape), "devices": int(mesh.size),
              "platform": mesh.devices.flat[0].platform, "modes": {}}
    for mode in modes:
        t = tcfg.replace(sharding=mode)
        t0 = time.perf_counter()
        abstract = S.abstract_state(cfg, t)
        sh = S.state_shardings(cfg, t, mesh, abstract)
        step_fn = ST.jit_train_step(cfg, t, mesh, sh, abstract["params"])
        print(f"dry run: lowering the {t.name} train step for mesh {dict(mesh.shape)}, sharding {mode} ...",
              flush=True)
        lowered = step_fn.lower(*_abstract_args(cfg, t, mesh, abstract, sh))
        t_lower = time.perf_counter() - t0
        print(f"dry run: lowered in {t_lower:.1f} s; compiling ...", flush=True)
        compiled = lowered.compile()
        t_compile = time.perf_counter() - t0 - t_lower
        report["parameters"] = int(sum(np.prod(a.shape) for a in jax.tree.leaves(abstract["params"])))
        report["modes"][mode] = {"lower_s": round(t_lower, 2), "compile_s": round(t_compile, 2),
                                 **memory_report(compiled, abstract, sh)}
    if workdir is not None:
        Path(workdir).mkdir(parents=True, exist_ok=True)
        (Path(workdir) / "dry_run.json").write_text(json.dumps(report, indent=2))
    return report


def memory_report(compiled, abstract, shardings) -> dict:
    """Per-device bytes of a compiled train step: parameters and optimizer state (from their shardings) and
    XLA's ``memory_analysis()`` (arguments, outputs, aliased, temporaries, and a peak estimate)."""
    import jax
    import numpy as np

    def per_device(tree, sh):
        return int(sum(np.prod(s.shard_shape(a.shape)) * np.dtype(a.dtype).itemsize
                       for a, s in zip(jax.tree.leaves(tree), jax.tree.leaves(sh))))

    out = {"param_bytes_per_device": per_device(abstract["params"], shardings["params"]),
           "opt_state_bytes_per_device": per_device(abstract["opt_state"], shardings["opt_state"])}
    mem = compiled.memory_analysis()
    if mem is not None:
        fields = ("argument_size_in_bytes", "output_size_in_bytes", "alias_size_in_bytes", "temp_size_in_bytes",
                  "generated_code_size_in_bytes")
        out.update({f: int(getattr(mem, f, 0) or 0) for f in fields})
        out["peak_estimate_bytes"] = (out["argument_size_in_bytes"] + out["output_size_in_bytes"]
                                      - out["alias_size_in_bytes"] + out["temp_size_in_bytes"])
    return out
