"""The fixes' batched and cached paths (issue 26, round 2) against their one-at-a-time
definitions: the same numbers, to rounding."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_fixes import (
    SIGMA,  # the corner noise the observations are drawn with (px)
    _observe,  # every mapped marker's noisy corners from a pose
)

from vispos.config import builtin_config_path, load_config
from vispos.fixes.maker import FixMaker, FixSettings
from vispos.fixes.solver import (
    MULTI_NEIGHBOURHOOD_MIN_RAD,
    PoseProblem,
    arc_position_cov,
    euler_rate_matrix,
    levenberg_marquardt,
    multi_covariance,
    pose_cov,
    rotation_from_vector,
)
from vispos.geometry import Rig
from vispos.records import MarkerObservation


@pytest.fixture(scope="module")
def rig():
    return Rig.from_config(load_config(builtin_config_path("thesis")))


def _multi_covariance_one_at_a_time(problem, x, J, S):
    """multi_covariance as it was written before the sigma points were stacked: one
    evaluate, pose_jacobian and pose_cov per sigma point."""
    cov = pose_cov(J, S)
    R, q = problem.local_from_pose(x)
    Ei = np.linalg.inv(euler_rate_matrix(x[3], x[4]))
    Cw = Ei @ cov[3:, 3:] @ Ei.T
    lam, V = np.linalg.eigh(0.5 * (Cw + Cw.T))
    covs = []
    for k in range(3):
        if 3.0 * lam[k] < MULTI_NEIGHBOURHOOD_MIN_RAD ** 2:
            covs += [cov, cov]
            continue
        for sgn in (1.0, -1.0):
            Rk = R @ rotation_from_vector(sgn * math.sqrt(3.0 * max(lam[k], 0.0)) * V[:, k])
            _, Jl, _ = problem.evaluate(Rk, q)
            covs.append(pose_cov(problem.pose_jacobian(Jl, Rk, q), S))
    cov = np.mean(covs, axis=0)
    Cw = Ei @ cov[3:, 3:] @ Ei.T
    cov[:3, :3] += arc_position_cov(R, q, 0.5 * (Cw + Cw.T))
    return 0.5 * (cov + cov.T)


@pytest.mark.parametrize("north", [-4.0, -11.0])
@pytest.mark.parametrize("correlated", [False, True])
def test_the_multi_covariances_stacked_sigma_points_give_the_one_at_a_time_result(rig, north, correlated):
    """multi_covariance evaluates its six sigma points in one stacked pass
    (PoseProblem.local_jacobians, pose_jacobians, pose_cov_many): the covariance is the one
    of a pass per point, with and without the corners' correlation blocks, near and far
    (at 11 m every axis turns far enough to be evaluated)."""
    from vispos.fixes.noise import corner_structure

    rng = np.random.default_rng(5)
    p, rpy = np.array([north, 0.4, 0.05]), np.array([0.03, -0.02, 0.1])
    obs = _observe(rig, p, rpy, rng)
    parts = [(cam, np.concatenate([rig.markers[o.marker_id].corners_ned_m for o in obs[cam.name]]),
              np.concatenate([o.corners_px for o in obs[cam.name]]),
              np.full(4 * len(obs[cam.name]), SIGMA)) for cam in rig.cameras]
    problem = PoseProblem(parts)
    x, J, _ = levenberg_marquardt(problem, np.concatenate([p, rpy]))
    S = None
    if correlated:
        S = corner_structure(np.stack([o.corners_px for c in ("left", "right") for o in obs[c]]), -0.4)
    got = multi_covariance(problem, x, J, S)
    want = _multi_covariance_one_at_a_time(problem, x, J, S)
    np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-300)
    # the stacked local Jacobians are evaluate's, point by point
    R, q = problem.local_from_pose(x)
    Rs = [R @ rotation_from_vector(np.array([0.01, -0.02, 0.005]) * s) for s in (1.0, -1.0, 3.0)]
    stacked = problem.local_jacobians(Rs, q)
    for Rk, Jk in zip(Rs, stacked, strict=True):
        np.testing.assert_allclose(Jk, problem.evaluate(Rk, q)[1], rtol=1e-12, atol=1e-300)


def test_an_observations_corner_sigma_is_computed_once_a_frame(rig, monkeypatch):
    """FixMaker keeps each observation's corner sigma for the frame (its mono, stereo and
    multi fixes, its correlation and the residual learning read it): sigma_px runs once per
    observation a frame, every fix carries the value sigma_px gives, and the next frame
    computes its own (the cache is the frame's only)."""
    s = FixSettings.defaults()
    fm = FixMaker(rig, s)
    rng = np.random.default_rng(8)
    calls, given = [], {}
    orig = FixSettings.sigma_px

    def counted(self, o):
        calls.append(id(o))
        given[(o.camera, o.marker_id)] = orig(self, o)
        return given[(o.camera, o.marker_id)]

    monkeypatch.setattr(FixSettings, "sigma_px", counted)
    for frame in range(2):
        calls.clear()
        obs = _observe(rig, np.array([-6.0, 0.3, 0.02]), np.array([0.02, -0.015, 0.05]), rng,
                       edge_noise_px=0.03, edge_contrast=150.0, edge_blur_px=3.5, edge_window_px=3.0)
        # the FixMaker replaces the observations (learned noise) before its fixes use them
        fixes = fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0, frame)
        assert len(calls) == len(set(calls)) == len(obs["left"]) + len(obs["right"])
        assert fm._sig is None
        monos = [f for f in fixes if f.method.startswith("mono")]
        assert len(monos) == len(calls)
        for f in monos:
            assert f.extra["corner_sigma_px"] == given[(f.extra["camera"], f.marker_id)]


