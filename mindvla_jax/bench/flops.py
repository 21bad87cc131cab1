"""FLOPs of a jitted function, two ways, and the matmul peak they are divided by.

* :func:`xla_flops`: ``compiled.cost_analysis()["flops"]``, XLA's own count (matmuls and elementwise ops).
  XLA's HloCostAnalysis counts the body of a while loop ONCE, whatever its trip count: a ``lax.scan`` over
  frames, microbatches or layers is undercounted by its length (``test_bench`` pins this).
* :func:`matmul_flops`: ``2 * MACs`` of every ``dot_general`` in the jaxpr, with ``scan`` bodies multiplied by
  their length and the larger branch of a ``cond``. This is the numerator of MFU. Loops whose trip count is
  only known at run time (``while_loop``) are counted once and reported in ``unknown_loops``.

:func:`matmul_peak` times one large square matmul in this process, the denominator: the same device, the same
threads, the same dtype, so an MFU of 1.0 means "as fast as XLA's best matmul here".
"""

from __future__ import annotations

import math
import time

import jax
import jax.numpy as jnp
import numpy as np


def xla_flops(compiled) -> float:
    """XLA cost-analysis FLOPs of a compiled executable (loop bodies counted once)."""
    ca = compiled.cost_analysis()
    if isinstance(ca, (list, tuple)):  # older jax: one dict per computation
        ca = ca[0]
    return float(ca.get("flops", float("nan")))


def _dot_flops(eqn) -> float:
    lhs, rhs = (v.aval.shape for v in eqn.invars[:2])
    (_, rc), (_, rb) = eqn.params["dimension_numbers"]
    free_rhs = [d for i, d in enumerate(rhs) if i not in rc and i not in rb]
    return 2.0 * math.prod(lhs) * math.prod(free_rhs)


def _sub_jaxprs(value):
    for v in value if isinstance(value, (tuple, list)) else (value,):
        inner = getattr(v, "jaxpr", v)  # ClosedJaxpr -> Jaxpr
        if isinstance(inner, jax.extend.core.Jaxpr):
            yield inner


def _count(jaxpr, stats: dict) -> float:
    total = 0.0
    for eqn in jaxpr.eqns:
        name = eqn.primitive.name
        if name == "dot_general":
            total += _dot_flops(eqn)
            continue
        if name == "cond":
            total += max((_count(b, stats) for b in _sub_jaxprs(eqn.params["branches"])), default=0.0)
            continue
        inner = sum(_count(j, stats) for val in eqn.params.values() for j in _sub_jaxprs(val))
        if name == "scan":
            inner *= eqn.params["length"]
        elif name == "while" and inner:
            stats["unknown_loops"] += 1
        total += inner
    return total


def matmul_flops(fn, *args) -> dict:
    """``{"flops": matmul FLOPs of one call of fn(*args), "unknown_loops": while loops counted once}``."""
    jaxpr = jax.make_jaxpr(fn)(*args)
    stats = {"unknown_loops": 0}
    stats["flops"] = _count(jaxpr.jaxpr, stats)
    return stats


def matmul_peak(n: int = 2048, dtype=jnp.float32, reps: int = 5) -> float:
    """Achieved FLOP/s of an [n, n] x [n, n] matmul in ``dtype`` with fp32 accumulation (best of ``reps``)."""
    a = jnp.asarray(np.random.default_rng(0).normal(size=(n, n)), dtype)
    f = jax.jit(lambda x, y: jnp.matmul(x, y, preferred_element_type=jnp.float32))
    jax.block_until_ready(f(a, a))
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(f(a, a))
        best = min(best, time.perf_counter() - t0)
    return 2.0 * n ** 3 / best


def median_seconds(fn, reps: int, warmup: bool = True) -> float:
    """Median wall seconds of ``fn()`` (blocked until ready) over ``reps`` calls, after one warm-up call."""
    import statistics
    import time

    if warmup:
        jax.block_until_ready(fn())
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
