"""The ground station as one service: missions, links, telemetry, collector, and (simulation) fake vehicles.

``aoa-rescue run`` and the console both drive a :class:`Ground`; neither has a copy of its logic. Inside:
one MAVLink endpoint per scenario link (with a ground-station heartbeat) shared by the uploader, the
commands and a telemetry monitor; the collector on the broker (the embedded one when the scenario names
none); and with ``simulate`` a fake vehicle per scenario vehicle with its ToA sensor and reporter.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType

import numpy as np

from .bus.broker import BrokerAddress, BusError, EmbeddedBroker
from .bus.collector import Collector
from .bus.reporter import Reporter
from .errors import AoaRescueError
from .fusion.operation import OperationEstimate
from .fusion.team import estimate_team
from .link.commands import AP_MODES, PX4_MODES, VehicleControl
from .link.errors import LinkError
from .link.fleet import UploadOutcome, upload_with
from .link.mission import MissionClient
from .link.policy import TransferPolicy
from .link.transport import MavEndpoint, Message, parse_endpoint
from .missions.items import Mission
from .missions.output import MissionSet, prepare, write_mission_set
from .scenario import Autopilot, Scenario
from .store import Store
from .vehicle.fake import FakeVehicle, FakeVehicleConfig, Position
from .vehicle.flight import MissionState
from .vehicle.toa_sensor import ToaSensor

__all__ = ["LOST_AFTER_S", "Event", "Ground", "VehicleState"]

LOST_AFTER_S = 1.5  # heartbeats come every 1 s: highlighted within two periods of the last one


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

    @property
    def label(self) -> str:
        """``team/vehicle (sysid N)``."""
        return self.mission.label

    def stop(self) -> int:
        """Stops reached so far (1-based count of hover waypoints reached)."""
        stops = set(self.mission.stop_seqs())
        return sum(1 for s in set(self.reached) if s in stops)

    def silent_s(self, now_s: float) -> float | None:
        """Seconds since the last heartbeat (None: never heard)."""
        return None if self.last_heartbeat_s is None else now_s - self.last_heartbeat_s


@dataclass(frozen=True)
class Event:
    """One line of the event log."""

    t_s: float
    level: str  # "info" | "warning" | "error"
    text: str


def _mode_name(autopilot: Autopilot, custom: int) -> str:
    if autopilot is Autopilot.ARDUPILOT:
        return next((k for k, v in AP_MODES.items() if v == custom), str(custom))
    main, sub = (custom >> 16) & 0xFF, (custom >> 24) & 0xFF
    return next((k for k, v in PX4_MODES.items() if v == (main, sub)), f"{main}.{sub}")


def _fake_link(url: str) -> str:
    """The fake vehicle listens where the ground station writes (and vice versa)."""
    e = parse_endpoint(url)
    return f"{'udpin' if e.mode == 'udpout' else 'udpout'}:{e.host}:{e.port}"


def _feed(sensor: ToaSensor) -> Callable[[Position], None]:
    def on_position(p: Position) -> None:
        sensor.on_position(p.t_sim_s, p.lat_deg, p.lon_deg, p.alt_m, p.hovering_seq, p.hover_since_s)

    return on_position


class Ground:
    """The ground-station service (module docstring); use as ``async with Ground(...) as g:``."""

    def __init__(
        self,
        scenario: Scenario,
        out_dir: Path,
        *,
        simulate: bool,
        policy: TransferPolicy | None = None,
        broker: str | None = None,
        attach: bool = False,
        fresh: bool = False,
    ) -> None:
        if simulate and scenario.simulation.emitter is None:
            raise AoaRescueError("--simulate needs [simulation].emitter in the scenario")
        if attach and simulate:
            raise AoaRescueError("--attach watches an operation another process runs: it cannot --simulate")
        if attach and not (broker or scenario.bus.broker):
            raise AoaRescueError(
                "--attach needs a named broker (an embedded one lives inside the other process)"
            )
        self.attached = attach
        self.fresh = fresh
        self.scenario, self.out_dir, self.simulate = scenario, out_dir, simulate
        self.policy = policy or TransferPolicy()
        self.broker_url = broker if broker is not None else scenario.bus.broker
        self.missions: MissionSet = prepare(scenario)
        if not attach:
            write_mission_set(self.missions, out_dir)
        links = {(t.name, v.name): v.link for t, v in scenario.all_vehicles()}
        self.jobs = [(m, links[(m.team, m.vehicle)]) for _, m in self.missions.missions()]
        self.planned = {tp.team.name: tp.stops for tp in self.missions.plan.teams}
        self.vehicles = {m.label: VehicleState(m) for m, _ in self.jobs}
        self._by_sysid = {
            v.mission.sysid: v for v in self.vehicles.values()
        }  # sysids are unique per scenario
        self.events: collections.deque[Event] = collections.deque(maxlen=500)
        self.fakes: dict[str, FakeVehicle] = {}
        self.reporters: list[Reporter] = []
        self.on_change: Callable[[], None] | None = None
        self._sigma_cache: dict[tuple[str, int], list[float | None]] = {}
        self.collector: Collector | None = None
        self.db_path = out_dir / "operation.db"
        self._stack = contextlib.AsyncExitStack()
        self._tasks: list[asyncio.Task[None]] = []
        self._links: dict[str, MavEndpoint] = {}
        self._clients: dict[str, MissionClient] = {}
        self._store: Store | None = None

    # --- lifetime ------------------------------------------------------------------------------------

    async def __aenter__(self) -> Ground:
        try:
            await self._start()
        except BaseException:
            await self.__aexit__(None, None, None)
            raise
        return self

    async def _start(self) -> None:
        from .operation import remember

        s = self._stack
        address = (
            BrokerAddress.parse(self.broker_url, self.scenario.bus.username, self.scenario.bus.tls_ca_file)
            if self.broker_url
            else (await s.enter_async_context(EmbeddedBroker())).address
        )
        if self.attached:
            # a private copy: the run's store is read, never written; then the live reports on the bus
            store = s.enter_context(Store(":memory:"))
            if self.db_path.is_file():
                with Store(self.db_path) as theirs:
                    for r in theirs.reports():
                        store.add_report(r)
            self.collector = Collector(
                self.scenario,
                store,
                address,
                self.planned,
                on_event=self.log,
                client_id=f"aoa-console-{os.getpid()}",
                read_only=True,
            )
        else:
            self._archive_previous()
            store = s.enter_context(Store(self.db_path))
            remember(store, self.scenario, self.planned)
            self._store = store
            self.collector = Collector(self.scenario, store, address, self.planned, on_event=self.log)
        self.collector.on_estimate = self._on_estimate
        self._tasks.append(asyncio.create_task(self.collector.run(), name="collector"))
        if self.simulate:
            await self._start_fakes(address)
        for _, url in self.jobs:
            if url not in self._links:
                link = await s.enter_async_context(MavEndpoint(url, heartbeat_s=1.0))
                link.add_handler(self._telemetry)
                self._links[url] = link
                self._clients[url] = MissionClient(link, self.policy)
        self._tasks.append(asyncio.create_task(self._watch(), name="link watch"))
        try:
            await asyncio.wait_for(self.collector.connected.wait(), 10)
        except TimeoutError:
            raise BusError(f"broker {address.url}: not reachable within 10 s") from None
        self.log("info", f"ground station up: {len(self.jobs)} vehicles, broker {address.url}")

    def _archive_previous(self) -> None:
        """A store from a finished operation, another scenario, or (``fresh``) any earlier run is moved aside
        (``operation-<time>.db``): its pulses must not mix with this flight's. An unfinished store of the
        same scenario is resumed, so a restarted console keeps its picture."""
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

    def mark_finished(self) -> None:
        """Record that the operation is over (a later run or console then starts a new store)."""
        if self._store is not None:
            self._store.set_meta("finished", "1")

    async def __aexit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        for task in self._tasks:
            task.cancel()
        await asyncio.gather(*self._tasks, return_exceptions=True)
        self._tasks.clear()
        await self._stack.aclose()

    async def _start_fakes(self, address: BrokerAddress) -> None:
        sim = self.scenario.simulation
        assert sim.emitter is not None
        rng = np.random.default_rng(sim.seed)
        epoch = asyncio.get_running_loop().time()
        for tm in self.missions.teams:
            for m in tm.missions:
                v = next(v for v in tm.team.vehicles if v.name == m.vehicle)
                fake = FakeVehicle(
                    FakeVehicleConfig(
                        sysid=m.sysid,
                        link=_fake_link(v.link),
                        home_lat_deg=m.home_lat_e7 / 1e7,
                        home_lon_deg=m.home_lon_e7 / 1e7,
                        autopilot=m.autopilot,
                        speedup=sim.speedup,
                        speed_m_s=tm.team.speed_m_s,
                        climb_rate_m_s=tm.team.climb_rate_m_s,
                        ready_after_s=0.0,
                        endurance_s=self.scenario.safety.endurance_s,
                        epoch_s=epoch,
                    )
                )
                reporter = Reporter(address, tm.team.name, v.name)
                stops = {seq: (k if v.role.value == "explorer" else 0) for k, seq in enumerate(m.stop_seqs())}
                sensor = ToaSensor(
                    tm.team.name,
                    v,
                    sim.emitter,
                    sim,
                    stops,
                    reporter.submit,
                    np.random.default_rng(rng.integers(2**63)),
                    gnss_sigma_m=sim.gnss_sigma_m,
                    clock_offset_m=float(rng.normal(0.0, sim.clock_offset_sigma_m))
                    if sim.clock_offset_sigma_m
                    else 0.0,
                )
                fake.add_position_listener(_feed(sensor))
                await self._stack.enter_async_context(fake)
                self.fakes[m.label] = fake
                self.reporters.append(reporter)
                self._tasks.append(asyncio.create_task(reporter.run(), name=f"reporter {m.label}"))

    async def _watch(self) -> None:
        """Log a vehicle whose heartbeats stop for more than two periods (and again when it is back)."""
        while True:
            await asyncio.sleep(0.5)
            now = time.monotonic()
            for v in self.vehicles.values():
                silent = v.silent_s(now)
                if silent is not None and silent > LOST_AFTER_S and not v.lost:
                    v.lost = True
                    self.log("error", f"{v.label}: no heartbeat for {silent:.1f} s")

    # --- state ---------------------------------------------------------------------------------------

    def log(self, level: str, text: str) -> None:
        """Add a line to the event log."""
        self.events.append(Event(time.time(), level, text))
        self._changed()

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

    def pulses_per_stop(self) -> int:
        """Pulses heard per hover (for the plan's σ with several pulses averaged per stop)."""
        hover = min(t.hover_s for t in self.scenario.teams)
        return max(1, int(hover // self.scenario.simulation.pulse_period_s))

    def _changed(self) -> None:
        if self.on_change is not None:
            self.on_change()

    @property
    def estimate(self) -> OperationEstimate | None:
        """The collector's latest estimate."""
        return None if self.collector is None else self.collector.estimate

    def _telemetry(self, msg: Message) -> None:
        sysid = msg.get_srcSystem()
        st = self._by_sysid.get(sysid)
        if st is None:
            return
        t = msg.get_type()
        if t == "HEARTBEAT" and msg.get_srcComponent() == 1:
            if st.lost:
                self.log("info", f"{st.label}: link back")
                st.lost = False
            st.last_heartbeat_s = time.monotonic()
            st.mode = _mode_name(st.mission.autopilot, int(msg.custom_mode))
            st.armed = bool(msg.base_mode & 128)
        elif t == "GLOBAL_POSITION_INT":
            st.alt_m = msg.relative_alt / 1000.0
        elif t == "SYS_STATUS":
            st.battery_pct = int(msg.battery_remaining)
        elif t == "MISSION_CURRENT":
            st.current_seq, st.mission_state = int(msg.seq), int(msg.mission_state)
        elif t == "MISSION_ITEM_REACHED" and int(msg.seq) not in st.reached:
            st.reached.append(int(msg.seq))
            self._changed()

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
        """Arm and start every vehicle's mission together."""
        return await self._each("start", lambda c: c.start_mission())

    async def hold(self) -> bool:
        """Every vehicle stops and hovers where it is."""
        return await self._each("hold", lambda c: c.hold())

    async def rtl(self) -> bool:
        """Every vehicle returns to launch."""
        return await self._each("return to launch", lambda c: c.rtl())

    def complete(self) -> bool:
        """True once every vehicle reports its mission complete."""
        return all(v.mission_state == MissionState.COMPLETE for v in self.vehicles.values())

    async def wait_complete(self, timeout_s: float) -> None:
        """Until every mission is complete (LinkError after ``timeout_s``)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while not self.complete():
            if loop.time() > deadline:
                late = [v.label for v in self.vehicles.values() if v.mission_state != MissionState.COMPLETE]
                raise LinkError(f"missions not complete after {timeout_s:.0f} s: {', '.join(late)}")
            await asyncio.sleep(0.05)

    def flight_timeout_s(self) -> float:
        """A generous bound on the flight: 3 × the planned schedule at the simulation's speed-up, + 60 s."""
        duration = max(self.missions.check.track_of(m).duration_s for m, _ in self.jobs)
        speed = self.scenario.simulation.speedup if self.simulate else 1.0
        return 3 * duration / speed + 60.0

    async def drain(self, timeout_s: float = 10.0) -> OperationEstimate:
        """Flush the vehicles' reporters, wait for the collector to have everything, fuse and record."""
        assert self.collector is not None
        for r in self.reporters:
            await r.flush(timeout_s)
        sent = sum(r.published for r in self.reporters)
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        c = self.collector
        while (
            self.simulate and c.counts["accepted"] + c.counts["duplicate"] < sent and loop.time() < deadline
        ):
            await asyncio.sleep(0.05)
        est = c.fuse_now()
        c.record(est)
        return est
