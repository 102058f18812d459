"""What the ground station's front ends (console, map page, ``run``'s printout) read of it: the state,
the event log and the estimate, without reaching into its parts. :class:`~aoa_rescue.ground.service.Ground`
is one; the attributes below are its parts."""

from __future__ import annotations

import collections
from collections.abc import Callable
from typing import Any

from aoa_rescue.bus.collector import Collector
from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.ground.commands import Commands
from aoa_rescue.ground.dispatch import site_features
from aoa_rescue.ground.events import Event, EventLog
from aoa_rescue.ground.mapping import operation_geojson
from aoa_rescue.ground.next_site import NextSite
from aoa_rescue.ground.progress import TeamProgress
from aoa_rescue.ground.state import OperationState
from aoa_rescue.ground.vehicles import VehicleState
from aoa_rescue.plan.missions.output import MissionSet
from aoa_rescue.plan.scenario import LatLon

__all__ = ["GroundView"]


class GroundView:
    """The read side of the ground station (module docstring)."""

    state: OperationState
    log_: EventLog
    commands: Commands
    progress: TeamProgress
    next_site: NextSite

    @property
    def missions(self) -> MissionSet:
        """The missions as flown so far."""
        return self.state.missions

    @property
    def vehicles(self) -> dict[str, VehicleState]:
        """Each vehicle's state, by label."""
        return self.state.vehicles

    @property
    def planned(self) -> dict[str, int]:
        """Stops planned per team (a decision changes it)."""
        return self.state.planned

    @property
    def collector(self) -> Collector | None:
        """The collector (None before the start)."""
        return self.state.collector

    @property
    def events(self) -> collections.deque[Event]:
        """The event log's last lines."""
        return self.log_.events

    @property
    def event_count(self) -> int:
        """Lines logged so far."""
        return self.log_.count

    @property
    def on_change(self) -> Callable[[], None] | None:
        """Called whenever something the front ends show has changed."""
        return self.log_.on_change

    @on_change.setter
    def on_change(self, hook: Callable[[], None] | None) -> None:
        self.log_.on_change = hook

    def log(self, level: str, text: str, *, decision: bool = False) -> None:
        """Add a line to the event log (``decision``: a re-plan or termination, which ``run`` prints)."""
        self.log_.log(level, text, decision=decision)

    @property
    def estimate(self) -> OperationEstimate | None:
        """The collector's latest estimate."""
        return None if self.collector is None else self.collector.estimate

    def agent_says(self, v: VehicleState) -> str:
        """What the vehicle's onboard agent says of its measuring ("ok", or why not: ``commands``)."""
        return self.commands.agent_says(v)

    def sigma_by_stop(self, team: str) -> list[float | None]:
        """The team's σ from its first k stops, k = 1…K (``progress``)."""
        return self.progress.sigma_by_stop(team)

    def pulses_heard(self, team: str) -> list[int]:
        """Pulses heard at each stop with data so far (``progress``)."""
        return self.progress.pulses_heard(team)

    def map_geojson(self, operator: LatLon | None = None) -> dict[str, Any]:
        """The operation as GeoJSON (``mapping``): plan, stops reached, flown tracks, wedges, the fix, the
        search area and the next team's suggested site (while shown)."""
        doc = operation_geojson(
            self.missions,
            self.estimate,
            flown={v.label: v.track for v in self.vehicles.values()},
            reached={v.label: v.reached for v in self.vehicles.values()},
            operator=operator,
        )
        site = self.next_site.shown()
        if site is not None:
            doc["features"] += site_features(site)
        return doc
