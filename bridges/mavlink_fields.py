"""MAVLink field layouts for a NavEstimate: pose covariance triangles, quaternions, frames.

Pure functions, no I/O: what :mod:`vispos.bridges.mavlink` puts in each field. Frames: NED
(local, dock datum) and body FRD; angles Z-Y-X Euler (rad), yaw clockwise from north.
"""

from __future__ import annotations

import math

import numpy as np

from vispos.records import NavEstimate

UNKNOWN_COVARIANCE_9 = [float("nan")] + [0.0] * 8
UNKNOWN_COVARIANCE_21 = [float("nan")] + [0.0] * 20

_UPPER_ROWS, _UPPER_COLS = np.triu_indices(6)


def pose_covariance_upper_triangle(cov6: np.ndarray) -> list[float]:
    """The 21 values MAVLink's pose ``covariance`` fields carry.

    ``cov6`` is 6x6 over (north, east, down, roll, pitch, yaw): m^2, m*rad,
    rad^2. Returns the upper triangle, row-major: (0,0), (0,1) ... (0,5),
    (1,1) ... (1,5), (2,2) ... (5,5). So index 0 is var(north), 6 var(east),
    11 var(down), 15 var(roll), 18 var(pitch), 20 var(yaw). The lower triangle
    is ignored (not checked for symmetry).
    """
    cov6 = np.asarray(cov6, dtype=float)
    if cov6.shape != (6, 6):
        raise ValueError(f"pose covariance must be 6x6, got shape {cov6.shape}")
    return [float(v) for v in cov6[_UPPER_ROWS, _UPPER_COLS]]


def pose_covariance_from_upper_triangle(values: list[float]) -> np.ndarray:
    """Inverse of :func:`pose_covariance_upper_triangle`: 21 values -> symmetric 6x6."""
    values = np.asarray(values, dtype=float)
    if values.shape != (21,):
        raise ValueError(f"need 21 upper-triangle values, got shape {values.shape}")
    cov6 = np.zeros((6, 6))
    cov6[_UPPER_ROWS, _UPPER_COLS] = values
    cov6[_UPPER_COLS, _UPPER_ROWS] = values
    return cov6


def quaternion_wxyz_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> list[float]:
    """Z-Y-X Euler angles (rad) of body FRD in NED -> unit quaternion (w, x, y, z).

    The quaternion rotates body-frame vectors into the local (NED) frame, as
    MAVLink's ODOMETRY ``q`` and ATTITUDE_QUATERNION define it.
    """
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return [cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy]


def body_from_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """3x3 rotation taking NED vectors into body FRD (Z-Y-X Euler, rad)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    ned_from_body = np.array([
        [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
        [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
        [-sp, sr * cp, cr * cp],
    ])
    return ned_from_body.T

def odometry_velocity_covariance(cov_v_body: np.ndarray) -> list[float]:
    """ODOMETRY ``velocity_covariance``: 21-value upper triangle over (vx, vy, vz,
    rollspeed, pitchspeed, yawspeed) in the child (body FRD) frame, from the 3x3
    body-frame velocity covariance ((m/s)^2). The body rates are not estimated:
    their variances are NaN and their cross terms 0."""
    cov6 = np.zeros((6, 6))
    cov6[:3, :3] = cov_v_body
    cov6[3, 3] = cov6[4, 4] = cov6[5, 5] = float("nan")
    return pose_covariance_upper_triangle(cov6)


def velocity_covariance(est: NavEstimate) -> np.ndarray | None:
    """The estimate's 3x3 NED velocity covariance ((m/s)^2) if it carries a finite
    one (``cov_v_ned_m2ps2``), else None (sent as "unknown")."""
    cov = getattr(est, "cov_v_ned_m2ps2", None)
    if cov is None:
        return None
    cov = np.asarray(cov, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):
        finite32 = np.all(np.isfinite(cov.astype(np.float32)))
    if cov.shape != (3, 3) or not finite32:
        return None
    return cov
