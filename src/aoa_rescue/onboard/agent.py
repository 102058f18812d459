"""``aoa-rescue onboard``: one vehicle's agent on its companion computer.

What it does, in order of the data:

1. Finds its operation: ``--op``, or the one the driving ground station claims on the bus (the retained
   ``aoa/v2/<op>/ground/status`` with ``state: online``); its ``started_s`` is the base of every ToA.
2. Talks to its own autopilot as a MAVLink component of its own (:mod:`~aoa_rescue.onboard.autopilot`):
   the position track, GNSS time, the flight mode and the mission, whose hover waypoints are its stops.
3. Measures only while the hover is steady (:mod:`~aoa_rescue.onboard.stops`): the interpolated position
   is within the acceptance radius of one of its mission's stops and the speed under ``STEADY_M_S``.
4. Stamps every arrival in GNSS time and takes the position interpolated to that instant
   (:mod:`~aoa_rescue.onboard.track`).
5. Numbers, signs and commits each measurement to the durable outbox before publishing it (several in
   flight); re-sends what the ground asks for again (``resend_topic``).
6. Says how it is: the retained status (last will ``offline``) with its receiver's and time source's
   health, and a STATUSTEXT to the ground station (routed by the autopilot) when one fails.
7. Without ``--op`` it follows operations: once its operation's ground station says ``finished`` (its
   signed claim), it delivers what is left (bounded) and waits for the next genuine claim, so the same
   process serves successive sorties.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from collections.abc import Coroutine
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from aoa_rescue.aio import cancel_and_wait, supervised
from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.bus.reporter import Reporter
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.onboard.autopilot import COMPID, Autopilot
from aoa_rescue.onboard.claims import find_operation, until_finished
from aoa_rescue.onboard.outbox import Outbox, OutboxError
from aoa_rescue.onboard.receivers import Arrival, ReceiverNoise, ReplayReceiver, SimulatedReceiver
from aoa_rescue.onboard.resend import ResendPolicy, serve_requests
from aoa_rescue.onboard.serial_port import read_serial
from aoa_rescue.onboard.track import Sample
from aoa_rescue.plan.scenario import Scenario, TeamConfig, VehicleConfig
from aoa_rescue.report import Measurement, resend_topic

__all__ = ["Agent", "AgentConfig", "find_operation"]

log = logging.getLogger(__name__)

DEVICE_PARTS = ("receiver", "outbox")  # health fields that stop the measuring when not "ok"
FINISH_DRAIN_S = 30.0  # an operation finished: its last reports get this long to reach the broker
COUNTS_EVERY_S = 60.0  # the agent's counts go to its log this often
STATUS_REPEAT_S = 10.0  # a failure that lasts is said again this often (a ground station may join late)


@dataclass(frozen=True)
class AgentConfig:
    """What one agent needs (``aoa-rescue onboard`` flags)."""

    scenario: Scenario
    team: TeamConfig
    vehicle: VehicleConfig
    link: str
    broker: BrokerAddress
    data_dir: Path
    key: bytes | None
    op: str | None = None
    receiver: str = "simulated"  # "simulated" | "replay:FILE" | "serial:DEVICE:BAUD"
    signing_key: bytes | None = None
    seed: int = 0


@dataclass
class AgentState:
    """What the agent knows now (for tests and its status)."""

    measured: int = 0
    not_steady: int = 0  # pulses heard away from a stop, moving, or outside its hover item in AUTO
    uncovered: int = 0  # pulses no two position samples bracket (or only ones over MAX_GAP_MS apart)
    refused_requests: int = 0  # resend requests malformed, unsigned or forged
    invalid_arrivals: int = 0  # arrivals that cannot be a measurement (a pulse < 0, a ToA before the base)
    no_time: int = 0  # pulses not measured while GNSS time was lost
    unkept: int = 0  # arrivals the outbox could not keep (a full disk): not measured, not sent
    stray_messages: int = 0  # messages the broker delivered from a topic not subscribed to
    health: dict[str, str] = field(default_factory=lambda: {"receiver": "ok", "time": "waiting"})

    def summary(self, op: str, made: int, waiting: int) -> str:
        """The counts in one line, with the outbox's ``made`` reports of which ``waiting`` unacknowledged."""
        return (
            f"operation {op or '(none yet)'}: {self.measured} measured, {made} in the outbox, "
            f"{made - waiting} acknowledged by the broker, {waiting} waiting; not steady {self.not_steady}, "
            f"no GNSS time {self.no_time}, no position {self.uncovered}, invalid {self.invalid_arrivals}, "
            f"not kept (outbox) {self.unkept}, resend requests refused {self.refused_requests}"
        )


