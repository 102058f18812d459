"""The ground station as one service: links, telemetry, collector, the in-flight decisions, the TAK feed.

``aoa-rescue run`` and the console both drive a :class:`Ground`; neither has a copy of its logic. Inside:
one MAVLink endpoint per link (with a ground-station heartbeat) shared by the uploader, the commands
(``commands``) and the telemetry (``vehicles``); the collector on the broker (the embedded one when the
scenario names none and the vehicles are local); the decisions made in flight (``inflight``, ``replan``);
the background parts, any of which ending fails the operation loudly (``parts``); the read side the
front ends use (``view``).
The operation is prepared (planned, its missions written: :func:`prepare_operation`) before the service
starts. It holds no simulation: what differs there is asked of the :class:`~aoa_rescue.ground.fleet.Fleet`
it is given, which it starts at the right moment and then reaches only as real drones are reached.
"""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path
from types import TracebackType

from aoa_rescue.bus.broker import BrokerAddress, BusError, EmbeddedBroker
from aoa_rescue.bus.collector import Collector, VehicleGaps
from aoa_rescue.errors import AoaRescueError, ArgumentError
from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.ground.commands import READY_TIMEOUT_S, Commands
from aoa_rescue.ground.ending import all_landed, drain, landing_report, wait_landed
from aoa_rescue.ground.events import Event, EventLog
from aoa_rescue.ground.fleet import FLIGHT_BOUND_MARGIN_S, FieldFleet, Fleet, FleetContext, OperationClock
from aoa_rescue.ground.inflight import InFlight
from aoa_rescue.ground.links import open_links
from aoa_rescue.ground.next_site import NextSite
from aoa_rescue.ground.opening import Opened, new_operation_id, open_attached, open_driven, remember
from aoa_rescue.ground.parts import BackgroundParts, OperationFailedError
from aoa_rescue.ground.progress import TeamProgress
from aoa_rescue.ground.state import OperationState
from aoa_rescue.ground.tak import TakFeed
from aoa_rescue.ground.vehicles import LOST_AFTER_S, Telemetry, VehicleState
from aoa_rescue.ground.view import GroundView
from aoa_rescue.link.fleet import UploadOutcome
from aoa_rescue.link.policy import TransferPolicy
from aoa_rescue.link.transport import MavEndpoint
from aoa_rescue.plan.missions.output import MissionSet, prepare, write_mission_set
from aoa_rescue.plan.scenario import Scenario
from aoa_rescue.store import Store

__all__ = [
    "LOST_AFTER_S",
    "Event",
    "Ground",
    "OperationFailedError",
    "VehicleState",
    "new_operation_id",
    "prepare_operation",
    "remember",
]

CONNECT_S = 10.0  # how long the broker may take to accept the collector
WALL_BOUND_FACTOR = 4.0  # the flight's wall-clock bound: this many times its bound on the fleet's clock
GNSS_WAIT_S = 10.0  # a new field operation waits this long for a vehicle's GNSS time to start on


def prepare_operation(scenario: Scenario, out_dir: Path, *, write: bool = True) -> MissionSet:
    """Plan every team, build and safety-check its missions and (``write``) write their files: what the
    service flies. An attached console prepares the same plan and writes nothing."""
    missions = prepare(scenario)
    if write:
        write_mission_set(missions, out_dir)
    return missions


def _known_vehicles(scenario: Scenario, labels: frozenset[str]) -> frozenset[str]:
    """``--fly-without`` labels, each a scenario vehicle (``team/vehicle``), or ``ArgumentError`` naming it."""
    known = {f"{t.name}/{v.name}" for t, v in scenario.all_vehicles()}
    for label in labels:
        if label not in known:
            raise ArgumentError(
                f"--fly-without {label!r}: not a vehicle of the scenario ({', '.join(sorted(known))})"
            )
    return labels


