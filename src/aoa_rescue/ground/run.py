"""``aoa-rescue run``: plan → missions → upload → start → collect → fuse, on the fleet it is given.

The ground station side (uploader, mission start, collector, fusion) is the same code whatever the fleet
(``ground.fleet``): drones, or a simulation's fake vehicles and agents. Progress goes to a callback; the
result carries the final estimate (a simulation adds the truth to it: ``simulation.truth``).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import math
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from aoa_rescue.bus.collector import VehicleGaps
from aoa_rescue.errors import AoaRescueError
from aoa_rescue.fusion.operation import OperationEstimate, fuse
from aoa_rescue.ground.actions import export_map
from aoa_rescue.ground.decisions import META_PREFIX as DECISION_PREFIX
from aoa_rescue.ground.decisions import Decision
from aoa_rescue.ground.decisions import replay as replay_decision
from aoa_rescue.ground.decisions import same as same_outcome
from aoa_rescue.ground.dispatch import DispatchResult, suggest_next
from aoa_rescue.ground.events import Event
from aoa_rescue.ground.fleet import Fleet
from aoa_rescue.ground.service import Ground, prepare_operation
from aoa_rescue.link.errors import LinkError
from aoa_rescue.link.policy import TransferPolicy
from aoa_rescue.plan.missions.output import MissionSet
from aoa_rescue.plan.scenario import Scenario, TeamConfig, parse_scenario
from aoa_rescue.report import ToaReport
from aoa_rescue.store import Store

__all__ = [
    "DecisionReplay",
    "OperationResult",
    "Progress",
    "dispatch",
    "merged_estimate",
    "replay",
    "run_operation",
    "stored_estimate",
]

EARLY_DRAIN_S = 5.0  # a flight not followed to its end: vehicles still flying, the bus never quiet


@dataclass
class Progress:
    """What the live display shows: per vehicle the item reached, and the latest estimate."""

    stage: str = "planning"
    reached: dict[str, int] = field(default_factory=dict)
    totals: dict[str, int] = field(default_factory=dict)
    stops: dict[str, tuple[int, int]] = field(default_factory=dict)  # label → (stops done, stops planned)
    estimate: OperationEstimate | None = None
    reports: int = 0
    events: list[tuple[str, str]] = field(default_factory=list)  # warnings and errors since the last call


@dataclass(frozen=True)
class OperationResult:
    """The outcome: the estimate, collector counters, what never arrived, and (simulation) the truth per
    team and the fix error. ``complete`` is False when a vehicle that was not lost made reports the
    ground does not have: the estimate then rests on less than was measured and must say so."""

    missions: MissionSet
    estimate: OperationEstimate | None
    counts: dict[str, int]
    truth_bearing_deg: dict[str, float]
    fix_error_m: float | None
    db_path: Path
    op: str = ""
    gaps: tuple[VehicleGaps, ...] = ()
    lost: tuple[str, ...] = ()
    landings: tuple[tuple[str, bool, str], ...] = ()  # per vehicle: label, landed and complete, its state
    bus_down_at_end: bool = False  # the broker was unreachable when the flight ended: counts unverifiable
    decisions: tuple[str, ...] = ()  # the ground's re-plans and terminations, as the event log said them
    alarms: tuple[tuple[str, str], ...] = ()  # every warning and error of the event log: (level, text)
    ended_early: str | None = None  # why the flight was not followed to its end (a flight bound, a link)
    unmeasured: tuple[str, ...] = ()  # ``team/vehicle`` flown without measuring (``--fly-without``)
    next_site: str | None = None  # where a next team would shrink the search area most (``next_site``)

    @property
    def incomplete(self) -> list[VehicleGaps]:
        """Vehicles, not lost, whose reports did not all arrive."""
        return [g for g in self.gaps if g.missing and f"{g.team}/{g.vehicle}" not in self.lost]

    @property
    def silent(self) -> list[str]:
        """Vehicles, not lost, from which the ground received no report at all (nothing may have said how
        many it made: a vehicle whose sensor or agent never reached the bus)."""
        return [
            f"{g.team}/{g.vehicle}"
            for g in self.gaps
            if g.received == 0
            and f"{g.team}/{g.vehicle}" not in self.lost
            and f"{g.team}/{g.vehicle}" not in self.unmeasured
        ]

    @property
    def short_of_measured(self) -> bool:
        """Reports that were measured (or may have been) are not in the estimate."""
        return bool(self.incomplete or self.silent or self.bus_down_at_end or self.ended_early is not None)

    @property
    def complete(self) -> bool:
        """True when every vehicle that was not lost delivered every report it made, and each delivered
        some, and none flew without measuring. Only the vehicles' own counts (their status on the bus) can
        say so: with the broker unreachable at the end nothing can, and the result is not complete."""
        return not self.short_of_measured and not self.unmeasured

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
                "ambiguous": t.ambiguous,
                "mirror_bearing_deg": None
                if t.mirror_bearing_deg is None
                else round(t.mirror_bearing_deg, 4),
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
        return {
            "operation": self.op,
            "complete": self.complete,
            "teams": teams,
            "fix": fix,
            "reports": self.counts,
            "missing_by_vehicle": {f"{g.team}/{g.vehicle}": g.missing for g in self.gaps},
            "silent": self.silent,
            "unmeasured": list(self.unmeasured),
            "next_site": self.next_site,
            "bus_down_at_end": self.bus_down_at_end,
            "ended_early": self.ended_early,
            "decisions": list(self.decisions),
            "events": [{"level": lv, "text": tx} for lv, tx in self.alarms],
            "gaps": [g.to_json() for g in self.gaps if g.missing],
            "lost": list(self.lost),
            "landed": {label: {"landed": ok, "state": text} for label, ok, text in self.landings},
            "db": str(self.db_path),
        }


@dataclass(frozen=True)
class DecisionReplay:
    """One recorded in-flight decision and what recomputing it from the store gives."""

    decision: Decision
    replayed: dict[str, object]

    @property
    def same(self) -> bool:
        """The recomputed outcome is the recorded one."""
        return same_outcome(self.decision.outcome, self.replayed)


def _waiting(e: Event) -> bool:
    """A readiness line (what a vehicle still lacks before it can arm) or what the fleet says of itself
    (a simulation this machine slowed down): ``run`` says it as a note, so an operator waiting for an
    EKF or a pre-arm check knows what for, and a slow rehearsal says why it was slow."""
    return e.level == "info" and (e.key or "").startswith(("ready:", "fleet:"))


def _store_file(db_path: Path) -> Path:
    """The store of ``db_path`` (a directory means its ``operation.db``), or AoaRescueError."""
    if db_path.is_dir():
        db_path = db_path / "operation.db"
    if not db_path.is_file():
        raise AoaRescueError(f"{db_path}: no such store")
    return db_path


def _recorded(store: Store, db_path: Path) -> tuple[Scenario, str]:
    """The scenario a store's operation flew and its planned stops (JSON), or AoaRescueError."""
    if store.is_empty() and store.meta("scenario_toml") is None:
        raise AoaRescueError(f"{db_path}: the store is empty (no operation was recorded in it)")
    text, planned = store.meta("scenario_toml"), store.meta("planned_stops")
    if text is None or planned is None:
        raise AoaRescueError(f"{db_path}: no scenario recorded in this store (written by aoa-rescue run?)")
    name = store.meta("scenario_name") or "replay"
    return parse_scenario(tomllib.loads(text), source=str(db_path), name=name), planned


