"""Pure geometry: rotations, the rig, the marker map, triangulation, rigid fits.

No clocks, sockets or logging here (STYLE.md principle 3). Conventions:

* ``R_a_from_b`` takes vectors expressed in frame b to frame a:
  ``x_a = R_a_from_b @ x_b``.
* dock = NED, body = FRD, camera = OpenCV (x right, y down, z forward).
* Body attitude = Z-Y-X Euler angles: ``R_ned_from_body = Rz(yaw) Ry(pitch) Rx(roll)``.
* Marker frame (OpenCV ArUco): origin at the centre of the black square, x to
  the right of a viewer facing the marker, y up, z out of the marker towards
  the viewer. Corners in detector order TL, TR, BR, BL.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from vispos.config import CameraConfig, Config, MarkerConfig


# math.cos / math.sin: the values np.cos / np.sin give a scalar (checked on 500000
# angles), at a twentieth of the call's cost (the filter builds nine of these per state)
def rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ned_from_body_rpy(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """``R_ned_from_body`` for Z-Y-X Euler angles (radians): ``Rz(yaw) Ry(pitch) Rx(roll)``."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                     [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                     [-sp, cp * sr, cp * cr]])


def ned_from_body_rpy_derivatives(roll_rad: float, pitch_rad: float, yaw_rad: float
                                  ) -> tuple[np.ndarray, np.ndarray]:
    """``R_ned_from_body`` and its partial derivatives (3x3x3: d/droll, d/dpitch, d/dyaw)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    R = np.array([[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                  [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                  [-sp, cp * sr, cp * cr]])
    dR = np.array([
        [[0.0, cy * sp * cr + sy * sr, -cy * sp * sr + sy * cr],
         [0.0, sy * sp * cr - cy * sr, -sy * sp * sr - cy * cr],
         [0.0, cp * cr, -cp * sr]],
        [[-cy * sp, cy * cp * sr, cy * cp * cr],
         [-sy * sp, sy * cp * sr, sy * cp * cr],
         [-cp, -sp * sr, -sp * cr]],
        [[-sy * cp, -sy * sp * sr - cy * cr, -sy * sp * cr + cy * sr],
         [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
         [0.0, 0.0, 0.0]],
    ])
    return R, dR


def rpy_from_ned_from_body(R: np.ndarray) -> np.ndarray:
    """Inverse of :func:`ned_from_body_rpy`: (roll, pitch, yaw) in radians, yaw in (-pi, pi]."""
    s = R[2, 0]
    pitch = -np.arcsin(s if -1.0 <= s <= 1.0 else np.clip(s, -1.0, 1.0))
    return np.array([np.arctan2(R[2, 1], R[2, 2]), pitch, np.arctan2(R[1, 0], R[0, 0])])


def wrap_angle(a):
    """Wrap radians into [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """Nearest proper rotation (SVD); calibration files carry rounded matrices."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    Rn = U @ Vt
    if np.linalg.det(Rn) < 0:
        U[:, -1] *= -1
        Rn = U @ Vt
    return Rn


def ned_from_marker(facing_deg: float) -> np.ndarray:
    """``R_ned_from_marker`` for a vertical marker whose outward normal has azimuth ``facing_deg``."""
    f = np.deg2rad(facing_deg)
    z = np.array([np.cos(f), np.sin(f), 0.0])            # outward normal, towards the viewer
    x = np.array([np.cos(f - np.pi / 2), np.sin(f - np.pi / 2), 0.0])  # viewer's right
    y = np.array([0.0, 0.0, -1.0])                       # up
    return np.column_stack([x, y, z])


def marker_corners_local(size_m: float) -> np.ndarray:
    """4x3 corners of a square marker in its own frame (TL, TR, BR, BL), metres."""
    h = size_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True, slots=True)
class MarkerGeometry:
    """A mapped marker: id, size and pose in the dock frame."""

    marker_id: int
    size_m: float
    center_ned_m: np.ndarray
    R_ned_from_marker: np.ndarray
    # 4x3 corners in dock NED (TL, TR, BR, BL), read-only: computed once (every frame's
    # fixes read them per observation)
    corners_ned_m: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        c = self.center_ned_m + marker_corners_local(self.size_m) @ self.R_ned_from_marker.T
        c.flags.writeable = False
        object.__setattr__(self, "corners_ned_m", c)

    @classmethod
    def from_config(cls, m: MarkerConfig) -> MarkerGeometry:
        return cls(m.id, m.size_m, np.asarray(m.center_ned_m, float), ned_from_marker(m.facing_deg))


@dataclass(frozen=True, slots=True)
class CameraGeometry:
    """One camera: intrinsics and its pose in the body frame."""

    name: str
    size_px: tuple[int, int]
    K: np.ndarray
    D: np.ndarray
    R_body_from_cam: np.ndarray
    t_body_cam_m: np.ndarray  # camera centre in body FRD

    def project_body(self, p_body_m: np.ndarray) -> np.ndarray:
        """Project Nx3 body-frame points to Nx2 distorted pixels (no visibility check)."""
        p_cam = (np.asarray(p_body_m) - self.t_body_cam_m) @ self.R_body_from_cam
        return project_cam(p_cam, self.K, self.D)

    def cam_from_body(self, p_body_m: np.ndarray) -> np.ndarray:
        return (np.asarray(p_body_m) - self.t_body_cam_m) @ self.R_body_from_cam

    def body_from_cam(self, p_cam_m: np.ndarray) -> np.ndarray:
        return np.asarray(p_cam_m) @ self.R_body_from_cam.T + self.t_body_cam_m


def project_cam(p_cam_m: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Project Nx3 camera-frame points to Nx2 distorted pixels."""
    pts = np.ascontiguousarray(np.asarray(p_cam_m, dtype=np.float64).reshape(-1, 1, 3))
    img, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), K, D)
    return img.reshape(-1, 2)


