"""The command post: every team at once, across the bridge (``docs/field.md``).

Each team's ground station drives **its own operation** on its own laptop and broker (its scenario holds
that team, its claim is signed with that team's key, so its agents join it and no other team's); each
team's broker bridges ``aoa/v2/#`` to the command post's. The command post holds a scenario with every
team (the union of theirs) and every team's report key. For each team it finds the newest live claim
signed with that team's key (as the team's agents do), and collects that operation as an **observer**
(never claiming, never asking the agents, under a persistent session of its own so its broker keeps what
arrives while it is away) into a store of its own per team operation, ``<team>-<op>.db``; the teams'
reports together give one estimate (``fusion.fuse``: every bearing and the crossed fix), the search area
and the next team's site, shown on the map page read-only but for the suggestion, which the incident
commander accepts or dismisses here. Why the team drives and the command post observes: the team must
work whatever the link does; the command post must see everyone without a link to each laptop. Why a
store per team operation: each is the same signed reports as the team's own store once the link has
caught up, so either replays to the same estimate, and a team that starts a new operation starts a new
file instead of mixing two.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import dataclasses
import time
from collections.abc import Callable, Mapping
from pathlib import Path
from types import TracebackType
from typing import Any

from aoa_rescue.aio import cancel_and_wait
from aoa_rescue.bus.broker import BrokerAddress
from aoa_rescue.bus.collector import Collector
from aoa_rescue.errors import AoaRescueError
from aoa_rescue.fusion.operation import OperationEstimate, fuse
from aoa_rescue.ground.dispatch import site_features
from aoa_rescue.ground.events import Event, EventLog
from aoa_rescue.ground.mapping import operation_geojson
from aoa_rescue.ground.next_site import NextSite
from aoa_rescue.ground.opening import remember
from aoa_rescue.ground.vehicles import VehicleState
from aoa_rescue.onboard.claims import find_operation
from aoa_rescue.plan.missions.output import MissionSet
from aoa_rescue.plan.scenario import LatLon, Scenario
from aoa_rescue.report import key_variable
from aoa_rescue.store import Store

__all__ = ["CLAIM_WAIT_S", "CommandPost", "TeamWatch"]

CLAIM_WAIT_S = 30.0  # each look for a team's claim; a team not claiming yet is said, then looked for again
FUSE_EVERY_S = 0.5  # the whole operation is fused at most this often (every team's reports)


@dataclasses.dataclass
class TeamWatch:
    """One team's operation as the command post collects it."""

    team: str
    op: str
    started_s: float
    store: Store
    collector: Collector


def team_scenario(scenario: Scenario, team: str) -> Scenario:
    """The scenario of one team (the one its ground station flies)."""
    return dataclasses.replace(scenario, teams=tuple(t for t in scenario.teams if t.name == team))


