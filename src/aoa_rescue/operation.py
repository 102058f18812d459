"""``aoa-rescue run``: plan → missions → (simulate: fake vehicles, embedded broker) → upload → start → collect → fuse.

With ``simulate`` each vehicle of the scenario is a fake vehicle listening where the scenario's link
points, flying at ``simulation.speedup``, with a ToA sensor that publishes through its own reporter.
The ground station side (uploader, mission start, collector, fusion) is the same code a real operation
uses. Progress goes to a callback; the result carries the final estimate and, in simulation, the truth.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
import tomllib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .bus.broker import BrokerAddress, EmbeddedBroker
from .bus.collector import Collector
from .bus.reporter import Reporter
from .errors import AoaRescueError
from .fusion.operation import OperationEstimate, fuse
from .geodesy import geodetic_to_enu
from .link.commands import VehicleControl
from .link.errors import LinkError
from .link.fleet import upload_all
from .link.policy import TransferPolicy
from .link.transport import MavEndpoint, parse_endpoint
from .missions.items import Mission
from .missions.output import MissionSet, prepare, write_mission_set
from .scenario import Scenario, parse_scenario
from .store import Store
from .vehicle.fake import FakeVehicle, FakeVehicleConfig, Position
from .vehicle.flight import MissionState
from .vehicle.toa_sensor import ToaSensor

__all__ = ["OperationResult", "Progress", "remember", "replay", "run_operation"]


@dataclass
class Progress:
    """What the live display shows: per vehicle the item reached, and the latest estimate."""

    stage: str = "planning"
    reached: dict[str, int] = field(default_factory=dict)
    totals: dict[str, int] = field(default_factory=dict)
    estimate: OperationEstimate | None = None
    reports: int = 0


@dataclass(frozen=True)
class OperationResult:
    """The outcome: the estimate, collector counters, and (simulation) the truth per team and the fix error."""

    missions: MissionSet
    estimate: OperationEstimate | None
    counts: dict[str, int]
    truth_bearing_deg: dict[str, float]
    fix_error_m: float | None
    db_path: Path

    def to_json(self) -> dict[str, object]:
        """``aoa-rescue run --json``."""
        teams = []
        for t in self.estimate.teams if self.estimate else ():
            d: dict[str, object] = {
                "name": t.team,
                "bearing_deg": round(t.bearing_deg, 4) if math.isfinite(t.phi_rad) else None,
                "std_deg": round(t.std_deg, 4) if math.isfinite(t.std_rad) else None,
                "ci95_deg": [round(x, 4) for x in t.ci95_deg] if math.isfinite(t.phi_rad) else None,
                "stops_used": len(t.stops_used),
                "missing_stops": list(t.missing_stops),
                "warnings": list(t.warnings),
            }
            if t.team in self.truth_bearing_deg:
                truth = self.truth_bearing_deg[t.team]
                d["true_bearing_deg"] = round(truth, 4)
                if math.isfinite(t.phi_rad):
                    d["error_sigma"] = round(math.remainder(t.bearing_deg - truth, 360.0) / t.std_deg, 3)
            teams.append(d)
        fix = None
        if self.estimate is not None and self.estimate.fix is not None:
            fix = self.estimate.fix.to_json()
            if self.fix_error_m is not None:
                fix["error_m"] = round(self.fix_error_m, 3)
        return {"teams": teams, "fix": fix, "reports": self.counts, "db": str(self.db_path)}


def remember(store: Store, scenario: Scenario, planned: dict[str, int]) -> None:
    """Keep what replay needs: the scenario file's text and the planned K per team."""
    if scenario.source_text:
        store.set_meta("scenario_toml", scenario.source_text)
        store.set_meta("scenario_name", scenario.name)
    store.set_meta("planned_stops", json.dumps(planned, sort_keys=True))


def replay(db_path: Path) -> tuple[OperationEstimate, list[dict[str, object]]]:
    """Recompute the estimates from a store; return them with the last estimates stored per team."""
    if not db_path.is_file():
        raise AoaRescueError(f"{db_path}: no such store")
    with Store(db_path) as store:
        text, planned = store.meta("scenario_toml"), store.meta("planned_stops")
        if text is None or planned is None:
            raise AoaRescueError(
                f"{db_path}: no scenario recorded in this store (written by aoa-rescue run?)"
            )
        scenario = parse_scenario(
            tomllib.loads(text), source=str(db_path), name=store.meta("scenario_name") or "replay"
        )
        est = fuse(scenario, store.reports(), json.loads(planned))
        last = {}
        for e in store.estimates():
            last[str(e["team"])] = e
        return est, [last[t.name] for t in scenario.teams if t.name in last]


def _fake_link(url: str) -> str:
    """The fake vehicle listens where the ground station writes (and vice versa)."""
    e = parse_endpoint(url)
    return f"{'udpin' if e.mode == 'udpout' else 'udpout'}:{e.host}:{e.port}"


def _truth(scenario: Scenario) -> tuple[dict[str, float], tuple[float, float] | None]:
    em = scenario.simulation.emitter
    if em is None:
        return {}, None
    out = {}
    for t in scenario.teams:
        e, n, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, t.center.lat_deg, t.center.lon_deg)
        out[t.name] = math.degrees(math.atan2(float(e), float(n))) % 360.0
    ref = scenario.teams[0].center
    e, n, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
    return out, (float(e), float(n))


