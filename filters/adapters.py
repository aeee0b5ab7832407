"""The online adapters: noise terms the filter learns while it runs.

Each is a :class:`~vispos.filters.state.Rewindable` part of the filter (a rewind
restores it), has one switch in the config, and learns one thing:

=======================  ==============================  =====================================
adapter                  switch (filter.)                learns
=======================  ==============================  =====================================
:class:`ProcessNoise`    ``adaptive_noise``              a scale of the process noise Q
:class:`Heave`           ``adaptive_heave``              the sea state's heave variance
:class:`TiltNoise`       ``adaptive_attitude_noise``     a scale of the autopilot's tilt noise
:class:`TiltBias`        ``attitude_bias_auto``          whether the autopilot's tilt is biased
:class:`GyroYawNoise`    ``adaptive_gyro_yaw_noise``     the yaw-acceleration noise (aided)
:class:`YawAccel`        ``adaptive_yaw_accel``          the yaw-acceleration noise (unaided)
:class:`HeadingScatter`  ``steps.heading_budget``        how honest the frames' own headings are
:class:`ViewRepeats`     ``steps.view_repeats``          how often a marker was seen from the same view
=======================  ==============================  =====================================

Who may touch this: vispos.filters.ekf calls them at the points named in their
docstrings; they read the state (x, P) they are handed, and only :class:`TiltBias`
writes into P (its bias block, when it switches the bias on).
"""

from __future__ import annotations

import math

import numpy as np

from vispos.config import FilterConfig
from vispos.filters.gating import chi2_threshold
from vispos.filters.state import PITCH_BIAS, ROLL_BIAS, D, Rewindable
from vispos.geometry import wrap_angle
from vispos.records import AttitudeSample, Fix

# the autopilot sample compared with a multi fix (adaptive tilt noise) is at most this old (s)
ATTITUDE_ADAPT_MAX_DT_S = 0.1
# the stochastic approximations' warm-up: the n-th step's gain is at least 1 / (N0 + n), a
# running mean at first, then the configured tracking gain (filter.advanced.*_gain)
ATT_ADAPT_N0 = 2
HEAVE_ADAPT_N0 = 10


class ProcessNoise(Rewindable):
    """Covariance matching of the process noise: Q is scaled by ``q_scale >= 1``, which
    follows the running NIS per degree of freedom of the fused fixes."""

    CONFIG = {"cfg": "configuration"}

    def __init__(self, cfg: FilterConfig):
        self.cfg = cfg
        self.q_scale = 1.0
        self.nis_ewma = 1.0

    def update(self, nis_per_dof: list[float]) -> None:
        """After each fused capture time. A motion model too smooth for the sea state (waves
        turning the hull faster than ``yaw_accel_noise_radps2`` allows) shows as fused fixes
        whose NIS per degree of freedom stays above 1. The process noise is then scaled up
        until it does not, never below the configured noise nor above
        ``adaptive_noise_max``. ``nis_per_dof``: the frame's fused fixes' NIS per degree of
        freedom, a stereo fix's without its marker yaw (that yaw is conservative and
        heavy-tailed: counted in, it diluted the evidence, and the unaided blurred
        second-rig scene turned overconfident, NEES 3.3 -> 4.6)."""
        if not self.cfg.adaptive_noise:
            return
        alpha = self.cfg.advanced.adapt_alpha
        r = float(np.mean(nis_per_dof))
        self.nis_ewma = (1.0 - alpha) * self.nis_ewma + alpha * r
        # a dead band (0.5 .. 1) keeps the scale from cycling once the model fits
        e = self.nis_ewma
        step = np.sqrt(e) if e > 1.0 else (np.sqrt(e / 0.5) if e < 0.5 else 1.0)
        self.q_scale = float(np.clip(self.q_scale * step, 1.0, self.cfg.adaptive_noise_max))


