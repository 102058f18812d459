"""Missions: items, schedule, safety rules, files read back by our readers and by pymavlink."""

from __future__ import annotations

import copy
import itertools
import json
import math
import xml.etree.ElementTree as ET
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavwp

from aoa_rescue.errors import SafetyError
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.plan.missions.builder import (
    CR_HOLD_FACTOR,
    TeamMissions,
    build_scenario_missions,
    cr_hold_bound_s,
    measuring_span_s,
)
from aoa_rescue.plan.missions.formats import (
    MissionFileError,
    plan_json,
    read_plan,
    read_waypoints,
    waypoints_text,
    write_plan,
    write_waypoints,
)
from aoa_rescue.plan.missions.items import Frame, MavCmd, Mission, e7
from aoa_rescue.plan.missions.kinematics import LegProfile, descent_legs, leg_time_s, rtl_altitude_m
from aoa_rescue.plan.missions.maps import team_geojson, team_kml
from aoa_rescue.plan.missions.output import prepare, write_mission_set
from aoa_rescue.plan.missions.safety import check
from aoa_rescue.plan.missions.schedule import Kinematics, Track, closest_approach, fly
from aoa_rescue.plan.planning import plan_scenario
from aoa_rescue.plan.scenario import Autopilot, SafetyConfig, Scenario, parse_scenario

from .test_scenario import BASE


def scenario(**team: Any) -> Scenario:
    data = copy.deepcopy(BASE)
    data["team"][0].update(team)
    return parse_scenario(data)


@pytest.fixture(scope="module")
def trf_set() -> tuple[Scenario, tuple[TeamMissions, ...]]:
    s = scenario()
    return s, build_scenario_missions(plan_scenario(s))


def test_item_structure(trf_set: tuple[Scenario, tuple[TeamMissions, ...]]) -> None:
    s, (tm,) = trf_set
    team = s.teams[0]
    cr, er1, er2 = tm.missions
    for m in tm.missions:
        assert m.items[0].command == MavCmd.NAV_TAKEOFF and m.items[0].alt_m == team.altitude_m
        assert m.items[-1].command == MavCmd.NAV_RETURN_TO_LAUNCH
        assert (m.home_lat_e7, m.home_lon_e7) == (m.items[0].lat_e7, m.items[0].lon_e7)
    assert len(cr.stop_items) == 1 and cr.items[cr.stop_items[0]].param1 == cr_hold_bound_s(team, 4)
    assert cr_hold_bound_s(team, 4) >= CR_HOLD_FACTOR * measuring_span_s(team, 4)
    for er in (er1, er2):
        assert er.items[1].command == MavCmd.DO_CHANGE_SPEED and er.items[1].param2 == team.speed_m_s
        stops = [er.items[i] for i in er.stop_items]
        assert len(stops) == 4
        assert all(it.command == MavCmd.NAV_WAYPOINT and it.param1 == 5 and it.param2 == 1.0 for it in stops)
    # stops in WGS84 land on the planned local positions to < 1 cm (1e-7° ≈ 1.1 cm)
    c = team.center
    for m_idx, er in enumerate((er1, er2)):
        lat = [er.items[i].lat_deg for i in er.stop_items]
        lon = [er.items[i].lon_deg for i in er.stop_items]
        e, n, _ = geodetic_to_enu(lat, lon, np.zeros(4), c.lat_deg, c.lon_deg)
        assert np.allclose(np.stack([e, n], -1), tm.plan.stops_en_m[:, m_idx], atol=0.01)


def test_dialect_numbering(trf_set: tuple[Scenario, tuple[TeamMissions, ...]]) -> None:
    _, (tm,) = trf_set
    ap = tm.missions[1]
    px4 = replace(ap, autopilot=Autopilot.PX4)
    w_ap, w_px = ap.wire_items(), px4.wire_items()
    assert len(w_ap) == len(w_px) + 1
    assert (
        w_ap[0].item.command == MavCmd.NAV_WAYPOINT
        and w_ap[0].item.lat_e7 == ap.home_lat_e7
        and w_ap[0].current
    )
    assert w_px[0].item.command == MavCmd.NAV_TAKEOFF and w_px[0].current
    assert w_ap[1].item.frame == Frame.GLOBAL_RELATIVE_ALT_INT and w_ap[1].seq == 1
    assert ap.stop_seqs() == tuple(i + 1 for i in ap.stop_items) and px4.stop_seqs() == ap.stop_items


