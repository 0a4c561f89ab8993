"""Frames: the only place that converts between the fleet's ENU frame, MAVLink's NED frames
and geodetic coordinates.

The fleet frame is ENU (x east, y north, z up), metres, about the datum (lat0, lon0, alt0).
Geodetic ↔ ENU uses the WGS-84 local tangent plane at the datum: north = (M + h0)·Δφ,
east = (N + h0)·cos φ0·Δλ, up = alt − alt0, with M and N the meridian and prime-vertical radii
of curvature at φ0. Over a few kilometres this agrees with an exact ECEF conversion to
millimetres horizontally (the curvature drop, d²/2R, is left in `up`: 8 cm at 1 km); a fleet
field is far smaller.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
WGS84_A_M = 6378137.0
WGS84_E2 = 6.69437999014e-3


def _radii(lat0_deg: float, alt0_m: float) -> tuple[float, float]:
    """(metres per radian of latitude, metres per radian of longitude) at the datum."""
    phi = math.radians(lat0_deg)
    s2 = math.sin(phi) ** 2
    n = WGS84_A_M / math.sqrt(1.0 - WGS84_E2 * s2)
    m = WGS84_A_M * (1.0 - WGS84_E2) / (1.0 - WGS84_E2 * s2) ** 1.5
    return m + alt0_m, (n + alt0_m) * math.cos(phi)


def geodetic_to_enu(lat_deg, lon_deg, alt_m, lat0_deg: float, lon0_deg: float,
                    alt0_m: float) -> FloatArray:
    """Geodetic (degrees, metres AMSL) → fleet ENU (metres) about the datum; arrays broadcast."""
    r_lat, r_lon = _radii(lat0_deg, alt0_m)
    north = np.radians(np.asarray(lat_deg, np.float64) - lat0_deg) * r_lat
    east = np.radians(np.asarray(lon_deg, np.float64) - lon0_deg) * r_lon
    up = np.asarray(alt_m, np.float64) - alt0_m
    return np.stack(np.broadcast_arrays(east, north, up), axis=-1)


class TangentPlane:
    """`geodetic_to_enu` and `enu_to_geodetic` of one point, for one datum, in plain floats:
    the radii computed once (a link converts every position it hears, fifty times a second)."""

    def __init__(self, lat0_deg: float, lon0_deg: float, alt0_m: float):
        self.lat0, self.lon0, self.alt0 = lat0_deg, lon0_deg, alt0_m
        self.r_lat, self.r_lon = _radii(lat0_deg, alt0_m)

    def to_enu(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        return (math.radians(lon_deg - self.lon0) * self.r_lon,
                math.radians(lat_deg - self.lat0) * self.r_lat, alt_m - self.alt0)

    def to_geodetic(self, e: float, n: float, u: float) -> tuple[float, float, float]:
        return (self.lat0 + math.degrees(n / self.r_lat), self.lon0 + math.degrees(e / self.r_lon),
                self.alt0 + u)


def enu_to_geodetic(enu_m, lat0_deg: float, lon0_deg: float,
                    alt0_m: float) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Fleet ENU (…,3) metres → (lat_deg, lon_deg, alt_m)."""
    enu = np.asarray(enu_m, np.float64)
    r_lat, r_lon = _radii(lat0_deg, alt0_m)
    lat = lat0_deg + np.degrees(enu[..., 1] / r_lat)
    lon = lon0_deg + np.degrees(enu[..., 0] / r_lon)
    return lat, lon, alt0_m + enu[..., 2]


def enu_to_ned(v) -> FloatArray:
    """A vector (…,3) from ENU to NED: (e, n, u) → (n, e, −u). Its own inverse."""
    v = np.asarray(v, np.float64)
    return np.stack([v[..., 1], v[..., 0], -v[..., 2]], axis=-1)


ned_to_enu = enu_to_ned


def yaw_ned_to_enu(yaw_ned_rad: float) -> float:
    """Heading clockwise from north (NED yaw) → angle anticlockwise from east (ENU yaw)."""
    return math.pi / 2.0 - yaw_ned_rad


def wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi
