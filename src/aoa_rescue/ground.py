"""The ground station as one service: missions, links, telemetry, collector.

``aoa-rescue run`` and the console both drive a :class:`Ground`; neither has a copy of its logic. Inside:
one MAVLink endpoint per scenario link (with a ground-station heartbeat) shared by the uploader, the
commands and a telemetry monitor; the collector on the broker (the embedded one when the scenario names
none). It holds no simulation: a :class:`Fleet` it is given (``simfleet.SimulatedFleet``) is started at the
right moment and then reached only as real drones are, over MAVLink and the bus.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import math
import secrets
import time
from collections.abc import Callable, Coroutine
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol

import aiomqtt
import numpy as np

from .aio import cancel_and_wait
from .bus.broker import BrokerAddress, BusError, EmbeddedBroker
from .bus.collector import Collector, VehicleGaps, check_claim
from .decisions import Decision, Design, design, design_outcome, terminate, termination_outcome
from .errors import AoaRescueError, SafetyViolation
from .fusion.operation import OperationEstimate
from .fusion.team import StopData, estimate_team, stop_data
from .geodesy import enu_to_geodetic, geodetic_to_enu
from .link.commands import AP_MODES, PX4_MODES, MissionState, VehicleControl, statustext
from .link.errors import LinkError, NotReadyError
from .link.fleet import UploadOutcome, upload_with
from .link.health import TELEMETRY, Readiness
from .link.mission import MissionClient
from .link.policy import TransferPolicy
from .link.transport import MavEndpoint, Message
from .mapping import operation_geojson
from .missions.builder import TeamMissions, center_mission, explorer_mission
from .missions.formats import plan_json, write_plan
from .missions.items import Mission, e7
from .missions.output import MissionSet, prepare, write_mission_set
from .missions.safety import check as check_flights
from .report import report_keys_from_env
from .scenario import Autopilot, LatLon, Scenario, TeamConfig
from .store import Store
from .tak import TakFeed

__all__ = [
    "LOST_AFTER_S",
    "Event",
    "Ground",
    "OperationFailedError",
    "VehicleState",
    "new_operation_id",
    "remember",
]

ATTACH_WAIT_S = 30.0  # --attach started with (or just before) the run: how long to wait for its store
LOST_AFTER_S = 1.5  # heartbeats come every 1 s: highlighted within two periods of the last one
TELEMETRY_CHECK_S = 5.0  # after asking a vehicle for its telemetry, say what has not arrived by then
READY_TIMEOUT_S = 90.0  # start: how long every vehicle may take to report a position estimate
LANDED_ALT_M = 1.0  # below this (relative) altitude, disarmed, a vehicle counts as landed
QUIET_S = 1.0  # the end of an operation: no report nor status for this long means none is on its way
TRACK_STEP_M = 1.0  # a flown track keeps a point each time the vehicle has moved this far
TRACK_MAX_POINTS = 20_000
STATUSTEXT_REPEAT_S = 60.0  # the same STATUSTEXT from the same component is logged once a minute
MAX_STOPS = 200  # as a scenario allows: an extension never gives a team more
STOP_REPORT_GRACE_S = 2.0  # after an explorer completes a stop, reports of it may still be on the way


@dataclass
class VehicleState:
    """What the ground station last heard from one vehicle."""

    mission: Mission
    last_heartbeat_s: float | None = None
    mode: str = "?"
    armed: bool = False
    alt_m: float | None = None
    battery_pct: int | None = None
    current_seq: int = 0
    mission_state: int = 0
    reached: list[int] = field(default_factory=list)
    uploaded: bool = False
    lost: bool = False
    readiness: Readiness = field(default_factory=Readiness)
    seen_s: dict[str, float] = field(default_factory=dict)  # message type → when last heard (monotonic)
    asked_s: float | None = None  # when its telemetry was last requested
    missing_said: frozenset[str] = frozenset()
    lat_deg: float | None = None
    lon_deg: float | None = None
    track: list[tuple[float, float]] = field(default_factory=list)  # (lat, lon) every TRACK_STEP_M
    terminated_at: int | None = None  # stops flown when the ground ended its measuring on the target

    def moved_to(self, lat_deg: float, lon_deg: float) -> None:
        """Record a reported position; the track keeps a point every ``TRACK_STEP_M`` (thinned by half
        when it reaches ``TRACK_MAX_POINTS``, so a long flight costs bounded memory)."""
        self.lat_deg, self.lon_deg = lat_deg, lon_deg
        if self.track:
            la, lo = self.track[-1]
            dn = (lat_deg - la) * 111_195.0
            de = (lon_deg - lo) * 111_195.0 * math.cos(math.radians(la))
            if math.hypot(de, dn) < TRACK_STEP_M:
                return
        self.track.append((lat_deg, lon_deg))
        if len(self.track) > TRACK_MAX_POINTS:
            self.track = self.track[::2]

    @property
    def label(self) -> str:
        """``team/vehicle (sysid N)``."""
        return self.mission.label

    def stop(self) -> int:
        """Stops reached so far (1-based count of hover waypoints reached)."""
        stops = set(self.mission.stop_seqs())
        return sum(1 for s in set(self.reached) if s in stops)

    def landed(self) -> bool:
        """Disarmed, on the ground (relative altitude below ``LANDED_ALT_M``), mission complete."""
        return (
            not self.armed
            and self.alt_m is not None
            and self.alt_m < LANDED_ALT_M
            and self.mission_state == MissionState.COMPLETE
        )

    def silent_s(self, now_s: float) -> float | None:
        """Seconds since the last heartbeat (None: never heard)."""
        return None if self.last_heartbeat_s is None else now_s - self.last_heartbeat_s


@dataclass(frozen=True)
class Event:
    """One line of the event log."""

    t_s: float
    level: str  # "info" | "warning" | "error"
    text: str
    decision: bool = False  # a re-plan or a termination, or why one was not made


class OperationFailedError(AoaRescueError):
    """A part of the ground station stopped (collector, link watch): the operation cannot go on unseen."""


def new_operation_id(now_s: float | None = None) -> str:
    """``YYYYMMDD-HHMMSS-xxxxxx`` (UTC, then 24 random bits): chosen when an operation starts."""
    stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(time.time() if now_s is None else now_s))
    return f"{stamp}-{secrets.token_hex(3)}"


def remember(store: Store, scenario: Scenario, planned: dict[str, int]) -> None:
    """Keep what replay needs: the scenario file's text and the planned K per team."""
    if scenario.source_text:
        store.set_meta("scenario_toml", scenario.source_text)
        store.set_meta("scenario_name", scenario.name)
    store.set_meta("planned_stops", json.dumps(planned, sort_keys=True))


