"""Subprocess entry points for the training tests (multi-device, multi-process, signals).

    python tests/_train_helpers.py WORKDIR [--mesh SPEC] [--sharding MODE] [--stop-after N]
                                   [--delay-after K --delay S]

trains the ``tiny`` preset in WORKDIR (resuming if it holds checkpoints) and prints the summary as JSON on
the last line. ``--delay-after K`` makes every batch after the K-th take S extra seconds, so a test can signal
the process while it is between checkpoints. Multi-process runs are configured by the MINDVLA_* variables.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


class SlowSource:
    def __init__(self, inner, after: int, delay: float):
        self.inner, self.after, self.delay = inner, after, delay

    def __next__(self):
        if self.inner.index >= self.after:
            time.sleep(self.delay)
        return next(self.inner)

    def get_state(self):
        return self.inner.get_state()

    def set_state(self, state):
        self.inner.set_state(state)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("workdir")
    ap.add_argument("--mesh", default=None)
    ap.add_argument("--stop-after", type=int, default=None)
    ap.add_argument("--sharding", default="fsdp")
    ap.add_argument("--delay-after", type=int, default=None)
    ap.add_argument("--delay", type=float, default=1.0)
    a = ap.parse_args(argv)
    from mindvla_jax.train import trainer
    from mindvla_jax.train.config import get_train_config

    trainer.maybe_initialize_distributed()
    tcfg = get_train_config("tiny", sharding=a.sharding)
    source = None
    if a.delay_after is not None:
        source = SlowSource(trainer.make_source(tcfg, tcfg.model_config()), a.delay_after, a.delay)
    summary = trainer.train(tcfg, a.workdir, mesh_spec=a.mesh, source=source, stop_after=a.stop_after,
                            progress=False)
    print(json.dumps(summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())


# ------------------------------------------------------------------------------------ shared by the tests
import functools  # noqa: E402
import os  # noqa: E402
import tempfile  # noqa: E402
import uuid  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


@functools.lru_cache(maxsize=None)
def session_dir() -> Path:
    """Scratch space for one test run, shared by every pytest-xdist worker of the run and new for the next.
    The run's id is set in the environment by the first process that asks (the controller, when conftest is
    imported, before it starts the workers, which inherit it); the controller removes the directory at the
    end (conftest.pytest_sessionfinish)."""
    run = os.environ.setdefault("MINDVLA_TEST_RUN", f"{os.getpid()}-{uuid.uuid4().hex[:8]}")
    path = Path(tempfile.gettempdir()) / f"mindvla-test-{run}"
    path.mkdir(exist_ok=True)
    return path


@functools.lru_cache(maxsize=None)
def compile_cache() -> str:
    """One persistent XLA cache per test run, shared with the subprocesses and the other workers, so a
    program that one process compiled is loaded, not recompiled, by the next."""
    path = session_dir() / "xla-cache"
    path.mkdir(exist_ok=True)
    return str(path)


# The tests compile many small programs and run each a few times, so compile time dominates: LLVM's
# optimisation level 0 compiles the tiny train step in 51 s of CPU instead of 87 s (measured on this
# machine) and leaves the HLO -- and so cost and memory analysis, and every numerical result -- as it is.
TEST_XLA_FLAGS = "--xla_backend_optimization_level=0"


def subprocess_env(devices: int | None = None) -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env["MINDVLA_COMPILATION_CACHE"] = compile_cache()
    env["JAX_PLATFORMS"] = "cpu"
    env["XLA_FLAGS"] = TEST_XLA_FLAGS
    if devices:
        env["XLA_FLAGS"] += f" --xla_force_host_platform_device_count={devices}"
    for k in ("MINDVLA_COORDINATOR", "MINDVLA_NUM_PROCESSES", "MINDVLA_PROCESS_ID"):
        env.pop(k, None)
    return env


class Recorder:
    """Wraps a source and keeps a fingerprint of every batch it hands out (to compare data orders)."""

    def __init__(self, inner):
        self.inner, self.seen = inner, []

    def __next__(self):
        b = next(self.inner)
        self.seen.append(float(b["past_states"].sum()) + float(b["question_ids"].sum()))
        return b

    def get_state(self):
        return self.inner.get_state()

    def set_state(self, state):
        self.inner.set_state(state)


@functools.lru_cache(maxsize=None)
@functools.lru_cache(maxsize=None)
def straight_run():
    """The reference: the ``tiny`` preset trained for its 6 steps in one go on one device, in this process,
    once per test process (the tests only read it; one that needs to change it copies the directory first).
    Returns (workdir, metrics records, batch fingerprints)."""
    from mindvla_jax.train import trainer
    from mindvla_jax.train.config import get_train_config
    from mindvla_jax.train.logging import read_jsonl

    tcfg = get_train_config("tiny")
    workdir = Path(tempfile.mkdtemp(prefix="straight-", dir=session_dir()))
    src = Recorder(trainer.make_source(tcfg, tcfg.model_config()))
    import jax

    trainer.train(tcfg, workdir, mesh_spec="fsdp=1", devices=jax.devices()[:1], source=src, progress=False,
                  compilation_cache=compile_cache())
    return workdir, tuple(read_jsonl(workdir / "metrics.jsonl")), tuple(src.seen)


def rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(b), 1e-12)
