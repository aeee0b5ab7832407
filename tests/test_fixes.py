"""Fixes against exact projections with seeded corner noise: error and covariance honesty.

The covariance of every fix is derived from the corner noise; on many noisy
draws the mean NEES must match the dimension (3 for a body vector, 6 for a
multi pose). A constant or wrong covariance would fail these.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vispos.config import builtin_config_path, load_config
from vispos.fixes.maker import FixMaker, FixSettings
from vispos.fixes.solver import ippe_yaw_variance
from vispos.geometry import Rig, ned_from_body_rpy, wrap_angle
from vispos.records import MarkerObservation

SIGMA = 0.2
# The synthetic corner noise of these tests is drawn independently per coordinate
# (rng.normal), so the model is told so: the shipped aruco.corner_end_correlation (-0.3)
# describes edge-fit corners, whose two ends of a fitted side err together.
WHITE = {"corner_end_correlation": 0.0}


@pytest.fixture(scope="module")
def rig():
    return Rig.from_config(load_config(builtin_config_path("thesis")))


def _observe(rig, p, rpy, rng, sigma: float = SIGMA, **fields):
    """Every mapped marker's corners seen from the body pose (p, rpy), per camera, with
    Gaussian pixel noise ``sigma`` (px); ``fields``: further MarkerObservation fields."""
    R_nb = ned_from_body_rpy(*rpy)
    out = {"left": [], "right": []}
    for cam in rig.cameras:
        for mid, m in rig.markers.items():
            px = cam.project_body((m.corners_ned_m - p) @ R_nb)
            out[cam.name].append(MarkerObservation(0.0, cam.name, mid,
                                                   px + rng.normal(0, sigma, px.shape), **fields))
    return out


@pytest.mark.parametrize("north", [-3.0, -6.0, -10.0])
def test_fix_errors_and_nees(rig, north):
    fm = FixMaker(rig, FixSettings.defaults(**WHITE, corner_sigma_px=SIGMA, max_reproj_px=5.0))
    rng = np.random.default_rng(42)
    p = np.array([north, 0.3, 0.02])
    rpy = np.array([0.02, -0.015, 0.05])
    R_nb = ned_from_body_rpy(*rpy)
    nees = {"stereo": [], "mono_left": [], "mono_right": [], "multi": []}
    errs = {k: [] for k in nees}
    for _ in range(150):
        obs = _observe(rig, p, rpy, rng)
        for f in fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0):
            if f.method == "multi":
                # horizontal position and yaw: what decides accuracy in the dock frame
                e = np.concatenate([f.p_ned_m - p, wrap_angle(f.rpy_rad - rpy)])[[0, 1, 5]]
                C = f.cov_pose[np.ix_([0, 1, 5], [0, 1, 5])]
                nees["multi"].append(e @ np.linalg.solve(C, e))
                errs["multi"].append(np.linalg.norm(e[:2]))
            else:
                m_true = R_nb.T @ (rig.markers[f.marker_id].center_ned_m - p)
                e = f.p_marker_body_m - m_true
                nees[f.method].append(e @ np.linalg.solve(f.cov_body_m2, e))
                errs[f.method].append(np.linalg.norm(e))
    for k, dof in (("stereo", 3), ("mono_left", 3), ("mono_right", 3), ("multi", 3)):
        assert len(nees[k]) == 150 * (1 if k == "multi" else 2)
        mean = float(np.mean(nees[k]))
        if k == "multi" and north < -8:
            # Two markers 0.8 m apart at 10 m: the pitch hangs on the foreshortening of two
            # small squares, the position swings about the markers with it and the error is
            # no longer Gaussian. The covariance over the pose's rotational neighbourhood
            # with the second-order arc (vispos.fixes.solver.multi_covariance) keeps it near honest:
            # 4.25 here, ~10 with the Gauss-Newton covariance at the estimate alone.
            assert 0.75 * dof < mean < 1.6 * dof, (k, mean)
            continue
        assert 0.75 * dof < mean < 1.3 * dof, (k, mean)
    # stereo beats mono on the marker's position relative to the vessel
    assert np.median(errs["stereo"]) < np.median(errs["mono_left"])


def test_noise_free_fixes_are_exact(rig):
    fm = FixMaker(rig, FixSettings.defaults(**WHITE))
    p = np.array([-5.0, -0.2, 0.0])
    rpy = np.array([0.03, 0.01, -0.1])
    obs = _observe(rig, p, rpy, np.random.default_rng(0), sigma=0.0)
    fixes = fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0)
    assert [f.method for f in fixes][:1] == ["multi"]
    multi = fixes[0]
    np.testing.assert_allclose(multi.p_ned_m, p, atol=1e-6)
    np.testing.assert_allclose(multi.rpy_rad, rpy, atol=1e-7)
    R_nb = ned_from_body_rpy(*rpy)
    for f in fixes[1:]:
        m_true = R_nb.T @ (rig.markers[f.marker_id].center_ned_m - p)
        np.testing.assert_allclose(f.p_marker_body_m, m_true, atol=1e-6)
        # p_ned_m through the multi attitude is the body origin itself
        np.testing.assert_allclose(f.p_ned_m, p, atol=1e-5)
        assert f.cov_body_m2.shape == (3, 3)
        # range error lies along the line of sight: the largest eigenvector ~ marker direction
        w, v = np.linalg.eigh(f.cov_body_m2)
        los = m_true - (rig.left.t_body_cam_m if f.method != "mono_right" else rig.right.t_body_cam_m)
        assert abs(v[:, -1] @ los / np.linalg.norm(los)) > 0.95


def test_skewed_pair_gives_no_stereo(rig):
    fm = FixMaker(rig, FixSettings.defaults(**WHITE, max_skew_s=0.005))
    obs = _observe(rig, np.array([-4.0, 0.0, 0.0]), np.zeros(3), np.random.default_rng(3))
    fixes = fm.frame_fixes(obs["left"], obs["right"], 10.0, 10.02)
    methods = sorted(f.method for f in fixes)
    assert "stereo" not in methods
    assert methods.count("multi") == 2  # one per camera, never a joint solve across the skew
    assert fm.stats.skewed_pairs == 1


def test_adaptive_sigma_does_not_read_low_contrast_as_non_white_error():
    """At good contrast the sigma is ~edge_noise_scale x the edge-fit noise w; when glare
    halves or quarters the contrast (w grows by the same factor, the sensor noise is the
    same), only the white part grows: the sigma grows like w, not like scale x w."""
    from vispos.records import MarkerObservation

    s = FixSettings.defaults(edge_noise_scale=5.0, edge_contrast_ref=90.0, edge_white_scale=1.0,
                    edge_contrast_power=1.0, corner_sigma_min_px=0.001)

    def sig(w, c):
        return s.sigma_px(MarkerObservation(0.0, "left", 1, np.zeros((4, 2)), w, edge_contrast=c))

    clear = sig(0.015, 160.0)
    assert clear == pytest.approx(np.hypot(5 * 0.015, 0.015))
    glare = sig(0.015 * 4, 40.0)  # a quarter of the contrast: w is 4x
    # non-white part: 5 x w x min(1, C / 90); white part: 1 x w
    assert glare == pytest.approx(np.hypot(5 * 0.06 * 40 / 90, 0.06))
    assert glare < 2.0 * clear < 5 * 0.06
    # no contrast known (another refinement, the learned detector): scale x w as before
    assert sig(0.02, None) == pytest.approx(np.hypot(0.1, 0.02))
    # the default power 1.5: the non-white part falls faster than the contrast
    s15 = FixSettings.defaults(edge_noise_scale=5.0, edge_contrast_ref=90.0, edge_white_scale=1.0,
                      corner_sigma_min_px=0.001)
    assert s15.sigma_px(MarkerObservation(0.0, "left", 1, np.zeros((4, 2)), 0.06, edge_contrast=40.0)) \
        == pytest.approx(np.hypot(5 * 0.06 * (40 / 90) ** 1.5, 0.06))
    # above the reference contrast the power does not matter
    assert s15.sigma_px(MarkerObservation(0.0, "left", 1, np.zeros((4, 2)), 0.015, edge_contrast=160.0)) \
        == pytest.approx(clear)
    assert FixSettings.defaults(edge_contrast_ref=0.0, edge_white_scale=0.0).sigma_px(
        MarkerObservation(0.0, "left", 1, np.zeros((4, 2)), 0.02, edge_contrast=10.0)) == \
        pytest.approx(0.1)

@pytest.mark.parametrize("north", [-4.0, -12.0])
def test_multi_pose_is_the_minimum_of_the_cv2_reprojection_cost(rig, north):
    """The multi solve against an independent reference: the whitened reprojection cost
    built on cv2.projectPoints and Euler angles, differentiated numerically. At the returned
    pose the step to its minimum is below 1e-5 of the pose's own sigma (Mahalanobis), the
    6x6 covariance matches the one built from the numeric Jacobians as documented (the mean
    of the Gauss-Newton covariances at the six rotations +-sqrt(3) sigma along the
    rotation's principal axes, the corners' centroid held in the body frame, plus the
    second-order arc), and moving the pose by a fraction of a sigma along any principal
    direction only raises the cost."""
    import cv2
    from scipy.spatial.transform import Rotation

    from vispos.fixes.checks import CheckSettings
    from vispos.fixes.solver import arc_position_cov
    from vispos.geometry import rpy_from_ned_from_body

    # checks off: the solve then uses every observation, as the reference cost does
    fm = FixMaker(rig, FixSettings.defaults(**WHITE, corner_sigma_px=SIGMA, max_reproj_px=5.0, corner_noise="fixed"),
                  CheckSettings.defaults(enabled=False))
    rng = np.random.default_rng(5)
    p = np.array([north, 0.4, 0.05])
    rpy = np.array([0.03, -0.02, 0.3])
    for _ in range(3):
        obs = _observe(rig, p, rpy, rng)
        multi = [f for f in fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0) if f.method == "multi"]
        assert len(multi) == 1
        f = multi[0]
        pts = [(cam, np.concatenate([rig.markers[o.marker_id].corners_ned_m for o in obs[cam.name]]),
                np.concatenate([o.corners_px for o in obs[cam.name]])) for cam in rig.cameras]

        def residual(x, pts=pts):
            R = ned_from_body_rpy(*x[3:])
            out = []
            for cam, Xn, px in pts:
                pc = ((Xn - x[:3]) @ R - cam.t_body_cam_m) @ cam.R_body_from_cam
                img, _ = cv2.projectPoints(pc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)
                out.append((img.reshape(-1, 2) - px).ravel())
            return np.concatenate(out) / SIGMA

        x = np.concatenate([f.p_ned_m, f.rpy_rad])
        h = np.array([1e-5] * 3 + [1e-6] * 3)
        J = np.column_stack([(residual(x + h[k] * np.eye(6)[k]) - residual(x - h[k] * np.eye(6)[k]))
                             / (2 * h[k]) for k in range(6)])
        cov = np.linalg.inv(J.T @ J)

        def jac(v, residual=residual, h=h):
            return np.column_stack([(residual(v + h[k] * np.eye(6)[k]) - residual(v - h[k] * np.eye(6)[k]))
                                    / (2 * h[k]) for k in range(6)])

        R = ned_from_body_rpy(*x[3:])
        centroid = np.concatenate([Xn for _, Xn, _ in pts]).mean(axis=0)
        q = (centroid - x[:3]) @ R
        # d rpy / d (body rotation vector), numerically
        E = np.column_stack([wrap_angle(rpy_from_ned_from_body(
            R @ Rotation.from_rotvec(1e-7 * np.eye(3)[k]).as_matrix()) - x[3:]) / 1e-7 for k in range(3)])
        Ei = np.linalg.inv(E)
        lam, V = np.linalg.eigh(Ei @ cov[3:, 3:] @ Ei.T)
        covs = []
        for k in range(3):
            for sgn in (1, -1):
                Rk = R @ Rotation.from_rotvec(sgn * np.sqrt(3 * lam[k]) * V[:, k]).as_matrix()
                Jk = jac(np.concatenate([centroid - Rk @ q, rpy_from_ned_from_body(Rk)]))
                covs.append(np.linalg.inv(Jk.T @ Jk))
        ref = np.mean(covs, axis=0)
        ref[:3, :3] += arc_position_cov(R, q, Ei @ ref[3:, 3:] @ Ei.T)
        # widened by the residual beyond 2 standard errors of its reduced chi-square (none
        # at honest noise but in ~2 % of fits), and spread over the other minimum by how
        # well it fits (solver.minima_spread; its pose and weight are in the fix)
        r0 = residual(x)
        dof = len(r0) - 6
        k = max(1.0, float(r0 @ r0) / dof - 2.0 * np.sqrt(2.0 / dof))
        assert f.extra.get("fit_scale", 1.0) == pytest.approx(k, rel=1e-3)
        ref = ref * k
        if "spread_w" in f.extra:
            d = np.asarray(f.extra["spread_pose"]) - x
            d[3:] = wrap_angle(d[3:])
            ref = ref + f.extra["spread_w"] * np.outer(d, d)
        np.testing.assert_allclose(f.cov_pose, ref, rtol=2e-3, atol=2e-4 * np.abs(ref).max())
        if north < -8:  # at range the neighbourhood and the arc matter
            assert not np.allclose(f.cov_pose[:2, :2], cov[:2, :2], rtol=0.05)
        sd = np.sqrt(np.diag(cov))
        cost = lambda v: float(residual(v) @ residual(v))  # noqa: E731
        c0 = cost(x)
        # distance to the minimum: the Gauss-Newton step from x, in sigmas (Mahalanobis)
        step = np.linalg.solve(J.T @ J, J.T @ residual(x))
        assert np.linalg.norm(J @ step) < 1e-5, step / sd
        # the cost's weakest directions (where a slow solve stops short) rise too
        w, V = np.linalg.eigh(np.linalg.inv(np.diag(sd)) @ J.T @ J @ np.linalg.inv(np.diag(sd)))
        for k in range(6):
            step = 0.05 * sd * V[:, k]
            assert cost(x + step) > c0 and cost(x - step) > c0
        assert f.reproj_px == pytest.approx(np.sqrt(np.mean(np.sum(
            (residual(x) * SIGMA).reshape(-1, 2) ** 2, axis=1))), rel=1e-9)


def test_arc_position_covariance_matches_a_monte_carlo_of_the_rotation():
    """vispos.fixes.solver.arc_position_cov against a seeded Monte Carlo of the exact map: the body at
    centroid - R exp([w]x) q, less its first-order part, for Gaussian rotation errors w."""
    from scipy.spatial.transform import Rotation

    from vispos.fixes.solver import arc_position_cov

    rng = np.random.default_rng(11)
    R = ned_from_body_rpy(0.03, -0.02, 0.7)
    q = np.array([10.0, 0.6, -0.4])  # markers 10 m ahead of the body
    C = np.diag([0.01, 0.03, 0.012]) ** 2
    C[1, 2] = C[2, 1] = 0.5 * 0.03 * 0.012
    w = rng.multivariate_normal(np.zeros(3), C, size=200_000)
    second = -(np.einsum("ij,nj->ni", R, Rotation.from_rotvec(w).apply(q) - q - np.cross(w, q)))
    mc = second.T @ second / len(w)  # covariance + mean squared, as documented
    ref = arc_position_cov(R, q, C)
    np.testing.assert_allclose(ref, mc, rtol=0.03, atol=0.03 * np.abs(mc).max())
    assert np.sqrt(ref[0, 0] + ref[1, 1]) > 0.002  # 2 mm and more at 10 m and 1.7 deg of pitch


def test_stereo_covariance_matches_central_difference_triangulation(rig):
    """The stereo fix's covariance (analytic triangulation Jacobian through the
    undistortion) against one built from central differences of the triangulation of
    the corner pixels; the fixes of a frame, solved together, equal those solved one by one."""
    fm = FixMaker(rig, FixSettings.defaults(**WHITE, corner_sigma_px=SIGMA, max_reproj_px=5.0))
    obs = _observe(rig, np.array([-6.0, 0.3, 0.02]), np.array([0.02, -0.015, 0.05]),
                   np.random.default_rng(8), sigma=1.0)
    pairs = list(zip(obs["left"], obs["right"], strict=True))
    fixes = fm.stereo_fixes(pairs, 0.0, None)
    assert len(fixes) >= 2 and all(f is not None for f in fixes)
    h = 1e-3
    for (ol, orr), f in zip(pairs, fixes, strict=True):
        J = np.zeros((4, 3, 4))
        for k in range(4):
            d = np.zeros((4, 4))
            d[:, k] = h
            J[:, :, k] = (fm._triangulate(ol.corners_px + d[:, :2], orr.corners_px + d[:, 2:])
                          - fm._triangulate(ol.corners_px - d[:, :2], orr.corners_px - d[:, 2:])) / (2 * h)
        cov_cam = np.einsum("nij,nkj->ik", J, J) * SIGMA ** 2 / 16
        R_bc = rig.left.R_body_from_cam
        np.testing.assert_allclose(f.cov_body_m2, R_bc @ cov_cam @ R_bc.T, rtol=1e-6,
                                   atol=1e-6 * np.abs(cov_cam).max())
        one = fm.stereo_fix(ol, orr, 0.0, None)
        np.testing.assert_array_equal(one.p_marker_body_m, f.p_marker_body_m)
        np.testing.assert_allclose(one.cov_body_m2, f.cov_body_m2, rtol=1e-14)
        assert one.reproj_px == pytest.approx(f.reproj_px, rel=1e-12)


def test_mono_yaw_variance_matches_central_differences(rig):
    """The mono fix's yaw variance (analytic d yaw / d rvec) against central differences of
    the implied body yaw over the IPPE rotation vector, with the pose covariance from
    cv2.projectPoints' own Jacobian."""
    import cv2

    from vispos.geometry import marker_corners_local, rpy_from_ned_from_body

    fm = FixMaker(rig, FixSettings.defaults(**WHITE, corner_sigma_px=SIGMA, max_reproj_px=5.0))
    obs = _observe(rig, np.array([-5.0, 0.3, 0.02]), np.array([0.02, -0.015, 0.4]),
                   np.random.default_rng(4))
    n_checked = 0
    for cam in rig.cameras:
        for o in obs[cam.name]:
            f = fm.mono_fix(cam, o, None)
            m = rig.markers[o.marker_id]
            obj = marker_corners_local(m.size_m)
            _, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, o.corners_px.reshape(-1, 1, 2), cam.K,
                                                     cam.D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            rv = rvecs[0].ravel()
            _, J = cv2.projectPoints(obj, rv, tvecs[0].ravel(), cam.K, cam.D)
            cov = np.linalg.inv(J[:, :3].T @ J[:, :3] - J[:, :3].T @ J[:, 3:6] @ np.linalg.solve(
                J[:, 3:6].T @ J[:, 3:6], J[:, 3:6].T @ J[:, :3])) * SIGMA ** 2

            def yaw(r, m=m, cam=cam):
                R_nb = m.R_ned_from_marker @ cv2.Rodrigues(r)[0].T @ cam.R_body_from_cam.T
                return rpy_from_ned_from_body(R_nb)[2]

            h = 1e-5
            jy = np.array([wrap_angle(yaw(rv + e) - yaw(rv - e)) / (2 * h) for e in np.eye(3) * h])
            assert f.yaw_rad == pytest.approx(yaw(rv), abs=1e-12)
            # the curvature's variance, widened by the other IPPE solution as it fits
            # (ippe_yaw_variance, tested by hand below)
            want = ippe_yaw_variance(jy @ cov @ jy, wrap_angle(f.extra["ippe_alt_yaw_rad"] - f.yaw_rad),
                                     f.reproj_px, f.extra["ippe_alt_reproj_px"], f.extra["corner_sigma_px"])
            assert f.yaw_var_rad2 == pytest.approx(want, rel=1e-6)
            n_checked += 1
    assert n_checked == 2 * len(rig.markers)


