"""Small local-tangent-plane conversions between NED offsets and latitude/longitude.

Flat-earth (equirectangular) around a reference point on the WGS-84 ellipsoid: over the tens of
metres a relocation spans, the error is far below a GPS's (< 1 mm at 100 m).
"""
from __future__ import annotations

import math

__all__ = ["offset_latlon", "latlon_offset_m"]

_A = 6378137.0  # WGS-84 semi-major axis, m
_E2 = 6.69437999014e-3  # first eccentricity squared


def _radii(lat_deg: float) -> tuple[float, float]:
    """Meridian and prime-vertical radii of curvature (m) at ``lat_deg``."""
    s = math.sin(math.radians(lat_deg))
    w = math.sqrt(1.0 - _E2 * s * s)
    return _A * (1.0 - _E2) / w**3, _A / w


def offset_latlon(lat_deg: float, lon_deg: float, north_m: float, east_m: float) -> tuple[float, float]:
    """Latitude/longitude (deg) of the point ``north_m``/``east_m`` from (lat, lon)."""
    rm, rn = _radii(lat_deg)
    return (lat_deg + math.degrees(north_m / rm),
            lon_deg + math.degrees(east_m / (rn * math.cos(math.radians(lat_deg)))))


def latlon_offset_m(lat0_deg: float, lon0_deg: float, lat_deg: float, lon_deg: float) -> tuple[float, float]:
    """North/east offset (m) of (lat, lon) from (lat0, lon0)."""
    rm, rn = _radii(lat0_deg)
    return (math.radians(lat_deg - lat0_deg) * rm,
            math.radians(lon_deg - lon0_deg) * rn * math.cos(math.radians(lat0_deg)))