def distortion_coefficients(D: np.ndarray) -> np.ndarray:
    """OpenCV distortion (k1, k2, p1, p2[, k3[, k4, k5, k6]]) padded with zeros to 8 values."""
    d = np.zeros(8)
    D = np.asarray(D, dtype=np.float64).ravel()
    if len(D) not in (4, 5, 8):
        raise ValueError(f"distortion needs 4, 5 or 8 coefficients, got {len(D)}")
    d[:len(D)] = D
    return d


def project_cam_jacobian(p_cam_m: np.ndarray, K: np.ndarray, D: np.ndarray,
                         jacobian: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Project Nx3 camera-frame points to Nx2 distorted pixels, in one numpy pass.

    The model of ``cv2.projectPoints`` (pinhole, radial rational k1..k6, tangential p1, p2;
    like OpenCV it uses fx, fy, cx, cy of ``K`` and no skew). Returns the pixels and, with
    ``jacobian``, d pixel / d point (N x 2 x 3, px per metre of the camera-frame point).
    """
    return project_points(np.asarray(p_cam_m, dtype=np.float64), projection_params(K, D), jacobian)


def projection_params(K: np.ndarray, D: np.ndarray) -> tuple[float, ...]:
    """(fx, fy, cx, cy, k1, k2, k3, k4, k5, k6, p1, p2) of a camera, for :func:`project_points`.
    Each may also be an array with one value per point (several cameras in one pass)."""
    k1, k2, p1, p2, k3, k4, k5, k6 = (float(v) for v in distortion_coefficients(D))
    return (float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]),
            k1, k2, k3, k4, k5, k6, p1, p2)


def project_points(P: np.ndarray, params: tuple, jacobian: bool = True
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`project_cam_jacobian` with the camera as :func:`projection_params`."""
    fx, fy, cx, cy, k1, k2, k3, k4, k5, k6, p1, p2 = params
    iz = 1.0 / P[:, 2]
    x = P[:, 0] * iz
    y = P[:, 1] * iz
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if isinstance(k4, float) and isinstance(k5, float) and isinstance(k6, float):
        rational = k4 != 0.0 or k5 != 0.0 or k6 != 0.0
    else:
        rational = bool(np.any(k4) or np.any(k5) or np.any(k6))
    if rational:
        den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
        rad = num / den
    else:
        rad = num
    # 2 p1, 2 p2 once (arrays with one value per point where cameras differ); each
    # product below is the same (2.0 * p1) * t Python's left-to-right order makes of
    # 2.0 * p1 * t, so the numbers do not change
    p1x2, p2x2 = 2.0 * p1, 2.0 * p2
    px = np.empty((len(P), 2))
    px[:, 0] = fx * (x * rad + p1x2 * xy + p2 * (r2 + 2.0 * xx)) + cx
    px[:, 1] = fy * (y * rad + p1 * (r2 + 2.0 * yy) + p2x2 * xy) + cy
    if not jacobian:
        return px, None
    # d rad / d r2, then the 2x2 d (xd, yd) / d (x, y), then d (x, y) / d P
    g = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))
    if rational:
        g = (g * den - 2.0 * num * (k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2))) / (den * den)
    fxz, fyz = fx * iz, fy * iz
    a = (rad + g * xx + p1x2 * y + 6.0 * p2 * x) * fxz  # fx d xd / dx / z
    b = g * xy + p1x2 * x + p2x2 * y                    # d xd / dy = d yd / dx
    c = (rad + g * yy + 6.0 * p1 * y + p2x2 * x) * fyz  # fy d yd / dy / z
    bx, by = b * fxz, b * fyz
    J = np.empty((len(P), 2, 3))
    J[:, 0, 0] = a
    J[:, 0, 1] = bx
    J[:, 0, 2] = -(a * x + bx * y)
    J[:, 1, 0] = by
    J[:, 1, 1] = c
    J[:, 1, 2] = -(by * x + c * y)
    return px, J