def test_adaptive_sigma_does_not_read_a_wider_ramp_as_non_white_error():
    """A blurred edge (ramp half-length b past edge_ramp_ref_px) raises w without raising
    the non-white error: that part is scaled by (ref / b) ** power, the white part is not;
    a sharp ramp (the independent sample's 1.0 px, our renderer's 1.25) and an unknown one
    change nothing, and edge_ramp_ref_px = 0 turns it off."""
    from vispos.records import MarkerObservation

    s = FixSettings.defaults(edge_noise_scale=5.0, edge_white_scale=1.0, corner_sigma_min_px=0.001,
                    edge_ramp_ref_px=1.6, edge_ramp_power=1.0, blur_scale=0.0)

    def sig(settings, w, b):
        return settings.sigma_px(MarkerObservation(0.0, "left", 1, np.zeros((4, 2)), w, edge_contrast=160.0,
                                                   edge_blur_px=b, edge_window_px=6.0))

    sharp = np.hypot(5 * 0.015, 0.015)
    for b in (None, 1.0, 1.25, 1.6, float("nan")):
        assert sig(s, 0.015, b) == pytest.approx(sharp)
    # a ramp twice the reference doubles w; only the white part follows
    assert sig(s, 0.03, 3.2) == pytest.approx(np.hypot(5 * 0.03 * 0.5, 0.03))
    assert sig(s, 0.03, 3.2) < 0.7 * np.hypot(5 * 0.03, 0.03)
    assert sig(replace(s, edge_ramp_power=2.0), 0.03, 3.2) == pytest.approx(np.hypot(5 * 0.03 * 0.25, 0.03))
    assert sig(replace(s, edge_ramp_ref_px=0.0), 0.03, 3.2) == pytest.approx(np.hypot(5 * 0.03, 0.03))


