"""The teams' estimates as ``science`` takes them: bearings from their sites and the search area, in
East/North metres about a reference point (``dispatch``, the search-area regions on the map and TAK)."""

from __future__ import annotations

import math

from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.plan.scenario import LatLon, Scenario
from aoa_rescue.science.dispatch import Bearing, SearchArea

__all__ = ["bearings_of", "search_area_of", "search_reference"]


def search_reference(scenario: Scenario) -> LatLon:
    """The East/North origin: the search area's centre, else the first team's."""
    return scenario.search.center or scenario.teams[0].center


def search_area_of(scenario: Scenario, ref: LatLon) -> SearchArea:
    """``[search]`` about ``ref`` (default: the first team's centre and reach)."""
    first = scenario.teams[0]
    s = scenario.search
    c = s.center or first.center
    e, n, _ = geodetic_to_enu(c.lat_deg, c.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
    polys = []
    for poly in s.no_go:
        pts = []
        for p in poly:
            pe, pn, _ = geodetic_to_enu(p.lat_deg, p.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
            pts.append((float(pe), float(pn)))
        polys.append(tuple(pts))
    return SearchArea(float(e), float(n), s.radius_m or first.range_max_m, tuple(polys))


def bearings_of(flown: Scenario, est: OperationEstimate, ref: LatLon) -> tuple[list[Bearing], list[str]]:
    """The teams' estimates as bearings from their sites; the names of those without one."""
    out, ignored = [], []
    for t in flown.teams:
        try:
            e = est.team(t.name)
        except StopIteration:
            ignored.append(t.name)
            continue
        if e.status.value != "estimate" or not math.isfinite(e.std_deg):
            ignored.append(t.name)
            continue
        se, sn, _ = geodetic_to_enu(t.center.lat_deg, t.center.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
        out.append(
            Bearing(
                float(se),
                float(sn),
                e.bearing_deg,
                e.std_deg,
                t.range_min_m,
                t.range_max_m,
                e.mirror_bearing_deg,
            )
        )
    return out, ignored
