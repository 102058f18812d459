"""Fusion: pairing and its covariance, team estimates and the fix, checked for calibration (200 seeded operations)."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from aoa_rescue.fusion.fix import BearingLine, triangulate
from aoa_rescue.fusion.operation import fuse
from aoa_rescue.fusion.team import EstimateStatus, estimate_team, stacked, stop_data
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.plan.planning import ScenarioPlan, plan_scenario
from aoa_rescue.plan.scenario import LatLon, Scenario, TeamConfig, load_scenario
from aoa_rescue.science import estimators as E
from aoa_rescue.science.formation import trf
from aoa_rescue.science.measurement import ToaNoise, covariance, noisy_delays_m
from aoa_rescue.simulation.synthetic import synthetic_reports

from .linkutil import ROOT


@pytest.fixture(scope="module")
def demo() -> tuple[Scenario, ScenarioPlan]:
    s = load_scenario(ROOT / "missions" / "demo.toml")
    return s, plan_scenario(s)


def quiet(team: TeamConfig) -> TeamConfig:
    """The team with (almost) no ToA noise."""
    return replace(team, dtoa_sigma_m=1e-9)


def truth_bearing(s: Scenario, team: str) -> float:
    t = next(t for t in s.teams if t.name == team)
    em = s.simulation.emitter
    assert em is not None
    e, n, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, t.center.lat_deg, t.center.lon_deg)
    return math.degrees(math.atan2(float(e), float(n))) % 360.0


def test_design_estimators_equal_the_formation_ones() -> None:
    rng = np.random.default_rng(4)
    f = trf(10.7, 10.7, 4)
    noise = ToaNoise.matching(0.538)
    y = noisy_delays_m(f, 0.3, noise, rng)
    a, b = E.mle(f, y, noise), E.mle_design(f.design_matrix(), y.reshape(-1), covariance(f, noise))
    assert float(a.phi_rad) == pytest.approx(float(b.phi_rad), abs=1e-12)
    assert float(E.gls(f, y, noise).phi_rad) == pytest.approx(
        float(E.gls_design(f.design_matrix(), y.reshape(-1), covariance(f, noise)).phi_rad)
    )
    with pytest.raises(ValueError, match="positions_m must have shape"):
        E.mle_design(np.zeros(3), np.zeros(3), np.eye(3))


@pytest.mark.slow
def test_stop_covariance_matches_brute_force(demo: tuple[Scenario, ScenarioPlan]) -> None:
    """The analytic covariance of the pulse-averaged DToAs against 3000 simulated data sets."""
    s, plan = demo
    tp = plan.teams[0]
    rng = np.random.default_rng(8)
    ys = []
    for _ in range(3000):
        data = stop_data(tp.team, synthetic_reports(tp.team, tp, s.simulation.emitter, s.simulation, rng))  # type: ignore[arg-type]
        ys.append(stacked(tp.team, data)[1])
    _, _, C = stacked(tp.team, data)
    emp = np.cov(np.array(ys).T)
    assert np.allclose(emp, C, atol=0.15 * C[0, 0])
    assert emp[0, 1] == pytest.approx(C[0, 1], rel=0.25)  # the CR's shared error correlates the two ERs


def test_noise_free_operation_is_exact(demo: tuple[Scenario, ScenarioPlan]) -> None:
    """Without noise the spherical-model fix and the bearings at its range recover the truth."""
    s, plan = demo
    sim = s.simulation
    em = s.simulation.emitter
    assert em is not None
    reports = [
        r
        for tp in plan.teams
        for r in synthetic_reports(quiet(tp.team), tp, em, sim, np.random.default_rng(1))
    ]
    op = fuse(s, reports, {tp.team.name: tp.stops for tp in plan.teams})
    assert op.fix is not None
    ref = s.teams[0].center
    ex, ny, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
    assert math.hypot(op.fix.east_m - float(ex), op.fix.north_m - float(ny)) < 0.01
    for t in op.teams:
        assert math.remainder(t.bearing_deg - truth_bearing(s, t.team), 360.0) == pytest.approx(0.0, abs=1e-3)


def test_plane_wave_bias_falls_as_one_over_range_and_the_team_estimate_has_none() -> None:
    """The paper's plane wave is biased by the wavefront's curvature (the bias halves when the range
    doubles); the team's estimate, the spherical model with the range as a nuisance, is not."""
    s = load_scenario(ROOT / "missions" / "single-drf.toml")
    tp = plan_scenario(s).teams[0]
    c = tp.team.center
    sim = s.simulation
    bias, team_bias = [], []
    for r_m in (400.0, 800.0, 1600.0):
        lat, lon, _ = enu_to_geodetic(r_m * math.sin(1.0), r_m * math.cos(1.0), 0.0, c.lat_deg, c.lon_deg)
        far = LatLon(float(lat), float(lon))
        reports = synthetic_reports(quiet(tp.team), tp, far, sim, np.random.default_rng(1))
        pw = E.mle_design(*stacked(tp.team, stop_data(tp.team, reports)))
        est = estimate_team(tp.team, reports, tp.stops)
        e, n, _ = geodetic_to_enu(far.lat_deg, far.lon_deg, 0.0, c.lat_deg, c.lon_deg)
        truth = math.degrees(math.atan2(float(e), float(n)))
        bias.append(math.remainder(float(pw.bearing_deg) - truth, 360.0))
        team_bias.append(math.remainder(est.bearing_deg - truth, 360.0))
        assert est.estimator == "ml+range-profile"
    assert bias[0] / bias[1] == pytest.approx(2.0, rel=0.05) and bias[1] / bias[2] == pytest.approx(
        2.0, rel=0.05
    )
    assert abs(bias[0]) > 1.0 and max(abs(b) for b in team_bias) < 0.02  # reports round positions to 1 cm


