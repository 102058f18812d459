"""The fast Monte-Carlo path against its brute-force twin and against analytic variances."""

from __future__ import annotations

import math

import numpy as np
import pytest

from aoa_rescue.science import estimators as E
from aoa_rescue.science.angles import wrap_pi
from aoa_rescue.science.formation import drf, isotropic, trf
from aoa_rescue.science.measurement import DtoaNoise, ToaNoise, noisy_delays_m
from aoa_rescue.science.montecarlo import (
    Estimator,
    MonteCarloResult,
    evaluate,
    evaluate_direct,
    evaluate_many,
)

from .conftest import D_M, L0_M, SIGMA_M


def agree(a: MonteCarloResult, b: MonteCarloResult, k: float = 4.0) -> bool:
    """Two independent estimates of the same variance agree within k combined standard errors."""
    return abs(a.var_deg2 - b.var_deg2) <= k * math.hypot(a.var_se_deg2, b.var_se_deg2)


CASES = [
    ("drf-7-psi36-uniform", drf(L0_M, D_M, 7, math.radians(36)), DtoaNoise(SIGMA_M), None, Estimator.ML),
    ("drf-3-psi0-fixed", drf(L0_M, D_M, 3, 0.0), DtoaNoise(SIGMA_M * 2), 0.4, Estimator.ML),
    ("drf-5-radial-mirror", drf(L0_M, D_M, 5, math.radians(89.0)), DtoaNoise(SIGMA_M), None, Estimator.ML),
    ("trf-physical-ml", trf(L0_M, D_M, 3), ToaNoise(0.38, 0.38), None, Estimator.ML),
    ("trf-physical-gls", trf(L0_M, D_M, 3), ToaNoise(0.38, 0.38), 1.0, Estimator.GLS),
    ("trf-physical-eq10", trf(L0_M, D_M, 3), ToaNoise(0.38, 0.38), 1.0, Estimator.EQ10),
    ("iso-3", isotropic(L0_M, D_M, 2, 3), ToaNoise(0.5, 0.2), None, Estimator.ML),
]


@pytest.mark.parametrize(("name", "form", "noise", "phi0", "est"), CASES, ids=[c[0] for c in CASES])
def test_fast_path_matches_brute_force(name: str, form, noise, phi0, est) -> None:  # type: ignore[no-untyped-def]
    fast = evaluate(form, noise, trials=200_000, rng=1, phi0_rad=phi0, estimator=est)
    slow = evaluate_direct(form, noise, trials=100_000, rng=2, phi0_rad=phi0, estimator=est)
    assert agree(fast, slow), (name, fast, slow)
    assert abs(fast.bias_deg - slow.bias_deg) <= 4 * math.hypot(fast.bias_se_deg, slow.bias_se_deg)


def test_trf_variance_matches_the_analytic_blue_variance(paper_noise: DtoaNoise) -> None:
    """var[Â0] = 2c²σn²/ΣL² (eq. 10); the angle takes the tangential half: var φ̂ = σ²/ΣL² (rad²)."""
    form = trf(L0_M, D_M, 4)
    analytic_deg2 = math.degrees(SIGMA_M / math.sqrt(np.sum(form.radius_m[:, 0] ** 2))) ** 2
    for est in (Estimator.GLS, Estimator.EQ10, Estimator.ML):
        mc = evaluate(form, paper_noise, trials=400_000, rng=5, estimator=est)
        assert abs(mc.var_deg2 - analytic_deg2) <= 3 * mc.var_se_deg2, (est, mc.var_deg2, analytic_deg2)
        assert abs(mc.bias_deg) <= 4 * mc.bias_se_deg


def test_ml_attains_the_crlb_at_high_snr() -> None:
    form = drf(L0_M, D_M, 10, math.radians(40))
    noise = DtoaNoise(0.1)
    mc = evaluate(form, noise, trials=400_000, rng=3)
    bound = math.degrees(math.sqrt(E.crlb_uniform(form, noise))) ** 2
    assert abs(mc.var_deg2 - bound) <= 3 * mc.var_se_deg2
    mc_fixed = evaluate(form, noise, trials=400_000, rng=3, phi0_rad=2.0)
    bound_fixed = math.degrees(math.sqrt(float(E.crlb(form, noise, 2.0)))) ** 2
    assert abs(mc_fixed.var_deg2 - bound_fixed) <= 3 * mc_fixed.var_se_deg2


