"""The ground station's collector: validate, de-duplicate and store every report; fuse; publish estimates.

It subscribes at QoS 1 with a persistent session (a fixed client id, ``clean_session=False``), so a broker
that queues (mosquitto) keeps its reports while it is away; on start it reloads the store, so a restarted
collector resumes with nothing lost and nothing counted twice. Every refusal is stored with its reason,
counted and logged in one line; nothing stops the collector but cancellation. Estimates are recomputed for
the teams with new data at most every ``fuse_interval_s`` and published retained on ``aoa/v1/<team>/estimate``.
"""

from __future__ import annotations

import asyncio
import collections
import enum
import json
import logging
import math
import os
import time
from collections.abc import Callable

import aiomqtt

from ..fusion.operation import OperationEstimate, fuse
from ..geodesy import geodetic_to_enu
from ..scenario import Role, Scenario
from ..store import Store
from .broker import BrokerAddress
from .report import PREFIX, RejectReason, ReportError, ToaReport, estimate_topic, parse_toa_topic

__all__ = ["Collector", "Outcome", "team_key_from_env"]

log = logging.getLogger(__name__)
COLLECTOR_STATUS = f"{PREFIX}/ground/collector/status"
C_M_PER_PS = 299_792_458.0e-12


class Outcome(enum.Enum):
    """What happened to one incoming message."""

    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"
    REJECTED = "rejected"


def team_key_from_env(team: str) -> bytes | None:
    """The team's report key from ``$AOA_REPORT_KEY_<TEAM>`` (hex), if set."""
    value = os.environ.get(f"AOA_REPORT_KEY_{team.upper().replace('-', '_')}")
    return bytes.fromhex(value) if value else None


