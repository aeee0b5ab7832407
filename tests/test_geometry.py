"""Geometry round trips and oracles (project -> solve -> compare)."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from vispos.config import builtin_config_path, load_config
from vispos.geometry import (
    Rig,
    _triangulation_system,
    ned_from_body_rpy,
    ned_from_marker,
    project_cam,
    rigid_fit,
    rpy_from_ned_from_body,
    triangulate_normalized,
    triangulate_normalized_jacobian,
    undistort_jacobian,
    undistort_normalized,
)

angles = st.floats(-0.6, 0.6)


@given(angles, angles, st.floats(-3.1, 3.1))
def test_rpy_round_trip(r, p, y):
    rpy = rpy_from_ned_from_body(ned_from_body_rpy(r, p, y))
    np.testing.assert_allclose(rpy, [r, p, y], atol=1e-12)


def test_euler_convention_matches_formats():
    # yaw 90 deg: body x (forward) points east
    np.testing.assert_allclose(ned_from_body_rpy(0, 0, np.pi / 2) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    # roll +: body y (right) goes down
    assert (ned_from_body_rpy(0.1, 0, 0) @ [0, 1, 0])[2] > 0


def test_marker_frame_facing_south():
    R = ned_from_marker(180.0)
    np.testing.assert_allclose(R[:, 0], [0, 1, 0], atol=1e-15)   # x: viewer's right = east
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-15)  # y: up
    np.testing.assert_allclose(R[:, 2], [-1, 0, 0], atol=1e-15)  # z: towards the viewer (south)
    assert np.isclose(np.linalg.det(R), 1.0)


def test_right_camera_pose_from_stereo_extrinsics():
    cfg = load_config(builtin_config_path("sample_quay"))
    rig = Rig.from_config(cfg)
    # a point in the left camera frame seen from the right camera: x_r = R x_l + T
    x_l = np.array([0.3, -0.2, 5.0])
    x_r = rig.R_right_from_left @ x_l + rig.T_right_from_left_m
    p_body = rig.left.body_from_cam(x_l)
    np.testing.assert_allclose(rig.right.cam_from_body(p_body), x_r, atol=1e-12)
    # baseline ~0.62 m along body y (right camera is to the right)
    d = rig.right.t_body_cam_m - rig.left.t_body_cam_m
    assert 0.6 < d[1] < 0.64


@settings(max_examples=50, deadline=None)
@given(st.floats(-2, 2), st.floats(-1, 1), st.floats(1.0, 20.0))
def test_undistort_inverts_projection(x, y, z):
    cfg = load_config(builtin_config_path("thesis"))
    cam = cfg.cameras.left
    p = np.array([[x, y, z]])
    px = project_cam(p, cam.K_np, cam.D_np)
    xn = undistort_normalized(px, cam.K_np, cam.D_np)
    np.testing.assert_allclose(xn[0], [x / z, y / z], atol=1e-9)


def test_triangulation_exact_and_rigid_fit_recovers_pose():
    rng = np.random.default_rng(1)
    R_rl = ned_from_body_rpy(0.01, -0.02, 0.005)
    T = np.array([-0.62, 0.01, 0.002])
    X = rng.uniform([-2, -1, 2], [2, 1, 15], size=(20, 3))
    xl = X[:, :2] / X[:, 2:]
    Xr = X @ R_rl.T + T
    xr = Xr[:, :2] / Xr[:, 2:]
    np.testing.assert_allclose(triangulate_normalized(xl, xr, R_rl, T), X, rtol=1e-9, atol=1e-9)
    R_true = ned_from_body_rpy(0.3, -0.2, 1.0)
    t_true = np.array([1.0, -2.0, 3.0])
    R, t, rms = rigid_fit(X, X @ R_true.T + t_true)
    np.testing.assert_allclose(R, R_true, atol=1e-12)
    np.testing.assert_allclose(t, t_true, atol=1e-12)
    assert rms < 1e-12


def test_euler_matrix_and_its_derivatives_against_elementary_rotations():
    from vispos.geometry import ned_from_body_rpy_derivatives, rot_x, rot_y, rot_z

    rng = np.random.default_rng(3)
    for r, p, y in rng.uniform(-3.0, 3.0, (20, 3)):
        R, dR = ned_from_body_rpy_derivatives(r, p, y)
        np.testing.assert_allclose(R, rot_z(y) @ rot_y(p) @ rot_x(r), atol=1e-14)
        np.testing.assert_allclose(ned_from_body_rpy(r, p, y), R, atol=1e-14)
        h = 1e-6
        for k in range(3):
            e = np.zeros(3)
            e[k] = h
            a, b = np.array([r, p, y]) + e, np.array([r, p, y]) - e
            num = (rot_z(a[2]) @ rot_y(a[1]) @ rot_x(a[0]) - rot_z(b[2]) @ rot_y(b[1]) @ rot_x(b[0])) / (2 * h)
            np.testing.assert_allclose(dR[k], num, atol=1e-8)


def test_own_projection_and_jacobian_match_cv2_project_points():
    """The numpy pinhole + distortion model (4, 5 and 8 coefficients) against
    cv2.projectPoints, pixels and d pixel / d point (cv2's d / d tvec at zero pose)."""
    import cv2

    from vispos.geometry import project_cam_jacobian

    rng = np.random.default_rng(11)
    K = np.array([[729.0, 0.4, 640.5], [0.0, 731.0, 511.5], [0.0, 0.0, 1.0]])  # cv2 ignores skew
    for D in ([0.1, -0.05, 0.002, 0.001],
              [-0.021, 0.006, 0.0002, -0.0003, 0.0],
              [-0.2, 0.05, 0.001, -0.002, 0.01, 0.02, -0.01, 0.003]):
        D = np.array(D)
        P = np.column_stack([rng.uniform(-4, 4, 60), rng.uniform(-3, 3, 60), rng.uniform(0.5, 25, 60)])
        px, J = project_cam_jacobian(P, K, D)
        ref, J_cv = cv2.projectPoints(P.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), K, D)
        np.testing.assert_allclose(px, ref.reshape(-1, 2), atol=1e-9)
        J_ref = J_cv[:, 3:6].reshape(-1, 2, 3)
        np.testing.assert_allclose(J, J_ref, rtol=1e-9, atol=1e-9 * np.abs(J_ref).max())
        assert project_cam_jacobian(P, K, D, jacobian=False)[1] is None


