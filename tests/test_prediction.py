"""The one predicted σ: the fusion's own covariance, the pulses per stop counted, and what simulated
operations actually give (the fast synthetic path, which has the report path's statistics)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from aoa_rescue.fusion.team import StopData, estimate_stops, stacked
from aoa_rescue.geodesy import enu_to_geodetic
from aoa_rescue.plan.planning import plan_scenario, plan_team
from aoa_rescue.plan.scenario import LatLon, load_scenario
from aoa_rescue.science.prediction import bearing_information, predicted_std_deg, stop_covariance
from aoa_rescue.simulation.synthetic import SyntheticStops

from .linkutil import ROOT

Z_CLT = 3.29  # two-sided 0.1 % band of a mean of n iid draws: ± Z·sd/√n


def test_the_prediction_uses_the_fusions_covariance() -> None:
    s = load_scenario(ROOT / "missions" / "single-trf.toml")
    team = replace(s.teams[0], gnss_sigma_m=0.2, clock_offset_sigma_m=0.1)
    tp = plan_team(team, 1, 1.0)
    K, M = tp.stops, len(team.explorers)
    names = tuple(v.name for v in team.explorers)
    pulses = [5, 3, 4, 5][:K]
    data = [
        StopData(k, names, tp.stops_en_m[k], np.zeros(M), (frozenset(range(pulses[k])),) * M, np.zeros((M, 3)), np.zeros((M, 3)))
        for k in range(K)
    ]  # fmt: skip
    P, _, C = stacked(team, data)
    mine = stop_covariance(K, M, pulses, team.dtoa_sigma_m, 0.2, 0.1)
    assert np.allclose(C, mine, rtol=1e-12, atol=0.0)
    assert np.allclose(bearing_information(P, C), bearing_information(tp.stops_en_m.reshape(-1, 2), mine))
    # more pulses per stop: σ falls as 1/√P only without the clock offset (which no averaging removes)
    one = predicted_std_deg(tp.stops_en_m, 1, team.dtoa_sigma_m)
    assert predicted_std_deg(tp.stops_en_m, 4, team.dtoa_sigma_m) == pytest.approx(one / 2, rel=1e-9)
    assert predicted_std_deg(tp.stops_en_m, 4, team.dtoa_sigma_m, 0, 0.3) > one / 2 * 1.05
    assert math.isinf(predicted_std_deg(tp.stops_en_m[:0], 1, team.dtoa_sigma_m))


@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "noise"),
    [("single-drf", {}), ("single-trf", {"gnss_sigma_m": 0.2, "clock_offset_sigma_m": 0.1})],
)
def test_the_prediction_is_what_simulated_operations_give(name: str, noise: dict[str, float]) -> None:
    """n = 2000 operations, each toward a bearing drawn uniformly, far field, 5 pulses per stop: the mean
    squared error and the mean printed σ² (its t level undone) both match the predicted σ² within the
    CLT band (0.1 %)."""
    s = load_scenario(ROOT / "missions" / f"{name}.toml")
    tp = plan_scenario(s).teams[0]
    team = replace(tp.team, range_min_m=5e4, range_max_m=2e5, **noise)  # the far field the emitter is in
    tp = replace(tp, team=team)
    assert tp.pulses_per_stop == int(team.hover_s // s.simulation.pulse_period_s) == 5
    want = tp.predicted_std_deg**2
    rng = np.random.default_rng(41)
    n = 2000
    err2, printed2 = np.empty(n), np.empty(n)
    c = team.center
    for i in range(n):
        b = rng.uniform(0.0, 2.0 * math.pi)
        lat, lon, _ = enu_to_geodetic(1e5 * math.sin(b), 1e5 * math.cos(b), 0.0, c.lat_deg, c.lon_deg)
        gen = SyntheticStops.of(team, tp, LatLon(float(lat), float(lon)), s.simulation)
        e = estimate_stops(team, gen.draw(rng), tp.stops)
        err2[i] = math.remainder(e.bearing_deg - math.degrees(b), 360.0) ** 2
        # the printed σ is the interval's half-width / 1.96 with σ̂ and a t level: undo the level
        printed2[i] = (e.std_deg * 1.959963984540054 / float(stats.t.ppf(0.975, e.noise_dof))) ** 2
    for got in (err2, printed2):
        band = Z_CLT * got.std(ddof=1) / math.sqrt(n)
        assert abs(got.mean() - want) < band, (name, got.mean(), want, band)


def test_a_target_is_met_by_the_one_prediction_everywhere() -> None:
    """``target_std_deg`` picks the smallest K whose prediction (pulses counted) meets it; the console's
    plan line after the last stop is the same number as plan-mission's."""
    s = load_scenario(ROOT / "missions" / "single-trf.toml")
    team = replace(s.teams[0], stops=None, target_std_deg=0.5)
    tp = plan_team(team, 1, s.simulation.pulse_period_s)
    assert tp.predicted_std_deg <= 0.5
    shorter = plan_team(
        replace(team, stops=tp.stops - 1, target_std_deg=None), 1, s.simulation.pulse_period_s
    )
    assert shorter.predicted_std_deg > 0.5
    assert tp.std_by_stop_deg()[-1] == tp.predicted_std_deg
    assert tp.std_by_stop_deg([5] * tp.stops) == tp.std_by_stop_deg()
    fewer = tp.std_by_stop_deg([1] * tp.stops)  # one pulse heard per stop: the plan says it is worse
    assert fewer[-1] > tp.predicted_std_deg * 2
