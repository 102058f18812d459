"""A vehicle's report publisher: buffers every report and re-sends it until the broker acknowledges it.

Reports go out at QoS 1; a report leaves the buffer only when its PUBACK arrives (aiomqtt's ``publish``
returns then). If the broker goes away, the reporter reconnects with back-off and carries on from the
report it was sending, so a broker restart loses nothing (a report whose PUBACK was lost is sent again:
the collector drops the duplicate). The vehicle's status topic is retained, with last-will ``offline``.
"""

from __future__ import annotations

import asyncio
import collections
import logging

import aiomqtt

from .broker import BrokerAddress
from .report import ToaReport, status_topic, toa_topic

__all__ = ["Reporter"]

log = logging.getLogger(__name__)


class Reporter:
    """Publishes one vehicle's reports (see the module docstring)."""

    def __init__(
        self, address: BrokerAddress, team: str, vehicle: str, key: bytes | None = None, retry_s: float = 0.2
    ) -> None:
        self.address, self.team, self.vehicle, self.key, self.retry_s = address, team, vehicle, key, retry_s
        self._pending: collections.deque[ToaReport] = collections.deque()
        self._wake = asyncio.Event()
        self.published = 0
        self.reconnects = 0
        self.connected = False

    @property
    def pending(self) -> int:
        """Reports not yet acknowledged by the broker."""
        return len(self._pending)

    def submit(self, report: ToaReport) -> None:
        """Queue a report (never blocks; safe from a sensor callback)."""
        self._pending.append(report.signed(self.key) if self.key is not None else report)
        self._wake.set()

    async def run(self) -> None:
        """Connect, publish the status, drain the buffer; reconnect on any broker error. Runs until cancelled."""
        status = status_topic(self.team, self.vehicle)
        will = aiomqtt.Will(status, b"offline", qos=1, retain=True)
        while True:
            try:
                async with self.address.client(
                    f"aoa-{self.team}-{self.vehicle}", clean_session=True, will=will
                ) as c:
                    self.connected = True
                    await c.publish(status, b"online", qos=1, retain=True)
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
                await asyncio.sleep(self.retry_s)

    async def _drain(self, c: aiomqtt.Client) -> None:
        topic = toa_topic(self.team, self.vehicle)
        while True:
            while self._pending:
                await c.publish(topic, self._pending[0].to_json(), qos=1, timeout=5.0)
                self._pending.popleft()
                self.published += 1
            self._wake.clear()
            await self._wake.wait()

    async def flush(self, timeout_s: float) -> bool:
        """Wait until every report is acknowledged; False on timeout."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while self._pending and loop.time() < deadline:
            await asyncio.sleep(0.02)
        return not self._pending
