"""Where the next team should set up, from the estimates so far (``aoa-rescue dispatch`` on a store, the
console and the map page live).

The teams' honest estimates (bearing, σ, the mirror of an ambiguous one) from their sites (each team's
centre, where its CR hovers) and the scenario's search area (``[search]``) go to
``science.dispatch.suggest``, in East/North metres about the search area's centre; the sites come back
as latitude/longitude, with the expected 95 % area of the fix once that team has measured, and are
written as GeoJSON, KML and a ``[[team]]`` fragment that ``plan-mission`` takes (its links to be edited).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from aoa_rescue.errors import AoaRescueError
from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.ground.bearings import bearings_of, search_area_of, search_reference
from aoa_rescue.plan.missions.maps import features_kml
from aoa_rescue.plan.planning import plan_team
from aoa_rescue.plan.scenario import LatLon, Scenario, TeamConfig
from aoa_rescue.science.dispatch import (
    Bearing,
    Pending,
    SearchArea,
    current_area_m2,
    posterior_samples,
    suggest,
)

__all__ = ["DispatchResult", "Suggestion", "site_features", "suggest_next", "write_dispatch"]


@dataclass(frozen=True)
class Suggestion:
    """One suggested site, in the order the teams should go."""

    rank: int
    lat_deg: float
    lon_deg: float
    expected_area_m2: float
    crossing_deg: float
    distance_m: float  # from the posterior's mean


@dataclass(frozen=True)
class Picture:
    """The suggestion in East/North metres about ``reference``: the posterior's samples, the bearings,
    the search area and the sites (for ``dispatch.png``)."""

    reference: LatLon
    samples_en_m: np.ndarray
    bearings: tuple[Bearing, ...]
    area: SearchArea
    sites_en_m: np.ndarray


@dataclass(frozen=True)
class DispatchResult:
    """The suggestion and what it rests on: the teams whose bearings count, those without one, the 95 %
    area now, and the team the next ones are like (its predicted σ)."""

    scenario: Scenario
    used: tuple[str, ...]
    ignored: tuple[str, ...]
    now_area_m2: float
    sites: tuple[Suggestion, ...]
    like: TeamConfig
    std_deg: float
    estimate_lat_lon: tuple[float, float]
    picture: Picture | None = None  # what the map of the suggestion draws
    counted_measuring: tuple[str, ...] = ()  # teams without a bearing yet counted as they will measure

    def to_json(self) -> dict[str, Any]:
        """``dispatch --json``."""
        return {
            "bearings_used": list(self.used),
            "teams_without_a_bearing": list(self.ignored),
            "counted_as_measuring": list(self.counted_measuring),
            "area_now_m2": round(self.now_area_m2, 1),
            "like_team": self.like.name,
            "predicted_std_deg": round(self.std_deg, 4),
            "estimate": {"lat_deg": self.estimate_lat_lon[0], "lon_deg": self.estimate_lat_lon[1]},
            "sites": [
                {
                    "rank": s.rank,
                    "lat_deg": round(s.lat_deg, 7),
                    "lon_deg": round(s.lon_deg, 7),
                    "expected_area_m2": round(s.expected_area_m2, 1),
                    "crossing_deg": round(s.crossing_deg, 1),
                    "distance_m": round(s.distance_m, 1),
                }
                for s in self.sites
            ],
        }


def suggest_next(
    scenario: Scenario,
    flown: Scenario,
    est: OperationEstimate,
    teams: int = 1,
    like: str | None = None,
    seed: int = 1,
    *,
    measuring: bool = False,
) -> DispatchResult | None:
    """The next ``teams`` sites from ``est`` (the teams of ``flown`` at their sites), the search area and
    the template team of ``scenario``; None without a bearing, AoaRescueError when no site is left.
    ``measuring``: the operation is under way, so a team of ``flown`` without a bearing yet is still
    measuring and counts as it will (its predicted σ); after it (a store read later) such a team made
    none, and does not count."""
    names = [t.name for t in scenario.teams]
    if like is not None and like not in names:
        raise AoaRescueError(f"--like {like!r}: not a team of the scenario ({', '.join(names)})")
    template = next(t for t in scenario.teams if t.name == (like or names[0]))
    ref = search_reference(scenario)
    area = search_area_of(scenario, ref)
    bearings, ignored = bearings_of(flown, est, ref)
    if not bearings:
        return None
    period_s = scenario.simulation.pulse_period_s
    std = plan_team(template, scenario.seed, period_s).predicted_std_deg
    pending = []
    for t in (t for t in flown.teams if measuring and t.name in ignored):
        e, n, _ = geodetic_to_enu(t.center.lat_deg, t.center.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
        sd = plan_team(t, scenario.seed, period_s).predicted_std_deg
        pending.append(Pending(float(e), float(n), sd, t.range_min_m, t.range_max_m))
    rng = np.random.default_rng(seed)
    try:
        sites = suggest(
            bearings, area, std, template.range_min_m, template.range_max_m, teams, rng, pending=pending
        )
        x = posterior_samples(bearings, area, 2000, np.random.default_rng(seed + 1))
    except ValueError as exc:
        raise AoaRescueError(f"dispatch: {exc}") from None
    mean = x.mean(axis=0)
    lat0, lon0, _ = enu_to_geodetic(float(mean[0]), float(mean[1]), 0.0, ref.lat_deg, ref.lon_deg)
    out = []
    for i, s in enumerate(sites, 1):
        lat, lon, _ = enu_to_geodetic(s.east_m, s.north_m, 0.0, ref.lat_deg, ref.lon_deg)
        out.append(Suggestion(i, float(lat), float(lon), s.expected_area_m2, s.crossing_deg, s.distance_m))
    return DispatchResult(
        scenario,
        tuple(b_name for b_name in (t.name for t in flown.teams) if b_name not in ignored),
        tuple(ignored),
        current_area_m2(bearings, x, area),
        tuple(out),
        template,
        std,
        (float(lat0), float(lon0)),
        Picture(ref, x, tuple(bearings), area, np.array([[s.east_m, s.north_m] for s in sites])),
        tuple(t.name for t in flown.teams if measuring and t.name in ignored),
    )


def site_features(r: DispatchResult) -> list[dict[str, Any]]:
    """The suggested sites as GeoJSON points, kind ``suggested_site`` (the exports, the map page)."""
    return [
        {
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [round(s.lon_deg, 7), round(s.lat_deg, 7)]},
            "properties": {
                "kind": "suggested_site",
                "name": f"next team {s.rank}",
                "rank": s.rank,
                "expected_area_m2": round(s.expected_area_m2, 1),
                "area_now_m2": round(r.now_area_m2, 1),
                "crossing_deg": round(s.crossing_deg, 1),
            },
        }
        for s in r.sites
    ]


def _geojson(r: DispatchResult) -> dict[str, Any]:
    feats = site_features(r)
    lat, lon = r.estimate_lat_lon
    feats.append(
        {
            "type": "Feature",
            "geometry": {"type": "Point", "coordinates": [lon, lat]},
            "properties": {"kind": "posterior_mean", "name": "where the bearings so far point (mean)"},
        }
    )
    return {"type": "FeatureCollection", "features": feats}


def _fragment(r: DispatchResult) -> str:
    """``[[team]]`` tables for the suggested sites, like the template team, with fresh system ids."""
    t = r.like
    next_id = max(v.sysid for _, v in r.scenario.all_vehicles()) + 1
    lines = [
        "# Suggested by `aoa-rescue dispatch`: one [[team]] per site, like team "
        f"{t.name!r}. Edit each vehicle's link before planning.",
    ]
    for s in r.sites:
        size = f"stops = {t.stops}" if t.stops is not None else f"target_std_deg = {t.target_std_deg}"
        lines += [
            "",
            "[[team]]",
            f'name = "next-{s.rank}"',
            f'formation = "{t.formation.value}"',
            size,
            f"radius_m = {t.radius_m}",
            f"step_m = {t.step_m}",
            f"dtoa_sigma_m = {t.dtoa_sigma_m}",
            f"altitude_m = {t.altitude_m}",
            f"hover_s = {t.hover_s}",
            f"center = {{ lat_deg = {s.lat_deg:.7f}, lon_deg = {s.lon_deg:.7f} }}",
            "vehicles = [",
        ]
        for v in t.vehicles:
            lines.append(f'  {{ role = "{v.role.value}", sysid = {next_id}, link = "{v.link}" }},')
            next_id += 1
        lines.append("]")
    return "\n".join(lines) + "\n"


def write_dispatch(r: DispatchResult, out_dir: Path) -> list[Path]:
    """``dispatch.geojson``, ``dispatch.kml``, ``dispatch-teams.toml`` and the map ``dispatch.png``."""
    import json

    out_dir.mkdir(parents=True, exist_ok=True)
    doc = _geojson(r)
    paths = [out_dir / "dispatch.geojson", out_dir / "dispatch.kml", out_dir / "dispatch-teams.toml"]
    paths[0].write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    paths[1].write_text(features_kml(doc), encoding="utf-8")
    paths[2].write_text(_fragment(r), encoding="utf-8")
    if r.picture is not None:
        paths.append(out_dir / "dispatch.png")
        _plot(r, r.picture, paths[-1])
    return paths


def _plot(r: DispatchResult, p: Picture, path: Path) -> None:
    """The map: where the bearings so far put the person (samples), each team's site and bearing, the
    search area, and the suggested sites numbered with their expected 95 % area."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    a = p.area
    t = np.linspace(0.0, 2.0 * math.pi, 200)
    ax.plot(a.east_m + a.radius_m * np.sin(t), a.north_m + a.radius_m * np.cos(t), color="#888", lw=1)
    for poly in a.no_go:
        q = np.array([*poly, poly[0]])
        ax.fill(q[:, 0], q[:, 1], color="#d33", alpha=0.25, label="no-go")
    ax.scatter(
        p.samples_en_m[:, 0],
        p.samples_en_m[:, 1],
        s=1,
        color="#1f6fd1",
        alpha=0.3,
        label="where the person may be",
    )
    for b in p.bearings:
        for deg in (b.bearing_deg, *(() if b.mirror_deg is None else (b.mirror_deg,))):
            ax.plot(
                [b.east_m, b.east_m + b.range_max_m * math.sin(math.radians(deg))],
                [b.north_m, b.north_m + b.range_max_m * math.cos(math.radians(deg))],
                color="#1f6fd1", lw=0.8,
            )  # fmt: skip
        ax.plot(b.east_m, b.north_m, "s", color="k")
    for s, (e, n) in zip(r.sites, p.sites_en_m, strict=True):
        ax.plot(e, n, "*", color="#e80", ms=14)
        ax.annotate(
            f"{s.rank}: {s.expected_area_m2:.0f} m²", (e, n), textcoords="offset points", xytext=(6, 6)
        )
    ax.set_aspect("equal")
    ax.set_xlabel("East (m)")
    ax.set_ylabel("North (m)")
    ax.set_title(
        f"next team sites (★, expected 95 % area after), bearings from {', '.join(r.used)}", fontsize=9
    )
    ax.legend(loc="lower right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
