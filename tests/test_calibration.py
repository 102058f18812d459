"""Calibration as a property: thousands of seeded operations on the fast synthetic path, bands from quantiles.

Each test draws n operations (``SyntheticStops``, the same statistics as the report path: see
``test_synthetic_stops_match_the_report_path``) and checks, at a two-sided false-alarm rate of 0.1 % each:
the coverage of the 95 % interval against the binomial(n, 0.95) band, the mean of z = (estimate − truth)/σ
against ±3.29/√n, and var(z) against the χ²(n − 1)/(n − 1) band. The bands are narrow enough to fail a σ
off by 12 % (checked below). Figures are in ``docs/reports.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest
from scipy import stats

from aoa_rescue.fusion.fix import level_2d
from aoa_rescue.fusion.operation import fuse_stops
from aoa_rescue.fusion.team import (
    Z95,
    PulseGroup,
    StopData,
    averaged,
    estimate_stops,
    estimate_team,
    stacked,
    stop_data,
)
from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu
from aoa_rescue.plan.planning import TeamPlan, plan_scenario
from aoa_rescue.plan.scenario import LatLon, Scenario, load_scenario
from aoa_rescue.science.estimators import mle_design
from aoa_rescue.science.formation import trf
from aoa_rescue.simulation.synthetic import SyntheticStops, synthetic_reports

from .linkutil import ROOT
from .test_fusion import truth_bearing

ALPHA = 0.001  # per check, two-sided
N_TEAM = 4000  # operations per team-level test
N_OPERATION = 1500  # operations for the three-team test (each with a fix)


@dataclass(frozen=True)
class Band:
    """Acceptance bands for n trials."""

    n: int

    @property
    def coverage(self) -> tuple[float, float]:
        lo, hi = stats.binom.ppf([ALPHA / 2, 1 - ALPHA / 2], self.n, 0.95)
        return float(lo) / self.n, float(hi) / self.n

    @property
    def mean(self) -> float:
        return float(stats.norm.ppf(1 - ALPHA / 2)) / math.sqrt(self.n)

    @property
    def var(self) -> tuple[float, float]:
        lo, hi = stats.chi2.ppf([ALPHA / 2, 1 - ALPHA / 2], self.n - 1)
        return float(lo) / (self.n - 1), float(hi) / (self.n - 1)

    def problems(self, z: np.ndarray) -> list[str]:
        """What is outside its band (empty: calibrated)."""
        out = []
        cov = float(np.mean(np.abs(z) < 1.959964))
        lo, hi = self.coverage
        if not lo <= cov <= hi:
            out.append(f"coverage {cov:.4f} outside [{lo:.4f}, {hi:.4f}]")
        if abs(float(z.mean())) > self.mean:
            out.append(f"mean z {z.mean():+.4f} outside ±{self.mean:.4f}")
        v = float(z.var(ddof=1))
        vlo, vhi = self.var
        if not vlo <= v <= vhi:
            out.append(f"var z {v:.4f} outside [{vlo:.4f}, {vhi:.4f}]")
        return out


def far_field(name: str, **noise: float) -> tuple[TeamPlan, LatLon, Scenario, float]:
    """A team and an emitter 100 km away (the paper's plane-wave model holds: the scenario says 50–200 km, where
    its bias is below 0.3 σ), with the team's noise model."""
    s = load_scenario(ROOT / "missions" / f"{name}.toml")
    tp = plan_scenario(s).teams[0]
    tp = replace(tp, team=replace(tp.team, range_min_m=5e4, range_max_m=2e5, **noise))
    c = tp.team.center
    lat, lon, _ = enu_to_geodetic(1e5 * math.sin(0.7), 1e5 * math.cos(0.7), 0.0, c.lat_deg, c.lon_deg)
    return tp, LatLon(float(lat), float(lon)), s, math.degrees(0.7)


def team_z(tp: TeamPlan, emitter: LatLon, s: Scenario, truth_deg: float, n: int, seed: int) -> np.ndarray:
    gen = SyntheticStops.of(tp.team, tp, emitter, s.simulation)
    rng = np.random.default_rng(seed)
    z = np.empty(n)
    for i in range(n):
        e = estimate_stops(tp.team, gen.draw(rng), tp.stops)
        z[i] = math.remainder(e.bearing_deg - truth_deg, 360.0) / e.std_deg
    return z