def test_stacked_mono_fixes_are_the_one_at_a_time_ones(rig):
    """FixMaker.mono_fixes solves the covariances of all of a camera's observations in one
    stacked pass: each fix's body covariance is sigma^2 (J^T J)^-1 of its own PnP Jacobian
    (cv2.projectPoints) through its corners' correlation, as solved alone; a degenerate
    observation in the batch (all four corners on one point) gives None and leaves the
    others as they are."""
    import cv2

    from vispos.fixes.solver import gn_covariance, sandwich

    fm = FixMaker(rig, FixSettings.defaults())
    assert fm.s.corner_end_correlation != 0.0
    rng = np.random.default_rng(3)
    obs = _observe(rig, np.array([-7.0, 0.2, 0.02]), np.array([0.02, -0.015, 0.05]), rng,
                   edge_noise_px=0.04, edge_contrast=150.0)
    cam = rig.left
    good = obs["left"]
    bad = MarkerObservation(0.0, "left", good[0].marker_id, np.tile(good[0].corners_px[:1], (4, 1)),
                            edge_noise_px=0.04, edge_contrast=150.0)
    batch = fm.mono_fixes(cam, [good[0], bad] + good[1:], 3)
    assert batch[1] is None and all(f is not None for k, f in enumerate(batch) if k != 1)
    for o, f in zip(good, [batch[0]] + batch[2:], strict=True):
        alone = fm.mono_fix(cam, o, 3)
        pnp = fm._ippe_solve(cam, o)
        J = cv2.projectPoints(pnp.obj, pnp.rvecs[0], pnp.tvecs[0], cam.K, cam.D)[1][:, :6]
        sigma = fm.s.sigma_px(o)
        cov = sandwich(gn_covariance(J, sigma), J, fm.s.corner_correlation([o])[0], 1.0 / sigma)
        want = cam.R_body_from_cam @ cov[3:, 3:] @ cam.R_body_from_cam.T
        for g in (f, alone):
            np.testing.assert_allclose(g.cov_body_m2, want, rtol=1e-10, atol=1e-300)
            np.testing.assert_array_equal(g.p_marker_body_m, alone.p_marker_body_m)
        assert f.yaw_var_rad2 == pytest.approx(alone.yaw_var_rad2, rel=1e-10)
        np.testing.assert_allclose(f.cov_ned_m2, alone.cov_ned_m2, rtol=1e-10, atol=1e-300)
