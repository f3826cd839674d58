"""Local NED about a geodetic origin, flat earth (as PX4's ``lib/geo`` for short ranges)."""

from __future__ import annotations

import math

EARTH_RADIUS = 6371000.0  # m, PX4 CONSTANTS_RADIUS_OF_EARTH


def ned_to_geodetic(origin: tuple, n: float, e: float, d: float) -> tuple[float, float, float]:
    """Flat-earth local NED (m) -> (lat deg, lon deg, alt m AMSL) about ``origin``."""
    lat0, lon0, alt0 = origin
    lat = lat0 + math.degrees(n / EARTH_RADIUS)
    lon = lon0 + math.degrees(e / (EARTH_RADIUS * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - d


def geodetic_to_ne(origin: tuple, lat: float, lon: float) -> tuple[float, float]:
    """(lat, lon) deg -> local north, east (m) about ``origin`` (lat, lon, alt)."""
    lat0, lon0, _ = origin
    n = math.radians(lat - lat0) * EARTH_RADIUS
    e = math.radians(lon - lon0) * EARTH_RADIUS * math.cos(math.radians(lat0))
    return n, e
