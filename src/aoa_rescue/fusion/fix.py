"""Crossing several teams' bearings: the emitter's position with an error ellipse, in WGS84.

Two steps. (1) ML over bearings: minimise Σ_t wrap(β_t(x) − φ_t)² / σ_t², with β_t(x) the direction from
team t's CR to x; Gauss–Newton from the weighted least-squares crossing of the bearing lines. (2) Because
the teams sit a few hundred metres from the emitter, the plane wave of eq. 1 is biased there (the delay
has a curvature term ≈ L² sin²(θ − φ)/(2R), metres at our baselines); so the fix is refined by ML on
every team's averaged DToAs with the exact spherical model d = |x − r_C| − |x − r_E| (emitter on the
ground, vehicles at their reported heights), and each team's bearing is re-estimated at the fix's range.
The covariance is the inverse Fisher information at the solution; the 95 % ellipse scales it by χ²₂(0.95),
or by 2·F(2, ν)(0.95) when the teams' noise was estimated from their data (ν: the fewest degrees of freedom
among them), which is the exact level for a Gaussian model whose noise scale is estimated.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy import stats

from aoa_rescue.geodesy import enu_to_geodetic
from aoa_rescue.plan.scenario import LatLon
from aoa_rescue.science.angles import wrap_pi

__all__ = [
    "BearingLine",
    "Ellipse",
    "Fix",
    "SphericalTeam",
    "level_2d",
    "refine_spherical",
    "triangulate",
]

CHI2_2_95 = 5.991464547107979


def level_2d(dof: float) -> float:
    """Δχ² of a 95 % region in the plane: χ²₂(0.95) for a known noise, 2·F(2, ν)(0.95) for an estimated one."""
    return CHI2_2_95 if not math.isfinite(dof) else 2.0 * float(stats.f.ppf(0.95, 2, dof))


@dataclass(frozen=True)
class BearingLine:
    """One team's bearing from its CR at ``origin_m`` (East, North in the common frame)."""

    team: str
    origin_m: tuple[float, float]
    phi_rad: float
    std_rad: float


@dataclass(frozen=True)
class Ellipse:
    """The 95 % error ellipse: semi-axes in metres and the bearing of the major axis (degrees from North)."""

    semi_major_m: float
    semi_minor_m: float
    major_bearing_deg: float
    confidence: float = 0.95

    @classmethod
    def of(cls, cov_m2: np.ndarray, dof: float = math.inf) -> Ellipse:
        """The 95 % ellipse of a 2×2 East/North covariance (``dof``: of the noise estimate behind it)."""
        vals, vecs = np.linalg.eigh(cov_m2)
        major = vecs[:, 1]
        q = level_2d(dof)
        return cls(
            math.sqrt(q * max(vals[1], 0.0)),
            math.sqrt(q * max(vals[0], 0.0)),
            math.degrees(math.atan2(major[0], major[1])) % 180.0,
        )


@dataclass(frozen=True)
class Fix:
    """The emitter's estimated position: common-frame East/North, its covariance, WGS84, diagnostics."""

    east_m: float
    north_m: float
    cov_m2: np.ndarray
    lat_deg: float
    lon_deg: float
    method: str
    iterations: int
    converged: bool
    warnings: tuple[str, ...] = ()
    dof: float = math.inf  # degrees of freedom of the noise estimate behind cov_m2 (∞: the planned noise)

    @property
    def ellipse(self) -> Ellipse:
        """The 95 % error ellipse."""
        return Ellipse.of(self.cov_m2, self.dof)

    def to_json(self) -> dict[str, object]:
        """For ``--json`` and the console."""
        el = self.ellipse
        return {
            "lat_deg": round(self.lat_deg, 8),
            "lon_deg": round(self.lon_deg, 8),
            "method": self.method,
            "ellipse": {
                "semi_major_m": round(el.semi_major_m, 3),
                "semi_minor_m": round(el.semi_minor_m, 3),
                "major_bearing_deg": round(el.major_bearing_deg, 2),
                "confidence": el.confidence,
            },
            "warnings": list(self.warnings),
        }

    def mahalanobis2(self, east_m: float, north_m: float) -> float:
        """(x − x̂)ᵀ Σ⁻¹ (x − x̂): χ²₂-distributed at the truth when the model holds."""
        d = np.array([east_m - self.east_m, north_m - self.north_m])
        return float(d @ np.linalg.solve(self.cov_m2, d))


