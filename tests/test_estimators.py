"""Estimators against noise-free truth, brute force, each other, and the Cramér–Rao bound."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import minimize_scalar

from aoa_rescue.science import estimators as E
from aoa_rescue.science.angles import bearing_deg_to_phi_rad, phi_rad_to_bearing_deg, wrap_pi
from aoa_rescue.science.formation import Formation, drf, isotropic, trf
from aoa_rescue.science.measurement import DtoaNoise, ToaNoise, covariance, noisy_delays_m, plane_wave_delay_m

from .conftest import D_M, L0_M, SIGMA_M

FORMATIONS = {
    "drf-psi0": drf(L0_M, D_M, 7, 0.0),
    "drf-psi36": drf(L0_M, D_M, 7, math.radians(36)),
    "drf-vector": drf(L0_M, D_M, 4, np.radians([10.0, -30.0, 80.0])),
    "trf": trf(L0_M, D_M, 5),
    "isotropic-4": isotropic(L0_M, D_M, 3, 4),
}


def brute_force_phi(formation: Formation, y: np.ndarray, weight: np.ndarray) -> float:
    """Dense grid over φ, then a bounded 1-D refinement around the best grid point."""
    P = formation.design_matrix()
    yy = y.reshape(-1)

    def cost(phi: float) -> float:
        r = yy - P @ np.array([math.cos(phi), math.sin(phi)])
        return float(r @ weight @ r)

    grid = np.linspace(-math.pi, math.pi, 20001)
    U = np.stack([np.cos(grid), np.sin(grid)])
    R = yy[:, None] - P @ U
    costs = np.einsum("ig,ij,jg->g", R, weight, R)
    g0 = float(grid[int(np.argmin(costs))])
    step = grid[1] - grid[0]
    res = minimize_scalar(
        cost, bounds=(g0 - 2 * step, g0 + 2 * step), method="bounded", options={"xatol": 1e-12}
    )
    return float(res.x)


@pytest.mark.parametrize("name", sorted(FORMATIONS))
@pytest.mark.parametrize("phi0_deg", [-179.0, -90.0, 0.0, 33.3, 135.0])
def test_noise_free_recovery_is_exact(name: str, phi0_deg: float) -> None:
    form = FORMATIONS[name]
    phi0 = math.radians(phi0_deg)
    y = plane_wave_delay_m(form, phi0)
    noise = DtoaNoise(SIGMA_M)
    assert abs(float(wrap_pi(E.mle(form, y, noise).phi_rad - phi0))) < 1e-10
    assert abs(float(wrap_pi(E.gls(form, y, noise).phi_rad - phi0))) < 1e-10
    if name == "trf":
        assert abs(float(wrap_pi(E.blue_quadrature(form, y, noise).phi_rad - phi0))) < 1e-10


@pytest.mark.parametrize("seed", range(6))
def test_mle_is_the_global_minimum_on_random_trajectories(seed: int) -> None:
    rng = np.random.default_rng(seed)
    K, n = int(rng.integers(1, 9)), int(rng.integers(1, 4))
    form = Formation(rng.normal(0.0, 15.0, (K, n, 2)))
    noise = ToaNoise(0.4, 0.3) if seed % 2 else DtoaNoise(SIGMA_M * 4)  # large noise: local minima exist
    weight = np.linalg.inv(covariance(form, noise))
    for _ in range(20):
        y = noisy_delays_m(form, rng.uniform(-math.pi, math.pi), noise, rng)
        est = float(E.mle(form, y, noise).phi_rad)
        ref = brute_force_phi(form, y, weight)
        assert abs(float(wrap_pi(est - ref))) < 1e-7


def test_mle_handles_collinear_stops_and_flags_the_mirror() -> None:
    form = drf(L0_M, D_M, 5, math.pi / 2)  # radial steps: every stop on the x axis
    rng = np.random.default_rng(3)
    y = noisy_delays_m(form, 0.7, DtoaNoise(SIGMA_M), rng)
    est = E.mle(form, y, DtoaNoise(SIGMA_M))
    assert bool(est.ambiguous)
    mirror = -float(est.phi_rad)
    P = form.design_matrix().reshape(-1, 2)
    cost = [
        float(np.sum((y.reshape(-1) - P @ [math.cos(p), math.sin(p)]) ** 2))
        for p in (float(est.phi_rad), mirror)
    ]
    assert cost[0] == pytest.approx(cost[1], rel=1e-12)


@given(
    gamma=st.floats(-math.pi, math.pi),
    phi0=st.floats(-math.pi, math.pi),
    seed=st.integers(0, 2**31 - 1),
)
@settings(max_examples=60, deadline=None)
def test_rotation_equivariance(gamma: float, phi0: float, seed: int) -> None:
    form = drf(L0_M, D_M, 4, math.radians(30))
    c, s = math.cos(gamma), math.sin(gamma)
    rotated = Formation(form.stops_m @ np.array([[c, s], [-s, c]]))
    noise = DtoaNoise(1.0)
    rng = np.random.default_rng(seed)
    n = rng.normal(0.0, 1.0, (4, 1))
    y = plane_wave_delay_m(form, phi0) + n
    y_rot = plane_wave_delay_m(rotated, phi0 + gamma) + n  # identical data: the geometry rotated as a whole
    np.testing.assert_allclose(y, y_rot, atol=1e-9)
    a = float(E.mle(form, y, noise).phi_rad)
    b = float(E.mle(rotated, y_rot, noise).phi_rad)
    assert abs(float(wrap_pi(b - a - gamma))) < 1e-8


def test_eq10_blue_equals_the_eq3_mle_on_the_same_2k_measurements(paper_noise: DtoaNoise) -> None:
    form = trf(L0_M, D_M, 6)
    rng = np.random.default_rng(11)
    y = noisy_delays_m(form, rng.uniform(-math.pi, math.pi, 500), paper_noise, rng)
    blue = E.blue_quadrature(form, y, paper_noise)
    ml = E.mle(form, y, paper_noise)
    np.testing.assert_allclose(wrap_pi(blue.phi_rad - ml.phi_rad), 0.0, atol=1e-12)
    np.testing.assert_allclose(wrap_pi(E.gls(form, y, paper_noise).phi_rad - ml.phi_rad), 0.0, atol=1e-12)
    # its standard error is √(var[Â0]/2) = c·σn/√ΣL² (eq. 10)
    np.testing.assert_allclose(
        blue.std_rad, SIGMA_M / math.sqrt(np.sum(form.radius_m[:, 0] ** 2)), rtol=1e-12
    )


def test_eq10_refuses_a_non_quadrature_formation(paper_noise: DtoaNoise) -> None:
    with pytest.raises(ValueError, match="two explorers"):
        E.blue_quadrature(isotropic(L0_M, D_M, 3, 3), np.zeros((3, 3)), paper_noise)
    skewed = Formation(trf(L0_M, D_M, 3).stops_m * np.array([1.0, 1.1])[None, :, None])
    with pytest.raises(ValueError, match="quadrature"):
        E.blue_quadrature(skewed, np.zeros((3, 2)), paper_noise)


@pytest.mark.parametrize("noise", [DtoaNoise(SIGMA_M), ToaNoise(0.38, 0.25)], ids=["paper", "physical"])
@pytest.mark.parametrize("name", ["drf-psi36", "trf", "isotropic-4"])
def test_crlb_matches_numerical_fisher_information(name: str, noise: DtoaNoise | ToaNoise) -> None:
    form = FORMATIONS[name]
    Cinv = np.linalg.inv(covariance(form, noise))
    for phi0 in np.linspace(-3.0, 3.0, 7):
        h = 1e-6
        dmu = (plane_wave_delay_m(form, phi0 + h) - plane_wave_delay_m(form, phi0 - h)).reshape(-1) / (2 * h)
        fisher = dmu @ Cinv @ dmu
        assert float(E.crlb(form, noise, phi0)) == pytest.approx(1.0 / fisher, rel=1e-7)
    grid = np.linspace(-math.pi, math.pi, 20000, endpoint=False)
    assert E.crlb_uniform(form, noise) == pytest.approx(float(np.mean(E.crlb(form, noise, grid))), rel=1e-9)


def test_trf_crlb_is_isotropic_under_paper_noise_but_not_under_physical_noise() -> None:
    form = trf(L0_M, D_M, 4)
    phis = np.linspace(-3, 3, 13)
    paper = E.crlb(form, DtoaNoise(SIGMA_M), phis)
    np.testing.assert_allclose(paper, SIGMA_M**2 / np.sum(form.radius_m[:, 0] ** 2), rtol=1e-12)
    physical = E.crlb(form, ToaNoise.matching(SIGMA_M), phis)
    assert physical.max() / physical.min() > 1.5  # the shared CR error makes one direction worse


def test_circle_lsq_hard_case_and_unit_norm() -> None:
    rng = np.random.default_rng(0)
    s1, s2 = 0.0, 5.0
    h2 = rng.uniform(-4.9, 4.9, 100)
    w1, w2, amb = E.circle_lsq(s1, s2, np.zeros(100), h2)
    assert amb.all()
    np.testing.assert_allclose(w1**2 + w2**2, 1.0, rtol=1e-12)
    np.testing.assert_allclose(w2, h2 / 5.0, rtol=1e-12)


@given(
    s1=st.floats(0.0, 1e4),
    ds=st.floats(0.0, 1e4),
    h1=st.floats(-1e4, 1e4),
    h2=st.floats(-1e4, 1e4),
)
@settings(max_examples=300, deadline=None)
def test_circle_lsq_beats_every_other_point_of_the_circle(s1: float, ds: float, h1: float, h2: float) -> None:
    s2 = s1 + ds
    w1, w2, _ = E.circle_lsq(s1, s2, h1, h2)
    assert float(w1**2 + w2**2) == pytest.approx(1.0, rel=1e-9)

    def cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return s1 * a * a + s2 * b * b - 2 * h1 * a - 2 * h2 * b

    t = np.linspace(-math.pi, math.pi, 4001)
    best = float(cost(np.cos(t), np.sin(t)).min())
    scale = abs(s1) + abs(s2) + abs(h1) + abs(h2) + 1.0
    assert float(cost(w1, w2)) <= best + 1e-9 * scale


@given(st.floats(-1e6, 1e6))
def test_bearing_round_trip(bearing: float) -> None:
    phi = bearing_deg_to_phi_rad(bearing)
    assert -math.pi <= float(phi) < math.pi
    back = float(phi_rad_to_bearing_deg(phi))
    assert abs(((back - bearing) + 180.0) % 360.0 - 180.0) < 1e-6


def test_bearing_convention() -> None:
    assert float(phi_rad_to_bearing_deg(0.0)) == pytest.approx(90.0)  # East
    assert float(phi_rad_to_bearing_deg(math.pi / 2)) == pytest.approx(0.0)  # North
    assert float(phi_rad_to_bearing_deg(-math.pi / 2)) == pytest.approx(180.0)  # South


def test_estimators_reject_bad_data(paper_noise: DtoaNoise) -> None:
    form = FORMATIONS["trf"]
    with pytest.raises(ValueError, match="delays_m"):
        E.mle(form, np.zeros((3, 2)), paper_noise)
    y = np.zeros((5, 2))
    y[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        E.mle(form, y, paper_noise)
    with pytest.raises(ValueError, match="collinear"):
        E.gls(drf(L0_M, D_M, 4, math.pi / 2), np.zeros((4, 1)), paper_noise)