async def _fly(
    jobs: list[tuple[Mission, str]],
    policy: TransferPolicy,
    progress: Progress,
    timeout_s: float,
    tick: Callable[[], None],
) -> None:
    async with contextlib.AsyncExitStack() as stack:
        links: dict[str, MavEndpoint] = {}
        for _, url in jobs:
            if url not in links:
                links[url] = await stack.enter_async_context(MavEndpoint(url, heartbeat_s=1.0))
        controls = [(m, VehicleControl(links[u], m.sysid, m.autopilot, policy=policy)) for m, u in jobs]
        progress.stage = "starting"
        tick()
        await asyncio.gather(*(c.start_mission() for _, c in controls))
        progress.stage = "flying"
        tick()

        async def follow(m: Mission, c: VehicleControl) -> None:
            async for ev in c.progress():
                if ev.kind == "reached":
                    progress.reached[m.label] = ev.seq
                    tick()
                if ev.kind == "current" and ev.mission_state == MissionState.COMPLETE:
                    return

        await asyncio.wait_for(asyncio.gather(*(follow(m, c) for m, c in controls)), timeout_s)


async def run_operation(
    scenario: Scenario,
    out_dir: Path,
    *,
    simulate: bool,
    on_progress: Callable[[Progress], None] | None = None,
    policy: TransferPolicy | None = None,
) -> OperationResult:
    """The whole operation (module docstring). Raises :class:`AoaRescueError` subclasses for user errors."""
    progress = Progress()

    def tick() -> None:
        if on_progress is not None:
            on_progress(progress)

    ms = prepare(scenario)
    write_mission_set(ms, out_dir)
    jobs = [
        (m, v.link)
        for tm in ms.teams
        for m in tm.missions
        for t, v in scenario.all_vehicles()
        if t.name == m.team and v.name == m.vehicle
    ]
    progress.totals = {m.label: m.wire_items()[-1].seq for m, _ in jobs}
    planned = {tp.team.name: tp.stops for tp in ms.plan.teams}
    db_path = out_dir / "operation.db"
    if simulate and scenario.simulation.emitter is None:
        raise AoaRescueError("--simulate needs [simulation].emitter in the scenario")
    policy = policy or TransferPolicy()
    async with contextlib.AsyncExitStack() as stack:
        if scenario.bus.broker:
            address = BrokerAddress.parse(scenario.bus.broker)
        else:
            address = (await stack.enter_async_context(EmbeddedBroker())).address
        store = stack.enter_context(Store(db_path))
        remember(store, scenario, planned)
        collector = Collector(scenario, store, address, planned)

        def on_estimate(est: OperationEstimate) -> None:
            progress.estimate = est
            progress.reports = collector.counts["accepted"]
            tick()

        collector.on_estimate = on_estimate
        tasks = [asyncio.create_task(collector.run(), name="collector")]
        reporters: list[Reporter] = []
        try:
            if simulate:
                await _start_fakes(ms, scenario, address, stack, reporters, tasks)
            await asyncio.wait_for(collector.connected.wait(), 10)
            progress.stage = "uploading"
            tick()
            outcomes = await upload_all(jobs, policy=policy)
            failed = [o for o in outcomes if not o.ok]
            if failed:
                raise LinkError("; ".join(o.line() for o in failed))
            duration = max(ms.check.track_of(m).duration_s for m, _ in jobs)
            speed = scenario.simulation.speedup if simulate else 1.0
            await _fly(jobs, policy, progress, 3 * duration / speed + 60.0, tick)
            progress.stage = "collecting"
            tick()
            for r in reporters:
                await r.flush(10.0)
            sent = sum(r.published for r in reporters)
            loop = asyncio.get_running_loop()
            deadline = loop.time() + 10.0
            while (
                simulate
                and collector.counts["accepted"] + collector.counts["duplicate"] < sent
                and loop.time() < deadline
            ):
                await asyncio.sleep(0.05)
            estimate = collector.fuse_now()
            collector.record(estimate)
            progress.stage = "done"
            progress.estimate = estimate
            tick()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
    truth, em_en = _truth(scenario) if simulate else ({}, None)
    err = None
    if em_en is not None and estimate.fix is not None:
        err = math.hypot(estimate.fix.east_m - em_en[0], estimate.fix.north_m - em_en[1])
    return OperationResult(ms, estimate, dict(collector.counts), truth, err, db_path)


def _feed(sensor: ToaSensor) -> Callable[[Position], None]:
    def on_position(p: Position) -> None:
        sensor.on_position(p.t_sim_s, p.lat_deg, p.lon_deg, p.alt_m, p.hovering_seq)

    return on_position


async def _start_fakes(
    ms: MissionSet,
    scenario: Scenario,
    address: BrokerAddress,
    stack: contextlib.AsyncExitStack,
    reporters: list[Reporter],
    tasks: list[asyncio.Task[None]],
) -> None:
    sim = scenario.simulation
    assert sim.emitter is not None
    rng = np.random.default_rng(sim.seed)
    epoch = asyncio.get_running_loop().time()
    for tm in ms.teams:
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
                    endurance_s=scenario.safety.endurance_s,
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
            )
            fake.add_position_listener(_feed(sensor))
            await stack.enter_async_context(fake)
            reporters.append(reporter)
            tasks.append(asyncio.create_task(reporter.run(), name=f"reporter {m.label}"))
