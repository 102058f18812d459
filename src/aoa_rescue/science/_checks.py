"""Argument checks shared by the science modules: one ValueError naming the parameter."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike


def positive(name: str, value: float) -> float:
    """Return ``value`` as float if it is finite and > 0, else raise ValueError naming ``name``."""
    v = float(value)
    if not math.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def non_negative(name: str, value: float) -> float:
    """Return ``value`` as float if it is finite and ≥ 0, else raise ValueError naming ``name``."""
    v = float(value)
    if not math.isfinite(v) or v < 0.0:
        raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
    return v


def finite(name: str, value: ArrayLike) -> np.ndarray:
    """Return ``value`` as a new float array if every element is finite, else raise ValueError."""
    a = np.array(value, dtype=np.float64)
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {value!r}")
    return a


def count(name: str, value: int, minimum: int = 1) -> int:
    """Return ``value`` if it is an integer ≥ ``minimum``, else raise ValueError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name} must be an integer ≥ {minimum}, got {value!r}")
    return int(value)
