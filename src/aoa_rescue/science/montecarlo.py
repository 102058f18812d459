"""Vectorised, seeded Monte-Carlo evaluation of AoA estimators.

Every estimator of :mod:`.estimators` depends on the data only through a 2-vector b = Wᵀy, which is
Gaussian: b ~ N(WᵀP·u(φ0), WᵀCW). Sampling b directly is exact and makes the cost of a trial independent
of K. The work is done in the eigenbasis of the estimator's 2×2 matrix A (S = PᵀC⁻¹P for the ML and GLS,
PᵀP for eq. 10), where the true direction is w0 = Vᵀu(φ0) and the error is the angle between w0 and ŵ —
no rotation back and no wrapping needed. :func:`evaluate_direct` is the slow brute-force twin that draws
full measurement vectors and calls the estimators; tests check the two agree.

The reported "variance" is the mean squared wrapped error E[(φ̂ − φ0)²] in deg² (errors wrapped to
±180°), the quantity the paper's figures plot; its standard error is std(e²)/√N.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from . import _checks
from .angles import wrap_pi
from .estimators import AoaEstimate, blue_quadrature, gls, mle
from .formation import Formation
from .measurement import NoiseModel, covariance, noisy_delays_m

__all__ = ["Estimator", "MonteCarloResult", "evaluate", "evaluate_direct"]

_CHUNK = 16384
_NEWTON_MAX_ITER = 60
_NEWTON_RTOL = 1e-13
_FULL_PASSES = 3


class Estimator(enum.Enum):
    """Which estimator a Monte-Carlo run evaluates."""

    ML = "ml"  # exact global ML (eq. 3 for the DRF), noise covariance weighted
    GLS = "gls"  # unconstrained GLS on u(φ0): the BLUE; eq. 10 for the TRF with the paper's noise
    EQ10 = "eq10"  # unweighted linear LS (eq. 10 as printed), blind to noise correlation


@dataclass(frozen=True)
class MonteCarloResult:
    """Monte-Carlo accuracy of an estimator on one formation.

    Attributes:
        var_deg2: mean squared wrapped error E[(φ̂ − φ0)²], deg².
        var_se_deg2: its standard error, deg².
        bias_deg: mean wrapped error, degrees; ``bias_se_deg`` its standard error.
        trials: number of trials.
        phi0_deg: the fixed true angle (degrees, CCW from East), or None when drawn uniformly per trial.
        estimator: which estimator was evaluated.
        seed: the seed of the generator, when one was given as an int.
    """

    var_deg2: float
    var_se_deg2: float
    bias_deg: float
    bias_se_deg: float
    trials: int
    phi0_deg: float | None
    estimator: Estimator
    seed: int | None

    @property
    def std_deg(self) -> float:
        """√var, degrees."""
        return math.sqrt(self.var_deg2)


@dataclass(frozen=True)
class _Kernel:
    """h = G·w0 + T·z in the eigenbasis of A (eigenvalues a1 ≤ a2); ``constrained`` selects ML vs linear."""

    G: NDArray[np.float64]
    T: NDArray[np.float64]
    a1: float
    a2: float
    beta_rad: float  # angle of A's first eigenvector: φ0 = β + α
    constrained: bool


def _kernel(formation: Formation, noise: NoiseModel, estimator: Estimator) -> _Kernel:
    P = formation.design_matrix()
    C = covariance(formation, noise)
    W = P if estimator is Estimator.EQ10 else np.linalg.solve(C, P)
    A = W.T @ P
    A = 0.5 * (A + A.T)
    vals, V = np.linalg.eigh(A)
    if V[0, 0] < 0:  # a fixed orientation makes β reproducible
        V[:, 0] = -V[:, 0]
    if np.linalg.det(V) < 0:
        V[:, 1] = -V[:, 1]
    cov_h = V.T @ (W.T @ C @ W) @ V
    cvals, cvecs = np.linalg.eigh(0.5 * (cov_h + cov_h.T))
    T = cvecs * np.sqrt(np.clip(cvals, 0.0, None))
    G = V.T @ (W.T @ P) @ V
    return _Kernel(
        G=G,
        T=T,
        a1=float(max(vals[0], 0.0)),
        a2=float(vals[1]),
        beta_rad=float(math.atan2(V[1, 0], V[0, 0])),
        constrained=estimator is Estimator.ML,
    )


def _newton_step(
    mu: NDArray[np.float64],
    h1sq: NDArray[np.float64],
    h2sq: NDArray[np.float64],
    delta: float,
    lower: NDArray[np.float64],
) -> NDArray[np.float64]:
    """One safeguarded Newton step on g(μ) = 1/‖w(μ)‖ = 1."""
    a = 1.0 / mu
    c = 1.0 / (mu + delta)
    t1 = h1sq * a * a
    t2 = h2sq * c * c
    n2 = t1 + t2
    # (1 − g)/g' = n2·(‖w‖ − 1)/(t1/μ + t2/(μ+δ))
    step = n2 * (np.sqrt(n2) - 1.0) / (t1 * a + t2 * c)
    return np.asarray(np.maximum(mu + step, lower))


def _newton(
    mu: NDArray[np.float64],
    h1sq: NDArray[np.float64],
    h2sq: NDArray[np.float64],
    delta: float,
    lower: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Iterate to relative convergence; after a few full-array passes only the stragglers are iterated."""
    for _ in range(_FULL_PASSES):
        new = _newton_step(mu, h1sq, h2sq, delta, lower)
        converged = np.abs(new - mu) <= _NEWTON_RTOL * new
        mu = new
        if bool(converged.all()):
            return mu
    idx = np.flatnonzero(~converged)
    m, a, b, lo = mu[idx], h1sq[idx], h2sq[idx], lower[idx]
    for _ in range(_NEWTON_MAX_ITER):
        new = _newton_step(m, a, b, delta, lo)
        keep = np.abs(new - m) > _NEWTON_RTOL * new
        mu[idx] = new
        if not keep.any():
            break
        idx, m, a, b, lo = idx[keep], new[keep], a[keep], b[keep], lo[keep]
    return mu


