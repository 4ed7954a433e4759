"""CPU sets for the server's threads: compute on some cores, input and output on the others.

The engine's torch threads and the event loops that accept, refuse and answer requests
otherwise compete for the same cores. ``wmvae serve --io-cpus A --compute-cpus B``
pins the threads that exist and start at serve time (event loops, gRPC, the decode pool) to
A and the engine's worker to B; the worker's OpenMP team is started by the worker itself, so
it inherits B. Linux only (``os.sched_setaffinity``). On 2 cores shared with the clients it
cost goodput and did not shorten the refusals' tail enough (docs/benchmarks.md, reliability).
"""

from __future__ import annotations

import os


def parse_cpu_list(text: str, option: str) -> frozenset[int]:
    """``"0,2-3"`` -> {0, 2, 3}, CPUs that exist on this machine; else a ValueError naming ``option``."""
    if not hasattr(os, "sched_setaffinity"):
        raise ValueError(f"{option}: CPU affinity is not supported on this platform")
    cpus: set[int] = set()
    for part in (p.strip() for p in str(text).split(",")):
        try:
            low, _, high = part.partition("-")
            first, last = int(low), int(high or low)
        except ValueError:
            raise ValueError(f"{option}: {text!r} is not a CPU list like 0,2-3") from None
        if first < 0 or last < first:
            raise ValueError(f"{option}: {part!r} is not a CPU range")
        cpus.update(range(first, last + 1))
    count = os.cpu_count() or 1
    if max(cpus) >= count:
        raise ValueError(f"{option}: CPU {max(cpus)} does not exist (this machine has 0-{count - 1})")
    return frozenset(cpus)


def pin_current_thread(cpus: frozenset[int] | None) -> None:
    """Run the calling thread (and the threads it starts from now on) on ``cpus``; the set may
    be wider than the process's own (a server started under ``taskset`` can leave it)."""
    if cpus:
        try:
            os.sched_setaffinity(0, cpus)
        except OSError as exc:
            raise ValueError(f"cannot run on CPUs {sorted(cpus)}: {exc.strerror} (outside this container's cpuset?)") from None