def undistort_normalized(px: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Distorted pixels (Nx2) -> undistorted normalised image coordinates (Nx2)."""
    pts = np.ascontiguousarray(np.asarray(px, dtype=np.float64).reshape(-1, 1, 2))
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    return cv2.undistortPoints(pts, K, D, None, None, None, crit).reshape(-1, 2)


@dataclass(frozen=True, slots=True)
class Rig:
    """The cameras and the marker map of a Config, as arrays."""

    left: CameraGeometry
    right: CameraGeometry | None
    markers: dict[int, MarkerGeometry]
    R_right_from_left: np.ndarray | None
    T_right_from_left_m: np.ndarray | None

    @property
    def cameras(self) -> tuple[CameraGeometry, ...]:
        return (self.left,) if self.right is None else (self.left, self.right)

    @classmethod
    def from_config(cls, cfg: Config) -> Rig:
        def cam(name: str, c: CameraConfig, R_bc: np.ndarray, t_bc: np.ndarray) -> CameraGeometry:
            return CameraGeometry(name, (c.size_px[0], c.size_px[1]), c.K_np.copy(),
                                  c.D_np.copy(), R_bc, t_bc)

        R_bl = orthonormalize(np.asarray(cfg.mount.R_body_from_left_cam, float))
        t_bl = np.asarray(cfg.mount.left_cam_in_body_m, float)
        left = cam("left", cfg.cameras.left, R_bl, t_bl)
        right = None
        R_rl = T_rl = None
        if cfg.cameras.right is not None and cfg.stereo is not None:
            R_rl = orthonormalize(np.asarray(cfg.stereo.R, float))
            T_rl = np.asarray(cfg.stereo.T_m, float)
            # x_r = R x_l + T  ->  right centre in left frame = -R^T T; R_left_from_right = R^T
            c_right_in_left = -R_rl.T @ T_rl
            R_br = R_bl @ R_rl.T
            t_br = R_bl @ c_right_in_left + t_bl
            right = cam("right", cfg.cameras.right, R_br, t_br)
        markers = {m.id: MarkerGeometry.from_config(m) for m in cfg.markers}
        return cls(left, right, markers, R_rl, T_rl)


def _triangulation_system(xl: np.ndarray, xr: np.ndarray, R_rl: np.ndarray, T_rl: np.ndarray
                          ) -> tuple[np.ndarray, np.ndarray]:
    """The DLT rows of :func:`triangulate_normalized`: M (N x 4 x 3) and b (N x 4) with
    ``M X = b`` (rows: left u, left v, right u, right v)."""
    n = len(xl)
    M = np.empty((n, 4, 3))
    b = np.zeros((n, 4))
    # P_left = [I|0]: row x P[2] - P[j] = (-1, 0, x) and (0, -1, y), b = 0
    M[:, 0, 0] = -1.0
    M[:, 0, 1] = 0.0
    M[:, 0, 2] = xl[:, 0]
    M[:, 1, 0] = 0.0
    M[:, 1, 1] = -1.0
    M[:, 1, 2] = xl[:, 1]
    # P_right = [R|T]: row x R[2] - R[j], b = -(x T[2] - T[j])
    for k, j in ((2, 0), (3, 1)):
        x = xr[:, j:j + 1]
        M[:, k] = x * R_rl[2] - R_rl[j]
        b[:, k] = T_rl[j] - x[:, 0] * T_rl[2]
    return M, b


def triangulate_normalized(xl: np.ndarray, xr: np.ndarray, R_rl: np.ndarray,
                           T_rl: np.ndarray) -> np.ndarray:
    """Triangulate Nx2 normalised coordinates (left, right) into Nx3 left-camera points.

    Linear least squares (DLT) with P_left = [I|0], P_right = [R|T]; exact for
    noise-free input. Vectorised over N.
    """
    return triangulate_normalized_jacobian(xl, xr, R_rl, T_rl, jacobian=False)[0]


def triangulate_normalized_jacobian(xl: np.ndarray, xr: np.ndarray, R_rl: np.ndarray,
                                    T_rl: np.ndarray, jacobian: bool = True
                                    ) -> tuple[np.ndarray, np.ndarray | None]:
    """:func:`triangulate_normalized` and, with ``jacobian``, d X / d (xl, yl, xr, yr)
    (N x 3 x 4, metres per unit of normalised coordinate), exact.

    X solves the normal equations ``F = sum_k M_k^T (M_k X - b_k) = 0`` of the DLT
    rows k; row k depends on one coordinate s_k only: ``d (M_k, -b_k) / d s_k = P_c[2]``,
    the depth row of that row's camera c. By the implicit function theorem
    ``d X / d s_k = -(M^T M)^-1 (P_c[2, :3] r_k + M_k^T (P_c[2] . [X; 1]))`` with the
    row's residual ``r_k = M_k X - b_k`` (zero for noise-free input) and the point's
    depth in camera c.
    """
    xl = np.asarray(xl, float).reshape(-1, 2)
    xr = np.asarray(xr, float).reshape(-1, 2)
    R_rl = np.asarray(R_rl, float)
    T_rl = np.asarray(T_rl, float).ravel()
    M, b = _triangulation_system(xl, xr, R_rl, T_rl)
    Mt = M.transpose(0, 2, 1)
    MtM = Mt @ M
    X = np.linalg.solve(MtM, (Mt @ b[:, :, None]))[..., 0]
    if not jacobian:
        return X, None
    r = (M @ X[:, :, None])[..., 0] - b                     # N x 4 row residuals
    depth_r = X @ R_rl[2] + T_rl[2]                          # depth in the right camera
    G = np.empty((len(X), 3, 4))
    # left rows: P[2] = (0, 0, 1 | 0), depth X_z
    G[:, :, 0:2] = M[:, 0:2].transpose(0, 2, 1) * X[:, None, 2:3]
    G[:, 2, 0:2] += r[:, 0:2]
    # right rows: P[2] = (R[2] | T[2])
    G[:, :, 2:4] = M[:, 2:4].transpose(0, 2, 1) * depth_r[:, None, None]
    G[:, :, 2:4] += R_rl[2][None, :, None] * r[:, None, 2:4]
    return X, -np.linalg.solve(MtM, G)


def undistort_jacobian(x_norm: np.ndarray, K: np.ndarray | None, D: np.ndarray | None,
                       params: tuple | None = None) -> np.ndarray:
    """d (undistorted normalised x, y) / d (distorted pixel u, v) at Nx2 undistorted
    normalised points (N x 2 x 2): the inverse of the forward model's d pixel / d (x, y)
    (implicit function theorem; exact where the undistortion has converged).
    ``params``: the camera's :func:`projection_params`, instead of ``K`` and ``D``."""
    x_norm = np.asarray(x_norm, float).reshape(-1, 2)
    P = np.empty((len(x_norm), 3))
    P[:, :2] = x_norm
    P[:, 2] = 1.0
    _, J = project_points(P, projection_params(K, D) if params is None else params)
    a, b = J[:, 0, 0], J[:, 0, 1]
    c, d = J[:, 1, 0], J[:, 1, 1]
    inv_det = 1.0 / (a * d - b * c)
    out = np.empty((len(P), 2, 2))
    out[:, 0, 0] = d * inv_det
    out[:, 0, 1] = -b * inv_det
    out[:, 1, 0] = -c * inv_det
    out[:, 1, 1] = a * inv_det
    return out


def rigid_fit(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None):
    """Least-squares rigid transform dst ~ R @ src + t (Kabsch, no scale).

    Returns (R, t, rms_m). ``src``/``dst`` are Nx3 with N >= 3 non-collinear.
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    w = np.ones(len(src)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    cs = w @ src
    cd = w @ dst
    H = (src - cs).T @ ((dst - cd) * w[:, None])
    U, _, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1.0, 1.0, d]) @ U.T
    t = cd - R @ cs
    res = dst - (src @ R.T + t)
    return R, t, float(np.sqrt(np.mean(np.sum(res**2, axis=1))))


def rigid_fits(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`rigid_fit` (equal weights) of K point sets at once: ``src``, ``dst`` K x N x 3.

    Returns R (K x 3 x 3) and t (K x 3) with dst[k] ~ R[k] @ src[k] + t[k]."""
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    cs = src.mean(axis=1)
    cd = dst.mean(axis=1)
    H = (src - cs[:, None]).transpose(0, 2, 1) @ ((dst - cd[:, None]) / src.shape[1])
    U, _, Vt = np.linalg.svd(H)
    V = Vt.transpose(0, 2, 1)
    Ut = U.transpose(0, 2, 1)
    V[:, :, 2] *= np.sign(np.linalg.det(V @ Ut))[:, None]
    R = V @ Ut
    t = cd - (R @ cs[:, :, None])[..., 0]
    return R, t