def test_schedule_is_synchronous(trf_set: tuple[Scenario, tuple[TeamMissions, ...]]) -> None:
    """Both ERs are at stop k at the same time, and the CR hovers through every ER stop window."""
    s, (tm,) = trf_set
    team = s.teams[0]
    kin = Kinematics(team.speed_m_s, team.climb_rate_m_s)
    cr, er1, er2 = (fly(m, kin, team.center.lat_deg, team.center.lon_deg) for m in tm.missions)
    cr_hover = cr.reached_s[tm.missions[0].stop_items[0]]
    for i1, i2 in zip(tm.missions[1].stop_items, tm.missions[2].stop_items, strict=True):
        a1, a2 = er1.reached_s[i1], er2.reached_s[i2]
        assert a1 == pytest.approx(a2, abs=0.01)  # legs differ by the 1e-7° rounding only
        assert cr_hover[0] <= a1[0] and a1[1] <= cr_hover[1]
        assert a1[1] - a1[0] == pytest.approx(team.hover_s)
    assert cr.at(np.array([cr_hover[0]]))[0] == pytest.approx([0.0, 0.0, team.altitude_m], abs=0.01)
    climb = leg_time_s(0.0, team.altitude_m, kin)
    home_m = float(np.hypot(*tm.plan.stops_en_m[-1, 0] - tm.plan.stops_en_m[0, 0]))
    ld, alt, landing = kin.landing, team.altitude_m, 0.0
    for target, limits in descent_legs(team.altitude_m, kin):  # fast to LAND_ALT_LOW, then LAND_SPEED
        landing, alt = landing + leg_time_s(0.0, target - alt, limits), target
    expected = ld.takeoff_delay_s + climb + measuring_span_s(team, 4) + leg_time_s(home_m, 0.0, kin)
    expected += ld.rtl_loiter_s + landing + ld.disarm_after_s
    assert er1.duration_s == pytest.approx(expected, rel=1e-3)
    assert landing > 2 * climb  # the slow final descent: the old straight descent at the climb rate was short


def test_leg_times_match_arducopter() -> None:
    """The S-curve model against what ArduCopter SITL flew: a 10.7 m leg at 5 m/s took about 7.5 s (distance
    / speed says 2.1 s); a long leg tends to distance / speed plus the acceleration overhead."""
    kin = Kinematics(5.0, 2.5)
    assert leg_time_s(10.7, 0.0, kin) == pytest.approx(7.5, abs=0.1)
    assert leg_time_s(500.0, 0.0, kin) == pytest.approx(100.0 + 2.0 + 2.5 + kin.settle_s, abs=0.5)
    assert leg_time_s(0.0, 0.0, kin) == 0.0
    prof = LegProfile.of(10.7, 5.0, 2.5, 1.0)
    t = np.linspace(0.0, prof.duration_s, 400)
    s = np.array([prof.distance_at(x) for x in t])
    assert np.all(np.diff(s) >= -1e-12) and s[-1] == pytest.approx(10.7) and s[0] == 0.0
    v = np.diff(s) / np.diff(t)
    assert v.max() <= 5.0 + 1e-6 and np.abs(np.diff(v) / np.diff(t[1:])).max() <= 2.5 + 0.05


def test_closest_approach_matches_dense_sampling(trf_set: tuple[Scenario, tuple[TeamMissions, ...]]) -> None:
    s, (tm,) = trf_set
    team = s.teams[0]
    kin = Kinematics(team.speed_m_s, team.climb_rate_m_s)
    tracks = [fly(m, kin, team.center.lat_deg, team.center.lon_deg) for m in tm.missions]
    for a, b in [(tracks[0], tracks[1]), (tracks[1], tracks[2])]:
        ap = closest_approach(a, b)
        t = np.linspace(0, max(a.duration_s, b.duration_s), 200_001)
        dense = np.linalg.norm(a.at(t) - b.at(t), axis=1).min()
        assert ap.distance_m <= dense + 1e-9 and dense - ap.distance_m < 1e-3
        assert np.linalg.norm(a.at(np.array([ap.t_s])) - b.at(np.array([ap.t_s]))) == pytest.approx(
            ap.distance_m
        )


def test_closest_approach_of_crossing_segments() -> None:
    """Two vehicles crossing an intersection 2 s apart: analytic minimum distance."""
    # East-bound along y = 0 and North-bound along x = 0, both at 10 m/s: relative motion is linear.
    t = np.array([0.0, 10.0])
    a = Track("a", t, np.array([[-50.0, 0, 10], [50.0, 0, 10]]), np.array([0, 0]), {})
    b = Track("b", t, np.array([[0.0, -70, 10], [0.0, 30, 10]]), np.array([0, 0]), {})
    ap = closest_approach(a, b)
    # r(t) = (10t − 50, −(10t − 70)) → |r| min at t = 6: (10, 10) → 14.142…
    assert ap.distance_m == pytest.approx(math.sqrt(200.0)) and ap.t_s == pytest.approx(6.0)


