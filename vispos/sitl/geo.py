"""Geodetic <-> dock frame for the closed loop (pymap3d, WGS84 ellipsoid).

The dock frame is local NED at the config's datum (``datum.lat_deg``, ``lon_deg``,
``alt_m``); what ArduPilot SITL reports (SIMSTATE's lat/lng in degE7) and what its
``--home`` takes are WGS84 degrees.
"""

from __future__ import annotations

import numpy as np
import pymap3d

from vispos.config import DatumConfig


def geodetic2dock(lat_deg: float, lon_deg: float, alt_m: float, datum: DatumConfig) -> np.ndarray:
    """(north_m, east_m, down_m) in the dock frame of a WGS84 point (degrees, metres above
    the ellipsoid as the datum's ``alt_m``)."""
    if not -90.0 <= lat_deg <= 90.0:
        raise ValueError(f"-90 <= latitude <= 90 deg, got {lat_deg}")
    n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, datum.lat_deg, datum.lon_deg,
                                   datum.alt_m)
    return np.array([n, e, d], float)


def dock2geodetic(p_ned_m, datum: DatumConfig) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) of a dock-frame point (NED metres)."""
    n, e, d = (float(x) for x in p_ned_m)
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, datum.lat_deg, datum.lon_deg, datum.alt_m)
    return float(lat), float(lon), float(alt)


def home_argument(north_m: float, east_m: float, yaw_deg: float, datum: DatumConfig) -> str:
    """ArduPilot SITL's ``--home LAT,LON,ALT,HEADING`` for a start pose in the dock frame
    (metres, heading in degrees clockwise from north)."""
    lat, lon, alt = dock2geodetic([north_m, east_m, 0.0], datum)
    return f"{lat:.9f},{lon:.9f},{alt:.3f},{yaw_deg % 360.0:.1f}"
