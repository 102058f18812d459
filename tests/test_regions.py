"""Issue 23 §2: the search area for the people on foot, the posterior's 50 % and 95 % regions.

With the truth drawn from the prior (uniform in the search area) and each team's bearing from the model,
a Bayesian region covers at exactly its level: the implementation's check, in the binomial band at 0.1 %.
On the report path (the teams' honest estimates from simulated reports, the demo's fixed emitter) the
95 % region covers at least its floor: the teams' near-field intervals are conservative by design."""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
import pytest
import takproto
from scipy import stats

from aoa_rescue.fusion.team import estimate_team
from aoa_rescue.geodesy import geodetic_to_enu
from aoa_rescue.ground.mapping import operation_geojson
from aoa_rescue.ground.tak import LINE_TYPE, cot_events
from aoa_rescue.plan.missions.output import prepare
from aoa_rescue.plan.planning import plan_scenario
from aoa_rescue.plan.scenario import load_scenario
from aoa_rescue.science.dispatch import Bearing, SearchArea
from aoa_rescue.science.region import posterior
from aoa_rescue.simulation.synthetic import synthetic_reports

from .linkutil import ROOT
from .test_exports import _estimate

AREA = SearchArea(0.0, 0.0, 1500.0)
SITES = ((0.0, 0.0), (600.0, -200.0))


def _band(n: int, p: float) -> tuple[float, float]:
    lo, hi = stats.binom.ppf([0.0005, 0.9995], n, p)
    return float(lo) / n, float(hi) / n


def _prior_draws(n: int, teams: int, seed: int) -> dict[float, float]:
    """Coverage of each level with the truth from the prior and σ 0.5° bearings from ``teams`` sites."""
    rng = np.random.default_rng(seed)
    inside = {0.5: 0, 0.95: 0}
    done = 0
    while done < n:
        r, a = 1500.0 * math.sqrt(rng.random()), rng.uniform(0.0, 2 * math.pi)
        truth = np.array([r * math.sin(a), r * math.cos(a)])
        bs = []
        for e, nn in SITES[:teams]:
            d = truth - (e, nn)
            rng_m = math.hypot(*d)
            if not 50.0 <= rng_m <= 2000.0:
                break
            bs.append(
                Bearing(e, nn, math.degrees(math.atan2(d[0], d[1])) + rng.normal(0.0, 0.5), 0.5, 50.0, 2000.0)
            )
        else:
            p = posterior(bs, AREA)
            for level in inside:
                inside[level] += bool(p.contains(truth[None], level)[0])
            done += 1
    return {k: v / n for k, v in inside.items()}


@pytest.mark.parametrize(
    ("teams", "n"),
    [(1, 120), pytest.param(1, 1000, marks=pytest.mark.slow), pytest.param(2, 1000, marks=pytest.mark.slow)],
)
def test_the_regions_cover_at_their_level_when_the_truth_is_drawn_from_the_prior(teams: int, n: int) -> None:
    cov = _prior_draws(n, teams, seed=teams + n)
    for level, c in cov.items():
        lo, hi = _band(n, level)
        assert lo <= c <= hi, (level, c, lo, hi)