def test_blur_term_adds_the_ramp_beyond_the_onset_in_quadrature():
    """Motion blur: the ramp's half-length beyond blur_onset x the edge fit's half-window is
    added (times blur_scale) in quadrature to the rest of the corner sigma; a ramp inside
    the onset, or no blur measurement, adds nothing."""
    from vispos.records import MarkerObservation

    # the ramp's scaling of the systematic part off (edge_ramp_ref_px 0): the blur term alone
    s = FixSettings.defaults(edge_noise_scale=5.0, edge_white_scale=1.0, corner_sigma_min_px=0.001,
                             blur_onset=0.75, blur_scale=1.0, edge_ramp_ref_px=0.0)
    base = np.hypot(5 * 0.02, 0.02)

    def obs(blur, window=6.0):
        return MarkerObservation(0.0, "left", 1, np.zeros((4, 2)), 0.02, edge_contrast=160.0,
                                 edge_blur_px=blur, edge_window_px=window)

    assert s.blur_sigma_px(obs(None)) == 0.0
    assert s.sigma_px(obs(None)) == pytest.approx(base)
    assert s.blur_sigma_px(obs(4.4)) == 0.0  # 4.4 < 0.75 x 6
    assert s.sigma_px(obs(4.4)) == pytest.approx(base)
    assert s.blur_sigma_px(obs(5.5)) == pytest.approx(1.0)
    assert s.sigma_px(obs(5.5)) == pytest.approx(np.hypot(base, 1.0))
    # a small marker's small window: the onset is at least blur_onset_min_px (2.5 px)
    assert s.blur_sigma_px(obs(2.4, window=2.0)) == 0.0
    assert s.blur_sigma_px(obs(3.0, window=2.0)) == pytest.approx(0.5)
    assert FixSettings.defaults(blur_onset_min_px=0.0).blur_sigma_px(obs(3.0, window=2.0)) == \
        pytest.approx(1.5)
    assert FixSettings.defaults(blur_scale=0.0).blur_sigma_px(obs(5.5)) == 0.0
    assert s.blur_sigma_px(obs(float("nan"))) == 0.0