def _plain_projection(P, params):
    """project_points' model written term by term as the textbook formulas read (each
    2 p1 / 2 p2 factor where it appears)."""
    fx, fy, cx, cy, k1, k2, k3, k4, k5, k6, p1, p2 = params
    iz = 1.0 / P[:, 2]
    x, y = P[:, 0] * iz, P[:, 1] * iz
    xx, yy, xy = x * x, y * y, x * y
    r2 = xx + yy
    num = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    den = 1.0 + r2 * (k4 + r2 * (k5 + r2 * k6))
    rational = bool(np.any(k4) or np.any(k5) or np.any(k6))
    rad = num / den if rational else num
    px = np.column_stack([fx * (x * rad + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xx)) + cx,
                          fy * (y * rad + p1 * (r2 + 2.0 * yy) + 2.0 * p2 * xy) + cy])
    g = 2.0 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2))
    if rational:
        g = (g * den - 2.0 * num * (k4 + r2 * (2.0 * k5 + 3.0 * k6 * r2))) / (den * den)
    fxz, fyz = fx * iz, fy * iz
    a = (rad + g * xx + 2.0 * p1 * y + 6.0 * p2 * x) * fxz
    b = g * xy + 2.0 * p1 * x + 2.0 * p2 * y
    c = (rad + g * yy + 6.0 * p1 * y + 2.0 * p2 * x) * fyz
    bx, by = b * fxz, b * fyz
    J = np.stack([np.column_stack([a, bx, -(a * x + bx * y)]),
                  np.column_stack([by, c, -(by * x + c * y)])], axis=1)
    return px, J


def test_projection_equals_the_plain_formulas_bit_for_bit():
    """project_points (shared 2 p1, 2 p2 factors) gives exactly the numbers of the
    formulas written out, for one camera (scalars) and for two cameras in one pass (one
    value per point), plain and rational distortion: the multi solve's results do not
    depend on how the terms are grouped in code."""
    from vispos.geometry import project_points, projection_params

    rng = np.random.default_rng(4)
    K1 = np.array([[729.0, 0.0, 640.5], [0.0, 729.0, 511.5], [0.0, 0.0, 1.0]])
    K2 = np.array([[731.0, 0.0, 636.0], [0.0, 731.0, 514.0], [0.0, 0.0, 1.0]])
    for D1, D2 in (([-0.021, 0.006, 0.0002, -0.0003, 0.0], [-0.019, 0.005, -0.0002, 0.0002, 0.0]),
                   ([-0.2, 0.05, 0.001, -0.002, 0.01, 0.02, -0.01, 0.003],
                    [-0.1, 0.04, -0.001, 0.002, 0.0, 0.01, 0.0, 0.0])):
        P = np.column_stack([rng.uniform(-4, 4, 40), rng.uniform(-3, 3, 40), rng.uniform(0.5, 25, 40)])
        one = projection_params(K1, np.array(D1))
        two = tuple(np.repeat([u, v], 20) for u, v in zip(one, projection_params(K2, np.array(D2)),
                                                         strict=True))
        for params in (one, two):
            px, J = project_points(P, params)
            ref_px, ref_J = _plain_projection(P, params)
            assert np.array_equal(px, ref_px) and np.array_equal(J, ref_J)
            assert np.array_equal(project_points(P, params, jacobian=False)[0], ref_px)


