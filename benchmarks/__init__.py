"""Benchmarks of the toolkit. Run ``python -m benchmarks [NAME ...] [--json] [--quick]``.

Each benchmark is a module ``benchmarks/bench_<name>.py`` with a function
``run(quick: bool) -> dict``. The dict holds the measured numbers and, under ``"baseline"``, what
they are compared with (measured in the same run: these machines are shared and noisy, so results
are reported as ratios against a baseline, never as absolute timed assertions).
"""
from __future__ import annotations

import time


def best_time(fn, repeats: int) -> float:
    """Wall-clock seconds of the fastest of ``repeats`` calls of ``fn()`` (the least disturbed)."""
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best
