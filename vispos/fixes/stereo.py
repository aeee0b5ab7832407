"""Stereo fixes: a marker's (left, right) MarkerObservation pair -> a ``stereo`` Fix.

Undistorted corners triangulated (left and right paired by capture time, skew limited),
the known square fitted rigidly to the four 3-D corners; centre and orientation out.
Covariance from the triangulation Jacobian of every corner; the yaw's variance is the
rigid fit's (:func:`vispos.fixes.solver.rigid_rotation_cov`: about sz^2 / side^2 for
corners of depth noise sz; with each image's corners correlated as the edge fit makes
them, :func:`vispos.fixes.solver.rigid_rotation_cov_correlated`), and the filter fuses
that yaw (``filter.fuse_marker_yaw``). Each fix carries the epipolar chi-square of its
corners (:meth:`StereoFixes._epipolar_chi2`) for the ``epipolar`` check.

Records: in, pairs of MarkerObservations of one marker in the left and right image of
one frame (distorted corner pixels; their corner sigmas and correlations from the
FixMaker) and the pair's skew (s); out, Fix records of method ``stereo``
(``p_marker_body_m`` / ``cov_body_m2``, yaw with its variance, ``p_ned_m`` through the
fitted attitude, ``extra``: both images' corners, ``corner_sigma_px``, ``side_m`` /
``side_sigma_m`` for the ``size`` check, ``epipolar_chi2``).

Who may touch this: vispos.fixes.maker.FixMaker (a mixin of it, as vispos/fixes/frame.py
and vispos/fixes/learning.py are: it reads ``self.rig``, ``self.s``, ``self.stats``,
``self._params``, the frame's corner sigmas ``self._sigma`` and correlations
``self._correlation``, fills the frame's stereo rotations ``self._stereo_R`` (the mono
fixes' disambiguation reads them, vispos/fixes/mono.py) and ``p_ned_m`` with
``self._with_ned``); the rigid fit's covariance is in vispos/fixes/solver.py, the
triangulation in vispos/geometry.py. Others call ``stereo_fix`` / ``stereo_fixes`` on a
FixMaker.
"""

from __future__ import annotations

import cv2
import numpy as np

from vispos.fixes.checks import square_sides
from vispos.fixes.frame import _key
from vispos.fixes.solver import euler_rate_matrix, rigid_rotation_cov, rigid_rotation_cov_correlated
from vispos.geometry import (
    marker_corners_local,
    rigid_fits,
    rpy_from_ned_from_body,
    triangulate_normalized_jacobian,
    undistort_jacobian,
    undistort_normalized,
)
from vispos.records import Fix, MarkerObservation


