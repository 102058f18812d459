"""The ground station's collector: validate, de-duplicate and store every report of one operation; fuse; publish.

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
import enum
import json
import logging
import math
import os
import secrets
import socket
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import aiomqtt

from aoa_rescue.aio import Backoff, cancel_and_wait
from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.bus.statuses import StatusBook
from aoa_rescue.errors import AoaRescueError
from aoa_rescue.fusion.operation import OperationEstimate, fuse
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.plan.scenario import Role, Scenario
from aoa_rescue.report import (
    MAX_PAYLOAD_BYTES,
    PREFIX,
    RejectReason,
    ReportError,
    ToaReport,
    control_sig,
    control_signed,
    estimate_topic,
    ground_status_topic,
    parse_toa_topic,
    resend_topic,
    sign_claim,
    status_topic,
)
from aoa_rescue.store import Store

__all__ = ["Collector", "GroundConflictError", "Outcome", "VehicleGaps", "check_claim"]

log = logging.getLogger(__name__)
C_M_PER_PS = 299_792_458.0e-12
MAX_STORED_REJECTIONS = 1000  # per reason; beyond it only the count grows
LOGGED_REJECTIONS = 10  # per reason; then one line every LOG_EVERY
LOG_EVERY = 1000
TIME_MARGIN_S = 120.0  # clock disagreement allowed between a vehicle's GNSS time and the ground's
BATCH = 500
RESEND_AGAIN_S = 3.0  # a range the ground asked for is asked again only after this long


class Outcome(enum.Enum):
    """What happened to one incoming message."""

    ACCEPTED = "accepted"
    DUPLICATE = "duplicate"
    REJECTED = "rejected"


class GroundConflictError(AoaRescueError):
    """Another live ground station drives this operation."""


@dataclass(frozen=True)
class VehicleGaps:
    """One vehicle's reports that the ground has not got: by sequence range, with the stops around them."""

    team: str
    vehicle: str
    announced: int  # the vehicle's last sequence number, as it last said (or the highest one received)
    received: int
    ranges: tuple[tuple[int, int, int | None, int | None], ...]  # (first seq, last seq, stop before, after)

    @property
    def missing(self) -> int:
        """Reports the vehicle made that are not in the store."""
        return self.announced - self.received

    def to_json(self) -> dict[str, object]:
        """The ``gaps`` entry of ``run --json``."""
        return {
            "vehicle": f"{self.team}/{self.vehicle}",
            "announced": self.announced,
            "received": self.received,
            "missing": self.missing,
            "ranges": [
                {"seq": [a, b], "after_stop": s0, "before_stop": s1} for a, b, s0, s1 in self.ranges[:20]
            ],
        }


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
        self._roles = {(t.name, v.name): v.role for t, v in scenario.all_vehicles()}
        self._teams = {t.name: t for t in scenario.teams}
        self._cap = {(t.name, v.name): self._pulse_cap(t.name, v.role) for t, v in scenario.all_vehicles()}
        self._reports: dict[tuple[str, str, int, int], ToaReport] = {}
        self._by_seq: dict[tuple[str, str, int], ToaReport] = {}
        self._per_stop: collections.Counter[tuple[str, str, int]] = collections.Counter()
        self._cr_by_pulse: dict[tuple[str, int], ToaReport] = {}
        self._stored_rejections: collections.Counter[str] = collections.Counter(store.rejection_counts())
        for r in store.reports():
            self._remember(r)
        self._dirty = bool(self._reports)
        self._version = 0  # accepted reports so far (this process): an estimate never replaces a newer one
        self._estimate_version = -1
        self.counts["resumed"] = len(self._reports)

    def now_s(self) -> float:
        """The operation's time: ``clock``, corrected by the agents' GNSS time in their live statuses when
        it is more than a second off (``collect`` has no MAVLink to learn it from; ``run``'s clock is
        already GNSS time, and the correction is then 0)."""
        return self.clock() + self.statuses.gnss.correction_s()

    def _pulse_cap(self, team: str, role: Role) -> int:
        """Most pulses a vehicle can hear at one stop: 4× the hover's for an explorer, all stops' for the CR."""
        t = self._teams[team]
        per_hover = 4 * math.ceil(t.hover_s / self.scenario.simulation.pulse_period_s) + 20
        return per_hover * (3 * self.stop_range.get(team, 1) if role is Role.CENTER else 1)

    @property
    def reports(self) -> list[ToaReport]:
        """Every accepted report."""
        return list(self._reports.values())

    def _remember(self, r: ToaReport) -> None:
        self._reports[r.key] = r
        self._by_seq[(r.team, r.vehicle, r.seq)] = r
        self._per_stop[(r.team, r.vehicle, r.stop)] += 1
        if r.role == Role.CENTER.value:
            self._cr_by_pulse[(r.team, r.pulse)] = r

    # --- one message ---------------------------------------------------------------------------------

    def handle(self, topic: str, payload: bytes, qos: int = 1) -> Outcome:
        """Validate and store one message from a ToA topic. Bad input of any kind is a counted rejection;
        only a failing store raises (and then nothing is acknowledged)."""
        try:
            r = self._validate(topic, payload, qos)
            dup = self._duplicate(r)
        except ReportError as exc:
            self._reject(topic, exc.reason, exc.detail, payload)
            return Outcome.REJECTED
        except Exception as exc:  # a validator bug must not stop collection: count it, say it loudly
            log.exception("collector: unexpected error on a message of %d bytes", len(payload))
            self._reject(topic, RejectReason.MALFORMED, f"unexpected {type(exc).__name__}", payload)
            return Outcome.REJECTED
        if dup:
            self.counts["duplicate"] += 1
            return Outcome.DUPLICATE
        if not self.store.add_report(r, payload=payload):
            raise AoaRescueError(f"store {self.store.path} and collector disagree on {r.key}")
        self._remember(r)
        self._version += 1
        self.counts["accepted"] += 1
        self._dirty = True
        return Outcome.ACCEPTED

    def _reject(self, topic: str, reason: RejectReason, detail: str, payload: bytes) -> None:
        key = f"rejected:{reason.value}"
        self.counts[key] += 1
        n = self.counts[key]
        if self._stored_rejections[reason.value] < MAX_STORED_REJECTIONS:
            self.store.add_rejection(topic, reason.value, detail, payload)
            self._stored_rejections[reason.value] += 1
        if n <= LOGGED_REJECTIONS or n % LOG_EVERY == 0:
            line = f"rejected report on {topic[:80]}: {reason.value}: {detail[:120]}" + (
                f" ({n} {reason.value} so far)" if n > LOGGED_REJECTIONS else ""
            )
            log.warning("%s", line)
            if self.on_event is not None:
                self.on_event("warning", line)

    def _validate(self, topic: str, payload: bytes, qos: int) -> ToaReport:
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise ReportError(RejectReason.TOO_LARGE, f"{len(payload)} bytes (at most {MAX_PAYLOAD_BYTES})")
        if qos == 0:
            raise ReportError(RejectReason.QOS, "reports travel at QoS 1")
        where = parse_toa_topic(topic)
        if where is None or where[0] != self.op:
            raise ReportError(RejectReason.OTHER_OPERATION, f"topic {topic[:80]!r} is not this operation's")
        r = ToaReport.from_json(payload)
        if r.op != self.op:
            raise ReportError(
                RejectReason.OTHER_OPERATION, f"report of operation {r.op!r}, this is {self.op!r}"
            )
        if where[1:] != (r.team, r.vehicle):
            raise ReportError(RejectReason.TOPIC_MISMATCH, f"payload names {r.team}/{r.vehicle}")
        if r.team not in self.planned:
            raise ReportError(RejectReason.UNKNOWN_TEAM, f"team {r.team!r} is not in the scenario")
        role = self._roles.get((r.team, r.vehicle))
        if role is None or role.value != r.role:
            raise ReportError(
                RejectReason.UNKNOWN_VEHICLE, f"{r.team}/{r.vehicle} ({r.role}) is not in the scenario"
            )
        if (role is Role.CENTER and r.stop != 0) or r.stop >= self.stop_range[r.team]:
            raise ReportError(
                RejectReason.STOP_RANGE, f"stop {r.stop} outside 0…{self.stop_range[r.team] - 1}"
            )
        key = self.keys.get(r.team)
        if key is None and not self.allow_unsigned:
            raise ReportError(
                RejectReason.UNSIGNED, f"no key for team {r.team} and unsigned reports not allowed"
            )
        r.check_signature(key)
        t = r.time_s
        now = self.now_s()
        if t is None or not self.started_s - TIME_MARGIN_S <= t <= now + TIME_MARGIN_S:
            raise ReportError(
                RejectReason.OUT_OF_TIME,
                f"time {r.time_utc} outside the operation (started {self.started_s:.0f}, now {now:.0f})",
            )
        self._check_physics(r)
        return r

    def _duplicate(self, r: ToaReport) -> bool:
        """True for an exact repeat; raises CONFLICT for a repeat that says something else, TOO_MANY past the cap."""
        old = self._reports.get(r.key) or self._by_seq.get((r.team, r.vehicle, r.seq))
        if old is not None:
            if old.measurement == r.measurement and old.seq == r.seq:
                return True
            raise ReportError(
                RejectReason.CONFLICT,
                f"{r.team}/{r.vehicle} stop {r.stop} pulse {r.pulse} seq {r.seq} differs from the stored "
                f"report (seq {old.seq}, stop {old.stop}, pulse {old.pulse})",
            )
        cap = self._cap[(r.team, r.vehicle)]
        if self._per_stop[(r.team, r.vehicle, r.stop)] >= cap:
            raise ReportError(
                RejectReason.TOO_MANY, f"{r.team}/{r.vehicle} stop {r.stop}: more than {cap} pulses"
            )
        return False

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
        stored, and where the holes are. One pass over the stored sequence numbers."""
        seqs: dict[tuple[str, str], list[tuple[int, int]]] = collections.defaultdict(list)
        for (t, v, s), r in self._by_seq.items():
            seqs[(t, v)].append((s, r.stop))
        out = []
        for key in self._roles:
            mine = sorted(seqs.get(key, ()))
            top = max(self.announced_seq.get(key, 0), (made or {}).get(key, 0), mine[-1][0] if mine else 0)
            ranges: list[tuple[int, int, int | None, int | None]] = []
            prev_seq: int = 0
            prev_stop: int | None = None
            for s, stop in [*mine, (top + 1, None)]:
                if s > prev_seq + 1:
                    ranges.append((prev_seq + 1, s - 1, prev_stop, stop))
                prev_seq, prev_stop = s, stop
            out.append(VehicleGaps(key[0], key[1], top, len(mine), tuple(ranges)))
        return out

    # --- fusion --------------------------------------------------------------------------------------

    def fuse_now(self) -> OperationEstimate:
        """Recompute every estimate from the accepted reports."""
        return self._fused(fuse(self.scenario, list(self._reports.values()), self.planned), self._version)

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
            if not self._dirty:
                continue
            self._dirty = False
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
        reports, version = list(self._reports.values()), self._version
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
        cap = self._cap[key] * max(1, self.stop_range.get(key[0], 1))  # more than it could ever have made
        live = not retained and self.follow_gnss
        self.statuses.take(topic, key, payload, cap, self.clock() if live else None)


def _payload(m: aiomqtt.Message) -> bytes:
    p = m.payload
    return bytes(p) if isinstance(p, (bytes, bytearray)) else str(p).encode()