@pytest.mark.parametrize("name", [pytest.param("single-drf", marks=pytest.mark.slow), "single-trf"])
def test_far_field_bearings_are_calibrated(name: str) -> None:
    tp, em, s, truth = far_field(name)
    z = team_z(tp, em, s, truth, N_TEAM, seed=31)
    assert Band(N_TEAM).problems(z) == []
    # the bands have power: the same estimates with σ 12 % too large (or too small) are refused
    assert Band(N_TEAM).problems(z / 1.12) and Band(N_TEAM).problems(z * 1.12)


@pytest.mark.slow
def test_gnss_error_and_clock_offsets_are_in_the_covariance() -> None:
    """Reported positions off by 0.3 m per axis and clocks off by 0.3 m (as lengths): still calibrated; the
    same data judged as if those errors were not there is not (the intervals would be too narrow)."""
    noise = {"gnss_sigma_m": 0.3, "clock_offset_sigma_m": 0.3}
    tp, em, s, truth = far_field("single-trf", **noise)
    z = team_z(tp, em, s, truth, N_TEAM, seed=32)
    assert Band(N_TEAM).problems(z) == []
    naive = replace(tp.team, gnss_sigma_m=0.0, clock_offset_sigma_m=0.0)
    gen, rng = SyntheticStops.of(tp.team, tp, em, s.simulation), np.random.default_rng(32)
    zn = np.array(
        [
            math.remainder((e := estimate_stops(naive, gen.draw(rng), tp.stops)).bearing_deg - truth, 360.0)
            / e.std_deg
            for _ in range(N_TEAM)
        ]
    )
    assert np.mean(np.abs(zn) < 1.96) < Band(N_TEAM).coverage[0]


@pytest.mark.slow
@pytest.mark.parametrize("timing_ns", [0.5, 1.0, 3.0])
def test_the_time_transfer_error_is_in_the_plan_and_the_interval(timing_ns: float) -> None:
    """Issue 20 §5: each receiver's PPS edges jitter by ``timing_ns`` after qErr (0.15–0.9 m of range;
    the designed DToA σ is 0.54 m), through the 8-edge fit (``science.timing``). 2,000 seeded operations
    of ``single-trf`` (far field): coverage, mean and variance of z in their bands at 0.1 %; the planned
    σ, which now carries the timing term, is what the operations print (within 10 %); the same data
    judged without the timing term covers below the band (88 % at 1 ns, 73 % at 3 ns)."""
    n = 2000
    tp, em, s, truth = far_field("single-trf", timing_sigma_ns=timing_ns)
    gen = SyntheticStops.of(tp.team, tp, em, s.simulation)
    rng = np.random.default_rng(41)
    naive = replace(tp.team, timing_sigma_ns=0.0)
    z, zn, printed = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        data = gen.draw(rng)
        e, en = estimate_stops(tp.team, data, tp.stops), estimate_stops(naive, data, tp.stops)
        z[i] = math.remainder(e.bearing_deg - truth, 360.0) / e.std_deg
        zn[i] = math.remainder(en.bearing_deg - truth, 360.0) / en.std_deg
        printed[i] = e.std_deg
    assert Band(n).problems(z) == []
    assert float(np.median(printed)) == pytest.approx(tp.predicted_std_deg, rel=0.1)
    if timing_ns >= 1.0:
        assert np.mean(np.abs(zn) < Z95) < Band(n).coverage[0]


@pytest.mark.slow
def test_the_time_transfer_error_on_the_report_path() -> None:
    """The agents' receiver (``SimulatedReceiver``: one jittered PPS edge per GNSS second, each arrival
    through the fit of its last eight) makes the reports; its stops are only two pulses apart and the
    CR's arrivals of consecutive stops share edges, which the model takes as independent. 2,000
    operations at 3 ns: coverage in the binomial band at 0.1 % (measured 94.75 %, var z 1.03)."""
    n = 2000
    tp, em, s, truth = far_field("single-trf", timing_sigma_ns=3.0)
    rng = np.random.default_rng(5)
    z = np.empty(n)
    for i in range(n):
        e = estimate_team(tp.team, synthetic_reports(tp.team, tp, em, s.simulation, rng), tp.stops)
        z[i] = math.remainder(e.bearing_deg - truth, 360.0) / e.std_deg
    lo, hi = Band(n).coverage
    assert lo <= float(np.mean(np.abs(z) < Z95)) <= hi


