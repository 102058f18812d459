"""The operation on a map: one GeoJSON FeatureCollection (RFC 7946, ``[lon, lat]``) and its KML twin.

The web page draws exactly these features, and the console's ``x`` export, ``run`` and ``plan-mission``
write them, so a mapping tool shows what the coordinator saw. Kinds (``properties.kind``):

- ``center``: each team's CR point; ``stop``: each explorer stop, ``reached`` when the vehicle reported it;
- ``planned``: each vehicle's planned horizontal track; ``flown``: the positions it reported;
- ``geofence``: each team's fence circle; ``operator``: where the operator stands, when given;
- ``wedge``: a team's bearing ± 2 σ as a polygon from its centre, out to ``WEDGE_REACH`` × the distance to
  the fix (or ``DEFAULT_WEDGE_M`` before there is one);
- ``fix`` and ``ellipse``: the triangulated position and its 95 % error ellipse as a polygon.

Pure functions of their inputs (no I/O): the callers write the text.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from aoa_rescue.fusion.fix import Fix
from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.fusion.team import EstimateStatus, TeamEstimate
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.ground.regions import region_features
from aoa_rescue.plan.missions.maps import emitter_feature, features_kml, team_features
from aoa_rescue.plan.missions.output import MissionSet
from aoa_rescue.plan.scenario import LatLon

__all__ = [
    "DEFAULT_WEDGE_M",
    "WEDGE_REACH",
    "WEDGE_SIGMAS",
    "ellipse_ring",
    "features_kml",
    "operation_geojson",
    "wedge_ring",
]

WEDGE_SIGMAS = 2.0
WEDGE_REACH = 1.3
DEFAULT_WEDGE_M = 1000.0
ARC_VERTICES = 24
ELLIPSE_VERTICES = 72

Track = Sequence[tuple[float, float]]  # (lat_deg, lon_deg) samples in time order


def _ring(east_m: np.ndarray, north_m: np.ndarray, at: LatLon) -> list[list[float]]:
    lat, lon, _ = enu_to_geodetic(east_m, north_m, np.zeros_like(east_m), at.lat_deg, at.lon_deg)
    ring = [[float(o), float(a)] for a, o in zip(np.atleast_1d(lat), np.atleast_1d(lon), strict=True)]
    ring.append(ring[0])
    return ring


def wedge_ring(
    center: LatLon, bearing_deg: float, half_width_deg: float, length_m: float
) -> list[list[float]]:
    """A closed ``[lon, lat]`` ring: the centre, then an arc from bearing − half to bearing + half at
    ``length_m`` (bearings clockwise from true North). Counter-clockwise as RFC 7946 asks of outer rings."""
    half = min(abs(half_width_deg), 179.0)
    b = np.radians(np.linspace(bearing_deg + half, bearing_deg - half, ARC_VERTICES))
    east = np.concatenate([[0.0], length_m * np.sin(b)])
    north = np.concatenate([[0.0], length_m * np.cos(b)])
    return _ring(east, north, center)


def ellipse_ring(fix: Fix) -> list[list[float]]:
    """The fix's 95 % ellipse as a closed counter-clockwise ``[lon, lat]`` ring."""
    el = fix.ellipse
    t = np.linspace(0.0, 2.0 * math.pi, ELLIPSE_VERTICES, endpoint=False)
    a, b = el.semi_major_m * np.cos(t), el.semi_minor_m * np.sin(t)
    th = math.radians(el.major_bearing_deg)  # major axis, clockwise from North
    east = a * math.sin(th) - b * math.cos(th)
    north = a * math.cos(th) + b * math.sin(th)
    ring = _ring(east, north, LatLon(fix.lat_deg, fix.lon_deg))
    return ring if _signed_area(ring) > 0 else ring[::-1]


def _signed_area(ring: list[list[float]]) -> float:
    return 0.5 * sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in itertools.pairwise(ring))


def _feature(geometry: dict[str, Any], **properties: Any) -> dict[str, Any]:
    return {"type": "Feature", "geometry": geometry, "properties": properties}


