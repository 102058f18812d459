"""Local ENU ↔ WGS84: round trips below 1 mm to 5 km, and an independent ECEF formula agrees."""

from __future__ import annotations

import numpy as np
import pytest

from aoa_rescue.geodesy import enu_to_geodetic, geodetic_to_enu

A = 6378137.0
F = 1 / 298.257223563
E2 = F * (2 - F)


def ecef(lat_deg: np.ndarray, lon_deg: np.ndarray, h_m: np.ndarray) -> np.ndarray:
    """WGS84 geodetic → ECEF (closed form)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    n = A / np.sqrt(1 - E2 * np.sin(lat) ** 2)
    return np.stack(
        [
            (n + h_m) * np.cos(lat) * np.cos(lon),
            (n + h_m) * np.cos(lat) * np.sin(lon),
            (n * (1 - E2) + h_m) * np.sin(lat),
        ],
        axis=-1,
    )


def enu_reference(lat: np.ndarray, lon: np.ndarray, h: np.ndarray, lat0: float, lon0: float) -> np.ndarray:
    """ECEF difference rotated into the local East-North-Up frame (textbook form)."""
    d = ecef(lat, lon, h) - ecef(np.array(lat0), np.array(lon0), np.array(0.0))
    p, lam = np.radians(lat0), np.radians(lon0)
    r = np.array(
        [
            [-np.sin(lam), np.cos(lam), 0.0],
            [-np.sin(p) * np.cos(lam), -np.sin(p) * np.sin(lam), np.cos(p)],
            [np.cos(p) * np.cos(lam), np.cos(p) * np.sin(lam), np.sin(p)],
        ]
    )
    return d @ r.T


@pytest.mark.parametrize(
    ("lat0", "lon0"), [(46.519, 6.5668), (-33.9, 151.2), (0.0, 0.0), (89.5, -179.9), (-60.0, 179.99)]
)
def test_round_trip_below_a_millimetre_to_5_km(lat0: float, lon0: float) -> None:
    rng = np.random.default_rng(11)
    e, n = rng.uniform(-5000, 5000, (2, 500))
    u = rng.uniform(-50, 150, 500)
    lat, lon, h = enu_to_geodetic(e, n, u, lat0, lon0)
    e2, n2, u2 = geodetic_to_enu(lat, lon, h, lat0, lon0)
    err = np.sqrt((e2 - e) ** 2 + (n2 - n) ** 2 + (u2 - u) ** 2)
    assert err.max() < 1e-3


@pytest.mark.parametrize(("lat0", "lon0"), [(46.519, 6.5668), (-33.9, 151.2), (70.0, 20.0)])
def test_agrees_with_independent_ecef_formula(lat0: float, lon0: float) -> None:
    rng = np.random.default_rng(5)
    lat = lat0 + rng.uniform(-0.04, 0.04, 200)
    lon = lon0 + rng.uniform(-0.04, 0.04, 200)
    h = rng.uniform(0, 100, 200)
    e, n, u = geodetic_to_enu(lat, lon, h, lat0, lon0)
    ref = enu_reference(lat, lon, h, lat0, lon0)
    assert np.abs(np.stack([e, n, u], axis=-1) - ref).max() < 1e-6


def test_east_is_east_and_north_is_north() -> None:
    lat, lon, _ = enu_to_geodetic([100.0, 0.0], [0.0, 100.0], [0.0, 0.0], 46.5, 6.6)
    assert lon[0] > 6.6 and abs(lat[0] - 46.5) < 1e-5
    assert lat[1] > 46.5 and abs(lon[1] - 6.6) < 1e-12


def test_inputs_not_mutated_and_shapes_kept() -> None:
    e = np.array([[1.0, 2.0], [3.0, 4.0]])
    n = e.copy()
    before = e.copy()
    lat, _, _ = enu_to_geodetic(e, n, np.zeros_like(e), 46.5, 6.6)
    assert lat.shape == (2, 2) and np.array_equal(e, before)
    e_s, _, _ = geodetic_to_enu(46.5, 6.6, 0.0, 46.5, 6.6)
    assert e_s.shape == () and abs(float(e_s)) < 1e-9


def test_reference_out_of_range_is_a_value_error() -> None:
    with pytest.raises(ValueError, match="reference point out of range"):
        enu_to_geodetic(0.0, 0.0, 0.0, 95.0, 0.0)
