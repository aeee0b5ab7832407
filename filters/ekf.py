"""Navigation EKF in the dock frame, with gating before every update: the
public API (:class:`NavFilter`) and the orchestration of its parts.

The parts, one concept each (read them in this order)::

    state.py        the state vector (indices, frames) and the Rewindable base
    motion.py       how the state moves over dt (constant velocity, hull prior)
    measurement.py  what a fix measures (z, h, H, R), the Measurement record, the
                    iterated batch update (Joseph form)
    adapters.py     the online adapters (noise terms learned while running)
    association.py  which fixes belong together and which alternative to believe
    track.py        the track's state machine and how it starts
    steps.py        one frame as an ordered table of named steps
    history.py      late inputs: rewind and replay
    gating.py       chi-square gates
    kalman.py       x and P, the prediction and the autopilot's update

kalman.Kalman holds x and P and does the prediction and the autopilot's (linear, gated)
updates, with filterpy's arithmetic (it was filterpy's ExtendedKalmanFilter, whose import
cost the daemon 0.55 s of start-up); the fixes' update is our own iterated batch update
(measurement.batch_update): an EKF update relinearises once, and at range the prior's
heading uncertainty times the range dwarfs the measurement noise.

Measurements:

* per-marker fixes (``stereo``, ``mono_*``) and ``multi`` fixes: measurement.py;
* autopilot attitude (``attitude.csv`` / MAVLink ATTITUDE): roll and pitch plus their
  bias states; the body rates converted to an Euler yaw rate, measuring
  ``yaw_rate + gyro_bias``. The compass yaw is off by degrees near steel quays and is
  only fused when ``use_compass_yaw`` is set.

Per capture time, fixes that share corner measurements are not fused twice (that would
make the covariance lie). With ``fuse: per_marker`` (default) the stereo fix of each
marker is fused, and a mono fix where its marker has no stereo fix; the multi fix (same
corners) is then redundant and serves initialisation and the logs. With ``fuse: multi``
the multi fix is fused and covers every per-marker fix of its images. All fixes of one
capture time are gated one by one against the prior, checked together, then fused in
one iterated-EKF update (steps.py).

Why per-marker by default: two markers side by side leave pitch and height nearly
degenerate in a single-frame pose, and at 10 m the multi pose's error is far from
Gaussian (NEES ~12 for 3 dof in tests/test_fixes.py), while the per-marker body vectors
stay Gaussian and the filter brings its own attitude (autopilot roll/pitch, heading
history) to the joint solve.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vispos.config import FilterConfig
from vispos.filters import steps
from vispos.filters.adapters import (
    GyroYawNoise,
    HeadingScatter,
    Heave,
    ProcessNoise,
    TiltBias,
    TiltNoise,
    ViewRepeats,
    YawAccel,
    yaw_accel_density,
)
from vispos.filters.gating import chi2_threshold, gate
from vispos.filters.history import RANK, History
from vispos.filters.kalman import Kalman
from vispos.filters.measurement import PRIORITY, FixModel, Linearisation, batch_update
from vispos.filters.motion import motion_q, transition
from vispos.filters.state import (
    BIAS,
    DIM,
    PITCH,
    POSE_IDX,
    ROLL,
    TILT_BIAS,
    TILT_H,
    TIME_EPS_S,
    VD,
    VE,
    VN,
    YAW,
    YAWRATE,
    D,
    E,
    N,
    Rewindable,
    copy_value,
    residual,
)
from vispos.filters.track import (
    Starts,
    Track,
    flat_covered,
    flat_start_state,
    marker_start_state,
    multi_start_state,
    start_scale,
)
from vispos.geometry import wrap_angle
from vispos.records import AttitudeSample, Fix, GateRecord, NavEstimate

__all__ = ["FilterSnapshot", "NavFilter"]

# a fix stamped further than this from its frame's time is not of it (s)
MAX_FIX_FROM_FRAME_S = 1.0


def arc_factor(coverage: float) -> float:
    """The radial variance of the heading arc, in units of r^2 s2^2, that makes the reported
    2-D ellipse at probability ``coverage`` hold the position for every heading error up to
    the two-sided ``coverage`` quantile k of its sigma.

    A heading error of k sigma puts the position k tangent sigmas along the arc's tangent
    and k^2 r s2 / 2 inside it (small angles; the exact arc lies inside both): its NEES is
    k^2 + k^4 / (4 F) with a radial variance F r^2 s2^2 (the linear radial sigma taken as
    nil, the worst case), which equals the ellipse's chi-square (2 dof) quantile
    c = -2 ln(1 - coverage) for F = k^4 / (4 (c - k^2)): 9.8 at 0.999 (k = 3.29, c = 13.8).
    Never below 3/4, the arc's own variance (r^2 s2^2 / 2) plus its mean squared, which
    the moment-matched ellipse would report, which it is below a coverage of about 0.88.
    With 3/4 the 99.9 % ellipse held the arc only to 2.26 sigma (2.4 % of headings);
    outputs 1-2 m off at 11-17 m (their heading 2.3-2.4 sigma off) fell outside it.
    (k^2 is the 1-dof chi-square quantile at ``coverage``, c the 2-dof one.)"""
    k2, c = chi2_threshold(1, coverage), chi2_threshold(2, coverage)
    return max(0.75, k2 * k2 / (4.0 * (c - k2)))


@dataclasses.dataclass(frozen=True, slots=True)
class FilterSnapshot:
    """The filter's state before one input: what a rewind restores.

    ``x``, ``P``: the EKF state and covariance; ``own``: the NavFilter's own rewound
    attributes (its time, the latest autopilot sample, ...); ``parts``: each
    :class:`~vispos.filters.state.Rewindable` part's ``state()``, by attribute name."""

    x: np.ndarray
    P: np.ndarray
    own: dict
    parts: dict


