"""Wall-clock timing of a callable for the benchmarks (they print figures; tests never assert
them)."""
from __future__ import annotations

import statistics
import time

import numpy as np


def median_ms(fn, runs: int, warmup: int) -> tuple[float, float]:
    """(median, 90th percentile) ms of `runs` calls after `warmup` untimed ones."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(runs):
        start = time.perf_counter()
        fn()
        times.append((time.perf_counter() - start) * 1e3)
    return statistics.median(times), float(np.percentile(times, 90))