@pytest.mark.slow
@pytest.mark.parametrize("name", ["single-drf", "single-trf"])
@pytest.mark.parametrize("range_m", [150.0, 600.0])
def test_the_time_transfer_error_near_the_emitter(name: str, range_m: float) -> None:
    """The near field with a 1 ns PPS (2,000 operations): the printed interval (the range unknown in
    50 m–2 km) still covers, at least the binomial floor at 0.1 %."""
    tp, em, s, truth = near(name, range_m, timing_sigma_ns=1.0)
    n = 2000
    cov, width, _ = coverage(tp, em, s, truth, n, seed=int(range_m) + 11)
    assert cov >= Band(n).coverage[0], (cov, width)


@pytest.mark.slow
def test_operation_bearings_and_fix_are_calibrated_with_every_noise_on() -> None:
    """The demo's three teams 300–630 m from the emitter, GNSS error and clock offsets on: each bearing
    (spherical model at the fix's range) and the 95 % fix ellipse."""
    s0 = load_scenario(ROOT / "missions" / "demo.toml")
    s = replace(s0, teams=tuple(replace(t, gnss_sigma_m=0.2, clock_offset_sigma_m=0.2) for t in s0.teams))
    plan = plan_scenario(s)
    em = s.simulation.emitter
    assert em is not None
    K = {tp.team.name: tp.stops for tp in plan.teams}
    ref = s.teams[0].center
    local = {tp.team.name: SyntheticStops.of(tp.team, tp, em, s.simulation) for tp in plan.teams}
    common = {tp.team.name: SyntheticStops.of(tp.team, tp, em, s.simulation, ref) for tp in plan.teams}
    truth = {t.name: truth_bearing(s, t.name) for t in s.teams}
    ex, ny, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
    rng = np.random.default_rng(33)
    z: dict[str, list[float]] = {k: [] for k in truth}
    m2 = []
    for _ in range(N_OPERATION):
        # one operation: the same draws seen in each team's frame and in the common one
        seeds = rng.integers(2**63, size=len(local))
        loc = {n: g.draw(np.random.default_rng(sd)) for (n, g), sd in zip(local.items(), seeds, strict=True)}
        com = {n: common[n].draw(np.random.default_rng(sd)) for n, sd in zip(local, seeds, strict=True)}
        op = fuse_stops(s, loc, lambda t, com=com: com[t.name], K)  # type: ignore[misc]
        for te in op.teams:
            z[te.team].append(math.remainder(te.bearing_deg - truth[te.team], 360.0) / te.std_deg)
        assert op.fix is not None
        m2.append(op.fix.mahalanobis2(float(ex), float(ny)) / level_2d(op.fix.dof))
    band = Band(N_OPERATION)
    for team, values in z.items():
        assert band.problems(np.array(values)) == [], team
    lo, hi = band.coverage
    assert lo <= float(np.mean(np.array(m2) < 1.0)) <= hi  # inside the printed 95 % ellipse


@pytest.mark.slow
def test_synthetic_stops_match_the_report_path() -> None:
    """The fast path is the report path without the reports: equal without noise, the same covariance with."""
    s = load_scenario(ROOT / "missions" / "demo.toml")
    tp = plan_scenario(s).teams[1]
    em = s.simulation.emitter
    assert em is not None
    ref = s.teams[0].center
    quiet = replace(tp.team, dtoa_sigma_m=1e-9)
    a = stop_data(quiet, synthetic_reports(quiet, tp, em, s.simulation, np.random.default_rng(1)), ref)
    b = SyntheticStops.of(quiet, tp, em, s.simulation, ref).draw(np.random.default_rng(1))
    for x, y in zip(a, b, strict=True):
        assert x.explorers == y.explorers and [len(p) for p in x.pulses] == [len(p) for p in y.pulses]
        for f in ("dtoa_m", "positions_m", "er_enu_m", "cr_enu_m"):
            assert np.allclose(getattr(x, f), getattr(y, f), atol=1e-3), f  # the wire rounds to 0.1 mm
    noisy = replace(tp.team, gnss_sigma_m=0.3, clock_offset_sigma_m=0.3)
    rng = np.random.default_rng(2)
    ys_reports = [
        stacked(noisy, stop_data(noisy, synthetic_reports(noisy, tp, em, s.simulation, rng)))[1]
        for _ in range(1500)
    ]
    gen = SyntheticStops.of(noisy, tp, em, s.simulation)
    ys_fast = [stacked(noisy, gen.draw(rng))[1] for _ in range(1500)]
    C = stacked(noisy, gen.draw(rng))[2]
    for ys in (ys_reports, ys_fast):
        emp = np.cov(np.array(ys).T)
        # the sample covariance of 1500 draws is within ~4 % (1σ) of C; 0.2·C[0, 0] is > 5σ
        assert np.allclose(emp, C, atol=0.2 * C[0, 0])
        assert emp[0, 2] == pytest.approx(C[0, 2], rel=0.35)  # the clock offsets correlate the stops