def test_shared_center_error_ml_beats_the_linear_estimators() -> None:
    """Physical noise on the TRF: every stop has the same geometry, so GLS equals unweighted eq. 10
    (Kruskal's theorem) and neither can use the correlation; the ML's unit-norm constraint can."""
    form = trf(L0_M, D_M, 4)
    noise = ToaNoise(0.2, 0.6)  # the CR's error dominates and is common to both DToAs
    runs = {e: evaluate(form, noise, trials=200_000, rng=4, phi0_rad=0.0, estimator=e) for e in Estimator}
    assert agree(runs[Estimator.GLS], runs[Estimator.EQ10])
    rng = np.random.default_rng(8)
    y = noisy_delays_m(form, rng.uniform(-3, 3, 1000), noise, rng)
    same = wrap_pi(E.gls(form, y, noise).phi_rad - E.blue_quadrature(form, y, noise).phi_rad)
    np.testing.assert_allclose(same, 0.0, atol=1e-12)
    assert runs[Estimator.ML].var_deg2 < 0.3 * runs[Estimator.GLS].var_deg2
    bound = math.degrees(math.sqrt(float(E.crlb(form, noise, 0.0)))) ** 2
    ml = runs[Estimator.ML]
    assert abs(ml.var_deg2 - bound) <= 3 * ml.var_se_deg2 + 0.02 * bound


def test_seeded_runs_repeat_and_common_random_numbers_are_shared() -> None:
    form = drf(L0_M, D_M, 5, 0.3)
    noise = DtoaNoise(SIGMA_M)
    a = evaluate(form, noise, trials=50_000, rng=9)
    b = evaluate(form, noise, trials=50_000, rng=9)
    assert a == b
    forms = [drf(L0_M, D_M, 5, p) for p in (0.1, 0.3, 0.5)]
    many = evaluate_many(forms, noise, trials=50_000, rng=9)
    assert many[1] == a
    with pytest.raises(ValueError, match="seed"):
        evaluate(form, noise, trials=10, rng=None)


def test_mirror_trajectory_has_the_same_uniform_variance(paper_noise: DtoaNoise) -> None:
    ccw = drf(L0_M, D_M, 6, math.radians(30))
    cw = drf(L0_M, D_M, 6, math.radians(30), clockwise=True)
    np.testing.assert_allclose(cw.stops_m[..., 1], -ccw.stops_m[..., 1], atol=1e-12)
    np.testing.assert_allclose(cw.stops_m[..., 0], ccw.stops_m[..., 0], atol=1e-12)
    a = evaluate(ccw, paper_noise, trials=100_000, rng=1)
    b = evaluate(cw, paper_noise, trials=100_000, rng=1)
    # a reflection maps the uniform problem to itself: with the same draws the results are identical
    assert a.var_deg2 == pytest.approx(b.var_deg2, rel=1e-9)


def test_hard_case_is_a_fair_coin_for_a_fixed_phi0(paper_noise: DtoaNoise) -> None:
    """Exactly collinear stops must not be flattered by a tie-break that happens to favour the truth."""
    near = evaluate(
        drf(L0_M, D_M, 7, math.radians(89.99)), paper_noise, trials=100_000, rng=2, phi0_rad=math.pi / 2
    )
    exact = evaluate(drf(L0_M, D_M, 7, math.pi / 2), paper_noise, trials=100_000, rng=2, phi0_rad=math.pi / 2)
    assert exact.var_deg2 > 1000.0
    assert agree(near, exact, k=6.0)


def test_wrapped_error_never_exceeds_180_degrees() -> None:
    mc = evaluate(drf(L0_M, D_M, 2, 0.0), DtoaNoise(1e5), trials=20_000, rng=0)
    assert mc.var_deg2 <= 180.0**2
    assert mc.var_deg2 == pytest.approx(180.0**2 / 3, rel=0.05)  # pure noise: errors uniform on ±180°