class StereoFixes:
    """The stereo fixes of a FixMaker: triangulation, the rigid square fit, the epipolar
    test."""

    # -- stereo -----------------------------------------------------------------
    def stereo_fix(self, ol: MarkerObservation, orr: MarkerObservation, skew_s: float,
                   frame_index: int | None) -> Fix | None:
        """Stereo fix of one marker seen in both images (see :meth:`stereo_fixes`)."""
        return self.stereo_fixes([(ol, orr)], skew_s, frame_index)[0]

    def stereo_fixes(self, pairs: list[tuple[MarkerObservation, MarkerObservation]],
                     skew_s: float, frame_index: int | None) -> list[Fix | None]:
        """Stereo fixes of (left, right) observation pairs of one marker each, in one pass:
        every corner of every pair undistorted, triangulated and differentiated at once.
        None for a pair whose triangulation is degenerate."""
        if not pairs:
            return []
        rig = self.rig
        L, R = rig.left, rig.right
        pl = np.concatenate([ol.corners_px for ol, _ in pairs]).astype(np.float64)
        pr = np.concatenate([orr.corners_px for _, orr in pairs]).astype(np.float64)
        X_all, Jc_all = self._triangulate_with_jacobian(pl, pr)
        X4 = X_all.reshape(-1, 4, 3)
        ok = np.isfinite(X4).all(axis=(1, 2)) & (X4[:, :, 2] > 0).all(axis=1)
        out: list[Fix | None] = [None] * len(pairs)
        self.stats.dropped_degenerate += int(len(pairs) - ok.sum())
        if not ok.any():
            return out
        sel = np.flatnonzero(ok)
        if len(sel) < len(pairs):
            X4 = X4[sel]
            Jc_all = Jc_all.reshape(-1, 4, 3, 4)[sel].reshape(-1, 3, 4)
            pl = pl.reshape(-1, 4, 2)[sel].reshape(-1, 2)
            pr = pr.reshape(-1, 4, 2)[sel].reshape(-1, 2)
        kept = [pairs[k] for k in sel]
        markers = [rig.markers[ol.marker_id] for ol, _ in kept]
        # corner covariances from the triangulation Jacobian (d X_i / d [ul vl ur vr]_i)
        sig = np.array([(self._sigma(ol), self._sigma(orr)) for ol, orr in kept])
        Jc_all[:, :, :2] *= np.repeat(sig[:, 0], 4)[:, None, None]
        Jc_all[:, :, 2:] *= np.repeat(sig[:, 1], 4)[:, None, None]
        cov4 = Jc_all @ Jc_all.transpose(0, 2, 1)
        # one corner's errors in the two images correlate where they fall alike on the pixel
        # grid (FixSettings.phase_correlation; None: independent cameras)
        rho = self.s.phase_correlation(pl, pr) if self.s.pixel_locking > 0.0 else None
        if rho is not None:
            x = (Jc_all[:, :, :2] * rho[:, None, :]) @ Jc_all[:, :, 2:].transpose(0, 2, 1)
            cov4 += x + x.transpose(0, 2, 1)
        cov4 = cov4.reshape(-1, 4, 3, 3)
        # the known square fitted rigidly to the four corners; its reprojection
        obj = np.stack([marker_corners_local(m.size_m) for m in markers])
        R_lm, t_lm = rigid_fits(obj, X4)
        model = (obj @ R_lm.transpose(0, 2, 1) + t_lm[:, None]).reshape(-1, 3)
        e2 = (np.sum((_project(model, L.K, L.D) - pl) ** 2, axis=1)
              + np.sum((_project(model @ rig.R_right_from_left.T + rig.T_right_from_left_m,
                                 R.K, R.D) - pr) ** 2, axis=1))
        reproj = np.sqrt(e2.reshape(-1, 4).sum(axis=1) / 8.0)
        self.stats.dropped_reproj += int((reproj > self.s.max_reproj_px).sum())  # kept, and failed by the reproj check
        centre = X4.mean(axis=1)
        c_end = self.s.corner_end_correlation
        if c_end != 0.0:
            # the centre through every corner's pixels, with the corners' correlations in
            # each image (d centre / d the 8 pixel coordinates of one image is 3 x 8)
            Jq = Jc_all.reshape(-1, 4, 3, 4)
            GL = Jq[:, :, :, :2].transpose(0, 2, 1, 3).reshape(-1, 3, 8)
            GR = Jq[:, :, :, 2:].transpose(0, 2, 1, 3).reshape(-1, 3, 8)
            SL = self._correlation([ol for ol, _ in kept])
            SR = self._correlation([orr for _, orr in kept])
            cov_centre = GL @ SL @ GL.transpose(0, 2, 1) + GR @ SR @ GR.transpose(0, 2, 1)
            C_lr = None if rho is None else rho.reshape(-1, 8)
            if C_lr is not None:
                x = (GL * C_lr[:, None, :]) @ GR.transpose(0, 2, 1)
                cov_centre += x + x.transpose(0, 2, 1)
            cov_centre /= 16.0
        else:
            cov_centre = cov4.sum(axis=1) / 16.0
        R_bc = L.R_body_from_cam
        p_body = centre @ R_bc.T + L.t_body_cam_m
        cov_body = R_bc @ cov_centre @ R_bc.T
        R_nb = np.stack([m.R_ned_from_marker for m in markers]) @ R_lm.transpose(0, 2, 1) @ R_bc.T
        yaw = np.arctan2(R_nb[:, 1, 0], R_nb[:, 0, 0])
        if c_end != 0.0:
            cov_w = rigid_rotation_cov_correlated(model.reshape(-1, 4, 3), Jq, SL, SR, C_lr)
        else:
            cov_w = rigid_rotation_cov(model.reshape(-1, 4, 3), cov4)
        side_m, side_sigma_m = square_sides(X4, cov4)
        epi_chi2 = self._epipolar_chi2(pl.reshape(-1, 4, 2), pr.reshape(-1, 4, 2), sig, rho)
        rng_m = np.linalg.norm(centre, axis=1)
        # the body yaw from the square's orientation: R_ned<-body is perturbed by
        # exp(-[R_bc w]x) on the right, so d yaw = -(E R_bc w)[yaw] (E: euler_rate_matrix)
        yaw_var = np.empty(len(sel))
        for j in range(len(sel)):
            rpy = rpy_from_ned_from_body(R_nb[j])
            g = euler_rate_matrix(rpy[0], rpy[1])[2] @ R_bc
            yaw_var[j] = g @ cov_w[j] @ g
        for j, k in enumerate(sel):
            ol, orr = kept[j]
            extra = {"corners_left_px": ol.corners_px.round(3).tolist(),
                     "corners_right_px": orr.corners_px.round(3).tolist(),
                     "corner_sigma_px": [float(sig[j, 0]), float(sig[j, 1])],
                     "side_m": float(side_m[j]), "side_sigma_m": float(side_sigma_m[j]),
                     "epipolar_chi2": float(epi_chi2[j])}
            f = Fix(t_s=ol.t_s, marker_id=ol.marker_id, method="stereo", p_marker_body_m=p_body[j].copy(),
                    cov_body_m2=cov_body[j].copy(), p_ned_m=None, cov_ned_m2=None,
                    yaw_rad=float(yaw[j]), yaw_var_rad2=float(yaw_var[j]), range_m=float(rng_m[j]),
                    reproj_px=float(reproj[j]), frame_index=frame_index, skew_s=skew_s, extra=extra)
            f = self._with_ned(f, R_nb[j], float(yaw_var[j]))
            self._stereo_R[_key(f)] = R_nb[j]
            out[k] = f
        return out

    def _epipolar_chi2(self, pl: np.ndarray, pr: np.ndarray, sig: np.ndarray,
                       rho: np.ndarray | None = None) -> np.ndarray:
        """K pairs' sum over their 4 corners of (distance of the right corner from the left
        corner's epipolar line, px, over its sigma)^2: chi-square on 4 dof when both images
        are of one instant and the calibration holds (the consistency check ``epipolar``).
        ``pl``, ``pr``: K x 4 x 2 distorted pixels; ``sig``: K x 2 corner sigmas (px); ``rho``
        (4K x 2 or None): the two images' error correlation per corner and coordinate
        (FixSettings.phase_correlation), taken along the epipolar line's normal: the
        variance is ``sigma_L^2 + sigma_R^2 - 2 rho sigma_L sigma_R``. The distance is
        measured in the right camera's undistorted normalised image, times its vertical
        focal length."""
        L, R = self.rig.left, self.rig.right
        xl = undistort_normalized(pl.reshape(-1, 2), L.K, L.D)
        xr = undistort_normalized(pr.reshape(-1, 2), R.K, R.D)
        T = self.rig.T_right_from_left_m
        E = np.array([[0.0, -T[2], T[1]], [T[2], 0.0, -T[0]], [-T[1], T[0], 0.0]]) @ self.rig.R_right_from_left
        lines = np.column_stack([xl, np.ones(len(xl))]) @ E.T
        nrm = np.linalg.norm(lines[:, :2], axis=1)
        d = np.sum(np.column_stack([xr, np.ones(len(xr))]) * lines, axis=1) / nrm * R.K[1, 1]
        sl, sr = np.repeat(sig[:, 0], 4), np.repeat(sig[:, 1], 4)
        var = sl ** 2 + sr ** 2
        if rho is not None:
            n2 = (lines[:, :2] / nrm[:, None]) ** 2  # the normal's share of u and of v
            var = var - 2.0 * (n2 * rho).sum(axis=1) * sl * sr
        return (d ** 2 / var).reshape(-1, 4).sum(axis=1)

    def _triangulate(self, pl: np.ndarray, pr: np.ndarray) -> np.ndarray:
        """Left-camera points (Nx3, m) of N distorted pixel pairs (left, right)."""
        return self._triangulate_with_jacobian(pl, pr, jacobian=False)[0]

    def _triangulate_with_jacobian(self, pl: np.ndarray, pr: np.ndarray, jacobian: bool = True
                                   ) -> tuple[np.ndarray, np.ndarray | None]:
        """Left-camera points (Nx3, m) of N distorted pixel pairs and, with ``jacobian``,
        d X / d (u_left, v_left, u_right, v_right) (N x 3 x 4, m/px): the DLT's exact
        Jacobian through the inverse of each camera's distortion (implicit function
        theorem on the forward projection, see geometry.undistort_jacobian)."""
        L, R = self.rig.left, self.rig.right
        xl = undistort_normalized(pl, L.K, L.D)
        xr = undistort_normalized(pr, R.K, R.D)
        X, Jn = triangulate_normalized_jacobian(xl, xr, self.rig.R_right_from_left,
                                                self.rig.T_right_from_left_m, jacobian)
        if not jacobian:
            return X, None
        J = np.empty((len(X), 3, 4))
        J[:, :, :2] = Jn[:, :, :2] @ undistort_jacobian(xl, None, None, self._params["left"])
        J[:, :, 2:] = Jn[:, :, 2:] @ undistort_jacobian(xr, None, None, self._params["right"])
        return X, J


def _project(p_cam: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    img, _ = cv2.projectPoints(np.ascontiguousarray(p_cam.reshape(-1, 1, 3)), np.zeros(3),
                               np.zeros(3), K, D)
    return img.reshape(-1, 2)
