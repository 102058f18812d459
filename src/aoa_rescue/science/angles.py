"""Angle helpers: wrapping, and the single conversion between the science frame and bearings."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["bearing_deg_to_phi_rad", "phi_rad_to_bearing_deg", "unit", "wrap_pi"]


def wrap_pi(angle_rad: ArrayLike) -> NDArray[np.float64]:
    """Wrap angles to [−π, π), returning a new array."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return np.asarray((a + np.pi) % (2.0 * np.pi) - np.pi)


def unit(angle_rad: ArrayLike) -> NDArray[np.float64]:
    """The paper's u(a) = [cos a, sin a] along a new last axis."""
    a = np.asarray(angle_rad, dtype=np.float64)
    return np.stack([np.cos(a), np.sin(a)], axis=-1)


def phi_rad_to_bearing_deg(phi_rad: ArrayLike) -> NDArray[np.float64]:
    """Science angle (CCW from East, rad) → bearing (CW from true North, degrees in [0, 360))."""
    return np.asarray((90.0 - np.degrees(np.asarray(phi_rad, dtype=np.float64))) % 360.0)


def bearing_deg_to_phi_rad(bearing_deg: ArrayLike) -> NDArray[np.float64]:
    """Bearing (CW from true North, degrees) → science angle (CCW from East, rad in [−π, π))."""
    return wrap_pi(np.radians(90.0 - np.asarray(bearing_deg, dtype=np.float64)))