def _line_fit_corners(px: np.ndarray, sigma_pt: float, n: int, rng) -> np.ndarray:
    """Corners as an edge fit makes them: on each side (corner j to j+1) n edge points with
    white noise sigma_pt along its normal, a least-squares line through them, and each
    corner where its two fitted sides meet (simulated, independent of vispos.fixes.maker)."""
    s = np.linspace(0.0, 1.0, n)
    A = np.stack([np.ones(n), s - 0.5], axis=1)
    lines = []
    for j in range(4):
        a, b = px[j], px[(j + 1) % 4]
        d = b - a
        nrm = np.array([-d[1], d[0]]) / np.linalg.norm(d)
        off = np.linalg.lstsq(A, rng.normal(0.0, sigma_pt, n), rcond=None)[0]
        # the fitted side: points a + s d + (off0 + off1 (s - 1/2)) nrm
        lines.append((a + (off[0] - 0.5 * off[1]) * nrm, d + off[1] * nrm))
    out = np.empty((4, 2))
    for i in range(4):
        (p1, d1), (p2, d2) = lines[(i - 1) % 4], lines[i]
        t = np.linalg.solve(np.stack([d1, -d2], axis=1), p2 - p1)
        out[i] = p1 + t[0] * d1
    return out


def test_correlated_corner_noise_of_line_fits_is_propagated(rig):
    """Corners from simulated line fits (20 noisy edge points per side) are correlated: those
    on one side move together along its normal. With corner_end_correlation -0.5 (a fitted
    side's two ends) every fix's NEES matches its dimension (measured 3.1-3.2 of 3); treating
    the corners as independent (0) overstates the position covariance (stereo 1.7, mono 2.0
    of 3): the translation mode they rest on has half the variance."""
    n, sigma_pt = 20, 0.4
    var_s = (n + 1) / (12.0 * (n - 1))
    sigma_end = sigma_pt * np.sqrt(1.0 / n + 0.25 / (n * var_s))  # 1-sigma of a fitted end
    p = np.array([-4.0, 0.3, 0.02])  # 48 px sides: the full correlation (STRUCTURE_FULL_PX)
    rpy = np.array([0.02, -0.015, 0.05])
    R_nb = ned_from_body_rpy(*rpy)
    means = {}
    for c in (-0.5, 0.0):
        fm = FixMaker(rig, FixSettings.defaults(corner_sigma_px=sigma_end, max_reproj_px=5.0,
                                       corner_end_correlation=c))
        rng = np.random.default_rng(17)
        nees = {"stereo": [], "mono": [], "multi": []}
        for _ in range(150):
            obs = {"left": [], "right": []}
            for cam in rig.cameras:
                for mid, m in rig.markers.items():
                    px = cam.project_body((m.corners_ned_m - p) @ R_nb)
                    obs[cam.name].append(MarkerObservation(0.0, cam.name, mid,
                                                           _line_fit_corners(px, sigma_pt, n, rng)))
            for f in fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0):
                if f.method == "multi":
                    e = np.concatenate([f.p_ned_m - p, wrap_angle(f.rpy_rad - rpy)])[[0, 1, 5]]
                    nees["multi"].append(e @ np.linalg.solve(f.cov_pose[np.ix_([0, 1, 5], [0, 1, 5])], e))
                else:
                    e = f.p_marker_body_m - R_nb.T @ (rig.markers[f.marker_id].center_ned_m - p)
                    nees["mono" if f.method.startswith("mono") else "stereo"].append(
                        e @ np.linalg.solve(f.cov_body_m2, e))
        means[c] = {k: float(np.mean(v)) for k, v in nees.items()}
    for k in ("stereo", "mono", "multi"):
        assert 0.75 * 3 < means[-0.5][k] < 1.3 * 3, (k, means)
    assert means[0.0]["stereo"] < 0.7 * 3 and means[0.0]["mono"] < 0.7 * 3, means


def test_corner_structure_modes_and_identity():
    """The structure of a square's corners: unit variance per coordinate, translation and
    scale modes 1 + c, rotation 1 - c; c = 0 is the identity."""
    from vispos.fixes.noise import corner_structure

    sq = np.array([[100.0, 100.0], [140.0, 100.0], [140.0, 140.0], [100.0, 140.0]])
    np.testing.assert_allclose(corner_structure(sq, 0.0), np.eye(8), atol=1e-12)
    S = corner_structure(sq, -0.5)
    q = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) / np.sqrt(2)
    modes = {"tx": np.tile([1.0, 0.0], 4) / 2, "ty": np.tile([0.0, 1.0], 4) / 2,
             "scale": q.ravel() / 2, "rot": np.stack([-q[:, 1], q[:, 0]], 1).ravel() / 2}
    np.testing.assert_allclose(np.diag(S), 1.0, atol=1e-12)
    for k, want in (("tx", 0.5), ("ty", 0.5), ("scale", 0.5), ("rot", 1.5)):
        assert modes[k] @ S @ modes[k] == pytest.approx(want), k
    assert np.linalg.eigvalsh(S).min() > -1e-12
    batch = corner_structure(np.stack([sq, sq + 5.0]), -0.5)
    np.testing.assert_allclose(batch[1], S, atol=1e-12)
    per = corner_structure(np.stack([sq, sq]), np.array([-0.5, 0.0]))  # one c per marker
    np.testing.assert_allclose(per[0], S, atol=1e-12)
    np.testing.assert_allclose(per[1], np.eye(8), atol=1e-12)


def test_the_corner_correlation_fades_on_small_markers():
    """Full at >= 40 px sides, none at <= 20 px, linear between; the learned floor's share
    is independent."""
    from vispos.fixes.noise import corner_structure

    fs = FixSettings.defaults(corner_end_correlation=-0.5)

    def obs(side, floor=0.0):
        c = np.array([[0.0, 0.0], [side, 0.0], [side, side], [0.0, side]]) + 100.0
        return MarkerObservation(0.0, "left", 1, c, edge_noise_px=0.02, corner_sigma_floor_px=floor)

    big, mid, small = fs.corner_correlation([obs(50.0), obs(30.0), obs(15.0)])
    np.testing.assert_allclose(big, corner_structure(obs(50.0).corners_px, -0.5), atol=1e-12)
    np.testing.assert_allclose(mid, corner_structure(obs(30.0).corners_px, -0.25), atol=1e-12)
    np.testing.assert_allclose(small, np.eye(8), atol=1e-12)
    o = obs(50.0, floor=0.1)
    beta = 0.1 ** 2 / fs.sigma_px(o) ** 2
    np.testing.assert_allclose(fs.corner_correlation([o])[0],
                               (1 - beta) * corner_structure(o.corners_px, -0.5) + beta * np.eye(8),
                               atol=1e-12)


def test_edge_noise_is_kept_from_falling_far_below_its_running_mean(rig):
    """A (camera, marker)'s edge noise w^2 is held at >= half its running mean (weight 0.3
    on the newest frame): a fluke of small scatter is lifted, a worse frame keeps its own w,
    a frame older than the track's newest does not change it, a gap restarts it, a
    duplicated id keeps its own, and smoothing 1 leaves everything as it came."""
    fm = FixMaker(rig, FixSettings.defaults(**WHITE, edge_noise_smoothing=0.3))
    c = np.zeros((4, 2))

    def w(t, value, mid=1, cam="left", dup=False):
        o = MarkerObservation(t, cam, mid, c, edge_noise_px=value, duplicate=dup)
        return fm.smooth_edge_noise([o])[0].edge_noise_px

    assert w(0.0, 0.02) == pytest.approx(0.02)
    assert w(0.2, 0.02) == pytest.approx(0.02)
    mean = 0.7 * 0.02 ** 2 + 0.3 * 0.002 ** 2
    assert w(0.4, 0.002) == pytest.approx(np.sqrt(0.5 * mean))  # lifted
    assert w(0.6, 0.05) == pytest.approx(0.05)  # worse: its own
    before = fm._noise[("left", 1)]
    assert w(0.5, 0.001) > 0.001 and fm._noise[("left", 1)] == before  # out of order
    assert w(3.0, 0.001) == pytest.approx(0.001)  # after a gap: a new track
    assert w(3.2, 0.0001, dup=True) == pytest.approx(0.0001)
    assert w(3.2, 0.0001, cam="right") == pytest.approx(0.0001)  # another camera's track
    off = FixMaker(rig, FixSettings.defaults(**WHITE, edge_noise_smoothing=1.0))
    o = MarkerObservation(0.0, "left", 1, c, edge_noise_px=0.02)
    o2 = MarkerObservation(0.2, "left", 1, c, edge_noise_px=0.001)
    assert off.smooth_edge_noise([o])[0] is o and off.smooth_edge_noise([o2])[0] is o2


