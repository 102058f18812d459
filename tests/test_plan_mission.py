"""``plan-mission``: the committed example mission sets are current; JSON output; one-line errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from aoa_rescue.cli import plan_mission_main

ROOT = Path(__file__).resolve().parents[1]
TEXT_SUFFIXES = {".plan", ".waypoints", ".geojson", ".kml"}


@pytest.mark.parametrize("name", ["single-drf", "single-trf", "demo"])
def test_committed_mission_sets_are_current(
    name: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Regenerate each example; any difference means the committed files are stale (run `make missions`)."""
    assert plan_mission_main([str(ROOT / "missions" / f"{name}.toml"), "--out", str(tmp_path)]) == 0
    committed = ROOT / "missions" / name
    fresh = {p.name for p in tmp_path.iterdir()}
    assert fresh == {p.name for p in committed.iterdir()}, "file set differs"
    for p in sorted(tmp_path.iterdir()):
        if p.suffix in TEXT_SUFFIXES:
            assert p.read_text() == (committed / p.name).read_text(), f"{name}/{p.name} is stale"
    capsys.readouterr()


def test_json_summary(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert plan_mission_main([str(ROOT / "missions" / "demo.toml"), "--out", str(tmp_path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert set(doc["predicted_std_deg"]) == {"alpha", "bravo", "charlie"}
    assert len(doc["vehicles"]) == 9
    for v in doc["vehicles"]:
        assert set(v) >= {"team", "role", "sysid", "files", "items", "path_m", "flight_s"}
        assert all((tmp_path / f).exists() for f in v["files"])
    assert sorted(v["sysid"] for v in doc["vehicles"]) == list(range(1, 10))


def test_table_output(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert plan_mission_main([str(ROOT / "missions" / "single-trf.toml"), "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "predicted AoA σ" in out and "er2" in out


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[[team]]\nname = 'a'\n", "team[0].radius_m: is required"),
        ("seed = 'x'\n", "seed: must be an integer"),
    ],
)
def test_scenario_errors_are_lines_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], text: str, needle: str
) -> None:
    p = tmp_path / "s.toml"
    p.write_text(text)
    assert plan_mission_main([str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err
    assert all(line.startswith("plan-mission: error: ") for line in err.splitlines())
    assert not (tmp_path / "o").exists()


def test_safety_refusal_writes_nothing(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    text = (ROOT / "missions" / "single-trf.toml").read_text().replace("altitude_m = 30", "altitude_m = 130")
    p = tmp_path / "s.toml"
    p.write_text(text)
    assert plan_mission_main([str(p), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "safety: alpha/er1 (sysid 2) item 1: altitude 130 m (max_altitude_m = 120)" in err
    assert not (tmp_path / "o").exists()
