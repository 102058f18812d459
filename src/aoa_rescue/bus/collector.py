"""The ground station's collector: every report of one operation from the bus into its store (validated,
de-duplicated and counted by ``bus.intake``), fused and published.

Identity. Everything it reads and writes is under the operation's id (``aoa/v2/<op>/…``). The driving
collector subscribes with a persistent session whose client id is the operation's own
(``aoa-ground-<op>``), so the broker keeps the operation's reports while it is away and no other
operation's; before it takes that id it checks the operation's retained ground status and refuses to
start when another live ground station holds it (:class:`GroundConflictError`). An observer (``read_only``)
uses a clean session with an id unique to its process and publishes nothing; one given an
``observer_session`` (a command post's collector behind a bridge) keeps a persistent session under that
name, so the broker queues what arrives while it is away.

Acknowledged means stored. aiomqtt 2.5 has no manual acknowledgement, so the collector switches its paho
client to paho's own (``manual_ack_set``) and acknowledges each QoS 1 message only after the transaction
that stored it (or its rejection) has committed: a collector killed at any moment loses nothing the broker
had acknowledged to a vehicle; the broker re-sends what was not acknowledged and the duplicate is dropped.
Messages that arrived together are stored in one transaction.

Bounded. Every payload, whatever it holds, is accepted or rejected with a reason; a rejection is counted
always, stored for the first ``MAX_STORED_REJECTIONS`` of each reason and logged for the first few. Only
the scenario's vehicles' status is kept; accepted pulses per vehicle and stop are capped; fusion runs in a
worker thread at most every ``fuse_interval_s`` on a bounded set of reports.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import os
import secrets
import socket
import time
from collections.abc import Callable, Mapping, Sequence

import aiomqtt

from aoa_rescue.aio import Backoff, cancel_and_wait
from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.bus.intake import Outcome, ReportIntake, VehicleGaps
from aoa_rescue.bus.statuses import StatusBook
from aoa_rescue.errors import AoaRescueError
from aoa_rescue.fusion.operation import OperationEstimate, fuse
from aoa_rescue.plan.scenario import Scenario
from aoa_rescue.report import (
    MAX_PAYLOAD_BYTES,
    PREFIX,
    ToaReport,
    control_sig,
    control_signed,
    estimate_topic,
    ground_status_topic,
    resend_topic,
    sign_claim,
    status_topic,
)
from aoa_rescue.store import Store

__all__ = ["Collector", "GroundConflictError", "Outcome", "VehicleGaps", "check_claim"]

log = logging.getLogger(__name__)
BATCH = 500
RESEND_AGAIN_S = 3.0  # a range the ground asked for is asked again only after this long


class GroundConflictError(AoaRescueError):
    """Another live ground station drives this operation."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


async def check_claim(
    address: BrokerAddress, op: str, token: str = "", keys: Mapping[str, bytes] | None = None
) -> None:
    """Raise :class:`GroundConflictError` if a live ground station other than ``token`` holds operation ``op``
    (its retained status says ``online``). A claim by a process of this machine that no longer exists (its
    last will never reached the broker, say because the broker was killed too) is stale and ignored, and
    so is, with ``keys``, a claim no team's key signed (anyone on the broker can publish one)."""
    topic = ground_status_topic(op)
    got: dict[str, object] = {}
    async with address.client(f"aoa-probe-{os.getpid()}-{secrets.token_hex(3)}", clean_session=True) as c:
        await c.subscribe(topic, qos=1)
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.0):  # a retained message arrives at once, or there is none
                async for m in c.messages:
                    with contextlib.suppress(ValueError, TypeError, RecursionError):
                        body = json.loads(_payload(m)[:MAX_PAYLOAD_BYTES])
                        got = body if isinstance(body, dict) else {}
                    break
    if got.get("state") != "online" or (token and got.get("token") == token):
        return
    if keys and not any(control_signed(k, topic, got, team) for team, k in keys.items()):
        log.warning("operation %s: a claim no team's key signed is retained on the broker: ignored", op)
        return
    pid, host = got.get("pid"), got.get("host")
    if host == socket.gethostname() and isinstance(pid, int) and not _pid_alive(pid):
        return
    raise GroundConflictError(
        f"operation {op} is already driven by a ground station (pid {pid} on {host}); "
        "watch it with --attach, or stop that one first"
    )


