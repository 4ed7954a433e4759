"""Exceptions raised by the planner client.

Every failure the caller can act on has its own class; all derive from :class:`ClientError`
so that ``except client.ClientError`` catches them together. Messages are built when shown,
so that the retry loop can record how many attempts were made.
"""

from __future__ import annotations


class ClientError(Exception):
    """Base class of every error the planner client raises."""


class PlannerError(ClientError):
    """The server answered with an error (HTTP 4xx/5xx or a non-OK gRPC status).

    ``status`` is the HTTP status code (for gRPC: the HTTP code that the gRPC status maps
    to, e.g. 422 for INVALID_ARGUMENT); ``code`` is the server's symbolic code where it
    gave one (gRPC status name, or the ``code`` field of the HTTP error body); ``message``
    is the server's own explanation; ``retry_after_s`` the wait it asked for, if any.
    """

    def __init__(
        self, status: int, message: str, *, code: str = "", url: str = "", attempts: int = 1, retry_after_s: float | None = None,
        from_gateway: bool = False,
    ) -> None:
        super().__init__(status, message)
        self.status = int(status)
        self.message = str(message)
        self.code = str(code)
        self.url = str(url)
        self.attempts = int(attempts)
        self.retry_after_s = retry_after_s
        self.from_gateway = bool(from_gateway)
        """The answer lacks the server's JSON error body: a proxy in front of it gave it."""

    @property
    def retryable(self) -> bool:
        """True for overload answers (429 / 503) that a later attempt may get past, and for a
        proxy's 500 / 502 / 504 (a load balancer, or Ray Serve's proxy whose replica died):
        every call of this API is a pure function of its request, so resending it is safe. The
        server's own 500s (with its JSON error body) are not retried: they would repeat."""
        return self.status in (429, 503) or (self.from_gateway and self.status in (500, 502, 504))

    def __str__(self) -> str:
        where = f" from {self.url}" if self.url else ""
        tag = f" {self.code}" if self.code else ""
        tries = f" (after {self.attempts} attempts)" if self.attempts > 1 else ""
        return f"server error {self.status}{tag}{where}: {self.message}{tries}"


class ServerUnavailable(ClientError):
    """No server answered at ``url`` (connection refused, DNS failure, reset before an answer)."""

    def __init__(self, url: str, reason: str = "", *, attempts: int = 1) -> None:
        super().__init__(url, reason)
        self.url = url
        self.reason = reason
        self.attempts = int(attempts)

    def __str__(self) -> str:
        tries = f" after {self.attempts} attempts" if self.attempts > 1 else ""
        detail = f": {self.reason}" if self.reason else ""
        return f"planner server at {self.url} is unreachable{tries}{detail}"


class PlannerTimeout(ClientError):
    """The server did not answer within the request's timeout."""

    def __init__(self, url: str, timeout_s: float, operation: str = "") -> None:
        super().__init__(url, timeout_s, operation)
        self.url = url
        self.timeout_s = float(timeout_s)
        self.operation = operation

    def __str__(self) -> str:
        what = f"{self.operation} " if self.operation else ""
        return f"{what}request to {self.url} timed out after {self.timeout_s:g} s"


class ProtocolError(ClientError):
    """The server's answer could not be understood (wrong shape, missing field, bad encoding)."""
