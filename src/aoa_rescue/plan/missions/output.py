"""Scenario → validated mission set → files on disk, with one summary row per vehicle."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from aoa_rescue.errors import AoaRescueError
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.plan.missions.builder import TeamMissions, build_scenario_missions
from aoa_rescue.plan.missions.formats import plan_json, write_plan, write_waypoints
from aoa_rescue.plan.missions.items import Mission
from aoa_rescue.plan.missions.maps import emitter_feature, features_kml, team_features, team_geojson, team_kml
from aoa_rescue.plan.missions.plot import plot_team
from aoa_rescue.plan.missions.safety import FlightCheck, validate
from aoa_rescue.plan.planning import ScenarioPlan, plan_scenario
from aoa_rescue.plan.scenario import Role, Scenario

__all__ = ["MissionSet", "VehicleSummary", "prepare", "write_mission_set"]


@dataclass(frozen=True)
class VehicleSummary:
    """One row of the plan-mission summary."""

    team: str
    vehicle: str
    role: str
    sysid: int
    items: int
    path_m: float
    flight_s: float
    files: tuple[str, ...]


@dataclass(frozen=True)
class MissionSet:
    """Everything ``plan-mission`` produces before writing: the plan, the missions and their safety check."""

    scenario: Scenario
    plan: ScenarioPlan
    teams: tuple[TeamMissions, ...]
    check: FlightCheck

    def missions(self) -> list[tuple[TeamMissions, Mission]]:
        """Every (team, mission) pair in scenario order."""
        return [(tm, m) for tm in self.teams for m in tm.missions]


def prepare(scenario: Scenario) -> MissionSet:
    """Design, build and validate; raises :class:`~aoa_rescue.errors.SafetyError` on any violation."""
    plan = plan_scenario(scenario)
    teams = build_scenario_missions(plan)
    return MissionSet(scenario, plan, teams, validate(teams, scenario.safety))


def vehicle_files(m: Mission) -> tuple[str, str]:
    """The per-vehicle file names."""
    stem = f"{m.team}-{m.vehicle}"
    return f"{stem}.plan", f"{stem}.waypoints"


def _emitter_en(ms: MissionSet, tm: TeamMissions) -> tuple[float, float] | None:
    em = ms.scenario.simulation.emitter
    if em is None:
        return None
    e, n, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, tm.team.center.lat_deg, tm.team.center.lon_deg)
    return float(e), float(n)


def write_mission_set(ms: MissionSet, out_dir: Path) -> list[VehicleSummary]:
    """Write every file of the set into ``out_dir`` (created); return the summary rows. A directory that
    cannot be written (a full disk, read-only) is one :class:`AoaRescueError` naming it."""
    try:
        return _write_files(ms, out_dir)
    except OSError as exc:
        raise AoaRescueError(f"{out_dir}: cannot write the mission files ({exc.strerror or exc})") from None


def _write_files(ms: MissionSet, out_dir: Path) -> list[VehicleSummary]:
    out_dir.mkdir(parents=True, exist_ok=True)
    safety = ms.scenario.safety
    emitter = ms.scenario.simulation.emitter
    rows = []
    every = [f for tm in ms.teams for f in team_features(tm, safety.geofence_radius_m, None)]
    if emitter is not None:
        every.append(emitter_feature(emitter))
    whole = {"type": "FeatureCollection", "name": ms.scenario.name, "features": every}
    (out_dir / "operation.geojson").write_text(json.dumps(whole, indent=1) + "\n", encoding="utf-8")
    (out_dir / "operation.kml").write_text(features_kml(whole), encoding="utf-8")
    for tm in ms.teams:
        c = tm.team.center
        (out_dir / f"{tm.team.name}.geojson").write_text(
            json.dumps(team_geojson(tm, safety.geofence_radius_m, emitter), indent=1) + "\n", encoding="utf-8"
        )
        (out_dir / f"{tm.team.name}.kml").write_text(
            team_kml(tm, safety.geofence_radius_m, emitter), encoding="utf-8"
        )
        plot_team(out_dir / f"{tm.team.name}.png", tm.plan, _emitter_en(ms, tm))
        for m in tm.missions:
            plan_name, wp_name = vehicle_files(m)
            write_plan(
                out_dir / plan_name,
                plan_json(m, safety.geofence_radius_m, c.lat_deg, c.lon_deg, tm.team.speed_m_s),
            )
            write_waypoints(out_dir / wp_name, m)
            track = ms.check.track_of(m)
            role = next(v.role for v in tm.team.vehicles if v.name == m.vehicle)
            rows.append(
                VehicleSummary(
                    tm.team.name,
                    m.vehicle,
                    "center" if role is Role.CENTER else "explorer",
                    m.sysid,
                    len(m.items),
                    round(track.path_m, 2),
                    round(track.duration_s, 1),
                    (plan_name, wp_name),
                )
            )
    return rows