def stored_estimate(db_path: Path) -> tuple[Scenario, OperationEstimate]:
    """The scenario a store's operation flew and the estimate its reports give now."""
    db_path = _store_file(db_path)
    with Store(db_path) as store:
        scenario, planned = _recorded(store, db_path)
        return scenario, fuse(scenario, store.reports(), json.loads(planned))


def merged_estimate(db_paths: Sequence[Path]) -> tuple[Scenario, OperationEstimate]:
    """Several stores fused together: each team's own store from its laptop, or a command post's per team
    operation, give the whole picture (every bearing, the fix). Each team once (a team recorded in two
    stores must be the same team), the reports united by their key (one signed report in two stores is
    the same report; two that differ under one key are an error, as in a store)."""
    teams: dict[str, TeamConfig] = {}
    planned: dict[str, int] = {}
    reports: dict[tuple[str, str, int, int], ToaReport] = {}
    base: Scenario | None = None
    for given in db_paths:
        path = _store_file(given)
        with Store(path) as store:
            scenario, stops = _recorded(store, path)
            base = base or scenario
            for t in scenario.teams:
                if teams.setdefault(t.name, t) != t:
                    raise AoaRescueError(
                        f"{path}: team {t.name} is not the same team as in the stores before"
                    )
            for team, k in json.loads(stops).items():
                planned[team] = max(planned.get(team, 0), int(k))
            for r in store.reports():
                if reports.setdefault(r.key, r) != r:
                    raise AoaRescueError(f"{path}: report {r.key} differs from the one in the stores before")
    if base is None:
        raise AoaRescueError("no store to replay")
    merged = dataclasses.replace(base, teams=tuple(teams.values()))
    return merged, fuse(merged, reports.values(), planned)


