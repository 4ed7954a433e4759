"""Awaiting an engine ticket from a transport's event loop, giving its place up when the client leaves."""

from __future__ import annotations

import asyncio
import time
from typing import Any, Awaitable, Callable

from server.errors import Cancelled, DeadlineExceeded
from server.tickets import Ticket


async def await_ticket(
    ticket: Ticket,
    *,
    deadline_at: float | None = None,
    disconnected: Callable[[], Awaitable[bool]] | None = None,
    poll_s: float = 0.05,
) -> Any:
    """The ticket's result (or its ServiceError raised).

    The ticket is cancelled, which frees its place in the engine, when ``deadline_at``
    (a ``time.perf_counter()`` value) passes, when the awaiting task is cancelled (a gRPC
    call cancelled or past its gRPC deadline), or when ``disconnected()`` turns true (an
    HTTP client that closed its connection), checked every ``poll_s`` seconds. The engine
    checks deadlines too, but only between two CEM iterations; this wait is exact.
    """
    future = asyncio.wrap_future(ticket.future)
    # When this wait gives up, nobody reads the future's outcome; reading it here keeps
    # asyncio from logging "exception was never retrieved".
    future.add_done_callback(lambda f: f.cancelled() or f.exception())
    try:
        while True:
            timeout = poll_s if disconnected is not None else None
            if deadline_at is not None:
                left = deadline_at - time.perf_counter()
                if left <= 0:
                    error = DeadlineExceeded("the request's deadline passed before its answer was ready")
                    ticket.cancel(error, reason="deadline")
                    raise error
                timeout = left if timeout is None else min(timeout, left)
            done, _ = await asyncio.wait({future}, timeout=timeout)
            if done:
                return future.result()
            if disconnected is not None and await disconnected():
                ticket.cancel(Cancelled("the client disconnected"), reason="cancelled")
                raise Cancelled("the client disconnected")
    except asyncio.CancelledError:
        ticket.cancel()
        raise
