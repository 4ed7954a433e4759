"""The WM-VAE planner client: plan, roll out and score novelty on a server, over HTTP or gRPC.

    import client
    with client.connect("http://127.0.0.1:8000") as c:       # or "grpc://127.0.0.1:50051"
        plan = c.plan(observation, goal, model="granular", novelty_weight=0.25)
        plan.actions          # (T, 4) float32, metres

Arrays in and out are numpy (images uint8 (H, W, 3), latents float32); the client imports
neither torch nor the server's engine. The gRPC transport is imported only when a
``grpc://`` URL is used.
"""

from __future__ import annotations

from typing import Any

from client.base import PlannerClient
from client.errors import ClientError, PlannerError, PlannerTimeout, ProtocolError, ServerUnavailable
from client import results
from client.results import *  # noqa: F403 - every answer type (results.__all__)
from client.retry import NO_RETRY, RetryPolicy

SCHEMES = ("http", "https", "grpc")


def connect(url: str, **kwargs: Any) -> PlannerClient:
    """A client for ``url``: ``http://`` / ``https://`` -> HTTP, ``grpc://`` -> gRPC.

    Keyword arguments go to the transport's constructor (``timeout_s``, ``retry``, ...).
    """
    scheme, sep, _ = url.partition("://")
    if not sep:
        raise ValueError(f"planner URL {url!r} needs a scheme: http://HOST:PORT or grpc://HOST:PORT")
    scheme = scheme.lower()
    if scheme in ("http", "https"):
        from client.http_transport import HttpPlannerClient

        return HttpPlannerClient(url, **kwargs)
    if scheme == "grpc":
        from client.grpc_transport import GrpcPlannerClient

        return GrpcPlannerClient(url, **kwargs)
    raise ValueError(f"unsupported planner URL scheme {scheme!r} in {url!r}; use one of {', '.join(SCHEMES)}")


def __getattr__(name: str) -> Any:
    # The transports as attributes, imported on first use (gRPC is the heavier import).
    if name == "HttpPlannerClient":
        from client.http_transport import HttpPlannerClient

        return HttpPlannerClient
    if name == "GrpcPlannerClient":
        from client.grpc_transport import GrpcPlannerClient

        return GrpcPlannerClient
    raise AttributeError(f"module 'client' has no attribute {name!r}")


__all__ = [
    "ClientError",
    "GrpcPlannerClient",
    "HttpPlannerClient",
    "NO_RETRY",
    "PlannerClient",
    "PlannerError",
    "PlannerTimeout",
    "ProtocolError",
    "RetryPolicy",
    "ServerUnavailable",
    "connect",
    *results.__all__,
]
