"""The host's CPU cores: how many this process may use, and a pool of worker processes."""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os


def cpu_count() -> int:
    """Cores this process may run on (os.sched_getaffinity where available)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def process_pool(processes: int) -> concurrent.futures.ProcessPoolExecutor:
    """A pool of `processes` worker processes, started by spawning a fresh interpreter each."""
    # spawn, not fork: the parent runs JAX's threads, which a fork would copy mid-flight
    return concurrent.futures.ProcessPoolExecutor(
        processes, mp_context=multiprocessing.get_context("spawn")
    )
