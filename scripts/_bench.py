"""The benchmarks' one timing helper: wall-clock seconds of repeated calls after a warm-up.

Every ``scripts/bench_*.py`` times through :func:`wall_times` (``best_time_s`` is its
best-of-n form for a jitted function); a call must block until its result is ready.
:func:`host_devices` gives a CPU more than one JAX device before JAX starts (a plan split over
a CPU's cores, ``bench_cem.py --devices``).
"""

from __future__ import annotations

import time
from typing import Callable


def wall_times(call: Callable[[], object], n: int, warmup: int = 1) -> list[float]:
    """Seconds of each of ``n`` calls of ``call()`` after ``warmup`` untimed ones (compilation)."""
    for _ in range(warmup):
        call()
    ts = []
    for _ in range(n):
        t = time.perf_counter()
        call()
        ts.append(time.perf_counter() - t)
    return ts


def best_time_s(f, x, n: int = 10) -> float:
    """Fastest of ``n`` timed calls of the jitted ``f(x)`` after one warm-up call."""
    return min(wall_times(lambda: f(x).block_until_ready(), n))


def host_devices(n: int) -> None:
    """Let a CPU show ``n`` devices: XLA:CPU runs one plan's rollout on one core, and its host
    devices (one thread each) are how a split plan reaches the others. Must run before JAX
    starts its backends; a count already in ``XLA_FLAGS`` is left as it is. (On a GPU machine
    the host devices are extra CPU devices; ``jax.devices()`` still lists the GPUs.)"""
    import os

    flags = os.environ.get("XLA_FLAGS", "")
    if "xla_force_host_platform_device_count" not in flags:
        os.environ["XLA_FLAGS"] = f"{flags} --xla_force_host_platform_device_count={n}".strip()
