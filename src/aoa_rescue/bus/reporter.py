"""A vehicle's report publisher: numbers, signs and buffers every measurement until the broker has it.

Each measurement becomes the vehicle's next report of the operation (``seq`` 1, 2, 3 …), signed with the
team's key. Reports go out at QoS 1, up to ``window`` in flight at once; a report leaves the buffer only
when its PUBACK arrives (aiomqtt's ``publish`` returns then). If the broker goes away, the reporter
reconnects with back-off and re-sends what was not acknowledged, so a broker restart loses nothing (a
report whose PUBACK was lost is sent again: the collector drops the duplicate). The vehicle's retained
status (``{"state": "online", "last_seq": N}``, last will ``{"state": "offline"}``) tells the ground how
many reports the vehicle has made, so it can count the ones that never arrived.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import os
import secrets
from collections.abc import Callable

import aiomqtt

from aoa_rescue.aio import Backoff
from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.report import Measurement, ToaReport, control_sig, status_topic, toa_topic

__all__ = ["Reporter", "status_payload"]

log = logging.getLogger(__name__)


def status_payload(
    state: str,
    last_seq: int | None = None,
    health: dict[str, str] | None = None,
    *,
    key: bytes | None = None,
    topic: str = "",
    time_s: float | None = None,
) -> bytes:
    """The JSON of a vehicle's status topic (``health``: the onboard agent's sensor and time source),
    signed with the team's ``key`` over ``topic`` and body: the ground trusts a status (the count of
    reports made, which drives completeness and resend requests) only when its team's key signed it."""
    body: dict[str, object] = {"state": state}
    if last_seq is not None:
        body["last_seq"] = last_seq
    if health:
        body["health"] = dict(health)
    if time_s is not None:  # the vehicle's GNSS time: a ground without MAVLink (``collect``) keeps it
        body["t"] = round(time_s, 3)
    if key is not None:
        body["sig"] = control_sig(key, topic, body)
    return json.dumps(body, sort_keys=True).encode()


class Reporter:
    """Publishes one vehicle's reports of one operation (see the module docstring)."""

    def __init__(
        self,
        address: BrokerAddress,
        op: str,
        team: str,
        vehicle: str,
        key: bytes | None = None,
        retry_s: float = 0.2,
        window: int = 16,
        on_acked: Callable[[ToaReport], None] | None = None,
        gnss_time: Callable[[], float | None] | None = None,
    ) -> None:
        self.address, self.op, self.team, self.vehicle = address, op, team, vehicle
        self.key, self.retry_s, self.window, self.on_acked = key, retry_s, window, on_acked
        self.gnss_time = gnss_time
        self._pending: collections.deque[ToaReport] = collections.deque()
        self._queued: collections.Counter[int] = collections.Counter()  # seq → times in ``_pending``
        self.skipped_resends = 0  # asked again while still queued: not queued twice
        self._wake = asyncio.Event()
        self.last_seq = 0
        self.published = 0
        self.reconnects = 0
        self.connected = False
        self._announced: tuple[int, str] | None = None
        self.health: dict[str, str] = {}
        self.client_id = f"aoa-{op}-{team}-{vehicle}-{os.getpid()}-{secrets.token_hex(2)}"

    @property
    def pending(self) -> int:
        """Reports not yet acknowledged by the broker."""
        return len(self._pending)

    def submit(self, m: Measurement) -> ToaReport:
        """Number, sign and queue a measurement (never blocks; safe from a sensor callback)."""
        self.last_seq += 1
        r = ToaReport.of(m, self.op, self.last_seq)
        r = r.signed(self.key) if self.key is not None else r
        self._queue(r)
        return r

    def send_numbered(self, r: ToaReport) -> None:
        """Queue a report numbered (and signed) elsewhere, by a durable outbox; it counts as made."""
        self.last_seq = max(self.last_seq, r.seq)
        self.resend(r)

    def set_health(self, **health: str) -> None:
        """Update the health fields of the retained status (announced on the next drain)."""
        self.health.update(health)
        self._wake.set()

    def resend(self, r: ToaReport) -> None:
        """Queue an already numbered report again (the ground asked for it, or it may not have arrived);
        one still waiting in the queue is not queued twice (replayed or repeated requests cost nothing)."""
        if self._queued[r.seq]:
            self.skipped_resends += 1
            return
        self._queue(r)

    def _queue(self, r: ToaReport) -> None:
        self._pending.append(r)
        self._queued[r.seq] += 1
        self._wake.set()

    async def run(self) -> None:
        """Connect, publish the status, drain the buffer; reconnect on any broker error. Runs until cancelled."""
        offline = status_payload("offline", key=self.key, topic=self._status)
        will = aiomqtt.Will(self._status, offline, qos=1, retain=True)
        backoff = Backoff(self.retry_s)
        while True:
            try:
                async with self.address.client(self.client_id, clean_session=True, will=will) as c:
                    self.connected = True
                    backoff.reset()
                    self._announced = None
                    await self._announce(c)
                    await self._drain(c)
            except aiomqtt.MqttError as exc:
                self.connected = False
                self.reconnects += 1
                log.info(
                    "%s/%s: broker unavailable (%s); %d reports buffered",
                    self.team,
                    self.vehicle,
                    exc,
                    len(self._pending),
                )
                await backoff.wait()

    @property
    def _status(self) -> str:
        return status_topic(self.op, self.team, self.vehicle)

    async def _announce(self, c: aiomqtt.Client) -> None:
        now = (self.last_seq, json.dumps(self.health, sort_keys=True))
        if self._announced != now:
            t = None if self.gnss_time is None else self.gnss_time()
            body = status_payload("online", now[0], self.health, key=self.key, topic=self._status, time_s=t)
            await c.publish(self._status, body, qos=1, retain=True, timeout=5.0)
            self._announced = now

    async def _drain(self, c: aiomqtt.Client) -> None:
        topic = toa_topic(self.op, self.team, self.vehicle)
        while True:
            while self._pending:
                batch = [self._pending[i] for i in range(min(self.window, len(self._pending)))]
                await asyncio.gather(*(c.publish(topic, r.to_json(), qos=1, timeout=5.0) for r in batch))
                for r in batch:
                    self._pending.popleft()
                    self._queued[r.seq] -= 1
                    if not self._queued[r.seq]:
                        del self._queued[r.seq]
                    if self.on_acked is not None:
                        self.on_acked(r)
                self.published += len(batch)
            await self._announce(c)
            self._wake.clear()
            if not self._pending:
                await self._wake.wait()

    async def flush(self, timeout_s: float) -> bool:
        """Wait until every report is acknowledged and announced; False on timeout."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while (self._pending or (self._announced or (-1, ""))[0] != self.last_seq) and loop.time() < deadline:
            await asyncio.sleep(0.02)
        return not self._pending
