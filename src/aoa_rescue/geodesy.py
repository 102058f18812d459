"""Local East-North-Up around a reference point ↔ WGS84, with pyproj, vectorised, inputs never mutated.

The conversion is a PROJ pipeline: geodetic → geocentric (``cart``) → topocentric ENU (``topocentric``)
at the reference point. This is exact for 3-D offsets, unlike ``Geod.fwd`` with a distance and azimuth.

Heights: missions fly at altitudes *relative to take-off* (``MAV_FRAME_GLOBAL_RELATIVE_ALT_INT``), so a
geodetic height here is only ever ellipsoidal height relative to the reference point's ellipsoidal
height. We never convert to AMSL: that needs a geoid grid, which pyproj's wheels do not ship, and without
one PROJ silently leaves the height unchanged.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pyproj import Transformer

__all__ = ["enu_to_geodetic", "geodetic_to_enu"]

Array = NDArray[np.float64]


@lru_cache(maxsize=64)
def _pipeline(ref_lat_deg: float, ref_lon_deg: float, ref_h_m: float) -> Transformer:
    if not (-90.0 <= ref_lat_deg <= 90.0) or not (-180.0 <= ref_lon_deg <= 180.0):
        raise ValueError(f"reference point out of range: lat {ref_lat_deg}, lon {ref_lon_deg}")
    return Transformer.from_pipeline(
        "+proj=pipeline +step +proj=cart +ellps=WGS84 "
        f"+step +proj=topocentric +ellps=WGS84 +lat_0={ref_lat_deg!r} +lon_0={ref_lon_deg!r} +h_0={ref_h_m!r}"
    )


def geodetic_to_enu(
    lat_deg: ArrayLike,
    lon_deg: ArrayLike,
    h_m: ArrayLike,
    ref_lat_deg: float,
    ref_lon_deg: float,
    ref_h_m: float = 0.0,
) -> tuple[Array, Array, Array]:
    """WGS84 latitude, longitude (degrees) and ellipsoidal height (m) → East, North, Up (m) at the reference."""
    lat, lon, h = (np.array(a, dtype=np.float64) for a in (lat_deg, lon_deg, h_m))
    e, n, u = _pipeline(float(ref_lat_deg), float(ref_lon_deg), float(ref_h_m)).transform(lon, lat, h)
    return np.asarray(e, dtype=np.float64), np.asarray(n, dtype=np.float64), np.asarray(u, dtype=np.float64)


def enu_to_geodetic(
    east_m: ArrayLike,
    north_m: ArrayLike,
    up_m: ArrayLike,
    ref_lat_deg: float,
    ref_lon_deg: float,
    ref_h_m: float = 0.0,
) -> tuple[Array, Array, Array]:
    """East, North, Up (m) at the reference → WGS84 latitude, longitude (degrees), ellipsoidal height (m)."""
    e, n, u = (np.array(a, dtype=np.float64) for a in (east_m, north_m, up_m))
    lon, lat, h = _pipeline(float(ref_lat_deg), float(ref_lon_deg), float(ref_h_m)).transform(
        e, n, u, direction="INVERSE"
    )
    return (
        np.asarray(lat, dtype=np.float64),
        np.asarray(lon, dtype=np.float64),
        np.asarray(h, dtype=np.float64),
    )
