"""Spherical geodesy on numpy arrays: haversine distance, local metric frames, dead reckoning.

Every function broadcasts over numpy arrays. Angles are degrees, distances kilometres, and the earth
is the paper's sphere of radius EARTH_RADIUS_KM. Longitudes may wrap across the antimeridian: all
differences are taken modulo 360 deg.
"""

from __future__ import annotations

from typing import Final

import numpy as np
import numpy.typing as npt

from service.core.ais import METERS_PER_NM

FloatArray = npt.NDArray[np.float64]
ArrayLike = npt.ArrayLike

#: The paper's earth radius for the haversine error (km).
EARTH_RADIUS_KM: Final = 6371.004
#: Kilometres per degree of latitude (and of longitude at the equator) on that sphere.
KM_PER_DEG: Final = float(np.pi * EARTH_RADIUS_KM / 180.0)


#: From this many elements on, :func:`wrap_lon_deg` checks whether anything needs folding.
_FOLD_CHECK_MIN: Final = 512


def wrap_lon_deg(lon_deg: ArrayLike) -> FloatArray:
    """Longitude folded into [-180, 180)."""
    shifted = np.asarray(lon_deg, dtype=np.float64) + 180.0
    # Nothing to fold (almost always): on a large array skip the modulo, which costs a float64
    # array far more than an addition (hot in the service's batch path); on a small one the two
    # reductions cost more than it. The result is bit for bit the folded one, since x % 360 is
    # x itself for 0 <= x < 360 (NaN falls through to the modulo).
    if shifted.size >= _FOLD_CHECK_MIN and shifted.min() >= 0.0 and shifted.max() < 360.0:
        shifted -= 180.0
        return shifted
    return np.asarray(shifted % 360.0 - 180.0, dtype=np.float64)


def delta_lon_deg(lon_from_deg: ArrayLike, lon_to_deg: ArrayLike) -> FloatArray:
    """Signed shortest longitude change from ``lon_from`` to ``lon_to`` in [-180, 180)."""
    return wrap_lon_deg(np.asarray(lon_to_deg, np.float64) - np.asarray(lon_from_deg, np.float64))


def unwrap_lon_deg(lon_deg: ArrayLike, axis: int = -1) -> FloatArray:
    """Longitudes made continuous along ``axis`` (no 360 deg jumps), for interpolation."""
    lon = np.asarray(lon_deg, dtype=np.float64)
    if np.all(np.abs(np.diff(lon, axis=axis)) < 180.0):
        return lon.copy()  # what np.unwrap returns then, without its cost (hot in the service)
    return np.asarray(np.unwrap(lon, period=360.0, axis=axis), dtype=np.float64)


def haversine_km(
    lat1_deg: ArrayLike, lon1_deg: ArrayLike, lat2_deg: ArrayLike, lon2_deg: ArrayLike
) -> FloatArray:
    """Great-circle distance in km between two points (the paper's error measure)."""
    lat1 = np.radians(np.asarray(lat1_deg, np.float64))
    lat2 = np.radians(np.asarray(lat2_deg, np.float64))
    dlat = lat2 - lat1
    dlon = np.radians(delta_lon_deg(lon1_deg, lon2_deg))
    a = np.sin(dlat / 2.0) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin(dlon / 2.0) ** 2
    return np.asarray(2.0 * EARTH_RADIUS_KM * np.arcsin(np.sqrt(np.clip(a, 0.0, 1.0))), np.float64)