class Heave(Rewindable):
    """The sea state's heave, learned from the estimates (``adaptive_heave``): the heave
    prior's variance ``var_m2`` (m^2), starting at ``heave_sigma_m^2``. It survives
    re-initialisations (the water does not change)."""

    CONFIG = {"cfg": "configuration"}

    def __init__(self, cfg: FilterConfig):
        self.cfg = cfg
        self.var_m2 = cfg.heave_sigma_m ** 2
        self.steps = 0

    def update(self, x: np.ndarray, P: np.ndarray) -> None:
        """After each fused capture time, with the updated state.

        The heave prior (an Ornstein-Uhlenbeck process about ``down_mean_m``) also holds the
        pitch where the markers leave it confounded with the height (a row at one height),
        and through the pitch the position along the line of sight: a prior looser than the
        water makes that covariance conservative (unaided NEES along the line of sight ~0.2
        per degree of freedom at 5 cm against 2 cm of real heave). The variance moves
        towards ``(down - down_mean)^2 + P_down`` (the EM step for a process variance: what
        the estimate swings plus what it does not know) with gain
        max(``filter.advanced.heave_adapt_gain``, 1 / (``HEAVE_ADAPT_N0`` + n)), a running
        mean at first, then tracking; it stays within [``heave_scale_min``,
        ``heave_scale_max``] x ``heave_sigma_m`` (filter.advanced)."""
        if not self.cfg.adaptive_heave:
            return
        adv = self.cfg.advanced
        if P[D, D] > adv.heave_observed * self.var_m2:
            return  # the markers do not tell the height from the pitch: nothing to learn
        sample = (x[D] - self.cfg.down_mean_m) ** 2 + P[D, D]
        gain = max(adv.heave_adapt_gain, 1.0 / (HEAVE_ADAPT_N0 + self.steps))
        self.steps += 1
        v = (1.0 - gain) * self.var_m2 + gain * sample
        s2 = self.cfg.heave_sigma_m ** 2
        self.var_m2 = float(np.clip(v, adv.heave_scale_min ** 2 * s2, adv.heave_scale_max ** 2 * s2))


class TiltNoise(Rewindable):
    """Covariance matching of the autopilot's roll/pitch noise against the vision roll
    (``adaptive_attitude_noise``): the variance of ``attitude_tilt_sigma_rad`` is scaled by
    ``scale``."""

    CONFIG = {"cfg": "configuration"}

    def __init__(self, cfg: FilterConfig):
        self.cfg = cfg
        self.scale = 1.0
        self.steps = 0

    def update(self, f: Fix, fits: bool, a: AttitudeSample | None, aided: bool, x: np.ndarray,
               P: np.ndarray) -> None:
        """With each multi fix of a capture time (``fits``: it passes its gate against the
        prediction ``x``, ``P``; ``a`` the newest autopilot sample).

        Along the line of sight the body origin's position rests on the pitch (it swings
        fore and aft by its height below the markers times the pitch error), and pitch is
        what vision resolves worst (confounded with heave when the markers stand in a row);
        while aided it comes from the autopilot, whose real accuracy
        ``attitude_tilt_sigma_rad`` only guesses (white noise, a slowly varying error, a
        mounting misalignment). Roll is what vision resolves best (markers side by side):
        the difference between a multi fix's roll and the autopilot's (its newest sample,
        carried to the fix time with its roll rate) has the variance
        ``attitude_tilt_sigma_rad^2 scale`` plus the fix's own roll variance, so its NIS
        should average 1. ``scale`` (roll and pitch) follows it by stochastic approximation
        (each step a factor 1 + gain (NIS - 1), at most ``att_adapt_step_max``; the gain falls
        from 1 / ``ATT_ADAPT_N0`` to ``att_adapt_gain``), within [``att_scale_min``,
        ``att_scale_max``] (filter.advanced). Only fixes that pass their gate against the
        prediction count (a wrong pose must not teach it), and only while aided."""
        if not self.cfg.adaptive_attitude_noise or not aided or f.rpy_rad is None:
            return
        adv = self.cfg.advanced
        dt = f.t_s - a.t_s
        if abs(dt) > ATTITUDE_ADAPT_MAX_DT_S or not fits:
            return
        d = float(wrap_angle(f.rpy_rad[0] - (a.roll_rad - x[ROLL_BIAS] + a.rollspeed_radps * dt)))
        var = (self.cfg.attitude_tilt_sigma_rad ** 2 * self.scale + float(f.cov_pose[3, 3])
               + float(P[ROLL_BIAS, ROLL_BIAS]))
        r = d * d / var
        gain = max(adv.att_adapt_gain, 1.0 / (ATT_ADAPT_N0 + self.steps))
        self.steps += 1
        step = min(1.0 + gain * (r - 1.0), adv.att_adapt_step_max)
        self.scale = float(np.clip(self.scale * step, adv.att_scale_min, adv.att_scale_max))


