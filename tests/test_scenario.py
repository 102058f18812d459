"""Scenario files: the examples load; every bad value is one line naming its key path."""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

import pytest

from aoa_rescue.errors import ScenarioError
from aoa_rescue.plan.scenario import Autopilot, FormationKind, Role, load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]

BASE: dict[str, Any] = {
    "team": [
        {
            "name": "alpha",
            "formation": "trf",
            "stops": 4,
            "radius_m": 10.7,
            "step_m": 10.7,
            "dtoa_sigma_m": 0.538,
            "altitude_m": 30,
            "hover_s": 5,
            "center": {"lat_deg": 46.5, "lon_deg": 6.6},
            "vehicles": [
                {"role": "center", "sysid": 1, "link": "udpout:127.0.0.1:14551"},
                {"role": "explorer", "sysid": 2, "link": "udpout:127.0.0.1:14552"},
                {"role": "explorer", "sysid": 3, "link": "udpout:127.0.0.1:14553"},
            ],
        }
    ]
}


def problems(data: dict[str, Any]) -> list[str]:
    with pytest.raises(ScenarioError) as info:
        parse_scenario(data, source="s.toml")
    assert all(line.startswith("s.toml: ") and "\n" not in line for line in info.value.lines())
    return info.value.problems


def edited(path: str, value: Any) -> dict[str, Any]:
    """BASE with one value replaced (``team[0].vehicles[2].sysid``); ``...`` deletes the key."""
    data = copy.deepcopy(BASE)
    node: Any = data
    parts = path.replace("]", "").replace("[", ".").split(".")
    for p in parts[:-1]:
        node = node[int(p)] if p.isdigit() else node[p]
    last = parts[-1]
    if value is ...:
        del node[last]
    else:
        node[int(last) if last.isdigit() else last] = value
    return data


@pytest.mark.parametrize("name", ["single-drf", "single-trf", "demo"])
def test_examples_load(name: str) -> None:
    s = load_scenario(ROOT / "missions" / f"{name}.toml")
    assert s.name == name
    assert all(sum(v.role is Role.CENTER for v in t.vehicles) == 1 for t in s.teams)


def test_defaults_and_types() -> None:
    s = parse_scenario(copy.deepcopy(BASE))
    t = s.teams[0]
    assert t.formation is FormationKind.TRF and t.stops == 4 and t.target_std_deg is None
    assert [v.name for v in t.vehicles] == ["cr", "er1", "er2"]
    assert t.center_vehicle.sysid == 1 and [v.sysid for v in t.explorers] == [2, 3]
    assert t.speed_m_s == 5.0 and t.vehicles[0].autopilot is Autopilot.ARDUPILOT
    assert s.bus.broker == "" and s.safety.max_altitude_m == 120.0 and s.simulation.emitter is None
    assert (t.range_min_m, t.range_max_m, t.ground_height_tolerance_m) == (50.0, 2000.0, 10.0)
    assert s.simulation.nlos_fraction == 0.0 and s.simulation.nlos_excess_m == 1.0  # the channel: off
    with pytest.raises(AttributeError):
        t.stops = 5  # type: ignore[misc]


