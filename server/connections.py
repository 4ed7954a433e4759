"""Connection limits of the two transports: read deadlines, a connection cap, quiet accept errors.

uvicorn times out idle keep-alive connections but nothing else: a client that opens a
connection and sends nothing, or trickles its headers or body a byte at a time
(slowloris), holds a socket and a file descriptor for ever. :class:`ConnectionGuard`, on
uvicorn's httptools or h11 protocol, gives every request a deadline for arriving in full
(headers and body) and closes the connection when it passes; beyond a cap of connections, a
new one evicts the oldest that is not being served, so that the process keeps file
descriptors, and its health checks keep answering, whatever idle or slow clients do.

When descriptors run out all the same, asyncio reports every failed ``accept()`` with a
traceback; :func:`install_accept_error_filter` logs one line per interval instead.
"""

from __future__ import annotations

import asyncio
import errno
import logging
import resource
import time
from typing import Any

from uvicorn.protocols.http.h11_impl import H11Protocol

try:  # the C parser (a dependency); h11, pure Python, is the fallback
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
except ImportError:  # pragma: no cover - httptools not installed
    HttpToolsProtocol = None

log = logging.getLogger(__name__)

FD_RESERVE = 256
"""File descriptors kept free of client connections (models, logs, the engine, gRPC internals)."""
MAX_CONNECTIONS_CAP = 8192
ACCEPT_LOG_INTERVAL_S = 10.0


def raise_open_file_limit() -> int:
    """Raise this process's soft open-file limit to its hard limit; returns the soft limit now."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    target = hard if hard != resource.RLIM_INFINITY else max(soft, 65536)
    if soft < target:
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    return soft


HTTP_SHARE = 0.25
"""HTTP's share of the descriptors left for connections; gRPC gets the rest."""


def default_max_connections(open_file_limit: int) -> tuple[int, int]:
    """Connections (HTTP, gRPC) that the open-file limit allows, the two transports sharing it.

    The shares are uneven on purpose: at its cap HTTP makes room by evicting an idle or slow
    connection, so a smaller cap only recycles sockets, while gRPC (whose core has no such
    eviction) refuses every new connection there, health checks included."""
    room = max(0, open_file_limit - FD_RESERVE)
    http = max(64, min(MAX_CONNECTIONS_CAP, int(room * HTTP_SHARE)))
    grpc = max(64, min(MAX_CONNECTIONS_CAP, room - http))
    return http, grpc


HTTP_PARSERS = ("httptools", "h11")
"""uvicorn's HTTP protocols: httptools (C, the default where installed) and h11 (pure Python)."""


def default_http_parser() -> str:
    return "httptools" if HttpToolsProtocol is not None else "h11"


def guarded_protocol(request_timeout_s: float, max_connections: int, on_close: Any = None, parser: str | None = None) -> type:
    """A uvicorn HTTP protocol class (``parser``: :data:`HTTP_PARSERS`, default the fastest
    installed) whose requests must arrive within ``request_timeout_s`` and whose server holds
    at most ``max_connections`` connections. ``on_close(reason)`` counts closures."""
    parser = parser or default_http_parser()
    if parser not in HTTP_PARSERS:
        raise ValueError(f"--http-parser: {parser!r} is not one of {', '.join(HTTP_PARSERS)}")
    if parser == "httptools" and HttpToolsProtocol is None:
        raise ValueError("--http-parser httptools: the httptools package is not installed (pip install httptools)")
    base = HttpToolsProtocol if parser == "httptools" else H11Protocol

    class Guarded(ConnectionGuard, base):
        pass

    Guarded.request_timeout_s = request_timeout_s
    Guarded.max_connections = max_connections
    Guarded.on_close = staticmethod(on_close or (lambda reason: None))
    return Guarded


class ConnectionGuard:
    """A per-request read deadline and a connection cap, mixed into one of uvicorn's HTTP
    protocols (both keep ``connections``, ``cycle``, ``transport`` and ``loop`` alike)."""

    request_timeout_s: float = 10.0
    max_connections: int = 1024
    on_close: Any = staticmethod(lambda reason: None)
    _read_deadline: asyncio.TimerHandle | None = None
    _opened_at: float = 0.0

    def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
        over = len(self.connections) >= self.max_connections
        super().connection_made(transport)
        self._opened_at = time.monotonic()
        if over:
            # Make room by closing the oldest connection that is not being served (idle, or
            # still sending its request): a health probe gets in even when slow clients fill
            # the cap. Only when every connection is being served is the new one closed.
            victim = min((c for c in self.connections if c is not self and c._waiting()), key=_opened_at, default=None)
            if victim is None:
                self.on_close("max_connections")
                transport.close()
                return
            self.on_close("evicted")
            victim.transport.close()
        self._arm_read_deadline()

    def _waiting(self) -> bool:
        """Whether no handler runs for this connection: idle, or its request still arriving."""
        return self.cycle is None or self.cycle.response_complete or self.cycle.more_body

    def data_received(self, data: bytes) -> None:
        if self._read_deadline is None and (self.cycle is None or self.cycle.response_complete):
            self._arm_read_deadline()  # the first bytes of the next request on a kept-alive connection
        super().data_received(data)
        if self.cycle is not None and not self.cycle.more_body and not self.cycle.response_complete:
            self._cancel_read_deadline()  # the whole request is in: the handler's time is not limited here

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_read_deadline()
        super().connection_lost(exc)

    def _arm_read_deadline(self) -> None:
        self._cancel_read_deadline()
        self._read_deadline = self.loop.call_later(self.request_timeout_s, self._read_timed_out)

    def _cancel_read_deadline(self) -> None:
        if self._read_deadline is not None:
            self._read_deadline.cancel()
            self._read_deadline = None

    def _read_timed_out(self) -> None:
        self._read_deadline = None
        if not self.transport.is_closing():
            self.on_close("read_timeout")
            self.transport.close()


def _opened_at(protocol: Any) -> float:
    return getattr(protocol, "_opened_at", 0.0)


def install_accept_error_filter(loop: asyncio.AbstractEventLoop, interval_s: float = ACCEPT_LOG_INTERVAL_S) -> None:
    """Log failed accept() calls (out of file descriptors) once per ``interval_s``, without tracebacks."""
    previous = loop.get_exception_handler()
    state = {"last": -float("inf"), "suppressed": 0}
    resource_errors = {errno.EMFILE, errno.ENFILE, errno.ENOBUFS, errno.ENOMEM}

    def handler(loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        exc = context.get("exception")
        if "accept" in str(context.get("message", "")) and isinstance(exc, OSError) and exc.errno in resource_errors:
            now = time.monotonic()
            if now - state["last"] < interval_s:
                state["suppressed"] += 1
                return
            log.warning("accept() failed: %s (%d more in the last %.0f s); raise the open-file limit or lower "
                        "--max-connections", exc, state["suppressed"], interval_s)
            state["last"], state["suppressed"] = now, 0
            return
        if previous is not None:
            previous(loop, context)
        else:
            loop.default_exception_handler(context)

    loop.set_exception_handler(handler)
