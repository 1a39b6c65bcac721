"""Latitude/longitude <-> the autopilot's local NED frame, each stack's own way.  Pure.

A mission's waypoints are global (degrees, metres); the daemon flies in the estimator's local
frame, whose origin is the EKF origin (GPS_GLOBAL_ORIGIN).  The companion must project a
waypoint exactly as the autopilot projects its own position, or the path sits beside where the
vehicle thinks it is:

- PX4: azimuthal equidistant projection about the origin on a sphere of radius 6 371 000 m
  (``src/lib/geo/geo.cpp`` ``MapProjection::project`` / ``reproject``, ``CONSTANTS_RADIUS_OF_EARTH``).
- ArduPilot: equirectangular, 0.011131884502145034 m per 1e-7 degree (``LOCATION_SCALING_FACTOR``,
  the WGS-84 equatorial radius) with east scaled by cos of the mean latitude
  (``libraries/AP_Common/Location.cpp`` ``Location::get_distance_NE`` / ``offset``,
  ``longitude_scale``).

At 1 km the two differ by ~1 m, so the flavour matters.  The simulator's GLOBAL_POSITION_INT and
HOME_POSITION use the same functions (:func:`to_global`) for its flavour.
"""

from __future__ import annotations

import math
from typing import Literal

__all__ = ["ARDU_SCALING_M_PER_DEG_E7", "PX4_EARTH_RADIUS_M", "to_global", "to_local_ned"]

Flavour = Literal["px4", "ardupilot"]

PX4_EARTH_RADIUS_M = 6_371_000.0
ARDU_SCALING_M_PER_DEG_E7 = 0.011131884502145034


def to_local_ned(origin: tuple[float, float], lat_deg: float, lon_deg: float,
                 flavour: Flavour) -> tuple[float, float]:
    """(north, east) m of (``lat_deg``, ``lon_deg``) from ``origin`` = (lat, lon) degrees.

    >>> n, e = to_local_ned((47.397742, 8.545594), 47.398742, 8.545594, "ardupilot")
    >>> round(n, 2), round(e, 2)
    (111.32, 0.0)
    """
    lat0, lon0 = origin
    if flavour == "ardupilot":
        scale = math.cos(math.radians(0.5 * (lat0 + lat_deg)))
        dlon = (lon_deg - lon0 + 180.0) % 360.0 - 180.0
        return ((lat_deg - lat0) * 1e7 * ARDU_SCALING_M_PER_DEG_E7,
                dlon * 1e7 * ARDU_SCALING_M_PER_DEG_E7 * scale)
    la0, lo0 = math.radians(lat0), math.radians(lon0)
    la, lo = math.radians(lat_deg), math.radians(lon_deg)
    cos_d = math.cos(lo - lo0)
    arg = max(-1.0, min(1.0, math.sin(la0) * math.sin(la) + math.cos(la0) * math.cos(la) * cos_d))
    c = math.acos(arg)
    k = c / math.sin(c) if abs(c) > 1e-12 else 1.0
    north = k * (math.cos(la0) * math.sin(la) - math.sin(la0) * math.cos(la) * cos_d) * PX4_EARTH_RADIUS_M
    east = k * math.cos(la) * math.sin(lo - lo0) * PX4_EARTH_RADIUS_M
    return north, east


def to_global(origin: tuple[float, float], north_m: float, east_m: float,
              flavour: Flavour) -> tuple[float, float]:
    """(lat, lon) degrees of the local point (``north_m``, ``east_m``): :func:`to_local_ned`'s inverse.

    >>> lat, lon = to_global((47.397742, 8.545594), 30.0, -40.0, "px4")
    >>> n, e = to_local_ned((47.397742, 8.545594), lat, lon, "px4")
    >>> round(n, 9), round(e, 9)
    (30.0, -40.0)
    """
    lat0, lon0 = origin
    if flavour == "ardupilot":
        lat = lat0 + north_m / (1e7 * ARDU_SCALING_M_PER_DEG_E7)
        scale = math.cos(math.radians(0.5 * (lat0 + lat)))
        return lat, lon0 + east_m / (1e7 * ARDU_SCALING_M_PER_DEG_E7 * scale)
    x, y = north_m / PX4_EARTH_RADIUS_M, east_m / PX4_EARTH_RADIUS_M
    c = math.hypot(x, y)
    la0, lo0 = math.radians(lat0), math.radians(lon0)
    if c < 1e-15:
        return lat0, lon0
    sin_c, cos_c = math.sin(c), math.cos(c)
    lat = math.asin(cos_c * math.sin(la0) + x * sin_c * math.cos(la0) / c)
    lon = lo0 + math.atan2(y * sin_c, c * math.cos(la0) * cos_c - x * math.sin(la0) * sin_c)
    return math.degrees(lat), math.degrees(lon)
