"""The benchmarks' one timing helper: wall-clock seconds of repeated calls after a warm-up.

Every ``scripts/bench_*.py`` times through :func:`wall_times` (``best_time_s`` is its
best-of-n form for a jitted function); a call must block until its result is ready.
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
