"""Session-wide test setup: one persistent XLA compilation cache for the whole run.

Many tests build the same program (the tiny sampler, frame loss or train step) inside their own jit
closure; jax's in-memory cache does not see that they are identical, the persistent cache (keyed by the
compiled module's fingerprint) does. It is the same directory the training subprocesses use
(``_train_helpers.compile_cache``), created empty for each session, so a fresh clone sees no stale entries.
"""

from __future__ import annotations

import jax
from jax.experimental.compilation_cache import compilation_cache

from _train_helpers import compile_cache

jax.config.update("jax_compilation_cache_dir", compile_cache())
jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
compilation_cache.reset_cache()
