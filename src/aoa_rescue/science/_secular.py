"""The trust-region problem on the unit circle, vectorised: the core of every exact ML estimate here.

Minimise s₁w₁² + s₂w₂² − 2h₁w₁ − 2h₂w₂ subject to w₁² + w₂² = 1, with s₁ ≤ s₂ (the ML cost in the
eigenbasis of S). The global minimiser is w = (h₁/μ, h₂/(μ + δ)) with δ = s₂ − s₁ and μ = s₁ − λ ≥ 0 the
root of g(μ) = 1/‖w(μ)‖ = 1 (Lagrange, with S − λI positive semi-definite at the global minimum). g is
increasing and concave (Moré & Sorensen 1983), the root lies in [max(|h₁|, ‖h‖ − δ), ‖h‖], and Newton's
method converges monotonically once left of it. If h₁ = 0 and |h₂| < δ (the hard case: stops collinear
with the CR) then μ = 0, w₂ = h₂/δ and both signs of w₁ are optimal: the mirror ambiguity.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

_MAX_ITER = 60
_RTOL = 1e-9  # a Newton step ≈ the previous error; quadratic convergence then leaves ~1e-18
_FULL_PASSES = 4
_BLIND_PASSES = 2
_FLOOR = 1e-14

Array = NDArray[np.float64]


def _step(mu: Array, h1sq: Array, h2sq: Array, delta: float, lower: Array) -> Array:
    """One safeguarded Newton step on g(μ) = 1."""
    a = 1.0 / mu
    c = 1.0 / (mu + delta)
    t1 = h1sq * a * a
    t2 = h2sq * c * c
    n2 = t1 + t2
    # (1 − g)/g' with g' = ‖w‖⁻³(h₁²/μ³ + h₂²/(μ+δ)³), written as n2·(‖w‖ − 1)/(t1/μ + t2/(μ+δ))
    with np.errstate(invalid="ignore", divide="ignore"):
        step = n2 * (np.sqrt(n2) - 1.0) / (t1 * a + t2 * c)
    return np.asarray(np.fmax(mu + step, lower))  # fmax: h = 0 gives 0/0, and then μ stays on its bound


def _newton(mu: Array, h1sq: Array, h2sq: Array, delta: float, lower: Array) -> Array:
    """Iterate to convergence: a few passes over the whole array, then only over the stragglers."""
    for _ in range(_BLIND_PASSES):  # at any SNR these never converge everything: skip the check
        mu = _step(mu, h1sq, h2sq, delta, lower)
    converged = np.ones(mu.shape, dtype=bool)
    for _ in range(_FULL_PASSES - _BLIND_PASSES):
        new = _step(mu, h1sq, h2sq, delta, lower)
        converged = np.abs(new - mu) <= _RTOL * new
        mu = new
        if bool(converged.all()):
            return mu
    idx = np.flatnonzero(~converged)
    flat_mu = mu.reshape(-1)
    m, a, b, lo = flat_mu[idx], h1sq.reshape(-1)[idx], h2sq.reshape(-1)[idx], lower.reshape(-1)[idx]
    for _ in range(_MAX_ITER):
        new = _step(m, a, b, delta, lo)
        keep = np.abs(new - m) > _RTOL * new
        flat_mu[idx] = new
        if not keep.any():
            break
        idx, m, a, b, lo = idx[keep], new[keep], a[keep], b[keep], lo[keep]
    return flat_mu.reshape(mu.shape)


def solve(
    s_small: float,
    s_large: float,
    h_small: Array,
    h_large: Array,
    coin_source: Array | None = None,
) -> tuple[Array, Array, NDArray[np.bool_]]:
    """Unnormalised minimiser ŵ (a positive multiple of w) and the hard-case mask.

    In the hard case ŵ is the exact unit vector. Its w₁ sign is that of h₁ (+ for 0), or, when
    ``coin_source`` is given, a fair coin made from a low-order bit of it (a Monte Carlo passes a standard
    normal draw that is independent of the truth): the estimator cannot choose, so neither may the study.
    """
    s1 = float(s_small)
    s2 = float(s_large)
    h1 = np.asarray(h_small, dtype=np.float64)
    h2 = np.asarray(h_large, dtype=np.float64)
    # the minimiser is unchanged by scaling the cost: bring everything to O(1) to keep μ representable
    peak = float(np.max(np.abs(h1)) + np.max(np.abs(h2))) if h1.size else 0.0
    inv = 1.0 / max(abs(s2), peak, 1e-300)
    delta = max(s2 - s1, 0.0) * inv
    a1 = max(s1, 0.0) * inv
    h1 = h1 * inv
    h2 = h2 * inv
    h1sq, h2sq = h1 * h1, h2 * h2
    hn = np.sqrt(h1sq + h2sq)
    lower = np.maximum(np.maximum(np.abs(h1), hn - delta), _FLOOR)  # both lower bounds of the root
    # start at λ = 0 (μ = s₁, the unconstrained point), close at any useful SNR; from the right of the
    # root the first Newton step of the concave g lands left of it, or on the bound
    mu = _newton(np.asarray(np.maximum(lower, a1)), h1sq, h2sq, delta, lower)
    w1 = h1 * (mu + delta)
    w2 = h2 * mu
    hard = np.asarray(mu <= _FLOOR * 1.0000001)
    if np.any(hard):
        h2h = np.broadcast_to(h2, hard.shape)[hard]
        w2h = np.clip(h2h / delta, -1.0, 1.0) if delta > 0.0 else np.zeros_like(h2h)
        if coin_source is None:
            sign = np.where(np.broadcast_to(h1, hard.shape)[hard] < 0.0, -1.0, 1.0)
        else:
            sign = np.where(np.floor(np.abs(coin_source[hard]) * 1048576.0) % 2.0 == 0.0, 1.0, -1.0)
        w1 = np.array(np.broadcast_to(w1, hard.shape))
        w2 = np.array(np.broadcast_to(w2, hard.shape))
        w1[hard] = np.sqrt(1.0 - w2h**2) * sign
        w2[hard] = w2h
    return np.asarray(w1), np.asarray(w2), hard