class TiltBias(Rewindable):
    """``attitude_bias_auto``: switch the autopilot's tilt-bias states on when its roll is
    off the cameras'. ``sigma_rad``: the bias prior (rad), ``attitude_bias_sigma_rad`` until
    switched on, then ``filter.advanced.auto_bias_sigma_rad``; ``level``: the evidence,
    sums of w, w d, w d^2 and the count (d = multi-fix roll - autopilot roll, w = 1 / var)."""

    CONFIG = {"cfg": "configuration"}

    def __init__(self, cfg: FilterConfig):
        self.cfg = cfg
        self.sigma_rad = cfg.attitude_bias_sigma_rad
        self.level = [0.0, 0.0, 0.0, 0]

    def update(self, f: Fix, fits: bool, a: AttitudeSample | None, aided: bool,
               P: np.ndarray) -> str | None:
        """With each multi fix of a capture time (``fits``: it passes its gate against the
        prediction); returns the event to raise when it switches the bias on (and then widens
        P's bias block in place).

        Vision resolves roll well (markers side by side), so the weighted mean of
        (multi-fix roll - autopilot roll) over fixes that fit the prediction tells a board
        not levelled to the cameras (the ``level`` line of ``vispos check``); once it is
        over ``auto_bias_min_deg`` and 3 standard errors after ``auto_bias_min_fixes`` fixes
        (filter.advanced), the bias prior becomes ``auto_bias_sigma_rad`` and the filter
        learns roll and pitch bias from then on. Off, or with a bias prior configured, it
        does nothing."""
        if (not self.cfg.attitude_bias_auto or self.sigma_rad > 0.0 or not aided
                or f.rpy_rad is None or f.cov_pose is None or f.extra.get("ambiguous")):
            return None
        adv = self.cfg.advanced
        dt = f.t_s - a.t_s
        if abs(dt) > ATTITUDE_ADAPT_MAX_DT_S or not fits:
            return None
        d = float(wrap_angle(f.rpy_rad[0] - (a.roll_rad + a.rollspeed_radps * dt)))
        w = 1.0 / (float(f.cov_pose[3, 3]) + self.cfg.attitude_tilt_sigma_rad ** 2)
        lv = self.level
        lv[0] += w
        lv[1] += w * d
        lv[2] += w * d * d
        lv[3] += 1
        n = lv[3]
        if n < adv.auto_bias_min_fixes:
            return None
        mean = lv[1] / lv[0]
        scatter = max(lv[2] / lv[0] - mean * mean, 0.0) / (n - 1)
        se = max(np.sqrt(scatter), 1.0 / np.sqrt(lv[0]))
        if not (abs(mean) > np.deg2rad(adv.auto_bias_min_deg) and abs(mean) > 3.0 * se):
            return None
        self.sigma_rad = adv.auto_bias_sigma_rad
        P[ROLL_BIAS, ROLL_BIAS] = P[PITCH_BIAS, PITCH_BIAS] = adv.auto_bias_sigma_rad ** 2
        return (f"t={f.t_s:.2f} s: the cameras' roll reads {np.rad2deg(mean):+.2f} deg "
                f"(+-{np.rad2deg(se):.2f}) off the autopilot's over {n} multi fixes: its roll/pitch "
                f"bias is estimated from now on (prior {np.rad2deg(adv.auto_bias_sigma_rad):.2f} deg; "
                "filter.attitude_bias_auto)")