def limits(s: Scenario, **kw: float) -> SafetyConfig:
    return replace(s.safety, **kw)


def test_safe_plan_has_no_violation(trf_set: tuple[Scenario, tuple[TeamMissions, ...]]) -> None:
    s, teams = trf_set
    assert check(teams, s.safety).violations == ()


@pytest.mark.parametrize(
    ("kw", "limit", "where"),
    [
        ({"max_altitude_m": 20.0}, "max_altitude_m = 20", "alpha/cr (sysid 1) item 1"),
        ({"geofence_radius_m": 30.0}, "geofence_radius_m = 30", "alpha/er1 (sysid 2) item 6"),
        ({"endurance_s": 40.0}, "endurance_s = 40", "alpha/cr (sysid 1)"),
        ({"min_separation_m": 12.0}, "min_separation_m = 12", "alpha/cr (sysid 1) item"),
    ],
)
def test_each_safety_rule_is_enforced(
    trf_set: tuple[Scenario, tuple[TeamMissions, ...]], kw: dict[str, float], limit: str, where: str
) -> None:
    s, teams = trf_set
    found = check(teams, limits(s, **kw)).violations
    assert found, kw
    texts = [str(v) for v in found]
    assert any(limit in t and t.startswith(where) for t in texts), texts


def _mission_through(
    template: Mission, c_lat: float, c_lon: float, points_en_m: list[tuple[float, float]]
) -> Mission:
    lat, lon, _ = enu_to_geodetic(
        [p[0] for p in points_en_m], [p[1] for p in points_en_m], [0.0] * len(points_en_m), c_lat, c_lon
    )
    pts = [(e7(float(a)), e7(float(o))) for a, o in zip(lat, lon, strict=True)]
    items = [replace(template.items[0], lat_e7=pts[0][0], lon_e7=pts[0][1]), template.items[1]]
    items += [replace(template.items[2], lat_e7=a, lon_e7=o) for a, o in pts]
    items.append(template.items[-1])
    return replace(
        template,
        home_lat_e7=pts[0][0],
        home_lon_e7=pts[0][1],
        items=tuple(items),
        stop_items=tuple(range(2, 2 + len(pts))),
    )


def test_separation_is_checked_on_segments_not_only_stops(
    trf_set: tuple[Scenario, tuple[TeamMissions, ...]],
) -> None:
    """Stops ≥ 78 m apart, but the legs (−50, 0) → (50, 0) and (0, −60) → (0, 40) pass within 7.07 m."""
    s, (tm,) = trf_set
    c = s.teams[0].center
    a = _mission_through(tm.missions[1], c.lat_deg, c.lon_deg, [(-50.0, 0.0), (50.0, 0.0)])
    b = _mission_through(tm.missions[2], c.lat_deg, c.lon_deg, [(0.0, -60.0), (0.0, 40.0)])
    far_cr = _mission_through(tm.missions[1], c.lat_deg, c.lon_deg, [(200.0, 200.0)])
    far_cr = replace(far_cr, vehicle="cr")
    teams = [replace(tm, missions=(far_cr, a, b))]
    found = [
        v for v in check(teams, limits(s, min_separation_m=10.0)).violations if "min_separation" in v.limit
    ]
    assert len(found) == 1
    assert found[0].vehicle == a.label and "7.07 m from " + b.label in found[0].message
    assert found[0].item == 4  # a is flying to its second stop (item 4: take-off, speed, stop 1, stop 2)
    assert not [
        v for v in check(teams, limits(s, min_separation_m=7.0)).violations if "min_separation" in v.limit
    ]


def test_first_item_must_be_takeoff(trf_set: tuple[Scenario, tuple[TeamMissions, ...]]) -> None:
    s, (tm,) = trf_set
    bad = replace(tm.missions[1], items=tm.missions[1].items[1:])
    found = check([replace(tm, missions=(tm.missions[0], bad, tm.missions[2]))], s.safety).violations
    assert any(v.limit == "first item must be a take-off" and v.item == 1 for v in found)