def _distance_m(a: LatLon, b: LatLon) -> float:
    e, n, _ = geodetic_to_enu(b.lat_deg, b.lon_deg, 0.0, a.lat_deg, a.lon_deg)
    return math.hypot(float(e), float(n))


def _wedge(t: TeamEstimate, center: LatLon, fix: Fix | None, candidate: int = 0) -> dict[str, Any]:
    reach = (
        WEDGE_REACH * _distance_m(center, LatLon(fix.lat_deg, fix.lon_deg))
        if fix is not None
        else DEFAULT_WEDGE_M
    )
    half = WEDGE_SIGMAS * t.std_deg
    return _feature(
        {"type": "Polygon", "coordinates": [wedge_ring(center, t.bearing_deg, half, max(reach, 50.0))]},
        kind="wedge",
        team=t.team,
        bearing_deg=round(t.bearing_deg, 3),
        std_deg=round(t.std_deg, 4),
        half_width_deg=round(half, 4),
        stops_used=len(t.stops_used),
        ambiguous=t.ambiguous,
        candidate=candidate,  # 0: the best fit; 1: an ambiguous bearing's mirror, drawn alike
        warnings=list(t.warnings),
    )


def _fix_features(fix: Fix) -> list[dict[str, Any]]:
    el = fix.ellipse
    size = {
        "semi_major_m": round(el.semi_major_m, 2),
        "semi_minor_m": round(el.semi_minor_m, 2),
        "major_bearing_deg": round(el.major_bearing_deg, 1),
        "confidence": el.confidence,
    }
    return [
        _feature(
            {"type": "Point", "coordinates": [fix.lon_deg, fix.lat_deg]},
            kind="fix",
            method=fix.method,
            converged=fix.converged,
            warnings=list(fix.warnings),
            **size,
        ),
        _feature({"type": "Polygon", "coordinates": [ellipse_ring(fix)]}, kind="ellipse", **size),
    ]


def operation_geojson(
    ms: MissionSet,
    estimate: OperationEstimate | None = None,
    *,
    flown: Mapping[str, Track] | None = None,
    reached: Mapping[str, Sequence[int]] | None = None,
    operator: LatLon | None = None,
) -> dict[str, Any]:
    """Every team's plan, what was flown and reached (keyed by mission label), the estimates and the fix."""
    flown, reached = flown or {}, reached or {}
    feats: list[dict[str, Any]] = []
    fence = ms.scenario.safety.geofence_radius_m
    for tm in ms.teams:
        for f in team_features(tm, fence, None):
            p = f["properties"]
            if p["kind"] == "track":
                p["kind"] = "planned"
            if p["kind"] == "stop":
                m = next(m for m in tm.missions if m.vehicle == p["vehicle"])
                p["reached"] = m.stop_seqs()[p["stop"] - 1] in reached.get(m.label, ())
            feats.append(f)
        for m in tm.missions:
            pts = flown.get(m.label, ())
            if len(pts) >= 2:
                feats.append(
                    _feature(
                        {"type": "LineString", "coordinates": [[lon, lat] for lat, lon in pts]},
                        kind="flown",
                        team=tm.team.name,
                        vehicle=m.vehicle,
                        sysid=m.sysid,
                    )
                )
    fix = estimate.fix if estimate is not None else None
    centers = {tm.team.name: tm.team.center for tm in ms.teams}
    for t in estimate.teams if estimate is not None else ():
        if t.status is EstimateStatus.ESTIMATE and math.isfinite(t.std_deg):
            feats += [_wedge(c, centers[t.team], fix, i) for i, c in enumerate(t.candidates())]
    feats += region_features(ms.scenario, estimate)  # the search area for the people on foot
    if fix is not None:
        feats += _fix_features(fix)
    if operator is not None:
        feats.append(
            _feature({"type": "Point", "coordinates": [operator.lon_deg, operator.lat_deg]}, kind="operator")
        )
    em = ms.scenario.simulation.emitter
    if em is not None:
        feats.append(emitter_feature(em))
    return {"type": "FeatureCollection", "name": ms.scenario.name, "features": feats}
