"""Timing helpers shared by the benchmark scripts."""

from __future__ import annotations

import json
import time


def best_time(fn, repeat: int = 5, warmup: int = 1) -> float:
    """The fastest of ``repeat`` calls of ``fn`` (after ``warmup`` untimed calls), in seconds."""
    for _ in range(warmup):
        fn()
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def emit(**fields) -> None:
    """Print one JSON line."""
    print(json.dumps(fields), flush=True)