def _initial(lines: Sequence[BearingLine]) -> np.ndarray:
    A = np.array([[-math.sin(b.phi_rad), math.cos(b.phi_rad)] for b in lines])
    rhs = np.array([A[i] @ np.array(b.origin_m) for i, b in enumerate(lines)])
    w = np.array([1.0 / b.std_rad**2 for b in lines])
    return np.asarray(np.linalg.solve((A.T * w) @ A, (A.T * w) @ rhs))


def _to_fix(
    x: np.ndarray, cov: np.ndarray, ref: LatLon, method: str, nit: int, ok: bool, warnings: list[str]
) -> Fix:
    lat, lon, _ = enu_to_geodetic(x[0], x[1], 0.0, ref.lat_deg, ref.lon_deg)
    return Fix(float(x[0]), float(x[1]), cov, float(lat), float(lon), method, nit, ok, tuple(warnings))


def triangulate(lines: Sequence[BearingLine], ref: LatLon, max_iter: int = 50) -> Fix:
    """ML position from two or more bearings (step 1 of the module docstring)."""
    if len(lines) < 2:
        raise ValueError(f"triangulation needs at least two bearings, got {len(lines)}")
    o = np.array([b.origin_m for b in lines])
    phi = np.array([b.phi_rad for b in lines])
    w = np.array([1.0 / b.std_rad**2 for b in lines])
    x = _initial(lines)
    ok, nit = False, 0
    for nit in range(1, max_iter + 1):  # noqa: B007
        d = x - o
        r2 = np.einsum("ij,ij->i", d, d)
        res = wrap_pi(np.arctan2(d[:, 1], d[:, 0]) - phi)
        J = np.stack([-d[:, 1] / r2, d[:, 0] / r2], axis=1)
        step = np.linalg.solve((J.T * w) @ J, -(J.T * w) @ res)
        x = x + step
        if float(np.linalg.norm(step)) < 1e-6:
            ok = True
            break
    d = x - o
    r2 = np.einsum("ij,ij->i", d, d)
    J = np.stack([-d[:, 1] / r2, d[:, 0] / r2], axis=1)
    cov = np.linalg.inv((J.T * w) @ J)
    warnings = [
        f"the fix is behind team {b.team}'s bearing"
        for b, di in zip(lines, d, strict=True)
        if di @ np.array([math.cos(b.phi_rad), math.sin(b.phi_rad)]) < 0
    ]
    return _to_fix(x, cov, ref, "bearings", nit, ok, warnings)


@dataclass(frozen=True)
class SphericalTeam:
    """One team's averaged DToAs with absolute positions (common-frame ENU) for the spherical model."""

    team: str
    er_enu_m: np.ndarray  # (N, 3)
    cr_enu_m: np.ndarray  # (N, 3)
    dtoa_m: np.ndarray  # (N,)
    cov_m2: np.ndarray  # (N, N)

    def model(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Predicted DToAs at emitter (x, y, 0) and their Jacobian (N, 2)."""
        s = np.array([x[0], x[1], 0.0])
        dc, de = s - self.cr_enu_m, s - self.er_enu_m
        rc, re = np.linalg.norm(dc, axis=1), np.linalg.norm(de, axis=1)
        return rc - re, (dc / rc[:, None] - de / re[:, None])[:, :2]


def refine_spherical(
    teams: Sequence[SphericalTeam], start: Fix, ref: LatLon, max_iter: int = 50, dof: float = math.inf
) -> Fix:
    """ML position from every team's DToAs with the spherical model (step 2), from ``start``; ``dof``
    of the noise estimate in the teams' covariances."""
    x = np.array([start.east_m, start.north_m])
    Cinv = [np.linalg.inv(t.cov_m2) for t in teams]
    ok, nit = False, 0
    for nit in range(1, max_iter + 1):  # noqa: B007
        H, g = np.zeros((2, 2)), np.zeros(2)
        for t, W in zip(teams, Cinv, strict=True):
            h, J = t.model(x)
            H += J.T @ W @ J
            g += J.T @ W @ (t.dtoa_m - h)
        step = np.linalg.solve(H, g)
        x = x + step
        if float(np.linalg.norm(step)) < 1e-6:
            ok = True
            break
    H = np.zeros((2, 2))
    for t, W in zip(teams, Cinv, strict=True):
        _, J = t.model(x)
        H += J.T @ W @ J
    fix = _to_fix(x, np.linalg.inv(H), ref, "spherical DToA ML", nit, ok, list(start.warnings))
    return replace(fix, dof=dof)
