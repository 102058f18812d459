"""Designers: the paper's OP-1/OP-2 claims, the CRLB designer, smallest K, and the result contract."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from aoa_rescue.science import design as D
from aoa_rescue.science.estimators import crlb_uniform
from aoa_rescue.science.formation import drf, isotropic, trf
from aoa_rescue.science.measurement import DtoaNoise, ToaNoise
from aoa_rescue.science.montecarlo import evaluate_many

from .conftest import D_M, L0_M, SIGMA_M


def test_op1_hill_climb_finds_the_brute_force_minimum(paper_noise: DtoaNoise) -> None:
    """The hill climb's variance is within 1 % of a 0.5° grid's minimum on the same draws; near the optimum
    the curve is so flat that ψ itself is only pinned to a few degrees (NOTES: "Monte-Carlo noise")."""
    res = D.op1(L0_M, D_M, 7, paper_noise, seed=3, trials=40_000)
    grid = np.arange(-90.0, 90.01, 0.5)
    forms = [drf(L0_M, D_M, 7, math.radians(p)) for p in grid]
    var = [r.var_deg2 for r in evaluate_many(forms, paper_noise, trials=40_000, rng=3)]
    assert res.psi_opt_rad is not None and res.psi_opt_deg is not None
    at_climb = evaluate_many([drf(L0_M, D_M, 7, res.psi_opt_rad)], paper_noise, trials=40_000, rng=3)[0]
    assert at_climb.var_deg2 <= 1.01 * min(var)
    assert abs(res.psi_opt_deg - grid[int(np.argmin(var))]) <= 3.0
    assert res.status is D.DesignStatus.CONVERGED and res.success


def test_op1_depends_only_on_d_over_l0_when_the_noise_scales_too(paper_noise: DtoaNoise) -> None:
    """Scaling L0, d and c·σn together scales every delay by one factor: the whole variance curve, and so
    ψ_opt, is unchanged (same draws, equal to rounding)."""
    big = DtoaNoise(3 * SIGMA_M)
    for psi in np.radians([-60.0, 0.0, 25.0, 40.0, 80.0]):
        a, b = evaluate_many(
            [drf(L0_M, D_M, 6, psi), drf(3 * L0_M, 3 * D_M, 6, psi)], paper_noise, trials=20_000, rng=5
        )
        b = evaluate_many([drf(3 * L0_M, 3 * D_M, 6, psi)], big, trials=20_000, rng=5)[0]
        assert a.var_deg2 == pytest.approx(b.var_deg2, rel=1e-9)
    x = D.op1(L0_M, D_M, 6, paper_noise, seed=5, trials=30_000)
    y = D.op1(3 * L0_M, 3 * D_M, 6, big, seed=5, trials=30_000)
    assert x.psi_opt_deg is not None and y.psi_opt_deg is not None
    assert abs(x.psi_opt_deg - y.psi_opt_deg) <= 1.0


def test_crlb_design_depends_only_on_d_over_l0(paper_noise: DtoaNoise) -> None:
    """With the noise fixed the CRLB scales as σ²/L0², so its argmin depends on d/L0 alone."""
    a = D.crlb_design(L0_M, D_M, 8, paper_noise, seed=1, trials=2_000)
    b = D.crlb_design(2 * L0_M, 2 * D_M, 8, paper_noise, seed=1, trials=2_000)
    assert a.psi_opt_deg == pytest.approx(b.psi_opt_deg, abs=1e-3)
    assert a.crlb_deg2 == pytest.approx(4 * b.crlb_deg2, rel=1e-9)


def test_crlb_design_agrees_with_op1_at_moderate_k(paper_noise: DtoaNoise) -> None:
    op1 = D.op1(L0_M, D_M, 9, paper_noise, seed=2, trials=100_000)
    cr = D.crlb_design(L0_M, D_M, 9, paper_noise, seed=2, trials=100_000)
    assert op1.psi_opt_deg is not None and cr.psi_opt_deg is not None
    assert abs(op1.psi_opt_deg - cr.psi_opt_deg) < 3.0
    assert cr.monte_carlo.var_deg2 <= 1.05 * op1.monte_carlo.var_deg2


def test_crlb_design_mirror_guard_blocks_collinear_designs_for_a_fixed_phi0(paper_noise: DtoaNoise) -> None:
    """At a fixed φ0 = 90° the bare CRLB prefers radial steps (collinear), where the ML flips half the time"""
    unguarded = D.crlb_design(
        L0_M, D_M, 7, paper_noise, seed=1, trials=50_000, phi0_rad=math.pi / 2, guard_snr=0.0
    )
    guarded = D.crlb_design(L0_M, D_M, 7, paper_noise, seed=1, trials=50_000, phi0_rad=math.pi / 2)
    assert unguarded.psi_opt_deg == pytest.approx(90.0, abs=0.5)
    assert unguarded.monte_carlo.var_deg2 > 100.0 * unguarded.crlb_deg2  # the CRLB does not see the mirror
    assert guarded.min_snr >= 4.99
    assert guarded.monte_carlo.var_deg2 < 3.0 * guarded.crlb_deg2


def test_full_psi_vector_is_no_worse_than_constant_psi(paper_noise: DtoaNoise) -> None:
    const = D.crlb_design(L0_M, D_M, 6, paper_noise, seed=1, trials=50_000)
    full = D.crlb_design(L0_M, D_M, 6, paper_noise, seed=1, trials=50_000, full=True)
    assert full.crlb_deg2 <= const.crlb_deg2 * (1 + 1e-9)
    hill = D.op1_full(L0_M, D_M, 4, paper_noise, seed=1, trials=20_000, sweeps=1)
    assert hill.formation.psi_rad is not None and hill.formation.psi_rad.shape == (3,)


def test_op2_finds_quadrature(paper_noise: DtoaNoise) -> None:
    res = D.op2(L0_M, paper_noise, seed=1, trials=100_000)
    assert res.xi_opt_rad is not None
    assert abs(math.degrees(res.xi_opt_rad) - 90.0) <= 3.0


def test_trf_against_drf_at_equal_measurements(paper_noise: DtoaNoise) -> None:
    """The paper's Fig. 3(a) claim, checked: the TRF with p stops beats the DRF with 2p stops at p = 1 and
    against the ψ = 0 benchmark, but the optimised DRF (ψ_opt) wins from p = 2 on: its single ER makes
    2p − 1 steps and so reaches much larger radii (see docs/reproduction.md)."""
    t1 = D.trf_design(L0_M, D_M, 1, paper_noise, seed=1, trials=100_000)
    d2 = D.op1(L0_M, D_M, 2, paper_noise, seed=1, trials=100_000)
    assert t1.monte_carlo.var_deg2 < d2.monte_carlo.var_deg2
    t3 = D.trf_design(L0_M, D_M, 3, paper_noise, seed=1, trials=100_000)
    d6 = D.op1(L0_M, D_M, 6, paper_noise, seed=1, trials=100_000)
    d6_psi0 = evaluate_many([drf(L0_M, D_M, 6, 0.0)], paper_noise, trials=100_000, rng=1)[0]
    assert t3.monte_carlo.var_deg2 < d6_psi0.var_deg2
    assert d6.monte_carlo.var_deg2 < t3.monte_carlo.var_deg2 - 3 * math.hypot(
        d6.monte_carlo.var_se_deg2, t3.monte_carlo.var_se_deg2
    )


def test_isotropic_design_is_optimal_for_the_averaged_crlb(paper_noise: DtoaNoise) -> None:
    """Σ L² e^{j2θ} = 0 and radial steps: 1/√det S = 2σ²/ΣL², the AM–GM floor; random designs do worse."""
    rng = np.random.default_rng(0)
    for n in (2, 3, 4):
        best = isotropic(L0_M, D_M, 4, n)
        total = float(np.sum(best.radius_m**2))
        assert crlb_uniform(best, paper_noise) == pytest.approx(2 * SIGMA_M**2 / total, rel=1e-12)
        for _ in range(20):  # random angles and random radial/tangential mixes, same L0 and step
            theta0 = rng.uniform(-math.pi, math.pi, n)
            stops = np.empty((4, n, 2))
            for m in range(n):
                f = drf(L0_M, D_M, 4, rng.uniform(-math.pi / 2, math.pi / 2, 3))
                c, s = math.cos(theta0[m]), math.sin(theta0[m])
                stops[:, m, :] = f.stops_m[:, 0, :] @ np.array([[c, s], [-s, c]])
            other = dataclasses.replace(best, stops_m=stops)
            assert crlb_uniform(other, paper_noise) >= crlb_uniform(best, paper_noise) * (1 - 1e-12)
    assert np.allclose(isotropic(L0_M, D_M, 3, 2).stops_m, trf(L0_M, D_M, 3).stops_m)


def test_smallest_k_meets_the_target_and_k_minus_one_does_not(paper_noise: DtoaNoise) -> None:
    res = D.smallest_k("drf", L0_M, D_M, paper_noise, 1.0, seed=1, trials=50_000)
    K = res.formation.stops
    assert res.monte_carlo.var_deg2 <= 1.0
    prev = D.op1(L0_M, D_M, K - 1, paper_noise, seed=1, trials=50_000)
    assert prev.monte_carlo.var_deg2 > 1.0
    trf_res = D.smallest_k("trf", L0_M, D_M, paper_noise, 1.0, seed=1, trials=50_000)
    assert trf_res.formation.stops <= K


def test_smallest_k_reports_an_unreachable_target(paper_noise: DtoaNoise) -> None:
    res = D.smallest_k("trf", L0_M, D_M, paper_noise, 1e-3, seed=1, trials=5_000, k_max=3)
    assert res.status is D.DesignStatus.TARGET_UNREACHABLE and not res.success


def test_every_designer_returns_every_field(paper_noise: DtoaNoise) -> None:
    results = [
        D.op1(L0_M, D_M, 3, paper_noise, seed=1, trials=5_000, repeats=2),
        D.op2(L0_M, paper_noise, seed=1, trials=5_000),
        D.crlb_design(L0_M, D_M, 3, paper_noise, seed=1, trials=5_000),
        D.trf_design(L0_M, D_M, 3, paper_noise, seed=1, trials=5_000),
        D.isotropic_design(L0_M, D_M, 3, 3, ToaNoise(0.3, 0.3), seed=1, trials=5_000),
    ]
    for r in results:
        for f in ("formation", "crlb_deg2", "monte_carlo", "status", "message", "nit", "nfev", "min_snr"):
            assert getattr(r, f) is not None, f
        assert isinstance(r.status, D.DesignStatus)
        assert math.isfinite(r.predicted_std_deg) and r.monte_carlo.trials > 0 and r.message
    assert results[0].psi_se_deg is not None and results[1].xi_opt_rad is not None


def test_callback_can_stop_the_search(paper_noise: DtoaNoise) -> None:
    seen: list[int] = []

    def stop_after_two(nit: int, _x_deg: float, _f: float) -> bool:
        seen.append(nit)
        return nit >= 2

    res = D.op1(L0_M, D_M, 5, paper_noise, seed=1, trials=5_000, callback=stop_after_two)
    assert res.status is D.DesignStatus.STOPPED_BY_CALLBACK and seen == [1, 2]