def _without(data: list, explorer: str) -> list:  # type: ignore[type-arg]
    """The stops as the ground has them when ``explorer`` sent nothing (its agent down, a wrong key)."""
    out = []
    for d in data:
        keep = [i for i, n in enumerate(d.explorers) if n != explorer]
        if keep:
            out.append(
                replace(
                    d,
                    explorers=tuple(d.explorers[i] for i in keep),
                    positions_m=d.positions_m[keep],
                    dtoa_m=d.dtoa_m[keep],
                    pulses=tuple(d.pulses[i] for i in keep),
                    er_enu_m=d.er_enu_m[keep],
                    cr_enu_m=d.cr_enu_m[keep],
                    scatter_dof=d.scatter_dof // len(d.explorers) * len(keep),
                    scatter_m2=d.scatter_m2 * len(keep) / len(d.explorers),
                )
            )
    return out


N_AMBIGUITY = 2000


def quadrature(tp: TeamPlan) -> TeamPlan:
    """The team flying the paper's quadrature TRF with radial steps (each explorer on one line)."""
    return replace(tp, stops_en_m=trf(tp.team.radius_m, tp.team.step_m, tp.stops).stops_m.copy())


@pytest.mark.slow
@pytest.mark.parametrize("silent", ["er1", "er2"])
def test_a_team_that_lost_an_explorer_says_both_candidates(silent: str) -> None:
    """Issue 20 §2: a TRF whose explorer's reports never arrive printed a bearing mirrored about the other
    explorer's line with ``ambiguous: false`` (318.9° ± 0.44° for a true 41.8°). Now, over 2,000 seeded
    operations each of the paper's quadrature design (GNSS error on): the whole team is never called
    ambiguous; with one explorer silent it always is, it names the silent explorer, and the truth is
    inside the 95 % interval of one of its two candidates at least as often as the binomial(2000, 0.95)
    band's floor (0.1 %): the union of the two intervals is the claim. The opposed design that the planner flies
    keeps one bearing with either explorer silent: its lone explorer visits two lines."""
    tp, em, s, truth = far_field("single-trf", gnss_sigma_m=0.05)
    tp = quadrature(tp)
    gen = SyntheticStops.of(tp.team, tp, em, s.simulation)
    rng = np.random.default_rng(20)
    whole_amb = lost_amb = covered = 0
    named = True
    for _ in range(N_AMBIGUITY):
        data = gen.draw(rng)
        whole_amb += estimate_stops(tp.team, data, tp.stops).ambiguous
        e = estimate_stops(tp.team, _without(data, silent), tp.stops)
        lost_amb += e.ambiguous
        named &= any(w.startswith("AMBIGUOUS") and f"no reports from {silent}" in w for w in e.warnings)
        z = min(abs(math.remainder(c.bearing_deg - truth, 360.0)) / c.std_deg for c in e.candidates())
        covered += z < 1.959964
    assert whole_amb == 0 and lost_amb == N_AMBIGUITY and named
    lo, _ = Band(N_AMBIGUITY).coverage
    assert lo <= covered / N_AMBIGUITY <= 0.998, covered / N_AMBIGUITY


def test_a_quadrature_team_without_an_explorer_is_said_ambiguous() -> None:
    """The quick tier's case of the slow test above: 200 operations, er2 silent."""
    tp, em, s, _ = far_field("single-trf")
    tp = quadrature(tp)
    gen, rng = SyntheticStops.of(tp.team, tp, em, s.simulation), np.random.default_rng(22)
    for _ in range(200):
        e = estimate_stops(tp.team, _without(gen.draw(rng), "er2"), tp.stops)
        assert e.ambiguous and any("no reports from er2" in w for w in e.warnings)


