"""How `rcm-jax bench` times a call: one untimed (or separately reported) first call, then the
median of `repeats` calls, each waited for until its result is ready."""

from __future__ import annotations

import statistics
import time

import jax


def timed(fn, *args, repeats: int = 3):
    """(first call s, median of `repeats` further calls s, last result) of `fn(*args)`.

    The first call includes tracing and compilation; every call is waited for with
    `jax.block_until_ready` (a no-op on results that are not JAX arrays)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return first, statistics.median(times), out


def median_s(fn, repeats: int) -> float:
    """Median s of `repeats` calls of `fn()` after one untimed call (allocations, the start-up
    of a thread or process pool)."""
    return timed(fn, repeats=repeats)[1]