class NavFilter:
    """The dock-frame EKF: feed frames of fixes and attitude samples in time order.

    ``markers_ned_m`` maps marker id -> marker centre in the dock frame (m).
    """

    # the filter's own attributes a rewind restores (its parts: every Rewindable attribute)
    _OWN_STATE = ("t_s", "last_attitude", "_anchor", "attitude_rejected")
    # attributes a rewind leaves as they are, with the reason
    _NOT_REWOUND = {
        "markers": "the map: configuration", "cfg": "configuration", "_priority": "configuration",
        "attitude_delay_s": "configuration", "_arc_factor": "configuration", "_ekf": "its x and P are in the snapshot",
        "model": "the map and configuration", "starts": "stateless (reads the parts)",
        "events": "reported as they happen; a replay raises only what differs (_apply)",
        "history": "the inputs a rewind replays",
        "attitude_bad": "counted on arrival, before the history",
        "attitude_too_late": "counted on arrival, before the history",
    }

    def __init__(self, markers_ned_m: dict[int, np.ndarray], settings: FilterConfig):
        self.markers = {int(k): np.asarray(v, float) for k, v in markers_ned_m.items()}
        self.cfg = settings
        self._priority = PRIORITY[settings.fuse]
        self._ekf = Kalman(DIM)
        self.model = FixModel(self.markers, settings)
        self.t_s: float | None = None  # the filter's time: the newest input fused (s)
        self.last_attitude: AttitudeSample | None = None
        self.events: list[str] = []  # human-readable filter events; the caller drains it
        self.attitude_rejected = 0  # autopilot measurements gated away
        self.attitude_bad = 0  # samples dropped for a non-finite value
        self.attitude_too_late = 0  # samples older than the history
        # horizontal centroid (NED, m) of the markers of the newest fused frame: the centre of
        # the arc a heading error swings the position along (see _arc_covariance)
        self._anchor: np.ndarray | None = None
        self._arc_factor = arc_factor(settings.advanced.arc_coverage)
        # seconds the autopilot's attitude is late (filter.attitude_delay_s)
        self.attitude_delay_s = settings.attitude_delay_s
        # the parts (Rewindable: a rewind restores each)
        self.track = Track(settings)
        self.noise = ProcessNoise(settings)
        self.heave = Heave(settings)
        self.tilt_noise = TiltNoise(settings)
        self.tilt_bias = TiltBias(settings)
        self.gyro = GyroYawNoise(settings)
        self.yaw_accel = YawAccel(settings)
        self.heading_scatter = HeadingScatter()
        self.view_repeats = ViewRepeats()
        self.starts = Starts(settings, self.model, self.events, lambda: self.last_attitude,
                             self._tilt_bias, self._gate_probability)
        self.history = History(settings.history_s, self._apply, self._snapshot, self._restore)

    # -- public -----------------------------------------------------------------
    @property
    def initialised(self) -> bool:
        """Whether there is a track (an estimate to report)."""
        return self.track.initialised

    @property
    def n_inits(self) -> int:
        return self.track.n_inits

    @property
    def reset_counter(self) -> int:
        """Track restarts so far (MAVLink ``reset_counter``): a new position need not
        continue the old one."""
        return self.track.reset_counter

    @property
    def replays(self) -> int:
        """Rewinds so far (late inputs fused in time order)."""
        return self.history.replays

    @property
    def q_scale(self) -> float:
        return self.noise.q_scale

    @property
    def att_scale(self) -> float:
        return self.tilt_noise.scale

    @property
    def bias_sigma_rad(self) -> float:
        return self.tilt_bias.sigma_rad

    @property
    def heave_var_m2(self) -> float:
        return self.heave.var_m2

    def process_attitude(self, a: AttitudeSample) -> None:
        """Fuse one autopilot attitude sample (roll/pitch, yaw rate, optional compass).

        A sample older than the newest input (but within ``history_s``) is fused in
        time order by rewinding and replaying; an older one is dropped (counted).
        ``attitude_delay_s``: a sample stamped t describes the hull at t - delay (the
        autopilot's estimate lags), and is fused there."""
        if not all(map(math.isfinite, (a.t_s, a.roll_rad, a.pitch_rad, a.yaw_rad, a.rollspeed_radps,
                                        a.pitchspeed_radps, a.yawspeed_radps))):
            # fused, one NaN made the covariance NaN for good (every later fix gated away)
            self.attitude_bad += 1
            if self.attitude_bad == 1:
                self.events.append(f"attitude sample with a non-finite value dropped ({a}); such "
                                   "samples are counted in attitude_bad")
            return
        if self.attitude_delay_s:
            a = dataclasses.replace(a, t_s=a.t_s - self.attitude_delay_s)
        self._input(a.t_s, ("attitude", a))

    def process_frame(self, t_s: float, fixes: list[Fix]) -> tuple[list[GateRecord], NavEstimate | None]:
        """Fuse the fixes of one frame captured at ``t_s``; return gate records and the estimate.

        The estimate is None while the filter is not initialised (and after
        the one ``lost`` record that ends a track). A frame older than the
        newest input but within ``filter.history_s`` is fused in time order:
        the filter rewinds to its saved state before that time and replays the
        buffered inputs after it, so the result is bit-identical to processing
        everything sorted; the estimate returned is then the newest one. Older
        frames are rejected with ``too_late`` records.

        Fixes captured before ``t_s`` (a right image from an earlier instant: a camera that
        missed a trigger delivers its last frame) are their own input at their own time,
        fused first (rewound into place when the filter is already past them, e.g. by the
        autopilot's samples up to ``t_s``); refused as out of order, they were lost.
        """
        if not math.isfinite(t_s):
            # a frame without a time is no frame: nothing of it is fused (the state untouched)
            return [steps.record(f, False, None, None, f"check time: its frame's time is {t_s}")
                    for f in fixes], None
        gates: list[GateRecord] = []
        if any(not abs(f.t_s - t_s) <= MAX_FIX_FROM_FRAME_S for f in fixes):
            # not of this frame (a corrupt log line, a stamp glitch): fused, a fix stamped
            # seconds ahead would carry the filter past every later frame
            keep = []
            for f in fixes:
                if abs(f.t_s - t_s) <= MAX_FIX_FROM_FRAME_S:
                    keep.append(f)
                else:
                    gates.append(steps.record(f, False, None, None, (
                        f"check time: stamped {f.t_s - t_s:+.3f} s from its frame's {t_s:.3f} s "
                        f"(more than {MAX_FIX_FROM_FRAME_S:g} s): not of this frame")))
            fixes = keep
        early = [f for f in fixes if f.t_s < t_s - TIME_EPS_S]
        if not early:
            g, est = self._input(t_s, ("frame", fixes))
            return gates + g, est
        for t_g in sorted({f.t_s for f in early}):
            gates += self._input(t_g, ("frame", [f for f in early if f.t_s == t_g]))[0]
        g, est = self._input(t_s, ("frame", [f for f in fixes if f.t_s >= t_s - TIME_EPS_S]))
        return gates + g, est

    # -- history: rewind and replay -------------------------------------------------
    def _input(self, t_s: float, item):
        key = (t_s, RANK[item[0]])
        if self.history.too_late(key):
            if item[0] == "attitude":
                self.attitude_too_late += 1
                return None
            newest = self.history.newest()
            return [steps.record(f, False, None, None,
                                 f"too_late: t {f.t_s:.3f} older than the {self.cfg.history_s:g} s "
                                 f"history (newest input {newest:.3f})") for f in item[1]], None
        out, newest_frame_out = self.history.input(key, item)
        if item[0] == "frame":
            return out[0], newest_frame_out[1]
        return None

    def _apply(self, key: tuple[float, int], item, reported: tuple[str, ...] = ()):
        """Process one input; returns (its output, the events it raised). ``reported``: the
        events this input raised when it was processed before a rewind; the caller has them
        already, so a replay raises only what differs (the same event twice in the run
        summary and the daemon's events.log was the bug)."""
        n0 = len(self.events)
        out = self._process_frame(key[0], item[1]) if item[0] == "frame" else \
            self._process_attitude(item[1])
        raised = tuple(self.events[n0:])
        if reported:
            left = list(reported)
            fresh = []
            for e in raised:
                if e in left:
                    left.remove(e)
                else:
                    fresh.append(e)
            del self.events[n0:]
            self.events.extend(fresh)
        return out, raised

    def _parts(self) -> dict[str, Rewindable]:
        return {k: v for k, v in vars(self).items() if isinstance(v, Rewindable)}

    def _snapshot(self) -> FilterSnapshot:
        """Everything a later input can change, for rewinds."""
        return FilterSnapshot(x=self._ekf.x.copy(), P=self._ekf.P.copy(),
                              own={k: copy_value(getattr(self, k)) for k in self._OWN_STATE},
                              parts={k: p.state() for k, p in self._parts().items()})

    def _restore(self, snap: FilterSnapshot) -> None:
        self._ekf.x, self._ekf.P = snap.x.copy(), snap.P.copy()
        for k, v in snap.own.items():
            setattr(self, k, copy_value(v))
        for k, p in self._parts().items():
            p.restore(snap.parts[k])

    # -- one input, in time order -----------------------------------------------------
    def _process_attitude(self, a: AttitudeSample) -> None:
        if not self.cfg.use_attitude:
            return
        self.last_attitude = a
        cphi, sphi = np.cos(a.roll_rad), np.sin(a.roll_rad)
        ctheta = max(np.cos(a.pitch_rad), 1e-3)
        psi_dot = (a.pitchspeed_radps * sphi + a.yawspeed_radps * cphi) / ctheta
        self.gyro.update(a.t_s, psi_dot)
        if not self.track.initialised or (self.t_s is not None and a.t_s < self.t_s - TIME_EPS_S):
            return
        self._predict(a.t_s)
        thr = self.cfg.gate_probability
        s2 = self.cfg.attitude_tilt_sigma_rad ** 2 * self.tilt_noise.scale
        # the autopilot reports roll + roll_bias, pitch + pitch_bias
        self._update(np.array([a.roll_rad, a.pitch_rad]), TILT_H, lambda x: TILT_H @ x,
                     np.diag([s2, s2]), thr, method="angles")
        H = np.zeros((1, DIM))
        H[0, YAWRATE] = 1.0
        H[0, BIAS] = 1.0
        self._update(np.array([psi_dot]), H, lambda x: H @ x,
                     np.array([[self.cfg.gyro_noise_radps ** 2]]), thr)
        if self.cfg.use_compass_yaw:
            self._update_linear(np.array([a.yaw_rad]), [YAW],
                                np.array([[self.cfg.compass_sigma_rad ** 2]]), thr)

    def _process_frame(self, t_s: float, fixes: list[Fix]) -> tuple[list[GateRecord], NavEstimate | None]:
        """One frame in time order: the steps of vispos.filters.steps.FRAME_STEPS, then
        the estimate at the newest time fused."""
        fr = steps.Frame(t_s, fixes)
        for step in steps.FRAME_STEPS:
            done = step(self, fr)
            if done is not None:
                return done
        if not self.track.initialised:  # its start refuted with nothing to restart from (confirm_start)
            return fr.gates, None
        # A skewed right image is fused at its own, later capture time: the estimate is the
        # state at the newest time fused, stamped with that time (never a later state
        # labelled with the earlier frame time).
        t_s = max(t_s, self.t_s)
        self._predict(t_s)
        status = self.track.status(t_s)
        if status == "ok" and self.track.lockout:
            # this frame's consistent fixes all disagree with the estimate (a teleport, a
            # bad start): do not vouch for it until the lock-out detector has decided
            status = "coasting"
        # fused at t_s, or a prediction from earlier fixes only (NavEstimate.fused)
        fused = bool(self.track.t_last_accept is not None and self.track.t_last_accept >= t_s)
        return fr.gates, self._estimate(t_s, status, fused)

    def _aided(self) -> bool:
        """The autopilot's attitude is being fused (a sample younger than filter.advanced.attitude_fresh_s)."""
        a = self.last_attitude
        return (self.cfg.use_attitude and a is not None and self.t_s is not None
                and self.t_s - a.t_s < self.cfg.advanced.attitude_fresh_s)

    def _gate_probability(self, method: str) -> float:
        by = self.cfg.gate_probability_by_method
        return by.get("mono" if method.startswith("mono") else method, self.cfg.gate_probability)

    # -- starts ---------------------------------------------------------------------
    def _initialise(self, t_s: float, f: Fix, fused_next: bool = True,
                    frame: list[Fix] | None = None) -> None:
        """Start a track at ``t_s`` from fix ``f`` (a multi fix or one marker's fix);
        ``fused_next``: the frame's fixes are fused into it next (track.start_scale);
        ``frame``: those fixes (for ``start_prior: flat``, track.flat_covered)."""
        scale = start_scale(self.cfg, fused_next)
        if f.method == "multi":
            x, P = multi_start_state(f, self.cfg, self.last_attitude, self._tilt_bias(), scale)
        else:
            x, P = marker_start_state(f, self.markers[f.marker_id], self.cfg, self.last_attitude,
                                      self._tilt_bias(), scale)
        if fused_next and self.cfg.advanced.start_prior == "flat" and flat_covered(f, frame or []):
            x, P = flat_start_state(f, x, self.cfg, self.last_attitude, self._tilt_bias())
        P[VN, VN] = P[VE, VE] = 1.0 ** 2
        P[VD, VD] = 0.0
        P[YAWRATE, YAWRATE] = np.deg2rad(10.0) ** 2
        P[BIAS, BIAS] = self.cfg.gyro_bias_sigma_radps ** 2
        # the autopilot's tilt bias belongs to the autopilot, not to the track: a restart
        # keeps what was learned (uncorrelated with the new start)
        x[TILT_BIAS], P[np.ix_(TILT_BIAS, TILT_BIAS)] = self._tilt_bias_state()
        x[YAW] = wrap_angle(x[YAW])
        self._ekf.x = x
        self._ekf.P = P
        self.t_s = t_s
        self.track.started(t_s)

    def _tilt_bias_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, 2x2 covariance) of the autopilot's roll/pitch bias (rad): the filter's while
        it has a track or had one, else the prior (0, ``attitude_bias_sigma_rad`` ^ 2)."""
        if self.track.n_inits > 0:
            return self._ekf.x[TILT_BIAS].copy(), self._ekf.P[np.ix_(TILT_BIAS, TILT_BIAS)].copy()
        return np.zeros(2), np.eye(2) * self.tilt_bias.sigma_rad ** 2

    def _tilt_bias(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variances) of the autopilot's roll and pitch bias (rad, rad^2)."""
        b, B = self._tilt_bias_state()
        return b, np.diag(B).copy()

    # -- prediction ---------------------------------------------------------------
    def _motion_q(self, dt: float) -> np.ndarray:
        """The horizontal motion's process noise over ``dt`` (s) now (before ``q_scale``)."""
        return motion_q(dt, self.cfg, yaw_accel_density(self.cfg, self._aided(), self.gyro, self.yaw_accel))

    def _predict(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if dt <= 0.0:
            return
        q_yaw = yaw_accel_density(self.cfg, self._aided(), self.gyro, self.yaw_accel)
        F, Q, a_d = transition(dt, self.cfg, q_yaw, self.noise.q_scale, self.heave.var_m2,
                               self.tilt_bias.sigma_rad)
        self._ekf.F = F
        self._ekf.Q = Q
        psi, p_yaw = self._ekf.x[YAW], self._ekf.P[YAW, YAW]
        self._ekf.predict()
        # heading.heading_budget: the heading's process noise grows the budget, and the
        # predicted heading steps say how the heading moved between frames (HeadingScatter)
        d_var = float(self._ekf.P[YAW, YAW] - p_yaw)
        d_psi = float(wrap_angle(self._ekf.x[YAW] - psi))
        self.track.heading_predicted(d_psi, d_var)
        self.heading_scatter.predicted(d_psi, d_var)
        self._ekf.x[D] += (1.0 - a_d) * self.cfg.down_mean_m
        self._ekf.x[YAW] = wrap_angle(self._ekf.x[YAW])
        self.t_s = t_s

    # -- updates --------------------------------------------------------------------
    def _batch_update(self, fixes: list[Fix], max_iter: int = 5, lin0: Linearisation | None = None) -> None:
        """One iterated-EKF update with all accepted fixes of a capture time
        (measurement.batch_update)."""
        self._ekf.x, self._ekf.P = batch_update(self._ekf.x.copy(), self._ekf.P.copy(), fixes, self.model,
                                                lin0=lin0, max_iter=max_iter)

    def _update(self, z, H, hx, R, probability, method: str = ""):
        """A gated EKF update for autopilot inputs (not fixes: they have no gate record)."""
        x = self._ekf.x
        y = residual(z, hx(x), method)
        S = H @ self._ekf.P @ H.T + R
        g = gate(y, S, probability)
        if not g.accepted:
            self.attitude_rejected += 1
            return g
        self._ekf.update(z, H, hx, R, lambda a, b: residual(a, b, method))
        self._ekf.x[YAW] = wrap_angle(self._ekf.x[YAW])
        self._ekf.P = 0.5 * (self._ekf.P + self._ekf.P.T)
        return g

    def _update_linear(self, z, idx, R, probability):
        H = np.zeros((len(idx), DIM))
        for r, c in enumerate(idx):
            H[r, c] = 1.0
        return self._update(z, H, lambda x: H @ x, R, probability, method="angles")

    # -- outputs --------------------------------------------------------------------
    def _marker_centroid(self, fixes: list[Fix]) -> np.ndarray | None:
        ids = set()
        for f in fixes:
            ids |= set(f.marker_id) if isinstance(f.marker_id, tuple) else {f.marker_id}
        pts = [self.markers[i][:2] for i in ids if i in self.markers]
        return np.mean(pts, axis=0) if pts else None

    def _arc_covariance(self, x: np.ndarray, P: np.ndarray) -> np.ndarray:
        """2x2 horizontal covariance (m^2) of the position's second-order heading term.

        The markers fix the body's range and bearing to them, so a heading error d swings
        the position along a circle about them, radius r; the linear covariance is its
        tangent, and the true position lies r (1 - cos d) ~ r d^2 / 2 inside it, towards the
        markers. Reported along the radius as ``arc_factor(filter.advanced.arc_coverage)``
        r^2 s2^2 (s2 the heading variance; the estimate is not moved): with it, the reported
        ellipse at that probability holds the position for a heading error up to that
        quantile of its own sigma (see :func:`arc_factor`). Negligible while the heading is
        held (0.3 mm at 5 m and 0.3 deg); with one marker and no gyro the heading can wander
        by 10 degrees, and the tangent then put the truth 7 cm outside a 1 cm wide ellipse
        (unaided decoy scene: NEES 31). (``filter.steps.arc_covariance``.)"""
        if self._anchor is None or not self.cfg.steps.arc_covariance:
            return np.zeros((2, 2))
        d = self._anchor - x[[N, E]]
        r2 = float(d @ d)
        if r2 < 1e-12:
            return np.zeros((2, 2))
        u = d / np.sqrt(r2)
        return self._arc_factor * r2 * float(P[YAW, YAW]) ** 2 * np.outer(u, u)

    def _estimate(self, t_s: float, status: str, fused: bool = True) -> NavEstimate:
        x, P = self._ekf.x, self._ekf.P
        P = P.copy()
        P[:2, :2] += self._arc_covariance(x, P)
        cov_pose = P[np.ix_(POSE_IDX, POSE_IDX)].copy()
        return NavEstimate(t_s=t_s, p_ned_m=x[[N, E, D]].copy(), v_ned_mps=x[[VN, VE, VD]].copy(),
                           roll_rad=float(x[ROLL]), pitch_rad=float(x[PITCH]), yaw_rad=float(x[YAW]),
                           cov_ned_m2=P[:3, :3].copy(), yaw_var_rad2=float(P[YAW, YAW]),
                           cov_pose=cov_pose, status=status, reset_counter=self.reset_counter,
                           cov_v_ned_m2ps2=self._velocity_cov(P), fused=fused)

    def _velocity_cov(self, P: np.ndarray) -> np.ndarray:
        """3x3 NED velocity covariance; the vertical velocity is not a state (reported 0), so
        its variance is the heave process's: 2 (heave_sigma_m / heave_time_s)^2."""
        C = P[np.ix_([VN, VE, VD], [VN, VE, VD])].copy()
        C[2, :] = C[:, 2] = 0.0
        C[2, 2] = 2.0 * self.heave.var_m2 / self.cfg.heave_time_s ** 2
        return C