class Collector:
    """See the module docstring. ``planned_stops`` is K per team; ``keys`` the per-team HMAC keys (a team
    without one is accepted unsigned only with ``allow_unsigned``); ``clock`` the operation's time now, in
    Unix seconds (a simulation runs faster than the wall), corrected by the agents' GNSS time with
    ``follow_gnss`` (a simulation's GNSS time is its own clock, which waits and slows down)."""

    def __init__(
        self,
        scenario: Scenario,
        store: Store,
        address: BrokerAddress,
        planned_stops: dict[str, int],
        *,
        op: str,
        started_s: float,
        keys: dict[str, bytes],
        allow_unsigned: bool = False,
        clock: Callable[[], float] = time.time,
        fuse_interval_s: float = 0.1,
        on_estimate: Callable[[OperationEstimate], None] | None = None,
        on_event: Callable[[str, str], None] | None = None,
        read_only: bool = False,
        stop_range: dict[str, int] | None = None,
        follow_gnss: bool = True,
        observer_session: str | None = None,
    ) -> None:
        self.scenario, self.store, self.address, self.planned = scenario, store, address, planned_stops
        # the stops a report may name: the missions' (a team that ended its measuring early still has the
        # reports of a stop it had begun); ``planned`` is what the estimate counts as missing
        self.stop_range = stop_range if stop_range is not None else planned_stops
        self.op, self.started_s, self.keys, self.allow_unsigned = op, started_s, keys, allow_unsigned
        self.clock = clock
        self.follow_gnss = follow_gnss  # the agents' GNSS time corrects ``clock`` (not in a simulation)
        self.fuse_interval_s = fuse_interval_s
        self.on_estimate = on_estimate
        self.on_event = on_event
        self.read_only = read_only
        token = secrets.token_hex(4)
        self.client_id = f"aoa-watch-{os.getpid()}-{token}" if read_only else f"aoa-ground-{op}"
        # an observer that must miss nothing while it is away (a command post behind a bridge) keeps a
        # persistent session under its own name; a console's watch needs none
        self.persistent = not read_only or observer_session is not None
        if read_only and observer_session is not None:
            self.client_id = f"aoa-watch-{op}-{observer_session}"
        self.claim = {
            "state": "online",
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "token": token,
            "started_s": started_s,  # the onboard agents' time base (``onboard``)
        }
        self.counts: collections.Counter[str] = collections.Counter()
        self._asked: dict[tuple[str, str, int, int], float] = {}  # resend range → when last asked
        self.statuses = StatusBook(keys, allow_unsigned, self.counts, lambda lv, tx: self._event(lv, tx))
        # what the vehicles' statuses say, shared with the book (the dicts themselves)
        self.vehicle_status = self.statuses.state
        self.vehicle_health = self.statuses.health
        self.announced_seq = self.statuses.announced
        self._live: aiomqtt.Client | None = None
        self.last_message_s = time.monotonic()  # when the bus last brought anything (reports, statuses)
        self.estimate: OperationEstimate | None = None
        self.connected = asyncio.Event()
        self.intake = ReportIntake(
            scenario,
            store,
            planned_stops,
            self.stop_range,
            op=op,
            started_s=started_s,
            keys=keys,
            allow_unsigned=allow_unsigned,
            now_s=self.now_s,
            counts=self.counts,
            on_event=self._event,
        )
        self._roles = self.intake.roles
        self._estimate_version = -1

    def now_s(self) -> float:
        """The operation's time: ``clock``, corrected by the agents' GNSS time in their live statuses when
        it is more than a second off (``collect`` has no MAVLink to learn it from; ``run``'s clock is
        already GNSS time, and the correction is then 0)."""
        return self.clock() + self.statuses.gnss.correction_s()

    @property
    def reports(self) -> list[ToaReport]:
        """Every accepted report."""
        return self.intake.reports

    def handle(self, topic: str, payload: bytes, qos: int = 1) -> Outcome:
        """Validate and store one message from a ToA topic (``intake``): a counted rejection for bad input
        of any kind; only a failing store raises (and then nothing is acknowledged)."""
        return self.intake.handle(topic, payload, qos)

    def handle_batch(
        self, messages: Sequence[tuple[str, bytes, int]], retained: Sequence[bool] | None = None
    ) -> list[Outcome | None]:
        """Handle messages in one durable transaction (status messages give None); ``retained``: which
        were the broker's retained copies (default: none)."""
        flags = retained if retained is not None else [False] * len(messages)
        with self.store.transaction():
            out = [self._on_message(t, p, q, r) for (t, p, q), r in zip(messages, flags, strict=True)]
            self.store.set_meta("counts", json.dumps(self.counts, sort_keys=True))
        return out

    # --- completeness --------------------------------------------------------------------------------

    def gaps(self, made: Mapping[tuple[str, str], int] | None = None) -> list[VehicleGaps]:
        """Per scenario vehicle: what it said it made (its status, or ``made`` when larger) against what is
        stored, and where the holes are (``intake``)."""
        return self.intake.gaps(self.announced_seq, made)

    # --- fusion --------------------------------------------------------------------------------------

    def fuse_now(self) -> OperationEstimate:
        """Recompute every estimate from the accepted reports."""
        return self._fused(fuse(self.scenario, self.intake.reports, self.planned), self.intake.version)

    def _fused(self, est: OperationEstimate, version: int) -> OperationEstimate:
        if version < self._estimate_version and self.estimate is not None:
            return self.estimate  # a slower fusion of fewer reports finished after a newer one
        self.estimate, self._estimate_version = est, version
        if self.on_estimate is not None:
            self.on_estimate(est)
        return est

    def record(self, est: OperationEstimate) -> dict[str, dict[str, object]]:
        """Store every team's estimate; return the bodies to publish."""
        body_fix = None if est.fix is None else est.fix.to_json()
        out = {}
        for t in est.teams:
            body = t.to_json() | {"op": self.op, "fix": body_fix, "time_s": time.time()}
            self.store.add_estimate(t.team, body)
            out[t.team] = body
        return out

    async def _fuser(self, c: aiomqtt.Client) -> None:
        """Fuse whenever new reports came (at most every ``fuse_interval_s``) and publish the estimates. A
        fusion that fails is said (ERROR, the event log) and tried again with the next report: the
        estimate must never freeze in silence while collection goes on."""
        while True:
            await asyncio.sleep(self.fuse_interval_s)
            if not self.intake.dirty:
                continue
            self.intake.dirty = False
            try:
                await self._fuse_and_publish(c)
            except aiomqtt.MqttError as exc:  # the publish timed out: the connection's owner will notice
                self.counts["estimate_publish_failed"] += 1
                log.warning("collector: estimate not published (%s)", exc)
            except Exception as exc:  # a bug in the fusion: loud, counted, and the collection goes on
                self.counts["fusion_failed"] += 1
                log.exception("collector: the fusion failed")
                if self.on_event is not None and self.counts["fusion_failed"] in (1, 10, 100):
                    self.on_event(
                        "error",
                        f"the fusion failed ({type(exc).__name__}: {exc}); the estimate is not current",
                    )

    async def _fuse_and_publish(self, c: aiomqtt.Client) -> None:
        reports, version = self.intake.reports, self.intake.version
        est = self._fused(await asyncio.to_thread(fuse, self.scenario, reports, self.planned), version)
        if est is not self.estimate or version < self._estimate_version:
            return
        if not self.read_only:
            for team, body in self.record(est).items():
                await c.publish(
                    estimate_topic(self.op, team), json.dumps(body).encode(), qos=1, retain=True, timeout=5.0
                )

    # --- the loop ------------------------------------------------------------------------------------

    async def request_resend(self, gaps: list[VehicleGaps], max_ranges: int = 20) -> int:
        """Ask each vehicle's onboard agent for the reports the ground misses (``resend_topic``); the agent
        sends them again from its outbox. Returns the ranges asked for (0 when not connected)."""
        c = self._live
        if c is None or self.read_only:
            return 0
        asked = 0
        now = time.monotonic()
        for g in gaps:
            for first, last, _, _ in g.ranges[:max_ranges]:
                if now - self._asked.get((g.team, g.vehicle, first, last), -math.inf) < RESEND_AGAIN_S:
                    continue  # asked a moment ago: its answer may be on its way
                self._asked[(g.team, g.vehicle, first, last)] = now
                topic = resend_topic(self.op, g.team, g.vehicle)
                # an id and the operation's time: the agent serves each request once, and only fresh
                request: dict[str, object] = {
                    "first": first,
                    "last": last,
                    "id": secrets.token_hex(8),
                    "t": round(self.now_s(), 3),
                }
                key = self.keys.get(g.team)
                if key is not None:  # the agent serves only requests its team's key signed
                    request["sig"] = control_sig(key, topic, request)
                with contextlib.suppress(aiomqtt.MqttError):
                    await c.publish(topic, json.dumps(request).encode(), qos=1, timeout=2.0)
                    asked += 1
        self.counts["resend_requests"] += asked
        return asked

    async def check_claim(self) -> None:
        """Raise :class:`GroundConflictError` if another live ground station holds this operation."""
        await check_claim(self.address, self.op, str(self.claim["token"]), self.keys)

    async def release(self) -> None:
        """End the operation's broker session (a clean connect with its id), so nothing more is queued for it;
        the retained ground status says ``finished``. Call after :meth:`run` is cancelled."""
        if self.read_only:
            return
        with contextlib.suppress(aiomqtt.MqttError):
            async with self.address.client(self.client_id, clean_session=True) as c:
                done = self._claim_payload("finished")
                await c.publish(ground_status_topic(self.op), done, qos=1, retain=True)

    def _claim_payload(self, state: str) -> bytes:
        """The retained claim in ``state``, signed with every team's key (an agent trusts only a claim its
        own team's key signed: a forged one would send its reports to an operation nobody collects)."""
        topic = ground_status_topic(self.op)
        return json.dumps(sign_claim(topic, self.claim | {"state": state}, self.keys)).encode()

    def _client(self) -> aiomqtt.Client:
        will = None
        if not self.read_only:
            offline = self._claim_payload("offline")
            will = aiomqtt.Will(ground_status_topic(self.op), offline, qos=1, retain=True)
        c = self.address.client(self.client_id, clean_session=not self.persistent, will=will)
        # aiomqtt 2.5 acknowledges on receipt; paho's manual acknowledgement lets us ack after the commit
        c._client.manual_ack_set(True)
        return c

    async def run(self) -> None:
        """Collect until cancelled, reconnecting to the broker with back-off. Raises :class:`GroundConflictError`,
        and whatever the store raises (a collector that cannot store must stop the operation)."""
        backoff = Backoff()
        while True:
            try:
                if not self.read_only:
                    await self.check_claim()
                c = self._client()
                async with c:
                    backoff.reset()
                    await c.subscribe(f"{PREFIX}/{self.op}/+/+/toa", qos=1)
                    # each vehicle's status on its own topic, not a wildcard: RabbitMQ's MQTT sends no
                    # retained message to a wildcard subscription, and the ground needs every agent's last
                    await c.subscribe([(status_topic(self.op, t, v), 1) for t, v in self._roles])
                    if not self.read_only:
                        claim = self._claim_payload("online")
                        await c.publish(ground_status_topic(self.op), claim, qos=1, retain=True)
                    self.connected.set()
                    self._live = c
                    fuser = asyncio.create_task(self._fuser(c), name="collector fusion")
                    try:
                        await self._consume(c)
                    finally:
                        self._live = None
                        await cancel_and_wait([fuser])
                        await self._step_down(c)
            except aiomqtt.MqttError as exc:
                self.connected.clear()
                self.counts["reconnects"] += 1
                log.info("collector: broker unavailable (%s); retrying", exc)
                await backoff.wait()

    async def _step_down(self, c: aiomqtt.Client) -> None:
        """Leaving on purpose (cancelled): say so, as the last will would have (best effort, bounded)."""
        if self.read_only:
            return
        offline = json.dumps(self.claim | {"state": "offline"}).encode()
        with contextlib.suppress(aiomqtt.MqttError, TimeoutError):
            await c.publish(ground_status_topic(self.op), offline, qos=1, retain=True, timeout=2.0)

    async def _consume(self, c: aiomqtt.Client) -> None:
        batch: list[aiomqtt.Message] = []
        async for m in c.messages:
            self.last_message_s = time.monotonic()
            batch.append(m)
            if len(c.messages) and len(batch) < BATCH:
                continue
            self.handle_batch([(str(m.topic), _payload(m), m.qos) for m in batch], [m.retain for m in batch])
            for m in batch:  # after the commit, in the order received (MQTT 3.1.1 §4.6)
                if m.qos > 0:
                    c._client.ack(m.mid, m.qos)
            batch.clear()

    def _event(self, level: str, text: str) -> None:
        if self.on_event is not None:
            self.on_event(level, text)

    def _on_message(self, topic: str, payload: bytes, qos: int, retained: bool = False) -> Outcome | None:
        parts = topic.split("/")
        if len(parts) == 6 and parts[5] == "status":
            self._on_status(topic, (parts[3], parts[4]), payload, retained)
            return None
        return self.handle(topic, payload, qos)

    def _on_status(self, topic: str, key: tuple[str, str], payload: bytes, retained: bool) -> None:
        if key not in self._roles:
            self.counts["ignored:status_of_unknown_vehicle"] += 1
            return
        cap = self.intake.cap[key] * max(
            1, self.stop_range.get(key[0], 1)
        )  # more than it could ever have made
        live = not retained and self.follow_gnss
        self.statuses.take(topic, key, payload, cap, self.clock() if live else None)


def _payload(m: aiomqtt.Message) -> bytes:
    p = m.payload
    return bytes(p) if isinstance(p, (bytes, bytearray)) else str(p).encode()
