"""The errors the engine and the transports raise, and how each transport reports them.

Every failure a client can act on is a :class:`ServiceError` with a status code named as in
gRPC (``INVALID_ARGUMENT``, ``RESOURCE_EXHAUSTED``, ...). The HTTP app maps the code to an
HTTP status (:data:`HTTP_STATUS`) and a JSON body; the gRPC service aborts with the code of
the same name. The message is the same on both transports and names the offending field.
"""

from __future__ import annotations

import math
from enum import Enum


class Code(str, Enum):
    """Status codes, spelled as gRPC's ``grpc.StatusCode`` names."""

    OK = "OK"
    INVALID_ARGUMENT = "INVALID_ARGUMENT"
    NOT_FOUND = "NOT_FOUND"
    RESOURCE_EXHAUSTED = "RESOURCE_EXHAUSTED"
    DEADLINE_EXCEEDED = "DEADLINE_EXCEEDED"
    CANCELLED = "CANCELLED"
    UNAUTHENTICATED = "UNAUTHENTICATED"
    UNAVAILABLE = "UNAVAILABLE"
    INTERNAL = "INTERNAL"


HTTP_STATUS: dict[Code, int] = {
    Code.OK: 200,
    Code.INVALID_ARGUMENT: 422,
    Code.NOT_FOUND: 404,
    Code.RESOURCE_EXHAUSTED: 429,
    Code.DEADLINE_EXCEEDED: 504,
    # nginx's "client closed request": nobody reads it, but access logs and metrics do.
    Code.CANCELLED: 499,
    Code.UNAUTHENTICATED: 401,
    Code.UNAVAILABLE: 503,
    Code.INTERNAL: 500,
}

CODE_OF_HTTP_STATUS: dict[int, Code] = {status: code for code, status in HTTP_STATUS.items()}
# Statuses that the HTTP framework itself produces.
CODE_OF_HTTP_STATUS.update({400: Code.INVALID_ARGUMENT, 405: Code.NOT_FOUND, 413: Code.RESOURCE_EXHAUSTED, 415: Code.INVALID_ARGUMENT})
MAX_MESSAGE_CHARS = 1000
"""Error messages (and the request values they quote) are cut to this length: a 100 KB
field value is not echoed back, and a gRPC status stays within the metadata limit."""


def clip(text: str | None, limit: int = MAX_MESSAGE_CHARS) -> str | None:
    """``text`` cut to ``limit`` characters, saying how much was cut."""
    if text is None or len(text) <= limit:
        return text
    return f"{text[: limit - 40]}... ({len(text) - limit + 40} more characters)"


def retry_after_header(retry_after_s: float) -> str:
    """The Retry-After value both transports send: whole seconds (HTTP's delta-seconds), >= 1."""
    return str(max(1, math.ceil(retry_after_s)))


class ServiceError(Exception):
    """A request failed in a way the client is told about.

    Attributes:
        code: the status code.
        message: the explanation, naming the field when one is at fault.
        field: the request field at fault (dotted, e.g. ``start_latent.shape``), or None.
        retry_after_s: for overload errors, when a retry may succeed.
    """

    code: Code = Code.INTERNAL

    def __init__(self, message: str, *, field: str | None = None, retry_after_s: float | None = None) -> None:
        message = clip(message)
        super().__init__(message)
        self.message = message
        self.field = clip(field, 200)
        self.retry_after_s = retry_after_s


class InvalidArgument(ServiceError):
    """A request field is missing, malformed or out of bounds."""

    code = Code.INVALID_ARGUMENT

    def __init__(self, field: str, message: str) -> None:
        # The message starts with the field so that a bare gRPC details string is enough.
        super().__init__(message if message.startswith(field) else f"{field}: {message}", field=field)


class QueueFull(ServiceError):
    """The engine's queue is full; retry after ``retry_after_s``."""

    code = Code.RESOURCE_EXHAUSTED


class DeadlineExceeded(ServiceError):
    """The request's deadline passed before its answer was ready."""

    code = Code.DEADLINE_EXCEEDED


class Cancelled(ServiceError):
    """The client went away or cancelled the request."""

    code = Code.CANCELLED


class Unavailable(ServiceError):
    """The server is starting up or draining and takes no new requests."""

    code = Code.UNAVAILABLE


class Unauthenticated(ServiceError):
    """The bearer token is missing or wrong."""

    code = Code.UNAUTHENTICATED


class InternalError(ServiceError):
    """A bug or a model failure; the message says what failed, the log has the traceback."""

    code = Code.INTERNAL
