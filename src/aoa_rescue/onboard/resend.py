"""Serving the ground's requests for reports again: only those its team's key signed, for this vehicle,
a whole range of report numbers, at a bounded rate; each refusal counted and a bounded sample logged.
(The reporter never queues a report twice, so a replayed request costs nothing on the bus.)"""

from __future__ import annotations

import json
import logging
import time
from typing import Any

__all__ = ["RESEND_BURST", "RESEND_MAX_REPORTS", "RESEND_RATE_PER_S", "ResendPolicy", "resend_body"]

log = logging.getLogger(__name__)

RESEND_RATE_PER_S = 5.0  # resend requests served per second (the ground asks every 1–5 s per range) …
RESEND_BURST = 40.0  # … with this many at once (one per missing range after an outage)
RESEND_MAX_REPORTS = 10_000  # reports one request may ask for


def resend_body(payload: object) -> dict[str, Any] | None:
    """A resend request's body if it is one: a JSON object whose ``first`` ≤ ``last`` are whole numbers
    of reports (1 … 2⁵³), else None."""
    raw = payload if isinstance(payload, (bytes, bytearray)) else str(payload).encode()
    try:
        body = json.loads(bytes(raw)[:400])
    except (ValueError, RecursionError):
        return None
    if not isinstance(body, dict):
        return None
    first, last = body.get("first"), body.get("last")
    ok = all(isinstance(x, int) and not isinstance(x, bool) and 1 <= x < 2**53 for x in (first, last))
    return body if ok and first <= last else None  # type: ignore[operator]


class ResendPolicy:
    """The rate limit (a token bucket of ``RESEND_BURST`` refilled at ``RESEND_RATE_PER_S``) and the count
    of refused requests."""

    def __init__(self) -> None:
        self.budget, self.at = RESEND_BURST, time.monotonic()
        self.refused = 0

    def allow(self) -> bool:
        """One more request may be served now."""
        now = time.monotonic()
        self.budget = min(RESEND_BURST, self.budget + (now - self.at) * RESEND_RATE_PER_S)
        self.at = now
        if self.budget < 1.0:
            return False
        self.budget -= 1.0
        return True

    def refuse(self, why: str) -> None:
        """Count a refusal; log the first few and every thousandth."""
        self.refused += 1
        if self.refused <= 3 or self.refused % 1000 == 0:
            log.warning("refused a resend request: %s (%d refused so far)", why, self.refused)