class CommandPost:
    """Every team's operation, observed (module docstring); ``async with CommandPost(...) as cp:``.

    Offers what the map page reads of a ground station, read-only: ``attached`` is True, no vehicle
    telemetry (the drones' links end at their team's laptop), the teams' estimates and the fix."""

    attached = True  # no fleet command from here: the teams' grounds drive their own vehicles

    def __init__(
        self,
        missions: MissionSet,
        out_dir: Path,
        broker: BrokerAddress,
        keys: Mapping[str, bytes],
        *,
        session: str = "cp",
        clocks: Mapping[str, Callable[[], float]] | None = None,
    ) -> None:
        self.missions, self.scenario, self.out_dir = missions, missions.scenario, out_dir
        keyless = [t.name for t in self.scenario.teams if t.name not in keys]
        if keyless:  # a claim names no team: only its signature tells whose operation it is
            raise AoaRescueError(
                f"the command post needs every team's report key (a claim is told apart by it): none for "
                f"{', '.join(keyless)} (${', $'.join(key_variable(t) for t in keyless)})"
            )
        self.broker, self.keys, self.session = broker, dict(keys), session
        self.clocks = dict(clocks or {})  # per team, its operation's time (a simulation's runs fast)
        self.planned = {tp.team.name: tp.stops for tp in missions.plan.teams}
        self.log_ = EventLog()
        self.next_site = NextSite(self.scenario, out_dir, self.log_)
        self.watches: dict[str, TeamWatch] = {}
        self.estimate: OperationEstimate | None = None
        self._stack = contextlib.ExitStack()
        self._tasks: list[asyncio.Task[None]] = []
        self._dirty = asyncio.Event()
        self.vehicles: dict[str, VehicleState] = {}  # no telemetry here (the map page's vehicle table)

    @property
    def op(self) -> str:
        """Each team's operation, as the page's header says it."""
        ws = [self.watches[t.name] for t in self.scenario.teams if t.name in self.watches]
        return " · ".join(f"{w.team} {w.op}" for w in ws) or "waiting for the teams"

    @property
    def events(self) -> collections.deque[Event]:
        """The event log's last lines."""
        return self.log_.events

    def log(self, level: str, text: str) -> None:
        """Add a line to the event log."""
        self.log_.log(level, text)

    def agent_says(self, v: VehicleState) -> str:
        """What a vehicle's agent says, by its status as the bus carries it."""
        w = self.watches.get(v.mission.team)
        if w is None:
            return "no claim from its team yet"
        return w.collector.vehicle_status.get((v.mission.team, v.mission.vehicle), "no status")

    def map_geojson(self, operator: LatLon | None = None) -> dict[str, Any]:
        """Every team's plan, the estimates, the fix, the search area and the next team's site."""
        doc = operation_geojson(self.missions, self.estimate, operator=operator)
        site = self.next_site.shown()
        if site is not None:
            doc["features"] += site_features(site)
        return doc

    # --- lifetime ------------------------------------------------------------------------------------

    async def __aenter__(self) -> CommandPost:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        loop = asyncio.get_running_loop()
        for t in self.scenario.teams:
            self._tasks.append(loop.create_task(self._watch(t.name), name=f"command post: {t.name}"))
        self._tasks.append(loop.create_task(self._fuser(), name="command post: fusion"))
        self.log("info", f"command post up: {len(self.scenario.teams)} teams, broker {self.broker.url}")
        return self

    async def __aexit__(
        self, t: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None
    ) -> None:
        await cancel_and_wait(self._tasks)
        await self.next_site.close()
        self._stack.close()

    async def _watch(self, team: str) -> None:
        """Find the team's operation (its newest claim signed with its key), then collect it."""
        said = False
        while True:
            try:
                op, started = await find_operation(
                    self.broker, None, CLAIM_WAIT_S, team=team, key=self.keys[team]
                )
                break
            except TimeoutError:
                if not said:
                    self.log("warning", f"{team}: no ground station of this team claims an operation yet")
                    said = True
        scenario = team_scenario(self.scenario, team)
        store = self._stack.enter_context(Store(self.out_dir / f"{team}-{op}.db"))
        store.set_meta("operation_id", op)
        store.set_meta("operation_started_s", repr(started))
        remember(store, self.scenario, self.planned)  # ``replay`` reads it alone, or with the others
        col = Collector(
            scenario,
            store,
            self.broker,
            {team: self.planned[team]},
            op=op,
            started_s=started,
            keys={team: self.keys[team]},
            allow_unsigned=self.scenario.bus.allow_unsigned,
            clock=self.clocks.get(team, time.time),
            on_event=self.log,
            read_only=True,
            observer_session=self.session,
            follow_gnss=team not in self.clocks,
        )
        col.on_estimate = lambda _est: self._dirty.set()
        self.watches[team] = TeamWatch(team, op, started, store, col)
        self.log("info", f"{team}: collecting operation {op} (observing; {col.counts['resumed']} stored)")
        self._dirty.set()
        try:
            await col.run()
        except Exception as exc:  # its store failed: said loudly; the other teams go on
            self.log("error", f"{team}: the command post stopped collecting: {type(exc).__name__}: {exc}")
            raise

    async def _fuser(self) -> None:
        """Every team's reports, fused together whenever one team's changed (at most every FUSE_EVERY_S)."""
        while True:
            await self._dirty.wait()
            self._dirty.clear()
            reports = [r for w in list(self.watches.values()) for r in w.collector.reports]
            est = await asyncio.to_thread(fuse, self.scenario, reports, self.planned)
            self.estimate = est
            self.next_site.update(est)
            self.log_.changed()
            await asyncio.sleep(FUSE_EVERY_S)

    def counts(self) -> dict[str, dict[str, int]]:
        """Per team, its collector's counters (accepted, duplicate, rejected: …)."""
        return {w.team: dict(w.collector.counts) for w in self.watches.values()}