def test_edge_noise_floor_follows_the_image_noise_not_a_blurred_frames_gradient(rig):
    """The running mean is of w over the edge ramp's widening past edge_ramp_ref_px: a blurred
    frame's high w (the same image noise over a gentler edge) does not lift the next sharp
    frame's w; the same sharp frame after a sharp frame of higher w still is. Second rig's
    blur scene: sharp frames after blurred ones were floored 2x above their own w (raw stereo
    NEES 0.56)."""
    c = np.zeros((4, 2))
    settings = FixSettings.defaults(**WHITE, edge_noise_smoothing=0.3, edge_ramp_ref_px=1.6)

    def obs(t, w, ramp, contrast):
        return MarkerObservation(t, "left", 1, c, edge_noise_px=w, edge_blur_px=ramp,
                                 edge_contrast=contrast)

    fm = FixMaker(rig, settings)
    fm.smooth_edge_noise([obs(0.0, 0.06, 3.2, 165.0)])  # blurred: twice the reference ramp
    sharp = fm.smooth_edge_noise([obs(0.2, 0.02, 1.3, 165.0)])[0].edge_noise_px
    # w / the ramp's widening: 0.06 / 2 = 0.03, then 0.02: mean 0.7 * 0.03^2 + 0.3 * 0.02^2,
    # half of it below 0.02^2: nothing to lift (the raw w's mean would lift it to 0.036)
    assert sharp == pytest.approx(0.02)
    raw_mean = 0.7 * 0.06 ** 2 + 0.3 * 0.02 ** 2
    fm = FixMaker(rig, settings)
    fm.smooth_edge_noise([obs(0.0, 0.06, 1.3, 165.0)])  # as sharp, three times the noise
    lifted = fm.smooth_edge_noise([obs(0.2, 0.02, 1.3, 165.0)])[0].edge_noise_px
    assert lifted == pytest.approx(np.sqrt(0.5 * raw_mean))


def test_camera_corner_sigma_is_learned_from_sharp_mono_residuals(rig):
    """Each camera's non-white corner sigma is residual_sigma_scale x the rms of its mono
    fits' residuals, once residual_min_fixes are in; only sharp, well-contrasted plain
    edge-fit corners teach it, and a residual far above the running rms is capped."""
    c = np.zeros((4, 2))
    fs = FixSettings.defaults(residual_sigma_scale=1.6, residual_min_fixes=4, edge_ramp_ref_px=1.6,
                     edge_contrast_ref=90.0, max_reproj_px=2.0)
    fm = FixMaker(rig, fs)

    def obs(cam="left", ramp=1.2, contrast=160.0, floor=0.0, dup=False):
        return MarkerObservation(0.0, cam, 1, c, edge_noise_px=0.02, edge_blur_px=ramp,
                                 edge_contrast=contrast, corner_sigma_floor_px=floor,
                                 duplicate=dup)

    for r in (0.04, 0.05, 0.04):
        fm.learn_residual_sigma(obs(), r)
    assert fm.residual_sigma_px("left") is None  # 3 < residual_min_fixes
    # none of these teach it: blurred, low contrast, the learned detector's floor, a
    # duplicated id, a residual over max_reproj_px
    for o, r in ((obs(ramp=2.5), 0.3), (obs(contrast=40.0), 0.3), (obs(floor=0.1), 0.3),
                 (obs(dup=True), 0.3), (obs(), 2.5)):
        fm.learn_residual_sigma(o, r)
    assert fm.residual_sigma_px("left") is None
    fm.learn_residual_sigma(obs(), 0.05)
    expected = 1.6 * np.sqrt(np.mean(np.square([0.04, 0.05, 0.04, 0.05])))
    assert fm.residual_sigma_px("left") == pytest.approx(expected)
    assert fm.residual_sigma_px("right") is None  # per camera
    mean = np.mean(np.square([0.04, 0.05, 0.04, 0.05]))
    fm.learn_residual_sigma(obs(), 1.0)  # a wrong copy's fit: capped at 9 x the mean square
    assert fm.residual_sigma_px("left") == pytest.approx(1.6 * np.sqrt(mean + (9 * mean - mean) / 5))
    # what the observations carry is the part the white term (edge_white_scale x w, here
    # 1 x 0.02 on every teaching fit) does not already count: hypot(it, 0.02) == learned
    nonwhite = fm.residual_nonwhite_px("left")
    assert nonwhite == pytest.approx(np.sqrt(fm.residual_sigma_px("left") ** 2 - 0.02 ** 2))
    assert fm.with_residual_sigma([obs()])[0].corner_sigma_sys_px == pytest.approx(nonwhite)
    assert fs.sigma_px(fm.with_residual_sigma([obs()])[0]) == pytest.approx(fm.residual_sigma_px("left"))
    for off in (FixSettings.defaults(**WHITE, residual_sigma_scale=0.0, residual_min_fixes=1),
                FixSettings.defaults(**WHITE, residual_sigma_scale=1.6, residual_min_fixes=1, corner_noise="fixed")):
        fm_off = FixMaker(rig, off)
        fm_off.learn_residual_sigma(obs(), 0.05)
        assert fm_off.residual_sigma_px("left") is None


def test_learned_corner_sigma_stands_for_sharp_corners_only(rig):
    """With a learned sigma the non-white part of a sharp, well-contrasted corner's sigma is
    that value (not edge_noise_scale x w); a blurred corner keeps the larger of the two."""
    c = np.zeros((4, 2))
    fs = FixSettings.defaults(edge_noise_scale=5.0, edge_white_scale=1.0, edge_ramp_ref_px=1.6,
                     edge_contrast_ref=90.0, blur_scale=0.0)

    def obs(w, ramp, learned):
        return MarkerObservation(0.0, "left", 1, c, edge_noise_px=w, edge_blur_px=ramp,
                                 edge_contrast=160.0, corner_sigma_sys_px=learned)

    assert fs.sigma_px(obs(0.02, 1.2, 0.07)) == pytest.approx(np.hypot(0.07, 0.02))
    assert fs.sigma_px(obs(0.02, 1.2, None)) == pytest.approx(np.hypot(0.10, 0.02))
    # blurred: 5 x 0.13 x 1.6 / 2.0 = 0.52 > 0.07
    assert fs.sigma_px(obs(0.13, 2.0, 0.07)) == pytest.approx(np.hypot(0.52, 0.13))
    assert fs.sigma_px(obs(0.02, 2.0, 0.2)) == pytest.approx(np.hypot(0.2, 0.02))


