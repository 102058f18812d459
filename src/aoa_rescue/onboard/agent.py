"""``aoa-rescue onboard``: one vehicle's agent on its companion computer.

What it does, in order of the data:

1. Finds its operation: ``--op``, or the one the driving ground station claims on the bus (the retained
   ``aoa/v2/<op>/ground/status`` with ``state: online``); its ``started_s`` is the base of every ToA.
2. Talks to its own autopilot as a MAVLink component of its own (the vehicle's system id, component 191
   ``MAV_COMP_ID_ONBOARD_COMPUTER``, heartbeat 1 Hz as ``MAV_TYPE_ONBOARD_CONTROLLER``): asks for
   GLOBAL_POSITION_INT (20 Hz), SYSTEM_TIME, MISSION_CURRENT; downloads the mission to learn its stops
   (the hover waypoints, in order; the CR's one is stop 0).
3. Measures only while the hover is steady: the interpolated position is within the acceptance radius
   of one of its mission's stops and the speed under ``STEADY_M_S``.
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
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import aiomqtt

from aoa_rescue.aio import Backoff, cancel_and_wait, supervised
from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.bus.reporter import Reporter
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.link.commands import VehicleControl, mode_name
from aoa_rescue.link.errors import LinkError
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.link.transport import MavEndpoint, Message
from aoa_rescue.onboard.claims import find_operation, until_finished
from aoa_rescue.onboard.outbox import Outbox, OutboxError
from aoa_rescue.onboard.receivers import (
    Arrival,
    ReceiverNoise,
    ReplayReceiver,
    SerialReceiver,
    SimulatedReceiver,
)
from aoa_rescue.onboard.resend import RESEND_MAX_REPORTS, ResendPolicy, resend_body
from aoa_rescue.onboard.track import PositionTrack, Sample, TimeBase
from aoa_rescue.plan.missions.items import MavCmd, MissionItem, stops_fingerprint
from aoa_rescue.plan.scenario import Scenario, TeamConfig, VehicleConfig
from aoa_rescue.report import Measurement, control_signed, resend_topic

__all__ = ["Agent", "AgentConfig", "find_operation"]

log = logging.getLogger(__name__)

COMPID = 191  # MAV_COMP_ID_ONBOARD_COMPUTER
MAV_TYPE_ONBOARD_CONTROLLER = 18
STEADY_M_S = 0.3  # a hover is steady below this speed
REFRESH_AFTER_S = 1.0  # a steady hover away from its stored item this long: the mission changed
POSITION_HZ = 20.0
TIME_LOST_S = 5.0  # no SYSTEM_TIME with GNSS time for this long: the time source has failed
DEVICE_PARTS = ("receiver", "outbox")  # health fields that stop the measuring when not "ok"
FINISH_DRAIN_S = 30.0  # an operation finished: its last reports get this long to reach the broker
COUNTS_EVERY_S = 60.0  # the agent's counts go to its log this often
STATUS_REPEAT_S = 10.0  # a failure that lasts is said again this often (a ground station may join late)
MAV_SEVERITY_WARNING = 4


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
class _Mission:
    stops: dict[int, int]  # wire seq → stop index
    items: list[MissionItem]


@dataclass
class AgentState:
    """What the agent knows now (for tests and its status)."""

    mission: _Mission | None = None
    current_seq: int | None = None
    mission_total: int | None = None  # as MISSION_CURRENT counts it (ArduPilot: without its home item)
    mode: str | None = None  # the autopilot's flight mode (HEARTBEAT), None until heard
    measured: int = 0
    not_steady: int = 0  # pulses heard away from a stop, moving, or outside its hover item in AUTO
    uncovered: int = 0
    refused_requests: int = 0  # resend requests malformed, unsigned or forged
    invalid_arrivals: int = 0  # arrivals that cannot be a measurement (a pulse < 0, a ToA before the base)
    no_time: int = 0  # pulses not measured while GNSS time was lost
    unkept: int = 0  # arrivals the outbox could not keep (a full disk): not measured, not sent
    stray_messages: int = 0  # messages the broker delivered from a topic not subscribed to
    health: dict[str, str] = field(default_factory=lambda: {"receiver": "ok", "time": "waiting"})


class Agent:
    """One vehicle's onboard agent (module docstring); ``await Agent(cfg).run()``."""

    def __init__(self, cfg: AgentConfig) -> None:
        self.cfg = cfg
        self._fresh()

    def _fresh(self) -> None:
        """Everything that belongs to one operation, as at its start (the next operation starts clean)."""
        self.track = PositionTrack()
        self.time = TimeBase()
        self.state = AgentState()
        self._resend_policy = ResendPolicy()
        self._said_stop: int | None = None
        self._side: set[asyncio.Task[None]] = set()  # one-shot tasks (mission downloads), kept and watched
        self.op = ""
        self.base_s = 0.0
        self.outbox: Outbox | None = None
        self.reporter: Reporter | None = None
        self.link: MavEndpoint | None = None
        self._heard_until: float | None = None
        self._pending: list[Arrival] = []
        self._last_time_s = -math.inf  # loop time of the last SYSTEM_TIME with GNSS time
        self._downloading = False
        self._elsewhere_since_ms: int | None = None  # since when a steady hover is away from its item
        self._refreshed_at: int | None = None  # the item a re-download was made for
        self._tasks: list[asyncio.Task[None]] = []
        self.simulated: SimulatedReceiver | None = None
        self._last_stop = -1  # stops are measured in order: one passed again later is not measured again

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
        if st.mission is None or st.mission_total != self._counted(st.mission.items) or self._downloading:
            return "no mission downloaded"
        if not st.mission.stops:
            return "its mission has no stops (not uploaded yet?)"
        if not self.time.valid:
            return "no GNSS time"
        if self.track.newest_ms is None:
            return "no position"
        for part in DEVICE_PARTS:
            said = st.health.get(part, "ok")
            if said != "ok":
                return f"{part}: {said}"
        return None

    @property
    def stop_of(self) -> Callable[[int], int | None]:
        """Stop index of a wire sequence number (None: not a stop)."""
        m = self.state.mission
        return (lambda _seq: None) if m is None else m.stops.get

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
                gnss_time=self._gnss_now,
            )
            self.reporter.last_seq = outbox.last_seq
            self._last_stop = outbox.last_stop()
            for r in outbox.unacked():  # measured before a restart, never acknowledged: send again
                self.reporter.resend(r)
            self._make_receiver()
            async with MavEndpoint(
                cfg.link, sysid=cfg.vehicle.sysid, compid=COMPID, signing_key=cfg.signing_key
            ) as link:
                self.link = link
                link.add_handler(self._on_message)
                loop = asyncio.get_running_loop()
                self._tasks = [
                    loop.create_task(self.reporter.run(), name="reporter"),
                    loop.create_task(self._heartbeat(), name="heartbeat"),
                    loop.create_task(self._resends(), name="resend requests"),
                    loop.create_task(self._health(), name="health"),
                ]
                if cfg.op is None:  # following operations: this one ends with its ground's word
                    ended = until_finished(cfg.broker, self.op, cfg.team.name, cfg.vehicle.name, cfg.key)
                    self._tasks.append(loop.create_task(ended, name="operation end"))
                if cfg.receiver.startswith("replay:"):
                    self._tasks.append(loop.create_task(self._replay(Path(cfg.receiver[7:])), name="replay"))
                elif cfg.receiver.startswith("serial:"):
                    self._tasks.append(loop.create_task(self._serial(cfg.receiver[7:]), name="receiver"))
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
                    await cancel_and_wait([*self._tasks, *self._side])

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

    # --- MAVLink -------------------------------------------------------------------------------------

    async def _heartbeat(self) -> None:
        assert self.link is not None
        beats = 0
        while True:
            self.link.send(self.link.mav.heartbeat_encode(MAV_TYPE_ONBOARD_CONTROLLER, 8, 0, 0, 4))
            if beats % 5 == 0:  # ask (again: a reboot forgets) for what we need, at our rates
                self._request_streams()
            beats += 1
            await asyncio.sleep(1.0)

    def _request_streams(self) -> None:
        assert self.link is not None
        VehicleControl(self.link, self.cfg.vehicle.sysid, self.cfg.vehicle.autopilot).request_telemetry()
        self._ask(33, 1.0 / POSITION_HZ)
        self._ask(2, 1.0)

    def _ask(self, msg_id: int, period_s: float) -> None:
        assert self.link is not None
        sysid = self.cfg.vehicle.sysid
        self.link.send(
            self.link.mav.command_long_encode(sysid, 1, 511, 0, msg_id, period_s * 1e6, 0, 0, 0, 0, 0), sysid
        )

    def statustext(self, text: str, severity: int = MAV_SEVERITY_WARNING) -> None:
        """A STATUSTEXT from the agent (the autopilot routes it to the ground station)."""
        if self.link is not None:
            self.link.send(
                self.link.mav.statustext_encode(
                    severity, f"AOA {self.cfg.vehicle.name}: {text}"[:50].encode()
                )
            )

    def _on_message(self, msg: Message) -> None:
        if msg.get_srcSystem() != self.cfg.vehicle.sysid or msg.get_srcComponent() != 1:
            return
        t = msg.get_type()
        if t == "SYSTEM_TIME":
            if int(msg.time_unix_usec) > 0:
                self._last_time_s = asyncio.get_running_loop().time()
            resets = self.time.resets
            self.time.update(int(msg.time_unix_usec), int(msg.time_boot_ms))
            if self.time.resets != resets:
                log.warning(
                    "GNSS time jumped by %+.3f s (GPS time reacquired, or the autopilot rebooted): a new time "
                    "pairing; arrivals while it was unconfirmed were not stamped",
                    self.time.last_jump_s,
                )
        elif t == "GLOBAL_POSITION_INT":
            if (int(msg.lat), int(msg.lon)) == (0, 0):
                return  # no position estimate yet
            self.track.add(
                Sample(
                    int(msg.time_boot_ms),
                    msg.lat / 1e7,
                    msg.lon / 1e7,
                    msg.relative_alt / 1000.0,
                    msg.vx / 100.0,
                    msg.vy / 100.0,
                    msg.vz / 100.0,
                )
            )
            self._process()
        elif t == "HEARTBEAT":
            self.state.mode = mode_name(self.cfg.vehicle.autopilot, int(msg.custom_mode))
        elif t == "MISSION_CURRENT":
            self.state.current_seq = int(msg.seq)
            total = int(msg.total)
            if (self.state.mission is None or total != self.state.mission_total) and not self._downloading:
                self.state.mission_total = total
                self._downloading = True
                self._download_later()

    def _counted(self, items: list[MissionItem]) -> int:
        """The mission's length as the autopilot's MISSION_CURRENT counts it: ArduPilot leaves its home
        item out (``GCS_MAVLINK::send_mission_current``; a recorded 6-item upload reads ``total: 5``),
        PX4 has none. Compared with our own count, every MISSION_CURRENT would start a download."""
        return max(len(items) - 1, 0) if self.cfg.vehicle.autopilot.value == "ardupilot" else len(items)

    def _download_later(self) -> None:
        """Download the mission in a task of its own, kept and watched: a failure is logged at ERROR."""
        task = asyncio.get_running_loop().create_task(self._download(), name="mission download")
        self._side.add(task)
        task.add_done_callback(self._side_ended)

    def _side_ended(self, task: asyncio.Task[None]) -> None:
        self._side.discard(task)
        if not task.cancelled() and task.exception() is not None:
            log.error("%s failed", task.get_name(), exc_info=task.exception())

    async def _download(self) -> None:
        """The mission from the autopilot: its hover waypoints (hold > 0), in order, are the stops."""
        assert self.link is not None
        try:
            items = await MissionClient(self.link).download(self.cfg.vehicle.sysid)
        except LinkError as exc:
            log.warning("mission download failed: %s", exc)
            self.state.mission_total = None
            return
        finally:
            self._downloading = False
        stops: dict[int, int] = {}
        for seq, it in enumerate(items):
            if seq == 0 and self.cfg.vehicle.autopilot.value == "ardupilot":
                continue  # home
            if it.command == MavCmd.NAV_WAYPOINT and it.param1 > 0:
                stops[seq] = len(stops)
        self.state.health["mission"] = stops_fingerprint([(items[q].lat_e7, items[q].lon_e7) for q in stops])
        if self.cfg.vehicle.role.value == "center":
            stops = dict.fromkeys(stops, 0)
        self.state.mission = _Mission(stops, items)
        self.state.mission_total = self._counted(items)
        log.info("mission of %d items, %d stops", len(items), len(set(stops.values())))

    # --- measuring -----------------------------------------------------------------------------------

    def _steady_stop(self, where: Sample) -> int | None:
        """The stop this sample hovers steadily at, or None. Found by position among the mission's stops,
        not from the MISSION_CURRENT that came last (it lags or leads the hover by a message, which would
        make the pulses at a hover's edges depend on when messages happened to arrive); in order, so a stop
        passed over again later (the return to a take-off point that is the first stop) is not measured.
        A stop is begun only in AUTO on its hover item (:meth:`_flying_item_of`): a vehicle braking near
        a stop in RTL, or on its way elsewhere, measures nothing (as recorded on ArduCopter, an explorer
        sent home braked 0.08 m from its next stop)."""
        m, seq = self.state.mission, self.state.current_seq
        if m is None or where.speed_m_s > STEADY_M_S:
            return None
        radius = max(self.cfg.team.acceptance_radius_m, 0.5)
        for item, stop in m.stops.items():
            wp = m.items[item]
            e, n, _ = geodetic_to_enu(where.lat_deg, where.lon_deg, 0.0, wp.lat_deg, wp.lon_deg)
            if math.hypot(float(e), float(n)) <= radius and abs(where.alt_m - wp.alt_m) <= max(radius, 1.0):
                self._elsewhere_since_ms = None
                if stop < self._last_stop:  # flown before: an explorer's return passes over its first stop
                    return None
                if not self._flying_item_of(stop, seq):
                    return None
                self._last_stop = stop
                return stop
        if seq is not None and seq in m.stops:
            self._hovering_elsewhere(where, seq)
        return None

    def _flying_item_of(self, stop: int, seq: int | None) -> bool:
        """May a steady sample at ``stop``'s position be measured? Going on with the stop being measured:
        yes, whatever MISSION_CURRENT and the mode say by now (they move on as the hold ends, a message
        before the vehicle does, and a hover's last pulses must not depend on when a message happened to
        arrive: a simulation repeats exactly). A stop not measured yet: only in AUTO, with the autopilot
        on that stop's hover item or on its way into it (a take-off or DO command before it, no waypoint
        between: an explorer that takes off at its first stop). Unknown (nothing heard yet): yes."""
        if self._last_stop == stop:
            return True
        if self.state.mode is not None and self.state.mode != "AUTO":
            return False
        m = self.state.mission
        if seq is None or m is None:
            return True
        items = sorted(i for i, s in m.stops.items() if s == stop)
        if seq in items:
            return True
        return 0 <= seq < items[0] and all(
            m.items[i].command != MavCmd.NAV_WAYPOINT for i in range(seq, items[0])
        )

    def _hovering_elsewhere(self, where: Sample, seq: int) -> None:
        """Hovering steadily at a stop item, but not where our copy of the mission has it: the ground has
        replaced the mission in flight (a re-plan keeps the item count, so MISSION_CURRENT cannot tell).
        After ``REFRESH_AFTER_S`` of it, download the mission again (once per item): a leg's start, at rest
        for a moment, does not trigger it, and by a hover's time the ground's upload is long done."""
        since = self._elsewhere_since_ms
        if since is None:
            self._elsewhere_since_ms = where.boot_ms
            return
        if where.boot_ms - since < REFRESH_AFTER_S * 1000 or self._downloading or self._refreshed_at == seq:
            return
        self._refreshed_at = seq
        self._downloading = True
        log.info("hovering at item %d away from its stored position: downloading the mission again", seq)
        self._download_later()

    def _process(self) -> None:
        """New position sample: the simulated receiver hears the pulses emitted up to it; arrivals from a
        real receiver wait here until the track covers their instant. Positions are interpolated at the
        instant rounded to the autopilot clock's whole millisecond (≤ 2.5 mm at 5 m/s): the same instant
        whatever the float rounding of the GNSS pairing, so a simulation repeats exactly."""
        newest = self.track.newest_ms
        if newest is None or not self.time.valid:
            return
        now = self.time.unix_s(newest)
        if self._time_lost():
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

    def _time_lost(self) -> bool:
        """GNSS time came over the link, then stopped for ``TIME_LOST_S``: the pairing is stale."""
        if not math.isfinite(self._last_time_s):
            return False
        return asyncio.get_running_loop().time() - self._last_time_s >= TIME_LOST_S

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
            self.statustext(f"outbox {said}"[:50])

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
        stop = self._steady_stop(where)
        if stop is None:
            self.state.not_steady += 1
            return
        cfg = self.cfg
        when = time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(a.unix_s)) + f".{int(a.unix_s % 1 * 1e6):06d}Z"
        m = Measurement(
            cfg.team.name,
            cfg.vehicle.name,
            cfg.vehicle.role.value,
            stop,
            a.pulse,
            a.toa_ps,
            round((reported or where).lat_deg, 9),
            round((reported or where).lon_deg, 9),
            round((reported or where).alt_m, 3),
            when,
        )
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

    async def _serial(self, spec: str) -> None:
        """The UWB receiver on a serial port (``DEVICE:BAUD``), its line protocol (``SerialReceiver``);
        a port that fails is said (status, STATUSTEXT) and opened again."""
        import serial  # pyserial

        device, _, baud = spec.rpartition(":")
        parser = SerialReceiver(self.base_s)
        loop = asyncio.get_running_loop()
        while True:
            try:
                port = serial.Serial(device, int(baud), timeout=0)
            except (serial.SerialException, ValueError) as exc:
                self._receiver_health(f"cannot open {device}: {exc}"[:60])
                await asyncio.sleep(2.0)
                continue
            self._receiver_health("ok")
            buf = b""
            ready = asyncio.Event()
            loop.add_reader(port.fileno(), ready.set)
            try:
                while True:
                    await ready.wait()
                    ready.clear()
                    try:
                        buf += port.read(port.in_waiting or 1)
                    except serial.SerialException as exc:
                        self._receiver_health(f"read failed: {exc}"[:60])
                        break
                    *lines, buf = buf.split(b"\n")
                    buf = buf[-4096:]
                    for line in lines:
                        stale = parser.stale
                        a = parser.feed(line.decode("ascii", "replace"))
                        if parser.stale > stale:
                            self._receiver_health("no PPS: not measuring")  # said once, counted
                        if a is not None:
                            self._receiver_health("ok")
                            self.hear(a)
            finally:
                loop.remove_reader(port.fileno())
                port.close()
            await asyncio.sleep(1.0)

    def _receiver_health(self, state: str) -> None:
        if state != self.state.health.get("receiver"):
            if state != "ok":
                self.statustext(f"receiver: {state}")
            self.state.health["receiver"] = state
            if self.reporter is not None:
                self.reporter.set_health(**self.state.health)

    async def _replay(self, path: Path) -> None:
        """Feed recorded arrivals as the track covers them (a field log replayed against a flight)."""
        for a in ReplayReceiver(path).arrivals():
            self.hear(a)
            await asyncio.sleep(0)

    # --- the bus -------------------------------------------------------------------------------------

    async def _resends(self) -> None:
        """Serve the ground's requests for reports again, from the outbox (bounded per request)."""
        cfg = self.cfg
        topic = resend_topic(self.op, cfg.team.name, cfg.vehicle.name)
        client_id = f"aoa-agent-{self.op}-{cfg.team.name}-{cfg.vehicle.name}-resend"
        backoff = Backoff(0.5)
        while True:
            try:
                async with cfg.broker.client(client_id, clean_session=True) as c:
                    await c.subscribe(topic, qos=1)
                    backoff.reset()
                    async for m in c.messages:
                        if str(m.topic) != topic:  # a broker that delivers another topic's (amqtt did)
                            self.state.stray_messages += 1
                            continue
                        self._resend(m.payload)
            except aiomqtt.MqttError:
                await backoff.wait()

    def _resend(self, payload: object) -> None:
        """One request (``onboard.resend``): served from the outbox when genuine and within the rate;
        anything else refused and counted; it never ends the agent."""
        assert self.outbox is not None and self.reporter is not None
        cfg = self.cfg
        body = resend_body(payload)
        topic = resend_topic(self.op, cfg.team.name, cfg.vehicle.name)
        if body is None:
            self._refuse("malformed")
        elif cfg.key is not None and not control_signed(cfg.key, topic, body):
            self._refuse("not signed with the team's key")
        elif (why := self._resend_policy.replayed(body, self._gnss_now())) is not None:
            self._refuse(why)
        elif not self._resend_policy.allow():
            self._refuse("over the rate limit")
        else:
            first, last = int(body["first"]), int(body["last"])
            for r in self.outbox.range(max(first, 1), min(last, first + RESEND_MAX_REPORTS)):
                self.reporter.resend(r)

    def _gnss_now(self) -> float | None:
        """GNSS time of the newest position sample (None before GNSS time and a position)."""
        newest = self.track.newest_ms
        return self.time.unix_s(newest) if self.time.valid and newest is not None else None

    def _refuse(self, why: str) -> None:
        self._resend_policy.refuse(why)
        self.state.refused_requests = self._resend_policy.refused

    def counts_line(self) -> str:
        """What the agent has done so far, in one line (every minute, and at the end)."""
        s, ob = self.state, self.outbox
        waiting = 0 if ob is None else len(ob.unacked())
        made = 0 if ob is None else ob.last_seq
        return (
            f"operation {self.op or '(none yet)'}: {s.measured} measured, {made} in the outbox, "
            f"{made - waiting} acknowledged by the broker, {waiting} waiting; not steady {s.not_steady}, no GNSS time "
            f"{s.no_time}, invalid {s.invalid_arrivals}, not kept (outbox) {s.unkept}, resend requests refused "
            f"{s.refused_requests}"
        )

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
            ok = self.time.valid and loop.time() - self._last_time_s < TIME_LOST_S
            state = "ok" if ok else ("no GNSS time" if self.time.valid else "waiting")
            measuring = self.not_ready() or "ok"
            if measuring != self.state.health.get("measuring"):
                log.info("measuring: %s", "ready" if measuring == "ok" else measuring)
                self.state.health["measuring"] = measuring
            if state != self.state.health.get("time"):
                if state == "no GNSS time":
                    self.statustext("no GNSS time: not measuring")
                    last_said = loop.time()
                self.state.health["time"] = state
            if self.reporter is not None and self.state.health != published:
                # any field: the mission's fingerprint changes alone when a new upload is downloaded
                published = dict(self.state.health)
                self.reporter.set_health(**published)
            if loop.time() - last_said >= STATUS_REPEAT_S:
                last_said = loop.time()
                if self.state.health.get("time") == "no GNSS time":
                    self.statustext("no GNSS time: not measuring")
                for part in DEVICE_PARTS:
                    said = self.state.health.get(part, "ok")
                    if said != "ok":
                        self.statustext(f"{part}: {said}")