def _decode_keys(text: str) -> dict[str, bytes]:
    """Per-team keys as a store keeps them (JSON of hex strings)."""
    return {t: bytes.fromhex(k) for t, k in json.loads(text).items()}


def _mode_name(autopilot: Autopilot, custom: int) -> str:
    if autopilot is Autopilot.ARDUPILOT:
        return next((k for k, v in AP_MODES.items() if v == custom), str(custom))
    main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
    return next((k for k, v in PX4_MODES.items() if v == (main, sub)), f"{main}.{sub}")


@dataclass(frozen=True)
class FleetContext:
    """What a fleet the ground station starts needs from it: the operation, the broker, the keys, the
    shared simulated clock (loop time and GNSS time of its epoch), the MAVLink key, where to keep files."""

    op: str
    broker: BrokerAddress
    keys: dict[str, bytes]
    epoch_loop_s: float
    epoch_utc_s: float
    signing_key: bytes | None
    out_dir: Path
    started_s: float  # the operation's start (GNSS time): the agents' ToA base and pulse 0


class Fleet(Protocol):
    """Vehicles the ground station starts itself (a simulation). ``links`` maps each scenario link to the
    one the ground uses; ``tasks`` are supervised like the ground's own; ``flush`` waits until every report
    made is on the bus."""

    links: dict[str, str]
    speedup: float

    async def start(self, ctx: FleetContext, missions: MissionSet) -> None: ...

    async def stop(self) -> None: ...

    async def flush(self, timeout_s: float) -> None: ...

    @property
    def tasks(self) -> list[asyncio.Task[None]]: ...


def _en(m: Mission, idx: int, c: LatLon) -> tuple[float, float]:
    it = m.items[idx]
    e, n, _ = geodetic_to_enu(it.lat_deg, it.lon_deg, 0.0, c.lat_deg, c.lon_deg)
    return float(e), float(n)


