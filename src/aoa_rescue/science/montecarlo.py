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
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from aoa_rescue.science import _checks, _secular
from aoa_rescue.science.angles import wrap_pi
from aoa_rescue.science.estimators import AoaEstimate, blue_quadrature, gls, mle
from aoa_rescue.science.formation import Formation
from aoa_rescue.science.measurement import NoiseModel, covariance, noisy_delays_m

__all__ = ["Estimator", "MonteCarloResult", "evaluate", "evaluate_direct", "evaluate_many"]

_CHUNK = 16384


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
    # the symmetric square root is unique and continuous in the formation: common random numbers stay common
    T = (cvecs * np.sqrt(np.clip(cvals, 0.0, None))) @ cvecs.T
    G = V.T @ (W.T @ P) @ V
    return _Kernel(
        G=G,
        T=T,
        a1=float(max(vals[0], 0.0)),
        a2=float(vals[1]),
        beta_rad=float(math.atan2(V[1, 0], V[0, 0])),
        constrained=estimator is Estimator.ML,
    )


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
        w1, w2, _ = _secular.solve(kern.a1, kern.a2, np.asarray(h1), np.asarray(h2), coin_source=z[0])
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
    return evaluate_many([formation], noise, trials=trials, rng=rng, phi0_rad=phi0_rad, estimator=estimator)[
        0
    ]


def evaluate_many(
    formations: Sequence[Formation],
    noise: NoiseModel,
    *,
    trials: int,
    rng: np.random.Generator | int | None,
    phi0_rad: float | None = None,
    estimator: Estimator = Estimator.ML,
) -> list[MonteCarloResult]:
    """:func:`evaluate` for several formations on one set of draws (common random numbers, drawn once)."""
    n_total = _checks.count("trials", trials, minimum=2)
    gen, seed = _rng_and_seed(rng)
    phi0 = None if phi0_rad is None else float(_checks.finite("phi0_rad", phi0_rad))
    kernels = [_kernel(f, noise, estimator) for f in formations]
    deg = 180.0 / math.pi
    sums = np.zeros((len(kernels), 3))
    done = 0
    while done < n_total:
        m = min(_CHUNK, n_total - done)
        z = gen.standard_normal((2, m))
        offset = gen.uniform(-math.pi, math.pi, m) if phi0 is None else None
        for i, kern in enumerate(kernels):
            alpha = offset if offset is not None else phi0 - kern.beta_rad  # type: ignore[operator]
            e = _errors_rad(kern, alpha, z) * deg
            e2 = e * e
            sums[i] += (e.sum(), e2.sum(), np.dot(e2, e2))
        done += m
    return [_summary(float(a), float(b), float(c), n_total, phi0, estimator, seed) for a, b, c in sums]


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
