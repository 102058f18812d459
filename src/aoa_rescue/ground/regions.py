"""The search area for the people on foot as map features: the regions holding 50 % and 95 % of where
the person is, from the teams' estimates (``science.region``), as GeoJSON polygons (the exports, the map
page) with their area."""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.geodesy import enu_to_geodetic
from aoa_rescue.ground.bearings import bearings_of, search_area_of, search_reference
from aoa_rescue.plan.scenario import LatLon, Scenario
from aoa_rescue.science.dispatch import Bearing, SearchArea
from aoa_rescue.science.region import LEVELS, Region, posterior

__all__ = ["region_features", "search_regions"]

MAX_VERTICES = 240  # per outline: a map page and a KML stay light


@functools.lru_cache(maxsize=32)
def _regions(bearings: tuple[Bearing, ...], area: SearchArea) -> tuple[Region, ...]:
    """The regions of these bearings (cached: the map page asks on every change, the estimate less often)."""
    try:
        p = posterior(bearings, area)
    except ValueError:  # no bearing, or bearings that cross nowhere in the search area: no region
        return ()
    return tuple(p.region(level) for level in LEVELS)


def search_regions(
    scenario: Scenario, estimate: OperationEstimate | None
) -> tuple[LatLon, tuple[Region, ...]]:
    """The East/North origin and the regions of the estimate's bearings (none without a bearing)."""
    ref = search_reference(scenario)
    if estimate is None:
        return ref, ()
    bearings, _ = bearings_of(scenario, estimate, ref)
    return ref, _regions(tuple(bearings), search_area_of(scenario, ref))


def _ring(lon: np.ndarray, lat: np.ndarray) -> list[list[float]]:
    """A closed, counter-clockwise (RFC 7946) ring at 7 decimals, at most ``MAX_VERTICES`` vertices and no
    vertex repeated in a row (mapping tools drop those)."""
    step = max(1, -(-len(lon) // MAX_VERTICES))
    pts: list[list[float]] = []
    for x, y in zip(lon[::step], lat[::step], strict=True):
        p = [round(float(x), 7), round(float(y), 7)]
        if not pts or p != pts[-1]:
            pts.append(p)
    if len(pts) > 1 and pts[0] == pts[-1]:
        pts.pop()
    twice_area = sum(a[0] * b[1] - b[0] * a[1] for a, b in zip(pts, pts[1:] + pts[:1], strict=True))
    if twice_area < 0:
        pts.reverse()
    return [*pts, pts[0]] if pts else pts


def region_features(scenario: Scenario, estimate: OperationEstimate | None) -> list[dict[str, Any]]:
    """One GeoJSON polygon per outline of each region, kind ``search_area``, with its level and area."""
    ref, regions = search_regions(scenario, estimate)
    feats = []
    for reg in regions:
        for ring in reg.rings:
            lat, lon, _ = enu_to_geodetic(
                ring[:, 0], ring[:, 1], np.zeros(len(ring)), ref.lat_deg, ref.lon_deg
            )
            coords = _ring(np.atleast_1d(lon), np.atleast_1d(lat))
            if len(coords) < 4:
                continue
            feats.append(
                {
                    "type": "Feature",
                    "geometry": {"type": "Polygon", "coordinates": [coords]},
                    "properties": {
                        "kind": "search_area",
                        "name": f"search area {reg.level:.0%}",
                        "level": reg.level,
                        "area_m2": round(reg.area_m2, 1),
                    },
                }
            )
    return feats
