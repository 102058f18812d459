"""A team's bearing when the emitter may be near: the spherical model with the range as a nuisance.

The paper's plane wave, y = P·u(φ), is the far-field limit of the exact delay of a pulse from an emitter
at s to the CR at c and an ER at e,

    d(s) = |s − c| − |s − e|,   s = (o + R·u(φ), z),

with o the CR's mean horizontal position, R the horizontal range and z the emitter's height (on the
ground, known only within a tolerance). To second order d ≈ p·u·cos ω − (|p|² − (p·u)²)/(2R): the
curvature term biases the plane-wave bearing by about L_max/(2R) radians, which at 50 m–2 km and our
baselines is many σ. Here R is a nuisance parameter constrained to what the scenario knows,
κ = 1/R ∈ [1/R_max, 1/R_min], and z ∈ [z_min, z_max]. For each (κ, z) of a grid the bearing is fitted
by Gauss–Newton, giving χ²(κ, z), φ̂(κ, z) and the conditional variance v(κ, z). The profile likelihood
of φ, min over (κ, z) of χ²(φ; κ, z), is quadratic in φ for each (κ, z) to the order we need, so its
level set is a union of intervals:

    {φ : χ²_p(φ) − χ²_min ≤ q} = ∪ φ̂(κ, z) ± √(v(κ, z)·(q − χ²(κ, z) + χ²_min)),

with q the level of a 95 % region (see :func:`profile_bearing`). When the data fix the range
the union shrinks to the conditional interval; when they do not (a lone team, radial stops) it spans
every bearing a plausible range gives: wide, but true. κ is gridded uniformly because the bias is
linear in κ, then refined around the best κ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "CHI2_2_95",
    "ProfileBearing",
    "RangeSpan",
    "honest_std_rad",
    "plane_wave_bias_rad",
    "profile_bearing",
]

KAPPA_POINTS = 64  # the coarse grid in 1/R
KAPPA_REFINE = 33  # the fine grid between the best coarse point's neighbours
HEIGHT_POINTS = 3  # the emitter's height, from z_min to z_max
GN_ITERATIONS = 12
GN_MAX_STEP_RAD = 0.25
CHI2_2_95 = 5.991464547107979


@dataclass(frozen=True)
class RangeSpan:
    """What the scenario knows of where the emitter can be: horizontal range from the CR and height.

    Heights are in the frame of the data (Up of the team's East/North/Up: 0 is the take-off ground).
    """

    range_min_m: float
    range_max_m: float
    height_min_m: float = 0.0
    height_max_m: float = 0.0

    def __post_init__(self) -> None:
        if not (0.0 < self.range_min_m <= self.range_max_m and math.isfinite(self.range_max_m)):
            raise ValueError(
                f"need 0 < range_min_m ≤ range_max_m, got {self.range_min_m}, {self.range_max_m}"
            )
        if not self.height_min_m <= self.height_max_m:
            raise ValueError(
                f"need height_min_m ≤ height_max_m, got {self.height_min_m}, {self.height_max_m}"
            )

    def narrowed(self, range_min_m: float, range_max_m: float) -> RangeSpan:
        """The span cut to [range_min_m, range_max_m] (a fix's range), never empty."""
        lo = min(max(range_min_m, self.range_min_m), self.range_max_m)
        hi = max(min(range_max_m, self.range_max_m), lo)
        return RangeSpan(lo, hi, self.height_min_m, self.height_max_m)

    def kappas(self, n: int) -> NDArray[np.float64]:
        """Up to n values of 1/R, evenly spaced from 1/range_max_m to 1/range_min_m (fewer, down to 5,
        when the span is narrow: a fix's range ± a few σ)."""
        lo, hi = 1.0 / self.range_max_m, 1.0 / self.range_min_m
        return np.linspace(lo, hi, int(np.clip(math.ceil(n * (hi - lo) / hi), 5, n)))

    def heights(self) -> NDArray[np.float64]:
        """The heights tried: one when the height is known."""
        if self.height_max_m - self.height_min_m < 1e-9:
            return np.array([self.height_min_m])
        return np.linspace(self.height_min_m, self.height_max_m, HEIGHT_POINTS)


@dataclass(frozen=True)
class ProfileBearing:
    """The profile-likelihood bearing and its interval.

    Attributes:
        phi_rad: the ML bearing (over φ, κ, z); low_rad, high_rad: the interval's ends (low ≤ phi ≤ high,
        unwrapped around phi_rad); conditional_half_rad: the half-width the interval would have were the
        range the ML one (what a plane-wave σ would suggest); range_m: the ML range; chi2: its misfit.
    """

    phi_rad: float
    low_rad: float
    high_rad: float
    conditional_half_rad: float
    range_m: float
    height_m: float
    chi2: float

    @property
    def centre_rad(self) -> float:
        """The middle of the interval: the bearing to print when the interval is lopsided."""
        return 0.5 * (self.low_rad + self.high_rad)

    @property
    def half_rad(self) -> float:
        """Half the interval's width."""
        return 0.5 * (self.high_rad - self.low_rad)


def _rows(
    er_enu_m: ArrayLike, cr_enu_m: ArrayLike, dtoa_m: ArrayLike, cov_m2: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    e = np.asarray(er_enu_m, dtype=np.float64)
    c = np.asarray(cr_enu_m, dtype=np.float64)
    y = np.asarray(dtoa_m, dtype=np.float64)
    W = np.linalg.inv(np.asarray(cov_m2, dtype=np.float64))
    n = y.shape[0]
    if e.shape != (n, 3) or c.shape != (n, 3) or W.shape != (n, n):
        raise ValueError(f"need er/cr (N, 3), dtoa (N,), cov (N, N); got {e.shape}, {c.shape}, {y.shape}")
    return e, c, y, W


def _model(
    e: NDArray[np.float64], c: NDArray[np.float64], s: NDArray[np.float64], perp: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Delays (G, N) at emitters s (G, 3) and their derivative along the horizontal direction perp (G, 2)."""
    dc = s[:, None, :] - c[None]
    de = s[:, None, :] - e[None]
    rc = np.sqrt(np.einsum("gni,gni->gn", dc, dc))
    re = np.sqrt(np.einsum("gni,gni->gn", de, de))
    grad = dc[..., :2] / rc[..., None] - de[..., :2] / re[..., None]
    return rc - re, np.einsum("gni,gi->gn", grad, perp)


def _fit_phi(
    e: NDArray[np.float64],
    c: NDArray[np.float64],
    y: NDArray[np.float64],
    W: NDArray[np.float64],
    kappa: NDArray[np.float64],
    z: NDArray[np.float64],
    phi0_rad: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Gauss–Newton in φ at each (κ, z): (φ̂, χ², conditional variance), each of shape (G,)."""
    o = c[:, :2].mean(axis=0)
    R = 1.0 / kappa
    phi = np.full(kappa.shape, phi0_rad)
    info = np.ones_like(phi)
    r = np.zeros((kappa.size, y.size))
    for _ in range(GN_ITERATIONS):
        u = np.stack([np.cos(phi), np.sin(phi)], axis=1)
        perp = np.stack([-np.sin(phi), np.cos(phi)], axis=1) * R[:, None]
        s = np.column_stack([o + u * R[:, None], z])
        d, J = _model(e, c, s, perp)
        r = y - d
        JW = J @ W
        info = np.maximum(np.einsum("gn,gn->g", JW, J), 1e-300)
        step = np.clip(np.einsum("gn,gn->g", JW, r) / info, -GN_MAX_STEP_RAD, GN_MAX_STEP_RAD)
        phi = phi + step
        if float(np.max(np.abs(step))) < 1e-6:
            break
    u = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    s = np.column_stack([o + u * R[:, None], z])
    d, _ = _model(e, c, s, np.zeros((kappa.size, 2)))
    r = y - d
    chi2 = np.einsum("gn,nm,gm->g", r, W, r)
    return phi, chi2, 1.0 / info


def profile_bearing(
    er_enu_m: ArrayLike,
    cr_enu_m: ArrayLike,
    dtoa_m: ArrayLike,
    cov_m2: ArrayLike,
    phi0_rad: float,
    span: RangeSpan,
    q: float = CHI2_2_95,
) -> ProfileBearing:
    """The profile-likelihood interval of the bearing over the span (module docstring), from φ0.

    ``er_enu_m``, ``cr_enu_m`` (N, 3): each row's ER and CR positions in one East/North/Up frame;
    ``dtoa_m`` (N,) the averaged delays |s − c| − |s − e|; ``cov_m2`` their covariance; ``q`` the
    level of Δχ²: χ²₂(0.95) by default, the projection of the joint 95 % region of bearing and range
    (the profile's own χ²₁ level covered only 88–90 % at 100 m with radial stops and an uncertain
    height, where the likelihood's ridge is curved); 2·F(2, ν)(0.95) when the noise is estimated.
    Angles are counter-clockwise from East in that frame. Pure; the fit starts from ``phi0_rad``.
    """
    e, c, y, W = _rows(er_enu_m, cr_enu_m, dtoa_m, cov_m2)
    heights = span.heights()
    coarse = span.kappas(KAPPA_POINTS)
    kk, zz = np.meshgrid(coarse, heights, indexing="ij")
    phi, chi2, var = _fit_phi(e, c, y, W, kk.ravel(), zz.ravel(), phi0_rad)
    kk_all, zz_all = kk.ravel(), zz.ravel()
    # refine κ wherever the profile is near its level, finely enough that φ̂ moves < 0.2 σ a step
    near = np.flatnonzero((chi2 - chi2.min() <= q + 4.0).reshape(coarse.size, heights.size).any(axis=1))
    i0, i1 = max(int(near[0]) - 1, 0), min(int(near[-1]) + 1, coarse.size - 1)
    spread = float(np.ptp(np.angle(np.exp(1j * (phi - phi[np.argmin(chi2)])))))
    steps = int(np.clip(math.ceil(spread / (0.2 * math.sqrt(float(var.min())))), KAPPA_REFINE, 1024))
    steps = int(np.clip(steps * (i1 - i0) / coarse.size, KAPPA_REFINE, 1024))
    if i1 > i0:
        fine = np.linspace(coarse[i0], coarse[i1], steps)
        fk, fz = np.meshgrid(fine, heights, indexing="ij")
        p2, c2, v2 = _fit_phi(e, c, y, W, fk.ravel(), fz.ravel(), float(phi[np.argmin(chi2)]))
        kk_all = np.concatenate([kk_all, fk.ravel()])
        zz_all = np.concatenate([zz_all, fz.ravel()])
        phi, chi2, var = np.concatenate([phi, p2]), np.concatenate([chi2, c2]), np.concatenate([var, v2])
    best = int(np.argmin(chi2))
    phi_best = float(phi[best])
    slack = q - (chi2 - chi2[best])
    ok = slack > 0.0
    half = np.sqrt(np.where(ok, slack, 0.0) * var)
    rel = np.angle(np.exp(1j * (phi - phi_best)))
    low = float(np.min((rel - half)[ok]))
    high = float(np.max((rel + half)[ok]))
    return ProfileBearing(
        phi_best,
        phi_best + low,
        phi_best + high,
        float(math.sqrt(q * var[best])),
        float(1.0 / kk_all[best]),
        float(zz_all[best]),
        float(chi2[best]),
    )


def plane_wave_bias_rad(
    er_enu_m: ArrayLike,
    cr_enu_m: ArrayLike,
    cov_m2: ArrayLike,
    phi_rad: float,
    span: RangeSpan,
) -> float:
    """The largest bias the plane-wave bearing can have over the span, linearised at ``phi_rad``.

    The plane-wave fit of data d(s) instead of P·u moves φ̂ by gᵀW·δ / gᵀW·g, with g = P·u⊥ its
    derivative and δ = d(s) − P·u(φ) the model's error, largest at the nearest range. Used to decide
    whether the plane wave may stand in for the spherical model (below a fraction of σ).
    """
    e, c, _, W = _rows(er_enu_m, cr_enu_m, np.zeros(len(np.asarray(er_enu_m))), cov_m2)
    P = e[:, :2] - c[:, :2]
    u = np.array([math.cos(phi_rad), math.sin(phi_rad)])
    g = P @ np.array([-u[1], u[0]])
    gw = g @ W
    worst = 0.0
    o = c[:, :2].mean(axis=0)
    for z in (span.height_min_m, span.height_max_m):
        for R in (span.range_min_m, span.range_max_m):
            s = np.array([[*(o + R * u), z]])
            d, _ = _model(e, c, s, np.zeros((1, 2)))
            worst = max(worst, abs(float(gw @ (d[0] - P @ u)) / float(gw @ g)))
    return worst


def honest_std_rad(
    stops_m: ArrayLike,
    cov_m2: ArrayLike,
    span: RangeSpan,
    altitude_m: float,
    ranges: int = 12,
    bearings: int = 36,
) -> float:
    """A design's honest σ of the bearing: the range and the ground's height as nuisances.

    The Fisher information of θ = (φ, κ, z) for the spherical model at the design's stops ``stops_m``
    (K, n, 2) around a CR at the origin, all at ``altitude_m``, with ``cov_m2`` the stacked DToAs'
    covariance; κ and z carry the information of their span as a prior (uniform: variance width²/12).
    var φ = [I⁻¹]_φφ (the Schur complement of the nuisances), averaged over a uniform bearing and taken
    at the worst range of ``ranges`` log-spaced ones in the span. Compare with the plane-wave CRLB,
    which takes the range as known and infinite.
    """
    P = np.asarray(stops_m, dtype=np.float64).reshape(-1, 2)
    W = np.linalg.inv(np.asarray(cov_m2, dtype=np.float64))
    e = np.column_stack([P, np.full(len(P), altitude_m)])
    c = np.tile([0.0, 0.0, altitude_m], (len(P), 1))
    k_lo, k_hi = 1.0 / span.range_max_m, 1.0 / span.range_min_m
    prior = np.diag(
        [
            0.0,
            12.0 / max(k_hi - k_lo, 1e-12) ** 2,
            12.0 / max(span.height_max_m - span.height_min_m, 1e-3) ** 2,
        ]
    )
    z0 = 0.5 * (span.height_min_m + span.height_max_m)
    worst = 0.0
    for R in np.geomspace(span.range_min_m, span.range_max_m, ranges):
        var = []
        for phi in np.linspace(0.0, 2 * math.pi, bearings, endpoint=False):
            u = np.array([math.cos(phi), math.sin(phi)])
            s = np.array([[*(R * u), z0]])
            perp = np.array([[-u[1], u[0]]]) * R
            _, j_phi = _model(e, c, s, perp)
            # ∂d/∂κ = ∂d/∂R · (−R²), ∂d/∂z: the model's gradient along u and along Up
            dc, de = s[0] - c, s[0] - e
            g = dc / np.linalg.norm(dc, axis=1)[:, None] - de / np.linalg.norm(de, axis=1)[:, None]
            J = np.column_stack([j_phi[0], -(R**2) * (g[:, :2] @ u), g[:, 2]])
            info = J.T @ W @ J + prior
            var.append(float(np.linalg.inv(info)[0, 0]))
        worst = max(worst, float(np.mean(var)))
    return math.sqrt(worst)
