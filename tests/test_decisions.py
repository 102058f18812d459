"""In-flight decisions on the report path: a noise larger than planned widens the interval (and says so),
extends the plan, and every decision replays from the reports it rested on.

Statistical checks are properties of n seeded operations with binomial bands at α = 0.1 % two-sided
(``SyntheticStops``, the report path's statistics)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import stats

from aoa_rescue.fusion.team import NOISE_TEST_P, estimate_stops
from aoa_rescue.ground.decisions import (
    Decision,
    design,
    design_outcome,
    replay,
    same,
    terminate,
    termination_outcome,
)
from aoa_rescue.plan.planning import TeamPlan, plan_scenario
from aoa_rescue.plan.scenario import Scenario, TeamConfig, load_scenario
from aoa_rescue.report import ToaReport
from aoa_rescue.science.angles import bearing_deg_to_phi_rad
from aoa_rescue.simulation.synthetic import SyntheticStops, synthetic_reports

from .linkutil import ROOT
from .test_calibration import far_field

N = 2000
ALPHA = 0.001


def _single_trf() -> tuple[TeamConfig, TeamPlan, Scenario]:
    sc = load_scenario(ROOT / "missions" / "single-trf.toml")
    return sc.teams[0], plan_scenario(sc).teams[0], sc


def _band(p: float) -> tuple[float, float]:
    lo, hi = stats.binom.ppf([ALPHA / 2, 1 - ALPHA / 2], N, p)
    return float(lo) / N, float(hi) / N


@pytest.mark.slow
@pytest.mark.parametrize("factor", [1.0, 2.0])
def test_the_interval_stays_honest_when_the_noise_is_not_the_planned_one(factor: float) -> None:
    """True noise ``factor`` × the planned one, 2000 operations. At the planned noise the scatter test
    fires at its level (1 %); at twice it fires almost always, and the σ computed with the measured
    noise covers in the binomial(2000, 0.95) band where the planned σ alone covers 66 %
    (measured: fires 1.2 % / 97.6 %, covers 94.8 % / 95.0 %)."""
    plan, emitter, sc, truth_deg = far_field("single-trf")  # 100 km: the plane wave holds
    team = plan.team
    true = replace(team, dtoa_sigma_m=team.dtoa_sigma_m * factor)
    synth = SyntheticStops.of(true, plan, emitter, sc.simulation)
    phi_true = float(bearing_deg_to_phi_rad(truth_deg))
    rng = np.random.default_rng(20261217)
    z, z_planned, warned = [], [], 0
    for _ in range(N):
        data = synth.draw(rng)
        e = estimate_stops(team, data)
        warned += any("pulses scatter" in w for w in e.warnings)
        z.append(np.angle(np.exp(1j * (e.phi_rad - phi_true))) / e.std_rad)
        e0 = estimate_stops(team, [replace(d, scatter_m2=0.0) for d in data])  # no test: the planned σ
        z_planned.append(np.angle(np.exp(1j * (e0.phi_rad - phi_true))) / e0.std_rad)
    cov = float(np.mean(np.abs(np.array(z)) < 1.959964))
    cov_planned = float(np.mean(np.abs(np.array(z_planned)) < 1.959964))
    lo, hi = _band(0.95)
    assert lo <= cov <= hi, (cov, warned)
    if factor == 1.0:
        assert warned / N <= _band(NOISE_TEST_P)[1], warned
    else:
        assert warned / N > 0.97, warned
        assert cov_planned < 0.75, cov_planned


def _reports(team: TeamConfig, plan: TeamPlan, sc: Scenario, factor: float, seed: int) -> list[ToaReport]:
    assert sc.simulation.emitter is not None
    true = replace(team, dtoa_sigma_m=team.dtoa_sigma_m * factor)
    return synthetic_reports(true, plan, sc.simulation.emitter, sc.simulation, np.random.default_rng(seed))


@pytest.mark.slow
@pytest.mark.parametrize(("factor", "low", "high"), [(0.5, 0.0, 0.0), (2.0, 0.9, 1.0)])
def test_a_re_plan_extends_the_stops_only_when_the_noise_is_larger_than_planned(
    factor: float, low: float, high: float
) -> None:
    """After 2 stops, target 0.2°: at twice the planned noise the design adds stops (as many as the
    termination rule needs at the measured noise, within the geofence) unless σ̂ happens to fall below
    the planned noise (ν = 16: 1 seed in 50 here); at half the noise it adds none. 50 seeds each. (For
    the plan's own 0.5° one re-planned stop is enough even at 1.5×: its explorers on opposite sides of
    the bearing cancel the CR's shared error, 3× the information of explorers side by side.)"""
    team, plan, sc = _single_trf()
    K = plan.stops
    X = plan.stops_en_m
    extended = 0
    for seed in range(50):
        reports = _reports(team, plan, sc, factor, seed)
        d = design(team, reports, 1, X[1], X[2:], 0.2, 40)
        assert d is not None and d.stops_en_m.shape[1:] == (2, 2)
        assert (d.extended > 0) == (d.sigma_hat_m > team.dtoa_sigma_m), (seed, d)
        extended += d.extended > 0
        assert len(d.stops_en_m) == K - 2 + d.extended
        radii = np.linalg.norm(d.stops_en_m, axis=2)
        want = team.radius_m + team.step_m * np.arange(2, 2 + len(radii))
        np.testing.assert_allclose(radii, np.repeat(want[:, None], 2, axis=1), rtol=1e-9)
    assert low <= extended / 50 <= high, extended


def test_an_extension_is_bounded_and_says_when_the_target_stays_out_of_reach() -> None:
    team, plan, sc = _single_trf()
    X = plan.stops_en_m
    reports = _reports(team, plan, sc, 8.0, 3)
    d = design(team, reports, 1, X[1], X[2:], 0.05, 6)
    assert d is not None and d.short and len(d.stops_en_m) == 6 - 2


def test_decisions_replay_from_the_reports_they_rested_on() -> None:
    """A decision recorded with the first n reports replays to the same outcome from a store holding
    more (what came after it is not looked at); a record whose outcome was altered does not."""
    team, plan, sc = _single_trf()
    X = plan.stops_en_m
    reports = _reports(team, plan, sc, 2.0, 11)
    held = [r for r in reports if r.role == "center" or r.stop <= 1]
    later = [r for r in reports if r not in held]
    t = Decision(
        "termination",
        team.name,
        1,
        len(held),
        0.5,
        outcome=termination_outcome(terminate(team, held, 1, 0.5)),
    )
    r = Decision(
        "replan", team.name, 1, len(held), 0.2, X[1].tolist(), X[2:].tolist(), 40,
        design_outcome(design(team, held, 1, X[1], X[2:], 0.2, 40)),
    )  # fmt: skip
    stored = held + later
    for dec in (t, r):
        back = Decision.from_json(dec.to_json())
        assert back == dec
        assert same(back.outcome, replay(team, back, stored))
    assert r.outcome["extended"] > 0
    bent = replace(t, outcome={**t.outcome, "met": not t.outcome["met"]})
    assert not same(bent.outcome, replay(team, bent, stored))
    with pytest.raises(ValueError, match="not a decision record"):
        Decision.from_json('{"kind": "replan"}')
