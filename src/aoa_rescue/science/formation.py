"""Trajectories: where each explorer (ER) stops, relative to the central robot (CR).

A :class:`Formation` is the array of ER stops, shape ``(K, n_explorers, 2)`` (East, North, metres). The
builders cover the paper's double-robot formation (DRF, eq. 4/5) with a constant ψ or a per-step Ψ, its
triple-robot quadrature formation (TRF, eq. 7), the two-ER formation of OP-2 (eq. 6), and an
isotropic formation for any number of ERs (our extension, see :func:`isotropic`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aoa_rescue.science import _checks
from aoa_rescue.science.angles import unit

__all__ = ["Formation", "drf", "isotropic", "opposed", "pair", "trf"]

_HALF_PI = math.pi / 2.0


@dataclass(frozen=True)
class Formation:
    """ER stops around the CR; the CR sits at the origin for the whole schedule.

    Attributes:
        stops_m: read-only array ``(K, n_explorers, 2)``: East and North of ER m at stop k, metres.
        kind: a short label (``"drf"``, ``"trf"``, ``"isotropic"``, ``"pair"``, ``"custom"``).
        psi_rad: the per-step ψ of each ER's steps when built from eq. 4, shape ``(K − 1,)``; else None.
    """

    stops_m: NDArray[np.float64]
    kind: str = "custom"
    psi_rad: NDArray[np.float64] | None = field(default=None)

    def __post_init__(self) -> None:
        stops = _checks.finite("stops_m", self.stops_m)
        if stops.ndim != 3 or stops.shape[2] != 2 or stops.shape[0] < 1 or stops.shape[1] < 1:
            raise ValueError(f"stops_m must have shape (K, n_explorers, 2), got {stops.shape}")
        stops.setflags(write=False)
        object.__setattr__(self, "stops_m", stops)
        if self.psi_rad is not None:
            psi = np.array(self.psi_rad, dtype=np.float64)
            psi.setflags(write=False)
            object.__setattr__(self, "psi_rad", psi)

    @property
    def stops(self) -> int:
        """K, the number of stopping points."""
        return int(self.stops_m.shape[0])

    @property
    def explorers(self) -> int:
        """The number of ERs (M − 1)."""
        return int(self.stops_m.shape[1])

    @property
    def radius_m(self) -> NDArray[np.float64]:
        """L_m(k), shape ``(K, n_explorers)``."""
        return np.asarray(np.hypot(self.stops_m[..., 0], self.stops_m[..., 1]))

    @property
    def theta_rad(self) -> NDArray[np.float64]:
        """θ_m(k), shape ``(K, n_explorers)``."""
        return np.asarray(np.arctan2(self.stops_m[..., 1], self.stops_m[..., 0]))

    def design_matrix(self) -> NDArray[np.float64]:
        """P with ``delay_m = P @ u(φ0)``: one row per measurement, ordered stop-major (k, then m)."""
        return np.asarray(self.stops_m.reshape(-1, 2).copy())

    def path_length_m(self) -> NDArray[np.float64]:
        """Distance each ER flies between its first and last stop, shape ``(n_explorers,)``."""
        steps = np.diff(self.stops_m, axis=0)
        return np.asarray(np.hypot(steps[..., 0], steps[..., 1]).sum(axis=0))


def _psi_vector(psi_rad: ArrayLike, stops: int) -> NDArray[np.float64]:
    psi = _checks.finite("psi_rad", psi_rad)
    if psi.ndim == 0:
        psi = np.full(stops - 1, float(psi))
    if psi.shape != (stops - 1,):
        raise ValueError(f"psi_rad must be a scalar or have K − 1 = {stops - 1} elements, got {psi.shape}")
    if np.any(np.abs(psi) > _HALF_PI + 1e-12):
        raise ValueError(f"psi_rad must lie in [−π/2, π/2] (±90°), got {np.degrees(psi).round(3).tolist()}°")
    return psi


def _walk(
    start_m: NDArray[np.float64], step_m: float, psi: NDArray[np.float64], sense: float
) -> NDArray[np.float64]:
    """Eq. 4: q(k+1) = q(k) + d·u(−ψ(k) + π/2 + θ(k)); ``sense = −1`` gives the mirror (clockwise) walk."""
    q = np.empty((psi.size + 1, 2))
    q[0] = start_m
    for k, psi_k in enumerate(psi):
        theta_k = math.atan2(q[k, 1], q[k, 0])
        q[k + 1] = q[k] + step_m * unit(theta_k + sense * (_HALF_PI - psi_k))
    return q


def drf(
    radius_m: float, step_m: float, stops: int, psi_rad: ArrayLike = 0.0, *, clockwise: bool = False
) -> Formation:
    """Double-robot formation (eq. 4/5): one ER starting at ``[L0, 0]`` (θ1(0) = 0), K stops.

    ``psi_rad`` is the constant ψ of OP-1 or the full vector Ψ of K − 1 angles. ψ = 0 steps along the
    counter-clockwise tangent, as eq. 4 is printed; ψ = +π/2 steps radially outwards. ``clockwise=True``
    builds the mirror image (footnote 5's clockwise motion): the same trajectory reflected in the x axis.
    """
    L0 = _checks.positive("radius_m", radius_m)
    d = _checks.positive("step_m", step_m)
    K = _checks.count("stops", stops)
    psi = _psi_vector(psi_rad, K)
    q = _walk(np.array([L0, 0.0]), d, psi, -1.0 if clockwise else 1.0)
    return Formation(q[:, None, :], kind="drf", psi_rad=psi)


def trf(radius_m: float, step_m: float, stops: int, psi_rad: ArrayLike = _HALF_PI) -> Formation:
    """Triple-robot quadrature formation (eq. 7): ER1 walks eq. 4, ER2 stays at θ1 − π/2 on the same circle.

    The default ψ = π/2 (radial steps) maximises Σ L²(k) and so minimises var[Â0] of eq. 10.
    """
    L0 = _checks.positive("radius_m", radius_m)
    d = _checks.positive("step_m", step_m)
    K = _checks.count("stops", stops)
    psi = _psi_vector(psi_rad, K)
    q1 = _walk(np.array([L0, 0.0]), d, psi, 1.0)
    q2 = np.stack([q1[:, 1], -q1[:, 0]], axis=-1)  # rotation by −π/2 keeps L2 = L1, θ2 = θ1 − π/2
    return Formation(np.stack([q1, q2], axis=1), kind="trf", psi_rad=psi)


def pair(radius_m: float, xi_rad: float) -> Formation:
    """The one-stop two-ER formation of OP-2 (eq. 6): both ERs at radius L0, θ1 = 0 and θ2 = ξ."""
    L0 = _checks.positive("radius_m", radius_m)
    xi = float(_checks.finite("xi_rad", xi_rad))
    return Formation(L0 * unit(np.array([[0.0, xi]])), kind="pair")


def isotropic(radius_m: float, step_m: float, stops: int, explorers: int) -> Formation:
    """n ≥ 2 ERs at θ_m = −mπ/n on one circle, all stepping radially outwards (our design for M > 3).

    Σ_m e^{j2θ_m} = 0 makes the Fisher matrix isotropic (the CRLB does not depend on φ0), and radial steps
    give every ER the largest L(k) = L0 + k·d its step allows; together they minimise the φ0-averaged CRLB
    among all trajectories with that start radius and step (see :mod:`aoa_rescue.science.design`). For
    n = 2 this is exactly the paper's quadrature TRF.
    """
    L0 = _checks.positive("radius_m", radius_m)
    d = _checks.positive("step_m", step_m)
    K = _checks.count("stops", stops)
    n = _checks.count("explorers", explorers, minimum=2)
    theta = -np.arange(n) * math.pi / n
    radii = L0 + d * np.arange(K)
    stops_m = radii[:, None, None] * unit(theta)[None, :, :]
    return Formation(stops_m, kind="isotropic", psi_rad=np.full(K - 1, _HALF_PI))


def opposed(radius_m: float, step_m: float, stops: int) -> Formation:
    """Two ERs on opposite sides of the CR, their axis alternating between two perpendicular lines, the
    radius growing by d a stop.

    ER1 stops at L_k·u((k mod 2)·π/2), ER2 at −L_k·u((k mod 2)·π/2), L_k = L0 + k·d. Why: near the emitter each DToA is
    p·u(φ) minus a curvature term that is even in p, so the pair's difference carries the bearing and its
    sum the range; the bearing's information is then orthogonal to the range's (the Fisher matrix has no
    φ–κ term), and the CR's error, common to both DToAs, cancels in the difference. The quadrature TRF
    with radial steps has neither property: its near-field bearing is biased, and once the range is a
    nuisance its honest σ is 2.7–4.2× its CRLB at K = 2–6, where the opposed design's is 1.04–1.14× the
    quadrature's CRLB (``science.nearfield.honest_std_rad``, 50 m–2 km, ground ±10 m). Each stop is on one
    line through the CR, so a single stop cannot tell the bearing from its mirror: use K ≥ 2. No leg
    passes nearer the CR than L_k·L_{k+1}/√(L_k² + L_{k+1}²) ≥ L0/√2.
    """
    L0 = _checks.positive("radius_m", radius_m)
    d = _checks.positive("step_m", step_m)
    K = _checks.count("stops", stops)
    radii = L0 + d * np.arange(K)
    axis = unit((np.arange(K) % 2) * _HALF_PI)  # (K, 2): East, North, East, … (never back through the CR)
    q1 = radii[:, None] * axis
    return Formation(np.stack([q1, -q1], axis=1), kind="opposed")
