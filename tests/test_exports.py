"""The operation map as GeoJSON and KML, read back by libraries we did not write (shapely for GeoJSON
geometry, fastkml for KML, pyproj's geodesic for areas and azimuths), with the right coordinates."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastkml import kml
from pyproj import Geod
from shapely.geometry import Point, shape

from aoa_rescue.fusion.fix import Fix
from aoa_rescue.fusion.operation import OperationEstimate
from aoa_rescue.fusion.team import EstimateStatus, TeamEstimate
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.ground.actions import write_map
from aoa_rescue.ground.mapping import WEDGE_REACH, operation_geojson
from aoa_rescue.plan.missions.output import MissionSet, prepare
from aoa_rescue.plan.scenario import LatLon, load_scenario

from .linkutil import ROOT

GEOD = Geod(ellps="WGS84")
TARGET = LatLon(46.5223, 6.5701)  # the demo's simulated emitter


def _estimate(ms: MissionSet, std_deg: float = 0.5) -> OperationEstimate:
    """Every team's bearing pointing exactly at TARGET, and a fix there with a tilted 95 % ellipse."""
    teams = []
    for tm in ms.teams:
        c = tm.team.center
        az, _, _ = GEOD.inv(c.lon_deg, c.lat_deg, TARGET.lon_deg, TARGET.lat_deg)
        phi = math.radians(90.0 - az)  # the paper's angle: counter-clockwise from East
        teams.append(
            TeamEstimate(
                tm.team.name, EstimateStatus.ESTIMATE, phi, math.radians(std_deg), stops_used=(0, 1, 2, 3)
            )
        )
    th = math.radians(30.0)  # major axis 30° east of north
    rot = np.array([[math.sin(th), -math.cos(th)], [math.cos(th), math.sin(th)]])
    cov = rot @ np.diag([4.0**2, 1.5**2]) @ rot.T
    c0 = ms.teams[0].team.center
    e, n, _ = geodetic_to_enu(TARGET.lat_deg, TARGET.lon_deg, 0.0, c0.lat_deg, c0.lon_deg)
    fix = Fix(float(e), float(n), cov, TARGET.lat_deg, TARGET.lon_deg, "test", 3, True)
    return OperationEstimate(tuple(teams), tuple(teams), fix)


@pytest.fixture
def demo() -> MissionSet:
    return prepare(load_scenario(ROOT / "missions" / "demo.toml"))


