"""Navigation EKF in the dock frame, on filterpy, with gating before every update.

Why one module of ~1560 lines: the filter, its track manager, the online adapters and
the association logic are still one class (NavFilter). The split (state, measurement
models, motion, history, adapters, association, track; this module the public API) is
the next step of issue 23; FilterSnapshot and tests/test_architecture.py guard it.

State (dock NED, body FRD)::

    0 north_m   1 east_m   2 down_m
    3 vn_mps    4 ve_mps   5 vd_mps
    6 yaw_rad   7 yaw_rate_radps
    8 roll_rad  9 pitch_rad
    10 gyro_bias_radps   (bias of the autopilot's Euler yaw rate)
    11 att_roll_bias_rad  12 att_pitch_bias_rad   (the autopilot's roll/pitch minus the
       vision body's: a mounting misalignment, a slowly varying AHRS error)

Motion model: constant velocity in north/east (white acceleration noise),
constant yaw rate (white yaw acceleration), heave, roll and pitch
mean-reverting around the waterline (``down_mean_m``) and level trim with the
configured wave amplitudes and time constants (a floating hull does not drift
in height or tilt; the heave's variance is learned where the markers observe
the height, ``adaptive_heave``), a random-walk gyro bias, and the autopilot's roll/pitch bias
as a slow Gauss-Markov process (``attitude_bias_sigma_rad``, ``attitude_bias_time_s``). The vertical velocity state is
kept for the log format and is always 0.

Measurements:

* per-marker fixes (``stereo``, ``mono_*``): the marker centre in the body
  frame, ``h(x) = R_body<-ned(roll, pitch, yaw) (c_marker - p)``, and for a
  stereo fix (``fuse_marker_yaw``) also the body yaw its marker's orientation
  gives, ``h(x) = yaw`` (see :meth:`NavFilter._fuses_yaw`). Because the
  full 3-D attitude enters, roll and pitch from waves level each observation:
  they are states, fed by the autopilot's attitude when it is available and
  otherwise observed through the markers (several markers in view, or one
  marker over time).
* ``multi`` fixes: the full body pose (north, east, down, roll, pitch, yaw).
* autopilot attitude (``attitude.csv`` / MAVLink ATTITUDE): roll and pitch
  plus their bias states; the body rates converted to an Euler yaw rate, measuring
  ``yaw_rate + gyro_bias``. The compass yaw is off by degrees near steel
  quays and is only fused when ``use_compass_yaw`` is set.

Per capture time, fixes that share corner measurements are not fused twice
(that would make the covariance lie). With ``fuse: per_marker`` (default) the
stereo fix of each marker is fused, and a mono fix where its marker has no
stereo fix; the multi fix (same corners) is then redundant and serves
initialisation and the logs. With ``fuse: multi`` the multi fix is fused and
covers every per-marker fix of its images. Covered fixes get a gate record
with ``reason = "redundant: ..."`` and their NIS against the prior. All fixes
of one capture time are gated one by one against the prior, checked together
(one that grossly disagrees with the rest is kept out, :meth:`NavFilter._inconsistent`), then
fused in one iterated-EKF update (relinearised around the updated state: at range the
prior's heading uncertainty times the range dwarfs the measurement noise).

Inputs may arrive late: the filter keeps ``history_s`` of inputs with the state
before each, rewinds and replays (bit-identical to sorted processing). A
lock-out detector re-initialises when consistent multi-marker fixes are all
gated away for ``lockout_frames`` frames.

Why per-marker by default: two markers side by side leave pitch and height
nearly degenerate in a single-frame pose, and at 10 m the multi pose's error
is far from Gaussian (NEES ~12 for 3 dof in tests/test_fixes.py), while the
per-marker body vectors stay Gaussian and the filter brings its own attitude
(autopilot roll/pitch, heading history) to the joint solve.
"""

from __future__ import annotations

import bisect
import dataclasses
import math

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from vispos.config import FilterConfig
from vispos.filters.gating import GateResult, chi2_threshold, gate, nis
from vispos.geometry import ned_from_body_rpy, rot_x, rot_y, rot_z, wrap_angle
from vispos.records import AttitudeSample, Fix, GateReason, GateRecord, NavEstimate
from vispos.validity import check_finite, check_shape

N, E, D, VN, VE, VD, YAW, YAWRATE, ROLL, PITCH, BIAS, ROLL_BIAS, PITCH_BIAS = range(13)
DIM = 13
TILT_BIAS = [ROLL_BIAS, PITCH_BIAS]
POSE_IDX = [N, E, D, ROLL, PITCH, YAW]
JACOBIAN_STEP_RAD = 1e-6  # central-difference step of the attitude columns of H
_RANK = {"attitude": 0, "frame": 1}
# Named constants, not configuration (the decision limits and adaptation rates that are
# tuning live in the config: filter.advanced, documented in config/thesis.yaml):
MAX_FIX_FROM_FRAME_S = 1.0  # a fix stamped further than this from its frame's time is not of it
# the autopilot sample compared with a multi fix (adaptive tilt noise) is at most this old (s)
ATTITUDE_ADAPT_MAX_DT_S = 0.1
# the stochastic approximations' warm-up: the n-th step's gain is at least 1 / (N0 + n), a
# running mean at first, then the configured tracking gain (filter.advanced.*_gain)
ATT_ADAPT_N0 = 2
HEAVE_ADAPT_N0 = 10
TIME_EPS_S = 1e-9  # times closer than this are the same instant (float rounding of sums)


def _coverage(f: Fix) -> set[tuple[str, int]]:
    if f.method == "multi":
        return {(c, i) for c in f.extra.get("cameras", ("left", "right")) for i in f.marker_id}
    if f.method == "stereo":
        return {("left", f.marker_id), ("right", f.marker_id)}
    return {(f.method.removeprefix("mono_"), f.marker_id)}


# Which fix of a frame is fused when several share corners (lower first).
PRIORITY = {
    "per_marker": {"stereo": 0, "mono_left": 1, "mono_right": 1, "multi": 2},
    "multi": {"multi": 0, "stereo": 1, "mono_left": 2, "mono_right": 2},
}
_POSE_H = np.zeros((6, DIM))
for _r, _c in enumerate(POSE_IDX):
    _POSE_H[_r, _c] = 1.0
_YAW_H = np.zeros((1, DIM))
_YAW_H[0, YAW] = 1.0
_TILT_H = np.zeros((2, DIM))  # the autopilot's roll and pitch: the body's plus its bias
_TILT_H[0, ROLL] = _TILT_H[0, ROLL_BIAS] = _TILT_H[1, PITCH] = _TILT_H[1, PITCH_BIAS] = 1.0


def _block_diag(blocks: list[np.ndarray]) -> np.ndarray:
    n = sum(len(b) for b in blocks)
    out = np.zeros((n, n))
    k = 0
    for b in blocks:
        out[k:k + len(b), k:k + len(b)] = b
        k += len(b)
    return out


@dataclasses.dataclass(frozen=True, slots=True)
class FilterSnapshot:
    """The filter's state before one input, by name: what a rewind restores.

    ``x``, ``P``: the EKF state and covariance; every other field is the NavFilter
    attribute of the same name (the track, the adaptive terms and their evidence).
    A new attribute that later inputs change must be added here, or to
    NavFilter._NOT_REWOUND with its reason: tests/test_filter.py fails otherwise,
    since a forgotten term breaks the bit-identical replay of late inputs."""

    x: np.ndarray
    P: np.ndarray
    t_s: float | None
    initialised: bool
    n_inits: int
    t_last_accept: float | None
    accepted_since_init: int
    t_first_fix: float | None
    last_attitude: AttitudeSample | None
    _lockout: list
    attitude_rejected: int
    q_scale: float
    _nis_ewma: float
    _gyro_prev: tuple[float, float] | None
    _q_yaw_gyro: float | None
    t_last_fixes: float | None
    att_scale: float
    _att_steps: int
    _anchor: np.ndarray | None
    bias_sigma_rad: float
    _level: list
    heave_var_m2: float
    _heave_steps: int
    _yaw_fixes: list
    _q2_yaw_fix: float
    _q2_yaw_steps: int


_STATE_ATTRS = tuple(f.name for f in dataclasses.fields(FilterSnapshot) if f.name not in ("x", "P"))


def _copy_state(v):
    """A copy of one state attribute that later changes to the original cannot reach."""
    if isinstance(v, list):
        return list(v)
    if isinstance(v, np.ndarray):
        return v.copy()
    return v