@pytest.mark.parametrize("silent", ["er1", pytest.param("er2", marks=pytest.mark.slow)])
def test_the_opposed_design_keeps_one_bearing_without_an_explorer(silent: str) -> None:
    """With the planner's design one explorer's stops lie on two perpendicular lines: no mirror, and the
    one interval left covers (600 operations, band at 0.1 %)."""
    tp, em, s, truth = far_field("single-trf")
    gen = SyntheticStops.of(tp.team, tp, em, s.simulation)
    rng = np.random.default_rng(21)
    n, amb, covered = 600, 0, 0
    for _ in range(n):
        e = estimate_stops(tp.team, _without(gen.draw(rng), silent), tp.stops)
        amb += e.ambiguous
        covered += abs(math.remainder(e.bearing_deg - truth, 360.0)) <= Z95 * e.std_deg
    lo, hi = Band(n).coverage
    assert amb == 0 and lo <= covered / n <= hi, (amb, covered / n)


def near(name: str, range_m: float, **team: object) -> tuple[TeamPlan, LatLon, Scenario, float]:
    """A lone team and an emitter ``range_m`` away on the ground, bearing 40°, the scenario's default
    range span (50 m–2 km) and ground height tolerance (±10 m)."""
    s = load_scenario(ROOT / "missions" / f"{name}.toml")
    s = replace(s, teams=(replace(s.teams[0], **team),))
    tp = plan_scenario(s).teams[0]
    c, b = tp.team.center, math.radians(40.0)
    lat, lon, _ = enu_to_geodetic(range_m * math.sin(b), range_m * math.cos(b), 0.0, c.lat_deg, c.lon_deg)
    return tp, LatLon(float(lat), float(lon)), s, 40.0


def coverage(
    tp: TeamPlan, em: LatLon, s: Scenario, truth: float, n: int, seed: int, noise: float = 1.0
) -> tuple[float, float, float]:
    """(coverage of the printed 95 % interval, mean half-width °, the plane wave's coverage) over n operations."""
    gen = replace(SyntheticStops.of(tp.team, tp, em, s.simulation), noise_factor=noise)
    rng = np.random.default_rng(seed)
    inside = pw_inside = 0
    width = 0.0
    for _ in range(n):
        data = gen.draw(rng)
        e = estimate_stops(tp.team, data, tp.stops)
        inside += abs(math.remainder(e.bearing_deg - truth, 360.0)) <= Z95 * e.std_deg
        width += Z95 * e.std_deg / n
        pw = mle_design(*stacked(tp.team, data))
        pw_inside += abs(math.remainder(float(pw.bearing_deg) - truth, 360.0)) <= Z95 * float(pw.std_deg)
    return inside / n, width, pw_inside / n


N_NEAR_QUICK = 200


@pytest.mark.parametrize("range_m", [pytest.param(150.0, marks=pytest.mark.slow), 600.0])
def test_a_lone_team_near_the_emitter_prints_an_interval_that_covers(range_m: float) -> None:
    """Issue 20 §1: ``single-trf`` (K = 4) with the transmitter 150 m and 600 m away, flying the paper's
    quadrature design. Its plane-wave interval covered 0 % here; the printed one (the spherical model,
    the range unknown in 50 m–2 km, the ground's height ±10 m) covers at least the binomial(n, 0.95)
    floor at 0.1 %, and says the range is unknown. The planner's opposed design covers too, ≥ 3×
    narrower. The sweep of ranges, formations and noises is the slow tier's."""
    tp, em, s, truth = near("single-trf", range_m, stops=4, target_std_deg=None)
    cov_o, width_o, _ = coverage(tp, em, s, truth, N_NEAR_QUICK, seed=int(range_m))
    tp = quadrature(tp)
    cov, width, pw = coverage(tp, em, s, truth, N_NEAR_QUICK, seed=int(range_m))
    assert min(cov, cov_o) >= Band(N_NEAR_QUICK).coverage[0], (cov, width, cov_o, width_o)
    assert pw < 0.5  # the old interval, on the same data, is wrong
    assert width_o < width / 3
    e = estimate_stops(
        tp.team, SyntheticStops.of(tp.team, tp, em, s.simulation).draw(np.random.default_rng(1)), 4
    )
    assert any(w.startswith("range 50 m–2 km unknown: ±") for w in e.warnings), e.warnings


