"""The one predicted σ of a team's bearing: the planner, ``plan-mission``, the console and the termination
rule all use it, and it is the σ the fusion will print for the same stops (same noise model, same pulses).

With K stops of M explorers at ``stops_en_m`` (East/North of each ER from the CR), each DToA averaged over
the P pulses heard at its stop, the fusion's covariance (``fusion.team``) of the stacked DToAs is

    var(d̄_m(k)) = (s_E² + s_C²)/P + 2σ_b²,   cov(d̄_m(k), d̄_m'(k)) = s_C²/P + σ_b²   (m ≠ m'),
    cov(d̄_m(k), d̄_m'(k')) = σ_b² (1 + [m = m'])                                      (k ≠ k'),

with s_E = s_C = √(σ_d²/2 + σ_g²), σ_d the team's one-pulse DToA error, σ_g its GNSS error per axis and σ_b
its receivers' clock offset; each receiver's time transfer adds τ_k² = σ_e²·v(P, T) (``science.timing``:
its PPS edges' jitter through the fit, correlated over a stop, so it does not shrink as 1/P) to a stop's
block, 2τ_k² on the diagonal and τ_k² between explorers (the CR's). The Fisher information of the bearing φ is J(φ) = u⊥(φ)ᵀ S u⊥(φ) with
S = Pᵀ C⁻¹ P, and the predicted σ is √(mean over a uniform φ of 1/J(φ)): the CRLB averaged over the
unknown direction, exactly what ``crlb_uniform`` is for one pulse and no GNSS or clock error. P may
differ per stop (the pulses actually heard).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from aoa_rescue.science.timing import stop_timing_var_m2

__all__ = [
    "bearing_information",
    "predicted_std_by_stop_deg",
    "predicted_std_deg",
    "std_at_bearing_deg",
    "stop_covariance",
]

PHI_GRID = 720  # uniform bearings the CRLB is averaged over


def stop_covariance(
    stops: int,
    explorers: int,
    pulses: Sequence[int],
    dtoa_sigma_m: float,
    gnss_sigma_m: float = 0.0,
    clock_offset_sigma_m: float = 0.0,
    timing_sigma_ns: float = 0.0,
    pulse_period_s: float = 1.0,
) -> NDArray[np.float64]:
    """The (K·M, K·M) covariance of the stacked averaged DToAs (module docstring), stop-major."""
    s2 = dtoa_sigma_m**2 / 2.0 + gnss_sigma_m**2
    b2 = clock_offset_sigma_m**2
    n = stops * explorers
    names = np.tile(np.arange(explorers), stops)
    C = b2 * (1.0 + (names[:, None] == names[None, :]))
    for k in range(stops):
        p = max(int(pulses[k]), 1)
        t2 = stop_timing_var_m2(p, pulse_period_s, timing_sigma_ns)
        blk = np.full((explorers, explorers), s2 / p + t2)
        blk[np.diag_indices(explorers)] = 2.0 * (s2 / p + t2)
        i = k * explorers
        C[i : i + explorers, i : i + explorers] += blk
    return C if n else np.zeros((0, 0))


def bearing_information(positions_m: ArrayLike, cov_m2: ArrayLike) -> NDArray[np.float64]:
    """S = Pᵀ C⁻¹ P (2×2): J(φ) = u⊥ᵀ S u⊥ is the Fisher information of the bearing."""
    P = np.asarray(positions_m, dtype=np.float64).reshape(-1, 2)
    return np.asarray(P.T @ np.linalg.solve(np.asarray(cov_m2, dtype=np.float64), P))


def _mean_crlb_rad2(S: NDArray[np.float64]) -> float:
    phi = np.linspace(0.0, 2.0 * math.pi, PHI_GRID, endpoint=False)
    u = np.stack([-np.sin(phi), np.cos(phi)], axis=1)
    J = np.einsum("ni,ij,nj->n", u, S, u)
    with np.errstate(divide="ignore"):
        return float(np.mean(np.where(J > 1e-300, 1.0 / J, math.inf)))


def _per_stop(pulses: Sequence[int] | int, stops: int) -> list[int]:
    return [int(pulses)] * stops if isinstance(pulses, int) else [int(p) for p in pulses]


def predicted_std_deg(
    stops_en_m: ArrayLike,
    pulses: Sequence[int] | int,
    dtoa_sigma_m: float,
    gnss_sigma_m: float = 0.0,
    clock_offset_sigma_m: float = 0.0,
    timing_sigma_ns: float = 0.0,
    pulse_period_s: float = 1.0,
) -> float:
    """σ (degrees) after every stop of ``stops_en_m`` (K, M, 2) with ``pulses`` heard per stop (one count,
    or one per stop); ∞ while the stops cannot fix a bearing."""
    X = np.asarray(stops_en_m, dtype=np.float64)
    K, M = X.shape[0], X.shape[1]
    if K == 0:
        return math.inf
    C = stop_covariance(
        K, M, _per_stop(pulses, K), dtoa_sigma_m, gnss_sigma_m, clock_offset_sigma_m, timing_sigma_ns,
        pulse_period_s,
    )  # fmt: skip
    v = _mean_crlb_rad2(bearing_information(X.reshape(-1, 2), C))
    return math.degrees(math.sqrt(v)) if math.isfinite(v) else math.inf


def predicted_std_by_stop_deg(
    stops_en_m: ArrayLike,
    pulses: Sequence[int] | int,
    dtoa_sigma_m: float,
    gnss_sigma_m: float = 0.0,
    clock_offset_sigma_m: float = 0.0,
    timing_sigma_ns: float = 0.0,
    pulse_period_s: float = 1.0,
) -> list[float]:
    """:func:`predicted_std_deg` after the first k stops, k = 1…K."""
    X = np.asarray(stops_en_m, dtype=np.float64)
    per = _per_stop(pulses, X.shape[0])
    return [
        predicted_std_deg(
            X[:k], per[:k], dtoa_sigma_m, gnss_sigma_m, clock_offset_sigma_m, timing_sigma_ns, pulse_period_s
        )
        for k in range(1, X.shape[0] + 1)
    ]


def std_at_bearing_deg(
    stops_en_m: ArrayLike,
    pulses: Sequence[int] | int,
    phi_rad: float,
    dtoa_sigma_m: float,
    gnss_sigma_m: float = 0.0,
    clock_offset_sigma_m: float = 0.0,
    timing_sigma_ns: float = 0.0,
    pulse_period_s: float = 1.0,
) -> float:
    """σ (degrees) after the stops ``stops_en_m`` (K, M, 2) at a known bearing ``phi_rad`` (the angle from
    East of the team's frame): 1/√J(φ), the CRLB once the direction is known roughly; ∞ when J = 0."""
    X = np.asarray(stops_en_m, dtype=np.float64)
    K, M = X.shape[0], X.shape[1]
    if K == 0:
        return math.inf
    C = stop_covariance(
        K, M, _per_stop(pulses, K), dtoa_sigma_m, gnss_sigma_m, clock_offset_sigma_m, timing_sigma_ns,
        pulse_period_s,
    )  # fmt: skip
    u = np.array([-math.sin(phi_rad), math.cos(phi_rad)])
    J = float(u @ bearing_information(X.reshape(-1, 2), C) @ u)
    return math.degrees(1.0 / math.sqrt(J)) if J > 1e-300 else math.inf
