"""Our frames -> the ROS frames of REP-103 / REP-105, and rotations -> quaternions (pure maths).

vispos writes the dock frame as local NED (x north, y east, z down) and the body as FRD
(x forward, y starboard, z down) (docs/formats.md). ROS wants a ``map`` frame in ENU (x east,
y north, z up) and a body (``base_link``) in FLU (x forward, y left, z up). Both changes are
proper rotations (det +1), each its own inverse:

    p_enu = ENU_FROM_NED @ p_ned          ENU_FROM_NED = [[0,1,0],[1,0,0],[0,0,-1]]
    x_frd = FRD_FROM_FLU @ x_flu          FRD_FROM_FLU = diag(1, -1, -1)
    R_enu_from_flu = ENU_FROM_NED @ R_ned_from_frd @ FRD_FROM_FLU

The Euler angles (Z-Y-X, ROS's fixed-axis roll-pitch-yaw is the same product) then are
roll_ros = roll, pitch_ros = -pitch, yaw_ros = pi/2 - yaw; the map is affine, so a pose
covariance (position, then roll, pitch, yaw) goes over with the constant Jacobian
blockdiag(ENU_FROM_NED, diag(1, -1, -1)). docs/foxglove.md works a case by hand;
tests/test_rosbag_out.py checks it.
"""

from __future__ import annotations

import numpy as np

ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
FRD_FROM_FLU = np.diag([1.0, -1.0, -1.0])
# (north, east, down, roll, pitch, yaw) -> ROS (x east, y north, z up, roll, pitch, yaw)
POSE_ROS_FROM_NED = np.zeros((6, 6))
POSE_ROS_FROM_NED[:3, :3] = ENU_FROM_NED
POSE_ROS_FROM_NED[3:, 3:] = np.diag([1.0, -1.0, -1.0])
_I3 = np.eye(3)


def enu_from_ned(p_ned_m) -> np.ndarray:
    """[north, east, down] -> [east, north, up] (any unit, any vector quantity)."""
    return ENU_FROM_NED @ np.asarray(p_ned_m, dtype=float)


def cov_enu_from_ned(cov_ned_m2) -> np.ndarray:
    """A 3x3 NED covariance (m^2) -> ENU (m^2)."""
    C = np.asarray(cov_ned_m2, dtype=float)
    return ENU_FROM_NED @ C @ ENU_FROM_NED.T


def R_enu_from_flu(R_ned_from_frd) -> np.ndarray:
    """Body attitude: R_ned_from_frd (FRD body in the NED dock) -> R_enu_from_flu (FLU in ENU)."""
    return ENU_FROM_NED @ np.asarray(R_ned_from_frd, dtype=float) @ FRD_FROM_FLU


def cov_pose_ros_from_ned(cov_pose) -> np.ndarray:
    """The 6x6 covariance of (north, east, down, roll, pitch, yaw) (m^2, m*rad, rad^2, our
    Z-Y-X angles of FRD in NED) -> ROS PoseWithCovariance's (x, y, z, rot x, rot y, rot z) of
    FLU in ENU, same units."""
    C = np.asarray(cov_pose, dtype=float)
    return POSE_ROS_FROM_NED @ C @ POSE_ROS_FROM_NED.T


def quat_xyzw_from_R(R) -> np.ndarray:
    """Unit quaternion [x, y, z, w] (w >= 0) of a proper rotation matrix (Shepperd's method,
    stable near 180 degrees). ValueError for a matrix that is not a rotation."""
    m = np.asarray(R, dtype=float)
    # the determinant written out (np.linalg.det and np.cross cost more than the rest; this
    # runs a few times per frame)
    if m.shape != (3, 3) or not float(np.abs(m @ m.T - _I3).max()) <= 1e-6 or (
            m[0, 0] * (m[1, 1] * m[2, 2] - m[1, 2] * m[2, 1])
            - m[0, 1] * (m[1, 0] * m[2, 2] - m[1, 2] * m[2, 0])
            + m[0, 2] * (m[1, 0] * m[2, 1] - m[1, 1] * m[2, 0])) < 0:
        raise ValueError("R must be a 3x3 proper rotation (R R^T = I within 1e-6, det +1)")
    tr = np.trace(m)
    k = int(np.argmax([tr, m[0, 0], m[1, 1], m[2, 2]]))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 - m[0, 0] + m[1, 1] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 - m[0, 0] - m[1, 1] + m[2, 2])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q
