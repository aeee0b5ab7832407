"""What the FixMaker learns of the corner noise from its own observations and fits.

Per (camera, marker) and per camera, over the frames: the running edge noise w
(:meth:`CornerNoiseLearning.smooth_edge_noise`), the camera's non-white corner error from
its mono residuals (:meth:`~CornerNoiseLearning.learn_residual_sigma`) and, optionally, a
marker's own corner-variance scale from its residuals (:meth:`~CornerNoiseLearning.learn_fit_scale`,
``aruco.residual_track_fits``). Each hands the next frame's observations what it learned
(``edge_noise_px``, ``corner_sigma_sys_px``, ``corner_sigma_fit_scale``), which
:meth:`vispos.fixes.noise.FixSettings.sigma_px` turns into the corner sigma.

Who may touch this: vispos.fixes.maker.FixMaker (a mixin of it: it reads the settings
``self.s``); tools and tests read the learned values through the FixMaker.
"""

from __future__ import annotations

import math
from dataclasses import replace

from vispos.records import MarkerObservation

# a (camera, marker)'s running edge noise restarts after this long without it; an
# observation's squared edge noise is kept at or above this share of the running mean
EDGE_NOISE_TRACK_GAP_S = 1.0
EDGE_NOISE_FLOOR = 0.5
# a camera's learned corner sigma (FixMaker.learn_residual_sigma) weights its last this many
# mono fits
RESIDUAL_WINDOW = 200
# a photometric fit's sigma against its mono fit's rms residual (per coordinate): a square's
# 8 corner coordinates under a 6-dof pose leave 2 dof, so corner errors of sigma leave an rms
# residual of sigma sqrt(2 / 8) (independent errors, or the fit's own covariance: its two
# residual modes hold 1.02-1.03 of their independent share on the long-range scenes)
PHOTOMETRIC_RESIDUAL_SCALE = 2.0
# the per-marker fit scale starts from this many fits of 1 (FixMaker.fit_scale)
FIT_SCALE_PRIOR = 5.0
# and scales only beyond this many standard errors of its mean (one-sided 2.3 %)
FIT_SCALE_Z = 2.0