def to_local_km(
    lat0_deg: ArrayLike, lon0_deg: ArrayLike, lat_deg: ArrayLike, lon_deg: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """(east_km, north_km) of a point in the equirectangular frame tangent at (lat0, lon0).

    Exact inverse of :func:`from_local_km`; accurate to well under 0.1 % for the distances one
    vessel covers in an hour (at most 55.56 km).
    """
    lat0 = np.asarray(lat0_deg, np.float64)
    east = delta_lon_deg(lon0_deg, lon_deg) * KM_PER_DEG * np.cos(np.radians(lat0))
    north = (np.asarray(lat_deg, np.float64) - lat0) * KM_PER_DEG
    return np.asarray(east, np.float64), np.asarray(north, np.float64)


def from_local_km(
    lat0_deg: ArrayLike, lon0_deg: ArrayLike, east_km: ArrayLike, north_km: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """(lat, lon) of the point (east_km, north_km) in the frame tangent at (lat0, lon0).

    Latitude is clamped to [-89.9, 89.9] so that a step near a pole stays finite; longitude is
    wrapped into [-180, 180).
    """
    lat0 = np.asarray(lat0_deg, np.float64)
    cos_lat0 = np.maximum(np.cos(np.radians(lat0)), 1e-6)
    lat = np.clip(lat0 + np.asarray(north_km, np.float64) / KM_PER_DEG, -89.9, 89.9)
    lon = wrap_lon_deg(
        np.asarray(lon0_deg, np.float64) + np.asarray(east_km, np.float64) / (KM_PER_DEG * cos_lat0)
    )
    return np.asarray(lat, np.float64), lon


def knots_to_km_per_h(speed_kn: ArrayLike) -> FloatArray:
    """Knots to km/h (1 kn = 1.852 km/h)."""
    return np.asarray(np.asarray(speed_kn, np.float64) * (METERS_PER_NM / 1000.0), np.float64)


def implied_speed_kn(
    t1_s: ArrayLike,
    lat1_deg: ArrayLike,
    lon1_deg: ArrayLike,
    t2_s: ArrayLike,
    lat2_deg: ArrayLike,
    lon2_deg: ArrayLike,
) -> FloatArray:
    """Speed in knots needed to move between two fixes; inf for a move in zero time."""
    dist_km = haversine_km(lat1_deg, lon1_deg, lat2_deg, lon2_deg)
    dt_h = np.abs(np.asarray(t2_s, np.float64) - np.asarray(t1_s, np.float64)) / 3600.0
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = dist_km / (METERS_PER_NM / 1000.0) / dt_h
    return np.asarray(np.where(dist_km == 0.0, 0.0, speed), np.float64)


def destination(
    lat_deg: ArrayLike, lon_deg: ArrayLike, bearing_deg: ArrayLike, dist_km: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Point reached from (lat, lon) along the great circle of initial bearing for ``dist_km``."""
    lat1 = np.radians(np.asarray(lat_deg, np.float64))
    lon1 = np.radians(np.asarray(lon_deg, np.float64))
    brg = np.radians(np.asarray(bearing_deg, np.float64))
    ang = np.asarray(dist_km, np.float64) / EARTH_RADIUS_KM
    lat2 = np.arcsin(np.sin(lat1) * np.cos(ang) + np.cos(lat1) * np.sin(ang) * np.cos(brg))
    lon2 = lon1 + np.arctan2(
        np.sin(brg) * np.sin(ang) * np.cos(lat1), np.cos(ang) - np.sin(lat1) * np.sin(lat2)
    )
    return np.asarray(np.degrees(lat2), np.float64), wrap_lon_deg(np.degrees(lon2))


def bearing_deg(
    lat1_deg: ArrayLike, lon1_deg: ArrayLike, lat2_deg: ArrayLike, lon2_deg: ArrayLike
) -> FloatArray:
    """Initial great-circle bearing from point 1 to 2, degrees clockwise from north [0, 360)."""
    lat1 = np.radians(np.asarray(lat1_deg, np.float64))
    lat2 = np.radians(np.asarray(lat2_deg, np.float64))
    dlon = np.radians(delta_lon_deg(lon1_deg, lon2_deg))
    y = np.sin(dlon) * np.cos(lat2)
    x = np.cos(lat1) * np.sin(lat2) - np.sin(lat1) * np.cos(lat2) * np.cos(dlon)
    return np.asarray(np.degrees(np.arctan2(y, x)) % 360.0, np.float64)