class Ground:
    """The ground-station service (module docstring); use as ``async with Ground(...) as g:``."""

    def __init__(
        self,
        scenario: Scenario,
        out_dir: Path,
        *,
        fleet: Fleet | None = None,
        policy: TransferPolicy | None = None,
        broker: str | None = None,
        attach: bool = False,
        fresh: bool = False,
        signing_key: bytes | None = None,
    ) -> None:
        simulate = fleet is not None
        if attach and simulate:
            raise AoaRescueError("--attach watches an operation another process runs: it cannot --simulate")
        if attach and not (broker or scenario.bus.broker):
            raise AoaRescueError(
                "--attach needs a named broker (an embedded one lives inside the other process)"
            )
        if not simulate and not attach and not (broker or scenario.bus.broker):
            raise AoaRescueError(
                "the scenario names no broker ([bus].broker or --broker): real vehicles cannot reach the "
                "embedded one, which listens on 127.0.0.1 only"
            )
        self.attached = attach
        # a simulation never resumes: its fake vehicles start again on the ground, its clock at pulse 0, and
        # their pulses would collide with the stored ones (counted as conflicts, the new data refused)
        self.fresh = fresh or simulate
        self.signing_key = signing_key  # MAVLink 2 signing of every link (and of the fake vehicles)
        self.op = ""
        self.failure: BaseException | None = None
        self.scenario, self.out_dir, self.simulate = scenario, out_dir, simulate
        self.fleet = fleet
        self.policy = policy or TransferPolicy()
        self.broker_url = broker if broker is not None else scenario.bus.broker
        self.missions: MissionSet = prepare(scenario)
        if not attach:
            write_mission_set(self.missions, out_dir)
        links = {(t.name, v.name): v.link for t, v in scenario.all_vehicles()}
        self.jobs = [(m, links[(m.team, m.vehicle)]) for _, m in self.missions.missions()]
        self.planned = {tp.team.name: tp.stops for tp in self.missions.plan.teams}
        self.stop_range = dict(self.planned)  # the stops the missions have (a termination keeps them)
        self.vehicles = {m.label: VehicleState(m) for m, _ in self.jobs}
        self._by_sysid = {
            v.mission.sysid: v for v in self.vehicles.values()
        }  # sysids are unique per scenario
        self.events: collections.deque[Event] = collections.deque(maxlen=500)
        self.event_count = 0  # lines logged so far (the deque keeps the last 500)
        self._said: dict[tuple[int, int, str], float] = {}  # STATUSTEXT (sysid, compid, text) → logged at
        self.keys: dict[str, bytes] = {}
        self.on_change: Callable[[], None] | None = None
        self._sigma_cache: dict[tuple[str, int], list[float | None]] = {}
        self._pulses_cache: dict[str, tuple[int, list[int]]] = {}  # team → (reports then, pulses per stop)
        self.collector: Collector | None = None
        self.tak: TakFeed | None = None
        self._collector_task: asyncio.Task[None] | None = None
        self.db_path = out_dir / "operation.db"
        self._stack = contextlib.AsyncExitStack()
        self._tasks: list[asyncio.Task[None]] = []
        self._links: dict[str, MavEndpoint] = {}
        self._clients: dict[str, MissionClient] = {}
        self._store: Store | None = None
        self._released: set[str] = set()  # teams whose CR's hold the ground station has ended
        self._terminated: set[str] = set()  # teams whose measuring ended on their target
        self._replanned: set[tuple[str, int]] = set()  # (team, stop) after which a re-plan was tried
        self._judged: set[tuple[str, int]] = set()  # (team, stop) after which the termination rule ran
        self._replanning: dict[str, asyncio.Lock] = {}  # one re-plan per team at a time
        self._side: list[asyncio.Task[None]] = []  # one-shot actions (CR release): cancelled at exit
        self._url_of = {m.sysid: u for m, u in self.jobs}

    # --- lifetime ------------------------------------------------------------------------------------

    async def __aenter__(self) -> Ground:
        try:
            await self._start()
        except BaseException:
            await self.__aexit__(None, None, None)
            raise
        return self

    async def _start(self) -> None:
        s = self._stack
        address = (
            BrokerAddress.parse(self.broker_url, self.scenario.bus.username, self.scenario.bus.tls_ca_file)
            if self.broker_url
            else (await s.enter_async_context(EmbeddedBroker())).address
        )
        if self.attached:
            # a private copy: the run's store is read, never written; then the live reports on the bus
            store = s.enter_context(Store(":memory:"))
            await self._await_store(ATTACH_WAIT_S)
            with Store(self.db_path) as theirs:
                for r in theirs.reports():
                    store.add_report(r)
                self.op = theirs.meta("operation_id") or ""
                started = float(theirs.meta("operation_started_s") or time.time())
                sim_keys = theirs.meta("simulation_keys")
                sim_clock = theirs.meta("simulation_clock")
                links = theirs.meta("links")
            if not self.op:
                raise AoaRescueError(f"--attach: {self.db_path} names no operation")
            keys = _decode_keys(sim_keys) if sim_keys else self._report_keys()
            if links:
                self._use_links(json.loads(links))
        else:
            self._archive_previous()
            await self._refuse_if_driven(address)
            store = s.enter_context(Store(self.db_path))
            self.op = store.meta("operation_id") or new_operation_id()
            started = float(store.meta("operation_started_s") or time.time())
            keys = self._report_keys(store)
            store.set_meta("operation_id", self.op)
            store.set_meta("operation_started_s", repr(started))
            remember(store, self.scenario, self.planned)
            self._store = store
            sim_clock = None
            if self.fleet is not None:  # a fresh clock: the fleet's vehicles start now
                sim_clock = json.dumps({"epoch_s": time.time(), "speedup": self.fleet.speedup})
                store.set_meta("simulation_clock", sim_clock)
                store.set_meta("links", json.dumps(self.fleet.links))
                self._use_links(self.fleet.links)
        clock = json.loads(sim_clock) if sim_clock else {"epoch_s": time.time(), "speedup": 1.0}
        self._sim_epoch_s, self._speedup = float(clock["epoch_s"]), float(clock["speedup"])
        self._sim_epoch_loop = asyncio.get_running_loop().time() - (time.time() - self._sim_epoch_s)
        self.keys = keys
        self.collector = Collector(
            self.scenario,
            store,
            address,
            self.planned,
            op=self.op,
            started_s=started,
            keys=keys,
            allow_unsigned=self.scenario.bus.allow_unsigned,
            clock=self.clock,
            on_event=self.log,
            read_only=self.attached,
            stop_range=self.stop_range,
        )
        self.collector.on_estimate = self._on_estimate
        self._collector_task = self._spawn(self.collector.run(), "collector")
        if self.scenario.tak.url and not self.attached:  # one feed per operation: the driving ground's
            self.tak = await s.enter_async_context(
                TakFeed(self.scenario.tak, self.scenario.teams, self.op, lambda: self.estimate, self.log)
            )
        if self.fleet is not None:
            ctx = FleetContext(
                self.op,
                address,
                keys,
                self._sim_epoch_loop,
                self._sim_epoch_s,
                self.signing_key,
                self.out_dir,
                started,
            )
            s.push_async_callback(self.fleet.stop)
            await self.fleet.start(ctx, self.missions)
            for task in self.fleet.tasks:
                task.add_done_callback(self._ended)
                self._tasks.append(task)
        for _, url in self.jobs:
            if url not in self._links:
                link = await s.enter_async_context(
                    MavEndpoint(url, heartbeat_s=1.0, signing_key=self.signing_key)
                )
                link.add_handler(self._telemetry)
                self._links[url] = link
                self._clients[url] = MissionClient(link, self.policy)
        self._spawn(self._watch(), "link watch")
        connected = asyncio.create_task(self.collector.connected.wait())
        await asyncio.wait([connected, *self._tasks], timeout=10, return_when=asyncio.FIRST_COMPLETED)
        connected.cancel()
        self.check()
        if not self.collector.connected.is_set():
            raise BusError(f"broker {address.url}: not reachable within 10 s")
        self.log(
            "info", f"ground station up: operation {self.op}, {len(self.jobs)} vehicles, broker {address.url}"
        )
        for m, _ in self.jobs:
            self.log(
                "info", f"{m.label}: take-off point {m.home_lat_e7 / 1e7:.7f}, {m.home_lon_e7 / 1e7:.7f}"
            )

    def _use_links(self, links: dict[str, str]) -> None:
        """Reach the vehicles on other links than the scenario's (a simulated fleet's free ports)."""
        self.jobs = [(m, links.get(u, u)) for m, u in self.jobs]
        self._url_of = {m.sysid: u for m, u in self.jobs}

    async def _refuse_if_driven(self, address: BrokerAddress) -> None:
        """Resuming an operation another live ground station drives: refuse before touching its store."""
        if not self.db_path.is_file():
            return
        with Store(self.db_path) as peek:
            op = peek.meta("operation_id")
        if op:
            try:
                await check_claim(address, op)
            except aiomqtt.MqttError as exc:
                raise BusError(f"broker {address.url}: {exc}") from None

    async def _await_store(self, timeout_s: float) -> None:
        """--attach: the run may be starting; wait (bounded) until its store names its operation."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            if self.db_path.is_file():
                with Store(self.db_path) as theirs:
                    if theirs.meta("operation_id") and theirs.meta("planned_stops"):
                        return
            if loop.time() > deadline:
                raise AoaRescueError(
                    f"--attach: no operation store at {self.db_path} after {timeout_s:.0f} s"
                )
            await asyncio.sleep(0.2)

    def _report_keys(self, store: Store | None = None) -> dict[str, bytes]:
        """Per-team report keys: in simulation those of ``$AOA_REPORT_KEY_<TEAM>`` when every team has one,
        else generated for this run (kept in the store so a console can attach); otherwise from the environment, required unless the scenario allows unsigned reports."""
        teams = [t.name for t in self.scenario.teams]
        if self.simulate and store is not None:
            kept = store.meta("simulation_keys")
            given = report_keys_from_env(teams, required=False)
            keys = (
                _decode_keys(kept)
                if kept
                else given
                if len(given) == len(teams)
                else {t: secrets.token_bytes(32) for t in teams}
            )
            store.set_meta("simulation_keys", json.dumps({t: k.hex() for t, k in keys.items()}))
            return keys
        return report_keys_from_env(teams, required=not self.scenario.bus.allow_unsigned)

    def clock(self) -> float:
        """The operation's time now (Unix seconds): the wall clock, or in simulation the fake vehicles'
        clock, which runs ``speedup`` times faster from the simulation's start (kept in the store, so an
        attached console shares it)."""
        if self._speedup == 1.0:
            return time.time()
        return self._sim_epoch_s + (time.time() - self._sim_epoch_s) * self._speedup

    def _spawn(self, coro: Coroutine[Any, Any, None], name: str) -> asyncio.Task[None]:
        """Run a background part; if it ends, the operation fails loudly (``check``)."""
        task = asyncio.create_task(coro, name=name)
        task.add_done_callback(self._ended)
        self._tasks.append(task)
        return task

    def _ended(self, task: asyncio.Task[None]) -> None:
        if task.cancelled() or self.failure is not None:
            return
        exc = task.exception()
        self.failure = exc or OperationFailedError(f"{task.get_name()} stopped")
        self.log("error", f"{task.get_name()} stopped: {self.failure}")

    def check(self) -> None:
        """Raise if a background part of the ground station has stopped."""
        if self.failure is not None:
            if isinstance(self.failure, AoaRescueError):
                raise self.failure
            raise OperationFailedError(
                f"ground station failed: {type(self.failure).__name__}: {self.failure}"
            )

    def _archive_previous(self) -> None:
        """A store from a finished operation, another scenario, or (``fresh``) any earlier run is moved aside
        (``operation-<time>.db``): its pulses must not mix with this flight's. An unfinished store of the
        same scenario is resumed (not in a simulation), so a restarted console keeps its picture."""
        if not self.db_path.is_file():
            return
        with Store(self.db_path) as old:
            keep = (
                not self.fresh
                and old.meta("finished") != "1"
                and old.meta("scenario_toml") == self.scenario.source_text
            )
        if keep:
            self.log("info", f"resuming the operation in {self.db_path}")
            return
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(self.db_path.stat().st_mtime))
        target = self.db_path.with_name(f"operation-{stamp}.db")
        self.db_path.rename(target)
        for suffix in ("-wal", "-shm"):
            side = self.db_path.with_name(self.db_path.name + suffix)
            if side.exists():
                side.rename(target.with_name(target.name + suffix))
        self.log("info", f"previous operation kept as {target.name}")

    async def finish(self) -> None:
        """Record that the operation is over (a later run or console then starts a new store) and end its
        broker session, so the broker queues nothing more for it."""
        if self._store is not None:
            self._store.set_meta("finished", "1")
        if self.collector is not None:
            if self._collector_task is not None:
                self._collector_task.remove_done_callback(self._ended)
                await cancel_and_wait([self._collector_task])
            await self.collector.release()

    async def __aexit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        for task in self._tasks:
            task.remove_done_callback(self._ended)
        await cancel_and_wait(self._tasks + self._side)
        self._tasks.clear()
        await self._stack.aclose()

    async def _watch(self) -> None:
        """Log a vehicle whose heartbeats stop for more than two periods (and again when it is back); say
        which vehicle does not send the telemetry asked of it, and ask again."""
        rounds = 0
        while True:
            await asyncio.sleep(0.5)
            rounds += 1
            if rounds % 10 == 0 and self.collector is not None and not self.attached:
                missing = [g for g in self.gaps() if g.missing]
                if missing:  # in flight: ask the agents now, not only at the end
                    await self.collector.request_resend(missing)
            now = time.monotonic()
            for v in self.vehicles.values():
                silent = v.silent_s(now)
                if silent is not None and silent > LOST_AFTER_S and not v.lost:
                    v.lost = True
                    self.log("error", f"{v.label}: no heartbeat for {silent:.1f} s")
                self._check_telemetry(v, now)

    def _ask_telemetry(self, v: VehicleState) -> None:
        """Request ``health.TELEMETRY`` of a vehicle: when first heard, after a reconnect, when it stops."""
        if self.attached:
            return  # the driving ground station asks; a read-only console only listens
        link = self._links.get(self._url_of[v.mission.sysid])
        if link is None:
            return
        VehicleControl(link, v.mission.sysid, v.mission.autopilot).request_telemetry()
        v.asked_s = time.monotonic()

    def _check_telemetry(self, v: VehicleState, now: float) -> None:
        if v.asked_s is None or v.lost or now - v.asked_s < TELEMETRY_CHECK_S:
            return
        missing = frozenset(
            name for name in TELEMETRY if now - v.seen_s.get(name, -1e9) > TELEMETRY_CHECK_S
        ) - ({"EKF_STATUS_REPORT"} if v.mission.autopilot is Autopilot.PX4 else set())
        if missing and missing != v.missing_said:
            self.log("warning", f"{v.label}: does not send {', '.join(sorted(missing))} (asked again)")
        elif not missing and v.missing_said:
            self.log("info", f"{v.label}: telemetry arriving")
        v.missing_said = missing
        if missing:
            self._ask_telemetry(v)  # a reboot forgets what was asked

    # --- state ---------------------------------------------------------------------------------------

    def log(self, level: str, text: str, *, decision: bool = False) -> None:
        """Add a line to the event log (``decision``: a re-plan or termination, which ``run`` prints)."""
        self.events.append(Event(time.time(), level, text, decision))
        self.event_count += 1
        self._changed()

    def _decide(self, level: str, text: str) -> None:
        self.log(level, text, decision=True)

    def _record(self, dec: Decision) -> None:
        """Keep a decision's inputs and outcome in the store, for ``replay``."""
        if self._store is not None:
            self._store.set_meta(dec.key, dec.to_json())

    def _on_estimate(self, _est: OperationEstimate) -> None:
        self._changed()

    def sigma_by_stop(self, team: str) -> list[float | None]:
        """The team's σ (plane wave, degrees) from its first k stops, k = 1…K, recomputed from the reports
        (so it survives a restart); None where those stops have no data yet."""
        if self.collector is None:
            return []
        reports = [r for r in self.collector.reports if r.team == team]
        key = (team, len(reports))
        if key not in self._sigma_cache:
            cfg = next(t for t in self.scenario.teams if t.name == team)
            out: list[float | None] = []
            for k in range(1, self.planned[team] + 1):
                subset = [r for r in reports if r.role == "center" or r.stop < k]
                e = estimate_team(cfg, subset, self.planned[team])
                out.append(e.std_deg if e.status.value == "estimate" and k - 1 in e.stops_used else None)
            self._sigma_cache[key] = out
        return self._sigma_cache[key]

    def pulses_heard(self, team: str) -> list[int]:
        """Pulses heard at each stop with data so far (both the CR and an ER, the fewest over its ERs):
        what the plan's prediction counts for the stops already flown."""
        if self.collector is None:
            return []
        n = len(self.collector.reports)  # the console asks 4 times a second: recomputed once per new report
        if self._pulses_cache.get(team, (-1, []))[0] != n:
            cfg = next(t for t in self.scenario.teams if t.name == team)
            got = {d.stop: min(len(p) for p in d.pulses) for d in self._stops_so_far(cfg) if d.pulses}
            out = []
            for k in range(self.planned[team]):
                if k not in got:
                    break
                out.append(got[k])
            self._pulses_cache[team] = (n, out)
        return self._pulses_cache[team][1]

    def _explorers(self, cfg: TeamConfig) -> list[VehicleState]:
        """The team's explorers' states."""
        return [
            v
            for v in self.vehicles.values()
            if v.mission.team == cfg.name and v.mission.vehicle != cfg.center_vehicle.name
        ]

    def _stops_so_far(self, cfg: TeamConfig) -> list[StopData]:
        """The team's averaged stops from the reports stored so far (the decisions cut theirs by stop in
        ``decisions.team_stops``)."""
        reports = (
            [r for r in self.collector.reports if r.team == cfg.name] if self.collector is not None else []
        )
        return stop_data(cfg, reports)

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change()

    @property
    def estimate(self) -> OperationEstimate | None:
        """The collector's latest estimate."""
        return None if self.collector is None else self.collector.estimate

    def map_geojson(self, operator: LatLon | None = None) -> dict[str, Any]:
        """The operation as GeoJSON (``mapping``): plan, stops reached, flown tracks, wedges and the fix."""
        return operation_geojson(
            self.missions,
            self.estimate,
            flown={v.label: v.track for v in self.vehicles.values()},
            reached={v.label: v.reached for v in self.vehicles.values()},
            operator=operator,
        )

    def _telemetry(self, msg: Message) -> None:
        sysid = msg.get_srcSystem()
        st = self._by_sysid.get(sysid)
        if st is None:
            return
        t = msg.get_type()
        if msg.get_srcComponent() == 1:
            st.seen_s[t] = time.monotonic()
            st.readiness.update(msg)
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            first = st.last_heartbeat_s is None
            if st.lost:
                self.log("info", f"{st.label}: link back")
                st.lost = False
                first = True
            st.last_heartbeat_s = time.monotonic()
            if first and self._links:
                self._ask_telemetry(st)
            st.mode = _mode_name(st.mission.autopilot, int(msg.custom_mode))
            st.armed = bool(msg.base_mode & 128)
        elif t == "GLOBAL_POSITION_INT":
            st.alt_m = msg.relative_alt / 1000.0
            if msg.lat or msg.lon:  # 0,0 is "no position yet"
                st.moved_to(msg.lat / 1e7, msg.lon / 1e7)
        elif t == "SYS_STATUS":
            st.battery_pct = int(msg.battery_remaining)
        elif t == "MISSION_CURRENT":
            was = st.mission_state
            st.current_seq, st.mission_state = int(msg.seq), int(msg.mission_state)
            self._release_if_done(st.mission.team)
            if st.mission_state == MissionState.COMPLETE and was != MissionState.COMPLETE:
                self._changed()
        elif t == "STATUSTEXT":  # the autopilot's (or its companion's) words: refusals, failsafes, sensors
            text, now = statustext(msg), time.monotonic()
            key = (sysid, msg.get_srcComponent(), text)
            if now - self._said.get(key, -math.inf) >= STATUSTEXT_REPEAT_S:  # a repeated one, once
                self._said[key] = now
                self.log("warning" if int(msg.severity) <= 4 else "info", f"{st.label}: {text}")
        elif t == "MISSION_ITEM_REACHED" and int(msg.seq) not in st.reached:
            st.reached.append(int(msg.seq))
            self._release_if_done(st.mission.team)
            if int(msg.seq) in st.mission.stop_seqs() and len(st.mission.stop_items) > 1:
                k = st.mission.stop_seqs().index(int(msg.seq))
                self._side.append(asyncio.get_running_loop().create_task(self._heard_stop(st, k)))
                self._side.append(
                    asyncio.get_running_loop().create_task(self._terminate_safely(st.mission.team, k))
                )
            self._changed()

    async def _heard_stop(self, er: VehicleState, k: int) -> None:
        """An explorer has completed stop k: say so at once, while it flies, if the ground has no report of
        that stop from it, or none from its team's CR of the same pulses (a sensor, agent or bus failure
        must not wait for the end of the flight to show)."""
        await asyncio.sleep(STOP_REPORT_GRACE_S)
        if self.collector is None:
            return
        team = er.mission.team
        cr = self._cr_name(team)
        mine = {
            r.pulse
            for r in self.collector.reports
            if r.team == team and r.vehicle == er.mission.vehicle and r.stop == k
        }
        if not mine:
            self.log("error", f"{er.label}: no reports for stop {k + 1} (the whole hover)")
            return
        # the CR must have heard the same pulses: a DToA needs both (counting reports between two checks
        # raised false alarms when a fast simulation flew several stops within the grace)
        cr_pulses = {r.pulse for r in self.collector.reports if r.team == team and r.vehicle == cr}
        if not mine & cr_pulses:
            self.log(
                "error", f"{team}/{cr}: no reports of the pulses {er.mission.vehicle} heard at stop {k + 1}"
            )

    async def _terminate_safely(self, team: str, k: int) -> None:
        try:
            await self._terminate_if_met(team, k)
        except Exception as exc:  # a rule that cannot be applied must say so, and the plan flies on
            self._decide(
                "error", f"{team}: the termination rule failed after stop {k + 1} ({exc!r}); flying the plan"
            )

    async def _terminate_if_met(self, team: str, k: int) -> None:
        """With ``stop_at_std_deg``: once every explorer has completed stop k, end the team's measuring if
        the honest interval meets it (``fusion.termination``): every explorer to its RTL item, the CR
        released with them. Stops after k are then no longer planned (no "missing stop" warnings). It runs
        at once (the explorers fly on meanwhile) on the reports stored so far: a report still on its way
        only makes the interval wider, never the decision bolder."""
        cfg = next(t for t in self.scenario.teams if t.name == team)
        target = cfg.stop_at_std_deg
        if team in self._terminated or self.attached or self.collector is None:
            return
        if target is None:
            await self._replan_if_due(team, k)
            return
        ers = self._explorers(cfg)
        if not all(v.mission.stop_seqs()[k] in v.reached for v in ers) or k + 1 >= self.planned[team]:
            return
        if (team, k) in self._judged:  # each explorer's completion of stop k asks: judged once
            return
        self._judged.add((team, k))
        reports = self.collector.reports
        verdict = terminate(cfg, reports, k, target)
        self._record(
            Decision("termination", team, k, len(reports), target, outcome=termination_outcome(verdict))
        )
        self._decide("info", verdict.line(team, target, k + 1))
        if not verdict.met:
            await self._replan_if_due(team, k)
            return
        self._terminated.add(team)
        self.planned[team] = k + 1
        if self._store is not None:
            self._store.set_meta("planned_stops", json.dumps(self.planned, sort_keys=True))
        for v in ers:
            rtl_seq = len(v.mission.wire_items()) - 1
            try:
                await self._clients[self._url_of[v.mission.sysid]].set_current(v.mission.sysid, rtl_seq)
            except LinkError as exc:
                self._decide(
                    "error", f"{v.label}: could not end its mission ({exc}); it flies its remaining stops"
                )
                continue
            v.terminated_at = k + 1
        self._decide(
            "warning",
            f"{team}: measuring ended after stop {k + 1} of {len(ers[0].mission.stop_items)}: explorers returning",
        )

    async def _replan_if_due(self, team: str, k: int) -> None:
        """With ``replan_after_stops``: once every explorer has completed stop k (k + 1 ≥ that many),
        design the remaining stops toward the estimate (``science.adaptive.replan_stops``), check them
        as every plan is checked, and replace the explorers' missions in flight (each dialect keeps
        flying its current item, ``vehicle.flight``). Any refusal or failure is said, and the old plan
        flies on."""
        cfg = next(t for t in self.scenario.teams if t.name == team)
        after = cfg.replan_after_stops
        if after is None or k + 1 < after or (team, k) in self._replanned or self.collector is None:
            return
        ers = self._explorers(cfg)
        K = len(ers[0].mission.stop_items)
        # a re-plan of the last stop alone could land after the vehicle finished (a mission stored then
        # would not be flown, and PX4 in RTL would forget it had completed): with one stop left only an
        # extension is uploaded, which the vehicle needs then, and flies at once
        if not all(v.mission.stop_seqs()[k] in v.reached for v in ers) or k + 2 > min(K, self.planned[team]):
            return
        self._replanned.add((team, k))
        lock = self._replanning.setdefault(team, asyncio.Lock())
        if lock.locked():  # the previous re-plan is still uploading: one at a time, the newer data wait
            self._decide(
                "info", f"{team}: the re-plan after stop {k} is still being uploaded: none after stop {k + 1}"
            )
            return
        async with lock:
            await self._replan(team, k, cfg, ers, K)

    async def _replan(self, team: str, k: int, cfg: TeamConfig, ers: list[VehicleState], K: int) -> None:
        """The re-plan itself (``_replan_if_due``), one per team at a time: design (``decisions.design``,
        recorded for replay), check, upload; an extension first gives the CR the longer hold. The next stop
        (k + 1, which the explorers fly to or hover at by now) stays as planned: the upload never moves the
        item being flown, so a slow upload cannot split one stop's pulses between two places; the stops from
        k + 2 on are designed."""
        t0 = time.monotonic()
        if self.collector is None:
            return
        c = cfg.center
        first = k + 2
        here = np.array([_en(v.mission, v.mission.stop_items[k + 1], c) for v in ers])
        planned = np.array(
            [[_en(v.mission, v.mission.stop_items[j], c) for v in ers] for j in range(first, K)]
        ).reshape(-1, len(ers), 2)
        target = cfg.stop_at_std_deg or cfg.target_std_deg
        reports = self.collector.reports
        dec = Decision(
            "replan", team, k, len(reports), target, here.tolist(), planned.tolist(), self._max_stops(cfg),
            fixed_en_m=here[None].tolist(),
        )  # fmt: skip
        d = design(cfg, reports, k, here, planned, target, dec.max_stops, fixed_en_m=here[None])
        dec = replace(dec, outcome=design_outcome(d))
        self._record(dec)
        if d is None:
            self._decide("info", f"{team}: no bearing after stop {k + 1} yet: the plan flies on")
            return
        if K - first < 1 and not d.extended:
            self._record(replace(dec, outcome={**dec.outcome, "result": "last stop: no extension needed"}))
            return  # only the last stop is left, and it stays as planned
        stops_en, teams, problems = self._checked(cfg, ers, first, d.stops_en_m)
        design_s = time.monotonic() - t0
        if problems:
            self._record(replace(dec, outcome={**dec.outcome, "result": "refused"}))
            self._decide(
                "warning",
                f"{team}: re-plan after stop {k + 1} refused by the safety check ({problems[0]}); the plan flies on",
            )
            return
        if len(stops_en) > K - first:
            stops_en, teams = await self._extend(cfg, first, K, d, stops_en, teams)
        new = {m.label: m for m in next(t for t in teams if t.team.name == team).missions}
        done: list[VehicleState] = []
        for v in ers:
            # the item being flown: at least the next stop's (the MISSION_CURRENT saying so may lag the
            # MISSION_ITEM_REACHED that triggered this); PX4 continues from it, ArduPilot keeps its own
            flying = max(v.current_seq, v.mission.stop_seqs()[k + 1])
            if v.mission_state != MissionState.ACTIVE or flying > v.mission.stop_seqs()[k + 1]:
                # it has flown on (a slow link, a loaded ground): the new stops would come too late, and a
                # mission stored after it completed would not be flown at all
                self._decide(
                    "warning", f"{v.label}: already past stop {k + 2}: re-plan after stop {k + 1} dropped"
                )
                self._record(replace(dec, outcome={**dec.outcome, "result": "dropped"}))
                await self._restore(done)
                return
            try:
                await self._clients[self._url_of[v.mission.sysid]].upload_verified(
                    new[v.label], current_seq=flying
                )
            except LinkError as exc:
                self._decide(
                    "error", f"{v.label}: re-planned mission not taken ({exc}); it flies its previous plan"
                )
                self._record(replace(dec, outcome={**dec.outcome, "result": "failed"}))
                await self._restore(done)
                return
            done.append(v)
        for v in ers:
            v.mission = new[v.label]
        total = first + len(stops_en)
        if total > self.planned[team]:
            self.planned[team] = total
            self.stop_range[team] = max(self.stop_range[team], total)  # the collector shares it
            if self._store is not None:
                self._store.set_meta("planned_stops", json.dumps(self.planned, sort_keys=True))
        self.missions = replace(self.missions, teams=teams)
        self._record_replan(team, k, teams)
        self._record(replace(dec, outcome={**dec.outcome, "result": "uploaded", "stops": total}))
        self._decide(
            "warning",
            f"{team}: re-planned {f'stops {first + 1}–{total}' if total > first + 1 else f'stop {total}'} toward {d.bearing_deg:.1f}° ± {d.std_deg:.1f}° "
            f"(designed in {design_s:.2f} s, uploaded and verified {time.monotonic() - t0:.1f} s after stop {k + 1})",
        )

    def _max_stops(self, cfg: TeamConfig) -> int:
        """The most stops an extension may give the team: every stop's radius inside the geofence."""
        room = self.scenario.safety.geofence_radius_m - cfg.acceptance_radius_m - cfg.radius_m
        return int(min(MAX_STOPS, max(room // cfg.step_m + 1, 1)))

    def _checked(
        self, cfg: TeamConfig, ers: list[VehicleState], first: int, stops_en: np.ndarray
    ) -> tuple[np.ndarray, tuple[TeamMissions, ...], list[SafetyViolation]]:
        """The team's missions with ``stops_en`` (R, M, 2) from stop ``first`` on, under the safety check. Stops
        added beyond the plan are given up one by one while they break it (the endurance, mostly); the
        violations left are those of the plan's own stops."""
        K = len(ers[0].mission.stop_items)
        while True:
            teams = self._with_stops(cfg, ers, first, stops_en)
            problems = list(check_flights(teams, self.scenario.safety).violations)
            if not problems or len(stops_en) <= K - first:
                return stops_en, teams, problems
            stops_en = stops_en[:-1]

    def _with_stops(
        self, cfg: TeamConfig, ers: list[VehicleState], first: int, stops_en: np.ndarray
    ) -> tuple[TeamMissions, ...]:
        """Every team's missions, this team's explorers flying their stops before ``first`` and then ``stops_en``;
        its CR's hold bound for that many stops when they are more than planned."""
        c = cfg.center
        tm = next(t for t in self.missions.teams if t.team.name == cfg.name)
        vcfg = {v.name: v for v in cfg.vehicles}
        new: dict[str, Mission] = {}
        for i, v in enumerate(ers):
            m = v.mission
            flown = [(m.items[j].lat_e7, m.items[j].lon_e7) for j in m.stop_items[:first]]
            lat, lon, _ = enu_to_geodetic(
                stops_en[:, i, 0], stops_en[:, i, 1], 0.0 * stops_en[:, i, 0], c.lat_deg, c.lon_deg
            )
            pts = flown + [(e7(float(a)), e7(float(o))) for a, o in zip(lat, lon, strict=True)]
            new[m.label] = explorer_mission(cfg, vcfg[m.vehicle], pts)
        total = first + len(stops_en)
        if total > len(ers[0].mission.stop_items):
            cr = center_mission(cfg, total)
            new[cr.label] = cr
        return tuple(
            replace(t, missions=tuple(new.get(m.label, m) for m in t.missions)) if t is tm else t
            for t in self.missions.teams
        )

    async def _extend(
        self,
        cfg: TeamConfig,
        first: int,
        K: int,
        d: Design,
        stops_en: np.ndarray,
        teams: tuple[TeamMissions, ...],
    ) -> tuple[np.ndarray, tuple[TeamMissions, ...]]:
        """More stops than planned: the CR's longer hold first (its hold restarts, on both dialects, with
        the new bound); if it is not taken, the re-plan keeps the planned number of stops."""
        team = cfg.name
        total = first + len(stops_en)
        cr = next(
            v
            for v in self.vehicles.values()
            if v.mission.team == team and v.mission.vehicle == self._cr_name(team)
        )
        cr_new = next(m for t in teams if t.team.name == team for m in t.missions if m.label == cr.label)
        try:
            await self._clients[self._url_of[cr.mission.sysid]].upload_verified(
                cr_new, current_seq=cr.current_seq
            )
        except LinkError as exc:
            self._decide(
                "error", f"{cr.label}: longer hold not taken ({exc}): no stops added, {K} as planned"
            )
            stops_en = stops_en[: K - first]
            return stops_en, self._with_stops(cfg, self._explorers(cfg), first, stops_en)
        cr.mission = cr_new
        short = (
            " (the target still out of reach: the most the limits allow)"
            if d.short or total < first + len(d.stops_en_m)
            else ""
        )
        self._decide(
            "warning",
            f"{team}: noise {d.sigma_hat_m * 100:.1f} cm from the pulses' scatter, {cfg.dtoa_sigma_m * 100:.1f} cm "
            f"planned: {total - K} stop{'s' if total - K > 1 else ''} added ({K} → {total}){short}",
        )
        return stops_en, teams

    async def _restore(self, updated: list[VehicleState]) -> None:
        """Put the previous missions back on the explorers that took a re-plan the team could not share."""
        for v in updated:
            try:
                await self._clients[self._url_of[v.mission.sysid]].upload_verified(
                    v.mission, current_seq=v.current_seq
                )
                self._decide("warning", f"{v.label}: previous plan restored")
            except LinkError as exc:
                self._decide(
                    "error",
                    f"{v.label}: previous plan NOT restored ({exc}): it flies the re-planned stops alone",
                )

    def _record_replan(self, team: str, k: int, teams: tuple[TeamMissions, ...]) -> None:
        """The missions actually flown: a .plan file per re-planned vehicle, and the stops in the store."""
        tm = next(t for t in teams if t.team.name == team)
        c = tm.team.center
        fence = self.scenario.safety.geofence_radius_m
        flown = {}
        for m in tm.missions[1:]:
            write_plan(
                self.out_dir / f"{m.team}-{m.vehicle}-replan-{k + 1}.plan",
                plan_json(m, fence, c.lat_deg, c.lon_deg, tm.team.speed_m_s),
            )
            flown[m.vehicle] = [[m.items[i].lat_e7, m.items[i].lon_e7] for i in m.stop_items]
        if self._store is not None:
            self._store.set_meta(f"replan/{team}/{k + 1}", json.dumps(flown))

    # --- the team stays together in time -------------------------------------------------------------

    def _explorer_done(self, v: VehicleState) -> bool:
        """An explorer has completed its last stop (reached after the hold, or moved past it)."""
        last = v.mission.stop_seqs()[-1]
        return (
            last in v.reached
            or v.mission_state == MissionState.COMPLETE
            or (v.mission_state == MissionState.ACTIVE and v.current_seq > last)
        )

    def _release_if_done(self, team: str) -> None:
        """Once every explorer of ``team`` has completed its last stop, end the CR's hold: its measurements
        were needed until then, however long the legs took (``missions.builder``)."""
        if team in self._released or self.attached or not self._links:
            return
        members = [v for v in self.vehicles.values() if v.mission.team == team]
        cr = next((v for v in members if v.mission.vehicle == self._cr_name(team)), None)
        ers = [v for v in members if v is not cr]
        if cr is None or not ers or not all(self._explorer_done(v) for v in ers):
            return
        self._released.add(team)
        self._side.append(
            asyncio.get_running_loop().create_task(self._release(cr), name=f"release {cr.label}")
        )

    def _cr_name(self, team: str) -> str:
        return next(t.center_vehicle.name for t in self.scenario.teams if t.name == team)

    async def _release(self, cr: VehicleState) -> None:
        """MISSION_SET_CURRENT to the CR's RTL item; on failure it still returns when its hold bound ends."""
        m = cr.mission
        rtl_seq = len(m.wire_items()) - 1
        try:
            await self._clients[self._url_of[m.sysid]].set_current(m.sysid, rtl_seq)
        except LinkError as exc:
            self.log(
                "error", f"{cr.label}: could not end its hold ({exc}); it returns when its hold bound ends"
            )
            return
        self.log("info", f"{cr.label}: every explorer of {m.team} has completed its last stop; CR returning")

    # --- actions -------------------------------------------------------------------------------------

    def _refuse_if_attached(self, what: str) -> bool:
        if self.attached:
            self.log("warning", f"{what}: this console is attached to another ground station (read-only)")
        return self.attached

    async def upload(self) -> list[UploadOutcome]:
        """Upload and verify every mission; log one line per vehicle."""
        if self._refuse_if_attached("upload"):
            return []
        outcomes = await upload_with(self._clients, self.jobs)
        for o in outcomes:
            self.vehicles[o.mission.label].uploaded = o.ok
            self.log("info" if o.ok else "error", o.line())
        return outcomes

    def _controls(self) -> list[tuple[Mission, VehicleControl]]:
        return [
            (m, VehicleControl(self._links[u], m.sysid, m.autopilot, policy=self.policy))
            for m, u in self.jobs
        ]

    async def _each(self, what: str, action: Callable[[VehicleControl], object]) -> bool:
        if self._refuse_if_attached(what):
            return False

        async def one(m: Mission, c: VehicleControl) -> bool:
            try:
                await action(c)  # type: ignore[misc]
            except LinkError as exc:
                self.log("error", f"{m.label}: {what} failed: {exc}")
                return False
            return True

        results = await asyncio.gather(*(one(m, c) for m, c in self._controls()))
        if all(results):
            self.log("info", f"{what}: all {len(results)} vehicles")
        return all(results)

    async def start(self) -> bool:
        """Arm and start every vehicle's mission together; refused unless every vehicle holds a verified
        upload of this plan (from this ground station: it cannot know what another one put there)."""
        missing = [v.label for v in self.vehicles.values() if not v.uploaded]
        if missing and not self.attached:
            self.log(
                "error", f"start refused: no verified upload of this plan on {', '.join(missing)} (press u)"
            )
            return False
        if not await self.wait_ready() or not self._at_takeoff_points():
            return False
        return await self._each("start", lambda c: c.start_mission(READY_TIMEOUT_S))

    def takeoff_offsets_m(self) -> dict[str, float | None]:
        """Per vehicle, the horizontal distance of its reported position from its planned take-off point
        (None before a position has arrived)."""
        out: dict[str, float | None] = {}
        for v in self.vehicles.values():
            pos = v.readiness.position
            if pos is None or pos == (0, 0):
                out[v.label] = None
                continue
            m = v.mission
            e, n, _ = geodetic_to_enu(
                pos[0] / 1e7, pos[1] / 1e7, 0.0, m.home_lat_e7 / 1e7, m.home_lon_e7 / 1e7
            )
            out[v.label] = float(np.hypot(e, n))
        return out

    def _at_takeoff_points(self) -> bool:
        """Before arming: every vehicle within ``safety.takeoff_tolerance_m`` of its planned take-off point
        (the plan's separation and geofence assume it); a refusal gives the distance."""
        tol = self.scenario.safety.takeoff_tolerance_m
        off = {k: d for k, d in self.takeoff_offsets_m().items() if d is None or d > tol}
        for label, d in off.items():
            where = "no position" if d is None else f"{d:.1f} m from its planned take-off point"
            self.log(
                "error", f"{label}: start refused: {where} (tolerance {tol:g} m, safety.takeoff_tolerance_m)"
            )
        return not off

    async def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> bool:
        """Until every vehicle reports a position estimate, a 3D fix and passing pre-arm checks
        (``link.health``); logs what each one is still missing, and False after ``timeout_s``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        said: dict[str, tuple[str, ...]] = {}
        while True:
            waiting = {
                v.label: tuple(v.readiness.missing()) for v in self.vehicles.values() if not v.readiness.ready
            }
            if not waiting:
                return True
            for label, missing in waiting.items():
                if said.get(label) != missing:
                    self.log("info", f"{label}: waiting to be ready: {'; '.join(missing)}")
                    said[label] = missing
            if loop.time() > deadline:
                for label, missing in waiting.items():
                    err = NotReadyError(self.vehicles[label].mission.sysid, timeout_s, list(missing))
                    self.log("error", f"{label}: start refused: {err}")
                return False
            self.check()
            await asyncio.sleep(0.2)

    async def hold(self) -> bool:
        """Every vehicle stops and hovers where it is."""
        return await self._each("hold", lambda c: c.hold())

    async def rtl(self) -> bool:
        """Every vehicle returns to launch."""
        return await self._each("return to launch", lambda c: c.rtl())

    def complete(self) -> bool:
        """True once every vehicle reports its mission complete and has landed and disarmed (ArduCopter
        stays in AUTO after landing; the mission state and the disarm say it is over)."""
        return all(v.landed() for v in self.vehicles.values())

    def landing_report(self) -> list[tuple[str, bool, str]]:
        """Per vehicle: label, landed and complete, and what it last reported (for the end of a run)."""
        out = []
        for v in self.vehicles.values():
            known = v.mission_state in {int(m) for m in MissionState}
            state = MissionState(v.mission_state).name.lower() if known else "?"
            alt = "?" if v.alt_m is None else f"{v.alt_m:.1f} m"
            text = f"{'disarmed' if not v.armed else 'ARMED'}, altitude {alt}, mission {state}, mode {v.mode}"
            out.append((v.label, v.landed(), text))
        return out

    async def wait_complete(self, timeout_s: float) -> None:
        """Until every mission is complete (LinkError after ``timeout_s``)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while not self.complete():
            self.check()
            if loop.time() > deadline:
                late = [v.label for v in self.vehicles.values() if not v.landed()]
                raise LinkError(f"missions not complete after {timeout_s:.0f} s: {', '.join(late)}")
            await asyncio.sleep(0.05)

    def flight_timeout_s(self) -> float:
        """A generous bound on the flight: 3 × the planned schedule at the simulation's speed-up, + 60 s."""
        duration = max(self.missions.check.track_of(m).duration_s for m, _ in self.jobs)
        speed = self.fleet.speedup if self.fleet is not None else 1.0
        return 3 * duration / speed + 60.0

    async def drain(self, timeout_s: float = 30.0) -> OperationEstimate:
        """Wait (bounded) until the collector has every report the vehicles say they made and the bus has
        been quiet for ``QUIET_S`` (a count still on its way would otherwise look complete), asking the
        agents for what is missing; then fuse and record."""
        assert self.collector is not None
        c = self.collector
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        if self.fleet is not None:
            await self.fleet.flush(timeout_s)

        def waiting() -> bool:
            quiet = time.monotonic() - c.last_message_s >= QUIET_S
            return not quiet or any(g.missing for g in self.gaps())

        asked = -1.0
        while waiting() and loop.time() < deadline:
            self.check()
            if loop.time() - asked >= 1.0:  # onboard agents send again what the ground misses
                await c.request_resend([g for g in self.gaps() if g.missing])
                asked = loop.time()
            await asyncio.sleep(0.05)
        self.check()
        est = c.fuse_now()
        c.record(est)
        return est

    def gaps(self) -> list[VehicleGaps]:
        """Per vehicle, the reports it made (as its status says) that the ground has not stored."""
        assert self.collector is not None
        return self.collector.gaps()
