"""Connecting to a Ray cluster: the episode fan-out of ``collect`` / ``bench --ray``
(``sim_runner/fanout.py``) and the served replicas of ``serve --ray`` (``server/ray_serve.py``).

Ray is an optional extra and is imported only here, when asked for.
"""

from __future__ import annotations

import socket
from typing import Any

LOCAL = "local"
"""``--ray`` without an address: the cluster RAY_ADDRESS names, else a new one on this machine."""

INSTALL_HINT = 'pip install -e ".[ray]"'
CONNECT_TIMEOUT_S = 5.0

_connected_to: str | None = None
"""The ``--ray`` address this process's Ray connection was made with."""


def connect_ray(address: str, module: str = "ray") -> Any:
    """Connect this process to the cluster at ``address`` (or :data:`LOCAL`); returns ``module``
    imported (``ray``, or ``ray.serve`` for the serving extra). ValueError naming the address or
    the missing install otherwise."""
    global _connected_to
    import importlib

    try:
        ray = importlib.import_module("ray")
        wanted = importlib.import_module(module)
    except ImportError:
        raise ValueError(f"--ray needs {module}, which is not installed: {INSTALL_HINT}") from None
    if ray.is_initialized() and _connected_to != address:
        ray.shutdown()  # connected elsewhere (an earlier command in this process)
    if not ray.is_initialized():
        _check_reachable(address)
        try:
            ray.init(address=None if address == LOCAL else address, include_dashboard=False, log_to_driver=False)
        except (ConnectionError, ValueError, RuntimeError) as exc:
            raise ValueError(f"--ray {address}: cannot connect to the Ray cluster: {exc}") from None
        _connected_to = address
    return wanted


def _check_reachable(address: str) -> None:
    """Refuse at once a HOST:PORT nothing listens on (``ray.init`` would retry for minutes)."""
    host, sep, port = address.rpartition(":")
    if address == LOCAL or "://" in address or not sep or not port.isdigit():
        return  # a local cluster, "auto", or a ray:// client address: Ray resolves those
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise ValueError(f"--ray {address}: no Ray cluster answers there ({exc}); start one with `ray start --head`") from None
