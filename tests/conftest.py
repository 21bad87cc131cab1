"""Session-wide test setup: a fast-compiling XLA optimisation level and one persistent XLA compilation cache
for the whole run.

Many tests build the same program (the tiny sampler, frame loss or train step) inside their own jit
closure; jax's in-memory cache does not see that they are identical, the persistent cache (keyed by the
compiled module's fingerprint) does. It is the same directory the training subprocesses use
(``_train_helpers.compile_cache``), created empty for each session, so a fresh clone sees no stale entries.
"""

from __future__ import annotations

import os
import shutil

from _train_helpers import TEST_XLA_FLAGS, compile_cache, session_dir

# before jax initialises its backend: every program of the session (and of its subprocesses) compiles at
# the tests' XLA optimisation level
os.environ["XLA_FLAGS"] = (TEST_XLA_FLAGS + " " + os.environ.get("XLA_FLAGS", "")).strip()

import jax  # noqa: E402
from jax.experimental.compilation_cache import compilation_cache  # noqa: E402

jax.config.update("jax_compilation_cache_dir", compile_cache())
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
compilation_cache.reset_cache()


def pytest_collection_modifyitems(session, config, items):
    """Modules with slow tests first, each module's own order kept: pytest-xdist hands whole modules to its
    workers (``--dist loadfile``), so starting the longest ones first keeps the workers' loads even."""
    first = {item.module.__name__ for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: item.module.__name__ not in first)


def pytest_sessionfinish(session, exitstatus):
    """The controller (not an xdist worker) removes the run's scratch space: the XLA cache and the reference
    runs."""
    if not hasattr(session.config, "workerinput"):
        shutil.rmtree(session_dir(), ignore_errors=True)