@pytest.mark.slow
@pytest.mark.parametrize("name", ["single-drf", "single-trf"])
@pytest.mark.parametrize("range_m", [50.0, 100.0, 150.0, 300.0, 600.0, 1000.0, 2000.0])
def test_lone_team_coverage_at_every_range(name: str, range_m: float) -> None:
    """Issue 20 §1 and §3 at every range of a rescue: 2,000 seeded operations per case, the team's
    planned K, the range unknown in 50 m–2 km; coverage ≥ the binomial(2000, 0.95) floor at 0.1 %."""
    tp, em, s, truth = near(name, range_m)
    n = 2000
    cov, width, pw = coverage(tp, em, s, truth, n, seed=int(range_m) + 7)
    assert cov >= Band(n).coverage[0], (cov, width, pw)


def _plain_mean(groups: list[PulseGroup]) -> list[StopData]:
    """What the fusion made of a stop before issue 20 §4: the plain mean and the pulses' scatter."""
    out = []
    for k in sorted({g.stop for g in groups}):
        gs = [g for g in groups if g.stop == k]
        dof = sum(len(g.pulses) - 1 for g in gs)
        out.append(
            StopData(
                k,
                tuple(g.explorer for g in gs),
                np.array([(g.er_enu_m - g.cr_enu_m)[:2] for g in gs]),
                np.array([g.dtoa_m.mean() for g in gs]),
                tuple(frozenset(g.pulses) for g in gs),
                np.array([g.er_enu_m for g in gs]),
                np.array([g.cr_enu_m for g in gs]),
                float(sum(((g.dtoa_m - g.dtoa_m.mean()) ** 2).sum() for g in gs)),
                dof,
            )
        )
    return out


def nlos_case(fraction: float, n: int, seed: int) -> tuple[float, float, float, float]:
    """(coverage, RMSE °) of the robust stops and (coverage, RMSE °) of the plain mean, for the far-field
    TRF (K = 4) whose arrivals are NLOS with probability ``fraction``, 2 m mean excess (≈ 5 σ of a ToA)."""
    tp, em, s, truth = far_field("single-trf")
    s1 = replace(s, teams=(replace(tp.team, stops=4, target_std_deg=None),))
    tp = plan_scenario(s1).teams[0]
    gen = replace(SyntheticStops.of(tp.team, tp, em, s.simulation), nlos_fraction=fraction, nlos_excess_m=2.0)
    rng = np.random.default_rng(seed)
    cover, sq = [0, 0], [0.0, 0.0]
    for _ in range(n):
        groups = gen.draw_groups(rng)
        for i, data in enumerate((averaged(groups), _plain_mean(groups))):
            e = estimate_stops(tp.team, data, 4)
            err = math.remainder(e.bearing_deg - truth, 360.0)
            cover[i] += abs(err) <= Z95 * e.std_deg
            sq[i] += err**2 / n
    return cover[0] / n, math.sqrt(sq[0]), cover[1] / n, math.sqrt(sq[1])


@pytest.mark.slow
def test_nlos_arrivals_are_rejected_and_the_interval_holds() -> None:
    """Issue 20 §4, quick: 20 % NLOS arrivals, 600 operations; the robust stops cover within the
    binomial band and beat the plain mean's RMSE. The 2,000-operation cases are the slow tier's."""
    n = 600
    cov, rmse, _, rmse_mean = nlos_case(0.2, n, seed=41)
    lo, hi = Band(n).coverage
    assert lo <= cov <= hi and rmse < 0.9 * rmse_mean, (cov, rmse, rmse_mean)


@pytest.mark.slow
@pytest.mark.parametrize("fraction", [0.05, 0.2])
def test_nlos_coverage_and_rmse_against_the_plain_mean(fraction: float) -> None:
    """Issue 20 §4: 2,000 seeded operations with 5 % and 20 % NLOS arrivals. Measured (seed 42): 5 %:
    coverage 94.7 %, RMSE 0.22° against the plain mean's 0.33°; 20 %: 93.45 % (the band's floor is
    93.35 %: the sandwich on five-pulse groups leaves σ some 6 % short there), 0.44° against 0.59°."""
    n = 2000
    cov, rmse, _, rmse_mean = nlos_case(fraction, n, seed=42)
    lo, hi = Band(n).coverage
    assert lo <= cov <= hi and rmse < 0.85 * rmse_mean, (cov, rmse, rmse_mean)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["single-drf", "single-trf"])