def _check_arguments(fleet: Fleet, given: bool, attach: bool, broker: str | None) -> None:
    """The combinations of a fleet (``given``: one of its own to start), ``--attach`` and a broker that
    cannot work, each said in one line."""
    if attach and given:
        raise AoaRescueError("--attach watches an operation another process runs: it cannot --simulate")
    if attach and not broker:
        raise AoaRescueError("--attach needs a named broker (an embedded one lives inside the other process)")
    if not attach and not broker and not fleet.local:
        raise AoaRescueError(
            "the scenario names no broker ([bus].broker or --broker): real vehicles cannot reach the "
            "embedded one, which listens on 127.0.0.1 only"
        )


class Ground(GroundView):
    """The ground-station service (module docstring); use as ``async with Ground(...) as g:``."""

    def __init__(
        self,
        missions: MissionSet,
        out_dir: Path,
        *,
        fleet: Fleet | None = None,
        policy: TransferPolicy | None = None,
        broker: str | None = None,
        attach: bool = False,
        fresh: bool = False,
        signing_key: bytes | None = None,
        fly_without: frozenset[str] = frozenset(),
    ) -> None:
        scenario = missions.scenario
        named = broker or scenario.bus.broker
        self.fleet: Fleet = fleet or FieldFleet()
        _check_arguments(self.fleet, fleet is not None, attach, named)
        self.attached = attach
        self.fresh = fresh or not self.fleet.resumable
        self.signing_key = signing_key  # MAVLink 2 signing of every link (and of the fake vehicles)
        self.op = ""
        self.scenario, self.out_dir = scenario, out_dir
        self.policy = policy or TransferPolicy()
        self.broker_url = named
        self.log_ = EventLog()
        self.parts = BackgroundParts(self.log)
        self.state = OperationState.of(missions, out_dir, self.log_, read_only=attach)
        self.state.fly_without = _known_vehicles(scenario, fly_without)
        links = {(t.name, v.name): v.link for t, v in scenario.all_vehicles()}
        self.jobs = [(m, links[(m.team, m.vehicle)]) for _, m in missions.missions()]  # as first planned
        self.state.urls.update({m.sysid: u for m, u in self.jobs})
        self.keys: dict[str, bytes] = {}
        self.db_path = out_dir / "operation.db"
        self.tak: TakFeed | None = None
        self.op_clock = OperationClock(0.0)
        self.inflight = InFlight(self.state)
        self.next_site = NextSite(scenario, out_dir, self.log_)  # where the next team goes, live
        self.telemetry = Telemetry(
            self.state.vehicles,
            self.log_,
            listen_only=attach,
            on_reached=self.inflight.reached,
            on_mission=self.inflight.mission_changed,
            ground_clock=lambda: self.op_clock.now(),
            follow_gnss=self.fleet.gnss_clock,
        )
        self._links: dict[str, MavEndpoint] = {}
        self.commands = Commands(self.state, self._links, self.policy, self.check)
        self.progress = TeamProgress(self.state)
        self._stack = contextlib.AsyncExitStack()
        self._collector_task: asyncio.Task[None] | None = None

    # --- what the front ends read: ``view.GroundView``; and the operation's clock ----------------------

    def _estimated(self, est: OperationEstimate) -> None:
        """A new estimate: the front ends redraw, the next team's site follows the bearings."""
        self.log_.changed()
        self.next_site.update(est)

    def clock(self) -> float:
        """The operation's time now (Unix seconds): the fleet's clock (kept in the store, so an attached
        console shares it), corrected to the vehicles' GNSS time when it is more than a second off."""
        return self.op_clock.now() + (self.telemetry.gnss.correction_s() if self.fleet.gnss_clock else 0.0)

    # --- lifetime ------------------------------------------------------------------------------------

    async def __aenter__(self) -> Ground:
        try:
            await self._start()
        except BaseException:
            await self.__aexit__(None, None, None)
            raise
        return self

    async def _address(self) -> BrokerAddress:
        bus = self.scenario.bus
        if self.broker_url:
            return BrokerAddress.parse(self.broker_url, bus.username, bus.tls_ca_file)
        return (await self._stack.enter_async_context(EmbeddedBroker())).address

    def _opened(self, o: Opened) -> tuple[Store, float]:
        """Take the store's operation, keys, clock and links."""
        self.op, self.keys, self.op_clock = o.op, o.keys, o.clock
        self._use_links(o.links)
        if not self.attached:
            self.state.store = o.store
        return o.store, o.started_s

    async def _start(self) -> None:
        s = self._stack
        address = await self._address()
        if self.attached:
            opened = await open_attached(self.db_path, self.scenario, self.fleet, self._stack)
        else:
            opened = await open_driven(
                self.db_path, self.scenario, self.fleet, self.fresh, address, self._stack
            )
            remember(opened.store, self.scenario, self.planned)
            if opened.said:
                self.log("info", opened.said)
        store, started = self._opened(opened)
        if opened.new and self.fleet.gnss_clock:
            started = await self._gnss_start(store, started)
        loop = asyncio.get_running_loop()
        col = Collector(
            self.scenario,
            store,
            address,
            self.planned,
            op=self.op,
            started_s=started,
            keys=self.keys,
            allow_unsigned=self.scenario.bus.allow_unsigned,
            clock=self.clock,
            on_event=self.log,
            read_only=self.attached,
            stop_range=self.state.stop_range,
            follow_gnss=self.fleet.gnss_clock,
        )
        col.on_estimate = self._estimated
        self.state.collector = col
        self._collector_task = self.parts.spawn(col.run(), "collector")
        if self.scenario.tak.url and not self.attached:  # one feed per operation: the driving ground's
            self.tak = await s.enter_async_context(
                TakFeed(
                    self.scenario.tak,
                    self.scenario.teams,
                    self.op,
                    lambda: self.estimate,
                    self.log,
                    scenario=self.scenario,
                )
            )
        ctx = FleetContext(
            self.op,
            address,
            self.keys,
            self.op_clock.epoch_loop_s(loop),
            self.op_clock.epoch_s,
            self.signing_key,
            self.out_dir,
            started,
        )
        s.push_async_callback(self.fleet.stop)
        await self.fleet.start(ctx, self.missions)
        for task in self.fleet.tasks:
            self.parts.watch(task)
        await open_links(self.state, self.telemetry, self._links, self._stack, self.policy, self.signing_key)
        if self.signing_key is None and not self.fleet.local and not self.attached:
            self.log(
                "warning",
                "MAVLink links are not signed: anyone on the radios' network can command the vehicles "
                "(--signing-key or $AOA_MAVLINK_KEY, docs/field.md)",
            )
        self.parts.spawn(self._watch(), "link watch")
        self.parts.spawn(self.telemetry.lag.run(), "loop lag probe")
        await self.parts.wait_first(col.connected, CONNECT_S)
        if not col.connected.is_set():
            raise BusError(f"broker {address.url}: not reachable within {CONNECT_S:.0f} s")
        self.log(
            "info", f"ground station up: operation {self.op}, {len(self.jobs)} vehicles, broker {address.url}"
        )
        for m, _ in self.jobs:
            self.log(
                "info", f"{m.label}: take-off point {m.home_lat_e7 / 1e7:.7f}, {m.home_lon_e7 / 1e7:.7f}"
            )

    async def _gnss_start(self, store: Store, laptop_s: float) -> float:
        """A new field operation's start in the vehicles' GNSS time: the links are opened and the first
        SYSTEM_TIME with GNSS time awaited (``GNSS_WAIT_S``); without one, the laptop's time is kept and
        said. The agents' ToA base and the collector's window follow from it."""
        await open_links(self.state, self.telemetry, self._links, self._stack, self.policy, self.signing_key)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + GNSS_WAIT_S
        while self.telemetry.gnss.offset_s() is None and loop.time() < deadline:
            await asyncio.sleep(0.1)
        if self.telemetry.gnss.offset_s() is None:
            self.log(
                "warning",
                f"no vehicle sent GNSS time within {GNSS_WAIT_S:.0f} s: the operation starts on this "
                "computer's clock (reports are rejected if it is more than 2 min off)",
            )
            return laptop_s
        started = self.clock()
        store.set_meta("operation_started_s", repr(started))
        return started

    def _use_links(self, links: dict[str, str]) -> None:
        """Reach the vehicles on other links than the scenario's (a simulated fleet's free ports)."""
        self.jobs = [(m, links.get(u, u)) for m, u in self.jobs]
        self.state.urls.update({m.sysid: u for m, u in self.jobs})

    def check(self) -> None:
        """Raise if a background part of the ground station has stopped (``parts``)."""
        self.parts.check()

    async def finish(self) -> None:
        """Record that the operation is over (a later run or console then starts a new store) and end its
        broker session, so the broker queues nothing more for it."""
        if self.state.store is not None:
            self.state.store.set_meta("finished", "1")
        if self.collector is not None:
            if self._collector_task is not None:
                await self.parts.stop(self._collector_task)
            await self.collector.release()

    async def __aexit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.parts.close()
        await self.inflight.close()
        await self.next_site.close()
        await self._stack.aclose()

    async def _watch(self) -> None:
        """Twice a second, the vehicles' health (``Telemetry.check``); every 5 s, ask the agents for the
        reports the ground misses (in flight, not only at the end)."""
        rounds = 0
        while True:
            await asyncio.sleep(0.5)
            rounds += 1
            if rounds % 10 == 0 and self.collector is not None and not self.attached:
                missing = [g for g in self.gaps() if g.missing]
                if missing:
                    await self.collector.request_resend(missing)
            self.telemetry.check()

    # --- the operator's commands (``commands``: each refused, and said, on an attached console) ------

    async def upload(self) -> list[UploadOutcome]:
        """Upload and verify every mission; one line per vehicle."""
        return await self.commands.upload()

    async def start(self) -> bool:
        """Arm and start every mission together (only with a verified upload, ready, at the take-off points)."""
        return await self.commands.start()

    async def hold(self) -> bool:
        """Every vehicle hovers where it is."""
        return await self.commands.hold()

    async def rtl(self) -> bool:
        """Every vehicle returns to launch."""
        return await self.commands.rtl()

    async def wait_ready(self, timeout_s: float = READY_TIMEOUT_S) -> bool:
        """Until every vehicle is ready to arm (False after ``timeout_s``, each one's reason logged)."""
        return await self.commands.wait_ready(timeout_s)

    # --- the end of the flight -----------------------------------------------------------------------

    def complete(self) -> bool:
        """True once every vehicle reports its mission complete and has landed and disarmed."""
        return all_landed(self.vehicles)

    def landing_report(self) -> list[tuple[str, bool, str]]:
        """Per vehicle: label, landed and complete, and what it last reported (for the end of a run)."""
        return landing_report(self.vehicles)

    async def wait_complete(self, timeout_s: float) -> None:
        """Until every mission is complete: LinkError after ``timeout_s`` of the fleet's flight clock (a
        simulation's slows down under load), or ``WALL_BOUND_FACTOR`` times that (at the nominal
        speed-up) on the wall's, whatever the fleet's clock does."""
        await wait_landed(
            self.vehicles,
            self.check,
            timeout_s,
            self.fleet.flight_clock_s,
            WALL_BOUND_FACTOR * timeout_s / self.op_clock.speedup + FLIGHT_BOUND_MARGIN_S,
        )

    def flight_timeout_s(self) -> float:
        """How long the flight may take (the fleet's bound on the longest planned schedule)."""
        duration = max(self.missions.check.track_of(m).duration_s for m, _ in self.jobs)
        return self.fleet.flight_bound_s(duration)

    async def drain(self, timeout_s: float = 30.0) -> OperationEstimate:
        """Every report the vehicles say they made, or the bound (``ending.drain``); then fuse and record."""
        assert self.collector is not None
        est = await drain(self.collector, self.fleet, self.check, timeout_s)
        for line in self.fleet.remarks():  # ``run`` says these as notes (the key's prefix)
            self.log_.log("info", line, key="fleet:remark")
        return est

    def gaps(self) -> list[VehicleGaps]:
        """Per vehicle, the reports it made (as its status says) that the ground has not stored."""
        assert self.collector is not None
        return self.collector.gaps()
