"""Raw fixes: MarkerObservations of one frame -> mono, stereo and multi Fixes.

One FixMaker makes every fix of a frame, sharing the frame's IPPE solutions, stereo
rotations, corner sigmas and correlations between the mono, stereo and multi fixes. This
module orchestrates a frame (:meth:`FixMaker.frame_fixes`) and makes the multi-marker
fix; the FixMaker composes the rest as mixins: the mono fixes and the IPPE choice
(vispos/fixes/mono.py), the stereo fixes (vispos/fixes/stereo.py), the frame's checks and
duplicate-id resolution (vispos/fixes/frame.py) and what it learns of the corner noise
(vispos/fixes/learning.py). The noise model is vispos/fixes/noise.py, the solver with the
covariance shaping vispos/fixes/solver.py.

Every fix carries a covariance propagated from the corner noise (1-sigma per
pixel coordinate) through the solve, so near and far, stereo and mono are
weighed correctly. The corner noise of each observation is, with
``corner_noise = "adaptive"`` (default, needs ``edge_fit`` corners),
``edge_noise_scale`` times the edge-fit's own noise estimate, floored at
``corner_sigma_min_px``: it follows image quality (sensor noise, blur, JPEG);
``FixSettings.sigma_px`` (vispos/fixes/noise.py) has the model (border contrast, motion blur).
Otherwise it is the configured ``corner_sigma_px``.

* ``mono_left`` / ``mono_right``: IPPE per camera per marker, the marker centre in the
  body frame with the PnP translation's covariance (vispos/fixes/mono.py).
* ``stereo``: corners triangulated, the known square fitted rigidly; centre and
  orientation out, the filter fuses its yaw (vispos/fixes/stereo.py).
* ``multi``: all mapped markers of the frame, in every camera of the pair, in
  one maximum-likelihood pose solve (Levenberg-Marquardt on the reprojection
  error over the map's 3-D corners). Full body pose in the dock frame with the
  6x6 covariance sigma^2 (J^T J)^-1; needs two or more distinct markers.

``p_ned_m`` (body origin in the dock frame implied by a per-marker fix, for
people and plots) uses the attitude of the frame's multi fix when there is one,
otherwise the fix's own marker orientation; its covariance includes the
heading term.

Records: in, one frame's MarkerObservations of the left and right camera with their
capture times; out, its Fix records (dropped duplicate copies, multi, stereo, mono), a
failed check's reason in ``extra["check_failed"]``.

Who may touch this: vispos.pipeline (and the setup tools, tests and bench) make a FixMaker
and call ``frame_fixes``; a change to one kind of fix belongs in that kind's module.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vispos.fixes.checks import (
    CheckSettings,
    check_multi_agreement,
    check_precision,
    check_reproj,
)
from vispos.fixes.frame import FrameChecks, flagged
from vispos.fixes.learning import CornerNoiseLearning
from vispos.fixes.mono import MonoFixes
from vispos.fixes.noise import FixSettings
from vispos.fixes.solver import (
    PoseProblem,
    fit_scale,
    levenberg_marquardt,
    minima_spread,
    multi_covariance,
)
from vispos.fixes.stereo import StereoFixes
from vispos.geometry import (
    Rig,
    marker_corners_local,
    ned_from_body_rpy,
    projection_params,
    rpy_from_ned_from_body,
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


class FixMaker(FrameChecks, CornerNoiseLearning, MonoFixes, StereoFixes):
    """Turns one frame's observations into Fixes (pure maths; keeps counters, and what it
    learns of the corner noise from its own observations and fits: vispos/fixes/learning.py;
    the mono and stereo fixes: vispos/fixes/mono.py, vispos/fixes/stereo.py)."""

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
        obs_left, obs_right = ([self.with_fit_scale(self.with_residual_sigma(
            self.photometric_checked(self.smooth_edge_noise(obs)))) for obs in (obs_left, obs_right)])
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
        # last, on the fixes every other check passed: the precision check (its reason, or
        # None for a precise fix)
        precision = {i: check_precision(f, c.max_range_sigma_m) for i, f in enumerate(per_marker)
                     if c.enabled and i not in failed}
        precise = {(f.t_s, f.marker_id) for i, f in enumerate(per_marker)
                   if i in precision and precision[i] is None and (f.t_s, f.marker_id) not in conflict}
        for i, f in enumerate(per_marker):
            flags = {}
            if (f.t_s, f.marker_id) in conflict:
                flags["map_conflict"] = True
            if i in failed:
                flags["check_failed"] = failed[i]
            elif precision.get(i) is not None:
                # alone in its capture time an imprecise fix is kept out of the filter (its
                # corners still served the checks and the multi solve); beside another
                # marker's precise fix, which holds the range, it is fused for its bearing
                # (FixMaker._precision_companion)
                key = "imprecise" if self._precision_companion(f, precise) else "check_failed"
                flags[key] = precision[i]
            if flags:
                per_marker[i] = flagged(f, **flags)
        for k, why in multi_failed.items():
            multis[k] = flagged(multis[k], check_failed=why)
        # the dropped copies first: the filter writes check records before the others, so a
        # copy and the kept fix of the same id keep their order in both logs
        return dropped + multis + per_marker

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
    @staticmethod
    def _precision_companion(f: Fix, precise: set[tuple[float, int]]) -> bool:
        """Whether an imprecise per-marker fix (``checks.max_range_sigma_m``) has a precise
        fix of another marker at its capture time (``precise``: (t_s, marker id) of the
        per-marker fixes that passed every check), and is then fused, flagged
        ``extra["imprecise"]``, instead of failing the check.

        The limit is for a fix that would stand alone: its range sigma is then the track's
        (a marker a few pixels large at range, honest, its 0.5 m errors 2-sigma events).
        Beside a precise fix of another marker the range is that one's, and what the
        imprecise fix adds is its bearing, which is good to a millimetre or so across the
        line of sight: at 12-20 m that is the heading's second marker. On the second rig's
        approaches the frames had often one stereo fix (its heading the square's own, 10-16
        deg) while the other markers' mono fixes failed the limit, yet their corners put
        the multi solve within 2-4 deg. Over 176 long-range runs (cached fixes, the filter
        replayed) fusing them took the 12-20 m medians from 14.6 to 13.4 cm aided and 22.2 to
        19.8 cm unaided, outputs outside their 99.9 % ellipse and more than 50 cm off 2 -> 1
        and 3 -> 3, mean NEES 1.24 -> 1.27 and 1.00 -> 1.03 (docs/faults.md "An imprecise
        fix beside a precise one")."""
        return any(t == f.t_s and mid != f.marker_id for t, mid in precise)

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