def test_corner_modes_bench_splits_shift_scale_and_rotation(repo_script):
    """bench/corner_modes.py's modes: a pure shift, scale or rotation of the corners lands on
    its own coefficient only (the basis is orthonormal on a square)."""
    mod = repo_script("bench/corner_modes.py")
    sq = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, 40.0], [0.0, 40.0]])
    c = sq - sq.mean(axis=0)
    shift = mod.mode_coefficients(np.tile([0.3, 0.0], (4, 1)), sq)
    assert abs(shift[0]) == pytest.approx(0.6) and np.allclose(shift[1:], 0.0, atol=1e-12)
    scale = mod.mode_coefficients(0.01 * c, sq)
    assert abs(scale[2]) == pytest.approx(np.linalg.norm(0.01 * c)) and np.allclose(scale[[0, 1, 3, 4]], 0.0, atol=1e-12)
    rot = mod.mode_coefficients(0.01 * np.stack([-c[:, 1], c[:, 0]], axis=1), sq)
    assert abs(rot[3]) == pytest.approx(np.linalg.norm(0.01 * c)) and np.allclose(rot[[0, 1, 2, 4]], 0.0, atol=1e-12)


def test_a_mono_pair_split_by_a_phantom_keeps_the_one_that_fits_the_map(rig):
    """One camera sees marker 1, the other a phantom copy of id 1 three metres away: the two
    mono fixes disagree. Held against marker 2's fix, the real one fits the map and is kept;
    the copy fails the map check. With nothing else in view both stay out."""
    from dataclasses import replace as dc_replace

    fm = FixMaker(rig, FixSettings.defaults(**WHITE, corner_sigma_px=0.2, max_reproj_px=5.0))
    p, rpy = np.array([-5.0, 0.2, 0.0]), np.array([0.0, 0.0, 0.05])
    R_nb = ned_from_body_rpy(*rpy)
    fixes = []
    for cam, mids in ((rig.left, (1, 2)), (rig.right, (1,))):
        for mid in mids:
            px = cam.project_body((rig.markers[mid].corners_ned_m - p) @ R_nb)
            fixes.append(fm.mono_fix(cam, MarkerObservation(0.0, cam.name, mid, px), None))
    left1, left2, right1 = fixes
    phantom = dc_replace(right1, p_marker_body_m=right1.p_marker_body_m + np.array([0.0, 3.0, 0.0]))
    failed = fm._check_per_marker([left1, phantom, left2])
    assert 0 not in failed and failed[1].startswith("map"), failed
    alone = fm._check_per_marker([left1, phantom])
    assert alone[0].startswith("agree") and alone[1].startswith("agree")


@pytest.mark.parametrize("north", [-3.0, -6.0])
def test_stereo_yaw_variance_fits_its_errors(rig, north):
    """A stereo fix's yaw (the rigid square fitted to the triangulated corners) with its
    variance from the fit (vispos.fixes.solver.rigid_rotation_cov): on pixel noise drawn from the
    configured sigma, the mean NEES of the yaw against the truth is 1 (300 draws: +-0.08).
    The rough 2 tr(C) / side^2 it replaced gave about 0.5 (twice the variance), and the
    filter fuses this yaw (filter.fuse_marker_yaw)."""
    fm = FixMaker(rig, FixSettings.defaults(**WHITE, corner_sigma_px=SIGMA, max_reproj_px=5.0))
    rng = np.random.default_rng(11)
    p = np.array([north, 0.3, 0.02])
    rpy = np.array([0.02, -0.015, 0.05])
    nees = []
    for _ in range(150):
        obs = _observe(rig, p, rpy, rng)
        pairs = list(zip(obs["left"], obs["right"], strict=True))
        for f in fm.stereo_fixes(pairs, 0.0, None):
            e = float(wrap_angle(f.yaw_rad - rpy[2]))
            nees.append(e * e / f.yaw_var_rad2)
    assert len(nees) == 300
    assert 0.8 < np.mean(nees) < 1.25, np.mean(nees)


@pytest.mark.parametrize("north", [-3.0, -6.0])
def test_stereo_yaw_variance_follows_the_corner_correlation(rig, north, monkeypatch):
    """The edge fit's corners are correlated within an image (corner_structure): the
    differences between the two sides of a square, which decide its yaw at range, vary
    less than independent corners would. On pixel noise drawn with that correlation
    (c = -0.5), the stereo yaw's mean NEES is 1 (300 draws: +-0.08); the fit's variance
    with independent corners (vispos.fixes.solver.rigid_rotation_cov, used before) puts it well below
    (on the fault scenes the stereo yaw's mean NEES was 0.56-0.81 with it, 0.70-1.51 now)."""
    import vispos.fixes.stereo as fixes_mod

    c = -0.5
    fm = FixMaker(rig, FixSettings.defaults(corner_sigma_px=SIGMA, max_reproj_px=5.0,
                                   corner_end_correlation=c))
    p = np.array([north, 0.3, 0.02])
    rpy = np.array([0.02, -0.015, 0.05])
    clean = _observe(rig, p, rpy, np.random.default_rng(0), sigma=0.0)
    # the structure at full strength: the markers are large enough in the image
    S = {(o.camera, o.marker_id): fm.s.corner_correlation([o])[0] for lst in clean.values() for o in lst}
    assert all(np.abs(v - np.eye(8)).max() > 0.2 for v in S.values())
    chol = {k: np.linalg.cholesky(v) for k, v in S.items()}

    def mean_nees() -> float:
        rng = np.random.default_rng(12)
        nees = []
        for _ in range(150):
            obs = {cam: [MarkerObservation(0.0, o.camera, o.marker_id, o.corners_px + SIGMA * (
                chol[(o.camera, o.marker_id)] @ rng.normal(size=8)).reshape(4, 2)) for o in lst]
                for cam, lst in clean.items()}
            pairs = list(zip(obs["left"], obs["right"], strict=True))
            for f in fm.stereo_fixes(pairs, 0.0, None):
                e = float(wrap_angle(f.yaw_rad - rpy[2]))
                nees.append(e * e / f.yaw_var_rad2)
        assert len(nees) == 300
        return float(np.mean(nees))

    assert 0.8 < mean_nees() < 1.25  # 0.93-0.94
    # the same draws, the rotation's variance from independent corners
    monkeypatch.setattr(fixes_mod, "rigid_rotation_cov_correlated", lambda X4, Jq, SL, SR, C_lr=None:
                        fixes_mod.rigid_rotation_cov(X4, Jq @ np.swapaxes(Jq, -1, -2)))
    assert mean_nees() < 0.8  # 0.47-0.62


def test_rigid_rotation_covariance_of_a_square():
    """rigid_rotation_cov against the closed form: a square of side s facing the camera,
    every corner with depth noise sz only, has rotation variance sz^2 / s^2 about both
    in-plane axes and none about the optical axis; and against a Monte Carlo of
    geometry.rigid_fits (in-plane noise too)."""
    from vispos.fixes.solver import rigid_rotation_cov
    from vispos.geometry import rigid_fits

    s, sz = 0.3, 0.01
    X = np.array([[-s / 2, -s / 2, 5.0], [s / 2, -s / 2, 5.0], [s / 2, s / 2, 5.0], [-s / 2, s / 2, 5.0]])
    C = np.zeros((4, 3, 3))
    C[:, 2, 2] = sz ** 2
    cw = rigid_rotation_cov(X[None], C[None])[0]
    np.testing.assert_allclose(np.diag(cw), [sz ** 2 / s ** 2, sz ** 2 / s ** 2, 0.0], atol=1e-12)
    # anisotropic noise, a tilted square: the least-squares fit's scatter
    rng = np.random.default_rng(5)
    L = np.array([[0.004, 0.0, 0.0], [0.001, 0.003, 0.0], [0.002, 0.0, 0.012]])
    C = np.repeat((L @ L.T)[None], 4, axis=0)
    th = 0.4
    Rt = np.array([[np.cos(th), 0, np.sin(th)], [0, 1, 0], [-np.sin(th), 0, np.cos(th)]])
    obj = X - X.mean(axis=0)
    Xt = obj @ Rt.T + X.mean(axis=0)
    cw = rigid_rotation_cov(Xt[None], C[None])[0]
    n = 4000
    noisy = Xt[None] + rng.normal(size=(n, 4, 3)) @ L.T
    R, _ = rigid_fits(np.repeat(obj[None], n, axis=0), noisy)
    dR = R @ Rt.T  # exp([w]x) ~ I + [w]x
    w = np.stack([dR[:, 2, 1] - dR[:, 1, 2], dR[:, 0, 2] - dR[:, 2, 0], dR[:, 1, 0] - dR[:, 0, 1]], axis=1) / 2
    np.testing.assert_allclose(np.cov(w.T), cw, rtol=0.1, atol=0.05 * np.abs(cw).max())