class CornerNoiseLearning:
    """The learned corner-noise state of a FixMaker and the methods that read and update
    it (``self.s``: the FixMaker's FixSettings; :meth:`_init_learning` from its
    ``__init__``)."""

    def _init_learning(self) -> None:
        self._noise: dict[tuple[str, int], tuple[float, float]] = {}  # -> (t_s, mean w^2)
        # camera -> (sharp mono fits seen, running mean of their squared residual, px^2,
        # running mean of their squared white part (edge_white_scale x w)^2, px^2)
        self._residual: dict[str, tuple[int, float, float]] = {}
        # camera -> (photometric fits' mono fits seen, running mean of their squared
        # residual over what their own sigma predicts): residual_fit_scale
        self._residual_photo: dict[str, tuple[int, float]] = {}
        # photometric fits put back to their edge fit's corners (photometric_checked)
        self.photometric_rejected = 0
        # (camera, marker id) -> (t_s of its newest fit, fits in the mean, running mean of
        # their residual chi-square per dof): learn_fit_scale
        self._fit: dict[tuple[str, int], tuple[float, int, float]] = {}
        # id(observation) -> (the observation, its corner sigma px) while a frame is made
        # (FixMaker.frame_fixes; None outside): each observation's sigma serves its mono,
        # stereo and multi fixes, its correlation and what is learned from it. The entry
        # holds the observation, so its id cannot be reused by another within the frame
        self._sig: dict[int, tuple[MarkerObservation, float]] | None = None

    def _sigma(self, o: MarkerObservation) -> float:
        """``FixSettings.sigma_px`` of an observation (px), from the frame's cache while one
        is made (an observation never changes, nor does the value)."""
        if self._sig is None:
            return self.s.sigma_px(o)
        hit = self._sig.get(id(o))
        if hit is None:
            sigma = self.s.sigma_px(o)
            self._sig[id(o)] = (o, sigma)
            return sigma
        return hit[1]

    def _sigma_mono(self, o: MarkerObservation) -> float:
        """``FixSettings.sigma_px(o, mono=True)``: the corner sigma a mono fix of ``o`` takes
        (px; :meth:`_sigma` but for a photometric fit's corners, whose square's scale needs
        the edge fit's minimum where its scale mode is not widened: FixSettings.sigma_px)."""
        return self._sigma(o) if o.corner_fit_sigma_px is None else self.s.sigma_px(o, mono=True)

    def smooth_edge_noise(self, obs: list[MarkerObservation]) -> list[MarkerObservation]:
        """The observations with ``edge_noise_px`` kept from falling far below the running
        mean (in variance) over the frames of the same camera and marker: w^2 becomes
        max(w^2, ``EDGE_NOISE_FLOOR`` x mean), the mean weighting the newest frame
        ``edge_noise_smoothing``. The mean is of w over the edge ramp's widening
        (:meth:`_gradient_factor`), scaled back to the frame's own: a blurred frame's w
        (the same noise over a gentler gradient) does not raise the next sharp frame's.
        With the raw w the short blur scene's sharp frames were floored 2x above their own
        w (second rig: raw stereo NEES 0.56, error / sigma 0.15-0.45 on sharp corners;
        0.74 with the ramp; 1.01 with no floor at all).

        One observation's edge-point scatter is a noisy estimate of its image noise: on the
        independent sample renders (JPEG) it varies 5x from frame to frame for one marker
        (std of log w 0.37, against 0.11 on our renderer), and a sigma proportional to it
        made the fixes whose scatter happened to be small overconfident: the mean NEES
        follows E[1 / w^2], 1.15-3.0 x 1 / median(w)^2 there. Only the low side is cut:
        a frame that is really worse (motion blur, a longer exposure) keeps its own w at
        once, and one that is really better comes down within a few frames. A track
        restarts after ``EDGE_NOISE_TRACK_GAP_S`` without it; a frame older than its
        track's newest (out of order) uses the track without changing it; the copies of a
        duplicated id (a phantom) keep their own, until one is kept as the real one
        (:meth:`_resolve_duplicates` smooths it then)."""
        a = self.s.edge_noise_smoothing
        if a >= 1.0:
            return obs
        dup = {o.marker_id for o in obs if o.duplicate}
        out = []
        for o in obs:
            w = o.edge_noise_px
            if w is None or not math.isfinite(w) or o.marker_id in dup:
                out.append(o)
                continue
            key = (o.camera, o.marker_id)
            prev = self._noise.get(key)
            # w over the ramp's widening: a blurred frame's gentler gradient raises w, which
            # says nothing about the next, sharper frame
            k2 = self._gradient_factor(o) ** 2
            w2 = w * w / k2
            if prev is not None and 0.0 <= o.t_s - prev[0] <= EDGE_NOISE_TRACK_GAP_S:
                mean = (1.0 - a) * prev[1] + a * w2
                self._noise[key] = (o.t_s, mean)
            elif prev is not None and -EDGE_NOISE_TRACK_GAP_S <= o.t_s - prev[0] < 0.0:
                mean = (1.0 - a) * prev[1] + a * w2  # out of order: not stored
            else:
                mean = w2
                self._noise[key] = (o.t_s, mean)
            if w2 < EDGE_NOISE_FLOOR * mean:
                o = replace(o, edge_noise_px=math.sqrt(EDGE_NOISE_FLOOR * mean * k2))
            out.append(o)
        return out

    def photometric_checked(self, obs: list[MarkerObservation]) -> list[MarkerObservation]:
        """The observations with a photometric fit that disagrees with the edge fit it
        refined (:meth:`FixSettings.photometric_agrees`) put back to the edge fit's corners
        and noise model (counted in ``photometric_rejected``)."""
        out = []
        for o in obs:
            if not self.s.photometric_agrees(o):
                self.photometric_rejected += 1
                o = replace(o, corners_px=o.edge_corners_px, corner_fit_sigma_px=None,
                            corner_fit_correlation=None, edge_corners_px=None)
            out.append(o)
        return out

    def _gradient_factor(self, o: MarkerObservation) -> float:
        """How much wider than ``edge_ramp_ref_px`` the observation's edge ramp is (>= 1; 1
        where either is unknown or the ramp is sharper, so that the optics' own ramp and its
        estimation noise do not count). The edge points' scatter w is the image noise over
        the edge's gradient, so w / this is what the running mean of
        :meth:`smooth_edge_noise` follows. The contrast is left out: dividing by it too
        lifted the second rig's short blur scene a little further (raw NEES 0.74 -> 0.82)
        but made the independent JPEG sample's fixes more conservative (held-out rehearsal
        "all" unaided 0.90 -> 0.79), whose w is not image noise over a gradient."""
        ref, b = self.s.edge_ramp_ref_px, o.edge_blur_px
        if ref > 0.0 and b is not None and math.isfinite(b) and b > ref:
            return b / ref
        return 1.0

    def residual_sigma_px(self, camera: str) -> float | None:
        """The camera's learned non-white corner sigma (px; :meth:`learn_residual_sigma`),
        None until ``residual_min_fixes`` sharp mono fits are in, where it is off, or with
        ``corner_noise: fixed`` (the configured sigma then stands)."""
        rms = self._learned_rms(self._residual.get(camera))
        return None if rms is None else self.s.residual_sigma_scale * rms

    def _learned_rms(self, got: tuple | None) -> float | None:
        """The rms residual (px) of a camera's running mean ``got`` (fits seen, mean squared
        residual, ...), None until ``residual_min_fixes`` fits are in, where the learning is
        off (``residual_sigma_scale`` 0) or with ``corner_noise: fixed``."""
        if (self.s.residual_sigma_scale <= 0.0 or self.s.corner_noise != "adaptive" or got is None
                or got[0] < self.s.residual_min_fixes):
            return None
        return math.sqrt(got[1])

    def _residual_step(self, n: int, mean: float, reproj_px: float) -> tuple[int, float, int]:
        """One mono fit's residual ``reproj_px`` into a running mean of ``n`` fits' squared
        residuals ``mean``: (n + 1, its squared residual, capped at 9 x the mean once
        ``residual_min_fixes`` are in, and the number of fits the mean weights: at most the
        last ``RESIDUAL_WINDOW``)."""
        x = reproj_px * reproj_px
        if n >= self.s.residual_min_fixes:
            x = min(x, 9.0 * mean)
        n += 1
        return n, x, min(n, RESIDUAL_WINDOW)

    def residual_nonwhite_px(self, camera: str) -> float | None:
        """The part of the learned sigma (:meth:`residual_sigma_px`, the whole corner error)
        that the edge fit's white term ``edge_white_scale`` x w does not already count: the
        root of the learned variance less the mean white variance of the fits it was
        learned from (px; None where the learned sigma is)."""
        total = self.residual_sigma_px(camera)
        if total is None:
            return None
        return math.sqrt(max(total * total - self._residual[camera][2], 0.0))

    def residual_fits(self, camera: str) -> int:
        """How many mono fits of the camera its learned sigma has taken in."""
        return self._residual.get(camera, (0, 0.0, 0.0))[0]

    def residual_fit_scale(self, camera: str) -> float | None:
        """How much the camera's photometric corners err beyond their fits' own sigma, from
        their mono fits: the root of the running mean of ``(PHOTOMETRIC_RESIDUAL_SCALE x rms
        residual / the fit's sigma)^2``, None until ``residual_min_fixes`` fits are in, where
        off (``residual_sigma_scale`` 0) or with ``corner_noise: fixed``. Each photometric
        corner's sigma is at least this times its own (FixSettings.sigma_px): what the
        fit's pixels cannot show (JPEG's 8 px blocks, a calibration error) shows in the
        fits. A ratio, not a level: a camera's fits differ in their own sigma by 2-6x over
        a run (near and far, day and dusk), and one level, 2 x the rms residual of all of
        them, raised the precise ones by the far ones' (seed rig by day: 1.27-1.38 x their
        own sigma where their residuals asked 1.02). On the independent JPEG sample the
        fits' own sigma was 0.3-0.5 of their error at 20-60 px, on our renderer 0.8-1.0."""
        return self._learned_rms(self._residual_photo.get(camera))

    def with_residual_sigma(self, obs: list[MarkerObservation]) -> list[MarkerObservation]:
        """The observations with their camera's learned sigma (``corner_sigma_sys_px``): the
        edge fit's non-white part, or for a photometric fit's corners their own
        (:meth:`residual_fit_scale`)."""
        if self.s.residual_sigma_scale <= 0.0:
            return obs
        out = []
        for o in obs:
            if o.corner_fit_sigma_px is not None:
                k = self.residual_fit_scale(o.camera)
                s = None if k is None else k * o.corner_fit_sigma_px
            else:
                s = self.residual_nonwhite_px(o.camera) if o.edge_noise_px is not None else None
            out.append(o if s is None or o.corner_sigma_sys_px is not None
                       else replace(o, corner_sigma_sys_px=s))
        return out

    def learn_residual_sigma(self, o: MarkerObservation, reproj_px: float) -> None:
        """One mono fit's residual into its camera's running mean of squared residuals.

        The corner error the edge-fit scatter w cannot see (rendering, optics, pixel
        response, compression) shows in the fits: a square's four corners (8 coordinates)
        under a 6-dof pose leave 2 dof of residual. Against exact projections, rms corner
        error / rms mono residual (per coordinate) was 1.60 on the independent JPEG sample,
        1.46-1.75 over the fault scenes on our renderer and 1.48-2.04 on the second rig,
        while ``edge_noise_scale`` x w was 0.76-1.42 x the error over the same scenes (w
        varies with the view, the error hardly: w^-0.05). Only fits whose corners the
        residual speaks for are taken (:meth:`FixSettings.residual_speaks_for`; not a
        duplicated id) with a residual <= ``max_reproj_px``; once learned, a residual is
        capped at 3 x the running rms (one bad fit moves it little). The mean weights the
        last ``RESIDUAL_WINDOW`` fits (a change of light or focus shows within ~200 fits:
        20-40 s with three markers at 5 frames/s). Beside it, the mean of the same fits'
        squared white term (``edge_white_scale`` x w)^2, which the learned value already
        holds (:meth:`residual_nonwhite_px`). A photometric fit's corners go into their own
        mean, as a ratio to the fit's own sigma (:meth:`residual_fit_scale`)."""
        if self.s.residual_sigma_scale <= 0.0 or o.duplicate:
            return
        if not math.isfinite(reproj_px) or reproj_px > self.s.max_reproj_px:
            return
        if o.corner_fit_sigma_px is not None:
            if not o.corner_fit_sigma_px > 0.0:
                return
            n, mean = self._residual_photo.get(o.camera, (0, 0.0))
            n, x, m = self._residual_step(n, mean, PHOTOMETRIC_RESIDUAL_SCALE * reproj_px / o.corner_fit_sigma_px)
            self._residual_photo[o.camera] = (n, mean + (x - mean) / m)
            return
        if not self.s.residual_speaks_for(o):
            return
        n, mean, white = self._residual.get(o.camera, (0, 0.0, 0.0))
        n, x, m = self._residual_step(n, mean, reproj_px)
        g = 1.0 / m
        w2 = (self.s.edge_white_scale * o.edge_noise_px) ** 2
        self._residual[o.camera] = (n, mean + (x - mean) * g, white + (w2 - white) * g)

    def fit_scale(self, camera: str, marker_id: int, t_s: float) -> float:
        """The corner-variance scale marker ``marker_id``'s own recent fits in ``camera`` call
        for at ``t_s`` (:meth:`learn_fit_scale`): 1 without them (or older than
        ``EDGE_NOISE_TRACK_GAP_S``), else their running mean with ``FIT_SCALE_PRIOR`` fits
        of 1, within [1, ``residual_track_max``]."""
        got = self._fit.get((camera, marker_id))
        if self.s.residual_track_fits <= 0 or got is None or not 0.0 <= t_s - got[0] <= EDGE_NOISE_TRACK_GAP_S:
            return 1.0
        _, n, mean = got
        m = FIT_SCALE_PRIOR + n
        # the mean's lower bound at FIT_SCALE_Z standard errors (chi-square 2 dof per dof: a
        # standard deviation of 1 per fit): no scale where the residuals are within what
        # honest corners give (short range: the model is calibrated there)
        scale = (FIT_SCALE_PRIOR + n * mean) / m - FIT_SCALE_Z / math.sqrt(m)
        return float(min(max(scale, 1.0), self.s.residual_track_max))

    def with_fit_scale(self, obs: list[MarkerObservation]) -> list[MarkerObservation]:
        """The observations with their marker's learned corner-variance scale
        (``corner_sigma_fit_scale``, :meth:`fit_scale`; a duplicated id keeps 1)."""
        if self.s.residual_track_fits <= 0 or self.s.corner_noise != "adaptive":
            return obs
        out = []
        for o in obs:
            k = 1.0 if o.duplicate else self.fit_scale(o.camera, o.marker_id, o.t_s)
            out.append(o if k == 1.0 else replace(o, corner_sigma_fit_scale=k))
        return out

    def learn_fit_scale(self, o: MarkerObservation, reproj_px: float) -> None:
        """One mono fit's residual into its marker's running mean (per camera) of the
        residual chi-square per degree of freedom, ``4 reproj^2 / sigma^2``: the 8 corner
        coordinates under a 6-dof pose leave 2 dof, ``reproj_px`` is OpenCV's rms over the 8
        and ``sigma`` the corner sigma before this scale. Its mean is 1 when the sigma is
        right (the two residual modes are neither the translation nor the scale of the
        square, whose correlation the edge-fit structure changes: within 10 % of 1 for it).

        Why per marker: the corner-noise model is calibrated on markers of tens of pixels;
        on the long-range scenes (two rigs, day and dusk) 10-20 px markers' corners were off
        by 1.2-2.0 times their sigma (z^2 1.4-4.1) and their residuals showed it
        (chi-square per dof 1.05-2.6, 0.83-0.95 on 20-25 px day markers): the stereo fixes'
        heading at 15 m was 1.4-1.9 times too sure. A marker's own fits follow its size and
        light as it comes closer (the mean weights the last ``residual_track_fits``). A
        residual over ``max_reproj_px`` (a fix the reproj check fails) or of a duplicated id
        is not taken; once learned, one fit counts at most 9 x the mean."""
        if (self.s.residual_track_fits <= 0 or self.s.corner_noise != "adaptive" or o.duplicate
                or not math.isfinite(reproj_px) or reproj_px > self.s.max_reproj_px):
            return
        sigma = self._sigma(o) / math.sqrt(o.corner_sigma_fit_scale)
        if not sigma > 0.0:
            return
        x = 4.0 * reproj_px * reproj_px / (sigma * sigma)
        key = (o.camera, o.marker_id)
        got = self._fit.get(key)
        if got is None or not 0.0 <= o.t_s - got[0] <= EDGE_NOISE_TRACK_GAP_S:
            n, mean = 0, 0.0
        else:
            _, n, mean = got
            x = min(x, 9.0 * max(mean, 1.0))
        n = min(n + 1, self.s.residual_track_fits)
        self._fit[key] = (o.t_s, n, mean + (x - mean) / n)
