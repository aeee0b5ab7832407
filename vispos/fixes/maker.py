"""Raw fixes: MarkerObservations of one frame -> mono, stereo and multi Fixes.

Why ~780 lines: one FixMaker makes every fix of a frame, sharing the frame's IPPE
solutions, stereo rotations, corner sigmas and correlations between the mono, stereo and
multi fixes; the noise model (noise.py), what it learns of the noise (learning.py), the
frame's checks and duplicate-id resolution (frame.py) and the solver with the covariance
shaping (solver.py) are split out.

Every fix carries a covariance propagated from the corner noise (1-sigma per
pixel coordinate) through the solve, so near and far, stereo and mono are
weighed correctly. The corner noise of each observation is, with
``corner_noise = "adaptive"`` (default, needs ``edge_fit`` corners),
``edge_noise_scale`` times the edge-fit's own noise estimate, floored at
``corner_sigma_min_px``: it follows image quality (sensor noise, blur, JPEG);
``FixSettings.sigma_px`` (vispos/fixes/noise.py) has the model (border contrast, motion blur).
Otherwise it is the configured ``corner_sigma_px``. The pose solver and the covariance
algebra are in vispos/fixes/solver.py; this module orchestrates a frame and makes each fix.

* ``mono_left`` / ``mono_right``: IPPE (``SOLVEPNP_IPPE_SQUARE``, both
  solutions kept) per camera per marker. The measurement is the marker centre
  in the body frame, with the Gauss-Newton covariance of the PnP translation
  (long along the line of sight). The PnP rotation is poor at range (BRIEF), so
  it only gives an informational yaw with a large variance (not fused: the
  IPPE two-fold ambiguity).
* ``stereo``: undistorted corners triangulated (left and right paired by
  capture time, skew limited), the known square fitted rigidly to the four 3-D
  corners; centre and orientation out. Covariance from the triangulation
  Jacobian of every corner; the yaw's variance is the rigid fit's
  (:func:`vispos.fixes.solver.rigid_rotation_cov`: about sz^2 / side^2 for corners of depth noise
  sz; with each image's corners correlated as the edge fit makes them,
  :func:`rigid_rotation_cov_correlated`), and the filter fuses that yaw
  (``filter.fuse_marker_yaw``).
* ``multi``: all mapped markers of the frame, in every camera of the pair, in
  one maximum-likelihood pose solve (Levenberg-Marquardt on the reprojection
  error over the map's 3-D corners). Full body pose in the dock frame with the
  6x6 covariance sigma^2 (J^T J)^-1; needs two or more distinct markers.

``p_ned_m`` (body origin in the dock frame implied by a per-marker fix, for
people and plots) uses the attitude of the frame's multi fix when there is one,
otherwise the fix's own marker orientation; its covariance includes the
heading term.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from vispos.fixes.checks import (
    CheckSettings,
    check_multi_agreement,
    check_precision,
    check_reproj,
    square_sides,
)
from vispos.fixes.frame import FrameChecks, flagged
from vispos.fixes.learning import CornerNoiseLearning
from vispos.fixes.noise import FixSettings
from vispos.fixes.solver import (
    PoseProblem,
    euler_rate_matrix,
    fit_scale,
    gn_covariance_many,
    ippe_yaw_variance,
    levenberg_marquardt,
    minima_spread,
    multi_covariance,
    rigid_rotation_cov,
    rigid_rotation_cov_correlated,
    sandwich_each,
)
from vispos.geometry import (
    CameraGeometry,
    Rig,
    marker_corners_local,
    ned_from_body_rpy,
    projection_params,
    rigid_fits,
    rpy_from_ned_from_body,
    triangulate_normalized_jacobian,
    undistort_jacobian,
    undistort_normalized,
    wrap_angle,
)
from vispos.records import Fix, MarkerObservation
from vispos.validity import check_finite

# Two minima of the multi pose whose costs (chi-square, whitened) differ by less than this
# are ambiguous: a likelihood ratio of e^(16/2) ~ 3000 decides a flip.
MULTI_AMBIGUITY_DELTA = 16.0


@dataclass
class FixStats:
    dropped_reproj: int = 0
    dropped_degenerate: int = 0
    skewed_pairs: int = 0
    unsynchronised_pairs: int = 0  # pairs whose cameras disagree on every marker (FixMaker._unsynchronised)
    duplicates_resolved: int = 0  # ids seen more than once in an image, one copy kept
    duplicates_dropped: int = 0  # copies dropped (phantoms, decoys, undecidable)


class FixMaker(FrameChecks, CornerNoiseLearning):
    """Turns one frame's observations into Fixes (pure maths; keeps counters, and what it
    learns of the corner noise from its own observations and fits: vispos/fixes/learning.py)."""

    def __init__(self, rig: Rig, settings: FixSettings, checks: CheckSettings | None = None):
        self.rig = rig
        self.s = settings
        self.checks = checks if checks is not None else CheckSettings.defaults(
            max_reproj_px=settings.max_reproj_px)
        self.stats = FixStats()
        self._ippe: dict[int, tuple] = {}
        self._stereo_R: dict[int, np.ndarray] = {}
        self._params = {c.name: projection_params(c.K, c.D) for c in rig.cameras}
        self._init_learning()
        self._residual_pending: list[tuple[MarkerObservation, float]] = []
        # id(observation) -> (the observation, its corner correlation), during frame_fixes
        # only (None outside). The entry holds the observation itself: an id is reused once
        # its object is freed, and a frame's temporary copies (replace()) are freed within
        # it, so a later observation could find a freed one's correlation (its fixes then
        # depended on the heap: the fault_phantom and fault_decoy logs changed with unrelated
        # allocations elsewhere in the process)
        self._corr: dict[int, tuple[MarkerObservation, np.ndarray]] | None = None

    def _correlation(self, obs: list[MarkerObservation]) -> np.ndarray:
        """k x 8 x 8 corner correlations (FixSettings.corner_correlation) of observations,
        from the frame's cache (computed for all its observations at once) where present."""
        if self._corr is None:
            return self.s.corner_correlation(obs, [self._sigma(o) for o in obs])
        missing = [o for o in obs if id(o) not in self._corr]
        if missing:
            sigmas = [self._sigma(o) for o in missing]
            for o, S in zip(missing, self.s.corner_correlation(missing, sigmas), strict=True):
                self._corr[id(o)] = (o, S)
        return np.stack([self._corr[id(o)][1] for o in obs])

    # -- public -----------------------------------------------------------------
    def frame_fixes(self, obs_left: list[MarkerObservation], obs_right: list[MarkerObservation],
                    t_left_s: float, t_right_s: float | None,
                    frame_index: int | None = None) -> list[Fix]:
        """All fixes of one frame (see :meth:`_frame_fixes`). The frame's mono residuals
        go into its cameras' learned sigma afterwards (the next frame uses them)."""
        self._corr = {}
        self._sig = {}
        self._residual_pending = []
        try:
            return self._frame_fixes(obs_left, obs_right, t_left_s, t_right_s, frame_index)
        finally:
            self._corr = None
            for o, r in self._residual_pending:
                self.learn_residual_sigma(o, r)
                self.learn_fit_scale(o, r)
            self._residual_pending = []
            self._sig = None

    def _frame_fixes(self, obs_left: list[MarkerObservation], obs_right: list[MarkerObservation],
                     t_left_s: float, t_right_s: float | None,
                     frame_index: int | None = None) -> list[Fix]:
        """All fixes of one frame: dropped duplicate copies, multi (if >= 2 markers), stereo,
        mono, in that order.

        Fixes that fail a consistency check (vispos/fixes/checks.py) are returned too,
        with the reason in ``extra["check_failed"]``: they are logged, never fused.
        """
        c = self.checks
        obs_left = self.with_fit_scale(self.with_residual_sigma(self.smooth_edge_noise(obs_left)))
        obs_right = self.with_fit_scale(self.with_residual_sigma(self.smooth_edge_noise(obs_right)))
        dropped: list[Fix] = []  # phantom / decoy copies, logged with their reason
        if self.rig.left is not None:
            obs_left = self._resolve_duplicates(self.rig.left, obs_left, frame_index, dropped)
        if self.rig.right is not None:
            obs_right = self._resolve_duplicates(self.rig.right, obs_right, frame_index, dropped)
        if self.s.corner_end_correlation != 0.0 and (obs_left or obs_right):
            self._correlation(obs_left + obs_right)  # one pass for the whole frame
        skew = None if t_right_s is None else float(t_right_s - t_left_s)
        paired = skew is not None and abs(skew) <= self.s.max_skew_s
        unpaired_reason = None
        if skew is not None and not paired and obs_right:
            self.stats.skewed_pairs += 1
            unpaired_reason = (f"stereo skew {abs(skew) * 1e3:.1f} ms > "
                               f"{self.s.max_skew_s * 1e3:.1f} ms: pair not triangulated")

        self._ippe: dict[int, tuple] = {}
        monos: list[Fix] = []
        for cam, obs in ((self.rig.left, obs_left), (self.rig.right, obs_right)):
            if cam is None:
                continue
            for o, f in zip(obs, self.mono_fixes(cam, obs, frame_index), strict=True):
                if f is not None and f.reproj_px is not None:
                    self._residual_pending.append((o, f.reproj_px))
                if f is not None:
                    if unpaired_reason is not None:
                        f = flagged(f, unpaired=unpaired_reason)
                    monos.append(f)

        stereos: list[Fix] = []
        self._stereo_R: dict[int, np.ndarray] = {}
        if paired and self.rig.right is not None:
            right_by_id = {o.marker_id: o for o in obs_right}
            pairs = [(o, right_by_id[o.marker_id]) for o in obs_left if o.marker_id in right_by_id]
            stereos = [f for f in self.stereo_fixes(pairs, skew, frame_index) if f is not None]

        per_marker = stereos + monos
        failed: dict[int, str] = {}  # index into per_marker -> reason
        conflict: set[tuple[float, int]] = set()  # (t_s, marker id) in a map conflict
        unsync = None
        if c.enabled:
            failed = self._check_per_marker(per_marker)
            unsync = self._unsynchronised(per_marker, failed)
            if unsync is not None:
                # the images are not of one instant: no stereo, no two-camera multi; each
                # camera's fixes go on as an unpaired frame's, flagged so the filter takes
                # at most one camera (the one its prediction tells is right)
                self.stats.unsynchronised_pairs += 1
                paired = False
                for i, f in enumerate(per_marker):
                    if f.method == "stereo":
                        failed[i] = unsync
                    else:
                        if failed.get(i, "").startswith(("size", "agree")):
                            del failed[i]
                        per_marker[i] = flagged(f, unpaired=unsync, unsynchronised=True)
            conflict = self._check_map(per_marker, failed)
        # observations the multi solve may use: not in a failed fix's corners
        bad_obs = set()
        for i, why in failed.items():
            f = per_marker[i]
            if unsync is not None and why == unsync:
                continue  # the pair's stereo, not its corners, is wrong
            cams = ("left", "right") if f.method == "stereo" or why.startswith(("size", "map")) \
                else (f.method.removeprefix("mono_"),)
            bad_obs |= {(cam, f.marker_id) for cam in cams}
        bad_obs |= {(cam, mid) for _, mid in conflict for cam in ("left", "right")}

        multis: list[Fix] = []
        groups = [(obs_left + obs_right, t_left_s)] if paired else \
            [(obs_left, t_left_s), (obs_right, t_right_s)]
        for obs, t in groups:
            obs = [o for o in obs if (o.camera, o.marker_id) not in bad_obs]
            if len({o.marker_id for o in obs}) >= 2:
                f = self.multi_fix(obs, t, frame_index, skew if paired else None)
                if f is not None:
                    if unsync is not None:
                        f = flagged(f, unpaired=unsync, unsynchronised=True)
                    multis.append(f)
        multi_failed: dict[int, str] = {}
        centres = {i: m.center_ned_m for i, m in self.rig.markers.items()}
        if c.enabled:
            for k, f in enumerate(multis):
                why = (check_finite(f) or check_reproj(f, c.max_reproj_px)
                       or check_multi_agreement(f, [g for i, g in enumerate(stereos)
                                                    if i not in failed], centres, c))
                if why is not None:
                    multi_failed[k] = why

        # Per-marker p_ned_m uses the multi attitude when there is one.
        good_multi = [f for k, f in enumerate(multis)
                      if k not in multi_failed and not f.extra.get("ambiguous")]
        if good_multi:
            R_nb = ned_from_body_rpy(*good_multi[0].rpy_rad)
            yaw_var = float(good_multi[0].cov_pose[5, 5])
            per_marker = [self._with_ned(f, R_nb, yaw_var) for f in per_marker]
        n_st = len(stereos)
        # the multi attitudes as references, with their largest attitude sigma (once a frame)
        multi_refs = [(m.t_s, ned_from_body_rpy(*m.rpy_rad),
                       float(np.sqrt(np.linalg.eigvalsh(m.cov_pose[3:, 3:]).max())))
                      for m in good_multi]
        monos = [self._disambiguate(f, good_multi, per_marker[:n_st], monos_all=per_marker[n_st:],
                                    multi_refs=multi_refs)
                 for f in per_marker[n_st:]]
        per_marker = per_marker[:n_st] + monos
        for i, f in enumerate(per_marker):
            flags = {}
            if (f.t_s, f.marker_id) in conflict:
                flags["map_conflict"] = True
            if i in failed:
                flags["check_failed"] = failed[i]
            elif c.enabled:
                # last, on the fixes every other check passed: an imprecise fix is kept out
                # of the filter, its corners still served the checks and the multi solve
                why = check_precision(f, c.max_range_sigma_m)
                if why is not None:
                    flags["check_failed"] = why
            if flags:
                per_marker[i] = flagged(f, **flags)
        for k, why in multi_failed.items():
            multis[k] = flagged(multis[k], check_failed=why)
        # the dropped copies first: the filter writes check records before the others, so a
        # copy and the kept fix of the same id keep their order in both logs
        return dropped + multis + per_marker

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
        sig = np.array([self._sigma(items[k][0]) for k, _ in live])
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

    # -- multi ------------------------------------------------------------------
    def multi_fix(self, obs: list[MarkerObservation], t_s: float, frame_index: int | None,
                  skew_s: float | None) -> Fix | None:
        rig = self.rig
        cams = {"left": rig.left, "right": rig.right}
        groups: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        for name in ("left", "right"):
            sel = [o for o in obs if o.camera == name]
            if sel:
                groups[name] = (np.concatenate([rig.markers[o.marker_id].corners_ned_m for o in sel]),
                                np.concatenate([o.corners_px for o in sel]),
                                np.repeat([self._sigma(o) for o in sel], 8))
        starts = self._multi_init(obs, cams)
        if not starts:
            self.stats.dropped_degenerate += 1
            return None

        sigmas = np.concatenate([g[2] for g in groups.values()])
        problem = PoseProblem([(cams[name], Xn, px, sig[::2]) for name, (Xn, px, sig) in groups.items()])

        sols = []
        tried: list[np.ndarray] = []
        for x0 in starts:
            # a start next to one already solved from (or a minimum found) converges to
            # the same minimum: skip the solve
            if any(np.abs(wrap_angle(x0[3:] - y[3:])).max() < np.deg2rad(2.0)
                   and np.linalg.norm(x0[:3] - y[:3]) < 0.1 for y in tried + [t[1] for t in sols]):
                continue
            tried.append(x0)
            x, J, r = levenberg_marquardt(problem, x0, minima=[(t[1], t[2], t[0]) for t in sols])
            if x is not None:
                sols.append((float(r @ r), x, J, r))
        if not sols:
            self.stats.dropped_degenerate += 1
            return None
        sols.sort(key=lambda t: t[0])
        cost, x, J, r = sols[0]
        # a second, distinct minimum that fits nearly as well: the flip is not decided by
        # these corners (the filter decides with its prediction or the autopilot attitude)
        alt = next((t for t in sols[1:] if np.abs(wrap_angle(t[1][3:] - x[3:])).max() > np.deg2rad(2.0)),
                   None)
        reproj = float(np.sqrt(np.mean((r * sigmas).reshape(-1, 2) ** 2 @ np.ones(2))))
        if reproj > self.s.max_reproj_px:
            self.stats.dropped_reproj += 1  # kept, and failed by the reproj check
        S = None
        if self.s.corner_end_correlation != 0.0:
            # whitened residuals: each observation's 8 have the unit corner structure (the
            # diagonal blocks of their correlation, in the order of the problem's rows)
            S = self._correlation([o for name in ("left", "right") for o in obs if o.camera == name])
        cov = multi_covariance(problem, x, J, S)
        if cov is None:
            self.stats.dropped_degenerate += 1
            return None
        k_fit = fit_scale(cost, len(r) - 6)
        cov = cov * k_fit
        w_alt = 0.0
        if alt is not None:
            cov, w_alt = minima_spread(cov, x, alt[1], alt[0] - cost)
        ids = tuple(sorted({o.marker_id for o in obs}))
        rng = min(np.linalg.norm(rig.markers[i].center_ned_m - x[:3]) for i in ids)
        x[5] = float(wrap_angle(x[5]))
        return Fix(t_s=t_s, marker_id=ids, method="multi", p_marker_body_m=None, cov_body_m2=None,
                   p_ned_m=x[:3].copy(), cov_ned_m2=cov[:3, :3].copy(), yaw_rad=float(x[5]),
                   yaw_var_rad2=float(cov[5, 5]), range_m=float(rng), reproj_px=reproj,
                   frame_index=frame_index, rpy_rad=x[3:].copy(), cov_pose=cov, skew_s=skew_s,
                   extra=self._multi_extra(groups, sigmas, cost, alt, k_fit, w_alt))

    @staticmethod
    def _multi_extra(groups, sigmas, cost: float, alt, k_fit: float = 1.0, w_alt: float = 0.0) -> dict:
        extra = {"cameras": sorted(groups), "corner_sigma_px": float(np.sqrt(np.mean(sigmas ** 2)))}
        if k_fit > 1.0:
            extra["fit_scale"] = float(k_fit)  # the covariance's widening by the residual (fit_scale)
        if w_alt > 0.0:
            # the other minimum the covariance spreads over (minima_spread), and its weight
            extra["spread_w"] = float(w_alt)
            extra["spread_pose"] = [float(v) for v in np.concatenate([alt[1][:3], wrap_angle(alt[1][3:])])]
        if alt is not None:
            delta = alt[0] - cost
            extra["alt_cost_delta"] = float(delta)
            if delta < MULTI_AMBIGUITY_DELTA:
                extra["ambiguous"] = True
                extra["alt_p_ned_m"] = alt[1][:3].tolist()
                extra["alt_rpy_rad"] = [float(v) for v in wrap_angle(alt[1][3:])]
        return extra

    def _multi_init(self, obs, cams) -> list[np.ndarray]:
        """Initial body poses for the multi solve: PnP in the camera seeing most markers.

        Markers on one wall are coplanar, so the pose has the planar two-fold ambiguity
        (BRIEF: heading flips at range): both planar PnP solutions are returned and the
        solve starts from each."""
        by_cam: dict[str, list[MarkerObservation]] = {}
        for o in obs:
            by_cam.setdefault(o.camera, []).append(o)
        name, sel = max(by_cam.items(), key=lambda kv: len(kv[1]))
        cam = cams[name]
        starts: list[tuple[np.ndarray, np.ndarray]] = []  # (R_cam_ned, t_cam_ned)
        if len(sel) >= 2:
            Xn = np.concatenate([self.rig.markers[o.marker_id].corners_ned_m for o in sel])
            px = np.concatenate([o.corners_px for o in sel])
            ok, rvec, tvec = cv2.solvePnP(Xn, px, cam.K, cam.D, flags=cv2.SOLVEPNP_SQPNP)
            if ok:
                starts.append((cv2.Rodrigues(rvec)[0], tvec.ravel()))
            centred = Xn - Xn.mean(axis=0)
            if np.linalg.svd(centred, compute_uv=False)[-1] < 1e-6 * max(np.abs(centred).max(), 1e-9):
                n, rvecs, tvecs, _ = cv2.solvePnPGeneric(Xn, px, cam.K, cam.D, flags=cv2.SOLVEPNP_IPPE)
                starts += [(cv2.Rodrigues(rvecs[k])[0], tvecs[k].ravel()) for k in range(n)]
        else:
            o = sel[0]
            m = self.rig.markers[o.marker_id]
            n, rvecs, tvecs, _ = cv2.solvePnPGeneric(marker_corners_local(m.size_m), o.corners_px,
                                                     cam.K, cam.D, flags=cv2.SOLVEPNP_IPPE_SQUARE)
            for k in range(n):
                R_cam_marker = cv2.Rodrigues(rvecs[k])[0]
                R_cam_ned = R_cam_marker @ m.R_ned_from_marker.T
                starts.append((R_cam_ned, tvecs[k].ravel() - R_cam_ned @ m.center_ned_m))
        out = []
        for R_cam_ned, t_cam_ned in starts:
            # camera pose in NED -> body pose in NED
            R_ned_cam = R_cam_ned.T
            c_ned = -R_ned_cam @ t_cam_ned
            R_nb = R_ned_cam @ cam.R_body_from_cam.T
            p_ned = c_ned - R_nb @ cam.t_body_cam_m
            out.append(np.concatenate([p_ned, rpy_from_ned_from_body(R_nb)]))
        return out

    # -- helpers ----------------------------------------------------------------
    def _with_ned(self, f: Fix, R_nb: np.ndarray, yaw_var: float) -> Fix:
        """Fill p_ned_m / cov_ned_m2 of a per-marker fix through attitude R_nb."""
        c = self.rig.markers[f.marker_id].center_ned_m
        m_ned = R_nb @ f.p_marker_body_m
        p_ned = c - m_ned
        # heading term: d p / d yaw = -dRz/dyaw m = -[-m_e, m_n, 0]
        j = np.array([m_ned[1], -m_ned[0], 0.0])
        cov = R_nb @ f.cov_body_m2 @ R_nb.T + yaw_var * np.outer(j, j)
        return Fix(f.t_s, f.marker_id, f.method, f.p_marker_body_m, f.cov_body_m2, p_ned, cov,
                   f.yaw_rad, f.yaw_var_rad2, f.range_m, f.reproj_px, f.frame_index, f.rpy_rad,
                   f.cov_pose, f.skew_s, f.extra)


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


def _key(f: Fix) -> tuple:
    return (f.method, f.marker_id, f.t_s)


def _angle(Ra: np.ndarray, Rb: np.ndarray) -> float:
    """Angle (rad) of the rotation between two rotation matrices."""
    c = (float(np.vdot(Ra, Rb)) - 1.0) / 2.0  # trace(Ra^T Rb)
    return math.acos(min(1.0, max(-1.0, c)))


def _project(p_cam: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    img, _ = cv2.projectPoints(np.ascontiguousarray(p_cam.reshape(-1, 1, 3)), np.zeros(3),
                               np.zeros(3), K, D)
    return img.reshape(-1, 2)
