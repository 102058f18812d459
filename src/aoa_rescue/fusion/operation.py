"""Fuse a whole operation: every team's bearing and, with two or more teams, the emitter's fix.

Each team first gets its own estimate (``team.estimate_stops``: the plane wave where it is unbiased over
the scenario's range span, else the spherical model with the range as a nuisance). With two or more teams
the bearings are crossed and the fix refined with the spherical model (``fix``), each team's covariance
built with the noise its data show; each team's bearing is then re-estimated with the range pinned by the
fix, and that is the bearing reported. A team within ``NEAR_FIELD_BASELINES`` baselines of the fix gets a
note.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, replace

import numpy as np

from aoa_rescue.fusion.fix import (
    BearingLine,
    Fix,
    SphericalTeam,
    refine_spherical,
    triangulate,
)
from aoa_rescue.fusion.team import (
    Z95,
    EstimateStatus,
    StopData,
    TeamEstimate,
    estimate_stops,
    interval_level,
    stacked,
    stop_data,
)
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.plan.scenario import Scenario, TeamConfig
from aoa_rescue.report import ToaReport
from aoa_rescue.science.nearfield import profile_bearing

__all__ = ["NEAR_FIELD_BASELINES", "OperationEstimate", "fuse", "fuse_stops"]

NEAR_FIELD_BASELINES = 20.0
FIX_RANGE_SIGMAS = 3.0  # a team's range, once there is a fix: the fix's ± this many σ along its line of sight


@dataclass(frozen=True)
class OperationEstimate:
    """Every team's estimate (bearing at the fix's range when there is a fix) and the fix."""

    teams: tuple[TeamEstimate, ...]
    plane_wave: tuple[TeamEstimate, ...]
    fix: Fix | None

    def team(self, name: str) -> TeamEstimate:
        """One team's estimate."""
        return next(t for t in self.teams if t.team == name)

    def to_json(self) -> dict[str, object]:
        """``teams`` and ``fix`` as ``aoa-rescue run --json`` prints them."""
        return {
            "teams": [t.to_json() for t in self.teams],
            "fix": None if self.fix is None else self.fix.to_json(),
        }


def _origin(team: TeamConfig, ref: TeamConfig) -> tuple[float, float]:
    e, n, _ = geodetic_to_enu(
        team.center.lat_deg, team.center.lon_deg, 0.0, ref.center.lat_deg, ref.center.lon_deg
    )
    return float(e), float(n)


def _local_angle(
    team: TeamConfig, ref: TeamConfig, cr_m: np.ndarray, range_m: float, phi_common: float
) -> float:
    """An angle in the common frame (ENU at the first team) → the same direction in the team's own frame
    (they differ by the meridians' convergence, ~0.004° per 400 m of longitude here)."""
    x = cr_m + range_m * np.array([math.cos(phi_common), math.sin(phi_common)])
    lat, lon, _ = enu_to_geodetic(x[0], x[1], 0.0, ref.center.lat_deg, ref.center.lon_deg)
    clat, clon, _ = enu_to_geodetic(cr_m[0], cr_m[1], 0.0, ref.center.lat_deg, ref.center.lon_deg)
    e, n, _ = geodetic_to_enu(lat, lon, 0.0, team.center.lat_deg, team.center.lon_deg)
    e0, n0, _ = geodetic_to_enu(clat, clon, 0.0, team.center.lat_deg, team.center.lon_deg)
    return math.atan2(float(n) - float(n0), float(e) - float(e0))


def _kept_out_if_ambiguous(e: TeamEstimate) -> TeamEstimate:
    """An ambiguous bearing never enters a fix as one line: it says so."""
    if e.status is not EstimateStatus.ESTIMATE or not e.ambiguous:
        return e
    return replace(e, warnings=(*e.warnings, "kept out of the fix until it is resolved"))


def fuse(
    scenario: Scenario, reports: Iterable[ToaReport], planned_stops: Mapping[str, int]
) -> OperationEstimate:
    """Estimate every team from the reports so far, and the fix when two or more teams have a bearing."""
    by_team: dict[str, list[ToaReport]] = {t.name: [] for t in scenario.teams}
    for r in reports:
        if r.team in by_team:
            by_team[r.team].append(r)
    ref = scenario.teams[0].center
    return fuse_stops(
        scenario,
        {t.name: stop_data(t, by_team[t.name]) for t in scenario.teams},
        lambda t: stop_data(t, by_team[t.name], ref),
        planned_stops,
    )


