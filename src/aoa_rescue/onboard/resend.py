"""Serving the ground's requests for reports again: only those its team's key signed, for this vehicle,
a whole range of report numbers, each request once (its ``id``) and only while fresh (its ``t``, the
operation's GNSS time, within ``RESEND_WINDOW_S`` of the agent's), at a bounded rate; each refusal counted
and a bounded sample logged. (The reporter never queues a report twice either.) ``serve_requests`` is
the subscription that carries them to the agent."""

from __future__ import annotations

import collections
import json
import logging
import math
import time
from collections.abc import Callable
from typing import Any

import aiomqtt

from aoa_rescue.aio import Backoff
from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.report import control_signed

__all__ = [
    "RESEND_BURST",
    "RESEND_MAX_REPORTS",
    "RESEND_RATE_PER_S",
    "RESEND_WINDOW_S",
    "ResendPolicy",
    "resend_body",
    "serve_requests",
]

log = logging.getLogger(__name__)

RESEND_RATE_PER_S = 5.0  # resend requests served per second (the ground asks every 1–5 s per range) …
RESEND_BURST = 40.0  # … with this many at once (one per missing range after an outage)
RESEND_MAX_REPORTS = 10_000  # reports one request may ask for
RESEND_WINDOW_S = 120.0  # a request older (or newer) than this, in GNSS time, is stale; ids kept as long


def resend_body(payload: object) -> dict[str, Any] | None:
    """A resend request's body if it is one: a JSON object whose ``first`` ≤ ``last`` are whole numbers
    of reports (1 … 2⁵³), with an ``id`` (≤ 32 characters) and a finite time ``t``, else None."""
    raw = payload if isinstance(payload, (bytes, bytearray)) else str(payload).encode()
    try:
        body = json.loads(bytes(raw)[:400])
    except (ValueError, RecursionError):
        return None
    if not isinstance(body, dict):
        return None
    first, last, rid, t = body.get("first"), body.get("last"), body.get("id"), body.get("t")
    ok = all(isinstance(x, int) and not isinstance(x, bool) and 1 <= x < 2**53 for x in (first, last))
    ok = ok and isinstance(rid, str) and 0 < len(rid) <= 32
    ok = ok and isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t)
    return body if ok and first <= last else None  # type: ignore[operator]


class ResendPolicy:
    """The rate limit (a token bucket of ``RESEND_BURST`` refilled at ``RESEND_RATE_PER_S``) and the count
    of refused requests."""

    def __init__(self) -> None:
        self.budget, self.at = RESEND_BURST, time.monotonic()
        self.refused = 0
        self._seen: collections.OrderedDict[str, float] = collections.OrderedDict()  # id → its t

    def asked(
        self, payload: object, key: bytes | None, topic: str, now_s: float | None
    ) -> tuple[int, int] | None:
        """The report numbers (first, last) one request on ``topic`` asks for, when it is genuine (signed
        with ``key``, if the team has one), fresh against the agent's GNSS time ``now_s`` and within the
        rate, at most ``RESEND_MAX_REPORTS``; None otherwise, the refusal counted."""
        body = resend_body(payload)
        if body is None:
            self.refuse("malformed")
            return None
        if key is not None and not control_signed(key, topic, body):
            why: str | None = "not signed with the team's key"
        elif (why := self.replayed(body, now_s)) is None and not self.allow():
            why = "over the rate limit"
        if why is not None:
            self.refuse(why)
            return None
        first, last = int(body["first"]), int(body["last"])
        return max(first, 1), min(last, first + RESEND_MAX_REPORTS)

    def replayed(self, body: dict[str, Any], now_s: float | None) -> str | None:
        """Why a genuine request must not be served (None: serve it): outside the window of the agent's
        GNSS time ``now_s`` (None: not known yet), or an id already served. Remembers the id."""
        rid, t = str(body["id"]), float(body["t"])
        if now_s is not None:
            if abs(t - now_s) > RESEND_WINDOW_S:
                return f"stale ({t - now_s:+.0f} s from this vehicle's GNSS time)"
            while self._seen and next(iter(self._seen.values())) < now_s - RESEND_WINDOW_S:
                self._seen.popitem(last=False)
        if rid in self._seen:
            return "replayed (its id was served already)"
        self._seen[rid] = t
        while len(self._seen) > 10 * RESEND_BURST * RESEND_WINDOW_S:  # bounded whatever the clock says
            self._seen.popitem(last=False)
        return None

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


async def serve_requests(
    broker: BrokerAddress,
    client_id: str,
    topic: str,
    on_request: Callable[[object], None],
    on_stray: Callable[[], None],
) -> None:
    """Subscribe to one vehicle's resend topic and hand each request to ``on_request``; a message from
    another topic (a broker that delivers one: amqtt did) goes to ``on_stray``. Reconnects with back-off
    on any broker error; runs until cancelled."""
    backoff = Backoff(0.5)
    while True:
        try:
            async with broker.client(client_id, clean_session=True) as c:
                await c.subscribe(topic, qos=1)
                backoff.reset()
                async for m in c.messages:
                    if str(m.topic) != topic:
                        on_stray()
                        continue
                    on_request(m.payload)
        except aiomqtt.MqttError:
            await backoff.wait()