def test_missing_stops_and_no_data(demo: tuple[Scenario, ScenarioPlan]) -> None:
    s, plan = demo
    tp = plan.teams[0]
    reports = synthetic_reports(
        tp.team,
        tp,
        s.simulation.emitter,
        s.simulation,
        np.random.default_rng(2),  # type: ignore[arg-type]
        skip_stops=frozenset({2, 3}),
    )
    est = estimate_team(tp.team, reports, tp.stops)
    assert est.status is EstimateStatus.ESTIMATE and est.stops_used == (0, 1) and est.missing_stops == (2, 3)
    assert "no data yet for stop(s) 3, 4" in est.warnings
    full = estimate_team(
        tp.team,
        synthetic_reports(
            tp.team,
            tp,
            s.simulation.emitter,
            s.simulation,  # type: ignore[arg-type]
            np.random.default_rng(2),
        ),
        tp.stops,
    )
    assert est.std_deg > full.std_deg  # honest: fewer stops, larger σ
    none = estimate_team(tp.team, [], tp.stops)
    assert none.status is EstimateStatus.NO_DATA and none.to_json()["bearing_deg"] is None


def test_triangulation_against_brute_force() -> None:
    rng = np.random.default_rng(3)
    origins = [(0.0, 0.0), (-300.0, 200.0), (100.0, 500.0)]
    target = np.array([250.0, 300.0])
    phis = [math.atan2(target[1] - o[1], target[0] - o[0]) + rng.normal(0, 0.004) for o in origins]
    lines = [BearingLine(f"t{i}", o, p, 0.004) for i, (o, p) in enumerate(zip(origins, phis, strict=True))]
    fix = triangulate(lines, LatLon(46.5, 6.6))
    xs, ys = np.meshgrid(
        np.linspace(fix.east_m - 5, fix.east_m + 5, 401), np.linspace(fix.north_m - 5, fix.north_m + 5, 401)
    )
    cost = sum(
        ((np.arctan2(ys - o[1], xs - o[0]) - p + np.pi) % (2 * np.pi) - np.pi) ** 2
        for o, p in zip(origins, phis, strict=True)
    )
    i = np.unravel_index(np.argmin(cost), cost.shape)
    assert (xs[i], ys[i]) == pytest.approx((fix.east_m, fix.north_m), abs=0.03)
    assert fix.converged and fix.ellipse.semi_major_m > fix.ellipse.semi_minor_m > 0
    with pytest.raises(ValueError, match="at least two"):
        triangulate(lines[:1], LatLon(46.5, 6.6))