def test_geojson_features_read_by_shapely_have_the_right_geometry(demo: MissionSet) -> None:
    est = _estimate(demo)
    er1 = next(m for _, m in demo.missions() if m.vehicle == "er1")
    stops = [er1.items[i] for i in er1.stop_items]
    flown = {er1.label: [(it.lat_e7 / 1e7, it.lon_e7 / 1e7) for it in stops[:2]]}
    reached = {er1.label: list(er1.stop_seqs()[:2])}
    doc = json.loads(
        json.dumps(operation_geojson(demo, est, flown=flown, reached=reached, operator=LatLon(46.52, 6.56)))
    )
    by_kind: dict[str, list[dict[str, object]]] = {}
    for f in doc["features"]:
        by_kind.setdefault(f["properties"]["kind"], []).append(f)
    assert {k: len(v) for k, v in by_kind.items()} == {
        "center": 3, "stop": 24, "planned": 6, "geofence": 3, "flown": 1,
        "wedge": 3, "fix": 1, "ellipse": 1, "operator": 1, "emitter": 1, "search_area": 2,
    }  # fmt: skip
    for f in by_kind["search_area"]:  # the search area: valid, counter-clockwise, its area as said
        poly = shape(f["geometry"])
        assert poly.is_valid and poly.exterior.is_ccw and poly.contains(Point(TARGET.lon_deg, TARGET.lat_deg))
        area, _ = GEOD.geometry_area_perimeter(poly)
        assert abs(area) == pytest.approx(f["properties"]["area_m2"], rel=0.05)
    assert sum(bool(f["properties"]["reached"]) for f in by_kind["stop"]) == 2
    target = Point(TARGET.lon_deg, TARGET.lat_deg)
    for w in by_kind["wedge"]:
        poly = shape(w["geometry"])
        assert poly.is_valid and poly.exterior.is_ccw  # RFC 7946 §3.1.6
        assert poly.contains(target)  # each bearing points at the target, and reaches past it
        tm = next(t for t in demo.teams if t.team.name == w["properties"]["team"])
        c = tm.team.center
        apex = poly.exterior.coords[0]
        assert apex == pytest.approx((c.lon_deg, c.lat_deg), abs=1e-9)
        az_t, _, d_t = GEOD.inv(c.lon_deg, c.lat_deg, TARGET.lon_deg, TARGET.lat_deg)
        edges = [GEOD.inv(c.lon_deg, c.lat_deg, *poly.exterior.coords[i]) for i in (1, -2)]
        assert sorted(((a - az_t + 180) % 360 - 180) for a, _, _ in edges) == pytest.approx(
            [-1.0, 1.0], abs=0.01
        )
        assert all(d == pytest.approx(WEDGE_REACH * d_t, rel=0.002) for _, _, d in edges)
    ell = shape(by_kind["ellipse"][0]["geometry"])
    assert ell.is_valid and ell.exterior.is_ccw and ell.contains(target)
    area_m2, _ = GEOD.geometry_area_perimeter(ell)
    a, b = math.sqrt(5.991464547107979) * 4.0, math.sqrt(5.991464547107979) * 1.5
    assert abs(area_m2) == pytest.approx(math.pi * a * b, rel=0.01)  # the 95 % ellipse, in square metres
    far = max(ell.exterior.coords, key=lambda p: GEOD.inv(TARGET.lon_deg, TARGET.lat_deg, *p)[2])
    az_major, _, d_major = GEOD.inv(TARGET.lon_deg, TARGET.lat_deg, *far)
    assert d_major == pytest.approx(a, rel=0.01) and az_major % 180 == pytest.approx(30.0, abs=3.0)
    fix = by_kind["fix"][0]
    assert shape(fix["geometry"]).equals(target) and fix["properties"]["semi_major_m"] == pytest.approx(
        a, abs=0.01
    )
    line = shape(by_kind["flown"][0]["geometry"])
    assert list(line.coords) == [(it.lon_e7 / 1e7, it.lat_e7 / 1e7) for it in stops[:2]]


def test_kml_read_by_fastkml_matches_the_geojson(demo: MissionSet, tmp_path: Path) -> None:
    doc = operation_geojson(demo, _estimate(demo))
    gj, kml_path = write_map(tmp_path, doc)
    assert json.loads(gj.read_text()) == json.loads(json.dumps(doc))
    root = kml.KML.from_string(kml_path.read_bytes())
    marks = list(root.features[0].features)
    assert len(marks) == len(doc["features"])
    for mark, f in zip(marks, doc["features"], strict=True):
        got = mark.geometry.__geo_interface__
        want = f["geometry"]
        assert got["type"] == want["type"], mark.name
        flat = (
            [want["coordinates"]]
            if want["type"] == "Point"
            else want["coordinates"]
            if want["type"] == "LineString"
            else want["coordinates"][0]
        )
        pts = [got["coordinates"]] if got["type"] == "Point" else got["coordinates"]
        if got["type"] == "Polygon":
            pts = got["coordinates"][0]
        assert np.allclose([p[:2] for p in pts], flat, rtol=0, atol=1e-7), mark.name
    names = [m.name for m in marks]
    assert "fix (95 % 9.8 × 3.7 m)" in names
    assert sum("bearing" in n and "(2σ)" in n for n in names) == 3


@pytest.mark.slow
def test_plan_mission_writes_the_whole_operation_for_mapping_tools(tmp_path: Path) -> None:
    p = subprocess.run(
        [str(Path(sys.executable).parent / "plan-mission"), str(ROOT / "missions" / "demo.toml"), "--out", str(tmp_path)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    doc = json.loads((tmp_path / "operation.geojson").read_text())
    assert {f["properties"]["team"] for f in doc["features"] if f["properties"]["kind"] == "center"} == {
        "alpha", "bravo", "charlie"
    }  # fmt: skip
    marks = list(kml.KML.from_string((tmp_path / "operation.kml").read_bytes()).features[0].features)
    assert (
        len(marks) == len(doc["features"]) == 3 * (1 + 8 + 2 + 1) + 1
    )  # CR, 8 stops, 2 explorer tracks, fence; emitter
