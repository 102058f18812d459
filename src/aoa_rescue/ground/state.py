"""The operation's state that the service's parts share: the plan as flown so far, the vehicles, the
links' mission clients, the store, the event log. The service owns it; the in-flight decisions read it
and change the plan in it (``planned``, ``stop_range``, ``missions``) through the few methods here."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from aoa_rescue.bus.collector import Collector
from aoa_rescue.ground.decisions import Decision
from aoa_rescue.ground.events import EventLog
from aoa_rescue.ground.vehicles import VehicleState
from aoa_rescue.link.mission import MissionClient
from aoa_rescue.plan.missions.output import MissionSet
from aoa_rescue.plan.scenario import Scenario, TeamConfig
from aoa_rescue.store import Store

__all__ = ["OperationState"]


@dataclass
class OperationState:
    """What the service knows of its operation (module docstring). ``read_only``: an attached console,
    which decides nothing and commands nothing."""

    missions: MissionSet
    out_dir: Path
    events: EventLog
    read_only: bool
    vehicles: dict[str, VehicleState] = field(default_factory=dict)
    planned: dict[str, int] = field(default_factory=dict)  # team → stops planned (a decision changes it)
    stop_range: dict[str, int] = field(default_factory=dict)  # team → stops the missions have
    urls: dict[int, str] = field(default_factory=dict)  # sysid → the link the ground reaches it on
    clients: dict[str, MissionClient] = field(default_factory=dict)  # link → its mission client
    store: Store | None = None  # None: read only
    collector: Collector | None = None
    fly_without: frozenset[str] = frozenset()  # "team/vehicle" labels the operator lets fly unmeasured
    unmeasured: frozenset[str] = frozenset()  # … those of them that did fly without a measuring agent

    @classmethod
    def of(cls, missions: MissionSet, out_dir: Path, events: EventLog, read_only: bool) -> OperationState:
        """The state before the flight: every vehicle unheard, the plan's stops."""
        planned = {tp.team.name: tp.stops for tp in missions.plan.teams}
        return cls(
            missions,
            out_dir,
            events,
            read_only,
            vehicles={m.label: VehicleState(m) for _, m in missions.missions()},
            planned=planned,
            stop_range=dict(planned),
        )

    @property
    def scenario(self) -> Scenario:
        """The scenario being flown."""
        return self.missions.scenario

    def team(self, name: str) -> TeamConfig:
        """A team's configuration by name."""
        return next(t for t in self.scenario.teams if t.name == name)

    def cr_name(self, team: str) -> str:
        """The name of the team's central robot."""
        return self.team(team).center_vehicle.name

    def members(self, team: str) -> list[VehicleState]:
        """The team's vehicles' states."""
        return [v for v in self.vehicles.values() if v.mission.team == team]

    def cr(self, team: str) -> VehicleState | None:
        """The state of the team's central robot."""
        return next((v for v in self.members(team) if v.mission.vehicle == self.cr_name(team)), None)

    def explorers(self, team: str) -> list[VehicleState]:
        """The team's explorers' states."""
        return [v for v in self.members(team) if v.mission.vehicle != self.cr_name(team)]

    def client(self, v: VehicleState) -> MissionClient:
        """The mission client of the link the vehicle is on."""
        return self.clients[self.urls[v.mission.sysid]]

    def record(self, dec: Decision) -> None:
        """Keep a decision's inputs and outcome in the store, for ``replay``."""
        if self.store is not None:
            self.store.set_meta(dec.key, dec.to_json())

    def set_planned(self, team: str, stops: int) -> None:
        """The team's planned stops, kept in the store (replay and a resumed console use them)."""
        self.planned[team] = stops
        if self.store is not None:
            self.store.set_meta("planned_stops", json.dumps(self.planned, sort_keys=True))
