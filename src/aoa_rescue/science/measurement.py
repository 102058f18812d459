"""Measurement model: plane-wave DToA (eq. 1), its normalised form (eq. 2), and two noise models.

*Paper noise* (:class:`DtoaNoise`): every DToA has its own independent error of standard deviation c·σn.
*Physical noise* (:class:`ToaNoise`): every robot's ToA has its own error; a DToA is the difference of an
ER's error and the CR's, so at one stop the DToAs of several ERs share the CR's error and are correlated
(correlation ½ for equal errors). Both give the covariance of the stacked measurement vector, stop-major.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import block_diag

from aoa_rescue.science import _checks
from aoa_rescue.science.angles import unit
from aoa_rescue.science.formation import Formation

__all__ = [
    "DtoaNoise",
    "NoiseModel",
    "ToaNoise",
    "covariance",
    "noisy_delays_m",
    "normalised_dtoa",
    "plane_wave_delay_m",
]


def plane_wave_delay_m(
    formation: Formation, phi0_rad: ArrayLike, cos_elevation: float = 1.0
) -> NDArray[np.float64]:
    """Eq. 1 times c: ``L_m(k)·cos(θ_m(k) − φ0)·cos ω`` in metres, shape ``phi0.shape + (K, n)``.

    ``cos_elevation`` is cos ω; the paper (footnote 2) and this package take ω ≈ 0.
    """
    cw = _checks.non_negative("cos_elevation", cos_elevation)
    u0 = unit(phi0_rad)  # (..., 2)
    return np.asarray(np.einsum("kmi,...i->...km", formation.stops_m, u0) * cw)


def normalised_dtoa(delay_m: ArrayLike, radius0_m: float) -> NDArray[np.float64]:
    """Eq. 2: τ̂ = c·τ / L(0), dimensionless; its noise has standard deviation c·σn / L(0)."""
    L0 = _checks.positive("radius0_m", radius0_m)
    return np.asarray(np.asarray(delay_m, dtype=np.float64) / L0)


@dataclass(frozen=True)
class DtoaNoise:
    """The paper's model: independent DToA errors, c·σn = ``sigma_m``."""

    sigma_m: float

    def __post_init__(self) -> None:
        _checks.positive("dtoa_sigma_m", self.sigma_m)

    def stop_covariance(self, explorers: int) -> NDArray[np.float64]:
        """Covariance (m²) of the n DToAs measured at one stop."""
        return np.asarray(self.sigma_m**2 * np.eye(explorers))


@dataclass(frozen=True)
class ToaNoise:
    """Each robot's own ToA error (as path length): ERs ``explorer_sigma_m``, the CR ``center_sigma_m``."""

    explorer_sigma_m: float
    center_sigma_m: float

    def __post_init__(self) -> None:
        _checks.positive("explorer_sigma_m", self.explorer_sigma_m)
        _checks.non_negative("center_sigma_m", self.center_sigma_m)

    @classmethod
    def matching(cls, dtoa_sigma_m: float) -> ToaNoise:
        """Equal ToA errors whose single DToA has standard deviation ``dtoa_sigma_m`` (each σ/√2)."""
        s = _checks.positive("dtoa_sigma_m", dtoa_sigma_m) / np.sqrt(2.0)
        return cls(float(s), float(s))

    def stop_covariance(self, explorers: int) -> NDArray[np.float64]:
        """σ_E²·I + σ_C²·11ᵀ: the CR's error is common to every DToA of the stop."""
        n = explorers
        return np.asarray(self.explorer_sigma_m**2 * np.eye(n) + self.center_sigma_m**2 * np.ones((n, n)))


NoiseModel = DtoaNoise | ToaNoise


def covariance(formation: Formation, noise: NoiseModel) -> NDArray[np.float64]:
    """Covariance of the stacked measurements: block-diagonal over stops (each stop is its own pulse)."""
    block = noise.stop_covariance(formation.explorers)
    return np.asarray(block_diag(*([block] * formation.stops)))


def noisy_delays_m(
    formation: Formation, phi0_rad: ArrayLike, noise: NoiseModel, rng: np.random.Generator
) -> NDArray[np.float64]:
    """Simulated measurements ``phi0.shape + (K, n)``: eq. 1 plus noise drawn from ``rng``."""
    clean = plane_wave_delay_m(formation, phi0_rad)
    chol = np.linalg.cholesky(noise.stop_covariance(formation.explorers))
    z = rng.standard_normal(clean.shape)
    return np.asarray(clean + z @ chol.T)