def dispatch(
    scenario: Scenario, db_path: Path, teams: int, like: str | None, seed: int = 1
) -> DispatchResult:
    """The next ``teams`` sites for teams like ``like`` (default: the scenario's first team), from the
    store's estimates; AoaRescueError when the store has no bearing or the search area no site."""
    flown, est = stored_estimate(db_path)
    result = suggest_next(scenario, flown, est, teams, like, seed)
    if result is None:
        raise AoaRescueError(f"{db_path}: no team has a bearing yet: nothing to dispatch from")
    return result


def replay(
    db_path: Path,
) -> tuple[OperationEstimate, list[dict[str, object]], list[DecisionReplay]]:
    """Recompute the estimates and the in-flight decisions from a store; return them with the last
    estimates stored per team."""
    db_path = _store_file(db_path)
    with Store(db_path) as store:
        scenario, planned = _recorded(store, db_path)
        reports = store.reports()
        est = fuse(scenario, reports, json.loads(planned))
        last = {}
        for e in store.estimates():
            last[str(e["team"])] = e
        teams = {t.name: t for t in scenario.teams}
        decisions = []
        for key, value in store.meta_items(DECISION_PREFIX):
            try:
                dec = Decision.from_json(value)
                cfg = teams[dec.team]
            except (ValueError, KeyError) as exc:
                raise AoaRescueError(f"{db_path}: {key}: {exc}") from None
            decisions.append(DecisionReplay(dec, replay_decision(cfg, dec, reports)))
        decisions.sort(key=lambda r: (r.decision.team, r.decision.stop, r.decision.kind != "termination"))
        return est, [last[t.name] for t in scenario.teams if t.name in last], decisions