def test_a_lone_wedge_and_two_crossing_bearings_and_an_ambiguous_one() -> None:
    """A lone bearing's 95 % region is its wedge ±1.96 σ over the search area (the analytic area within
    1 %); two bearings crossing make a region a few hundred m²; an ambiguous bearing two wedges."""
    lone = posterior([Bearing(0.0, 0.0, 40.0, 0.5, 50.0, 2000.0)], AREA).region(0.95)
    wedge = 1.959964 * math.radians(0.5) * (1500.0**2 - 50.0**2)
    assert lone.area_m2 == pytest.approx(wedge, rel=0.01) and len(lone.rings) == 1
    truth = np.array([600 * math.sin(math.radians(40)), 600 * math.cos(math.radians(40))])
    d = truth - SITES[1]
    two = posterior(
        [
            Bearing(0.0, 0.0, 40.0, 0.5, 50.0, 2000.0),
            Bearing(*SITES[1], math.degrees(math.atan2(*d)), 0.5, 50.0, 2000.0),
        ],
        AREA,
    )
    assert 100.0 < two.region(0.95).area_m2 < 2000.0 and two.region(0.5).area_m2 < two.region(0.95).area_m2
    assert (
        two.contains(truth[None], 0.95)[0]
        and not two.contains((truth + np.array([40.0, 0.0]))[None], 0.95)[0]
    )
    amb = posterior([Bearing(0.0, 0.0, 40.0, 0.5, 50.0, 2000.0, mirror_deg=130.0)], AREA).region(0.95)
    assert len(amb.rings) == 2 and amb.area_m2 == pytest.approx(2 * wedge, rel=0.02)
    with pytest.raises(ValueError, match="cross nowhere"):
        posterior(
            [Bearing(0.0, 0.0, 40.0, 0.5, 50.0, 2000.0), Bearing(3000.0, 0.0, 90.0, 0.1, 50.0, 500.0)], AREA
        )


def test_the_regions_are_in_the_exports_and_the_tak_feed() -> None:
    """The operation's GeoJSON (and so its KML and the map page) and the TAK feed carry the regions as
    closed polygons with their level and area."""
    ms = prepare(load_scenario(ROOT / "missions" / "demo.toml"))
    est = _estimate(ms, std_deg=0.5)
    feats = [f for f in operation_geojson(ms, est)["features"] if f["properties"]["kind"] == "search_area"]
    assert {f["properties"]["level"] for f in feats} == {0.5, 0.95}
    for f in feats:
        ring = f["geometry"]["coordinates"][0]
        assert ring[0] == ring[-1] and len(ring) > 8 and f["properties"]["area_m2"] > 0
    events = [
        takproto.parse_proto(e).cotEvent for e in cot_events(ms.scenario.teams, est, "op1", 90, ms.scenario)
    ]
    shapes = [e for e in events if e.uid.startswith("aoa-rescue-op1-search-")]
    assert len(shapes) == len(feats) and all(e.type == LINE_TYPE for e in shapes)
    for e in shapes:
        detail = ET.fromstring(f"<detail>{e.detail.xmlDetail}</detail>")
        links = [x.get("point") for x in detail.iter("link")]
        assert links[0] == links[-1] and 8 < len(links) <= 66 and detail.find("fillColor") is not None
        assert e.detail.contact.callsign.startswith("search area ")


@pytest.mark.slow
def test_the_95_percent_region_covers_on_the_report_path() -> None:
    """The demo's three teams, each its honest estimate from simulated reports (600 operations): the
    truth in the 95 % region at least the binomial floor at 0.1 % (measured 98.5 %); the 50 % region holds
    it more often than half the time (measured 68 %): conservative, as the teams' near-field intervals."""
    s = load_scenario(ROOT / "missions" / "demo.toml")
    plan, em = plan_scenario(s), s.simulation.emitter
    assert em is not None
    ref = s.teams[0].center
    te, tn, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
    truth = np.array([[float(te), float(tn)]])
    rng = np.random.default_rng(3)
    n, inside95, inside50 = 600, 0, 0
    for _ in range(n):
        bs = []
        for tp in plan.teams:
            e = estimate_team(tp.team, synthetic_reports(tp.team, tp, em, s.simulation, rng), tp.stops)
            c = tp.team.center
            se, sn, _ = geodetic_to_enu(c.lat_deg, c.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
            bs.append(
                Bearing(float(se), float(sn), e.bearing_deg, e.std_deg, 50.0, 2000.0, e.mirror_bearing_deg)
            )
        p = posterior(bs, AREA)
        inside95 += bool(p.contains(truth, 0.95)[0])
        inside50 += bool(p.contains(truth, 0.5)[0])
    assert inside95 / n >= _band(n, 0.95)[0] and inside50 / n > 0.5, (inside95 / n, inside50 / n)