class Collector:
    """See the module docstring. ``planned_stops`` is K per team; ``keys`` the per-team HMAC keys."""

    def __init__(
        self,
        scenario: Scenario,
        store: Store,
        address: BrokerAddress,
        planned_stops: dict[str, int],
        *,
        keys: dict[str, bytes] | None = None,
        fuse_interval_s: float = 0.1,
        on_estimate: Callable[[OperationEstimate], None] | None = None,
        on_event: Callable[[str, str], None] | None = None,
        client_id: str | None = None,
        read_only: bool = False,
    ) -> None:
        self.scenario, self.store, self.address, self.planned = scenario, store, address, planned_stops
        self.keys = (
            keys
            if keys is not None
            else {t.name: k for t in scenario.teams if (k := team_key_from_env(t.name))}
        )
        self.fuse_interval_s = fuse_interval_s
        self.on_estimate = on_estimate
        self.on_event = on_event
        self.client_id = client_id or f"aoa-collector-{scenario.name}"[:64]
        self.read_only = (
            read_only  # an observer: clean session, publishes nothing (the console attached to a run)
        )
        self.counts: collections.Counter[str] = collections.Counter()
        self.vehicle_status: dict[tuple[str, str], str] = {}
        self.estimate: OperationEstimate | None = None
        self.connected = asyncio.Event()
        self._roles = {(t.name, v.name): v.role for t, v in scenario.all_vehicles()}
        self._teams = {t.name: t for t in scenario.teams}
        self._reports: dict[tuple[str, str, int, int], ToaReport] = {r.key: r for r in store.reports()}
        self._cr_by_pulse: dict[tuple[str, int], ToaReport] = {
            (r.team, r.pulse): r for r in self._reports.values() if r.role == Role.CENTER.value
        }
        self._dirty = bool(self._reports)
        self.counts["resumed"] = len(self._reports)

    @property
    def reports(self) -> list[ToaReport]:
        """Every accepted report."""
        return list(self._reports.values())

    # --- one message ---------------------------------------------------------------------------------

    def handle(self, topic: str, payload: bytes) -> Outcome:
        """Validate and store one message from a ToA topic; never raises for bad input."""
        try:
            r = self._validate(topic, payload)
        except ReportError as exc:
            self.counts[f"rejected:{exc.reason.value}"] += 1
            self.store.add_rejection(topic, exc.reason.value, exc.detail, payload)
            log.warning("rejected report on %s: %s", topic, exc)
            if self.on_event is not None:
                self.on_event("warning", f"rejected report on {topic}: {exc}")
            return Outcome.REJECTED
        if r.key in self._reports or not self.store.add_report(r, payload=payload):
            self.counts["duplicate"] += 1
            return Outcome.DUPLICATE
        self._reports[r.key] = r
        if r.role == Role.CENTER.value:
            self._cr_by_pulse[(r.team, r.pulse)] = r
        self.counts["accepted"] += 1
        self._dirty = True
        return Outcome.ACCEPTED

    def _validate(self, topic: str, payload: bytes) -> ToaReport:
        r = ToaReport.from_json(payload)
        where = parse_toa_topic(topic)
        if where != (r.team, r.vehicle):
            raise ReportError(RejectReason.TOPIC_MISMATCH, f"payload names {r.team}/{r.vehicle}")
        if r.team not in self.planned:
            raise ReportError(RejectReason.UNKNOWN_TEAM, f"team {r.team!r} is not in the scenario")
        role = self._roles.get((r.team, r.vehicle))
        if role is None or role.value != r.role:
            raise ReportError(
                RejectReason.UNKNOWN_VEHICLE, f"{r.team}/{r.vehicle} ({r.role}) is not in the scenario"
            )
        if (role is Role.CENTER and r.stop != 0) or r.stop >= self.planned[r.team]:
            raise ReportError(RejectReason.STOP_RANGE, f"stop {r.stop} outside 0…{self.planned[r.team] - 1}")
        r.check_signature(self.keys.get(r.team))
        self._check_physics(r)
        return r

    def _check_physics(self, r: ToaReport) -> None:
        """|T_C − T_E| can never exceed the distance between the two receivers (plus 10 noise σ)."""
        if r.role != Role.EXPLORER.value:
            return
        cr = self._cr_by_pulse.get((r.team, r.pulse))
        if cr is None:
            return
        e, n, u = geodetic_to_enu(r.lat_deg, r.lon_deg, r.alt_m, cr.lat_deg, cr.lon_deg, cr.alt_m)
        baseline = math.sqrt(float(e) ** 2 + float(n) ** 2 + float(u) ** 2)
        team = self._teams[r.team]
        dtoa = abs(cr.toa_ps - r.toa_ps) * C_M_PER_PS
        if dtoa > baseline + 10 * team.dtoa_sigma_m:
            raise ReportError(
                RejectReason.IMPOSSIBLE_TOA,
                f"DToA {dtoa:.1f} m with pulse {r.pulse} exceeds the {baseline:.1f} m baseline",
            )

    # --- fusion --------------------------------------------------------------------------------------

    def fuse_now(self) -> OperationEstimate:
        """Recompute every estimate from the accepted reports."""
        self.estimate = fuse(self.scenario, self._reports.values(), self.planned)
        self._dirty = False
        if self.on_estimate is not None:
            self.on_estimate(self.estimate)
        return self.estimate

    def record(self, est: OperationEstimate) -> dict[str, dict[str, object]]:
        """Store every team's estimate; return the bodies to publish."""
        body_fix = None if est.fix is None else est.fix.to_json()
        out = {}
        for t in est.teams:
            body = t.to_json() | {"fix": body_fix, "time_s": time.time()}
            self.store.add_estimate(t.team, body)
            out[t.team] = body
        return out

    async def _publish_estimates(self, c: aiomqtt.Client) -> None:
        for team, body in self.record(self.fuse_now()).items():
            await c.publish(estimate_topic(team), json.dumps(body).encode(), qos=1, retain=True)

    async def _fuser(self, c: aiomqtt.Client) -> None:
        while True:
            await asyncio.sleep(self.fuse_interval_s)
            if self._dirty:
                if self.read_only:
                    self.fuse_now()
                else:
                    await self._publish_estimates(c)

    # --- the loop ------------------------------------------------------------------------------------

    async def run(self) -> None:
        """Collect until cancelled, reconnecting to the broker with back-off."""
        will = None if self.read_only else aiomqtt.Will(COLLECTOR_STATUS, b"offline", qos=1, retain=True)
        while True:
            try:
                async with self.address.client(self.client_id, clean_session=self.read_only, will=will) as c:
                    await c.subscribe(f"{PREFIX}/+/+/toa", qos=1)
                    await c.subscribe(f"{PREFIX}/+/+/status", qos=1)
                    if not self.read_only:
                        await c.publish(COLLECTOR_STATUS, b"online", qos=1, retain=True)
                    self.connected.set()
                    fuser = asyncio.create_task(self._fuser(c), name="collector fusion")
                    try:
                        async for m in c.messages:
                            self._on_message(
                                str(m.topic),
                                bytes(m.payload)
                                if isinstance(m.payload, (bytes, bytearray))
                                else str(m.payload).encode(),
                            )
                    finally:
                        fuser.cancel()
            except aiomqtt.MqttError as exc:
                self.connected.clear()
                self.counts["reconnects"] += 1
                log.info("collector: broker unavailable (%s); retrying", exc)
                await asyncio.sleep(0.2)

    def _on_message(self, topic: str, payload: bytes) -> None:
        parts = topic.split("/")
        if len(parts) == 5 and parts[4] == "status":
            state = payload.decode(errors="replace")
            key = (parts[2], parts[3])
            if self.vehicle_status.get(key) != state:
                log.info("%s/%s is %s", key[0], key[1], state)
                if self.on_event is not None:
                    self.on_event("error" if state == "offline" else "info", f"{key[0]}/{key[1]} is {state}")
            self.vehicle_status[key] = state
            return
        self.handle(topic, payload)