class GyroYawNoise(Rewindable):
    """Aided: the yaw-acceleration noise for the prediction to the next input, from the
    autopilot's Euler yaw rate (``adaptive_gyro_yaw_noise``). ``prev``: the previous
    sample's (t_s, rad/s); ``q``: the noise it implies (rad/s^2), None when unknown."""

    CONFIG = {"cfg": "configuration"}

    def __init__(self, cfg: FilterConfig):
        self.cfg = cfg
        self.prev: tuple[float, float] | None = None
        self.q: float | None = None

    def update(self, t_s: float, psi_dot: float) -> None:
        """With each autopilot sample (its Euler yaw rate ``psi_dot``, rad/s, at ``t_s``):
        the change of the measured yaw rate since the previous sample, less the gyro's own
        noise, over the interval (covariance matching on one difference), between
        ``yaw_accel_noise_radps2`` and ``yaw_accel_noise_aided_radps2``. A steady heading
        then keeps a steady covariance, and a hard turn still never gates the gyro away."""
        prev, self.prev = self.prev, (t_s, psi_dot)
        if (not self.cfg.adaptive_gyro_yaw_noise or prev is None
                or not 0.0 < t_s - prev[0] < self.cfg.advanced.attitude_fresh_s):
            self.q = None
            return
        dt = t_s - prev[0]
        d2 = (psi_dot - prev[1]) ** 2 - 2.0 * self.cfg.gyro_noise_radps ** 2
        q = np.sqrt(max(d2, 0.0) / dt)
        self.q = float(np.clip(q, self.cfg.yaw_accel_noise_radps2, self.cfg.yaw_accel_noise_aided_radps2))


class YawAccel(Rewindable):
    """Unaided: the yaw-acceleration noise the hull shows, from the multi fixes' yaw
    (``adaptive_yaw_accel``). ``fixes``: the last five (t_s, yaw, var) in a row; ``lags``:
    per lag (1: three consecutive yaws; 2: every other of five), the running means of the
    second difference's square, its claimed noise and its process coefficient, and their
    count (tuples: a rewind's copy must not share them); ``q2``: the learned density squared
    ((rad/s^2)^2 s), 0 until learned."""

    CONFIG = {"cfg": "configuration"}

    def __init__(self, cfg: FilterConfig):
        self.cfg = cfg
        self.fixes: list[tuple[float, float, float]] = []
        self.lags = ((0.0, 0.0, 0.0, 0), (0.0, 0.0, 0.0, 0))
        self.q2 = 0.0

    def learn(self, f: Fix) -> None:
        """With one multi fix a capture time that passed the consistency checks, fused or
        not (a heading the prediction lost, the case that matters, must still teach it).

        The second difference ``a`` of three yaws spaced ``d1``, ``d2`` (at most
        ``filter.advanced.yaw_learn_max_dt_s`` apart) has ``E[a^2] = c q^2 + k N``: ``c =
        2 / (3 dt)`` (dt = (d1 + d2) / 2) for a white yaw acceleration of density ``q``,
        ``N`` the noise the fixes' claimed yaw variances give it, ``k`` how much their real
        noise exceeds the claims. Running means (gain max(``yaw_learn_gain``, 1/n)) of it
        over three consecutive yaws (lag 1) and over every other of five (lag 2), where the
        noise part is ~16x smaller and a white acceleration's part 2x, give ``k`` at least
        (solved for a white acceleration; a smoother sea's part falls less from lag 1 to
        lag 2, and the true ``k`` is then larger still); ``q^2`` is then the lag-1
        covariance matching with the claimed noise times max(1, k). Where the claims hold,
        that is the plain lag-1 matching; where the fixes under-claim their yaw it does not
        read their excess as a rough sea. With k = 1
        always, a 20 % under-claim at 12-20 m (multi yaw sigma ~1 deg at 5 fps: a noise term
        ~4x the largest signal it may teach) raised the noise to its cap and left the heading
        twice as uncertain as its error. In a rough sea (rig2 blur, 10 deg/s yaw swings)
        0.05 rad/s^2 let the heading drift 6.7 deg over two frames without fixes and put an
        output 70 cm off at NEES 40."""
        if not self.cfg.adaptive_yaw_accel:
            return
        adv = self.cfg.advanced
        cur = (f.t_s, float(f.rpy_rad[2]), float(f.cov_pose[5, 5]))
        hist = self.fixes
        if hist and not 0.0 < cur[0] - hist[-1][0] <= adv.yaw_learn_max_dt_s:
            hist.clear()
        hist.append(cur)
        del hist[:-5]
        lags = []
        for lag, (*means, n) in zip((1, 2), self.lags, strict=True):
            if len(hist) >= 2 * lag + 1:
                sample = _second_difference(hist[-1 - 2 * lag], hist[-1 - lag], hist[-1])
                gain = max(adv.yaw_learn_gain, 1.0 / (n + 1))
                # unclipped: clipping would bias them
                means, n = [m + gain * (v - m) for m, v in zip(means, sample, strict=True)], n + 1
            lags.append((*means, n))
        self.lags = tuple(lags)
        (a1, n1, c1, k1), (a2, n2, c2, k2) = self.lags
        if not k1:
            return
        # how much the fixes' real noise exceeds their claims, at least: the two lags solved
        # with the process part halving from lag 1 to lag 2 (a white yaw acceleration)
        r = c2 / c1
        k = (r * a1 - a2) / (r * n1 - n2) if k2 and r * n1 != n2 else 1.0
        # covariance matching on lag 1, the claimed noise raised where it under-claims;
        # negative: the fixes' noise explains it all
        self.q2 = (a1 - max(1.0, k) * n1) / c1