async def run_operation(
    scenario: Scenario,
    out_dir: Path,
    *,
    fleet: Fleet | None = None,
    on_progress: Callable[[Progress], None] | None = None,
    policy: TransferPolicy | None = None,
    signing_key: bytes | None = None,
    broker: str | None = None,
    fly_without: frozenset[str] = frozenset(),
) -> OperationResult:
    """The whole operation (module docstring); ``fleet``: vehicles to start first (``simfleet``). Raises
    :class:`AoaRescueError` subclasses for user errors."""
    progress = Progress()
    async with Ground(
        prepare_operation(scenario, out_dir),
        out_dir,
        fleet=fleet,
        policy=policy,
        fresh=True,
        signing_key=signing_key,
        broker=broker,
        fly_without=fly_without,
    ) as g:
        said = [0]  # events logged so far, of g.event_count

        def tick() -> None:
            fresh = min(g.event_count - said[0], len(g.events))
            said[0] = g.event_count
            progress.events = [  # warnings and errors, the note that withdraws one, what readiness waits for
                ("note" if e.level == "info" else e.level, e.text)
                for e in list(g.events)[len(g.events) - fresh :]
                if (e.level in ("warning", "error") or e.text.startswith("withdrawn: ") or _waiting(e))
                and not e.decision
            ]
            progress.reached = {
                label: (max(v.reached) if v.reached else 0) for label, v in g.vehicles.items()
            }
            progress.stops = {label: (v.stop(), len(v.mission.stop_items)) for label, v in g.vehicles.items()}
            progress.estimate = g.estimate
            progress.reports = g.collector.counts["accepted"] if g.collector else 0
            if on_progress is not None:
                on_progress(progress)

        progress.totals = {m.label: m.wire_items()[-1].seq for m, _ in g.jobs}
        g.on_change = tick
        for stage, action in (("uploading", g.upload), ("starting", g.start)):
            progress.stage = stage
            tick()
            result = await action()
            if result is False or (isinstance(result, list) and not all(o.ok for o in result)):
                errors = [e.text for e in g.events if e.level == "error"]
                raise LinkError("; ".join(errors) or f"{stage} failed")
        progress.stage = "flying"
        tick()
        ended_early, failed = None, False
        try:
            await g.wait_complete(g.flight_timeout_s())
        except LinkError as exc:  # the reports stored so far are still an estimate: never thrown away
            ended_early = str(exc)
        except asyncio.CancelledError:  # Ctrl-C or SIGTERM while they fly: say what is stored, then end
            me = asyncio.current_task()
            if me is None or me.uncancel() > 0:
                raise  # cancelled from elsewhere too: not ours to take
            ended_early = "interrupted (Ctrl-C or SIGTERM): the vehicles fly on with their missions"
        except AoaRescueError as exc:  # a part of the ground failed: what it stored is still an estimate
            ended_early = f"the ground station failed ({exc}): the vehicles fly on with their missions"
            failed = True
        if ended_early is not None:
            g.log(
                "error",
                f"the flight was not followed to its end ({ended_early}): the estimate rests on what is stored",
            )
        landings = tuple(g.landing_report())
        for label, ok, text in landings:
            g.log(
                "info" if ok else "error",
                f"{label}: {'landed and complete' if ok else 'NOT landed'} ({text})",
            )
        progress.stage = "collecting"
        tick()
        if failed and g.collector is not None:  # its bus and tasks may be gone: the reports it holds
            estimate = g.collector.fuse_now()
        else:
            estimate = await g.drain(EARLY_DRAIN_S if ended_early else 30.0)
        with contextlib.suppress(TimeoutError):  # the suggestion of the final estimate, for the map
            await g.next_site.wait_idle()
        next_site = g.next_site.describe()
        export_map(g)  # operation.geojson / .kml: plan, flown tracks, wedges, the fix and its ellipse
        bus_down = g.collector is None or not g.collector.connected.is_set()
        gaps = tuple(g.gaps())
        status = g.collector.vehicle_status if g.collector else {}
        lost = tuple(
            f"{v.mission.team}/{v.mission.vehicle}"
            for v in g.vehicles.values()
            if v.lost or status.get((v.mission.team, v.mission.vehicle)) == "offline"
        )
        decisions = tuple(e.text for e in g.events if e.decision)
        alarms = tuple(
            (e.level, e.text)
            for e in g.events
            if e.level in ("warning", "error") and not e.decision and not e.withdrawn
        )
        if not failed:  # a failed ground leaves its store unfinished: `collect` or a console may resume it
            await g.finish()
        progress.stage = "done"
        tick()
        counts = dict(g.collector.counts) if g.collector else {}
        unmeasured = g.state.unmeasured
        db_path = g.db_path
        ms = g.missions
        op = g.op
    return OperationResult(
        ms,
        estimate,
        counts,
        {},
        None,
        db_path,
        op,
        gaps,
        lost,
        landings,
        bus_down,
        decisions,
        alarms,
        ended_early,
        tuple(sorted(unmeasured)),
        next_site,
    )