def test_sensor_clock_offset_and_gnss_error() -> None:
    """A clock offset shifts every ToA by offset/c; a GNSS error moves the reported (not the true) position.
    The sensor is the flights' receiver (``SimulatedReceiver``) with its noise set by ``ReceiverNoise``."""
    from aoa_rescue.onboard.receivers import ReceiverNoise, SimulatedReceiver
    from aoa_rescue.plan.scenario import Role, VehicleConfig
    from aoa_rescue.report import Measurement
    from aoa_rescue.simulation.synthetic import ToaSensor

    s = load_scenario(ROOT / "missions" / "single-trf.toml")
    em = s.simulation.emitter
    assert em is not None
    v = VehicleConfig("er1", Role.EXPLORER, 2, "udpout:127.0.0.1:1", s.teams[0].vehicles[1].autopilot)
    out: list[Measurement] = []
    sensors = [
        ToaSensor(
            "alpha",
            v,
            SimulatedReceiver(em, s.simulation.pulse_period_s, 0.0, noise, (1,)),
            {5: 0},
            out.append,
        )
        for noise in (
            ReceiverNoise(1e-12),
            ReceiverNoise(1e-12, clock_offset_sigma_m=3.0),
            ReceiverNoise(1e-12, gnss_sigma_m=3.0),
        )
    ]
    for sensor in sensors:
        sensor.on_position(0.5, 46.519, 6.5669, 30.0, None)
        sensor.on_position(1.5, 46.519, 6.5669, 30.0, 5)
    a, b, c = out
    offset_m = sensors[1].clock_offset_m
    assert offset_m != 0.0 and abs(b.toa_ps - a.toa_ps - offset_m / 299_792_458.0 * 1e12) <= 1
    assert abs(c.toa_ps - a.toa_ps) <= 1 and (c.lat_deg, c.lon_deg) != (a.lat_deg, a.lon_deg)


def _pulse_report(reports: list, vehicle: str, stop: int, k: int):  # type: ignore[no-untyped-def,type-arg]
    """The k-th report of ``vehicle`` at ``stop``."""
    return [r for r in reports if r.vehicle == vehicle and r.stop == stop][k]


def test_a_gross_or_late_pulse_is_left_out_counted_and_said(demo: tuple[Scenario, ScenarioPlan]) -> None:
    """Issue 20 §4: an explorer's DToA of 300 km (its report first or last: the check is made once both
    are in) is dropped as impossible, a pulse 5 m late is rejected as an outlier, each is said, and the
    bearing hardly moves."""
    s, plan = demo
    tp = plan.teams[0]
    em = s.simulation.emitter
    assert em is not None
    reports = synthetic_reports(tp.team, tp, em, s.simulation, np.random.default_rng(8))
    clean = estimate_team(tp.team, reports, tp.stops)
    er = tp.team.explorers[0].name
    gross = _pulse_report(reports, er, 1, 2)
    late = _pulse_report(reports, er, 2, 1)
    bad = [
        replace(r, toa_ps=r.toa_ps - 10**12)  # 300 km
        if r is gross
        else replace(r, toa_ps=r.toa_ps + round(5.0 / 299_792_458.0 * 1e12))
        if r is late
        else r
        for r in reports
    ]
    for order in (bad, bad[::-1]):
        est = estimate_team(tp.team, order, tp.stops)
        assert "1 pulses dropped: their DToA exceeds the distance between the two receivers" in est.warnings
        assert any(w.startswith("1 of ") and "rejected as outliers" in w for w in est.warnings), est.warnings
        assert abs(math.remainder(est.bearing_deg - clean.bearing_deg, 360.0)) < 0.5 * clean.std_deg
        assert est.pulses_used == clean.pulses_used - 2