def _second_difference(p1: tuple[float, float, float], p2: tuple[float, float, float],
                       p3: tuple[float, float, float]) -> tuple[float, float, float]:
    """(a^2, N, c) of three (t_s, yaw rad, var rad^2): the squared second difference
    (rad/s^2)^2, the noise the claimed variances give it, and the coefficient of q^2 in its
    expectation for a white yaw acceleration of density q (:meth:`YawAccel.learn`)."""
    (t1, y1, v1), (t2, y2, v2), (t3, y3, v3) = p1, p2, p3
    d1, d2 = t2 - t1, t3 - t2
    dt = 0.5 * (d1 + d2)
    a = (wrap_angle(y3 - y2) / d2 - wrap_angle(y2 - y1) / d1) / dt
    noise = (v3 / d2 ** 2 + v2 * (1.0 / d1 + 1.0 / d2) ** 2 + v1 / d1 ** 2) / dt ** 2
    return a * a, noise, 2.0 / (3.0 * dt)


class HeadingScatter(Rewindable):
    """How honest the fused frames' own headings are, from their scatter
    (``filter.heading.heading_budget``): their variances' scale and how long their errors last.

    The frame heading ``psi_f`` (a capture time's fixes alone, a flat prior) of two fused
    capture times ``lag`` apart differ by the heading's change, which the track's predictions
    between them say (their heading steps summed, not the updates', which follow the frames),
    plus the two frames' errors: ``d = psi_f(k) - psi_f(k - lag) - sum of the predicted
    steps``, variance ``v_k + v_(k-lag) + q`` (``q`` the predictions' growth of the heading
    variance) if the claims are honest and independent. The means of ``d^2 / variance`` over
    the last :data:`HEADING_SCATTER_WINDOW` capture times' pairs at lag 1 (``m1``) and at lag
    :data:`HEADING_SCATTER_LAG` (``mL``), each shrunk towards 1 with weight
    :data:`HEADING_SCATTER_N0`, are a variogram of the frames' errors: white errors give
    ``m1 = mL`` = how much their variance exceeds the claims; errors that last (the same
    corners a frame later: the markers move a fraction of a pixel) give ``m1 < mL``. For
    errors correlated by ``rho`` from one frame to the next, ``m1 / mL = (1 - rho) / (1 -
    rho^L)``; the variance scale is ``sill = mL / (1 - rho^L)`` (>= 1) and each frame's
    information is worth ``(1 - rho) / (1 + rho)`` of an independent one's (the long-run
    variance of the mean of an AR(1) series; ``rho`` 0 until both windows hold
    :data:`HEADING_SCATTER_MIN_PAIRS`). A pair across which the predicted heading moved more
    than the two frames' own sigma is left out: in a turn it would measure the motion model
    (a hard turn's gyro-integrated heading), not the frames. Both windows span the same
    last :data:`HEADING_SCATTER_WINDOW` capture times (a pair left out holds its place, as
    None), and each pair counts at most its 99.9 % quantile
    (:data:`HEADING_SCATTER_CLIP_PROBABILITY`): one frame 8.6 deg off at a claimed 1.0 (seed
    rig, 15 m) gave a lag-5 pair of 40 that outlived its lag-1 pairs in a window that skipped
    fewer pairs, and the ratio read as a correlation of 0.95: scale 10 and information
    factor 0.03 for 20 frames, every fix's noise x10 (that scene's NEES 0.42; aligned and
    bounded 0.51, the frames' own heading error / sigma 1.16). A single gross frame is the
    heading budget's confirmation test's to catch (Track.heading_var_supported), not the
    variogram's. On the long-range scenes at 11-16 m the frame
    headings' error / sigma had an rms of 1.4, 5 % beyond 3 sigma; a lone 0.6 m marker's
    frame headings at 10 m ran 2.4-7.8 deg off at a claimed 3, one sign for five frames.

    ``history``: the current track's (psi_f, v, summed predicted heading, summed predicted
    variance) per fused capture time with a frame heading; ``z1``, ``zL``: the windows
    (kept across starts: they describe the cameras and the range, not the track);
    ``pred_psi``, ``pred_q``: the sums of the track's predicted heading steps (rad) and
    heading-variance growth (rad^2)."""

    def __init__(self):
        self.history: list[tuple[float, float, float, float]] = []
        self.z1: list[float | None] = []
        self.zL: list[float | None] = []
        self.pred_psi = 0.0
        self.pred_q = 0.0

    def predicted(self, d_psi: float, d_var: float) -> None:
        """One prediction of the track: its heading step (rad) and heading-variance growth (rad^2)."""
        self.pred_psi += d_psi
        self.pred_q += max(d_var, 0.0)

    def observe(self, psi_f: float, v: float, continues: bool) -> None:
        """One fused capture time's frame heading ``psi_f`` (rad) and its variance ``v`` (rad^2);
        ``continues``: the previous fused capture time was of the same track (else the pairs
        start again)."""
        if not continues:
            self.history.clear()
        self.history.append((psi_f, v, self.pred_psi, self.pred_q))
        del self.history[:-(HEADING_SCATTER_LAG + 1)]
        for lag, window in ((1, self.z1), (HEADING_SCATTER_LAG, self.zL)):
            z = None
            if len(self.history) > lag:
                (p0, v0, s0, q0), (p1, v1, s1, q1) = self.history[-1 - lag], self.history[-1]
                # the heading moved more than the frames' noise: the pair would test the motion model
                if abs(s1 - s0) <= math.sqrt(v0 + v1):
                    d = float(wrap_angle(p1 - p0 - (s1 - s0)))
                    z = min(d * d / (v0 + v1 + (q1 - q0)), _scatter_clip())
            window.append(z)  # None: no pair at this lag this time; the windows span the same frames
            del window[:-HEADING_SCATTER_WINDOW]

    def forget_last(self) -> None:
        """A capture time without a usable frame heading: the pairs start again."""
        self.history.clear()

    @staticmethod
    def _mean(window: list[float | None]) -> float:
        n0 = HEADING_SCATTER_N0
        pairs = [z for z in window if z is not None]
        return (n0 + sum(pairs)) / (n0 + len(pairs))

    @staticmethod
    def _pairs(window: list[float | None]) -> int:
        return sum(z is not None for z in window)

    def rho(self) -> float:
        """The frames' heading errors' correlation from one frame to the next (0 .. 0.95)."""
        if min(self._pairs(self.z1), self._pairs(self.zL)) < HEADING_SCATTER_MIN_PAIRS:
            return 0.0  # a ratio of two means of a few pairs each is noise
        m1, mL = self._mean(self.z1), self._mean(self.zL)
        ratio = m1 / mL
        if ratio >= 1.0:
            return 0.0
        lag = HEADING_SCATTER_LAG
        lo, hi = 0.0, HEADING_SCATTER_MAX_RHO  # (1 - rho) / (1 - rho^lag) falls from 1 / lag... 1
        if (1.0 - hi) / (1.0 - hi ** lag) >= ratio:
            return hi
        for _ in range(40):
            mid = 0.5 * (lo + hi)
            if (1.0 - mid) / (1.0 - mid ** lag) > ratio:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    @property
    def scale(self) -> float:
        """The factor (>= 1) on the frames' heading variances and every fix's noise: the
        variogram's sill over the claims, where a window's pairs show that the claims are
        exceeded (:func:`_shows_excess`), else 1."""
        if not (_shows_excess(self.z1) or _shows_excess(self.zL)):
            return 1.0
        rho = self.rho()
        return max(1.0, self._mean(self.zL) / (1.0 - rho ** HEADING_SCATTER_LAG), self._mean(self.z1))

    @property
    def information_factor(self) -> float:
        """What one frame's heading information is worth against an independent frame's."""
        rho = self.rho()
        return (1.0 - rho) / (1.0 + rho)


