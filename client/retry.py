"""Retries with exponential backoff and full jitter, honouring the server's Retry-After.

Overload answers are retried (HTTP 429 / 503, gRPC RESOURCE_EXHAUSTED / UNAVAILABLE), a
proxy's 500 / 502 / 504 (one without the server's JSON error body: a load balancer, or Ray
Serve's proxy whose replica died), and, optionally, failed connections. Every call of this
API is a pure function of its request (a plan with its seed included), so sending one again
is safe; the server's own 500s are not retried, as they would repeat.
"""

from __future__ import annotations

import email.utils
import random
import time
from dataclasses import dataclass, field


RETRY_AFTER_SPREAD = 0.5
"""With jitter, a server's Retry-After is waited on for up to this share longer."""


@dataclass(frozen=True)
class RetryPolicy:
    """How often and how long to wait between attempts."""

    max_attempts: int = 5
    """Attempts in all, the first included (1: never retry)."""
    base_delay_s: float = 0.1
    """Backoff before the second attempt; doubles (``multiplier``) for each further one."""
    multiplier: float = 2.0
    max_delay_s: float = 5.0
    """Cap of one computed backoff."""
    max_retry_after_s: float = 30.0
    """Cap of a server-sent Retry-After: a server asking for more is waited on this long."""
    retry_connect: bool = True
    """Retry when the connection itself fails (server starting or restarting)."""
    jitter: bool = True
    """Full jitter: wait U(0, backoff) so that many clients do not retry in lockstep."""
    rng: random.Random = field(default_factory=random.Random, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.max_attempts < 1:
            raise ValueError(f"max_attempts must be >= 1, got {self.max_attempts}")
        if self.base_delay_s < 0 or self.max_delay_s < 0 or self.max_retry_after_s < 0 or self.multiplier < 1:
            raise ValueError("delays must be >= 0 and multiplier >= 1")

    def backoff(self, attempt: int, retry_after_s: float | None = None) -> float:
        """Seconds to wait after failed attempt number ``attempt`` (1-based).

        The wait is at least the server's ``retry_after_s``, up to :data:`RETRY_AFTER_SPREAD`
        longer with jitter (capped at ``max_retry_after_s``): the server knows when it will
        have room.
        """
        cap = min(self.max_delay_s, self.base_delay_s * self.multiplier ** max(0, attempt - 1))
        delay = self.rng.uniform(0.0, cap) if self.jitter else cap
        if retry_after_s is not None and retry_after_s > 0:
            # Clients refused together must not all come back together: spread them over
            # [Retry-After, (1 + RETRY_AFTER_SPREAD) x Retry-After].
            wait = float(retry_after_s) * (1.0 + (self.rng.uniform(0.0, RETRY_AFTER_SPREAD) if self.jitter else 0.0))
            delay = max(delay, min(wait, self.max_retry_after_s))
        return delay


NO_RETRY = RetryPolicy(max_attempts=1)


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Seconds from a Retry-After value: delta-seconds (``"2"``, ``"0.5"``) or an HTTP date."""
    if value is None:
        return None
    text = str(value).strip()
    if not text:
        return None
    try:
        return max(0.0, float(text))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(text)
    except (TypeError, ValueError, IndexError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))