def test_prepare_refuses_with_every_violation() -> None:
    s = scenario(altitude_m=150.0)
    with pytest.raises(SafetyError) as info:
        prepare(s)
    lines = info.value.lines()
    assert all(ln.startswith("safety: alpha/") and "max_altitude_m = 120" in ln for ln in lines)
    assert {ln.split(" item ")[0] for ln in lines} == {
        f"safety: alpha/{v} (sysid {i})" for v, i in (("cr", 1), ("er1", 2), ("er2", 3))
    }
    assert len(lines) == 2 + 5 + 5  # every item above the limit: take-off and each hover waypoint


# --- files ---------------------------------------------------------------------------------------


def test_waypoints_read_by_pymavlink_at_full_precision(
    trf_set: tuple[Scenario, tuple[TeamMissions, ...]], tmp_path: Path
) -> None:
    _, (tm,) = trf_set
    m = tm.missions[1]
    path = tmp_path / "er1.waypoints"
    write_waypoints(path, m)
    loader = mavwp.MAVWPLoader()
    n = loader.load(str(path))
    assert n == len(m.items) + 1
    home = loader.wp(0)
    assert round(home.x * 1e7) == m.home_lat_e7 and round(home.y * 1e7) == m.home_lon_e7
    for i, it in enumerate(m.items):
        w = loader.wp(i + 1)
        assert (w.command, w.frame, w.seq) == (it.command, it.frame, i + 1)
        assert round(w.x * 1e7) == it.lat_e7 and round(w.y * 1e7) == it.lon_e7, i
        assert abs(w.x - it.lat_deg) < 1e-7 / 2 and abs(w.y - it.lon_deg) < 1e-7 / 2
        assert w.z == it.alt_m and w.param1 == it.param1 and w.param2 == it.param2
        assert (math.isnan(w.param4) and math.isnan(it.param4)) or w.param4 == it.param4
    assert "\t" in path.read_text().splitlines()[1] and "%" not in path.read_text()


def test_lossless_round_trips(trf_set: tuple[Scenario, tuple[TeamMissions, ...]], tmp_path: Path) -> None:
    """plan → items → file → items, for both formats and for every vehicle."""
    s, (tm,) = trf_set
    c = s.teams[0].center
    for m in tm.missions:
        write_waypoints(tmp_path / "m.waypoints", m)
        back = read_waypoints(tmp_path / "m.waypoints")
        assert back.items == m.items and (back.home_lat_e7, back.home_lon_e7) == (
            m.home_lat_e7,
            m.home_lon_e7,
        )
        write_plan(tmp_path / "m.plan", plan_json(m, 500.0, c.lat_deg, c.lon_deg, 5.0))
        back = read_plan(tmp_path / "m.plan")
        assert back.items == m.items and back.autopilot is Autopilot.ARDUPILOT
        assert (back.home_lat_e7, back.home_lon_e7) == (m.home_lat_e7, m.home_lon_e7)


def test_plan_follows_the_qgc_schema(
    trf_set: tuple[Scenario, tuple[TeamMissions, ...]], tmp_path: Path
) -> None:
    s, (tm,) = trf_set
    c = s.teams[0].center
    m = replace(tm.missions[2], autopilot=Autopilot.PX4)
    write_plan(tmp_path / "m.plan", plan_json(m, 500.0, c.lat_deg, c.lon_deg, 5.0))
    text = (tmp_path / "m.plan").read_text()
    assert "NaN" not in text
    doc = json.loads(text)
    assert doc["fileType"] == "Plan" and doc["version"] == 1 and isinstance(doc["groundStation"], str)
    mi = doc["mission"]
    assert mi["version"] == 2 and mi["firmwareType"] == 12 and mi["vehicleType"] == 2
    assert len(mi["plannedHomePosition"]) == 3 and len(mi["items"]) == len(m.items)
    for i, item in enumerate(mi["items"]):
        assert item["type"] == "SimpleItem" and item["doJumpId"] == i + 1 and len(item["params"]) == 7
        assert isinstance(item["autoContinue"], bool) and isinstance(item["command"], int)
    assert mi["items"][0]["params"][3] is None  # yaw NaN → null
    fence = doc["geoFence"]
    assert fence["version"] == 2 and fence["circles"][0]["inclusion"] is True
    assert fence["circles"][0]["circle"]["center"] == [c.lat_deg, c.lon_deg]
    assert doc["rallyPoints"] == {"version": 2, "points": []}


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("QGC WPL 100\n", "first line"),
        ("QGC WPL 110\n0\t1\t0\n", "12"),
        ("QGC WPL 110\n0\t1\t0\t16\t0\t0\t0\t0\tx\t0\t0\t1\n", "not a readable"),
    ],
)
def test_malformed_waypoints_are_one_line_errors(tmp_path: Path, text: str, needle: str) -> None:
    p = tmp_path / "bad.waypoints"
    p.write_text(text)
    with pytest.raises(MissionFileError, match=needle):
        read_waypoints(p)


