"""Team plan → one MAVLink mission per vehicle (dialect-independent items; numbering is in ``items``).

Each vehicle takes off vertically from the ground point beneath its first position (the CR under its
hover point, each ER under its first stop), so every vehicle reaches its first stop at the same moment
time after a common start. The ERs then fly their stops with the team's hold (param1: the hover time,
in whole seconds, rounded up, when any vehicle of the team is an ArduPilot, which keeps only whole
seconds) and acceptance radius (param2), at the team speed set by one ``DO_CHANGE_SPEED``; the steps of
all ERs of a formation have the same length, so they stay synchronous stop by stop.

The CR holds one waypoint over its point. Its measurements are needed until the last explorer stop is
done, however long the legs take in the air, so the ground station ends the CR's hold (MISSION_SET_CURRENT
to its RTL) once every explorer of the team has completed its last stop. The hold written into the
mission is only the bound that brings the CR home if the link to the ground is lost:
``CR_HOLD_FACTOR`` × the predicted measuring span (S-curve legs, ``missions.kinematics``) + one hold,
and the endurance and separation checks fly that worst case.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from aoa_rescue.geodesy import enu_to_geodetic
from aoa_rescue.plan.missions.items import Frame, MavCmd, Mission, MissionItem, e7
from aoa_rescue.plan.missions.kinematics import Kinematics, leg_time_s
from aoa_rescue.plan.planning import ScenarioPlan, TeamPlan
from aoa_rescue.plan.scenario import Autopilot, TeamConfig, VehicleConfig

__all__ = [
    "CR_HOLD_FACTOR",
    "TeamMissions",
    "build_scenario_missions",
    "build_team_missions",
    "center_mission",
    "cr_hold_bound_s",
    "explorer_mission",
    "hold_s",
    "measuring_span_s",
]

CR_HOLD_FACTOR = 2.0  # the CR's hold bound, in predicted measuring spans (the ground ends it earlier)


@dataclass(frozen=True)
class TeamMissions:
    """The missions of one team's vehicles: the CR's first, then each ER's in team order."""

    plan: TeamPlan
    missions: tuple[Mission, ...]

    @property
    def team(self) -> TeamConfig:
        """The team's configuration."""
        return self.plan.team


def hold_s(team: TeamConfig) -> float:
    """The hold each explorer flies at a stop: the hover time, rounded up to whole seconds when any
    vehicle of the team is an ArduPilot (AP_Mission keeps a waypoint's hold as whole seconds)."""
    if any(v.autopilot is Autopilot.ARDUPILOT for v in team.vehicles):
        return float(math.ceil(team.hover_s - 1e-9))
    return team.hover_s


def measuring_span_s(team: TeamConfig, stops: int) -> float:
    """Time from an ER's arrival at stop 0 to its departure from stop K − 1: K holds and K − 1 legs
    (S-curve legs with settling, as the schedule flies them). Leg k is the chord from radius L_k to
    L_(k+1) = L_k + d turned by 90°, which the opposed design flies and no design of this schedule
    exceeds but a re-plan's turn beyond 90° (a radial step is shorter)."""
    kin = Kinematics.of(team)
    radii = team.radius_m + team.step_m * np.arange(stops)
    legs = np.hypot(radii[:-1], radii[1:])
    return stops * hold_s(team) + sum(leg_time_s(float(x), 0.0, kin) for x in legs)


def cr_hold_bound_s(team: TeamConfig, stops: int) -> float:
    """The CR's hold as written into its mission: the bound if the ground never ends it (whole seconds)."""
    return float(math.ceil(CR_HOLD_FACTOR * measuring_span_s(team, stops) + hold_s(team)))


def _takeoff(lat_e7: int, lon_e7: int, alt_m: float) -> MissionItem:
    # param1 pitch (ignored by copters), param4 yaw NaN = keep heading.
    return MissionItem(
        MavCmd.NAV_TAKEOFF, Frame.GLOBAL_RELATIVE_ALT, 0.0, 0.0, 0.0, math.nan, lat_e7, lon_e7, alt_m
    )


def _hover(lat_e7: int, lon_e7: int, alt_m: float, hold_s: float, acceptance_m: float) -> MissionItem:
    # param3 pass radius 0 = stop at the point; param4 yaw NaN = keep heading.
    return MissionItem(
        MavCmd.NAV_WAYPOINT,
        Frame.GLOBAL_RELATIVE_ALT,
        hold_s,
        acceptance_m,
        0.0,
        math.nan,
        lat_e7,
        lon_e7,
        alt_m,
    )


def _speed(speed_m_s: float) -> MissionItem:
    # param1 1 = ground speed, param3 −1 = throttle unchanged.
    return MissionItem(MavCmd.DO_CHANGE_SPEED, Frame.MISSION, 1.0, speed_m_s, -1.0, 0.0)


def _rtl() -> MissionItem:
    return MissionItem(MavCmd.NAV_RETURN_TO_LAUNCH, Frame.MISSION)


def _mission(
    team: TeamConfig,
    vehicle: VehicleConfig,
    points_e7: list[tuple[int, int]],
    hold_s: list[float],
    speed: bool,
) -> Mission:
    lat0, lon0 = points_e7[0]
    items = [_takeoff(lat0, lon0, team.altitude_m)]
    if speed:
        items.append(_speed(team.speed_m_s))
    first_stop = len(items)
    items += [
        _hover(la, lo, team.altitude_m, h, team.acceptance_radius_m)
        for (la, lo), h in zip(points_e7, hold_s, strict=True)
    ]
    stop_items = tuple(range(first_stop, first_stop + len(points_e7)))
    items.append(_rtl())
    return Mission(
        team.name, vehicle.name, vehicle.sysid, vehicle.autopilot, lat0, lon0, tuple(items), stop_items
    )


def _to_e7(team: TeamConfig, east_m: np.ndarray, north_m: np.ndarray) -> list[tuple[int, int]]:
    lat, lon, _ = enu_to_geodetic(
        east_m, north_m, np.zeros_like(east_m), team.center.lat_deg, team.center.lon_deg
    )
    return [(e7(float(a)), e7(float(o))) for a, o in zip(lat, lon, strict=True)]


def explorer_mission(team: TeamConfig, vehicle: VehicleConfig, points_e7: list[tuple[int, int]]) -> Mission:
    """An explorer's mission through ``points_e7`` (one hover each, the team's hold): the plan's, or a
    re-plan's in flight (the stops flown so far, then the new ones)."""
    return _mission(team, vehicle, points_e7, [hold_s(team)] * len(points_e7), speed=True)


def center_mission(team: TeamConfig, stops: int) -> Mission:
    """The CR's mission: one hover over its point, held for the bound of ``stops`` explorer stops."""
    point = (e7(team.center.lat_deg), e7(team.center.lon_deg))
    return _mission(team, team.center_vehicle, [point], [cr_hold_bound_s(team, stops)], speed=False)


def build_team_missions(plan: TeamPlan) -> TeamMissions:
    """The CR's and every ER's mission for one team plan."""
    team = plan.team
    missions = [center_mission(team, plan.stops)]
    for m, er in enumerate(team.explorers):
        pts = _to_e7(team, plan.stops_en_m[:, m, 0], plan.stops_en_m[:, m, 1])
        missions.append(explorer_mission(team, er, pts))
    return TeamMissions(plan, tuple(missions))


def build_scenario_missions(plan: ScenarioPlan) -> tuple[TeamMissions, ...]:
    """Every team's missions."""
    return tuple(build_team_missions(t) for t in plan.teams)
