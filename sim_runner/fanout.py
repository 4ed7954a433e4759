"""Episodes as Ray tasks over a cluster's CPUs: ``wmvae collect --ray`` and ``wmvae bench --ray``.

    ray start --head --port 6379                  # on the first machine
    ray start --address HEAD_IP:6379              # on every other one
    wmvae collect ... --ray HEAD_IP:6379          # or --ray alone: the cluster of RAY_ADDRESS, else a local one

Each task takes one CPU and runs one episode with the same seeds as a local run, so the data
sets and ``results.jsonl`` rows are the same; the command that fans out still writes every
result itself, so a killed run resumes as a local one does. Scenes that replay exactly only in
a fresh process (Cloth) get a fresh worker process per task (``max_calls=1``).

Every node needs the project installed, and for ``bench`` it must reach the server's address
(not 127.0.0.1 across machines) and share the ``--out`` directory if the episodes write files
(figures, GIFs, videos, ``--record-data``): each node writes those where it runs.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Any, Callable, Iterable, Iterator

from wmvae.cluster import LOCAL, connect_ray


def add_ray_argument(parser: Any, same: str, more: str = "") -> None:
    """The ``--ray [ADDRESS]`` option of ``collect`` and ``bench``; ``same`` says what stays the
    same as a local run, ``more`` what a cluster needs besides."""
    parser.add_argument(
        "--ray", nargs="?", const=LOCAL, default=None, metavar="ADDRESS",
        help=f"run the episodes as Ray tasks over a cluster's CPUs ({same} is the same): ADDRESS of a running "
        f"cluster (e.g. 10.0.0.1:6379), or none for RAY_ADDRESS's, else a local one{more}",
    )


def _on_node(fn: Callable[..., Any], args: tuple) -> tuple[str, Any]:
    """Run ``fn(*args)`` in a Ray worker; returns (the node's id, the result)."""
    import ray

    return ray.get_runtime_context().get_node_id(), fn(*args)


class RayFanout:
    """Runs functions as one-CPU Ray tasks and counts, per node, the tasks it ran."""

    def __init__(self, address: str) -> None:
        self._ray = ray = connect_ray(address)
        self._plain = ray.remote(num_cpus=1)(_on_node)
        self._fresh = ray.remote(num_cpus=1, max_calls=1)(_on_node)
        self.tasks_per_node: Counter[str] = Counter()
        self.started = time.perf_counter()

    @property
    def cpus(self) -> int:
        """CPUs of the cluster (how many tasks run at once)."""
        return int(self._ray.cluster_resources().get("CPU", 1))

    def _submit(self, fn: Callable[..., Any], args: tuple, fresh: bool) -> Any:
        return (self._fresh if fresh else self._plain).remote(fn, args)

    def run(self, fn: Callable[..., Any], *args: Any, fresh: bool = False) -> Any:
        """``fn(*args)`` on some node of the cluster; its exception is raised here as itself."""
        node, result = self._get(self._submit(fn, args, fresh))
        self.tasks_per_node[node] += 1
        return result

    def map_unordered(self, fn: Callable[..., Any], items: Iterable[tuple], fresh: bool = False) -> Iterator[Any]:
        """``fn(*item)`` for every item, yielded as they finish; the rest are cancelled when the
        caller stops early (an exception, a stop after N)."""
        pending = [self._submit(fn, tuple(item), fresh) for item in items]
        try:
            while pending:
                ready, pending = self._ray.wait(pending, num_returns=1)
                node, result = self._get(ready[0])
                self.tasks_per_node[node] += 1
                yield result
        finally:
            for ref in pending:
                self._ray.cancel(ref, force=True)

    def _get(self, ref: Any) -> Any:
        try:
            return self._ray.get(ref)
        except self._ray.exceptions.RayTaskError as exc:
            # The task's own exception (a diverged scene, a refused request), not Ray's wrapper.
            if isinstance(getattr(exc, "cause", None), BaseException):
                raise exc.cause from None
            raise

    def throughput_lines(self, unit: str) -> list[str]:
        """One line per node: the tasks it ran and their rate over the wall time so far."""
        minutes = max(time.perf_counter() - self.started, 1e-9) / 60.0
        return [f"node {node[:12]}: {n} {unit} ({n / minutes:.1f}/min)" for node, n in sorted(self.tasks_per_node.items())]
