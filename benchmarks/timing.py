"""Timing helpers shared by the benchmark scripts (run them as ``python benchmarks/NAME.py``)."""

from __future__ import annotations

import statistics
import time
from typing import Callable

import torch


def median_s(fn: Callable[[], object], repeats: int, warmup: bool = True) -> float:
    """Median wall seconds of ``repeats`` calls of ``fn``, after one untimed warm-up call."""
    if warmup:
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def matmul_gflops(dtype: torch.dtype, repeats: int = 3, n: int = 4096) -> float:
    """GFLOP/s of an n^3 matmul in ``dtype``: the machine's reference rate in the same run."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    return 2 * n**3 / median_s(lambda: a @ b, repeats) / 1e9
