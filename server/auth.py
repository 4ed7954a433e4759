"""Who may call: the bearer token check of both transports, and the HTTP Host allowlist."""

from __future__ import annotations

import hmac

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
"""Bind addresses that only this machine can reach."""
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
"""Host header names a loopback server answers to by default (a DNS-rebinding page sends its own)."""


def bearer_matches(header: str, expected: bytes) -> bool:
    """Whether ``Authorization`` value ``header`` is ``Bearer <expected>``."""
    scheme, _, given = header.partition(" ")
    # compare_digest: the time taken does not tell how much of a guess was right.
    return scheme.lower() == "bearer" and hmac.compare_digest(given.strip().encode(), expected)


def default_allowed_hosts(bind_host: str) -> tuple[str, ...] | None:
    """Host names allowed when none are configured: the loopback names on loopback, else any (None)."""
    return LOOPBACK_NAMES if bind_host in LOOPBACK_HOSTS else None


def host_name(header: str) -> str:
    """The name of a Host header value, without the port: 'a.b:80' -> 'a.b', '[::1]:8000' -> '::1'."""
    value = header.strip().lower()
    if value.startswith("["):
        return value[1 : value.find("]")] if "]" in value else value
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


def host_allowed(header: str | None, allowed: tuple[str, ...] | None) -> bool:
    """Whether a request's Host header names this server (``allowed`` None: any; '*' in it: any)."""
    if allowed is None or "*" in allowed:
        return True
    if not header:
        return False
    name = host_name(header)
    return any(name == a or (a.startswith(".") and name.endswith(a)) for a in allowed)