def test_a_mono_heading_spreads_over_the_ippe_solutions_that_fit():
    """solver.ippe_yaw_variance, by hand: two solutions 10 deg apart that fit equally well
    (same reprojection error) weigh 1/2 each: var + 0.5 d^2; the other solution 1 px worse at
    a corner sigma of 0.1 px (chi-square 800 worse) adds nothing; 0.1 px rms worse against
    0.1 px adds w = 1 / (1 + e^4) of d^2; a missing solution changes nothing."""
    import math

    d = math.radians(10.0)
    v = math.radians(1.0) ** 2
    assert ippe_yaw_variance(v, d, 0.2, 0.2, 0.1) == pytest.approx(v + 0.5 * d * d)
    assert ippe_yaw_variance(v, -d, 0.2, 0.2, 0.1) == pytest.approx(v + 0.5 * d * d)
    assert ippe_yaw_variance(v, d, 0.0, 1.0, 0.1) == pytest.approx(v, rel=1e-12)
    # chi-square 8 * (0.1^2 - 0) / 0.1^2 = 8 worse: w = 1 / (1 + e^4)
    assert ippe_yaw_variance(v, d, 0.0, 0.1, 0.1) == pytest.approx(v + d * d / (1.0 + math.exp(4.0)))
    # the chosen solution fitting worse than the other (a reference picked it): w > 1/2
    assert ippe_yaw_variance(v, d, 0.1, 0.0, 0.1) == pytest.approx(v + d * d / (1.0 + math.exp(-4.0)))
    assert ippe_yaw_variance(v, float("nan"), 0.2, 0.2, 0.1) == v
    assert ippe_yaw_variance(v, d, 0.2, float("inf"), 0.1) == v


def test_a_fit_is_widened_only_by_a_residual_beyond_its_noise():
    """solver.fit_scale by hand: a reduced chi-square of 4 at 50 dof widens by 4 - 2 sqrt(2/50)
    = 3.6; 1.3 at 50 dof (within 2 standard errors, 0.4) and 1 keep the covariance."""
    import math

    from vispos.fixes.solver import fit_scale

    assert fit_scale(200.0, 50) == pytest.approx(4.0 - 2.0 * math.sqrt(2.0 / 50))
    assert fit_scale(65.0, 50) == 1.0
    assert fit_scale(50.0, 50) == 1.0
    assert fit_scale(10.0, 0) == 1.0 and fit_scale(float("nan"), 10) == 1.0


def test_a_multi_covariance_spreads_over_the_other_minimum_as_it_fits():
    """solver.minima_spread by hand: a minimum as good (delta 0) adds half its offset's outer
    product; 8 worse adds 1 / (1 + e^4) of it (angles wrapped); 100 worse nothing."""
    import math

    from vispos.fixes.solver import minima_spread

    C = np.eye(6) * 1e-4
    x = np.array([1.0, 2.0, 0.0, 0.0, 0.0, 3.1])
    x_alt = np.array([1.3, 2.0, 0.0, 0.0, 0.0, -3.1])  # yaw 0.083 rad the other way round
    d = np.array([0.3, 0.0, 0.0, 0.0, 0.0, 2 * math.pi - 6.2])
    cov, w = minima_spread(C, x, x_alt, 0.0)
    assert w == pytest.approx(0.5) and np.allclose(cov, C + 0.5 * np.outer(d, d))
    cov, w = minima_spread(C, x, x_alt, 8.0)
    assert w == pytest.approx(1.0 / (1.0 + math.exp(4.0)))
    assert np.allclose(cov, C + w * np.outer(d, d))
    cov, w = minima_spread(C, x, x_alt, 100.0)
    assert w == 0.0 and np.array_equal(cov, C)


def test_a_markers_own_residuals_scale_its_corner_variance(rig):
    """FixMaker.learn_fit_scale / fit_scale: 20 fits of one marker whose residual
    chi-square per dof is 4 (4 reproj^2 / sigma^2) scale its corner variance by the mean
    with 5 fits of 1, less 2 standard errors: (5 + 80) / 25 - 2 / 5 = 3.0, and its next
    observation's sigma by sqrt(3); honest residuals (1) leave 1; another marker, another
    camera and a gap over a second start from nothing (aruco.residual_track_fits 20; the
    default 0 leaves every scale 1)."""
    import math

    from vispos.records import MarkerObservation

    fm = FixMaker(rig, FixSettings.defaults(corner_noise="adaptive", residual_track_fits=20))
    corners = np.array([[600.0, 400.0], [620.0, 400.0], [620.0, 420.0], [600.0, 420.0]])

    def obs(t, mid=1, cam="left"):
        return MarkerObservation(t, cam, mid, corners, edge_noise_px=0.03, edge_contrast=200.0)

    sigma = fm.s.sigma_px(obs(0.0))
    for k in range(20):
        fm.learn_fit_scale(obs(0.1 * k), sigma)  # 4 sigma^2 / sigma^2 = 4 per dof
        fm.learn_fit_scale(obs(0.1 * k, mid=2), 0.5 * sigma)  # 1 per dof
    assert fm.fit_scale("left", 1, 2.0) == pytest.approx(3.0)
    assert fm.fit_scale("left", 2, 2.0) == 1.0
    assert fm.fit_scale("right", 1, 2.0) == 1.0
    assert fm.fit_scale("left", 1, 3.5) == 1.0  # 1.6 s after its newest fit
    (o,) = fm.with_fit_scale([obs(2.0)])
    assert o.corner_sigma_fit_scale == pytest.approx(3.0)
    assert fm.s.sigma_px(o) == pytest.approx(sigma * math.sqrt(3.0))
    # learning from the widened observation divides its scale out again
    fm.learn_fit_scale(o, sigma)
    assert fm.fit_scale("left", 1, 2.0) == pytest.approx(3.0)
    off = FixMaker(rig, FixSettings.defaults(corner_noise="adaptive"))
    off.learn_fit_scale(obs(0.0), sigma)
    assert off.fit_scale("left", 1, 0.0) == 1.0 and off.with_fit_scale([o])[0] is o


def test_a_small_markers_corner_sigma_grows_as_its_side_shrinks():
    """FixSettings.small_marker_factor by hand: a 10 px square under small_marker_px 20 and
    power 0.6 has its sigma multiplied by 2 ** 0.6; 20 px and larger, a degenerate outline
    and small_marker_px 0 keep it."""
    from vispos.records import MarkerObservation

    s = FixSettings.defaults(small_marker_px=20.0, small_marker_power=0.6)

    def square(side):
        return MarkerObservation(0.0, "left", 1, np.array([[0.0, 0.0], [side, 0.0], [side, side], [0.0, side]]),
                                 edge_noise_px=0.02, edge_contrast=200.0)

    base = replace(s, small_marker_px=0.0)
    assert s.small_marker_factor(square(10.0)) == pytest.approx(2.0 ** 0.6)
    assert s.sigma_px(square(10.0)) == pytest.approx(base.sigma_px(square(10.0)) * 2.0 ** 0.6)
    assert s.small_marker_factor(square(20.0)) == 1.0 and s.small_marker_factor(square(40.0)) == 1.0
    assert s.small_marker_factor(MarkerObservation(0.0, "left", 1, np.zeros((4, 2)), 0.02)) == 1.0
    assert base.small_marker_factor(square(10.0)) == 1.0