@pytest.mark.parametrize("noise", [0.5, 0.75, 1.0, 1.25, 1.5, 2.0])
def test_lone_team_coverage_at_a_noise_the_plan_did_not_expect(name: str, noise: float) -> None:
    """Issue 20 §3: the true noise 0.5–2× the planned, a lone team 600 m from the emitter, 2,000 seeded
    operations: the one rule (the noise the scatter shows, its degrees of freedom) covers at each."""
    tp, em, s, truth = near(name, 600.0)
    n = 2000
    cov, width, _ = coverage(tp, em, s, truth, n, seed=int(noise * 100), noise=noise)
    assert cov >= Band(n).coverage[0], (cov, width)


@pytest.mark.slow
@pytest.mark.parametrize("noise", [0.5, 2.0])
def test_demo_bearings_and_fix_at_a_noise_the_plan_did_not_expect(noise: float) -> None:
    """Issue 20 §3: the three-team demo at half and twice the planned noise (1,000 operations): every
    team's bearing and the fix's 95 % ellipse cover within their bands (at 2× they covered 67 % and
    51 % when the planned noise was carried into the spherical step and the fix)."""
    s = load_scenario(ROOT / "missions" / "demo.toml")
    plan = plan_scenario(s)
    em = s.simulation.emitter
    assert em is not None
    K = {tp.team.name: tp.stops for tp in plan.teams}
    ref = s.teams[0].center
    local = {
        tp.team.name: replace(SyntheticStops.of(tp.team, tp, em, s.simulation), noise_factor=noise)
        for tp in plan.teams
    }
    common = {
        tp.team.name: replace(SyntheticStops.of(tp.team, tp, em, s.simulation, ref), noise_factor=noise)
        for tp in plan.teams
    }
    truth = {t.name: truth_bearing(s, t.name) for t in s.teams}
    ex, ny, _ = geodetic_to_enu(em.lat_deg, em.lon_deg, 0.0, ref.lat_deg, ref.lon_deg)
    rng = np.random.default_rng(int(noise * 10))
    n = 1000
    inside = dict.fromkeys(truth, 0)
    fix_inside = 0
    for _ in range(n):
        seeds = rng.integers(2**63, size=len(local))
        loc = {k: g.draw(np.random.default_rng(sd)) for (k, g), sd in zip(local.items(), seeds, strict=True)}
        com = {k: common[k].draw(np.random.default_rng(sd)) for k, sd in zip(local, seeds, strict=True)}
        op = fuse_stops(s, loc, lambda t, com=com: com[t.name], K)  # type: ignore[misc]
        for te in op.teams:
            inside[te.team] += abs(math.remainder(te.bearing_deg - truth[te.team], 360.0)) <= Z95 * te.std_deg
        assert op.fix is not None
        fix_inside += op.fix.mahalanobis2(float(ex), float(ny)) <= level_2d(op.fix.dof)
    lo, hi = Band(n).coverage
    assert all(lo <= v / n <= hi for v in inside.values()) and lo <= fix_inside / n <= hi, (
        inside,
        fix_inside,
    )


def test_termination_judges_the_interval_it_publishes() -> None:
    """Issue 20 §3: at half the planned noise a team stopped on "target met" while publishing a σ above
    its target (530 of 600 operations). Now the verdict's half-width is the published one, always."""
    from aoa_rescue.fusion.termination import check_target

    tp, em, s, _ = near("single-trf", 600.0, stops=4, target_std_deg=None)
    gen = replace(SyntheticStops.of(tp.team, tp, em, s.simulation), noise_factor=0.5)
    rng = np.random.default_rng(23)
    met = 0
    for _ in range(40):
        data = gen.draw(rng)
        verdict = check_target(tp.team, data, 0.3)
        published = estimate_stops(tp.team, data)
        assert verdict.half_deg == pytest.approx(Z95 * published.std_deg)
        if verdict.met:
            met += 1
            assert published.std_deg <= 0.3 * (1 + 1e-9)
    assert met > 0  # the rule did fire: the check above was exercised
