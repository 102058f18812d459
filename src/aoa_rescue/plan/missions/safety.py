"""Safety validation of a scenario's missions before anything is written or uploaded.

Rules: the first item is a take-off; no position item above ``max_altitude_m``; every position (home
included) within ``geofence_radius_m`` of its team's CR, horizontally (the tracks are straight lines
between those points and a disc is convex, so the tracks stay inside too); every flight within
``endurance_s``; any two vehicles of the scenario at least ``min_separation_m`` apart at every moment of
the schedule, segments included (exact closest approach, see ``schedule``).

Item numbers in messages are as QGroundControl shows them: home is 0, the take-off is 1.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

from aoa_rescue.errors import SafetyError, SafetyViolation
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.plan.missions.builder import TeamMissions
from aoa_rescue.plan.missions.items import MavCmd, Mission
from aoa_rescue.plan.missions.schedule import Kinematics, Track, closest_approach, fly
from aoa_rescue.plan.scenario import SafetyConfig

__all__ = ["FlightCheck", "check", "fly_scenario", "validate"]


@dataclass(frozen=True)
class FlightCheck:
    """The tracks every rule was checked on, and the violations found (empty: safe)."""

    tracks: tuple[tuple[Mission, Track], ...]
    violations: tuple[SafetyViolation, ...]

    def track_of(self, mission: Mission) -> Track:
        """The track flown by one mission."""
        return next(t for m, t in self.tracks if m is mission)


def fly_scenario(teams: Sequence[TeamMissions]) -> tuple[tuple[Mission, Track], ...]:
    """Every mission's track in one frame, at the first team's CR."""
    ref = teams[0].team.center
    out = []
    for tm in teams:
        kin = Kinematics.of(tm.team)
        out += [(m, fly(m, kin, ref.lat_deg, ref.lon_deg)) for m in tm.missions]
    return tuple(out)


def _per_mission(tm: TeamMissions, m: Mission, track: Track, limits: SafetyConfig) -> list[SafetyViolation]:
    out: list[SafetyViolation] = []
    if not m.items or m.items[0].command != MavCmd.NAV_TAKEOFF:
        out.append(
            SafetyViolation(
                m.label,
                1,
                "first item must be a take-off",
                f"first item is command {m.items[0].command if m.items else 'none'}",
            )
        )
    c = tm.team.center
    lats = [m.home_lat_e7 / 1e7] + [it.lat_deg for it in m.items if it.has_position]
    lons = [m.home_lon_e7 / 1e7] + [it.lon_deg for it in m.items if it.has_position]
    numbers = [0] + [i + 1 for i, it in enumerate(m.items) if it.has_position]
    e, n, _ = geodetic_to_enu(lats, lons, [0.0] * len(lats), c.lat_deg, c.lon_deg)
    for num, ee, nn in zip(numbers, e, n, strict=True):
        r = math.hypot(float(ee), float(nn))
        if r > limits.geofence_radius_m:
            out.append(
                SafetyViolation(
                    m.label,
                    num,
                    f"geofence_radius_m = {limits.geofence_radius_m:g}",
                    f"{r:.1f} m from the team's CR",
                )
            )
    for i, it in enumerate(m.items):
        if it.has_position and it.alt_m > limits.max_altitude_m:
            out.append(
                SafetyViolation(
                    m.label, i + 1, f"max_altitude_m = {limits.max_altitude_m:g}", f"altitude {it.alt_m:g} m"
                )
            )
    if track.duration_s > limits.endurance_s:
        out.append(
            SafetyViolation(
                m.label,
                None,
                f"endurance_s = {limits.endurance_s:g}",
                f"flight takes {track.duration_s:.0f} s",
            )
        )
    return out


def check(teams: Sequence[TeamMissions], limits: SafetyConfig) -> FlightCheck:
    """Apply every rule; return the tracks and all violations (nothing raised)."""
    tracks = fly_scenario(teams)
    by_mission = {id(m): t for m, t in tracks}
    out: list[SafetyViolation] = []
    for tm in teams:
        for m in tm.missions:
            out += _per_mission(tm, m, by_mission[id(m)], limits)
    for (_, ta), (_, tb) in itertools.combinations(tracks, 2):
        ap = closest_approach(ta, tb)
        if ap.distance_m < limits.min_separation_m:
            out.append(
                SafetyViolation(
                    ta.label,
                    ap.item_a + 1,
                    f"min_separation_m = {limits.min_separation_m:g}",
                    f"{ap.distance_m:.2f} m from {tb.label} (its item {ap.item_b + 1}) at t = {ap.t_s:.1f} s",
                )
            )
    return FlightCheck(tracks, tuple(out))


def validate(teams: Sequence[TeamMissions], limits: SafetyConfig) -> FlightCheck:
    """:func:`check`, raising :class:`SafetyError` with every violation if there is any."""
    result = check(teams, limits)
    if result.violations:
        raise SafetyError(list(result.violations))
    return result