def _solve_circle(
    a1: float, a2: float, h1: NDArray[np.float64], h2: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Unnormalised ML direction ŵ ∝ (h1/μ, h2/(μ+δ)) in A's eigenbasis (see estimators.circle_lsq)."""
    delta = max(a2 - a1, 0.0)
    h1sq = h1 * h1
    h2sq = h2 * h2
    hn = np.sqrt(h1sq + h2sq)
    floor = 1e-14 * (float(np.max(hn)) + delta + abs(a2) + 1e-300)
    lower = np.maximum(np.abs(h1), hn - delta)  # both are lower bounds of the root
    np.maximum(lower, floor, out=lower)
    # Start at λ = 0 (μ = a1, the unconstrained GLS point), which is close at any useful SNR. If that is
    # right of the root, the first Newton step of the concave g lands left of it (or on the bound).
    mu = np.maximum(lower, a1)
    mu = _newton(mu, h1sq, h2sq, delta, lower)
    w1 = h1 * (mu + delta)
    w2 = h2 * mu
    hard = mu <= floor * 1.0000001
    if np.any(hard):
        w2h = np.clip(h2[hard] / delta, -1.0, 1.0) if delta > 0.0 else np.zeros(int(hard.sum()))
        w1[hard] = np.sqrt(1.0 - w2h**2) * np.where(h1[hard] < 0.0, -1.0, 1.0)
        w2[hard] = w2h
    return w1, w2


def _errors_rad(
    kern: _Kernel, alpha: NDArray[np.float64] | float, z: NDArray[np.float64]
) -> NDArray[np.float64]:
    c0 = np.cos(alpha)
    # sin α has the sign of α on [−π, π): one sqrt instead of a second transcendental call
    s0 = np.copysign(np.sqrt(np.maximum(1.0 - c0 * c0, 0.0)), alpha)
    G, T = kern.G, kern.T
    h1 = G[0, 0] * c0 + G[0, 1] * s0 + T[0, 0] * z[0] + T[0, 1] * z[1]
    h2 = G[1, 0] * c0 + G[1, 1] * s0 + T[1, 0] * z[0] + T[1, 1] * z[1]
    if kern.constrained:
        w1, w2 = _solve_circle(kern.a1, kern.a2, np.asarray(h1), np.asarray(h2))
    else:
        w1, w2 = h1 / kern.a1, h2 / kern.a2
    return np.asarray(np.arctan2(c0 * w2 - s0 * w1, c0 * w1 + s0 * w2))


def _rng_and_seed(rng: np.random.Generator | int | None) -> tuple[np.random.Generator, int | None]:
    if isinstance(rng, np.random.Generator):
        return rng, None
    if rng is None:
        raise ValueError("seed: pass an int seed or a numpy Generator (every random draw is seeded)")
    return np.random.default_rng(rng), int(rng)


def _summary(
    sum_e: float,
    sum_e2: float,
    sum_e4: float,
    n: int,
    phi0_rad: float | None,
    est: Estimator,
    seed: int | None,
) -> MonteCarloResult:
    mean_e = sum_e / n
    mean_e2 = sum_e2 / n
    var_e2 = max(sum_e4 / n - mean_e2**2, 0.0)
    var_e = max(mean_e2 - mean_e**2, 0.0)
    return MonteCarloResult(
        var_deg2=mean_e2,
        var_se_deg2=math.sqrt(var_e2 / n),
        bias_deg=mean_e,
        bias_se_deg=math.sqrt(var_e / n),
        trials=n,
        phi0_deg=None if phi0_rad is None else math.degrees(phi0_rad),
        estimator=est,
        seed=seed,
    )


def evaluate(
    formation: Formation,
    noise: NoiseModel,
    *,
    trials: int,
    rng: np.random.Generator | int | None,
    phi0_rad: float | None = None,
    estimator: Estimator = Estimator.ML,
) -> MonteCarloResult:
    """Monte-Carlo accuracy of ``estimator`` on ``formation``: φ0 fixed, or uniform per trial if None.

    The same seed gives the same draws (z and the uniform φ0 offset) for every formation, so comparing
    designs evaluated with one seed uses common random numbers.
    """
    n_total = _checks.count("trials", trials, minimum=2)
    gen, seed = _rng_and_seed(rng)
    phi0 = None if phi0_rad is None else float(_checks.finite("phi0_rad", phi0_rad))
    kern = _kernel(formation, noise, estimator)
    deg = 180.0 / math.pi
    sums = [0.0, 0.0, 0.0]
    done = 0
    while done < n_total:
        m = min(_CHUNK, n_total - done)
        z = gen.standard_normal((2, m))
        if phi0 is None:
            alpha: NDArray[np.float64] | float = gen.uniform(-math.pi, math.pi, m)
        else:
            alpha = phi0 - kern.beta_rad
        e = _errors_rad(kern, alpha, z) * deg
        e2 = e * e
        sums[0] += float(e.sum())
        sums[1] += float(e2.sum())
        sums[2] += float(np.dot(e2, e2))
        done += m
    return _summary(sums[0], sums[1], sums[2], n_total, phi0, estimator, seed)


_DIRECT: dict[Estimator, Callable[[Formation, NDArray[np.float64], NoiseModel], AoaEstimate]] = {
    Estimator.ML: mle,
    Estimator.GLS: gls,
}


def evaluate_direct(
    formation: Formation,
    noise: NoiseModel,
    *,
    trials: int,
    rng: np.random.Generator | int | None,
    phi0_rad: float | None = None,
    estimator: Estimator = Estimator.ML,
) -> MonteCarloResult:
    """Brute-force twin of :func:`evaluate`: full measurement vectors through the estimator functions."""
    n_total = _checks.count("trials", trials, minimum=2)
    gen, seed = _rng_and_seed(rng)
    phi0 = None if phi0_rad is None else float(_checks.finite("phi0_rad", phi0_rad))
    truth = gen.uniform(-math.pi, math.pi, n_total) if phi0 is None else np.full(n_total, phi0)
    y = noisy_delays_m(formation, truth, noise, gen)
    if estimator is Estimator.EQ10:
        phi_hat = blue_quadrature(formation, y, noise).phi_rad
    else:
        phi_hat = _DIRECT[estimator](formation, y, noise).phi_rad
    e = np.degrees(wrap_pi(phi_hat - truth))
    e2 = e * e
    return _summary(float(e.sum()), float(e2.sum()), float(np.dot(e2, e2)), n_total, phi0, estimator, seed)