def _problem(rig, north, rng):
    """A PoseProblem of both cameras on the thesis map at a pose ``north`` m off the wall."""
    from vispos.fixes.solver import PoseProblem

    p, rpy = np.array([north, 0.4, 0.05]), np.array([0.03, -0.02, 0.1])
    obs = _observe(rig, p, rpy, rng)
    parts = [(cam, np.concatenate([rig.markers[o.marker_id].corners_ned_m for o in obs[cam.name]]),
              np.concatenate([o.corners_px for o in obs[cam.name]]), np.full(4 * len(obs[cam.name]), SIGMA))
             for cam in rig.cameras]
    return PoseProblem(parts), np.concatenate([p, rpy])


def test_a_solve_that_reaches_a_minimum_already_found_stops_there(rig):
    """levenberg_marquardt(minima=...): from a start whose descent enters a found minimum's
    bowl (half a sigma, 2 deg) it stops, in fewer evaluations than the full solve, and
    returns nothing new; a minimum elsewhere (3 deg off in yaw, or a pose 2 sigma away) is
    not joined, and the solve then ends where it would without it."""
    from vispos.fixes.solver import joins_minimum, levenberg_marquardt

    problem, truth = _problem(rig, -8.0, np.random.default_rng(11))
    calls = []
    evaluate = problem.evaluate
    problem.evaluate = lambda *a, **k: calls.append(1) or evaluate(*a, **k)
    x0 = truth + np.array([0.3, -0.2, 0.1, 0.02, 0.03, -0.05])
    x, J, r = levenberg_marquardt(problem, x0)
    full = len(calls)
    known = [(x, J, float(r @ r))]
    calls.clear()
    assert levenberg_marquardt(problem, x0, minima=known) == (None, None, None)
    assert len(calls) < full
    # the bowl's edges: 2 sigma along the weakest direction, 3 deg of yaw, a cost far above
    lam, V = np.linalg.eigh(J.T @ J)
    cost = float(r @ r)
    assert joins_minimum(x + 0.3 * V[:, 0] / np.sqrt(lam[0]), cost + 0.1, known)
    assert not joins_minimum(x + 2.0 * V[:, 0] / np.sqrt(lam[0]), cost + 4.0, known)
    assert not joins_minimum(x + np.r_[0, 0, 0, 0, 0, np.deg2rad(3.0)], cost, known)
    assert not joins_minimum(x + 0.3 * V[:, 0] / np.sqrt(lam[0]), cost + 5.0, known)
    # a minimum elsewhere does not stop the solve: the same result, bit for bit
    elsewhere = [(x + np.r_[0, 0, 0, 0, 0, np.deg2rad(30.0)], J, cost)]
    x2, J2, r2 = levenberg_marquardt(problem, x0, minima=elsewhere)
    np.testing.assert_array_equal(x2, x)
    np.testing.assert_array_equal(J2, J)


def test_a_sandwich_over_diagonal_blocks_is_the_one_over_their_matrix():
    """solver.sandwich with S as k diagonal blocks (the multi solve's markers, linear in the
    residuals) gives the covariance of the full block-diagonal S to rounding."""
    from scipy.linalg import block_diag

    from vispos.fixes.solver import sandwich

    rng = np.random.default_rng(3)
    J = rng.normal(size=(40, 6))
    cov = np.linalg.inv(J.T @ J)
    blocks = []
    for _ in range(5):
        a = rng.normal(size=(8, 8))
        blocks.append(a @ a.T / 8 + np.eye(8))
    dense = sandwich(cov, J, block_diag(*blocks), 0.7)
    np.testing.assert_allclose(sandwich(cov, J, np.stack(blocks), 0.7), dense, rtol=1e-12, atol=0)
    assert not np.allclose(dense, cov * 0.49)  # the correlation matters here


def test_pixel_locking_correlates_the_two_images_of_a_corner_by_their_phase():
    """FixSettings.phase_correlation: pixel_locking x cos(2 pi (x_L - x_R)) per coordinate
    (hand values: same phase +A, a quarter pixel apart 0, half a pixel apart -A); 0 = off."""
    s = FixSettings.defaults(pixel_locking=0.6)
    pl = np.array([[100.25, 50.0], [10.0, 20.5]])
    pr = np.array([[90.25, 49.75], [3.5, 20.0]])
    np.testing.assert_allclose(s.phase_correlation(pl, pr), [[0.6, 0.0], [-0.6, -0.6]], atol=1e-12)
    assert not FixSettings.defaults(pixel_locking=0.0).phase_correlation(pl, pr).any()


def test_pixel_locking_makes_a_far_stereo_centre_honest_under_correlated_noise(rig):
    """A far marker falls on the same rows in both images of a row-aligned rig. Corners drawn
    with their two images' errors correlated by rho = A cos(2 pi (x_L - x_R)) (what pixel
    locking does): the stereo centre's bearing across the rows has z^2 (error / claimed sigma)
    about 1 with ``pixel_locking: A``, and well above 1 from independent cameras, which halve
    the variance the two images share. The error is against the exact projection's fix."""
    p, rpy = np.array([-15.0, 0.3, 0.02]), np.array([0.01, -0.01, 0.0])
    clean = _observe(rig, p, rpy, np.random.default_rng(3), sigma=0.0)
    A, sigma = 0.6, 0.05
    rng = np.random.default_rng(11)
    cam = rig.left

    def v_bearing(f):  # y / z of the centre in the left camera, and its variance
        R = cam.R_body_from_cam
        x = R.T @ (f.p_marker_body_m - cam.t_body_cam_m)
        g = np.array([0.0, 1.0 / x[2], -x[1] / x[2] ** 2])
        return x[1] / x[2], g @ (R.T @ f.cov_body_m2 @ R) @ g

    makers = {a: FixMaker(rig, FixSettings.defaults(**WHITE, corner_sigma_px=sigma, corner_noise="fixed",
                                                    max_reproj_px=5.0, pixel_locking=a)) for a in (0.0, A)}
    pairs0 = list(zip(clean["left"], clean["right"], strict=True))
    truth = [v_bearing(f)[0] for f in makers[A].stereo_fixes(pairs0, 0.0, None)]
    z2 = {a: [] for a in makers}
    for _ in range(300):
        pairs = []
        for ol, orr in pairs0:
            rho = A * np.cos(2 * np.pi * (ol.corners_px - orr.corners_px))  # 4 x 2, per coordinate
            e1, e2 = rng.normal(0.0, sigma, (2, 4, 2))
            eR = rho * e1 + np.sqrt(1.0 - rho ** 2) * e2  # correlated rho with e1, same sigma
            pairs.append((replace(ol, corners_px=ol.corners_px + e1),
                          replace(orr, corners_px=orr.corners_px + eR)))
        for a, fm in makers.items():
            for f, t in zip(fm.stereo_fixes(pairs, 0.0, None), truth, strict=True):
                b, var = v_bearing(f)
                z2[a].append((b - t) ** 2 / var)
    assert 0.8 < np.mean(z2[A]) < 1.2  # 0.99
    assert np.mean(z2[0.0]) > 1.25  # 1.40


def test_the_epipolar_chi_square_takes_the_images_correlation_along_the_line_normal(rig):
    """Correlated errors (rho in u and v alike, so along any normal) leave the distance from
    the epipolar line a variance sigma_L^2 + sigma_R^2 - 2 rho sigma_L sigma_R: with equal
    sigmas and rho = 0.5 the chi-square is twice the independent one (hand formula)."""
    fm = FixMaker(rig, FixSettings.defaults(**WHITE))
    obs = _observe(rig, np.array([-6.0, 0.3, 0.02]), np.zeros(3), np.random.default_rng(5), sigma=0.3)
    pl = np.stack([o.corners_px for o in obs["left"]])
    pr = np.stack([o.corners_px for o in obs["right"]])
    sig = np.full((len(pl), 2), 0.3)
    independent = fm._epipolar_chi2(pl, pr, sig)
    correlated = fm._epipolar_chi2(pl, pr, sig, np.full((pl.shape[0] * 4, 2), 0.5))
    assert independent.min() > 0.0
    np.testing.assert_allclose(correlated, 2.0 * independent, rtol=1e-12)