class NavFilter:
    """The dock-frame EKF: feed frames of fixes and attitude samples in time order.

    ``markers_ned_m`` maps marker id -> marker centre in the dock frame (m).
    """

    # attributes a rewind leaves as they are, with the reason (the rest: FilterSnapshot)
    _NOT_REWOUND = {
        "markers": "the map: configuration", "cfg": "configuration", "_priority": "configuration",
        "_adv": "configuration (filter.advanced)",
        "attitude_delay_s": "configuration", "_ekf": "its x and P are in the snapshot",
        "events": "reported as they happen; a replay raises only what differs (_apply_logged)",
        "_history": "the inputs a rewind replays",
        "attitude_bad": "counted on arrival, before the history",
        "attitude_too_late": "counted on arrival, before the history",
        "replays": "counts the rewinds themselves",
    }

    def __init__(self, markers_ned_m: dict[int, np.ndarray], settings: FilterConfig):
        self.markers = {int(k): np.asarray(v, float) for k, v in markers_ned_m.items()}
        self.cfg = settings
        self._adv = settings.advanced  # the decision limits and adaptation rates (filter.advanced)
        self._priority = PRIORITY[settings.fuse]
        self._ekf = ExtendedKalmanFilter(dim_x=DIM, dim_z=3)
        self.initialised = False
        self.t_s: float | None = None
        self.n_inits = 0
        self.t_last_accept: float | None = None
        self.t_last_fixes: float | None = None  # newest frame time with a usable fix (fused or not)
        self.accepted_since_init = 0
        self.t_first_fix: float | None = None
        self.last_attitude: AttitudeSample | None = None
        self._lockout: list[Fix] = []
        self.events: list[str] = []  # human-readable filter events; the caller drains it
        self.attitude_rejected = 0
        self.attitude_bad = 0  # samples dropped for a non-finite value
        # the hull's yaw acceleration seen by the fused multi fixes (unaided yaw noise)
        self._yaw_fixes: list[tuple[float, float, float]] = []  # last two (t, yaw, var)
        self._q2_yaw_fix = 0.0  # running (rad/s^2)^2, 0 until learned
        self._q2_yaw_steps = 0
        self.attitude_too_late = 0
        self.replays = 0
        # adaptive process noise (covariance matching): Q is scaled by q_scale >= 1, which
        # follows the running NIS per degree of freedom of the fused fixes
        self.q_scale = 1.0
        self._nis_ewma = 1.0
        # adaptive autopilot tilt noise: the variance of attitude_tilt_sigma_rad is scaled by
        # att_scale, which follows the roll NIS of the multi fixes against the prediction
        self.att_scale = 1.0
        self._att_steps = 0
        # horizontal centroid (NED, m) of the markers of the newest fused frame: the centre of
        # the arc a heading error swings the position along (see _estimate)
        self._anchor: np.ndarray | None = None
        # aided: the autopilot's previous Euler yaw rate (t_s, rad/s) and the yaw-acceleration
        # noise its change implies (rad/s^2), used for the prediction to the next input
        self._gyro_prev: tuple[float, float] | None = None
        self._q_yaw_gyro: float | None = None
        # ((t_s, rank), ("frame", fixes) | ("attitude", sample), FilterSnapshot before it,
        # the events it raised), in order
        self._history: list = []
        # seconds the autopilot's attitude is late (filter.attitude_delay_s)
        self.attitude_delay_s = settings.attitude_delay_s
        # the autopilot's tilt-bias prior (rad): attitude_bias_sigma_rad, or filter.advanced.auto_bias_sigma_rad
        # once attitude_bias_auto has seen its roll off the cameras'; the evidence so far:
        # sums of w, w d, w d^2 and the count, d = multi-fix roll - autopilot roll, w = 1 / var
        self.bias_sigma_rad = settings.attitude_bias_sigma_rad
        self._level = [0.0, 0.0, 0.0, 0]
        # adaptive sea state: the heave prior's variance (m^2) learned from the estimates
        # (adaptive_heave), and the number of fused frames it has seen
        self.heave_var_m2 = settings.heave_sigma_m ** 2
        self._heave_steps = 0

    # -- public -----------------------------------------------------------------
    @property
    def reset_counter(self) -> int:
        return max(self.n_inits - 1, 0)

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
            return [self._record(f, False, None, None, f"check time: its frame's time is {t_s}")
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
                    gates.append(self._record(f, False, None, None, (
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
        # canonical order: by time, autopilot samples before a frame of the same time (as
        # the pipeline feeds them), then arrival order
        key = (t_s, _RANK[item[0]])
        hist = self._history
        if not hist or key >= hist[-1][0]:
            out = self._apply_logged(key, item)
            self._trim_history()
            return out
        newest = hist[-1][0][0]
        if t_s < newest - self.cfg.history_s or key < hist[0][0]:
            if item[0] == "attitude":
                self.attitude_too_late += 1
                return None
            return [self._record(f, False, None, None,
                                 f"too_late: t {f.t_s:.3f} older than the {self.cfg.history_s:g} s "
                                 f"history (newest input {newest:.3f})") for f in item[1]], None
        # late but within the history: rewind to the state before the first later input
        i = bisect.bisect_right([h[0] for h in hist], key)
        later = hist[i:]
        del hist[i:]
        self._restore(later[0][2])
        out = self._apply_logged(key, item)
        last_frame_out = out
        for k_h, it, _, reported in later:
            o = self._apply_logged(k_h, it, reported)
            if it[0] == "frame":
                last_frame_out = o
        self.replays += 1
        if item[0] == "frame":
            return out[0], last_frame_out[1]
        return None

    def _apply_logged(self, key: tuple[float, int], item, reported: tuple[str, ...] = ()):
        """Process one input and keep it in the history with the state before it and the
        events it raised. ``reported``: the events this input raised when it was processed
        before a rewind; the caller has them already, so a replay raises only what differs
        (the same event twice in the run summary and the daemon's events.log was the bug)."""
        snap = self._snapshot()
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
        self._history.append((key, item, snap, raised))
        return out

    def _trim_history(self) -> None:
        hist = self._history
        cut = hist[-1][0][0] - self.cfg.history_s
        k = 0
        while k < len(hist) - 1 and hist[k][0][0] < cut:
            k += 1
        if k:
            del hist[:k]

    def _snapshot(self) -> FilterSnapshot:
        """Everything a later input can change, by name (FilterSnapshot), for rewinds."""
        return FilterSnapshot(x=self._ekf.x.copy(), P=self._ekf.P.copy(),
                              **{name: _copy_state(getattr(self, name)) for name in _STATE_ATTRS})

    def _restore(self, snap: FilterSnapshot) -> None:
        self._ekf.x, self._ekf.P = snap.x.copy(), snap.P.copy()
        for name in _STATE_ATTRS:
            setattr(self, name, _copy_state(getattr(snap, name)))

    # -- one input, in time order -----------------------------------------------------
    def _process_attitude(self, a: AttitudeSample) -> None:
        if not self.cfg.use_attitude:
            return
        self.last_attitude = a
        cphi, sphi = np.cos(a.roll_rad), np.sin(a.roll_rad)
        ctheta = max(np.cos(a.pitch_rad), 1e-3)
        psi_dot = (a.pitchspeed_radps * sphi + a.yawspeed_radps * cphi) / ctheta
        self._gyro_yaw_noise(a.t_s, psi_dot)
        if not self.initialised or (self.t_s is not None and a.t_s < self.t_s - TIME_EPS_S):
            return
        self._predict(a.t_s)
        thr = self.cfg.gate_probability
        s2 = self.cfg.attitude_tilt_sigma_rad ** 2 * self.att_scale
        # the autopilot reports roll + roll_bias, pitch + pitch_bias
        self._update(np.array([a.roll_rad, a.pitch_rad]), _TILT_H, lambda x: _TILT_H @ x,
                     np.diag([s2, s2]), thr, method="angles")
        H = np.zeros((1, DIM))
        H[0, YAWRATE] = 1.0
        H[0, BIAS] = 1.0
        self._update(np.array([psi_dot]), H, lambda x: H @ x,
                     np.array([[self.cfg.gyro_noise_radps ** 2]]), thr)
        if self.cfg.use_compass_yaw:
            self._update_linear(np.array([a.yaw_rad]), [YAW],
                                np.array([[self.cfg.compass_sigma_rad ** 2]]), thr)

    def _gyro_yaw_noise(self, t_s: float, psi_dot: float) -> None:
        """The yaw-acceleration noise for the prediction to this gyro sample and on to the
        next input: the change of the measured yaw rate since the previous sample, less the
        gyro's own noise, over the interval (covariance matching on one difference), between
        ``yaw_accel_noise_radps2`` and ``yaw_accel_noise_aided_radps2``. A steady heading
        then keeps a steady covariance, and a hard turn still never gates the gyro away."""
        prev, self._gyro_prev = self._gyro_prev, (t_s, psi_dot)
        if prev is None or not 0.0 < t_s - prev[0] < self._adv.attitude_fresh_s:
            self._q_yaw_gyro = None
            return
        dt = t_s - prev[0]
        d2 = (psi_dot - prev[1]) ** 2 - 2.0 * self.cfg.gyro_noise_radps ** 2
        q = np.sqrt(max(d2, 0.0) / dt)
        self._q_yaw_gyro = float(np.clip(q, self.cfg.yaw_accel_noise_radps2,
                                         self.cfg.yaw_accel_noise_aided_radps2))

    def _process_frame(self, t_s: float, fixes: list[Fix]) -> tuple[list[GateRecord], NavEstimate | None]:
        gates: list[GateRecord] = []
        order = sorted(range(len(fixes)), key=lambda i: (self._priority.get(fixes[i].method, 9), i))
        if self.t_s is not None and t_s < self.t_s - TIME_EPS_S:
            for f in fixes:
                gates.append(self._record(f, False, None, None,
                                          f"out_of_order: t {f.t_s:.3f} < filter time {self.t_s:.3f}"))
            return gates, None
        # consistency checks (vispos/fixes/checks.py) were run by the FixMaker; a fix from a
        # log is checked for non-finite values again here (hostile input never reaches the EKF)
        usable = []
        for f in fixes:
            why = f.extra.get("check_failed") or check_shape(f) or check_finite(f)
            if why:
                gates.append(self._record(f, False, None, None, f"check {why}"))
            else:
                usable.append(f)
        if len(usable) < len(fixes):
            fixes = usable
            order = sorted(range(len(fixes)), key=lambda i: (self._priority.get(fixes[i].method, 9), i))
        if fixes and self.t_first_fix is None:
            self.t_first_fix = t_s

        if self.initialised:
            self._predict(t_s)
            est = self._status_check(t_s)
            if est is not None and est.status == "lost":
                for f in fixes:
                    gates.append(self._record(f, False, None, None, "lost: filter reset"))
                self._reset()
                return gates, est
            fixes = self._one_camera_of_unsynchronised(fixes, gates)
            order = sorted(range(len(fixes)), key=lambda i: (self._priority.get(fixes[i].method, 9), i))
            resumed = self._restart_if_stale(t_s, [fixes[i] for i in order])
        else:
            resumed = False
            if any(f.extra.get("unsynchronised") for f in fixes):
                for f in fixes:
                    if f.extra.get("unsynchronised"):
                        gates.append(self._record(f, False, None, None, "unsynchronised pair: no "
                                                  "prediction yet to tell which camera is right"))
                fixes = [f for f in fixes if not f.extra.get("unsynchronised")]
                order = sorted(range(len(fixes)), key=lambda i: (self._priority.get(fixes[i].method, 9), i))
        if fixes:
            self.t_last_fixes = t_s if self.t_last_fixes is None else max(self.t_last_fixes, t_s)

        if not self.initialised:
            init_fix = self._choose_init(t_s, [fixes[i] for i in order])
            if init_fix is None:
                for f in fixes:
                    gates.append(self._record(f, False, None, None, "waiting for initialisation"))
                return gates, None
            self._initialise(t_s, init_fix)

        used: set[tuple[str, int]] = set()
        # fixes of one capture time are fused together; a skewed right image is a later group
        groups: dict[float, list[int]] = {}
        for i in sorted(order, key=lambda i: fixes[i].t_s):
            groups.setdefault(fixes[i].t_s, []).append(i)
        for t_g, idxs in groups.items():
            if t_g < self.t_s - TIME_EPS_S:
                for i in idxs:
                    gates.append(self._record(fixes[i], False, None, None,
                                              f"out_of_order: t {t_g:.3f} < filter time {self.t_s:.3f}"))
                continue
            self._predict(t_g)
            x0, P0 = self._ekf.x.copy(), self._ekf.P.copy()
            lin0 = _Linearisation(x0)
            P_m = self._manoeuvre_prior(t_g, [fixes[i] for i in idxs], P0, lin0)
            if P_m is not None:
                P0 = P_m
                self._ekf.P = P_m.copy()
            batch: list[tuple[Fix, GateResult]] = []
            nis_centre: list[float] = []  # per fused fix, per dof, without a fused yaw
            centres: list[tuple] = []  # per fused fix: (y, H, R) of its marker centre (or pose)
            yaw_multi: Fix | None = None
            for i in idxs:
                f = fixes[i]
                if f.method not in self._priority:
                    gates.append(self._record(f, False, None, None, f"unknown method {f.method!r}"))
                    continue
                if f.method != "multi" and f.marker_id not in self.markers:
                    gates.append(self._record(f, False, None, None, "marker not in map"))
                    continue
                if f.method == "multi":
                    f = self._resolve_by_prediction(f, x0, P0, lin0)
                cov = _coverage(f)
                z, H, h, R = self._fix_model(f, lin0)
                y = _residual(z, h, f.method)
                S = H @ P0 @ H.T + R
                p_gate = self._gate_probability(f.method)
                if f.method == "multi":
                    self._adapt_attitude_noise(f, y, S, p_gate)
                    self._detect_tilt_bias(f, y, S, p_gate)
                    if yaw_multi is None and not f.extra.get("ambiguous"):
                        # it passed the checks; not its gate: a heading the prediction lost
                        # (the case that matters) must still teach the yaw noise
                        yaw_multi = f
                if cov & used:
                    gates.append(self._record(
                        f, False, nis(y, S), chi2_threshold(len(z), p_gate),
                        "redundant: its corners are in a fused fix of this frame"))
                    continue
                g = gate(y, S, p_gate)
                if not g.accepted:
                    gates.append(self._record(f, False, g.nis, g.threshold, g.reason))
                    continue
                used |= cov
                batch.append((f, g))
                # a stereo fix with its marker yaw: the centre's NIS alone
                nis_centre.append(nis(y[:3], S[:3, :3]) / 3.0 if len(z) == 4 else g.nis / len(z))
                centres.append((y[:3], H[:3], R[:3, :3]) if len(z) == 4 else (y, H, R))
            if yaw_multi is not None:
                self._learn_yaw_accel(yaw_multi)
            if len(batch) > 1:
                dropped = self._inconsistent(centres, P0)
                for k, why in dropped.items():
                    f, g = batch[k]
                    gates.append(self._record(f, False, g.nis, g.threshold, why))
                batch = [b for k, b in enumerate(batch) if k not in dropped]
                nis_centre = [v for k, v in enumerate(nis_centre) if k not in dropped]
                centres = [c for k, c in enumerate(centres) if k not in dropped]
                dropped = self._lone_monos_off_the_rest(batch, centres, x0, P0)
                for k, why in dropped.items():
                    f, g = batch[k]
                    gates.append(self._record(f, False, g.nis, g.threshold, why))
                batch = [b for k, b in enumerate(batch) if k not in dropped]
                nis_centre = [v for k, v in enumerate(nis_centre) if k not in dropped]
                centres = [c for k, c in enumerate(centres) if k not in dropped]
            if batch:
                gap = None if self.t_last_accept is None else t_g - self.t_last_accept
                if gap is not None and gap > 2.0 * self.cfg.coast_after_s and not resumed:
                    if self._coast_continues(centres, nis_centre):
                        self.events.append(f"t={t_g:.2f} s: re-acquired after {gap:.2f} s without an "
                                           "accepted fix: the fixes continue the coasted track")
                    else:
                        # the prior is stale (a stall, a teleport), so confirm again over
                        # filter.advanced.init_min_fixes capture times before vouching "ok", and tell the
                        # autopilot the track restarts (reset_counter + 1): the new position
                        # need not continue the old one
                        self._restart_track(t_g, gap)
                self._adapt_noise(nis_centre)
                self._batch_update([f for f, _ in batch], lin0=lin0)
                self._adapt_heave()
                self._anchor = self._marker_centroid([f for f, _ in batch])
                self.t_last_accept = t_g
                self.accepted_since_init += 1  # fused capture times, not fixes
                for f, g in batch:
                    gates.append(self._record(f, True, g.nis, g.threshold, g.reason))
        self._check_lockout(t_s, fixes, gates)
        # A skewed right image is fused at its own, later capture time: the estimate is the
        # state at the newest time fused, stamped with that time (never a later state
        # labelled with the earlier frame time).
        t_s = max(t_s, self.t_s)
        self._predict(t_s)
        status = self._status(t_s)
        if status == "ok" and self._lockout:
            # this frame's consistent fixes all disagree with the estimate (a teleport, a
            # bad start): do not vouch for it until the lock-out detector has decided
            status = "coasting"
        return gates, self._estimate(t_s, status)

    def _lone_monos_off_the_rest(self, batch: list[tuple[Fix, GateResult]], centres: list[tuple],
                                 x0: np.ndarray, P0: np.ndarray) -> dict[int, str]:
        """Mono fixes of a capture time whose marker no other fused fix covers, checked
        against the state the frame's other fused fixes give (a linear update of the prior
        with their marker centres): {index: reason} of those whose NIS there exceeds their
        gate. Gated against the prior alone, such a fix can pass with the prior's width;
        the other markers' stereo fixes pin the pose much tighter (second rig, seed 101: a
        mono fix of the small marker 16 cm off, 6.8 of its own sigma, passed at NIS 14.7 <
        16.3 beside two stereo fixes; the map check's marker-to-marker distances hardly see
        a range error of a marker beside the others). Only where at least one fused fix that
        is not a mono remains: monos alone are each other's only reference."""
        out: dict[int, str] = {}
        if len(batch) < 2 or not any(not f.method.startswith("mono") for f, _ in batch):
            return out
        covered: dict[int, int] = {}
        for f, _ in batch:
            for mid in (f.marker_id if isinstance(f.marker_id, tuple) else (f.marker_id,)):
                covered[mid] = covered.get(mid, 0) + 1
        for k, (f, g) in enumerate(batch):
            if not f.method.startswith("mono") or covered.get(f.marker_id, 0) > 1:
                continue
            rest = [j for j in range(len(batch)) if j != k and j not in out]
            if not any(not batch[j][0].method.startswith("mono") for j in rest):
                continue
            H = np.vstack([centres[j][1] for j in rest])
            y = np.concatenate([centres[j][0] for j in rest])
            R = _block_diag([centres[j][2] for j in rest])
            K = np.linalg.solve(H @ P0 @ H.T + R, H @ P0).T
            dx = K @ y
            P1 = P0 - K @ H @ P0
            yk, Hk, Rk = centres[k]
            r = yk - Hk @ dx
            d2 = nis(r, Hk @ P1 @ Hk.T + Rk)
            thr = chi2_threshold(len(r), self._gate_probability(f.method))
            if d2 > thr:
                out[k] = (f"inconsistent: off the state the frame's other fixes give (NIS {d2:.1f} > "
                          f"{thr:.1f}; against the prior {g.nis:.1f})")
        return out

    def _manoeuvre_prior(self, t_g: float, group: list[Fix], P0: np.ndarray,
                         lin0: _Linearisation) -> np.ndarray | None:
        """A wider prior for a manoeuvre the motion model did not expect, or None.

        When the track is ``ok`` and fresh (a fix fused within ``coast_after_s``), and the
        capture time's multi fix (two or more markers, past the consistency checks, not
        ambiguous) fails its gate against the prediction but passes it with the motion noise
        since the last fused fix raised filter.advanced.manoeuvre_q_scale times, that prior is used for this
        capture time (an event says so). A hard turn's onset outruns a white-acceleration
        model in a few frames: unaided, every fix of three frames (NIS 30-38 against gates of
        24-28) was gated away and the track re-initialised with a reset. A teleport or a
        phantom pose is metres off and still fails; the fixes that pass are fused as usual."""
        if self._adv.manoeuvre_q_scale <= 1.0 or self.t_last_accept is None or self._status(t_g) != "ok":
            return None
        gap = t_g - self.t_last_accept
        if not 0.0 < gap <= self.cfg.coast_after_s:
            return None
        multi = [f for f in group if f.method == "multi" and f.cov_pose is not None
                 and not any(f.extra.get(k) for k in ("ambiguous", "unsynchronised", "map_conflict"))]
        if not multi:
            return None
        z, H, h, R = self._fix_model(multi[0], lin0)
        y = _residual(z, h, "multi")
        thr = chi2_threshold(len(z), self._gate_probability("multi"))
        d2 = nis(y, H @ P0 @ H.T + R)
        if d2 <= thr:
            return None
        P_m = P0 + (self._adv.manoeuvre_q_scale - 1.0) * self.q_scale * self._motion_q(gap)
        d2_m = nis(y, H @ P_m @ H.T + R)
        if d2_m > thr:
            return None
        self.events.append(f"t={t_g:.2f} s: manoeuvre: the multi fix {multi[0].marker_id} fits only a "
                           f"wider motion noise (NIS {d2:.1f} -> {d2_m:.1f}, gate {thr:.1f})")
        return 0.5 * (P_m + P_m.T)

    def _inconsistent(self, centres: list[tuple], P0: np.ndarray) -> dict[int, str]:
        """The fixes of one capture time that passed their gates one by one, checked together:
        {index: reason} of those to keep out. ``centres``: per fix, the innovation ``y``,
        Jacobian ``H`` and noise ``R`` of its marker centre (a multi fix: its pose) at the
        prior, as the gating computed them.

        Each fix is gated against the prior alone; under a wide prior (a track just
        restarted, its velocity unknown) fixes that disagree with one another can each pass,
        and fused together they pull the state to a compromise none of them supports, with
        the small covariance of all of them (the held-out rehearsal, its right images refused
        as late: a phantom copy among three mono fixes put outputs 2 m off at a 1.5 cm sigma,
        unaided the iterated update ran 134 m off, reported ok). Their marker centres'
        innovations, stacked, against ``H (filter.advanced.joint_prior_inflation P0) H^T + R`` (the prior
        widened, so that fixes agreeing with one another but not with a lagging prior, as in
        a hard turn, are not the question), have a chi-square NIS when they agree. While it is
        over ``filter.advanced.joint_margin`` times its ``gate_probability`` quantile, the fix whose removal
        lowers it most (relative to its limit) is kept out, until the rest agree or one is
        left. Only a gross disagreement: the fixes' errors are heavy-tailed (a marker yaw's
        median NEES is a fifth of its mean) and correlated between markers in a blurred
        frame, so at the quantile itself good fixes went (unaided hard turn: 34 kept out,
        NEES 2.5 -> 65); the phantom's joint NIS was 2.4 million on 9 dof."""
        ys, Hs, Rs = (list(c) for c in zip(*centres, strict=True))
        p = self.cfg.gate_probability
        P_wide = P0 * self._adv.joint_prior_inflation

        def joint(ix: list[int]) -> tuple[float, int]:
            H = np.vstack([Hs[i] for i in ix])
            y = np.concatenate([ys[i] for i in ix])
            return nis(y, H @ P_wide @ H.T + _block_diag([Rs[i] for i in ix])), len(y)

        def limit(m: int) -> float:
            return self._adv.joint_margin * chi2_threshold(m, p)

        keep = list(range(len(centres)))
        d2, m = joint(keep)
        out: dict[int, str] = {}
        while len(keep) > 1 and d2 > limit(m):
            trials = [(joint([j for j in keep if j != i]), i) for i in keep]
            (d2_new, m_new), worst = min(trials, key=lambda t: t[0][0] / limit(t[0][1]))
            out[worst] = (f"inconsistent: the frame's fixes disagree together (joint NIS {d2:.1f} > "
                          f"{limit(m):.1f} on {m} dof), {d2_new:.1f} without this one")
            keep.remove(worst)
            d2, m = d2_new, m_new
        return out

    def _adapt_noise(self, nis_per_dof: list[float]) -> None:
        """Covariance matching: a motion model too smooth for the sea state (waves turning
        the hull faster than ``yaw_accel_noise_radps2`` allows) shows as fused fixes whose
        NIS per degree of freedom stays above 1. The process noise is then scaled up until
        it does not, never below the configured noise nor above ``adaptive_noise_max``.
        ``nis_per_dof``: the frame's fused fixes' NIS per degree of freedom, a stereo fix's
        without its marker yaw (that yaw is conservative and heavy-tailed: counted in, it
        diluted the evidence, and the unaided blurred second-rig scene turned overconfident,
        NEES 3.3 -> 4.6)."""
        if not self.cfg.adaptive_noise:
            return
        r = float(np.mean(nis_per_dof))
        self._nis_ewma = (1.0 - self._adv.adapt_alpha) * self._nis_ewma + self._adv.adapt_alpha * r
        # a dead band (0.5 .. 1) keeps the scale from cycling once the model fits
        e = self._nis_ewma
        step = np.sqrt(e) if e > 1.0 else (np.sqrt(e / 0.5) if e < 0.5 else 1.0)
        self.q_scale = float(np.clip(self.q_scale * step, 1.0, self.cfg.adaptive_noise_max))

    def _adapt_heave(self) -> None:
        """Learn the sea state's heave from the estimates (``adaptive_heave``).

        The heave prior (an Ornstein-Uhlenbeck process about ``down_mean_m``, variance
        ``heave_sigma_m^2``) also holds the pitch where the markers leave it confounded with
        the height (a row at one height), and through the pitch the position along the line
        of sight: a prior looser than the water makes that covariance conservative (unaided
        NEES along the line of sight ~0.2 per degree of freedom at 5 cm against 2 cm of real
        heave). After each fused frame the variance moves towards
        ``(down - down_mean)^2 + P_down`` (the EM step for a process variance: what the
        estimate swings plus what it does not know) with gain max(``filter.advanced.heave_adapt_gain``,
        1 / (``HEAVE_ADAPT_N0`` + n)), a running mean at first, then tracking; it stays within
        [``filter.advanced.heave_scale_min``, ``filter.advanced.heave_scale_max``] x ``heave_sigma_m`` (the configured value
        is the start). It survives re-initialisations (the water does not change)."""
        if not self.cfg.adaptive_heave:
            return
        x, P = self._ekf.x, self._ekf.P
        if P[D, D] > self._adv.heave_observed * self.heave_var_m2:
            return  # the markers do not tell the height from the pitch: nothing to learn
        sample = (x[D] - self.cfg.down_mean_m) ** 2 + P[D, D]
        gain = max(self._adv.heave_adapt_gain, 1.0 / (HEAVE_ADAPT_N0 + self._heave_steps))
        self._heave_steps += 1
        v = (1.0 - gain) * self.heave_var_m2 + gain * sample
        s2 = self.cfg.heave_sigma_m ** 2
        self.heave_var_m2 = float(np.clip(v, self._adv.heave_scale_min ** 2 * s2, self._adv.heave_scale_max ** 2 * s2))

    def _adapt_attitude_noise(self, f: Fix, y: np.ndarray, S: np.ndarray, p_gate: float) -> None:
        """Covariance matching of the autopilot's roll/pitch noise against the vision roll.

        Along the line of sight the body origin's position rests on the pitch (it swings
        fore and aft by its height below the markers times the pitch error), and pitch is
        what vision resolves worst (confounded with heave when the markers stand in a row);
        while aided it comes from the autopilot, whose real accuracy ``attitude_tilt_sigma_rad``
        only guesses (white noise, a slowly varying error, a mounting misalignment).
        Roll is what vision resolves best (markers side by side): the difference between a
        multi fix's roll and the autopilot's (its newest sample, carried to the fix time
        with its roll rate) has the variance ``attitude_tilt_sigma_rad^2 att_scale`` plus
        the fix's own roll variance, so its NIS should average 1. The variance scale
        ``att_scale`` of both roll and pitch noise follows it by stochastic approximation
        (each step a factor 1 + gain (NIS - 1), at most ``filter.advanced.att_adapt_step_max``; the gain
        falls from 1 / ``ATT_ADAPT_N0`` to ``filter.advanced.att_adapt_gain``), within [``filter.advanced.att_scale_min``,
        ``filter.advanced.att_scale_max``]. Only fixes that pass their gate against the prediction (``y``,
        ``S``) count (a wrong pose must not teach it), and only while aided."""
        a = self.last_attitude
        if not self.cfg.adaptive_attitude_noise or not self._aided() or f.rpy_rad is None:
            return
        dt = f.t_s - a.t_s
        if abs(dt) > ATTITUDE_ADAPT_MAX_DT_S or nis(y, S) > chi2_threshold(len(y), p_gate):
            return
        x, P = self._ekf.x, self._ekf.P
        d = float(wrap_angle(f.rpy_rad[0] - (a.roll_rad - x[ROLL_BIAS] + a.rollspeed_radps * dt)))
        var = (self.cfg.attitude_tilt_sigma_rad ** 2 * self.att_scale + float(f.cov_pose[3, 3])
               + float(P[ROLL_BIAS, ROLL_BIAS]))
        r = d * d / var
        gain = max(self._adv.att_adapt_gain, 1.0 / (ATT_ADAPT_N0 + self._att_steps))
        self._att_steps += 1
        step = min(1.0 + gain * (r - 1.0), self._adv.att_adapt_step_max)
        self.att_scale = float(np.clip(self.att_scale * step, self._adv.att_scale_min, self._adv.att_scale_max))

    def _detect_tilt_bias(self, f: Fix, y: np.ndarray, S: np.ndarray, p_gate: float) -> None:
        """``attitude_bias_auto``: switch the autopilot's tilt-bias states on when its roll is
        off the cameras'. Vision resolves roll well (markers side by side), so the weighted
        mean of (multi-fix roll - autopilot roll) over fixes that fit the prediction tells a
        board not levelled to the cameras (the ``level`` line of ``vispos check``); once it is
        over ``filter.advanced.auto_bias_min_deg`` and 3 standard errors after ``filter.advanced.auto_bias_min_fixes`` fixes,
        the bias prior becomes ``filter.advanced.auto_bias_sigma_rad`` (an event says so) and the filter
        learns roll and pitch bias from then on. Off, or with a bias prior configured, it does
        nothing."""
        a = self.last_attitude
        if (not self.cfg.attitude_bias_auto or self.bias_sigma_rad > 0.0 or not self._aided()
                or f.rpy_rad is None or f.cov_pose is None or f.extra.get("ambiguous")):
            return
        dt = f.t_s - a.t_s
        if abs(dt) > ATTITUDE_ADAPT_MAX_DT_S or nis(y, S) > chi2_threshold(len(y), p_gate):
            return
        d = float(wrap_angle(f.rpy_rad[0] - (a.roll_rad + a.rollspeed_radps * dt)))
        w = 1.0 / (float(f.cov_pose[3, 3]) + self.cfg.attitude_tilt_sigma_rad ** 2)
        lv = self._level
        lv[0] += w
        lv[1] += w * d
        lv[2] += w * d * d
        lv[3] += 1
        n = lv[3]
        if n < self._adv.auto_bias_min_fixes:
            return
        mean = lv[1] / lv[0]
        scatter = max(lv[2] / lv[0] - mean * mean, 0.0) / (n - 1)
        se = max(np.sqrt(scatter), 1.0 / np.sqrt(lv[0]))
        if abs(mean) > np.deg2rad(self._adv.auto_bias_min_deg) and abs(mean) > 3.0 * se:
            self.bias_sigma_rad = self._adv.auto_bias_sigma_rad
            self._ekf.P[ROLL_BIAS, ROLL_BIAS] = self._ekf.P[PITCH_BIAS, PITCH_BIAS] = self._adv.auto_bias_sigma_rad ** 2
            self.events.append(
                f"t={f.t_s:.2f} s: the cameras' roll reads {np.rad2deg(mean):+.2f} deg "
                f"(+-{np.rad2deg(se):.2f}) off the autopilot's over {n} multi fixes: its roll/pitch "
                f"bias is estimated from now on (prior {np.rad2deg(self._adv.auto_bias_sigma_rad):.2f} deg; "
                "filter.attitude_bias_auto)")

    def _aided(self) -> bool:
        """The autopilot's attitude is being fused (a sample younger than filter.advanced.attitude_fresh_s)."""
        a = self.last_attitude
        return (self.cfg.use_attitude and a is not None and self.t_s is not None
                and self.t_s - a.t_s < self._adv.attitude_fresh_s)

    def _gate_probability(self, method: str) -> float:
        by = self.cfg.gate_probability_by_method
        return by.get("mono" if method.startswith("mono") else method, self.cfg.gate_probability)

    def _one_camera_of_unsynchronised(self, fixes: list[Fix], gates: list[GateRecord]) -> list[Fix]:
        """Of an unsynchronised pair's fixes (``extra["unsynchronised"]``: the cameras
        disagree on every marker, vispos.fixes.maker) keep one camera's: the one whose fixes all
        pass their gate against the prediction while the other camera's do not, or, when
        both pass, the one whose NIS (less its dof, summed over its fixes) is lower by
        filter.advanced.unsync_decide_d2 (a marker whose fixes fail in both cameras, a phantom copy, does not
        count either way); when both pass and neither is clearly better (a prediction coasted
        over a dropped frame is too loose to tell), the ``unsynchronised_prefer`` camera's
        (default the left: the pair's reference, whose stamp the frame carries; a dropped
        or free-running trigger gives right images from another instant). Otherwise
        (neither fits, or no preference) keep none. The fixes not kept get a record; the
        kept ones are gated and fused as usual."""
        uns = [f for f in fixes if f.extra.get("unsynchronised")]
        if not uns:
            return fixes
        x0, P0 = self._ekf.x.copy(), self._ekf.P.copy()
        lin0 = _Linearisation(x0)

        def camera(f: Fix) -> str:
            return (f.method.removeprefix("mono_") if f.method.startswith("mono")
                    else "+".join(f.extra.get("cameras", ["?"])))

        results: list[tuple[str, object, bool, float]] = []  # (camera, marker key, passes, NIS - dof)
        for f in uns:
            if f.method not in self._priority or (f.method != "multi" and f.marker_id not in self.markers):
                continue
            g = f if f.method != "multi" else self._resolve_by_prediction(f, x0, P0, lin0)
            z, H, h, R = self._fix_model(g, lin0)
            r = gate(_residual(z, h, g.method), H @ P0 @ H.T + R, self._gate_probability(g.method))
            key = ("multi", tuple(f.marker_id)) if f.method == "multi" else f.marker_id
            results.append((camera(f), key, r.accepted, r.nis - len(z)))
        # a marker whose fixes fail in every camera (a phantom copy kept, a decoy) tells the
        # cameras nothing: it would be gated away from either, so it does not decide
        told = {key for _, key, ok, _ in results if ok}
        fits: dict[str, bool] = {}
        excess: dict[str, float] = {}  # per camera: sum of (NIS - dof) over its telling fixes
        for c, key, ok, ex in results:
            if key not in told:
                continue
            fits[c] = fits.get(c, True) and ok
            excess[c] = excess.get(c, 0.0) + ex
        fit = sorted(c for c, ok in fits.items() if ok)
        keep = None
        by_preference = False
        if len(fits) >= 2 and len(fit) == 1:
            keep = fit[0]
        elif len(fit) >= 2:
            # both fit their gates: the better by a clear likelihood margin, else the preferred
            # camera (the pair's reference, whose stamp the frame carries), else neither
            best, second = sorted(fit, key=lambda c: excess[c])[:2]
            if excess[second] - excess[best] >= self._adv.unsync_decide_d2:
                keep = best
            elif self.cfg.unsynchronised_prefer in fit:
                keep, by_preference = self.cfg.unsynchronised_prefer, True
        for f in uns:
            if keep is not None and camera(f) == keep:
                continue
            if keep is None:
                why = "unsynchronised pair: the prediction does not tell which camera is right"
            elif by_preference:
                why = (f"unsynchronised pair: the prediction does not tell which camera is right; "
                       f"the {keep} camera's fixes are fused (filter.unsynchronised_prefer)")
            else:
                why = (f"unsynchronised pair: the {camera(f)} camera's fixes do not fit the "
                       f"prediction (the {keep} camera's do)")
            gates.append(self._record(f, False, None, None, why))
        kept = [f for f in fixes if not f.extra.get("unsynchronised") or camera(f) == keep]
        if by_preference:
            kept = [_widened_by_the_other_camera(f, uns, camera, keep) if f.extra.get("unsynchronised")
                    else f for f in kept]
        return kept

    def _learn_yaw_accel(self, f: Fix) -> None:
        """The yaw-acceleration noise the hull shows, from the multi fixes' yaw (one a capture
        time that passed the consistency checks, fused or not): the
        second difference of three consecutive yaws (at most filter.advanced.yaw_learn_max_dt_s apart), less
        its measurement noise, is a sample of (2/3) q^2 / dt for a white yaw acceleration of
        density q (covariance matching, as the gyro does when aided); a running mean with gain
        max(filter.advanced.yaw_learn_gain, 1/n). Without the autopilot it raises yaw_accel_noise_radps2 (never
        lowers it) up to yaw_accel_noise_aided_radps2: in a rough sea (rig2 blur, 10 deg/s yaw
        swings) 0.05 rad/s^2 let the heading drift 6.7 deg over two frames without fixes and
        put an output 70 cm off at NEES 40."""
        cur = (f.t_s, float(f.rpy_rad[2]), float(f.cov_pose[5, 5]))
        hist = self._yaw_fixes
        if hist and not 0.0 < cur[0] - hist[-1][0] <= self._adv.yaw_learn_max_dt_s:
            hist.clear()
        hist.append(cur)
        if len(hist) < 3:
            return
        (t1, y1, v1), (t2, y2, v2), (t3, y3, v3) = hist[-3:]
        del hist[:-2]
        d1, d2 = t2 - t1, t3 - t2
        dt = 0.5 * (d1 + d2)
        a = (wrap_angle(y3 - y2) / d2 - wrap_angle(y2 - y1) / d1) / dt
        noise = (v3 / d2 ** 2 + v2 * (1.0 / d1 + 1.0 / d2) ** 2 + v1 / d1 ** 2) / dt ** 2
        sample = 1.5 * (a * a - noise) * dt  # unclipped: clipping each sample would bias it up
        self._q2_yaw_steps += 1
        gain = max(self._adv.yaw_learn_gain, 1.0 / self._q2_yaw_steps)
        self._q2_yaw_fix += gain * (sample - self._q2_yaw_fix)

    def _restart_track(self, t_s: float, gap: float) -> None:
        self.accepted_since_init = 0
        self.n_inits += 1
        self.events.append(f"t={t_s:.2f} s: re-acquired after {gap:.2f} s without an "
                           f"accepted fix (reset_counter {self.reset_counter})")

    def _coast_continues(self, centres: list[tuple], nis_centre: list[float]) -> bool:
        """After a stale coast without a fix to start from, whether the fixes just gated in
        continue the track, so that no restart (no ``init``, no reset_counter + 1) is needed:
        every fused fix's centre within filter.advanced.resume_max_jump_m of its prediction and inside its
        filter.advanced.resume_probability region (per dof). Two frames dropped at 2 fps (a 1.5 s gap) were
        each a restart."""
        limit = chi2_threshold(3, self._adv.resume_probability) / 3.0
        return all(np.linalg.norm(y[:3]) <= self._adv.resume_max_jump_m and v <= limit
                   for (y, _, _), v in zip(centres, nis_centre, strict=True))

    def _candidate_continues(self, cand: Fix) -> bool:
        """Whether the multi fix ``cand``, after a stale coast, continues the coasted track:
        within filter.advanced.resume_max_jump_m (horizontal) of where the coast puts the vessel, and its
        north, east and yaw inside the prediction's filter.advanced.resume_probability region (a teleport
        moves the vessel or turns it beyond where its motion could have)."""
        x, P = self._ekf.x, self._ekf.P
        idx = [N, E, YAW]
        y = np.array([cand.p_ned_m[0] - x[N], cand.p_ned_m[1] - x[E],
                      wrap_angle(cand.rpy_rad[2] - x[YAW])])
        S = P[np.ix_(idx, idx)] + np.asarray(cand.cov_pose)[np.ix_([0, 1, 5], [0, 1, 5])]
        return (np.linalg.norm(y[:2]) <= self._adv.resume_max_jump_m
                and nis(y, S) <= chi2_threshold(3, self._adv.resume_probability))

    def _restart_if_stale(self, t_s: float, fixes: list[Fix]) -> bool:
        """After more than ``2 x coast_after_s`` without any fix, accepted or not (a stall, a
        long occlusion), the coasted state is stale: the vessel may be anywhere its motion allows,
        or somewhere else entirely (a teleport). When the frame has a fix fit to start a
        track (:meth:`_init_candidate`: a multi fix precise enough, its attitude resolved,
        agreeing with the frame's stereo fixes: the start-up defences), the track restarts
        from it, as at start-up (reset_counter + 1, status ``init`` until confirmed), rather
        than gating the new fixes against the stale prediction, which can take in one
        loosely gated fix and then lock out the rest (teleport recovery 0.6 -> 0.4 s at
        5 fps). Without such a fix the coasted state is kept and the first fused fixes
        restart the track (the "re-acquired" path of :meth:`process_frame`). A fix that
        continues the coasted track (:meth:`_candidate_continues`: a few dropped frames, not a
        teleport) restarts nothing; returns True then."""
        stale = 2.0 * self.cfg.coast_after_s
        if (self.t_last_accept is None or t_s - self.t_last_accept <= stale
                or self.t_last_fixes is None or t_s - self.t_last_fixes <= stale):
            return False  # fixes kept coming and were gated away: the lock-out detector's case
        cand = self._init_candidate(fixes)
        if cand is None:
            return False
        gap = t_s - self.t_last_accept
        if self._candidate_continues(cand):
            self.events.append(f"t={t_s:.2f} s: re-acquired after {gap:.2f} s without an accepted fix: "
                               f"the multi fix continues the coasted track (no restart)")
            return True
        self._initialise(t_s, cand)
        self._lockout = []
        self.events.append(f"t={t_s:.2f} s: re-acquired after {gap:.2f} s without an accepted fix: "
                           f"re-initialised from the multi fix (reset_counter {self.reset_counter})")
        return False

    def _check_lockout(self, t_s: float, fixes: list[Fix], gates: list[GateRecord]) -> None:
        """Re-initialise when every fix is gated away frame after frame while the fixes
        agree with one another: the filter, not the fixes, is wrong (a bad start, a
        teleport after a stall). Increments reset_counter and says so in the events."""
        accepted = any(g.accepted for g in gates)
        gated = [g for g in gates if not g.accepted and g.kind is GateReason.NIS]
        if accepted or not gated:
            self._lockout = []
            return
        cand = self._init_candidate(fixes)
        if cand is None:
            return
        prev = self._lockout[-1] if self._lockout else None
        if prev is not None:
            dt = cand.t_s - prev.t_s
            jump = np.linalg.norm(cand.p_ned_m[:2] - prev.p_ned_m[:2])
            if jump > self._adv.lockout_agree_m + self._adv.lockout_max_speed_mps * dt:
                self._lockout = []  # the fixes disagree among themselves: not a lock-out
        self._lockout.append(cand)
        if len(self._lockout) < self.cfg.lockout_frames:
            return
        n = len(self._lockout)
        self._initialise(t_s, cand)
        self.accepted_since_init = self._adv.init_min_fixes  # confirmed by n agreeing frames
        self._lockout = []
        self.events.append(f"t={t_s:.2f} s: re-initialised (reset_counter {self.reset_counter}): "
                           f"{n} frames of consistent fixes all rejected")
        for k, g in enumerate(gates):
            if g.t_s == cand.t_s and g.method == cand.method and g.marker_id == cand.marker_id:
                gates[k] = self._record(cand, True, g.nis, g.threshold,
                                        f"re-initialised: lock-out after {n} rejected frames")

    def _init_candidate(self, fixes: list[Fix]) -> Fix | None:
        limit2 = self.cfg.init_max_pos_sigma_m ** 2
        for f in fixes:
            if f.method == "multi" and np.linalg.eigvalsh(f.cov_ned_m2[:2, :2]).max() < limit2:
                f = self._resolve_by_attitude(f)
                if f is not None and self._agrees_with_stereo(f, fixes):
                    return f
        return None

    def _hull_prior(self) -> tuple[list[int], np.ndarray, np.ndarray]:
        """The floating-hull prior the motion model reverts to: (state indices [D, roll,
        pitch], mean, covariance) from ``down_mean_m``, ``heave_sigma_m``, ``tilt_sigma_rad``."""
        c = self.cfg
        return ([D, ROLL, PITCH], np.array([c.down_mean_m, 0.0, 0.0]),
                np.diag([c.heave_sigma_m ** 2, c.tilt_sigma_rad ** 2, c.tilt_sigma_rad ** 2]))

    def _hull_plausible(self, f: Fix) -> bool:
        """Without the autopilot's attitude, a multi pose to start from must have a height,
        roll and pitch the hull prior finds plausible at the gate probability. A blurred
        solve can land on a wrong minimum (pitched by ~10 degrees and a metre low, the
        direction two markers at one height leave weak) with too small a covariance."""
        _, mean, C = self._hull_prior()
        z = np.array([f.p_ned_m[2], f.rpy_rad[0], f.rpy_rad[1]])
        d2 = nis(z - mean, C + f.cov_pose[2:5, 2:5])
        if d2 <= chi2_threshold(3, self.cfg.gate_probability):
            return True
        self.events.append(f"t={f.t_s:.2f} s: multi fix {f.marker_id} not used to start: down "
                           f"{f.p_ned_m[2]:.2f} m, roll {np.rad2deg(f.rpy_rad[0]):.1f} deg, pitch "
                           f"{np.rad2deg(f.rpy_rad[1]):.1f} deg are not plausible for a floating "
                           f"hull (filter.down_mean_m, heave_sigma_m, tilt_sigma_rad)")
        return False

    def _resolve_by_attitude(self, f: Fix) -> Fix | None:
        """A multi fix fit to start from, checked against the autopilot's attitude when there
        is one: roll and pitch, with the compass yaw as a weak vote (sigma
        ``compass_sigma_rad`` plus 5 degrees). An ambiguous fix (two pose minima, the planar
        flip) is resolved by it; a fix (or both minima) that disagrees with it is refused.
        Without attitude an unambiguous fix with a plausible height and tilt is taken as
        it is, an ambiguous one refused."""
        a = self.last_attitude
        if a is None or not self.cfg.use_attitude:
            return None if f.extra.get("ambiguous") or not self._hull_plausible(f) else f
        b, b_var = self._tilt_bias()
        s_tilt2 = self.cfg.attitude_tilt_sigma_rad ** 2 + float(b_var.max())
        s_yaw2 = (self.cfg.compass_sigma_rad + np.deg2rad(5.0)) ** 2

        def d2(g: Fix) -> float:
            e = wrap_angle(np.asarray(g.rpy_rad) - np.array([a.roll_rad - b[0], a.pitch_rad - b[1],
                                                               a.yaw_rad]))
            return float(e[0] ** 2 / (s_tilt2 + g.cov_pose[3, 3]) + e[1] ** 2 / (s_tilt2 + g.cov_pose[4, 4])
                         + e[2] ** 2 / (s_yaw2 + g.cov_pose[5, 5]))

        limit = chi2_threshold(3, self.cfg.gate_probability)
        cands = [f, _alternative(f)] if f.extra.get("ambiguous") else [f]
        scored = sorted((d2(g), k, g) for k, g in enumerate(cands))
        best_d2, _, best = scored[0]
        if best_d2 > limit:
            return None  # neither pose agrees with the autopilot
        if len(scored) > 1 and scored[1][0] - best_d2 < self._adv.multi_decide_d2:
            return None  # the attitude does not tell the flip apart
        return best

    def _resolve_by_prediction(self, f: Fix, x: np.ndarray, P: np.ndarray,
                               lin: _Linearisation | None = None) -> Fix:
        """An ambiguous multi fix: the pose minimum that fits the filter's prediction
        (``lin``: the linearisation at ``x`` when the caller has it)."""
        if not f.extra.get("ambiguous"):
            return f
        alt = _alternative(f)

        def d2(g: Fix) -> float:
            z, H, h, R = self._fix_model(g, lin)
            return nis(_residual(z, h, g.method), H @ P @ H.T + R)

        if lin is None:
            lin = _Linearisation(x)
        return f if d2(f) <= d2(alt) else alt

    # -- initialisation -----------------------------------------------------------
    def _choose_init(self, t_s: float, fixes: list[Fix]) -> Fix | None:
        limit2 = self.cfg.init_max_pos_sigma_m ** 2
        cand = self._init_candidate(fixes)
        if cand is not None:
            return cand
        # a single marker's stereo fix (its pose triangulated, unique) may start the track at
        # once; a mono fix only after init_wait_for_multi_s without a multi fix to start from
        waited = self.t_first_fix is not None and t_s - self.t_first_fix >= self.cfg.init_wait_for_multi_s
        for f in fixes:
            # a mono heading the checks could not disambiguate (IPPE), or a marker whose
            # distance to another disagrees with the map, never starts a track
            if f.extra.get("ippe") == "ambiguous" or f.extra.get("map_conflict"):
                continue
            if f.method != "stereo" and not waited:
                continue
            if (f.method != "multi" and f.p_ned_m is not None and f.yaw_rad is not None
                    and np.linalg.eigvalsh(f.cov_ned_m2[:2, :2]).max() < limit2):
                return f
        return None

    def _multi_start_state(self, f: Fix) -> tuple[np.ndarray, np.ndarray]:
        """(x, P) of a start from a multi fix: its pose and covariance, fused with the hull
        prior (height and tilt revert to the waterline and level trim, what the motion
        model pulls towards; roll and pitch from the autopilot when it gives them). Fused
        now, the prior resolves the direction two markers at one height leave weak (pitch
        against height) at the start, not seconds later."""
        x = np.zeros(DIM)
        P = np.zeros((DIM, DIM))
        x[POSE_IDX] = np.concatenate([f.p_ned_m, f.rpy_rad])
        P[np.ix_(POSE_IDX, POSE_IDX)] = f.cov_pose * self.cfg.fix_noise_scale
        h_idx, mean, C = self._hull_prior()
        a = self.last_attitude
        if a is not None and self.cfg.use_attitude:
            # the autopilot's roll and pitch (less their bias), fused next anyway, are better
            # than level trim
            b, b_var = self._tilt_bias()
            mean[1:] = a.roll_rad - b[0], a.pitch_rad - b[1]
            C[1, 1], C[2, 2] = self.cfg.attitude_tilt_sigma_rad ** 2 + b_var
        H = np.zeros((3, DIM))
        H[[0, 1, 2], h_idx] = 1.0
        K = np.linalg.solve(H @ P @ H.T + C, H @ P).T
        x = x + K @ (mean - H @ x)
        IKH = np.eye(DIM) - K @ H
        P = IKH @ P @ IKH.T + K @ C @ K.T
        return x, 0.5 * (P + P.T)

    def _agrees_with_stereo(self, f: Fix, fixes: list[Fix]) -> bool:
        """A multi fix to start from must predict, from its start state, the frame's own
        stereo fixes of its markers (triangulated, independent of the pose solve's
        minimum) within the gate: a blurred solve on a wrong minimum does not."""
        ids = set(f.marker_id) if isinstance(f.marker_id, tuple) else {f.marker_id}
        x, P = self._multi_start_state(f)
        lin = _Linearisation(x)
        limit = chi2_threshold(3, self._gate_probability("stereo"))
        for g in fixes:
            if g.method != "stereo" or g.marker_id not in ids or g.p_marker_body_m is None:
                continue
            z, H, h, R = self._fix_model(g, lin, with_yaw=False)
            d2 = nis(_residual(z, h, g.method), H @ P @ H.T + R)
            if d2 > limit:
                self.events.append(f"t={f.t_s:.2f} s: multi fix {f.marker_id} not used to start: "
                                   f"the stereo fix of marker {g.marker_id} disagrees with it "
                                   f"(NIS {d2:.1f} > {limit:.1f})")
                return False
        return True

    def _initialise(self, t_s: float, f: Fix) -> None:
        x = np.zeros(DIM)
        P = np.zeros((DIM, DIM))
        if f.method == "multi":
            x, P = self._multi_start_state(f)
        else:
            # one marker: p = c - R_nb(roll, pitch, yaw) m_body. The position error is tied
            # to the heading error (range x yaw): keep that correlation, or the next fix of
            # the same marker looks like an outlier.
            x[YAW] = f.yaw_rad
            tilt_var = np.deg2rad(3.0) ** 2
            a = self.last_attitude
            if a is not None and self.cfg.use_attitude:
                b, b_var = self._tilt_bias()
                x[ROLL], x[PITCH] = a.roll_rad - b[0], a.pitch_rad - b[1]
                tilt_var = self.cfg.attitude_tilt_sigma_rad ** 2 + float(b_var.max())
            c = self.markers[f.marker_id]
            R_nb = ned_from_body_rpy(x[ROLL], x[PITCH], x[YAW])
            x[[N, E, D]] = c - R_nb @ f.p_marker_body_m
            # d p / d [m_body, roll, pitch, yaw]
            J = np.zeros((3, 6))
            J[:, :3] = -R_nb
            for k, idx in enumerate((ROLL, PITCH, YAW)):
                xp, xm = x.copy(), x.copy()
                xp[idx] += 1e-6
                xm[idx] -= 1e-6
                J[:, 3 + k] = -(ned_from_body_rpy(xp[ROLL], xp[PITCH], xp[YAW]) -
                                ned_from_body_rpy(xm[ROLL], xm[PITCH], xm[YAW])) @ f.p_marker_body_m / 2e-6
            C_in = _block_diag([f.cov_body_m2, np.diag([tilt_var, tilt_var, f.yaw_var_rad2])])
            idx = [N, E, D, ROLL, PITCH, YAW]
            Jfull = np.zeros((6, 6))
            Jfull[:3] = J
            Jfull[3:, 3:] = np.eye(3)
            P[np.ix_(idx, idx)] = Jfull @ C_in @ Jfull.T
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
        self.initialised = True
        self.n_inits += 1
        self.accepted_since_init = 0
        self.t_last_accept = t_s

    def _tilt_bias_state(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, 2x2 covariance) of the autopilot's roll/pitch bias (rad): the filter's while
        it has a track or had one, else the prior (0, ``attitude_bias_sigma_rad`` ^ 2)."""
        if self.n_inits > 0:
            return self._ekf.x[TILT_BIAS].copy(), self._ekf.P[np.ix_(TILT_BIAS, TILT_BIAS)].copy()
        return np.zeros(2), np.eye(2) * self.bias_sigma_rad ** 2

    def _tilt_bias(self) -> tuple[np.ndarray, np.ndarray]:
        """(mean, variances) of the autopilot's roll and pitch bias (rad, rad^2)."""
        b, B = self._tilt_bias_state()
        return b, np.diag(B).copy()

    def _reset(self) -> None:
        self.initialised = False
        self.t_first_fix = None

    # -- prediction ---------------------------------------------------------------
    def _motion_q(self, dt: float) -> np.ndarray:
        """The horizontal motion's process noise over ``dt`` (s): white acceleration on north
        and east (``accel_noise_mps2``) and white yaw acceleration, each on its position and
        rate (before ``q_scale``)."""
        cfg = self.cfg
        Q = np.zeros((DIM, DIM))
        # With the autopilot's gyro fused, the yaw rate is measured, not assumed smooth: the
        # noise follows the measured rate changes (a hard turn is not gated away).
        a = self.last_attitude
        aided = (cfg.use_attitude and a is not None and self.t_s is not None
                 and self.t_s - a.t_s < self._adv.attitude_fresh_s)
        q_yaw = cfg.yaw_accel_noise_radps2
        if not aided and self._q2_yaw_fix > q_yaw * q_yaw:  # (a negative running mean: noise only)
            # a rough sea turns the hull faster than the configured noise allows
            q_yaw = min(math.sqrt(self._q2_yaw_fix), cfg.yaw_accel_noise_aided_radps2)
        if aided:
            q_yaw = (self._q_yaw_gyro if self._q_yaw_gyro is not None
                     else cfg.yaw_accel_noise_aided_radps2)
        for p, v, q in ((N, VN, cfg.accel_noise_mps2), (E, VE, cfg.accel_noise_mps2),
                        (YAW, YAWRATE, q_yaw)):
            q2 = q * q
            Q[p, p] = q2 * dt ** 3 / 3.0
            Q[p, v] = Q[v, p] = q2 * dt ** 2 / 2.0
            Q[v, v] = q2 * dt
        return Q

    def _predict(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if dt <= 0.0:
            return
        cfg = self.cfg
        F = np.eye(DIM)
        F[N, VN] = F[E, VE] = dt
        F[YAW, YAWRATE] = dt
        Q = self._motion_q(dt)
        # A floating hull does not drift in height, roll or pitch: heave and tilt are
        # mean-reverting (Ornstein-Uhlenbeck) around the waterline and level trim. Without
        # this, two markers at one height leave height and pitch degenerate.
        a_d = np.exp(-dt / cfg.heave_time_s)
        a_t = np.exp(-dt / cfg.tilt_time_s)
        F[D, D] = a_d
        F[VD, VD] = 0.0  # vertical velocity is not modelled (reported as 0)
        F[ROLL, ROLL] = F[PITCH, PITCH] = a_t
        Q[D, D] = self.heave_var_m2 * (1.0 - a_d * a_d)
        Q[ROLL, ROLL] = Q[PITCH, PITCH] = cfg.tilt_sigma_rad ** 2 * (1.0 - a_t * a_t)
        Q[BIAS, BIAS] = cfg.gyro_bias_noise_radps2 ** 2 * dt
        a_b = np.exp(-dt / cfg.attitude_bias_time_s)
        F[ROLL_BIAS, ROLL_BIAS] = F[PITCH_BIAS, PITCH_BIAS] = a_b
        self._ekf.F = F
        Q *= self.q_scale
        # the autopilot's tilt bias drifts at its own pace, whatever the sea state
        Q[ROLL_BIAS, ROLL_BIAS] = Q[PITCH_BIAS, PITCH_BIAS] = \
            self.bias_sigma_rad ** 2 * (1.0 - a_b * a_b)
        self._ekf.Q = Q
        self._ekf.predict()
        self._ekf.x[D] += (1.0 - a_d) * cfg.down_mean_m
        self._ekf.x[YAW] = wrap_angle(self._ekf.x[YAW])
        self.t_s = t_s

    # -- updates --------------------------------------------------------------------
    def _fix_model(self, f: Fix, lin: _Linearisation, with_yaw: bool = True):
        """(z, H, h, R) of a fix: measurement, Jacobian and predicted measurement h(x) at
        the state ``lin.x``, and the measurement noise. A stereo fix measures the marker
        centre in the body and, with ``fuse_marker_yaw`` (and ``with_yaw``), the body yaw
        from the marker's orientation (:meth:`_fuses_yaw`)."""
        scale = self.cfg.fix_noise_scale
        if f.method == "multi":
            z = np.concatenate([f.p_ned_m, f.rpy_rad])
            return z, _POSE_H, lin.x[POSE_IDX], f.cov_pose * scale
        h, H = lin.marker_body(self.markers[f.marker_id])
        if with_yaw and self._fuses_yaw(f):
            return (np.append(f.p_marker_body_m, f.yaw_rad), np.vstack([H, _YAW_H]),
                    np.append(h, lin.x[YAW]), self._fix_noise(f))
        return f.p_marker_body_m, H, h, f.cov_body_m2 * scale

    def _fix_noise(self, f: Fix) -> np.ndarray:
        """The measurement noise R of :meth:`_fix_model` (it does not depend on the state)."""
        scale = self.cfg.fix_noise_scale
        if f.method == "multi":
            return f.cov_pose * scale
        if self._fuses_yaw(f):
            R = np.zeros((4, 4))
            R[:3, :3] = f.cov_body_m2 * scale
            R[3, 3] = f.yaw_var_rad2 * scale
            return R
        return f.cov_body_m2 * scale

    def _fuses_yaw(self, f: Fix) -> bool:
        """Whether the fix's yaw is fused beside its marker centre (``fuse_marker_yaw``).

        Only stereo fixes: their orientation is the rigid square fitted to the triangulated
        corners, unique, with the fit's variance (vispos/fixes/solver.py rigid_rotation_cov); the
        centre is the corners' mean and the rotation their differences, uncorrelated to
        first order. A mono fix's orientation has the IPPE two-fold ambiguity (the thesis's
        heading flips) and stays out. With one marker in view and no gyro the heading is
        otherwise held only by the yaw-acceleration noise and the position swings about the
        marker with it (unaided short occlusion scene: NEES 0.19, median 4.2 cm at 4-7 m
        without; 0.44 and 1.3 cm with)."""
        return (self.cfg.fuse_marker_yaw and f.method == "stereo" and f.yaw_rad is not None
                and f.yaw_var_rad2 is not None and math.isfinite(f.yaw_rad)
                and math.isfinite(f.yaw_var_rad2) and f.yaw_var_rad2 > 0.0)

    def _batch_update(self, fixes: list[Fix], max_iter: int = 5,
                      lin0: _Linearisation | None = None) -> None:
        """One iterated-EKF update with all accepted fixes of a capture time.

        Relinearising around the updated state matters at range, where the
        prior's heading uncertainty times the range is much larger than the
        measurement noise (a single linearisation would be biased). ``lin0``: the
        linearisation at the current state when the caller has it (gating).
        """
        x0, P0 = self._ekf.x.copy(), self._ekf.P.copy()
        xi = x0
        lin = lin0 if lin0 is not None and np.array_equal(lin0.x, x0) else _Linearisation(x0)
        R = _block_diag([self._fix_noise(f) for f in fixes])
        for _ in range(max_iter):
            Hs, ys = [], []
            dx = x0 - xi
            for f in fixes:
                z, H, h, _ = self._fix_model(f, lin)
                ys.append(_residual(z, h, f.method) - H @ dx)
                Hs.append(H)
            H = np.vstack(Hs)
            y = np.concatenate(ys)
            HP = H @ P0
            S = HP @ H.T + R
            K = np.linalg.solve(S, HP).T
            x_new = x0 + K @ y
            x_new[YAW] = wrap_angle(x_new[YAW])
            done = np.abs(x_new - xi).max() < 1e-10
            xi = x_new
            if done:
                break
            lin = _Linearisation(xi)
        I_KH = np.eye(DIM) - K @ H
        P = I_KH @ P0 @ I_KH.T + K @ R @ K.T
        self._ekf.x = xi
        self._ekf.P = 0.5 * (P + P.T)

    def _update(self, z, H, hx, R, probability, method: str = ""):
        """A gated filterpy update for autopilot inputs (not fixes: they have no gate record)."""
        x = self._ekf.x
        y = _residual(z, hx(x), method)
        S = H @ self._ekf.P @ H.T + R
        g = gate(y, S, probability)
        if not g.accepted:
            self.attitude_rejected += 1
            return g
        self._ekf.update(z, HJacobian=lambda _x: H, Hx=hx, R=R,
                         residual=lambda a, b: _residual(a, b, method))
        self._ekf.x[YAW] = wrap_angle(self._ekf.x[YAW])
        self._ekf.P = 0.5 * (self._ekf.P + self._ekf.P.T)
        return g

    def _update_linear(self, z, idx, R, probability):
        H = np.zeros((len(idx), DIM))
        for r, c in enumerate(idx):
            H[r, c] = 1.0
        return self._update(z, H, lambda x: H @ x, R, probability, method="angles")

    # -- outputs --------------------------------------------------------------------
    def _status(self, t_s: float) -> str:
        since = t_s - self.t_last_accept
        if since > self.cfg.lost_after_s:
            return "lost"
        if since > self.cfg.coast_after_s:
            return "coasting"
        if self.accepted_since_init < self._adv.init_min_fixes:
            return "init"
        return "ok"

    def _status_check(self, t_s: float) -> NavEstimate | None:
        st = self._status(t_s)
        return self._estimate(t_s, st) if st == "lost" else None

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
        markers: for Gaussian d of variance s2, a mean r s2 / 2 and a variance r^2 s2^2 / 2,
        reported as 3/4 r^2 s2^2 along the radius (mean squared, the estimate is not moved).
        Negligible while the heading is held (0.1 mm at 5 m and 0.3 deg); with one marker
        and no gyro the heading can wander by 10 degrees, and the tangent then put the
        truth 7 cm outside a 1 cm wide ellipse (unaided decoy scene: NEES 31)."""
        if self._anchor is None:
            return np.zeros((2, 2))
        d = self._anchor - x[[N, E]]
        r2 = float(d @ d)
        if r2 < 1e-12:
            return np.zeros((2, 2))
        u = d / np.sqrt(r2)
        return 0.75 * r2 * float(P[YAW, YAW]) ** 2 * np.outer(u, u)

    def _estimate(self, t_s: float, status: str) -> NavEstimate:
        x, P = self._ekf.x, self._ekf.P
        P = P.copy()
        P[:2, :2] += self._arc_covariance(x, P)
        cov_pose = P[np.ix_(POSE_IDX, POSE_IDX)].copy()
        return NavEstimate(t_s=t_s, p_ned_m=x[[N, E, D]].copy(), v_ned_mps=x[[VN, VE, VD]].copy(),
                           roll_rad=float(x[ROLL]), pitch_rad=float(x[PITCH]), yaw_rad=float(x[YAW]),
                           cov_ned_m2=P[:3, :3].copy(), yaw_var_rad2=float(P[YAW, YAW]),
                           cov_pose=cov_pose, status=status, reset_counter=self.reset_counter,
                           cov_v_ned_m2ps2=self._velocity_cov(P))

    def _velocity_cov(self, P: np.ndarray) -> np.ndarray:
        """3x3 NED velocity covariance; the vertical velocity is not a state (reported 0), so
        its variance is the heave process's: 2 (heave_sigma_m / heave_time_s)^2."""
        C = P[np.ix_([VN, VE, VD], [VN, VE, VD])].copy()
        C[2, :] = C[:, 2] = 0.0
        C[2, 2] = 2.0 * self.heave_var_m2 / self.cfg.heave_time_s ** 2
        return C

    @staticmethod
    def _record(f: Fix, accepted: bool, d2, thr, reason: str) -> GateRecord:
        return GateRecord(f.t_s, f.marker_id, f.method, accepted,
                          None if d2 is None else float(d2), None if thr is None else float(thr), reason)


def _widened_by_the_other_camera(f: Fix, uns: list[Fix], camera, keep: str) -> Fix:
    """A fix of the camera an undecided unsynchronised pair is fused by preference
    (``filter.unsynchronised_prefer``), its covariance widened by how far the other
    camera's fix of the same marker (a multi fix: the other camera's pose) lies from it:
    cov + d d^T. Were the other camera the one of the pair's instant, the fused position
    would be off by about d; widened, it is honest either way (the sample with its stale
    right images, preferring the right camera: NEES 351, outputs 27 cm off at a
    centimetre sigma, without the widening). A marker the other camera does not see takes
    the largest of the others' d d^T."""
    others = [g for g in uns if camera(g) != keep]
    if f.method == "multi":
        alt = [g for g in others if g.method == "multi" and g.cov_pose is not None]
        if not alt:
            return f
        d = np.concatenate([f.p_ned_m - alt[0].p_ned_m, wrap_angle(f.rpy_rad - alt[0].rpy_rad)])
        return dataclasses.replace(f, cov_pose=f.cov_pose + np.outer(d, d),
                                   cov_ned_m2=f.cov_ned_m2 + np.outer(d[:3], d[:3]))
    if f.p_marker_body_m is None or f.cov_body_m2 is None:
        return f
    diffs = {g.marker_id: f.p_marker_body_m - g.p_marker_body_m if g.marker_id == f.marker_id
             else None for g in others if g.method != "multi" and g.p_marker_body_m is not None}
    d = diffs.get(f.marker_id)
    if d is None:
        same = [g for g in others if g.method != "multi" and g.p_marker_body_m is not None]
        mine = {g.marker_id: g for g in uns if camera(g) == keep and g.method != "multi"
                and g.p_marker_body_m is not None}
        cands = [mine[g.marker_id].p_marker_body_m - g.p_marker_body_m for g in same if g.marker_id in mine]
        if not cands:
            return f
        d = max(cands, key=lambda v: float(v @ v))
    return dataclasses.replace(f, cov_body_m2=f.cov_body_m2 + np.outer(d, d),
                               cov_ned_m2=None if f.cov_ned_m2 is None else f.cov_ned_m2 + np.outer(d, d))


def _alternative(f: Fix) -> Fix:
    """The other pose minimum of an ambiguous multi fix (same covariance), as a Fix."""
    p = np.asarray(f.extra["alt_p_ned_m"], float)
    rpy = np.asarray(f.extra["alt_rpy_rad"], float)
    extra = {k: v for k, v in f.extra.items() if k not in ("alt_p_ned_m", "alt_rpy_rad")}
    extra.update(alt_p_ned_m=f.p_ned_m.tolist(), alt_rpy_rad=f.rpy_rad.tolist(), flipped=True)
    return Fix(f.t_s, f.marker_id, f.method, None, None, p, f.cov_ned_m2, float(rpy[2]),
               f.yaw_var_rad2, f.range_m, f.reproj_px, f.frame_index, rpy, f.cov_pose, f.skew_s, extra)


def _residual(z: np.ndarray, hz: np.ndarray, method: str) -> np.ndarray:
    y = np.asarray(z, float) - np.asarray(hz, float)
    if method == "multi":
        y[3:] = wrap_angle(y[3:])
    elif len(y) > 3:
        y[3:] = wrap_angle(y[3:])
    elif method == "angles":
        y = wrap_angle(y)
    return y


class _Linearisation:
    """The attitude terms of the marker-in-body model at one state ``x``, shared by every
    fix linearised there: ``R_ned<-body`` and the rotations at the angles stepped by
    +-``JACOBIAN_STEP_RAD`` (central differences for the attitude columns of H, the
    position columns are analytic). Computed once per state instead of once per fix;
    the numbers are those of the per-fix computation."""

    __slots__ = ("x", "p_ned_m", "R_nb", "minus_R_bn", "stepped")

    def __init__(self, x: np.ndarray):
        self.x = x
        self.p_ned_m = x[[N, E, D]]
        # R = (Rz(yaw) Ry(pitch)) Rx(roll), as ned_from_body_rpy multiplies; the factors
        # an angle step leaves unchanged are shared (same operations, same numbers)
        roll, pitch, yaw = x[ROLL], x[PITCH], x[YAW]
        eps = JACOBIAN_STEP_RAD
        Rz, Ry, Rx = rot_z(yaw), rot_y(pitch), rot_x(roll)
        Rzy = Rz @ Ry
        self.R_nb = Rzy @ Rx
        self.minus_R_bn = -self.R_nb.T
        self.stepped = [
            (YAW, (rot_z(yaw + eps) @ Ry @ Rx).T, (rot_z(yaw - eps) @ Ry @ Rx).T),
            (ROLL, (Rzy @ rot_x(roll + eps)).T, (Rzy @ rot_x(roll - eps)).T),
            (PITCH, (Rz @ rot_y(pitch + eps) @ Rx).T, (Rz @ rot_y(pitch - eps) @ Rx).T),
        ]

    def marker_body(self, c_ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h, H) of the marker centre ``c_ned_m`` (dock NED, m) seen from the body:
        ``h = R_body<-ned (c - p)`` (m, body FRD) and d h / d x (3 x DIM)."""
        v = c_ned_m - self.p_ned_m
        H = np.zeros((3, DIM))
        H[:, N:D + 1] = self.minus_R_bn
        two_eps = 2 * JACOBIAN_STEP_RAD
        for k, R_bn_plus, R_bn_minus in self.stepped:
            H[:, k] = (R_bn_plus @ v - R_bn_minus @ v) / two_eps
        return self.R_nb.T @ v, H
