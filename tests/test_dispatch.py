"""Issue 23 §1: where the next team goes. ``science.dispatch`` against an exhaustive grid search of sites
and the field's rule of thumb, judged on fresh posterior samples (not the ones it chose with), and the
``dispatch`` command on a store."""

from __future__ import annotations

import json
import math
import tomllib
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from aoa_rescue.cli import main
from aoa_rescue.ground.opening import remember
from aoa_rescue.plan.planning import plan_scenario
from aoa_rescue.plan.scenario import LatLon, load_scenario, parse_scenario
from aoa_rescue.science.dispatch import (
    Bearing,
    SearchArea,
    _information,
    expected_area_m2,
    posterior_samples,
    rule_of_thumb,
    suggest,
)
from aoa_rescue.simulation.synthetic import synthetic_reports
from aoa_rescue.store import Store

from .linkutil import ROOT

SIGMA_DEG = 0.5  # the next team's and the first's bearing σ
AREA = SearchArea(0.0, 0.0, 1500.0)


def _cases(n: int, seed: int, grid_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Per simulated first bearing (the truth uniform in the search area, 100 m–1.4 km from the first
    team at the centre): dispatch's expected area / the grid's best, and the rule's / dispatch's."""
    rng = np.random.default_rng(seed)
    g = np.arange(-AREA.radius_m, AREA.radius_m + 1.0, grid_m)
    grid = np.array([[e, n_] for e in g for n_ in g])
    grid = grid[AREA.allowed(grid)]
    to_grid, to_rule = [], []
    for _ in range(n):
        r, a = rng.uniform(100.0, 1400.0), rng.uniform(0.0, 2 * math.pi)
        b = math.degrees(math.atan2(r * math.sin(a), r * math.cos(a))) + rng.normal(0.0, SIGMA_DEG)
        first = Bearing(0.0, 0.0, b, SIGMA_DEG, 50.0, 2000.0)
        site = suggest([first], AREA, SIGMA_DEG, 50.0, 2000.0, 1, rng)[0]
        x = posterior_samples([first], AREA, 2000, rng)  # fresh samples: the judge's own
        J = _information([first], x)

        def judged(sites: np.ndarray, x: np.ndarray = x, J: np.ndarray = J) -> np.ndarray:
            return expected_area_m2(J, x, sites, SIGMA_DEG, 50.0, 2000.0, AREA.area_m2)

        best = float(judged(grid).min())
        mine = float(judged(np.array([[site.east_m, site.north_m]]))[0])
        rule = float(judged(rule_of_thumb([first], AREA, 300.0, rng)[None])[0])
        to_grid.append(mine / best)
        to_rule.append(rule / mine)
    return np.array(to_grid), np.array(to_rule)


def test_dispatch_is_near_the_grid_search_and_beats_the_rule_of_thumb() -> None:
    """6 first bearings, a 100 m grid (the slow tier: 200 bearings, a 50 m grid)."""
    to_grid, to_rule = _cases(6, seed=3, grid_m=100.0)
    assert to_grid.max() <= 1.10 and np.mean(to_rule) > 1.0, (to_grid, to_rule)


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_dispatch_on_200_first_bearings() -> None:
    """Issue 23 §1's check: on 200 simulated first bearings its site's expected 95 % area is at most 10 %
    above the best of an exhaustive 50 m grid of sites (judged on fresh samples) in every case, and the
    rule of thumb (across the first bearing, 300 m from the estimate) is worse on average and in most
    cases."""
    to_grid, to_rule = _cases(200, seed=5, grid_m=50.0)
    print(f"dispatch / grid: mean {to_grid.mean():.4f}, max {to_grid.max():.4f}; "
          f"rule / dispatch: mean {to_rule.mean():.3f}, min {to_rule.min():.3f}")  # fmt: skip
    assert to_grid.max() <= 1.10
    assert to_rule.mean() > 1.0 and np.mean(to_rule > 1.0) > 0.8


def test_a_no_go_area_and_the_search_area_bound_the_sites() -> None:
    """A site is never suggested in a no-go polygon nor outside the search area; more teams, in order,
    each shrink the expected area."""
    rng = np.random.default_rng(2)
    first = Bearing(0.0, 0.0, 45.0, 0.5, 50.0, 2000.0)
    free = suggest([first], AREA, 0.5, 50.0, 2000.0, 1, rng)[0]
    box = ((free.east_m - 200, free.north_m - 200), (free.east_m + 200, free.north_m - 200),
           (free.east_m + 200, free.north_m + 200), (free.east_m - 200, free.north_m + 200))  # fmt: skip
    fenced = replace(AREA, no_go=(box,))
    sites = suggest([first], fenced, 0.5, 50.0, 2000.0, 3, np.random.default_rng(2))
    pts = np.array([[s.east_m, s.north_m] for s in sites])
    assert fenced.allowed(pts).all()
    areas = [s.expected_area_m2 for s in sites]
    assert areas[0] > areas[1] > areas[2]
    with pytest.raises(ValueError, match="cross nowhere"):
        posterior_samples([first, Bearing(3000.0, 0.0, 90.0, 0.1, 50.0, 500.0)], AREA, 100, rng)


def _store(tmp_path: Path) -> tuple[Path, Path]:
    """A store holding ``single-trf``'s reports of one flight (the emitter 600 m away), as ``run`` keeps it."""
    s = load_scenario(ROOT / "missions" / "single-trf.toml")
    c = s.teams[0].center
    em = LatLon(c.lat_deg + 0.004, c.lon_deg + 0.0045)
    s = replace(s, simulation=replace(s.simulation, emitter=em))
    plan = plan_scenario(s)
    tp = plan.teams[0]
    db = tmp_path / "op" / "operation.db"
    db.parent.mkdir()
    with Store(db) as st:
        for r in synthetic_reports(tp.team, tp, em, s.simulation, np.random.default_rng(4)):
            st.add_report(r)
        remember(st, s, {tp.team.name: tp.stops})
    scenario = tmp_path / "single-trf.toml"
    scenario.write_text(s.source_text + "\n[search]\nradius_m = 1500\n")
    return scenario, db


def test_the_dispatch_command_prints_writes_and_plans(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    scenario, db = _store(tmp_path)
    assert main(["dispatch", str(scenario), "--store", str(db), "--teams", "2", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["bearings_used"] == ["alpha"] and len(doc["sites"]) == 2
    a1, a2 = (s["expected_area_m2"] for s in doc["sites"])
    assert doc["area_now_m2"] > a1 > a2 > 0
    assert all(20.0 < s["crossing_deg"] <= 90.0 for s in doc["sites"])
    geo = json.loads((db.parent / "dispatch.geojson").read_text())
    assert [f["properties"]["kind"] for f in geo["features"]] == ["suggested_site"] * 2 + ["posterior_mean"]
    assert "<Placemark>" in (db.parent / "dispatch.kml").read_text()
    fragment = (db.parent / "dispatch-teams.toml").read_text()
    whole = tomllib.loads(scenario.read_text() + "\n" + fragment)
    planned = plan_scenario(parse_scenario(whole, source="dispatched", name="dispatched"))
    assert [t.team.name for t in planned.teams] == ["alpha", "next-1", "next-2"]
    assert main(["dispatch", str(scenario), "--store", str(db)]) == 0
    assert "next team sites" in capsys.readouterr().out
    assert main(["dispatch", str(scenario), "--store", str(db), "--like", "zulu"]) == 2
    assert "--like 'zulu': not a team of the scenario" in capsys.readouterr().err
    assert main(["dispatch", str(scenario), "--store", str(tmp_path / "none.db")]) == 2
    assert "no such store" in capsys.readouterr().err
    assert main(["dispatch", str(scenario), "--store", str(db), "--teams", "0"]) == 2
    assert "--teams must be 1–10, got 0" in capsys.readouterr().err


async def test_the_live_suggestion_follows_the_bearings_and_is_accepted_or_dismissed(tmp_path: Path) -> None:
    """``ground.next_site``, what the console and the map page show: computed off the event loop for each
    new bearing, hidden once dismissed until a bearing changes, its files written when accepted."""
    from aoa_rescue.fusion.operation import fuse
    from aoa_rescue.ground.events import EventLog
    from aoa_rescue.ground.next_site import NextSite
    from aoa_rescue.ground.run import stored_estimate

    scenario_path, db = _store(tmp_path)
    s = load_scenario(scenario_path)
    flown, est = stored_estimate(db)
    log = EventLog()
    ns = NextSite(s, tmp_path / "out", log, refresh_s=0.0)
    empty = fuse(flown, [], {"alpha": 4})  # no bearing yet: nothing to suggest
    ns.update(empty)
    await ns.wait_idle()
    assert ns.shown() is None and ns.describe() is None
    assert not await ns.accept() and not ns.dismiss()  # said as warnings, nothing written
    assert [e.level for e in log.events] == ["warning", "warning"]
    ns.update(est)
    await ns.wait_idle()
    r = ns.shown()
    assert r is not None and r.used == ("alpha",) and len(r.sites) == 1
    assert r.sites[0].expected_area_m2 < r.now_area_m2
    line = ns.describe()
    assert line is not None and "next team's site" in line and "crossing at" in line and "→" in line
    assert ns.dismiss() and ns.shown() is None
    ns.update(est)  # the same bearing: still dismissed
    await ns.wait_idle()
    assert ns.shown() is None
    moved = replace(est, teams=tuple(replace(t, phi_rad=t.phi_rad + math.radians(5.0)) for t in est.teams))
    ns.update(moved)  # a changed bearing suggests again, from where it now points
    await ns.wait_idle()
    again = ns.shown()
    assert again is not None and again.sites[0] != r.sites[0]
    assert await ns.accept() and ns.accepted
    for name in ("dispatch.geojson", "dispatch.kml", "dispatch-teams.toml", "dispatch.png"):
        assert (tmp_path / "out" / name).is_file(), name
    assert "dispatch-teams.toml" in log.events[-1].text and log.events[-1].text.startswith("accepted: ")


def test_a_team_still_measuring_counts_as_it_will() -> None:
    """A second team already set up across the first bearing, no bearing yet: the third site is chosen
    for the fix after both have measured, and beats (judged so) the site that ignores the second."""
    from aoa_rescue.science.dispatch import Pending

    rng = np.random.default_rng(8)
    first = Bearing(0.0, 0.0, 40.0, SIGMA_DEG, 50.0, 2000.0)
    second = Pending(900.0, -200.0, SIGMA_DEG, 50.0, 2000.0)
    blind = suggest([first], AREA, SIGMA_DEG, 50.0, 2000.0, 1, np.random.default_rng(2))[0]
    aware = suggest([first], AREA, SIGMA_DEG, 50.0, 2000.0, 1, np.random.default_rng(2), pending=[second])[0]
    x = posterior_samples([first], AREA, 4000, rng)  # the judge's own samples
    J = _information([first], x) + _information(
        [Bearing(second.east_m, second.north_m, 0.0, second.std_deg, 50.0, 2000.0)], x
    )  # the information a bearing adds does not depend on its value: the second's, once measured

    def judged(site: object) -> float:
        c = np.array([[site.east_m, site.north_m]])  # type: ignore[attr-defined]
        return float(expected_area_m2(J, x, c, SIGMA_DEG, 50.0, 2000.0, AREA.area_m2)[0])

    assert judged(aware) < judged(blind)
    assert math.hypot(aware.east_m - blind.east_m, aware.north_m - blind.north_m) > 50.0


def test_live_suggestions_count_the_teams_still_measuring_and_a_store_read_later_does_not() -> None:
    from aoa_rescue.fusion.operation import fuse
    from aoa_rescue.ground.dispatch import suggest_next

    s = load_scenario(ROOT / "missions" / "demo.toml")
    plan = plan_scenario(s)
    tp = plan.teams[0]
    assert s.simulation.emitter is not None
    alpha = synthetic_reports(tp.team, tp, s.simulation.emitter, s.simulation, np.random.default_rng(5))
    est = fuse(s, alpha, {t.team.name: t.stops for t in plan.teams})  # bravo and charlie: no bearing yet
    live = suggest_next(s, s, est, measuring=True)
    later = suggest_next(s, s, est)
    assert live is not None and later is not None
    assert live.counted_measuring == ("bravo", "charlie") and later.counted_measuring == ()
    assert live.sites[0].expected_area_m2 < later.sites[0].expected_area_m2  # three bearings, not two
    assert later.to_json()["counted_as_measuring"] == []


async def test_the_live_suggestion_takes_the_newest_estimate_at_most_every_refresh(tmp_path: Path) -> None:
    """Estimates arriving while one is computed (in flight: every report moves a bearing a little): the
    newest is computed next, after ``refresh_s``; none in between, none lost."""
    from aoa_rescue.ground.events import EventLog
    from aoa_rescue.ground.next_site import NextSite
    from aoa_rescue.ground.run import stored_estimate

    scenario_path, db = _store(tmp_path)
    s = load_scenario(scenario_path)
    _, est = stored_estimate(db)
    ns = NextSite(s, tmp_path / "out", EventLog(), refresh_s=0.5)
    moved = [
        replace(est, teams=tuple(replace(t, phi_rad=t.phi_rad + math.radians(d)) for t in est.teams))
        for d in (0.0, 1.0, 2.0, 3.0)
    ]
    for e in moved:  # all at once: the first is computed, the last follows, the two between are skipped
        ns.update(e)
    await ns.wait_idle()
    r = ns.shown()
    assert r is not None and abs(r.picture.bearings[0].bearing_deg - moved[-1].teams[0].bearing_deg) < 1e-9  # type: ignore[union-attr]
