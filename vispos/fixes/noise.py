"""The corner-noise model: how uncertain one marker's refined corners are.

:class:`FixSettings` turns what the detector measured on each marker (edge-fit noise
``w``, border contrast, edge blur, a learned detector's floor) and what the FixMaker
learned per camera (its mono residuals) into the 1-sigma corner noise every fix's
covariance starts from (:meth:`FixSettings.sigma_px`), and the correlation of one
marker's 8 corner coordinates (:meth:`FixSettings.corner_correlation`,
:func:`corner_structure`). The parameters are the config's ``aruco`` keys.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from vispos.config import ArucoConfig, StereoConfig
from vispos.filters.gating import chi2_threshold
from vispos.records import MarkerObservation

# FixSettings.photometric_agrees: the chi-square quantile (8 dof) a photometric fit's corners
# must stay within of the edge fit's
PHOTOMETRIC_AGREE_PROBABILITY = 0.999
_PHOTOMETRIC_AGREE_CHI2 = chi2_threshold(8, PHOTOMETRIC_AGREE_PROBABILITY)


@dataclass(frozen=True, slots=True)
class FixSettings:
    """The fix maker's corner-noise model and limits, built from the config
    (:meth:`from_config`; :meth:`defaults` for the shipped values): the keys of
    ``aruco`` (vispos/config.py, documented in config/thesis.yaml) and
    ``stereo.max_skew_s``. No defaults of its own: a parameter lives once, in the
    config model."""

    corner_sigma_px: float
    max_reproj_px: float
    max_skew_s: float
    corner_noise: str  # "adaptive" | "fixed"
    edge_noise_scale: float
    corner_sigma_min_px: float
    edge_contrast_ref: float
    edge_white_scale: float
    edge_contrast_power: float
    # the systematic part also falls as the edge ramp widens past edge_ramp_ref_px (0 = off)
    edge_ramp_ref_px: float
    edge_ramp_power: float
    # motion blur: the ramp half-length beyond blur_onset x the edge fit's window adds
    # blur_scale x the excess (px) to the corner sigma (0 = off)
    blur_onset: float
    blur_onset_min_px: float
    blur_scale: float
    # correlation of the two end points of one fitted side (0: independent corners)
    corner_end_correlation: float
    # weight of the newest frame in the running mean of each (camera, marker)'s squared edge
    # noise (1: each observation's own)
    edge_noise_smoothing: float
    # the non-white corner error from each camera's mono residuals: residual_sigma_scale x
    # their running rms once residual_min_fixes sharp ones are in (0: from w, always)
    residual_sigma_scale: float
    residual_min_fixes: int
    # each marker's own mono residuals scale its corner variance (FixMaker.learn_fit_scale):
    # the running mean over this many fits (0: off), at most residual_track_max
    residual_track_fits: int
    residual_track_max: float
    # markers whose mean side is under small_marker_px (0: off) have their corner sigma
    # multiplied by (small_marker_px / side) ** small_marker_power (small_marker_factor)
    small_marker_px: float
    small_marker_power: float
    # the share of the corner error that repeats with the pixel grid: one corner's errors in
    # the two images correlate by pixel_locking x cos(2 pi (x_left - x_right)) (phase_correlation)
    pixel_locking: float
    # the factor on a confirmed photometric fit's scale-mode variance, at most to the edge
    # fit's model's (1: the fit's own): corner_correlation
    photometric_scale_factor: float

    @classmethod
    def from_config(cls, cfg) -> FixSettings:
        """The settings of a validated VisposConfig (its ``aruco`` and ``stereo`` sections)."""
        return cls.from_aruco(cfg.aruco, cfg.stereo.max_skew_s if cfg.stereo else 0.0)

    @classmethod
    def defaults(cls, **overrides) -> FixSettings:
        """The shipped settings (the config model's defaults), ``overrides`` replaced: for
        tests and tools that build a FixMaker without a config file."""
        return replace(cls.from_aruco(ArucoConfig(), StereoConfig.model_fields["max_skew_s"].default),
                       **overrides)

    @classmethod
    def from_aruco(cls, a, max_skew_s: float = 0.0) -> FixSettings:
        """The settings of a validated ``aruco`` config section (an ArucoConfig) and the
        stereo pair's ``max_skew_s`` (s; 0 for a mono rig)."""
        return cls(corner_sigma_px=a.corner_sigma_px, max_reproj_px=a.max_reproj_px,
                   max_skew_s=max_skew_s,
                   corner_noise=a.corner_noise, edge_noise_scale=a.edge_noise_scale,
                   corner_sigma_min_px=a.corner_sigma_min_px,
                   edge_contrast_ref=a.edge_contrast_ref, edge_white_scale=a.edge_white_scale,
                   edge_contrast_power=a.edge_contrast_power,
                   edge_ramp_ref_px=a.edge_ramp_ref_px, edge_ramp_power=a.edge_ramp_power,
                   blur_onset=a.blur_onset, blur_onset_min_px=a.blur_onset_min_px,
                   blur_scale=a.blur_scale, corner_end_correlation=a.corner_end_correlation,
                   edge_noise_smoothing=a.edge_noise_smoothing,
                   residual_sigma_scale=a.residual_sigma_scale,
                   residual_min_fixes=a.residual_min_fixes,
                   residual_track_fits=a.residual_track_fits,
                   residual_track_max=a.residual_track_max,
                   small_marker_px=a.small_marker_px, small_marker_power=a.small_marker_power,
                   pixel_locking=a.pixel_locking,
                   photometric_scale_factor=a.photometric_scale_factor)

    def sigma_px(self, o: MarkerObservation, mono: bool = False) -> float:
        """1-sigma corner noise (px) of one observation.

        Adaptive: the edge-fit noise ``w`` (px) is the white-noise part of the corner
        error; the measured error is mostly not white (rendering, optics, pixel
        response) and ``edge_noise_scale`` times ``w`` at good contrast. That part does
        not grow when veiling glare or dusk lowers the contrast ``C`` (which raises
        ``w``), so it is ``scale * w * min(1, C / edge_contrast_ref) ** edge_contrast_power``,
        added in quadrature to ``edge_white_scale * w`` and to the observation's own
        ``corner_sigma_floor_px`` (the learned detector's interpolation error). Nor does
        it grow when the edge ramp widens (motion blur, soft optics: the same noise over a
        gentler gradient raises ``w``): past a ramp half-length ``edge_blur_px`` of
        ``edge_ramp_ref_px`` it is also scaled by ``(edge_ramp_ref_px / edge_blur_px) **
        edge_ramp_power`` (true corners of the blurred fault scenes, ramp 2-3.5 px:
        error / sigma 0.50-0.59 without, 0.80-0.98 with). Where the FixMaker has learned
        the camera's non-white error from its mono residuals (``corner_sigma_sys_px``,
        :meth:`FixMaker.learn_residual_sigma`), that value replaces ``scale * w`` on the
        sharp, well-contrasted corners it speaks for (:meth:`residual_speaks_for`), and
        is a lower bound of it on the others. Last, the variance is scaled by what the
        marker's own recent fits' residuals call for (``corner_sigma_fit_scale``,
        :meth:`FixMaker.learn_fit_scale`).

        Corners from the photometric fit (small markers, vispos/vision/photometric.py) carry
        their own sigma, ``corner_fit_sigma_px`` (its Gauss-Newton covariance with the
        residual's variance and correlation), at least what the camera's photometric corners
        show in their mono fits (``corner_sigma_sys_px``: FixMaker.residual_fit_scale times
        the fit's own sigma) and,
        for a ``mono`` fix, ``corner_sigma_min_px`` where ``photometric_scale_factor`` is 1 (else
        the widened scale mode stands for it); until ``residual_min_fixes`` of those fits
        are in, at least the edge-fit model above (whose corners they refine: they are no
        worse, against exact corners on three renderers). Then the fits' scale.
        """
        if self.corner_noise != "adaptive" or o.edge_noise_px is None:
            return self.corner_sigma_px
        if o.corner_fit_sigma_px is None:
            sigma = self._edge_sigma(o)
            if o.corner_sigma_fit_scale != 1.0:
                # what this marker's own fits' residuals show (FixMaker.learn_fit_scale)
                sigma *= math.sqrt(o.corner_sigma_fit_scale)
            return sigma
        # the fit's own sigma, at least what the camera's photometric corners show in their
        # mono fits as a ratio to their own sigma (FixMaker.residual_fit_scale), scaled by the
        # marker's own fits: the part that keeps the fit's correlation (corner_correlation)
        sigma = self._fit_sigma_scaled(o)
        k = math.sqrt(o.corner_sigma_fit_scale)  # max(a, b) k == max(a k, b k): rounding keeps the order
        if mono and not self.widens_scale_mode(o):
            # a mono fix's range rests on the square's scale, where the fit's model errs
            # beyond its sigma: by day the learned detector's 12-16 px markers' fit claimed
            # 0.02 px and their mono ranges were 1.57x their sigma off, 1.10 with the edge
            # fit's minimum (tests/test_precision.py). Stereo rests on the shifts, which the
            # fit's sigma holds: on the docking, with the minimum everywhere, its photometric
            # stereo fixes' NEES was 0.82 / 0.21 at 7-12 / 12-20 m (2 = consistent). Where the
            # scale mode itself is widened (photometric_scale_factor, corner_correlation) that
            # stands for the minimum: both together put those ranges at 0.61
            sigma = max(sigma, self.corner_sigma_min_px * k)
        if o.corner_sigma_sys_px is None:
            # until the camera's fits have confirmed the fit's model, the edge fit's (the
            # independent JPEG sample: the fit's own sigma 0.3-0.5 of its error, its stereo
            # pairs read as unsynchronised)
            sigma = max(sigma, self._edge_sigma(o) * k)
        return sigma

    def widens_scale_mode(self, o: MarkerObservation) -> bool:
        """Whether a photometric fit's square scale mode is widened by
        ``photometric_scale_factor`` (:meth:`corner_correlation`): a factor above 1 and a fit
        its camera has confirmed (``corner_sigma_sys_px``). Where it is, that widening stands
        for a mono fix's ``corner_sigma_min_px`` (:meth:`sigma_px`)."""
        return self.photometric_scale_factor > 1.0 and o.corner_sigma_sys_px is not None

    def photometric_agrees(self, o: MarkerObservation) -> bool:
        """Whether a photometric fit's corners agree with the edge fit's they replaced
        (``edge_corners_px``) within both their sigmas (the edge-fit model's and the fit's
        own, independent corners): ``sum d^2 / (s_edge^2 + s_fit^2)`` within the
        ``PHOTOMETRIC_AGREE_PROBABILITY`` quantile of chi-square on 8 dof (a 0.1 % false alarm
        where both are honest). Where the marker is not what the fit models (veiling glare
        across it, an occluding object, a tone curve or an ink spread the pattern does not
        have) the fit can move its corners far and still claim a few hundredths of a pixel;
        the edge fit's model, measured on those scenes, is the referee. True for an
        observation without a photometric fit."""
        if o.corner_fit_sigma_px is None or o.edge_corners_px is None or o.edge_noise_px is None:
            return True
        d = np.asarray(o.corners_px, float) - np.asarray(o.edge_corners_px, float)
        s2 = self._edge_sigma(o) ** 2 + o.corner_fit_sigma_px ** 2
        return float(np.sum(d * d)) / s2 <= _PHOTOMETRIC_AGREE_CHI2

    def _edge_sigma(self, o: MarkerObservation) -> float:
        """:meth:`sigma_px`'s edge-fit model (px) of an observation with ``edge_noise_px``,
        before the marker's own fits' scale."""
        w = o.edge_noise_px
        sys = self.edge_noise_scale * w
        if o.edge_contrast is not None and self.edge_contrast_ref > 0:
            sys *= min(1.0, max(o.edge_contrast, 0.0) / self.edge_contrast_ref) \
                ** self.edge_contrast_power
        b = o.edge_blur_px
        if self.edge_ramp_ref_px > 0 and b is not None and math.isfinite(b) and b > self.edge_ramp_ref_px:
            sys *= (self.edge_ramp_ref_px / b) ** self.edge_ramp_power
        if o.corner_sigma_sys_px is not None and o.corner_fit_sigma_px is None:
            # learned from the camera's residuals on sharp, well-contrasted edges
            # (FixMaker.learn_residual_sigma): it stands for those; a blurred or a
            # low-contrast edge keeps the larger of the two
            sys = o.corner_sigma_sys_px if self.residual_speaks_for(o) \
                else max(o.corner_sigma_sys_px, sys)
        # hypot(x, 0) == |x|: without a floor or blur the value is the two-term one, bit for bit
        sigma = float(np.hypot(np.hypot(sys, self.edge_white_scale * w), o.corner_sigma_floor_px))
        blur = self.blur_sigma_px(o)
        if blur > 0.0:
            sigma = float(np.hypot(sigma, blur))
        return max(self.corner_sigma_min_px, sigma) * self.small_marker_factor(o)

    def small_marker_factor(self, o: MarkerObservation) -> float:
        """How much more uncertain a small marker's corners are than the edge fit's model
        says: ``(small_marker_px / side) ** small_marker_power`` for a mean side (px) under
        ``small_marker_px``, else 1 (also for a degenerate outline).

        Under about 20 px (STRUCTURE_NONE_PX, where the corner structure is already gone)
        a side has few edge samples and the fit's search window and the optical blur span
        much of it; the scatter w then misses what the corners share. Against exact corners
        on the long-range scenes (two rigs, learned detector on and off): rms error / sigma
        1.32-1.51 at 10-15 px and 1.20 at 15-20 px in daylight, 0.91 at 20-25 px; with the
        factor (20 px, 0.6) 1.00 and 1.09, and over 28 runs the outputs outside their own
        99.9 % ellipse 38 -> 22 aided and 44 -> 27 unaided (12-20 m NEES 7.7 -> 5.6 and 5.7 ->
        3.6; the 12-20 m medians 18.2 -> 21.9 and 24.7 -> 29.1 cm: far fixes weigh less). Dusk corners stay 1.5 times
        their sigma (docs/faults.md "Long range")."""
        if self.small_marker_px <= 0.0 or self.small_marker_power <= 0.0:
            return 1.0
        c = np.asarray(o.corners_px, dtype=np.float64)
        side = float(np.mean(np.linalg.norm(c[_NEXT_CORNER] - c, axis=1)))
        if not (math.isfinite(side) and side > 0.5) or side >= self.small_marker_px:
            return 1.0
        return (self.small_marker_px / side) ** self.small_marker_power

    def residual_speaks_for(self, o: MarkerObservation) -> bool:
        """Whether a camera's mono residuals speak for this observation's corner error: a
        plain edge-fit corner (no learned detector floor) on a sharp edge (ramp <=
        ``edge_ramp_ref_px``) at good contrast (>= ``edge_contrast_ref``); what
        :meth:`FixMaker.learn_residual_sigma` learns from and where its value stands for
        the ``w``-scaled part. Not a photometric fit's corners (their sigma is their own)."""
        if o.edge_noise_px is None or o.corner_sigma_floor_px > 0.0 or o.corner_fit_sigma_px is not None:
            return False
        b, c = o.edge_blur_px, o.edge_contrast
        if b is not None and math.isfinite(b) and self.edge_ramp_ref_px > 0 and b > self.edge_ramp_ref_px:
            return False
        return not (c is not None and math.isfinite(c) and c < self.edge_contrast_ref)

    def phase_correlation(self, pl: np.ndarray, pr: np.ndarray) -> np.ndarray:
        """N x 2 correlation of the left and the right image's errors (u, v) of N matched
        corners at pixels ``pl``, ``pr`` (N x 2, px): ``pixel_locking x cos(2 pi (x_L - x_R))``
        per coordinate.

        A sub-pixel corner's error is partly a function of where it falls on the pixel grid
        (pixel locking: a bias periodic in the sub-pixel phase, the same function in two
        cameras of one make that see one edge alike). The two images' errors of one corner
        then correlate with the difference of their phases: fully where the corner falls at
        the same phase in both, negatively half a pixel apart. A far marker on a row-aligned
        rig falls on the same rows in both images, so its vertical errors do not average out
        over the two cameras: measured against exact projections on the long-range and
        docking scenes of both rigs (15 300 corners, 2026-12-24), the correlation was +0.58 to
        +0.66 at phases within 0.1 px of each other, +0.1 to +0.2 at 0.2-0.3 px, -0.3 to -0.5 at
        0.4-0.5 px, in u and in v alike (0.65 cos). 0 = independent cameras."""
        if self.pixel_locking <= 0.0:
            return np.zeros((len(pl), 2))
        return self.pixel_locking * np.cos(2.0 * np.pi * (np.asarray(pl, float) - np.asarray(pr, float)))

    def corner_correlation(self, obs: list[MarkerObservation],
                           sigmas_px: list[float] | None = None) -> np.ndarray:
        """k x 8 x 8 correlation of each observation's corner errors (unit corner variance):
        the edge fit's line structure (:func:`corner_structure`, ``corner_end_correlation``)
        for the part of its corner sigma the edge fit makes, independent corners for the
        part it does not (the learned detector's interpolation floor, motion blur).

        The structure needs many edge points with independent errors along each side; on
        a small marker (few points, an edge window and an optical blur that span much of
        the side) errors common to a side take over: the correlation fades from the full
        value at ``STRUCTURE_FULL_PX`` mean side length to none at ``STRUCTURE_NONE_PX``.
        Measured (bench/learned.py, plain ArUco mono range, 16-32 px markers at 6-12 m):
        rms(error / own sigma) 1.25-1.34 with -0.5 everywhere, 1.04-1.14 independent.

        A photometric fit's corners keep the fit's own correlation for its sigma as the
        camera's and the marker's fits scale it (:meth:`_fit_sigma_scaled`): against exact
        corners on the long-range scenes the fit's covariance put the square's shift (the
        stereo centre and depth) at z 0.9-1.3 and its scale at 1.1-1.9, while the scaled part
        made independent put the shift at 0.5-0.7 (four times its variance too wide: the
        stereo fixes' centre NEES 0.44-0.49 per dof on the seed rig by day) and the scale at
        0.9-1.6; scaled as a whole, 0.6-0.9 and 0.8-1.4 (docs/faults.md "The fit's covariance
        scaled as a whole"). Once the camera has confirmed the fit, the scale mode's variance
        ``v`` (all four corners out from the centre together: the mono range, the multi fix's
        depths) is then ``photometric_scale_factor`` times the fit's, never beyond the edge fit's
        model's ``v_edge`` (nor below the fit's): ``S + (v' - v) / sigma^2 u u^T``, ``u`` the
        unit scale mode (:func:`scale_mode`), which leaves every mode orthogonal to it as it
        was. The camera's mono residuals confirm the fit's sigma (:meth:`sigma_px`), but a
        square's mono pose takes up its scale, so they cannot confirm that mode, and nothing
        else in a frame does (the stereo side against the map rests on the corners' depths at
        range; the two images' scales against each other read as the marker's tilt). Against
        exact corners on the long-range scenes the fit's scale mode was 1.7-1.9 of its sigma
        by day on the seed rig, 1.1-1.4 on the second rig and 0.8-1.1 at dusk, where its shifts
        were 0.8-1.2 (docs/faults.md "The photometric fit's scale").
        ``sigmas_px``: the observations' :meth:`sigma_px` where the caller has them (px)."""
        C = np.stack([o.corners_px for o in obs])
        side = np.linalg.norm(C[:, _NEXT_CORNER] - C, axis=2).mean(axis=1)
        ramp = np.clip((side - STRUCTURE_NONE_PX) / (STRUCTURE_FULL_PX - STRUCTURE_NONE_PX), 0.0, 1.0)
        S = corner_structure(C, self.corner_end_correlation * ramp)
        for k, o in enumerate(obs):
            sigma = self.sigma_px(o) if sigmas_px is None else sigmas_px[k]
            photometric = o.corner_fit_correlation is not None and self.corner_noise == "adaptive"
            if photometric:
                # a photometric fit's corners: its own correlation for its own sigma scaled by
                # what the camera's fits and the marker's own show (the same modes err more),
                # the part beyond that (the edge model's before those fits are in, a mono
                # fix's minimum) independent
                S[k] = o.corner_fit_correlation
                extra = sigma ** 2 - self._fit_sigma_scaled(o) ** 2
                if extra <= 1e-9 * sigma ** 2:
                    extra = 0.0  # rounding
            else:
                extra = o.corner_sigma_floor_px ** 2 + self.blur_sigma_px(o) ** 2
            if extra > 0.0:
                beta = min(1.0, extra / sigma ** 2)
                S[k] = (1.0 - beta) * S[k] + beta * np.eye(8)
            if photometric and self.widens_scale_mode(o):
                # the square's scale mode: its variance times the factor, never beyond the
                # edge fit's model's; the modes orthogonal to it as they were
                u = scale_mode(o.corners_px)
                var = sigma * sigma * float(u @ S[k] @ u)
                edge = self._edge_sigma(o) ** 2 * o.corner_sigma_fit_scale
                target = min(self.photometric_scale_factor * var, max(var, edge))
                if target > var > 0.0:
                    S[k] = S[k] + ((target - var) / (sigma * sigma)) * np.outer(u, u)
        return S

    @staticmethod
    def _fit_sigma_scaled(o: MarkerObservation) -> float:
        """A photometric fit's own sigma (px) raised to what its camera's fits show
        (``corner_sigma_sys_px``, once learned) and scaled by its marker's own fits
        (``corner_sigma_fit_scale``): the part of :meth:`sigma_px` that keeps the fit's
        correlation (:meth:`corner_correlation`)."""
        sigma = o.corner_fit_sigma_px
        if o.corner_sigma_sys_px is not None:
            sigma = max(sigma, o.corner_sigma_sys_px)
        return sigma * math.sqrt(o.corner_sigma_fit_scale)

    def blur_sigma_px(self, o: MarkerObservation) -> float:
        """The motion-blur part of the corner sigma (px): ``blur_scale`` times how far the
        edge ramp's half-length reaches beyond ``blur_onset`` of the edge fit's search
        half-window. A ramp that fills the window pulls the fitted edge towards the
        window's centre (the rough contour corner), and the edge points' scatter ``w``
        does not show it: on the blur and hard-turn scenes corners with a ramp past 0.75
        of the window were 0.4-1.5 px off while ``w`` put them at 0.17-0.27 px. The onset
        is at least ``blur_onset_min_px``: the symmetric ramp of the optics alone (1-2 px
        half-length, more at dusk) fills much of a small marker's window without pulling
        its edges (bench/learned.py: far dusk fixes stayed honest without the term)."""
        if (self.blur_scale <= 0.0 or o.edge_blur_px is None or o.edge_window_px is None
                or not math.isfinite(o.edge_blur_px)):
            return 0.0
        onset = max(self.blur_onset * o.edge_window_px, self.blur_onset_min_px)
        return self.blur_scale * max(0.0, o.edge_blur_px - onset)


def scale_mode(corners_px: np.ndarray) -> np.ndarray:
    """The unit 8-vector (u, v per corner, the marker's order) of a marker's scale mode: each
    of its 4x2 ``corners_px`` moving out from their mean along its own direction from it, by
    the same amount. A square's size in the image, which its mono range rests on."""
    c = np.asarray(corners_px, dtype=np.float64)
    d = c - c.mean(axis=0)
    d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    return d.reshape(-1) / 2.0


def corner_structure(corners_px: np.ndarray, c: float) -> np.ndarray:
    """Correlation structure of edge-fit corners: 8x8 (u, v per corner, TL TR BR BL) for
    one marker's 4x2 corners, or k x 8 x 8 for k x 4 x 2, in units of the corner sigma.

    Each corner is where two fitted sides meet, so it moves with the two sides' normal
    offsets at that end; the two ends of one side have unit variance and correlation
    ``c`` (a least-squares line through points spread evenly along a whole side: -0.5;
    the offset and slope errors move the ends together and apart), and different sides
    are independent. Corners sharing a side are then correlated along its normal: the
    marker's translation and scale modes have variance 1 + c, its rotation 1 - c, per
    unit corner variance (``c`` = 0: independent corners, the identity for a square).
    ``c``: one value, or one per marker.
    Measured on our renderer (bench/corners.py): translation 0.68-0.75, scale 0.71,
    rotation 1.21, other modes 1.11 sigma, which is c = -0.5 (0.71, 0.71, 1.22, 1.12).
    """
    C = np.asarray(corners_px, dtype=np.float64)
    one = C.ndim == 2
    C = C.reshape(-1, 4, 2)
    d = C[:, _NEXT_CORNER] - C  # side j runs from corner j to corner j+1
    n = np.stack([-d[..., 1], d[..., 0]], axis=-1)
    n /= np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
    k = len(C)
    # corner i = A_i^-1 (end offset of side i-1, start offset of side i), A_i's rows the two
    # sides' normals: a_i, b_i are A_i^-1's columns
    npv, ncu = n[:, _PREV_CORNER], n
    det = npv[..., 0] * ncu[..., 1] - npv[..., 1] * ncu[..., 0]
    det = np.where(np.abs(det) < 1e-9, 1e-9, det)[..., None]
    a = np.stack([ncu[..., 1], -ncu[..., 0]], axis=-1) / det
    b = np.stack([-npv[..., 1], npv[..., 0]], axis=-1) / det
    cs = np.broadcast_to(np.asarray(c, dtype=np.float64), (k,))
    # different sides are independent; the two ends of side i (corner i's b, corner i+1's a)
    # have correlation c
    diag = a[..., :, None] * a[..., None, :] + b[..., :, None] * b[..., None, :]
    off = cs[:, None, None, None] * (b[..., :, None] * a[:, _NEXT_CORNER][..., None, :])
    S5 = np.zeros((k, 4, 2, 4, 2))
    for i in range(4):
        j = (i + 1) % 4
        S5[:, i, :, i, :] = diag[:, i]
        S5[:, i, :, j, :] = off[:, i]
        S5[:, j, :, i, :] = off[:, i].transpose(0, 2, 1)
    S = S5.reshape(k, 8, 8)
    return S[0] if one else S


_NEXT_CORNER = np.array([1, 2, 3, 0])
_PREV_CORNER = np.array([3, 0, 1, 2])
# the corners' correlation is full on markers with sides of at least STRUCTURE_FULL_PX and
# none below STRUCTURE_NONE_PX (FixSettings.corner_correlation)
STRUCTURE_FULL_PX = 40.0
STRUCTURE_NONE_PX = 20.0