# HeadingScatter: the windows (pairs per lag), the long lag (fused capture times), the prior's
# weight (pairs at scale 1) and the largest correlation it believes.
HEADING_SCATTER_WINDOW = 20
HEADING_SCATTER_LAG = 5
HEADING_SCATTER_N0 = 2.0
HEADING_SCATTER_MAX_RHO = 0.95
HEADING_SCATTER_MIN_PAIRS = 5
# HeadingScatter.scale: a window's pairs must exceed what honest claims give them at this
# probability (a one-sided test, 1 % false alarms per window) before the sill is believed
HEADING_SCATTER_TEST_PROBABILITY = 0.99
# each pair's squared distance counts at most its chi-square (1 dof) quantile at this
# probability: one gross frame (two pairs a lag) moves a window's mean by at most ~1, honest pairs by ~0.1 %
HEADING_SCATTER_CLIP_PROBABILITY = 0.999


def _scatter_clip() -> float:
    return chi2_threshold(1, HEADING_SCATTER_CLIP_PROBABILITY)


def _shows_excess(window: list[float | None]) -> bool:
    """Whether a window's pairs ``z = d^2 / variance`` exceed honest claims beyond chance:
    their sum beyond its :data:`HEADING_SCATTER_TEST_PROBABILITY` quantile under honest,
    white frame errors. Each ``z`` is then chi-square with 1 dof, but pairs that share a
    frame (neighbours at lag 1, pairs ``lag`` apart at the long lag) correlate by -1/2, so
    the sum of ``n`` has variance ~3 n, not 2 n: taken as ``g`` chi-square(``h``) with the
    same mean and variance (Satterthwaite), g = 3/2, h = 2 n / 3.

    Why a test: the windows' means (shrunk towards 1 by :data:`HEADING_SCATTER_N0`) scatter
    about 1 by chance (20 honest pairs: sigma ~0.4), and the sill takes only their excess
    (>= 1), so every fix's noise was raised by 1.3-2x where the frames were honest: the
    simulated docking's frame headings had error / sigma rms 0.77, yet the scale read up to 2.
    Tested, it stays 1 there; frames that under-claim their heading variance 2 / 3 / 4-fold
    pass it in 45 / 83 / 97 % of full windows. docs/faults.md "The heading scatter's test"."""
    pairs = [z for z in window if z is not None]
    if not pairs:
        return False
    g, h = 1.5, 2.0 * len(pairs) / 3.0
    return sum(pairs) > g * chi2_threshold(h, HEADING_SCATTER_TEST_PROBABILITY)