@pytest.mark.parametrize(
    ("path", "value", "expected"),
    [
        ("team[0].center.lat_deg", 91.0, "team[0].center.lat_deg: must be ≤ 90, got 91.0"),
        ("team[0].center.lon_deg", -180.5, "team[0].center.lon_deg: must be ≥ -180, got -180.5"),
        ("team[0].center", ..., "team[0].center: is required"),
        ("team[0].radius_m", 0, "team[0].radius_m: must be positive, got 0"),
        ("team[0].step_m", -1.0, "team[0].step_m: must be positive, got -1.0"),
        ("team[0].dtoa_sigma_m", "big", "team[0].dtoa_sigma_m: must be a finite number, got 'big'"),
        ("team[0].altitude_m", float("nan"), "team[0].altitude_m: must be a finite number, got nan"),
        ("team[0].formation", "drf", "team[0].vehicles: formation 'drf' needs 1 explorer(s), got 2"),
        (
            "team[0].formation",
            "circle",
            "team[0].formation: must be one of 'drf', 'trf', 'isotropic', 'auto'",
        ),
        ("team[0].vehicles[2].sysid", 2, "team[0].vehicles[2].sysid: 2 is already used by team[0]"),
        ("team[0].vehicles[1].sysid", 0, "team[0].vehicles[1].sysid: must be ≥ 1 and ≤ 255, got 0"),
        (
            "team[0].vehicles[1].link",
            "serial:/dev/ttyUSB0",
            "team[0].vehicles[1].link: link 'serial:/dev/ttyUSB0': expected",
        ),
        (
            "team[0].vehicles[1].link",
            "udpout:127.0.0.1:70000",
            "team[0].vehicles[1].link: link 'udpout:127.0.0.1:70000': expected",
        ),
        (
            "team[0].vehicles[1].link",
            "/dev/ttyUSB0:57601",
            "team[0].vehicles[1].link: link '/dev/ttyUSB0:57601': baud rate 57601 is not one of",
        ),
        (
            "team[0].vehicles[0].role",
            "leader",
            "team[0].vehicles[0].role: must be one of 'center', 'explorer'",
        ),
        ("team[0].vehicles[1].colour", "red", "team[0].vehicles[1].colour: unknown key"),
        ("team[0].stop", 4, "team[0].stop: unknown key"),
        ("team[0].target_std_deg", 1.0, "team[0].stops: give exactly one of stops (K) and target_std_deg"),
        ("team[0].stops", 0, "team[0].stops: must be ≥ 1 and ≤ 200, got 0"),
        ("team[0].name", "Alpha Team", "team[0].name: must be 1–32 lowercase letters"),
        ("team[0].speed_m_s", 50, "team[0].speed_m_s: must be ≤ 30, got 50"),
        ("team[0].timing_sigma_ns", -1, "team[0].timing_sigma_ns: must be ≥ 0, got -1"),
        ("team[0].timing_sigma_ns", "5ns", "team[0].timing_sigma_ns: must be a finite number, got '5ns'"),
        ("safety", {"max_altitude_m": -5}, "safety.max_altitude_m: must be positive, got -5"),
        ("bus", {"broker": "http://x"}, "bus.broker: must be empty (embedded broker) or mqtt://HOST[:PORT]"),
        ("simulation", {"speedup": 5000}, "simulation.speedup: must be ≤ 1000, got 5000"),
        ("search", {"radius_m": -1}, "search.radius_m: must be positive, got -1"),
        (
            "search",
            {"no_go": [[[46.5, 6.6], [46.6, 6.6]]]},
            "search.no_go[0]: must be an array of at least three [lat_deg, lon_deg] points",
        ),
        ("search", {"no_go": [[[46.5, 6.6], [46.6, 6.6], [95.0, 6.7]]]}, "search.no_go[0]: must be an array"),
        ("search", {"colour": "red"}, "search.colour: unknown key"),
        (
            "simulation",
            {"agents_down": ["alpha/er9"]},
            "simulation.agents_down: 'alpha/er9' is not a vehicle of the scenario",
        ),
        ("simulation", {"emitter": {"lat_deg": 46.5}}, "simulation.emitter.lon_deg: is required"),
        ("team[0].range_min_m", 0, "team[0].range_min_m: must be positive, got 0"),
        ("team[0].range_max_m", 20, "team[0].range_max_m: must be at least range_min_m (50 m), got 20"),
        ("team[0].ground_height_tolerance_m", -1, "team[0].ground_height_tolerance_m: must be ≥ 0, got -1"),
        ("simulation", {"nlos_fraction": 1.5}, "simulation.nlos_fraction: must be ≤ 0.9, got 1.5"),
        ("simulation", {"nlos_excess_m": 0}, "simulation.nlos_excess_m: must be positive, got 0"),
        ("team", [], "team: needs at least one [[team]]"),
        ("teams", [], "teams: unknown key"),
    ],
)
def test_each_bad_value_names_its_key(path: str, value: Any, expected: str) -> None:
    found = problems(edited(path, value))
    assert any(p.startswith(expected) for p in found), found


def test_missing_center_vehicle_and_wrong_explorer_count() -> None:
    data = edited("team[0].vehicles[0].role", "explorer")
    found = problems(data)
    assert "team[0].vehicles: needs exactly one vehicle with role = 'center', got 0" in found
    assert "team[0].vehicles: formation 'trf' needs 2 explorer(s), got 3" in found


def test_duplicate_sysid_across_teams_names_the_owner() -> None:
    data = copy.deepcopy(BASE)
    other = copy.deepcopy(data["team"][0])
    other["name"] = "bravo"
    other["vehicles"][2]["sysid"] = 2
    for v, sid in zip(other["vehicles"][:2], (11, 12), strict=True):
        v["sysid"] = sid
    data["team"].append(other)
    assert problems(data) == ["team[1].vehicles[2].sysid: 2 is already used by team[0]"]


def test_all_problems_reported_at_once() -> None:
    data = edited("team[0].radius_m", -1)
    data["team"][0]["center"]["lat_deg"] = 100
    data["extra"] = 1
    found = problems(data)
    assert len(found) == 3


def test_drf_needs_two_stops() -> None:
    data = edited("team[0].formation", "drf")
    data["team"][0]["vehicles"].pop()
    data["team"][0]["stops"] = 1
    assert problems(data) == ["team[0].stops: the DRF needs at least 2 stops to fix a bearing, got 1"]


def test_file_errors_are_one_line(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="file not found"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[[team]\nname = 1\n")
    with pytest.raises(ScenarioError, match="not valid TOML") as info:
        load_scenario(bad)
    assert len(info.value.lines()) == 1


def test_round_trip_of_example_text() -> None:
    text = (ROOT / "missions" / "demo.toml").read_text()
    s = parse_scenario(tomllib.loads(text), name="demo")
    assert len(s.teams) == 3 and s.simulation.speedup == 10 and s.simulation.emitter is not None
    assert len({v.sysid for _, v in s.all_vehicles()}) == 9
