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

from aoa_rescue.geodesy import enu_to_geodetic
from aoa_rescue.plan.missions.builder import TeamMissions
from aoa_rescue.plan.missions.items import MavCmd, Mission
from aoa_rescue.plan.scenario import LatLon, Role

__all__ = ["emitter_feature", "features_kml", "team_features", "team_geojson", "team_kml"]

FENCE_VERTICES = 72


def _lonlat(lat_e7: int, lon_e7: int) -> list[float]:
    return [lon_e7 / 1e7, lat_e7 / 1e7]


def _track(m: Mission) -> list[list[float]]:
    pts = [_lonlat(m.home_lat_e7, m.home_lon_e7)]
    pts += [_lonlat(it.lat_e7, it.lon_e7) for it in m.items if it.command == MavCmd.NAV_WAYPOINT]
    if any(it.command == MavCmd.NAV_RETURN_TO_LAUNCH for it in m.items):
        pts.append(pts[0])
    # one point per place: an explorer takes off at its first stop, and a CR goes only up and down
    return [p for i, p in enumerate(pts) if i == 0 or p != pts[i - 1]]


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


def team_features(tm: TeamMissions, fence_radius_m: float, emitter: LatLon | None) -> list[dict[str, Any]]:
    """The team's CR, explorer stops, tracks, geofence and (simulated) emitter as GeoJSON features."""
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
        track = _track(m)
        if len(track) < 2:  # a CR's track is a point: it is already drawn as the centre
            continue
        feats.append(
            _feature(
                {"type": "LineString", "coordinates": track},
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
        feats.append(emitter_feature(emitter))
    return feats


def emitter_feature(emitter: LatLon) -> dict[str, Any]:
    """The simulated emitter (only simulations know where it is)."""
    return _feature(
        {"type": "Point", "coordinates": [emitter.lon_deg, emitter.lat_deg]}, kind="emitter", simulated=True
    )


def team_geojson(tm: TeamMissions, fence_radius_m: float, emitter: LatLon | None) -> dict[str, Any]:
    """The team's GeoJSON FeatureCollection."""
    return {"type": "FeatureCollection", "features": team_features(tm, fence_radius_m, emitter)}


_STYLES = {  # KML colours are aabbggrr: line, fill
    "wedge": ("ff00a5ff", "5500a5ff"),
    "ellipse": ("ff0000ff", "400000ff"),
    "geofence": ("ff888888", "00000000"),
    "planned": ("ffff9900", "00000000"),
    "track": ("ffff9900", "00000000"),
    "flown": ("ff00cc00", "00000000"),
    "search_area": ("ff22aa22", "3322aa22"),
}


def _name(p: dict[str, Any]) -> str:
    kind, who = p["kind"], f"{p.get('team', '')}/{p.get('vehicle', '')}"
    if kind == "wedge":
        return f"{p['team']} bearing {p['bearing_deg']:.2f}° ± {p['half_width_deg']:.2f}° (2σ)"
    if kind == "fix":
        return f"fix (95 % {p['semi_major_m']:.1f} × {p['semi_minor_m']:.1f} m)"
    names = {
        "center": f"{who} (CR)",
        "stop": f"{who} stop {p.get('stop')}" + (" reached" if p.get("reached") else ""),
        "track": f"{who} track",
        "planned": f"{who} planned",
        "flown": f"{who} flown",
        "geofence": f"{p.get('team')} geofence",
        "ellipse": "fix 95 % ellipse",
        "operator": "operator",
        "emitter": "emitter (simulated)",
        "search_area": f"search area {p.get('level', 0):.0%} ({p.get('area_m2', 0):.0f} m²)",
    }
    return names.get(kind, str(kind))


def _kml_coords(coords: list[list[float]], alt_m: float) -> str:
    return " ".join(f"{c[0]:.7f},{c[1]:.7f},{alt_m:g}" for c in coords)


def _geometry_kml(g: dict[str, Any], alt_m: float) -> str:
    rel = "<altitudeMode>relativeToGround</altitudeMode>" if alt_m else ""
    if g["type"] == "Point":
        return f"<Point>{rel}<coordinates>{_kml_coords([g['coordinates']], alt_m)}</coordinates></Point>"
    if g["type"] == "LineString":
        return (
            f"<LineString>{rel}<coordinates>{_kml_coords(g['coordinates'], alt_m)}</coordinates></LineString>"
        )
    return (
        "<Polygon><outerBoundaryIs><LinearRing><coordinates>"
        f"{_kml_coords(g['coordinates'][0], 0.0)}</coordinates></LinearRing></outerBoundaryIs></Polygon>"
    )


def features_kml(doc: dict[str, Any], alt_m: float = 0.0) -> str:
    """A GeoJSON FeatureCollection as KML 2.2: one placemark per feature, named and styled by its kind.

    Points and lines are at ``alt_m`` above ground when given (the team's flight altitude), else clamped
    to the ground; polygons are always on the ground."""
    styles = "".join(
        f'  <Style id="{k}"><LineStyle><color>{line}</color><width>2</width></LineStyle>'
        f"<PolyStyle><color>{fill}</color></PolyStyle></Style>\n"
        for k, (line, fill) in _STYLES.items()
    )
    marks = []
    for f in doc["features"]:
        p = f["properties"]
        style = f"<styleUrl>#{p['kind']}</styleUrl>" if p["kind"] in _STYLES else ""
        body = _geometry_kml(f["geometry"], alt_m)
        marks.append(f"  <Placemark><name>{escape(_name(p))}</name>{style}{body}</Placemark>")
    return (
        '<?xml version="1.0" encoding="UTF-8"?>\n<kml xmlns="http://www.opengis.net/kml/2.2">\n<Document>\n'
        f"  <name>{escape(str(doc.get('name', 'aoa-rescue')))}</name>\n"
        + styles
        + "\n".join(marks)
        + "\n</Document>\n</kml>\n"
    )


def team_kml(tm: TeamMissions, fence_radius_m: float, emitter: LatLon | None) -> str:
    """The same features as KML placemarks (points and tracks at the team's altitude above ground)."""
    doc = {"name": tm.team.name, "features": team_features(tm, fence_radius_m, emitter)}
    return features_kml(doc, tm.team.altitude_m)
