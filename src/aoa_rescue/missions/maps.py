"""Per-team maps of stops and tracks: GeoJSON (RFC 7946, positions are ``[lon, lat]``) and KML 2.2.

Each team's file holds its CR, every stop of every explorer (numbered from 1, as the operator counts),
each vehicle's horizontal track (home → stops → home), the geofence circle, and the simulated emitter
when the scenario has one.
"""

from __future__ import annotations

import math
from typing import Any
from xml.sax.saxutils import escape

import numpy as np

from ..geodesy import enu_to_geodetic
from ..scenario import LatLon, Role
from .builder import TeamMissions
from .items import MavCmd, Mission

__all__ = ["team_geojson", "team_kml"]

FENCE_VERTICES = 72


def _lonlat(lat_e7: int, lon_e7: int) -> list[float]:
    return [lon_e7 / 1e7, lat_e7 / 1e7]


def _track(m: Mission) -> list[list[float]]:
    pts = [_lonlat(m.home_lat_e7, m.home_lon_e7)]
    pts += [_lonlat(it.lat_e7, it.lon_e7) for it in m.items if it.command == MavCmd.NAV_WAYPOINT]
    if any(it.command == MavCmd.NAV_RETURN_TO_LAUNCH for it in m.items):
        pts.append(pts[0])
    return pts


def _fence(center: LatLon, radius_m: float) -> list[list[float]]:
    a = np.linspace(0.0, 2.0 * math.pi, FENCE_VERTICES + 1)
    lat, lon, _ = enu_to_geodetic(
        radius_m * np.cos(a), radius_m * np.sin(a), np.zeros_like(a), center.lat_deg, center.lon_deg
    )
    ring = [[float(o), float(la)] for la, o in zip(lat, lon, strict=True)]
    ring[-1] = ring[0]  # closed exactly; counter-clockwise, as RFC 7946 wants for an exterior ring
    return ring


def _feature(geometry: dict[str, Any], **properties: Any) -> dict[str, Any]:
    return {"type": "Feature", "geometry": geometry, "properties": properties}


def _features(tm: TeamMissions, fence_radius_m: float, emitter: LatLon | None) -> list[dict[str, Any]]:
    team = tm.team
    feats = [
        _feature(
            {"type": "Point", "coordinates": [team.center.lon_deg, team.center.lat_deg]},
            kind="center",
            team=team.name,
            vehicle=team.center_vehicle.name,
            predicted_std_deg=round(tm.plan.predicted_std_deg, 4),
        )
    ]
    for m in tm.missions:
        role = next(v.role for v in team.vehicles if v.name == m.vehicle)
        if role is Role.EXPLORER:
            for k, idx in enumerate(m.stop_items):
                it = m.items[idx]
                feats.append(
                    _feature(
                        {"type": "Point", "coordinates": _lonlat(it.lat_e7, it.lon_e7)},
                        kind="stop",
                        team=team.name,
                        vehicle=m.vehicle,
                        stop=k + 1,
                        alt_m=it.alt_m,
                        hold_s=it.param1,
                    )
                )
        feats.append(
            _feature(
                {"type": "LineString", "coordinates": _track(m)},
                kind="track",
                team=team.name,
                vehicle=m.vehicle,
                sysid=m.sysid,
            )
        )
    feats.append(
        _feature(
            {"type": "Polygon", "coordinates": [_fence(team.center, fence_radius_m)]},
            kind="geofence",
            team=team.name,
            radius_m=fence_radius_m,
        )
    )
    if emitter is not None:
        feats.append(
            _feature(
                {"type": "Point", "coordinates": [emitter.lon_deg, emitter.lat_deg]},
                kind="emitter",
                simulated=True,
            )
        )
    return feats


def team_geojson(tm: TeamMissions, fence_radius_m: float, emitter: LatLon | None) -> dict[str, Any]:
    """The team's GeoJSON FeatureCollection."""
    return {"type": "FeatureCollection", "features": _features(tm, fence_radius_m, emitter)}


def _kml_coords(coords: list[list[float]], alt_m: float) -> str:
    return " ".join(f"{lon:.7f},{lat:.7f},{alt_m:g}" for lon, lat in coords)


def team_kml(tm: TeamMissions, fence_radius_m: float, emitter: LatLon | None) -> str:
    """The same features as KML placemarks (altitudes relative to ground)."""
    alt = tm.team.altitude_m
    marks = []
    for f in _features(tm, fence_radius_m, emitter):
        p, g = f["properties"], f["geometry"]
        name = {
            "center": f"{p.get('vehicle')} (CR)",
            "stop": f"{p.get('vehicle')} stop {p.get('stop')}",
            "track": f"{p.get('vehicle')} track",
            "geofence": "geofence",
            "emitter": "emitter (simulated)",
        }[p["kind"]]
        rel = "<altitudeMode>relativeToGround</altitudeMode>"
        if g["type"] == "Point":
            body = f"<Point>{rel}<coordinates>{_kml_coords([g['coordinates']], alt)}</coordinates></Point>"
        elif g["type"] == "LineString":
            body = f"<LineString>{rel}<coordinates>{_kml_coords(g['coordinates'], alt)}</coordinates></LineString>"
        else:
            body = (
                "<Polygon><outerBoundaryIs><LinearRing><coordinates>"
                f"{_kml_coords(g['coordinates'][0], 0.0)}</coordinates></LinearRing></outerBoundaryIs></Polygon>"
            )
        marks.append(f"  <Placemark><name>{escape(name)}</name>{body}</Placemark>")
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n<kml xmlns="http://www.opengis.net/kml/2.2">\n<Document>\n'
        f"  <name>{escape(tm.team.name)}</name>\n" + "\n".join(marks) + "\n</Document>\n</kml>\n"
    )