def _central_difference(fun, x: np.ndarray, h: float) -> np.ndarray:
    """d fun / d x (N x out x in) of a row-wise function of Nxin inputs."""
    cols = []
    for k in range(x.shape[1]):
        e = np.zeros_like(x)
        e[:, k] = h
        cols.append((fun(x + e) - fun(x - e)) / (2 * h))
    return np.stack(cols, axis=2)


def test_triangulation_jacobian_through_distortion_against_central_differences():
    """d X / d (left u, v, right u, v) of undistort + DLT against central differences of the
    same pipeline (cv2.undistortPoints iterated to convergence), with strong distortion and
    noisy pairs (the rays miss each other): the tolerance is far below what dropping the
    distortion or the rays' residual term from the Jacobian costs."""
    rng = np.random.default_rng(5)
    K = np.array([[729.0, 0.0, 640.5], [0.0, 731.0, 511.5], [0.0, 0.0, 1.0]])
    D_l = np.array([-0.2, 0.05, 0.001, -0.002, 0.01, 0.02, -0.01, 0.003])
    D_r = np.array([-0.15, 0.03, -0.002, 0.001, 0.0])
    R_rl = ned_from_body_rpy(0.01, -0.02, 0.005)
    T = np.array([-0.62, 0.01, 0.002])
    X = rng.uniform([-2, -1, 2], [2, 1, 15], size=(40, 3))
    px = np.hstack([project_cam(X, K, D_l), project_cam(X @ R_rl.T + T, K, D_r)])
    px += rng.normal(0.0, 3.0, px.shape)

    def tri(p):
        return triangulate_normalized(undistort_normalized(p[:, :2], K, D_l),
                                      undistort_normalized(p[:, 2:], K, D_r), R_rl, T)

    xl = undistort_normalized(px[:, :2], K, D_l)
    xr = undistort_normalized(px[:, 2:], K, D_r)
    X0, Jn = triangulate_normalized_jacobian(xl, xr, R_rl, T)
    np.testing.assert_allclose(X0, tri(px), rtol=1e-12, atol=0)
    J = np.concatenate([Jn[:, :, :2] @ undistort_jacobian(xl, K, D_l),
                        Jn[:, :, 2:] @ undistort_jacobian(xr, K, D_r)], axis=2)
    ref = _central_difference(tri, px, 1e-3)
    tol = 1e-6 * np.abs(ref).max(axis=(1, 2))
    assert (np.abs(J - ref).max(axis=(1, 2)) < tol).all()
    # what the test tells apart: the distortion left out, or the rays' residuals
    no_dist = np.concatenate([Jn[:, :, :2] / K[0, 0], Jn[:, :, 2:] / K[0, 0]], axis=2)
    assert (np.abs(no_dist - ref).max(axis=(1, 2)) > 100 * tol).all()
    # the rays' residual term: the Jacobian of the DLT without it
    M, _ = _triangulation_system(xl, xr, R_rl, T)
    depth = np.stack([X0[:, 2], X0[:, 2], X0 @ R_rl[2] + T[2], X0 @ R_rl[2] + T[2]], axis=1)
    Jn_no_r = -np.linalg.solve(M.transpose(0, 2, 1) @ M, M.transpose(0, 2, 1) * depth[:, None, :])
    no_r = np.concatenate([Jn_no_r[:, :, :2] @ undistort_jacobian(xl, K, D_l),
                           Jn_no_r[:, :, 2:] @ undistort_jacobian(xr, K, D_r)], axis=2)
    assert np.median(np.abs(no_r - ref).max(axis=(1, 2)) / tol) > 10
    # the undistortion's own Jacobian
    ref_u = _central_difference(lambda p: undistort_normalized(p, K, D_l), px[:, :2], 1e-3)
    np.testing.assert_allclose(undistort_jacobian(xl, K, D_l), ref_u, rtol=0,
                               atol=1e-7 * np.abs(ref_u).max())


def test_batched_rigid_fits_equal_one_by_one_and_stay_proper():
    from vispos.geometry import rigid_fits

    rng = np.random.default_rng(9)
    src = rng.normal(size=(6, 4, 3))
    src[5] *= [1.0, 1.0, 1e-9]  # flat: the SVD alone may give a reflection
    R_true = np.stack([ned_from_body_rpy(*a) for a in rng.uniform(-3, 3, (6, 3))])
    dst = src @ R_true.transpose(0, 2, 1) + rng.normal(size=(6, 1, 3))
    dst[:5] += rng.normal(0.0, 0.05, (5, 4, 3))
    dst[5, :, 2] *= -1.0  # mirrored: the best proper rotation, not the reflection
    R, t = rigid_fits(src, dst)
    for k in range(6):
        R1, t1, _ = rigid_fit(src[k], dst[k])
        np.testing.assert_allclose(R[k], R1, atol=1e-12)
        np.testing.assert_allclose(t[k], t1, atol=1e-12)
        assert np.isclose(np.linalg.det(R[k]), 1.0)