def fuse_stops(
    scenario: Scenario,
    local: Mapping[str, list[StopData]],
    common: Callable[[TeamConfig], list[StopData]],
    planned_stops: Mapping[str, int],
) -> OperationEstimate:
    """:func:`fuse` from each team's averaged stops: ``local`` in its own frame, ``common(team)`` in East/North/Up
    at the first team's centre (asked for only when there is a fix to make)."""
    plane = tuple(
        _kept_out_if_ambiguous(estimate_stops(t, local[t.name], planned_stops.get(t.name)))
        for t in scenario.teams
    )
    ready = [
        (t, e)
        for t, e in zip(scenario.teams, plane, strict=True)
        if e.status is EstimateStatus.ESTIMATE and not e.ambiguous  # two candidates are not one line
    ]
    if len(ready) < 2:
        return OperationEstimate(plane, plane, None)
    ref_team = scenario.teams[0]
    ref = ref_team.center
    lines = [BearingLine(t.name, _origin(t, ref_team), e.phi_rad, e.std_rad) for t, e in ready]
    honest = [
        replace(t, dtoa_sigma_m=e.noise_sigma_m) if math.isfinite(e.noise_sigma_m) else t for t, e in ready
    ]
    dof = min(e.noise_dof for _, e in ready)
    try:
        first = triangulate(lines, ref)
        sph = []
        for t in honest:
            data = common(t)
            _, y, C = stacked(t, data)
            sph.append(
                SphericalTeam(
                    t.name,
                    np.concatenate([d.er_enu_m for d in data]),
                    np.concatenate([d.cr_enu_m for d in data]),
                    y,
                    C,
                )
            )
        fix = refine_spherical(sph, first, ref, dof=dof)
    except np.linalg.LinAlgError:
        return OperationEstimate(plane, plane, None)
    out = list(plane)
    for (t, e), st in zip(ready, sph, strict=True):
        out[scenario.teams.index(t)] = _at_the_fix(t, ref_team, e, st, fix)
    return OperationEstimate(tuple(out), plane, fix)


def _at_the_fix(
    t: TeamConfig, ref_team: TeamConfig, e: TeamEstimate, st: SphericalTeam, fix: Fix
) -> TeamEstimate:
    """A team's bearing with the spherical model, its range pinned by the fix: the profile over the fix's
    range ± ``FIX_RANGE_SIGMAS`` σ (along the team's line of sight), at the one-parameter level."""
    c = st.cr_enu_m[:, :2].mean(axis=0)
    los = np.array([fix.east_m - c[0], fix.north_m - c[1]])
    rng_m = float(np.linalg.norm(los))
    sd_r = math.sqrt(float(los @ fix.cov_m2 @ los)) / rng_m
    span = t.range_span.narrowed(rng_m - FIX_RANGE_SIGMAS * sd_r, rng_m + FIX_RANGE_SIGMAS * sd_r)
    start = math.atan2(los[1], los[0])
    pb = profile_bearing(
        st.er_enu_m, st.cr_enu_m, st.dtoa_m, st.cov_m2, start, span, interval_level(e.noise_dof, 1)
    )
    phi = _local_angle(t, ref_team, c, rng_m, pb.centre_rad)
    baseline = float(np.max(np.linalg.norm(st.er_enu_m[:, :2] - st.cr_enu_m[:, :2], axis=1)))
    warn = [w for w in e.warnings if not w.startswith("range ")]  # the fix has told the range
    if rng_m < NEAR_FIELD_BASELINES * baseline:
        warn.append(
            f"the fix is {rng_m:.0f} m away, {rng_m / baseline:.1f} baselines: the spherical model at that "
            f"range is used"
        )
    return replace(
        e, phi_rad=phi, std_rad=pb.half_rad / Z95, estimator="ml+spherical-at-fix", warnings=tuple(warn)
    )