class ViewRepeats(Rewindable):
    """How many fused capture times in a row saw each marker from the same view
    (``filter.steps.view_repeats``): a per-marker fix (stereo, mono) whose corners lie within
    :data:`VIEW_SAME_PX` (mean, per image) of that marker's last fused fix of the same method
    repeats its view. The same view has the same errors: a corner's sub-pixel error is a
    function of where it falls on the pixel grid (pixel locking: two images' errors
    correlate by 0.65 cos(2 pi dx), measured on our renderer), zero correlation a quarter
    pixel apart, and what the optics and the corner finder add the same way frame after
    frame. A boat parked 12 m out in calm water repeated one view for 8 s and its track,
    averaging the copies, claimed a heading 6 times too sure (outputs 0.6-1 m off at NEES
    50-290). The k-th repeat's noise is scaled by ``1 + k``: n copies of one view then weigh
    ``1 + 1/2 + ... + 1/n`` (about ln n) frames instead of n. ``last``: (marker, method) ->
    (corners, repeats) of the last fused fix (replaced, never changed in place: a rewind
    keeps the old mapping)."""

    def __init__(self):
        self.last: dict[tuple, tuple[np.ndarray, int]] = {}

    @staticmethod
    def _key(f: Fix) -> tuple | None:
        return (f.marker_id, f.method) if f.method != "multi" else None

    @staticmethod
    def _corners(f: Fix) -> np.ndarray | None:
        ex = f.extra or {}
        if f.method == "stereo" and "corners_left_px" in ex and "corners_right_px" in ex:
            return np.concatenate([np.asarray(ex["corners_left_px"], float).reshape(-1, 2),
                                   np.asarray(ex["corners_right_px"], float).reshape(-1, 2)])
        if "corners_px" in ex:
            return np.asarray(ex["corners_px"], float).reshape(-1, 2)
        return None

    def repeats(self, f: Fix) -> int:
        """How many fused capture times before this one saw ``f``'s marker from ``f``'s view
        (0: a new view)."""
        key, c = self._key(f), self._corners(f)
        if key is None or c is None or key not in self.last:
            return 0
        c0, k = self.last[key]
        if c0.shape != c.shape or float(np.mean(np.linalg.norm(c - c0, axis=1))) >= VIEW_SAME_PX:
            return 0
        return k + 1

    def fused(self, fixes: list[Fix], repeats: dict[int, int]) -> None:
        """The fixes of a fused capture time, with their :meth:`repeats` counted at its start
        (``repeats``: id(fix) -> count): their views are the markers' last."""
        last = dict(self.last)
        for f in fixes:
            key, c = self._key(f), self._corners(f)
            if key is not None and c is not None:
                last[key] = (c, repeats[id(f)] if id(f) in repeats else self.repeats(f))
        self.last = last


# ViewRepeats: corners closer than this (px, mean) to the marker's last fused ones are its
# view again: a quarter pixel, where the pixel-locking correlation cos(2 pi dx) passes 0
VIEW_SAME_PX = 0.25


def yaw_accel_density(cfg: FilterConfig, aided: bool, gyro: GyroYawNoise, learned: YawAccel) -> float:
    """The white yaw-acceleration density (rad/s^2) of the next prediction. Aided, the yaw
    rate is measured, not assumed smooth: the gyro's (:class:`GyroYawNoise`), else
    ``yaw_accel_noise_aided_radps2`` (a hard turn is not gated away). Unaided,
    ``yaw_accel_noise_radps2``, raised (never lowered) to what the multi fixes' yaw shows
    (:class:`YawAccel`), at most the aided value."""
    q_yaw = cfg.yaw_accel_noise_radps2
    if not aided and learned.q2 > q_yaw * q_yaw:  # (a negative running mean: noise only)
        # a rough sea turns the hull faster than the configured noise allows
        q_yaw = min(math.sqrt(learned.q2), cfg.yaw_accel_noise_aided_radps2)
    if aided:
        q_yaw = gyro.q if gyro.q is not None else cfg.yaw_accel_noise_aided_radps2
    return q_yaw
