"""Session-wide test setup: a fast-compiling XLA optimisation level and one persistent XLA compilation cache
for the whole run.

Many tests build the same program (the tiny sampler, frame loss or train step) inside their own jit
closure; jax's in-memory cache does not see that they are identical, the persistent cache (keyed by the
compiled module's fingerprint) does. It is the same directory the training subprocesses use
(``_train_helpers.compile_cache``), created empty for each session, so a fresh clone sees no stale entries.
"""

from __future__ import annotations

import os

from _train_helpers import TEST_XLA_FLAGS, compile_cache

# before jax initialises its backend: every program of the session (and of its subprocesses) compiles at
# the tests' XLA optimisation level
os.environ["XLA_FLAGS"] = (TEST_XLA_FLAGS + " " + os.environ.get("XLA_FLAGS", "")).strip()

import jax  # noqa: E402
from jax.experimental.compilation_cache import compilation_cache  # noqa: E402

jax.config.update("jax_compilation_cache_dir", compile_cache())
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
compilation_cache.reset_cache()