def test_malformed_plan_is_one_line_error(tmp_path: Path) -> None:
    p = tmp_path / "bad.plan"
    p.write_text('{"fileType": "Plan", "mission": {"items": []}}')
    with pytest.raises(MissionFileError, match="plannedHomePosition"):
        read_plan(p)


def test_geojson_is_lon_lat_and_kml_parses(trf_set: tuple[Scenario, tuple[TeamMissions, ...]]) -> None:
    s, (tm,) = trf_set
    c = s.teams[0].center
    doc = team_geojson(tm, 500.0, None)
    assert doc["type"] == "FeatureCollection"
    centre = next(f for f in doc["features"] if f["properties"]["kind"] == "center")
    assert centre["geometry"]["coordinates"] == [c.lon_deg, c.lat_deg]
    stops = [f for f in doc["features"] if f["properties"]["kind"] == "stop"]
    assert len(stops) == 8 and {f["properties"]["stop"] for f in stops} == {1, 2, 3, 4}
    for f in doc["features"]:
        g = f["geometry"]
        pts = (
            [g["coordinates"]]
            if g["type"] == "Point"
            else g["coordinates"]
            if g["type"] == "LineString"
            else g["coordinates"][0]
        )
        for lon, lat in pts:
            assert abs(lon - c.lon_deg) < 0.01 and abs(lat - c.lat_deg) < 0.01
    ring = next(f for f in doc["features"] if f["properties"]["kind"] == "geofence")["geometry"][
        "coordinates"
    ][0]
    assert ring[0] == ring[-1]
    area2 = sum(x0 * y1 - x1 * y0 for (x0, y0), (x1, y1) in itertools.pairwise(ring))
    assert area2 > 0  # counter-clockwise exterior ring (RFC 7946 §3.1.6)
    root = ET.fromstring(team_kml(tm, 500.0, None))
    ns = {"k": "http://www.opengis.net/kml/2.2"}
    assert len(root.findall(".//k:Placemark", ns)) == len(doc["features"])
    first = root.find(".//k:Point/k:coordinates", ns)
    assert first is not None and first.text is not None
    lon, lat, _ = (float(x) for x in first.text.split(","))
    assert (lon, lat) == pytest.approx((c.lon_deg, c.lat_deg))


def test_write_mission_set(tmp_path: Path) -> None:
    s = scenario()
    ms = prepare(s)
    rows = write_mission_set(ms, tmp_path)
    assert [r.vehicle for r in rows] == ["cr", "er1", "er2"]
    for r in rows:
        for f in r.files:
            assert (tmp_path / f).stat().st_size > 0
        assert r.flight_s > 0 and r.path_m > 0
    for ext in ("geojson", "kml", "png"):
        assert (tmp_path / f"alpha.{ext}").stat().st_size > 0


def test_home_item_is_absolute_at_ground(trf_set: tuple[Scenario, tuple[TeamMissions, ...]]) -> None:
    _, (tm,) = trf_set
    m: Mission = tm.missions[0]
    h = m.home_item()
    assert h.frame == Frame.GLOBAL and h.alt_m == 0.0
    assert waypoints_text(m).splitlines()[1].split("\t")[:4] == ["0", "1", "0", "16"]


def test_rtl_climbs_to_rtl_alt_first_but_not_near_home() -> None:
    """ArduCopter's RTL (``compute_return_target``): below RTL_ALT (15 m) it climbs before flying home,
    never descends to it, and near home the cone (RTL_CONE_SLOPE 3 × distance) caps the climb."""
    from aoa_rescue.plan.scenario import Landing

    ld = Landing()
    assert rtl_altitude_m(10.0, 40.0, ld) == 15.0  # climbs to RTL_ALT
    assert rtl_altitude_m(30.0, 40.0, ld) == 30.0  # above it: returns at its altitude
    assert rtl_altitude_m(5.0, 3.0, ld) == 9.0  # 3 m from home: the cone allows 9 m
    assert rtl_altitude_m(5.0, 1.0, ld) == 5.0  # right above home: no climb at all
    assert rtl_altitude_m(5.0, 3.0, Landing(rtl_cone_slope=0.0)) == 15.0
