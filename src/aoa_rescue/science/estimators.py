"""AoA estimators and the Cramér–Rao bound.

Every estimator here sees the data only through the 2-vector b = Wᵀy of a weight matrix W, because the
model is linear in the unit vector u(φ0) = [cos φ0, sin φ0]:

    y = P·u(φ0) + n,   n ~ N(0, C)                                     (eq. 1, stacked over stops and ERs)

with P the ER positions (:meth:`Formation.design_matrix`). The exact ML estimate minimises
(y − Pu)ᵀC⁻¹(y − Pu) over the unit circle, which for C = σ²I is the paper's eq. 3 in metres:

    Σ_k (y_k − L_k cos(θ_k − φ))²  =  yᵀy − 2·bᵀu(φ) + u(φ)ᵀ S u(φ),   S = PᵀP,  b = Pᵀy.

That cost is a degree-2 trigonometric polynomial in φ with up to two local minima. Its global minimum is
the trust-region problem on the circle: u = (S − λI)⁻¹ b with λ ≤ s_min (the smallest eigenvalue of S) and
‖u‖ = 1; the secular equation for λ has exactly one root there, found by safeguarded Newton iterations
on 1/‖u(λ)‖ (Moré & Sorensen 1983), which is concave, so the iteration is monotone. When all stops are
collinear with the CR the problem is in the "hard case" (S singular, b in its range): φ and its mirror
fit equally well, and the estimate is flagged ``ambiguous``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aoa_rescue.science import _secular
from aoa_rescue.science.angles import phi_rad_to_bearing_deg
from aoa_rescue.science.formation import Formation
from aoa_rescue.science.measurement import NoiseModel, covariance

__all__ = [
    "AoaEstimate",
    "blue_quadrature",
    "circle_lsq",
    "crlb",
    "crlb_uniform",
    "fisher_matrix",
    "gls",
    "gls_design",
    "mirror_candidate",
    "mle",
    "mle_design",
]


@dataclass(frozen=True)
class AoaEstimate:
    """An AoA estimate with its standard error; arrays have the batch shape of the data.

    Attributes:
        phi_rad: φ̂0, counter-clockwise from East, in [−π, π).
        std_rad: standard error: √CRLB evaluated at φ̂0 (the ML's asymptotic standard deviation).
        ambiguous: True where the mirror solution fits the data equally well (collinear stops).
        measurements: the number of DToAs used.
    """

    phi_rad: NDArray[np.float64]
    std_rad: NDArray[np.float64]
    ambiguous: NDArray[np.bool_]
    measurements: int

    @property
    def bearing_deg(self) -> NDArray[np.float64]:
        """φ̂0 as a bearing, degrees clockwise from true North."""
        return phi_rad_to_bearing_deg(self.phi_rad)

    @property
    def std_deg(self) -> NDArray[np.float64]:
        """The standard error in degrees."""
        return np.asarray(np.degrees(self.std_rad))


def circle_lsq(
    s_small: float, s_large: float, h_small: ArrayLike, h_large: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Global minimiser of s₁w₁² + s₂w₂² − 2h₁w₁ − 2h₂w₂ on the unit circle, vectorised over h, s₁ ≤ s₂.

    The ML problem in the eigenbasis of S (see :mod:`._secular`). Returns (w₁, w₂, ambiguous), where
    ambiguous marks the hard case: the mirror solution (−w₁, w₂) is equally good; we return w₁ ≥ 0.
    """
    w1, w2, hard = _secular.solve(
        float(s_small),
        float(s_large),
        np.asarray(h_small, dtype=np.float64),
        np.asarray(h_large, dtype=np.float64),
    )
    norm = np.hypot(w1, w2)
    safe = norm > 0.0
    u1 = np.divide(w1, norm, out=np.ones_like(norm), where=safe)
    u2 = np.divide(w2, norm, out=np.zeros_like(norm), where=safe)
    return np.asarray(u1), np.asarray(u2), hard


def fisher_matrix(formation: Formation, noise: NoiseModel) -> NDArray[np.float64]:
    """S = PᵀC⁻¹P (m⁻²·m² = dimensionless): the Fisher information of u(φ0) is S, of φ0 is u⊥ᵀSu⊥."""
    P = formation.design_matrix()
    C = covariance(formation, noise)
    return np.asarray(P.T @ np.linalg.solve(C, P))


def crlb(formation: Formation, noise: NoiseModel, phi0_rad: ArrayLike) -> NDArray[np.float64]:
    """Cramér–Rao bound on φ0 (rad²) at the true angle(s) φ0: 1 / (u⊥(φ0)ᵀ S u⊥(φ0))."""
    S = fisher_matrix(formation, noise)
    phi = np.asarray(phi0_rad, dtype=np.float64)
    up = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
    info = np.maximum(np.einsum("...i,ij,...j->...", up, S, up), 0.0)  # ≥ 0 but for rounding
    with np.errstate(divide="ignore"):
        return np.asarray(1.0 / info)


def crlb_uniform(formation: Formation, noise: NoiseModel) -> float:
    """The CRLB averaged over a uniform φ0: (1/2π)∮ dφ / (s₁cos²φ + s₂sin²φ) = 1/√(s₁s₂) = 1/√det S."""
    det = float(np.linalg.det(fisher_matrix(formation, noise)))
    return float("inf") if det <= 0.0 else 1.0 / np.sqrt(det)


def _stacked(formation: Formation, delays_m: ArrayLike) -> NDArray[np.float64]:
    y = np.asarray(delays_m, dtype=np.float64)
    K, n = formation.stops, formation.explorers
    if y.shape[-2:] != (K, n):
        raise ValueError(f"delays_m must end in shape (K, n) = ({K}, {n}), got {y.shape}")
    if not np.all(np.isfinite(y)):
        raise ValueError("delays_m must be finite")
    return y.reshape(*y.shape[:-2], K * n)


def _angle_from_eig(
    vecs: NDArray[np.float64], w1: NDArray[np.float64], w2: NDArray[np.float64]
) -> NDArray[np.float64]:
    ux = vecs[0, 0] * w1 + vecs[0, 1] * w2
    uy = vecs[1, 0] * w1 + vecs[1, 1] * w2
    return np.asarray(np.arctan2(uy, ux))


def _std_at(S: NDArray[np.float64], phi: NDArray[np.float64]) -> NDArray[np.float64]:
    up = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
    info = np.maximum(np.einsum("...i,ij,...j->...", up, S, up), 0.0)  # ≥ 0 but for rounding
    with np.errstate(divide="ignore"):
        return np.asarray(np.sqrt(1.0 / info))


def _gls_std_at(S: NDArray[np.float64], phi: NDArray[np.float64]) -> NDArray[np.float64]:
    """GLS's own σ: â ~ N(u, S⁻¹), so var(φ̂) ≈ u⊥ᵀ S⁻¹ u⊥ ≥ 1/(u⊥ᵀ S u⊥) (the CRLB), equal only when S is
    isotropic (the paper's quadrature TRF with independent noise)."""
    up = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
    return np.asarray(np.sqrt(np.maximum(np.einsum("...i,ij,...j->...", up, np.linalg.inv(S), up), 0.0)))


def mle(formation: Formation, delays_m: ArrayLike, noise: NoiseModel) -> AoaEstimate:
    """Exact global ML estimate of φ0 for any formation and noise covariance (eq. 3 for the DRF).

    ``delays_m`` has shape ``(..., K, n)`` (a batch of data sets is allowed). With independent equal
    noise (the paper's model) the weights cancel and this is eq. 3 exactly.
    """
    y = _stacked(formation, delays_m)
    P = formation.design_matrix()
    Cinv_P = np.linalg.solve(covariance(formation, noise), P)
    S = P.T @ Cinv_P
    b = y @ Cinv_P  # (..., 2)
    vals, vecs = np.linalg.eigh(S)
    h = b @ vecs
    w1, w2, amb = circle_lsq(vals[0], vals[1], h[..., 0], h[..., 1])
    phi = _angle_from_eig(vecs, w1, w2)
    return AoaEstimate(phi, _std_at(S, phi), amb, P.shape[0])


def gls(formation: Formation, delays_m: ArrayLike, noise: NoiseModel) -> AoaEstimate:
    """Generalised least squares for A = u(φ0) as an unconstrained 2-vector, then φ̂ = its angle.

    This is the BLUE of u(φ0) for any noise covariance; for the quadrature TRF with the paper's noise it
    is eq. 10. The unit-norm constraint is ignored, so it needs a non-singular S (not collinear stops).
    """
    y = _stacked(formation, delays_m)
    P = formation.design_matrix()
    Cinv_P = np.linalg.solve(covariance(formation, noise), P)
    S = P.T @ Cinv_P
    if np.linalg.cond(S) > 1e12:
        raise ValueError("gls needs stops that are not all collinear with the CR (S is singular)")
    a = np.linalg.solve(S, (y @ Cinv_P)[..., None])[..., 0]
    phi = np.asarray(np.arctan2(a[..., 1], a[..., 0]))
    return AoaEstimate(phi, _gls_std_at(S, phi), np.zeros(phi.shape, dtype=bool), P.shape[0])


def _design_checked(
    positions_m: ArrayLike, delays_m: ArrayLike, cov_m2: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    P = np.asarray(positions_m, dtype=np.float64)
    y = np.asarray(delays_m, dtype=np.float64)
    C = np.asarray(cov_m2, dtype=np.float64)
    if P.ndim != 2 or P.shape[1] != 2 or P.shape[0] < 1:
        raise ValueError(f"positions_m must have shape (N, 2), got {P.shape}")
    if y.shape != (P.shape[0],) or C.shape != (P.shape[0], P.shape[0]):
        raise ValueError(f"delays_m must be ({P.shape[0]},) and cov_m2 ({P.shape[0]}, {P.shape[0]})")
    if not (np.isfinite(P).all() and np.isfinite(y).all() and np.isfinite(C).all()):
        raise ValueError("positions_m, delays_m and cov_m2 must be finite")
    return P, y, C


def mle_design(positions_m: ArrayLike, delays_m: ArrayLike, cov_m2: ArrayLike) -> AoaEstimate:
    """Exact global ML of φ0 from any set of DToAs: y_i = p_i·u(φ0) + n, n ~ N(0, C) (eq. 1 per row).

    For measured data whose rows do not share one formation (missing stops, pulses averaged per stop,
    measured rather than planned positions): ``positions_m`` (N, 2) is each ER's East/North relative to
    the CR, ``delays_m`` (N,) the DToAs c·(T_C − T_E), ``cov_m2`` their covariance.
    """
    P, y, C = _design_checked(positions_m, delays_m, cov_m2)
    Cinv_P = np.linalg.solve(C, P)
    S = P.T @ Cinv_P
    b = y @ Cinv_P
    vals, vecs = np.linalg.eigh(S)
    h = b @ vecs
    w1, w2, amb = circle_lsq(vals[0], vals[1], h[..., 0], h[..., 1])
    phi = _angle_from_eig(vecs, w1, w2)
    return AoaEstimate(phi, _std_at(S, phi), amb, P.shape[0])


def mirror_candidate(
    positions_m: ArrayLike, delays_m: ArrayLike, cov_m2: ArrayLike, phi_rad: float
) -> tuple[float, float] | None:
    """The other local minimum of the ML cost on the circle, if there is one, and how much worse it fits.

    With w = (cos α, sin α) in the eigenbasis of S the cost is the trigonometric polynomial
    J(α) = s₁cos²α + s₂sin²α − 2h₁cos α − 2h₂sin α (``circle_lsq``), and χ² = yᵀC⁻¹y + J. It has one or
    two local minima: two when the stops are (nearly) collinear with the CR, the second then close to
    the mirror of φ̂ about their line. Returns (φ₂, Δχ² = J(φ₂) − J(φ̂) ≥ 0), or None when φ̂ is the only
    minimum. A small Δχ² means the data cannot tell the bearing from its mirror, however small the
    CRLB at φ̂ is: the geometry a team actually has (an explorer silent, stops missing) decides, not the
    plan. Minima are bracketed on a 0.1° grid and polished by Newton steps on J′.
    """
    P, y, C = _design_checked(positions_m, delays_m, cov_m2)
    Cinv_P = np.linalg.solve(C, P)
    S = P.T @ Cinv_P
    b = y @ Cinv_P
    vals, vecs = np.linalg.eigh(S)
    (s1, s2), (h1, h2) = vals, b @ vecs
    a = np.linspace(-np.pi, np.pi, 3600, endpoint=False)

    def cost(x: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.asarray(s1 * np.cos(x) ** 2 + s2 * np.sin(x) ** 2 - 2 * h1 * np.cos(x) - 2 * h2 * np.sin(x))

    J = cost(a)
    local = np.flatnonzero((np.roll(J, 1) > J) & (np.roll(J, -1) >= J))
    x = a[local]
    for _ in range(8):  # Newton on J'(α) = 0 from each bracketed minimum
        d1 = (s2 - s1) * np.sin(2 * x) + 2 * h1 * np.sin(x) - 2 * h2 * np.cos(x)
        d2 = 2 * (s2 - s1) * np.cos(2 * x) + 2 * h1 * np.cos(x) + 2 * h2 * np.sin(x)
        x = x - np.where(d2 > 0, d1 / np.where(d2 > 0, d2, 1.0), 0.0)
    phis = np.asarray(_angle_from_eig(vecs, np.cos(x), np.sin(x)))
    costs = cost(x)
    far = np.abs(np.angle(np.exp(1j * (phis - phi_rad)))) > np.radians(0.5)  # not φ̂ itself
    if not far.any():
        return None
    k = int(np.argmin(np.where(far, costs, np.inf)))
    best = float(np.min(costs))
    return float(phis[k]), max(float(costs[k]) - best, 0.0)


def gls_design(positions_m: ArrayLike, delays_m: ArrayLike, cov_m2: ArrayLike) -> AoaEstimate:
    """GLS (the BLUE of u(φ0)) from any set of DToAs, as :func:`mle_design`; needs a non-singular S."""
    P, y, C = _design_checked(positions_m, delays_m, cov_m2)
    Cinv_P = np.linalg.solve(C, P)
    S = P.T @ Cinv_P
    if np.linalg.cond(S) > 1e12:
        raise ValueError("gls needs stops that are not all collinear with the CR (S is singular)")
    a = np.linalg.solve(S, y @ Cinv_P)
    phi = np.asarray(np.arctan2(a[1], a[0]))
    return AoaEstimate(phi, _gls_std_at(S, phi), np.zeros(phi.shape, dtype=bool), P.shape[0])


def _check_quadrature(formation: Formation) -> None:
    L = formation.radius_m
    theta = formation.theta_rad
    if formation.explorers != 2:
        raise ValueError(f"eq. 10 needs exactly two explorers, got {formation.explorers}")
    skew = np.angle(np.exp(1j * (theta[:, 0] - theta[:, 1] - np.pi / 2)))
    if not (np.allclose(L[:, 0], L[:, 1], rtol=1e-9, atol=1e-9) and np.allclose(skew, 0.0, atol=1e-9)):
        raise ValueError("eq. 10 needs the quadrature formation: L2(k) = L1(k) and θ2(k) = θ1(k) − π/2")


def blue_quadrature(formation: Formation, delays_m: ArrayLike, noise: NoiseModel) -> AoaEstimate:
    """Eq. 10 for the quadrature TRF: Â0 = Σ ẑ(k)·L(k)·e^{−jθ1(k)} / Σ L²(k), φ̂0 = −arg Â0.

    ẑ(k) = y1(k) + j·y2(k) (eq. 9) in metres, so the paper's factor c is already inside y. Its
    standard error is the delta-method one for the given noise (σ/√ΣL² for the paper's noise, which is
    √(var[Â0]/2) of eq. 10).
    """
    _check_quadrature(formation)
    y = np.asarray(delays_m, dtype=np.float64)
    _stacked(formation, y)
    L = formation.radius_m[:, 0]
    theta1 = formation.theta_rad[:, 0]
    z = y[..., 0] + 1j * y[..., 1]  # eq. 9
    A0 = np.sum(z * L * np.exp(-1j * theta1), axis=-1) / np.sum(L**2)  # eq. 10
    phi = np.asarray(-np.angle(A0))
    # Â0 = conj of the unweighted statistic b = Pᵀy over ΣL²; propagate its covariance to the angle.
    P = formation.design_matrix()
    cov_b = P.T @ covariance(formation, noise) @ P / np.sum(L**2) ** 2
    up = np.stack([-np.sin(phi), np.cos(phi)], axis=-1)
    var = np.einsum("...i,ij,...j->...", up, cov_b, up)
    return AoaEstimate(phi, np.asarray(np.sqrt(var)), np.zeros(phi.shape, dtype=bool), P.shape[0])
