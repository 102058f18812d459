"""A simulated fleet, on the field's path: per scenario vehicle a fake autopilot and an onboard agent with
the simulated receiver, joined only by a MAVLink socket and the bus, as on a real drone.

The ground station (``ground.Ground``) starts it through the small :class:`~aoa_rescue.ground.service.Fleet`
interface and then talks to it exactly as to real drones: it uploads over MAVLink, the agents find the
operation on the bus, download their missions from their autopilots, measure while hovering and publish
from their durable outboxes. Nothing calls from a fake vehicle into a sensor.

Every vehicle listens on a free loopback port (two simulations on one machine never collide); the map
from the scenario's links to those ports goes back to the ground station. All fake vehicles share one
simulated clock (:class:`~aoa_rescue.simulation.autopilot.fake.SimClock`: ``speedup`` × the wall, stepped for every
vehicle at once, and slowed rather than skipped when the event loop falls behind), which is also their
GNSS time.

Reproducible at any speed-up: the clock stands still (GNSS time = the operation's start, the
transmitter's pulse 0) until every vehicle has been started on its mission and every agent is ready
(mission downloaded, GNSS time paired, a position in), so every flight begins at
simulated t = 0 whatever the upload and the commands took in wall time; the flights are exact in
simulated time (``vehicle.flight``); each vehicle's position goes out on one grid of simulated time
(``FLEET_POSITION_GRID_S``), every sample, however late the loop; and each pulse's noise is drawn from
its own seed. The agents therefore measure the same pulses at the same positions with the same noise at
any speed-up the machine keeps up with (a slower machine slows the clock: never a skipped sample; a
sample lost on the way, once seen as the loop's bursts overflowed a default-sized socket buffer, is
what ``link.transport.RCVBUF_BYTES`` prevents and the agent's track would not bridge). What
depends on wall time is outside that: when the ground ends a CR's hold (its unpaired pulses after the
explorers' last stop) and the decisions of an adaptive team (made on the reports held at that moment).
If some vehicle is never started (a refused arming), the clock starts anyway after ``START_SYNC_S``.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import secrets
import socket
import time

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.endpoints import parse_endpoint
from aoa_rescue.errors import AoaRescueError
from aoa_rescue.ground.fleet import (
    FLIGHT_BOUND_FACTOR,
    FLIGHT_BOUND_MARGIN_S,
    FleetContext,
    OperationClock,
    decode_keys,
)
from aoa_rescue.onboard.agent import Agent, AgentConfig
from aoa_rescue.plan.missions.output import MissionSet
from aoa_rescue.plan.scenario import Scenario
from aoa_rescue.report import report_keys_from_env
from aoa_rescue.simulation.autopilot.fake import PHYSICS_PERIOD_S, FakeVehicle, FakeVehicleConfig, SimClock
from aoa_rescue.simulation.pace import Pacer

__all__ = ["SimulatedFleet"]

log = logging.getLogger(__name__)

START_SYNC_S = 10.0  # wall seconds the clock waits, after the first vehicle starts, for the others


def _free_port(tcp: bool) -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM if tcp else socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _fake_and_ground(url: str) -> tuple[str, str]:
    """The fake vehicle's end and the ground station's end of a fresh loopback link of the same kind (a TCP
    client's vehicle is a TCP server, as SITL's ports are); a serial port has no fake end."""
    e = parse_endpoint(url)
    if e.mode == "serial":
        raise AoaRescueError(f"link {url}: --simulate needs UDP or TCP links (a serial port has no fake end)")
    port = _free_port(e.mode.startswith("tcp"))
    if e.mode.startswith("tcp"):
        return f"tcpin:127.0.0.1:{port}", f"tcp:127.0.0.1:{port}"
    return f"udpin:127.0.0.1:{port}", f"udpout:127.0.0.1:{port}"


class SimulatedFleet:
    """Fake vehicles and their onboard agents (module docstring); hand it to ``Ground(fleet=…)``: it
    answers the service's questions (``ground.fleet.Fleet``) for a simulation."""

    local = True  # on this machine: the embedded broker is reachable
    resumable = (
        False  # the fakes start again on the ground, the clock at pulse 0: stored pulses would collide
    )
    gnss_clock = False  # the fakes' GNSS time is the fleet's own clock (it waits, and slows under load)

    def __init__(self, scenario: Scenario) -> None:
        if scenario.simulation.emitter is None:
            raise AoaRescueError("--simulate needs [simulation].emitter in the scenario")
        self.scenario = scenario
        self.speedup = scenario.simulation.speedup
        self.links: dict[str, str] = {}
        self._fake_links: dict[str, str] = {}
        for _, v in scenario.all_vehicles():
            if v.link not in self.links:
                self._fake_links[v.link], self.links[v.link] = _fake_and_ground(v.link)
        self.fakes: dict[str, FakeVehicle] = {}
        self.agents: dict[str, Agent] = {}
        self._stack = contextlib.AsyncExitStack()
        self._tasks: list[asyncio.Task[None]] = []
        self.sim_clock: SimClock | None = None
        self.pacer = Pacer(self.speedup)  # the clock's rate on this machine (``simulation.pace``)
        self.waiting = True  # the clock stands still until every vehicle has started its mission

    def clock(self) -> OperationClock:
        """A fresh clock, ``speedup`` × the wall from now: the fake vehicles start now."""
        return OperationClock(time.time(), self.speedup)

    def report_keys(self, scenario: Scenario, kept: str | None) -> tuple[dict[str, bytes], bool]:
        """Those of ``$AOA_REPORT_KEY_<TEAM>`` when every team has one (never written anywhere: an
        attached console reads the same environment), else the keys made for this run, kept in the store
        (an attached console needs them; they protect nothing beyond this simulation)."""
        teams = [t.name for t in scenario.teams]
        given = report_keys_from_env(teams, required=False)
        if len(given) == len(teams):
            return given, False
        if kept:
            return decode_keys(kept), True
        return {t: secrets.token_bytes(32) for t in teams}, True

    def flight_bound_s(self, planned_s: float) -> float:
        """The field's bound on the flight, in simulated seconds: a machine that slows the simulation down
        slows its bound with it (a wall-clock bound expired under load on flights that were fine)."""
        return FLIGHT_BOUND_FACTOR * planned_s + FLIGHT_BOUND_MARGIN_S

    def remarks(self) -> list[str]:
        """What the operator should know of the simulation itself: that this machine slowed it down."""
        line = self.pacer.summary()
        return [] if line is None else [line]

    def flight_clock_s(self) -> float:
        """Simulated seconds since the fleet's start (they stand still while it waits for its vehicles)."""
        return 0.0 if self.sim_clock is None else self.sim_clock.t_s

    async def _tick(self) -> None:
        """Step the shared clock and every vehicle's physics, every ``PHYSICS_PERIOD_S`` of loop time."""
        assert self.sim_clock is not None
        loop = asyncio.get_running_loop()
        last = loop.time()
        first_started: float | None = None
        while True:
            await asyncio.sleep(PHYSICS_PERIOD_S)
            now = loop.time()
            if self.waiting:
                started = [f.started for f in self.fakes.values()]
                if any(started) and first_started is None:
                    first_started = now  # the wait is bounded from the first vehicle's start
                late = first_started is not None and now - first_started > START_SYNC_S
                if (all(started) and all(a.ready for a in self.agents.values())) or late:
                    if late:
                        log.warning(
                            "simulation: not every vehicle started within %.0f s: not reproducible",
                            START_SYNC_S,
                        )
                    self.waiting = False
                    for fake in self.fakes.values():
                        fake.on_grid = True
                last = now
                continue
            dt = self.sim_clock.advance(now - last)
            rate = self.pacer.tick(now, now - last - PHYSICS_PERIOD_S, dt, now - last)
            if rate != self.sim_clock.rate:
                log.debug("simulation paced at %.2f×", rate)
                self.sim_clock.rate = rate
            last = now
            for fake in self.fakes.values():
                fake.step(dt)

    async def start(self, ctx: FleetContext, missions: MissionSet) -> None:
        """Start every fake vehicle where its mission takes off, then its agent."""
        sc = self.scenario
        self.sim_clock = SimClock(self.speedup, ctx.started_s)  # GNSS time: the pulses count from the start
        for tm in missions.teams:
            for m in tm.missions:
                v = next(x for x in tm.team.vehicles if x.name == m.vehicle)
                fake = FakeVehicle(
                    FakeVehicleConfig(
                        sysid=m.sysid,
                        link=self._fake_links[v.link],
                        home_lat_deg=m.home_lat_e7 / 1e7,
                        home_lon_deg=m.home_lon_e7 / 1e7,
                        autopilot=m.autopilot,
                        speedup=self.speedup,
                        speed_m_s=tm.team.speed_m_s,
                        climb_rate_m_s=tm.team.climb_rate_m_s,
                        accel_m_s2=tm.team.accel_m_s2,
                        accel_z_m_s2=tm.team.accel_z_m_s2,
                        jerk_m_s3=tm.team.jerk_m_s3,
                        landing=tm.team.landing,
                        ready_after_s=0.0,
                        endurance_s=sc.safety.endurance_s,
                        clock=self.sim_clock,
                        signing_key=ctx.signing_key,
                    )
                )
                await self._stack.enter_async_context(fake)
                self.fakes[m.label] = fake
        self._tasks.append(asyncio.get_running_loop().create_task(self._tick(), name="fleet physics"))
        down = set(sc.simulation.agents_down)
        for tm in missions.teams:
            for m in tm.missions:
                if f"{tm.team.name}/{m.vehicle}" in down:
                    log.info("simulation: the agent of %s/%s is down (agents_down)", tm.team.name, m.vehicle)
                    continue
                v = next(x for x in tm.team.vehicles if x.name == m.vehicle)
                agent = Agent(
                    AgentConfig(
                        scenario=sc,
                        team=tm.team,
                        vehicle=v,
                        link=self.links[v.link],
                        broker=ctx.broker,
                        data_dir=ctx.out_dir / "onboard",
                        key=ctx.keys.get(tm.team.name),
                        op=ctx.op,
                        signing_key=ctx.signing_key,
                        seed=sc.simulation.seed,
                    )
                )
                self.agents[m.label] = agent
                self._tasks.append(
                    asyncio.get_running_loop().create_task(agent.run(), name=f"agent {m.label}")
                )

    @property
    def tasks(self) -> list[asyncio.Task[None]]:
        """The agents' tasks (the ground station supervises them: one that ends fails the operation)."""
        return list(self._tasks)

    async def flush(self, timeout_s: float) -> None:
        """Until every agent's reports are acknowledged by the broker and its count announced (bounded)."""
        reporters = [a.reporter for a in self.agents.values() if a.reporter is not None]
        await asyncio.gather(*(r.flush(timeout_s) for r in reporters))

    async def stop(self) -> None:
        """Agents first (their last will says offline), then the vehicles."""
        await cancel_and_wait(self._tasks, 5.0)
        self._tasks.clear()
        await self._stack.aclose()