class Agent:
    """One vehicle's onboard agent (module docstring); ``await Agent(cfg).run()``."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self._fresh()

    def _fresh(self) -> None:
        """Everything that belongs to one operation, as at its start (the next operation starts clean)."""
        self.state = AgentState()
        self.autopilot = Autopilot(
            self.cfg.vehicle, self.cfg.team.acceptance_radius_m, self.state.health, self._process
        )
        self.track, self.time = self.autopilot.track, self.autopilot.time
        self._resend_policy = ResendPolicy()
        self._said_stop: int | None = None
        self.op = ""
        self.base_s = 0.0
        self.outbox: Outbox | None = None
        self.reporter: Reporter | None = None
        self._heard_until: float | None = None
        self._pending: list[Arrival] = []
        self._tasks: list[asyncio.Task[None]] = []
        self.simulated: SimulatedReceiver | None = None

    @property
    def ready(self) -> bool:
        """Measuring can begin: the operation found, the mission downloaded (as the autopilot counts it),
        GNSS time paired and a position sample in (a simulated fleet's clock waits for this)."""
        return self.not_ready() is None

    def not_ready(self) -> str | None:
        """Why measuring cannot begin (None: it can); the ground reads it in the signed status before it
        arms the drone (``health.measuring``)."""
        st = self.state
        if self.reporter is None:
            return "not in an operation"
        if (why := self.autopilot.not_ready()) is not None:
            return why
        for part in DEVICE_PARTS:
            said = st.health.get(part, "ok")
            if said != "ok":
                return f"{part}: {said}"
        return None

    async def run(self) -> None:
        """Serve operations until cancelled: with ``cfg.op`` that one; else the newest genuine claim, and
        when its ground station says it has finished, the next one (the same process serves successive
        sorties: an agent left on an ended operation would fly for nobody)."""
        while True:
            await self._operation()
            self._fresh()

    async def _operation(self) -> None:
        """Find the operation, open the outbox, the link and the publisher; run until cancelled, or (when
        following operations) until the operation's genuine claim says ``finished`` and the outbox is
        delivered (bounded: ``FINISH_DRAIN_S``; what is left stays in its outbox file)."""
        cfg = self.cfg
        self.op, self.base_s = await find_operation(cfg.broker, cfg.op, team=cfg.team.name, key=cfg.key)
        log.info(
            "%s/%s: joined operation %s (claimed by its ground station; ToA base %.3f)",
            cfg.team.name,
            cfg.vehicle.name,
            self.op,
            self.base_s,
        )
        path = cfg.data_dir / f"outbox-{self.op}-{cfg.team.name}-{cfg.vehicle.name}.db"
        with Outbox(path, self.op, cfg.team.name, cfg.vehicle.name, cfg.key) as outbox:
            self.outbox = outbox
            self.reporter = Reporter(
                cfg.broker,
                self.op,
                cfg.team.name,
                cfg.vehicle.name,
                key=cfg.key,
                on_acked=lambda r: outbox.acked(r.seq),
                gnss_time=self.autopilot.gnss_now,
            )
            self.reporter.last_seq = outbox.last_seq
            self.autopilot.stops.last_stop = outbox.last_stop()
            for r in outbox.unacked():  # measured before a restart, never acknowledged: send again
                self.reporter.resend(r)
            self._make_receiver()
            async with MavEndpoint(
                cfg.link, sysid=cfg.vehicle.sysid, compid=COMPID, signing_key=cfg.signing_key
            ) as link:
                self.autopilot.link = link
                link.add_handler(self.autopilot.on_message)
                loop = asyncio.get_running_loop()
                self._tasks = [
                    loop.create_task(self.reporter.run(), name="reporter"),
                    loop.create_task(self.autopilot.heartbeat(), name="heartbeat"),
                    loop.create_task(self._requests(), name="resend requests"),
                    loop.create_task(self._health(), name="health"),
                ]
                if cfg.op is None:  # following operations: this one ends with its ground's word
                    ended = until_finished(cfg.broker, self.op, cfg.team.name, cfg.vehicle.name, cfg.key)
                    self._tasks.append(loop.create_task(ended, name="operation end"))
                if cfg.receiver.startswith("replay:"):
                    self._tasks.append(loop.create_task(self._replay(Path(cfg.receiver[7:])), name="replay"))
                elif cfg.receiver.startswith("serial:"):
                    port = read_serial(cfg.receiver[7:], self.base_s, self.hear, self._receiver_health)
                    self._tasks.append(loop.create_task(port, name="receiver"))
                for task in self._tasks:  # a part that fails is logged at ERROR, and ends the agent (loudly)
                    supervised(task)
                try:
                    done, _ = await asyncio.wait(self._tasks, return_when=asyncio.FIRST_COMPLETED)
                    for t in done:
                        t.result()  # a part that failed ends the agent (it was logged at ERROR)
                    delivered = await self.reporter.flush(FINISH_DRAIN_S)
                    log.info(
                        "operation %s finished by its ground station; %s; now waiting for the next one",
                        self.op,
                        "everything delivered" if delivered else f"undelivered reports stay in {path}",
                    )
                finally:  # the summary first: a second cancellation may cut the wait below short
                    log.info("stopping: %s", self.counts_line())
                    await cancel_and_wait(self._tasks)
                    await self.autopilot.close()

    def _make_receiver(self) -> None:
        cfg = self.cfg
        if cfg.receiver != "simulated":
            return
        sim = cfg.scenario.simulation
        if sim.emitter is None:
            raise ValueError("the simulated receiver needs [simulation].emitter in the scenario")
        self.simulated = SimulatedReceiver(
            sim.emitter,
            sim.pulse_period_s,
            self.base_s,
            ReceiverNoise.of_simulation(cfg.team, sim),
            (cfg.seed, cfg.vehicle.sysid),
        )

    # --- measuring -----------------------------------------------------------------------------------

    def _process(self) -> None:
        """New position sample: the simulated receiver hears the pulses emitted up to it; arrivals from a
        real receiver wait here until the track covers their instant. Positions are interpolated at the
        instant rounded to the autopilot clock's whole millisecond (≤ 2.5 mm at 5 m/s): the same instant
        whatever the float rounding of the GNSS pairing, so a simulation repeats exactly."""
        newest = self.track.newest_ms
        if newest is None or not self.time.valid:
            return
        now = self.time.unix_s(newest)
        if self.autopilot.time_lost():
            self._without_time(now)  # the pairing is stale: no measuring until GNSS time is back
            return
        if self.simulated is not None:
            start = now if self._heard_until is None else self._heard_until
            for p in self.simulated.pulses_between(start, now):
                where = self.track.at(round(self.time.boot_ms(self.simulated.emitted_s(p))))
                if where is None:
                    self.state.uncovered += 1
                    continue
                self._measure(self.simulated.hear(p, where), where, self.simulated.reported(p, where))
            self._heard_until = now
        waiting = []
        for a in self._pending:
            try:
                where = self.track.at(round(self.time.boot_ms(a.unix_s)))
                if where is not None:
                    self._measure(a, where)
                elif self.time.boot_ms(a.unix_s) > newest:
                    waiting.append(a)  # not covered yet
                else:
                    self.state.uncovered += 1
            except (ValueError, OverflowError) as exc:  # one bad arrival is dropped; the others measured
                self._invalid(a, exc)
        self._pending = waiting

    def _without_time(self, now_s: float) -> None:
        """GNSS time lost: what was heard meanwhile is counted, not measured (a stale pairing would place
        it wrongly, and the serial receiver's extrapolation grows without bound)."""
        self.state.no_time += len(self._pending)
        self._pending = []
        if self.simulated is not None:
            start = now_s if self._heard_until is None else self._heard_until
            self.state.no_time += len(self.simulated.pulses_between(start, now_s))
            self._heard_until = now_s

    def _outbox_health(self, said: str) -> None:
        if self.state.health.get("outbox", "ok") == said:
            return
        self.state.health["outbox"] = said  # published by ``_health`` with any other change
        if said != "ok":
            log.error("outbox %s: measurements are not kept until it can be", said)
            self.autopilot.statustext(f"outbox {said}"[:50])

    def _invalid(self, a: Arrival, exc: BaseException) -> None:
        self.state.invalid_arrivals += 1
        n = self.state.invalid_arrivals
        if n <= 3 or n % 1000 == 0:
            log.warning("dropped an arrival that cannot be a measurement (%s): %s (%d so far)", a, exc, n)

    def hear(self, a: Arrival) -> None:
        """An arrival from a receiver driver (replay, serial); measured once the track covers it. One that
        cannot be a measurement (a pulse < 0, a ToA at or before the operation's base, a time that is not
        finite) is counted and dropped here."""
        if a.pulse < 0 or a.toa_ps <= 0 or not math.isfinite(a.unix_s):
            self._invalid(a, ValueError("pulse < 0 or ToA before the base"))
            return
        self._pending.append(a)
        self._process()

    def _measure(self, a: Arrival, where: Sample, reported: Sample | None = None) -> None:
        """Keep and publish one arrival, if the vehicle was steady at a stop (``where``); the report
        carries ``reported`` (a simulated GNSS error), else ``where``."""
        stop = self.autopilot.steady_stop(where)
        if stop is None:
            self.state.not_steady += 1
            return
        m = measurement_of(self.cfg, stop, a, reported or where)
        assert self.outbox is not None and self.reporter is not None
        try:
            r = self.outbox.add(m)  # committed before it is published
        except OutboxError as exc:  # a full disk: said in the status and the log, the arrival counted
            self._outbox_health(str(exc)[:60])
            self.state.unkept += 1
            return
        self._outbox_health("ok")
        self.reporter.send_numbered(r)
        if stop != self._said_stop:  # what the pilot reads over SSH, or in the journal
            self._said_stop = stop
            log.info("measuring stop %d (pulse %d)", stop + 1, a.pulse)
        self.state.measured += 1

    def _receiver_health(self, state: str) -> None:
        if state != self.state.health.get("receiver"):
            if state != "ok":
                self.autopilot.statustext(f"receiver: {state}")
            self.state.health["receiver"] = state
            if self.reporter is not None:
                self.reporter.set_health(**self.state.health)

    async def _replay(self, path: Path) -> None:
        """Feed recorded arrivals as the track covers them (a field log replayed against a flight)."""
        for a in ReplayReceiver(path).arrivals():
            self.hear(a)
            await asyncio.sleep(0)

    # --- the bus -------------------------------------------------------------------------------------

    def _requests(self) -> Coroutine[Any, Any, None]:
        """The subscription to this vehicle's resend requests (``serve_requests``)."""
        cfg = self.cfg

        def stray() -> None:
            self.state.stray_messages += 1

        return serve_requests(
            cfg.broker,
            f"aoa-agent-{self.op}-{cfg.team.name}-{cfg.vehicle.name}-resend",
            resend_topic(self.op, cfg.team.name, cfg.vehicle.name),
            self._resend,
            stray,
        )

    def _resend(self, payload: object) -> None:
        """One request for reports again (``ResendPolicy.asked``): served from the outbox when genuine,
        fresh and within the rate; anything else refused and counted; it never ends the agent."""
        assert self.outbox is not None and self.reporter is not None
        cfg = self.cfg
        topic = resend_topic(self.op, cfg.team.name, cfg.vehicle.name)
        asked = self._resend_policy.asked(payload, cfg.key, topic, self.autopilot.gnss_now())
        self.state.refused_requests = self._resend_policy.refused
        if asked is not None:
            for r in self.outbox.range(*asked):
                self.reporter.resend(r)

    def counts_line(self) -> str:
        """What the agent has done so far, in one line (every minute, and at the end)."""
        ob = self.outbox
        made, waiting = (0, 0) if ob is None else (ob.last_seq, len(ob.unacked()))
        return self.state.summary(self.op, made, waiting)

    async def _health(self) -> None:
        """The time source's health into the status and, when it changes for the worse, a STATUSTEXT;
        every failure that lasts is said again each ``STATUS_REPEAT_S`` (a STATUSTEXT reaches only the
        ground stations the autopilot knows when it is sent)."""
        loop = asyncio.get_running_loop()
        last_said = counted = loop.time()
        published: dict[str, str] = {}
        while True:
            await asyncio.sleep(1.0)
            if loop.time() - counted >= COUNTS_EVERY_S:
                counted = loop.time()
                log.info("%s", self.counts_line())
            state = self.autopilot.time_state()
            measuring = self.not_ready() or "ok"
            if measuring != self.state.health.get("measuring"):
                log.info("measuring: %s", "ready" if measuring == "ok" else measuring)
                self.state.health["measuring"] = measuring
            if state != self.state.health.get("time"):
                if state == "no GNSS time":
                    self.autopilot.statustext("no GNSS time: not measuring")
                    last_said = loop.time()
                self.state.health["time"] = state
            if self.reporter is not None and self.state.health != published:
                # any field: the mission's fingerprint changes alone when a new upload is downloaded
                published = dict(self.state.health)
                self.reporter.set_health(**published)
            if loop.time() - last_said >= STATUS_REPEAT_S:
                last_said = loop.time()
                if self.state.health.get("time") == "no GNSS time":
                    self.autopilot.statustext("no GNSS time: not measuring")
                for part in DEVICE_PARTS:
                    said = self.state.health.get(part, "ok")
                    if said != "ok":
                        self.autopilot.statustext(f"{part}: {said}")


def measurement_of(cfg: AgentConfig, stop: int, a: Arrival, where: Sample) -> Measurement:
    """The measurement of one arrival heard at ``stop`` with the vehicle at ``where`` (its instant in
    ISO 8601 UTC to the microsecond; the position to ~0.1 mm and 1 mm of altitude, as reports carry it)."""
    when = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(a.unix_s)) + f".{int(a.unix_s % 1 * 1e6):06d}Z"
    return Measurement(
        cfg.team.name,
        cfg.vehicle.name,
        cfg.vehicle.role.value,
        stop,
        a.pulse,
        a.toa_ps,
        round(where.lat_deg, 9),
        round(where.lon_deg, 9),
        round(where.alt_m, 3),
        when,
    )
