"""Mono fixes: one camera's MarkerObservations -> ``mono_left`` / ``mono_right`` Fixes.

IPPE (``SOLVEPNP_IPPE_SQUARE``, both solutions kept) per camera per marker. The
measurement is the marker centre in the body frame, with the Gauss-Newton covariance of
the PnP translation (long along the line of sight). The PnP rotation is poor at range
(BRIEF), so it only gives an informational yaw with a large variance (not fused: the
IPPE two-fold ambiguity). Which of the two poses a fix keeps is decided against the
frame's multi pose, its stereo pose or the other camera (:meth:`MonoFixes._disambiguate`),
never by the lower reprojection error alone.

Records: in, MarkerObservations of one camera (distorted corner pixels; their corner
sigma and correlation from the FixMaker); out, Fix records of method ``mono_<camera>``
(``p_marker_body_m`` / ``cov_body_m2``, the yaw with its variance, ``p_ned_m`` through an
attitude), after disambiguation flagged ``ippe`` (``multi``, ``stereo``, ``other_camera``,
``unique``, ``ambiguous``) and, when the other pose was taken, ``ippe_flipped``.

Who may touch this: vispos.fixes.maker.FixMaker (a mixin of it, as vispos/fixes/frame.py
and vispos/fixes/learning.py are: it reads ``self.rig``, ``self.s``, ``self.stats``, the
frame's corner sigmas ``self._sigma`` and correlations ``self._correlation``, fills the
frame's IPPE poses ``self._ippe``, reads the frame's stereo rotations ``self._stereo_R``
(vispos/fixes/stereo.py) and fills ``p_ned_m`` with ``self._with_ned``); the PnP
covariance algebra is in vispos/fixes/solver.py. Others call ``mono_fix`` /
``mono_fixes`` / ``marker_pose_in_camera`` on a FixMaker.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vispos.fixes.frame import _key, flagged
from vispos.fixes.solver import gn_covariance_many, ippe_yaw_variance, sandwich_each
from vispos.geometry import CameraGeometry, marker_corners_local, ned_from_body_rpy, wrap_angle
from vispos.records import Fix, MarkerObservation


class MonoFixes:
    """The mono fixes of a FixMaker and the choice between their two IPPE poses."""

    # -- IPPE ambiguity -------------------------------------------------------------
    def _disambiguate(self, f: Fix, multis: list[Fix], stereos: list[Fix],
                      monos_all: list[Fix], multi_refs: list | None = None) -> Fix:
        """Pick the IPPE solution that agrees with the multi pose, the stereo pose or the
        other camera; never by the lower reprojection error alone (BRIEF: heading flips)."""
        sols = self._ippe.get(_key(f))
        if sols is None:
            return f
        cam, o, R_sols, pnp = sols
        if len(R_sols) < 2:
            return flagged(f, ippe="unique")
        ref, how = None, None
        # a reference decides only where it tells the two solutions apart well beyond its own
        # uncertainty (a stereo orientation at 10 m is too poor to pick a flip)
        if multi_refs is None:
            multi_refs = [(m.t_s, ned_from_body_rpy(*m.rpy_rad),
                           float(np.sqrt(np.linalg.eigvalsh(m.cov_pose[3:, 3:]).max())))
                          for m in multis]
        refs = [(R_m, sigma_m, "multi") for t_m, R_m, sigma_m in multi_refs if abs(t_m - f.t_s) < 1e-9]
        refs += [(self._stereo_R[_key(s_)], float(np.sqrt(s_.yaw_var_rad2)), "stereo") for s_ in stereos
                 if s_.marker_id == f.marker_id and _key(s_) in self._stereo_R
                 and abs(s_.t_s - f.t_s) < 1e-9]
        for R_ref, sigma_ref, name in refs:
            a0, a1 = _angle(R_sols[0], R_ref), _angle(R_sols[1], R_ref)
            if abs(a0 - a1) > 3.0 * sigma_ref + np.deg2rad(1.0):
                ref, how = R_ref, name
                break
        if ref is None:
            other = [g for g in monos_all if g is not f and g.marker_id == f.marker_id
                     and abs(g.t_s - f.t_s) < 1e-9 and _key(g) in self._ippe]
            if other:
                R_other = self._ippe[_key(other[0])][2]
                # the solution pair that agrees best picks this camera's solution
                angs = [[_angle(Ra, Rb) for Rb in R_other] for Ra in R_sols]
                k = int(np.argmin([min(a) for a in angs]))
                best, second = sorted(min(a) for a in angs)[:2]
                if second > 2.0 * best + np.deg2rad(2.0):
                    how, ref = "other_camera", R_sols[k]
        if ref is None:
            spread = _angle(R_sols[0], R_sols[1])
            return flagged(f, ippe="ambiguous" if spread > np.deg2rad(5.0) else "unique")
        k = int(np.argmin([_angle(R, ref) for R in R_sols]))
        if k == 0:
            return flagged(f, ippe=how)
        g = self._mono_from_solution(cam, o, pnp, f.frame_index, 1)
        if g is None:
            return flagged(f, ippe="ambiguous")
        g = flagged(g, **{k_: v for k_, v in f.extra.items() if k_ not in g.extra}, ippe=how,
                     ippe_flipped=True)
        if multis:
            g = self._with_ned(g, ned_from_body_rpy(*multis[0].rpy_rad), float(multis[0].cov_pose[5, 5]))
        return g

    # -- mono -------------------------------------------------------------------
    def mono_fix(self, cam: CameraGeometry, o: MarkerObservation,
                 frame_index: int | None, solution: int = 0) -> Fix | None:
        """IPPE fix of one observation; ``solution`` picks which of the two poses (0: the
        lower reprojection error). A large reprojection error is left to the checks."""
        return self.mono_fixes(cam, [o], frame_index, solution)[0]

    def mono_fixes(self, cam: CameraGeometry, obs: list[MarkerObservation],
                   frame_index: int | None, solution: int = 0) -> list[Fix | None]:
        """:meth:`mono_fix` of several observations of one camera, their covariances in one
        stacked pass (the same numbers as one at a time, to rounding)."""
        items = []
        for o in obs:
            pnp = self._ippe_solve(cam, o)
            if pnp is None:
                self.stats.dropped_degenerate += 1
            items.append(None if pnp is None else (o, pnp, solution))
        done = iter(self._monos_from_solutions(cam, [i for i in items if i is not None], frame_index))
        return [None if i is None else next(done) for i in items]

    def marker_pose_in_camera(self, cam: CameraGeometry, o: MarkerObservation,
                              solution: int = 0) -> tuple[np.ndarray, np.ndarray] | None:
        """(rvec, tvec m) of the marker in the camera frame (OpenCV axes) as the mono fix
        of ``solution`` solves it (0: the lower reprojection error), or None; for drawing."""
        pnp = self._ippe_solve(cam, o)
        if pnp is None:
            return None
        k = min(solution, len(pnp.rvecs) - 1)
        return pnp.rvecs[k], pnp.tvecs[k]

    def _ippe_solve(self, cam: CameraGeometry, o: MarkerObservation) -> _Ippe | None:
        """Both IPPE poses of one observation with their body attitudes, or None."""
        m = self.rig.markers[o.marker_id]
        obj = marker_corners_local(m.size_m)
        img = o.corners_px.reshape(-1, 1, 2).astype(np.float64)
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(
            obj, img, cam.K, cam.D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if n == 0:
            return None
        rvecs = [rv.ravel() for rv in rvecs[:n]]
        # R_ned_from_body = R_ned_from_marker R_cam_from_marker^T R_body_from_cam^T, and
        # d R_cam_from_marker / d rvec (3 x 9, row-major) for the yaw variance
        rod = [cv2.Rodrigues(rv) for rv in rvecs]
        R_nb = [m.R_ned_from_marker @ R_cm.T @ cam.R_body_from_cam.T for R_cm, _ in rod]
        return _Ippe(obj, rvecs, [tv.ravel() for tv in tvecs[:n]],
                     [float(e) for e in np.asarray(errs).ravel()[:n]], R_nb, [J for _, J in rod])

    def _mono_from_solution(self, cam: CameraGeometry, o: MarkerObservation, pnp: _Ippe,
                            frame_index: int | None, solution: int) -> Fix | None:
        return self._monos_from_solutions(cam, [(o, pnp, solution)], frame_index)[0]

    def _monos_from_solutions(self, cam: CameraGeometry, items: list[tuple[MarkerObservation, _Ippe, int]],
                              frame_index: int | None) -> list[Fix | None]:
        """The mono fixes of (observation, its IPPE poses, which solution) of one camera: the
        Gauss-Newton covariances of all their PnP solves, with the corners' correlations,
        stacked (solver.gn_covariance_many, sandwich_each); None for a degenerate one."""
        out: list[Fix | None] = [None] * len(items)
        live, J6 = [], []
        for k, (_, pnp, solution) in enumerate(items):
            solution = min(solution, len(pnp.rvecs) - 1)
            tvec, reproj = pnp.tvecs[solution], pnp.errs[solution]
            if not math.isfinite(reproj) or tvec[2] <= 0:
                self.stats.dropped_degenerate += 1
                continue
            if reproj > self.s.max_reproj_px:
                self.stats.dropped_reproj += 1  # kept, and failed by the reproj check
            J6.append(cv2.projectPoints(pnp.obj, pnp.rvecs[solution], tvec, cam.K, cam.D)[1][:, :6])
            live.append((k, solution))
        if not live:
            return out
        J6 = np.stack(J6)
        sig = np.array([self._sigma_mono(items[k][0]) for k, _ in live])
        cov6, ok = gn_covariance_many(J6, sig)
        if self.s.corner_end_correlation != 0.0 and ok.any():
            S = self._correlation([items[k][0] for (k, _), good in zip(live, ok, strict=True) if good])
            cov6[ok] = sandwich_each(cov6[ok], J6[ok], S, 1.0 / sig[ok])
        self.stats.dropped_degenerate += int(len(live) - ok.sum())
        R_bc = cam.R_body_from_cam
        cov_body = R_bc @ cov6[:, 3:, 3:] @ R_bc.T
        for j, (k, solution) in enumerate(live):
            if ok[j]:
                o, pnp, _ = items[k]
                out[k] = self._mono(cam, o, pnp, solution, cov6[j], cov_body[j], float(sig[j]),
                                    frame_index)
        return out

    def _mono(self, cam: CameraGeometry, o: MarkerObservation, pnp: _Ippe, solution: int,
              cov6: np.ndarray, cov_body: np.ndarray, sigma: float, frame_index: int | None) -> Fix:
        """The mono fix of one IPPE solution from its 6x6 (rvec, tvec m) covariance and the
        3x3 body-frame one of its translation (m^2); ``sigma``: its corner sigma (px)."""
        m = self.rig.markers[o.marker_id]
        n = len(pnp.rvecs)
        tvec, reproj = pnp.tvecs[solution], pnp.errs[solution]
        p_body = cam.body_from_cam(tvec)
        R_nb = pnp.R_nb[solution]
        yaw = _yaw(R_nb)
        # yaw variance through d yaw / d rvec: yaw = atan2(R_nb[1, 0], R_nb[0, 0]) with
        # R_nb[r, 0] = R_body_from_cam[0] . R_cam_from_marker R_ned_from_marker[r]
        r00, r10 = R_nb[0, 0], R_nb[1, 0]
        A = m.R_ned_from_marker
        w = np.outer(cam.R_body_from_cam[0], r00 * A[1] - r10 * A[0]).ravel()
        jy = (pnp.dR_cm[solution] @ w) / (r00 * r00 + r10 * r10)
        yaw_var = float(jy @ cov6[:3, :3] @ jy)
        extra = {"camera": cam.name, "corners_px": o.corners_px.round(3).tolist(),
                 "corner_sigma_px": sigma}
        if n > 1:
            alt = 1 - solution
            extra["ippe_alt_yaw_rad"] = _yaw(pnp.R_nb[alt])
            extra["ippe_alt_reproj_px"] = pnp.errs[alt]
            yaw_var = ippe_yaw_variance(yaw_var, wrap_angle(extra["ippe_alt_yaw_rad"] - yaw),
                                        reproj, pnp.errs[alt], sigma)
        f = Fix(t_s=o.t_s, marker_id=o.marker_id, method=f"mono_{cam.name}",
                p_marker_body_m=p_body, cov_body_m2=cov_body, p_ned_m=None, cov_ned_m2=None,
                yaw_rad=yaw, yaw_var_rad2=yaw_var, range_m=float(np.linalg.norm(tvec)),
                reproj_px=reproj, frame_index=frame_index, extra=extra)
        f = self._with_ned(f, R_nb, yaw_var)
        self._ippe[_key(f)] = (cam, o, pnp.R_nb, pnp)
        return f


@dataclass(frozen=True, slots=True)
class _Ippe:
    """The IPPE poses of one observation: marker corners (4x3, marker frame, m), per
    solution its rotation vector and translation (camera frame), RMS reprojection
    error (px), body attitude R_ned_from_body and d R_cam_from_marker / d rvec (3x9)."""

    obj: np.ndarray
    rvecs: list[np.ndarray]
    tvecs: list[np.ndarray]
    errs: list[float]
    R_nb: list[np.ndarray]
    dR_cm: list[np.ndarray]


def _yaw(R_nb: np.ndarray) -> float:
    """Yaw (rad) of R_ned_from_body, as rpy_from_ned_from_body gives it."""
    return float(np.arctan2(R_nb[1, 0], R_nb[0, 0]))


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (rad) of the rotation between two rotation matrices."""
    c = (float(np.vdot(Ra, Rb)) - 1.0) / 2.0  # trace(Ra^T Rb)
    return math.acos(min(1.0, max(-1.0, c)))
