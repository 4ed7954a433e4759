"""Process-wide settings that CPU inference speed depends on.

glibc's malloc serves every block above its mmap threshold (128 KiB at start, raised on
the fly to at most 32 MiB) with a fresh ``mmap`` and returns it to the system on ``free``;
it also trims the top of the heap as soon as more than 128 KiB lies free there. A CEM
iteration allocates and frees tens of activation tensors of 8 to 25 MiB per predictor call,
so every one of them is faulted in page by page, again and again: about 100,000 minor page
faults (400 MiB zeroed by the kernel) per 5-step rollout of 64 samples, 10 to 25 percent of
its wall time in our measurements (docs/benchmarks-planning.md). :func:`retain_freed_memory` tells malloc to
serve such blocks from the heap and to keep freed memory for reuse. The cost: the process
keeps its peak heap instead of giving it back, as jemalloc or tcmalloc do too.

Set ``WMVAE_MALLOC_TUNING=0`` to leave malloc as it is (for instance under a different
allocator loaded with ``LD_PRELOAD``, or to measure the difference).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import sys

log = logging.getLogger(__name__)

# mallopt(3) parameter numbers from glibc's <malloc.h>.
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3

MMAP_THRESHOLD_BYTES = 1 << 30
"""Blocks below this come from the heap (a predictor call of 1,024 trajectories needs ~400 MiB blocks)."""
TRIM_THRESHOLD_BYTES = (1 << 31) - 1
"""Free memory at the top of the heap kept before trimming (the largest value mallopt takes)."""

_state: dict[str, bool] = {}


def retain_freed_memory() -> bool:
    """Make glibc malloc keep and reuse large freed blocks (idempotent). Returns whether it applied.

    A no-op returning False off Linux/glibc, when ``WMVAE_MALLOC_TUNING=0``, or when glibc
    refuses the values.
    """
    if "applied" in _state:
        return _state["applied"]
    applied = False
    if os.environ.get("WMVAE_MALLOC_TUNING", "1").strip().lower() in ("0", "false", "no", "off"):
        log.info("malloc tuning disabled by WMVAE_MALLOC_TUNING")
    elif sys.platform.startswith("linux"):
        applied = _mallopt_glibc()
    _state["applied"] = applied
    return applied


def _mallopt_glibc() -> bool:
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # musl and other C libraries have no mallopt
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    # Older glibc caps the mmap threshold at 32 MiB (HEAP_MAX_SIZE / 2): fall back to it.
    threshold_ok = any(mallopt(_M_MMAP_THRESHOLD, value) == 1 for value in (MMAP_THRESHOLD_BYTES, 32 << 20))
    trim_ok = mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1
    if threshold_ok and trim_ok:
        log.info("glibc malloc: large freed blocks are kept for reuse (WMVAE_MALLOC_TUNING=0 to disable)")
    return threshold_ok and trim_ok


def release_freed_memory() -> bool:
    """Give the free memory of every malloc arena back to the system (glibc ``malloc_trim(0)``).

    :func:`retain_freed_memory` keeps freed blocks for speed; a server calls this when it
    goes idle after a burst, so that the burst's peak does not stay resident. Returns
    whether anything was released (False off glibc).
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return False
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return bool(trim(0))
