"""When to retry a request, and how long to wait: one policy for the sync and async clients.

What is retried (each client sends, this module decides):

- **connect errors** (:class:`httpx.ConnectError`, :class:`httpx.ConnectTimeout`): the
  request never reached the service;
- **503 Service Unavailable** (queue full, shutting down, model loading): the service
  refused the request before doing any work; its ``Retry-After`` is honoured.

Nothing else: never a 4xx (the same request would be refused again), nor a read timeout
(the service may still be working on it, and the same cloud would take as long again).
Every route of the service is safe to retry: ``GET`` routes read state, and
``POST /v1/grasps`` has no side effect (it computes grasps and stores nothing), so sending
it twice cannot do harm.

The wait before retry ``n`` (0 for the first retry) is ``min(initial_delay * 2**n,
max_delay)`` shortened by a random fraction of up to ``jitter`` (so that clients refused
together do not come back together); a 503 with ``Retry-After: s`` waits ``s`` seconds
instead when ``0 <= s <= max_retry_after``.
"""

from __future__ import annotations

import asyncio
import email.utils
import random
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass

import httpx

from ._constants import (
    DEFAULT_MAX_RETRIES,
    INITIAL_RETRY_DELAY_S,
    MAX_RETRY_AFTER_S,
    MAX_RETRY_DELAY_S,
    RETRY_JITTER,
)

__all__ = ["RetryPolicy", "parse_retry_after"]

#: Transport errors after which the request certainly did not reach the service.
RETRYABLE_ERRORS: tuple[type[Exception], ...] = (httpx.ConnectError, httpx.ConnectTimeout)
#: Statuses that are retried.
RETRYABLE_STATUSES = frozenset({503})


@dataclass(frozen=True)
class RetryPolicy:
    """Retries with exponential backoff and jitter (module docstring: what and when).

    Args:
        max_retries: retries after the first try; 0 disables retrying.
        initial_delay: seconds before the first retry (before jitter).
        max_delay: cap of the exponential backoff, seconds.
        jitter: the largest fraction of a backoff removed at random, in ``[0, 1]``.
        max_retry_after: the longest ``Retry-After`` honoured, seconds.
        random: ``() -> [0, 1)``, the jitter's source (tests make it fixed).
        sleep: how the sync client waits (tests record instead of sleeping).
        async_sleep: how the async client waits.
    """

    max_retries: int = DEFAULT_MAX_RETRIES
    initial_delay: float = INITIAL_RETRY_DELAY_S
    max_delay: float = MAX_RETRY_DELAY_S
    jitter: float = RETRY_JITTER
    max_retry_after: float = MAX_RETRY_AFTER_S
    random: Callable[[], float] = random.random
    sleep: Callable[[float], None] = time.sleep
    async_sleep: Callable[[float], Awaitable[None]] = asyncio.sleep

    def __post_init__(self) -> None:
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}")
        if not 0.0 <= self.jitter <= 1.0:
            raise ValueError(f"jitter must lie in [0, 1], got {self.jitter}")
        if self.initial_delay < 0 or self.max_delay < 0:
            raise ValueError("retry delays must be >= 0")

    def backoff(self, retries_taken: int) -> float:
        """Seconds before retry ``retries_taken`` (0-based) without a ``Retry-After``."""
        base = min(self.initial_delay * 2.0**retries_taken, self.max_delay)
        return base * (1.0 - self.jitter * self.random())

    def next_delay(self, retries_taken: int, outcome: httpx.Response | Exception) -> float | None:
        """Seconds to wait before trying again, or ``None`` when ``outcome`` is final.

        ``outcome`` is the answer of the last try, or the transport error it raised.
        Final: a success or any non-retryable answer or error, or no retries left.
        """
        if retries_taken >= self.max_retries:
            return None
        if isinstance(outcome, Exception):
            return self.backoff(retries_taken) if isinstance(outcome, RETRYABLE_ERRORS) else None
        if outcome.status_code not in RETRYABLE_STATUSES:
            return None
        after = parse_retry_after(outcome.headers.get("retry-after"))
        if after is not None and 0.0 <= after <= self.max_retry_after:
            return after
        return self.backoff(retries_taken)


def parse_retry_after(value: str | None, *, now: float | None = None) -> float | None:
    """``Retry-After`` in seconds: delay-seconds (``"5"``, ``"0.5"``) or an HTTP date; ``None``
    when absent or unreadable. ``now`` (epoch seconds) is for tests."""
    if value is None:
        return None
    text = value.strip()
    try:
        return float(text)
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(text)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return max(0.0, when.timestamp() - (time.time() if now is None else now))
