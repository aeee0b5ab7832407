"""The track: its life cycle (a state machine) and how it starts.

States, reported as the estimate's ``status`` (docs/formats.md)::

    (none) --a fix fit to start from--> init --init_min_fixes fused capture times and
                                               the start confirmed--> ok
    ok --no fused fix for coast_after_s--> coasting --lost_after_s--> lost --> (none)
    coasting --a fused fix--> ok (or init again: a restart, reset_counter + 1)
    any --the lock-out detector: consistent fixes all rejected--> ok (a restart)

While the lock-out detector weighs a disagreement (``Track.lockout`` not empty) an
``ok`` track is reported ``coasting``: it is not vouched for.

A track starts from a multi fix (:func:`multi_start_state`: its pose fused with the
hull prior) or one marker's stereo or mono fix (:func:`marker_start_state`), chosen by
:meth:`Starts.choose` with the start-up defences of :meth:`Starts.candidate`.

Who may touch this: vispos.filters.ekf and vispos.filters.steps; the functions read the
settings, the autopilot's latest attitude and the tilt bias they are handed.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from vispos.config import FilterConfig
from vispos.filters.association import alternative
from vispos.filters.gating import chi2_threshold, nis
from vispos.filters.measurement import FixModel, Linearisation
from vispos.filters.state import (
    DIM,
    PITCH,
    POSE_IDX,
    ROLL,
    YAW,
    D,
    E,
    N,
    Rewindable,
    block_diag,
    residual,
)
from vispos.geometry import ned_from_body_rpy, wrap_angle
from vispos.records import AttitudeSample, Fix

BiasEstimate = tuple[np.ndarray, np.ndarray]  # (mean, variances) of the autopilot's roll/pitch bias (rad, rad^2)


class Track(Rewindable):
    """The track's life: whether there is one, since when it was confirmed, when it last
    fused a fix. ``n_inits`` counts the starts (``reset_counter`` = starts - 1: the
    autopilot learns from it that a new position need not continue the old one);
    ``accepted_since_init`` the fused capture times since the start; ``t_first_fix`` the
    first frame with a fix while there is no track; ``t_last_fixes`` the newest frame with
    a usable fix, fused or not; ``lockout`` the candidate start poses of the frames whose
    consistent fixes were all rejected."""

    CONFIG = {"cfg": "configuration"}

    def __init__(self, cfg: FilterConfig):
        self.cfg = cfg
        self.initialised = False
        self.n_inits = 0
        self.t_last_accept: float | None = None
        self.t_last_fixes: float | None = None
        self.accepted_since_init = 0
        self.t_first_fix: float | None = None
        self.lockout: list[Fix] = []
        # the start's confirmation (steps.confirm_start): frames fused since the start, and
        # the heading test's sum of squared distances over the frames it could test
        self.confirmed = True
        self.confirm_frames = 0
        self.confirm_d2 = 0.0
        self.confirm_n = 0
        self.confirm_llr = 0.0
        # the heading variance (rad^2) the fused frames' own headings support
        # (heading.heading_budget); None before a track's first fused frame
        self.heading_var_budget: float | None = None
        # that budget's frames in two groups, each (information 1/rad^2, heading rad), both
        # carried by the predictions: the most informative frame since the start, and the
        # rest (the start's own frame among them); heading.heading_budget tests one on the other
        self.heading_max: tuple[float, float] = (0.0, 0.0)
        self.heading_rest: tuple[float, float] = (0.0, 0.0)
        self.heading_q_step = 0.0  # the last prediction's heading-variance growth (rad^2)

    @property
    def reset_counter(self) -> int:
        return max(self.n_inits - 1, 0)

    def status(self, t_s: float) -> str:
        """``lost``, ``coasting``, ``init`` or ``ok`` at ``t_s`` (s), by the time since the
        last fused fix and the fused capture times since the start."""
        since = t_s - self.t_last_accept
        if since > self.cfg.lost_after_s:
            return "lost"
        if since > self.cfg.coast_after_s:
            return "coasting"
        if self.accepted_since_init < self.cfg.advanced.init_min_fixes or not self.confirmed:
            return "init"
        return "ok"

    def started(self, t_s: float) -> None:
        """A new start at ``t_s`` (its state set by the caller): to be confirmed
        (``filter.steps.start_confirmation``)."""
        self.initialised = True
        self.n_inits += 1
        self.accepted_since_init = 0
        self.t_last_accept = t_s
        self.confirmed = not self.cfg.steps.start_confirmation
        self.confirm_frames = 0
        self.confirm_d2 = 0.0
        self.confirm_n = 0
        self.confirm_llr = 0.0
        self.heading_var_budget = None
        self.heading_max = self.heading_rest = (0.0, 0.0)

    # -- the heading budget (heading.heading_budget) ---------------------------------
    def heading_predicted(self, d_psi: float, d_var: float) -> None:
        """One prediction: the budget grows by the heading's process noise ``d_var``
        (rad^2); both frame groups turn by the predicted heading step ``d_psi`` (rad) and
        keep their shares of the budget's information."""
        if self.heading_var_budget is None:
            return
        self.heading_q_step = max(d_var, 0.0)
        grown = self.heading_var_budget + self.heading_q_step
        keep = self.heading_var_budget / grown
        self.heading_var_budget = grown
        self.heading_max = (self.heading_max[0] * keep, self.heading_max[1] + d_psi)
        self.heading_rest = (self.heading_rest[0] * keep, self.heading_rest[1] + d_psi)

    def heading_frame(self, psi: float, var: float) -> None:
        """One fused frame's own heading ``psi`` (rad) at its effective variance ``var``
        (rad^2, scatter and correlation included) joins the budget; the start's frame
        (the budget still None) opens it, in the rest."""
        if self.heading_var_budget is None:
            self.heading_var_budget = var
            self.heading_max, self.heading_rest = (0.0, psi), (1.0 / var, psi)
            return
        self.heading_var_budget = 1.0 / (1.0 / self.heading_var_budget + 1.0 / var)
        new = (1.0 / var, psi)
        if new[0] > self.heading_max[0]:
            self.heading_rest = _pooled(self.heading_rest, self.heading_max)
            self.heading_max = new
        else:
            self.heading_rest = _pooled(self.heading_rest, new)

    def heading_frames_mean(self) -> float | None:
        """The fused frames' own heading (rad): both groups pooled, carried by the
        predictions; None before a track's first fused frame."""
        if self.heading_var_budget is None:
            return None
        return _pooled(self.heading_rest, self.heading_max)[1]

    def heading_var_supported(self, probability: float, track_yaw: float | None = None) -> float:
        """The heading variance (rad^2) the fused frames support without trusting any one
        frame alone. The most informative frame since the start is tested by the rest:
        where they know the heading as well as it does (or as well as
        :data:`HEADING_TEST_STEPS` predictions allow) and their headings are apart within
        the ``probability`` region of both variances, the budget stands. Otherwise the
        frames support what the rest support alone, and never less than the two groups'
        spread (their means apart, weighted by their information); at most
        :data:`HEADING_SUPPORT_MAX_VAR`. At 12-16 m one frame heading in 30-100 was more
        than 4 of its own sigma off (two markers 0.8 m apart), and a young track rested on
        it: the first outputs 1-2 m off, heading 5-9 deg off at a claimed 1-2 deg.

        With the track's heading ``track_yaw`` (rad), also never less than its squared
        error under what the frames support, budget + d^2, d the track's heading less the
        frames' own (:meth:`heading_frames_mean`): the joint update can walk where no frame
        put it (a start at 13.4 m 4.9 deg off while its frames said 1.3 +- 1.9 claimed 1.9
        deg, 1.15 m off). Both tests wait for a second frame (the start's own is ruled by
        the start)."""
        budget = self.heading_var_budget
        (i_max, psi_max), (i_rest, psi_rest) = self.heading_max, self.heading_rest
        if budget is None or i_max <= 0.0:
            return 0.0 if budget is None else budget
        d = float(wrap_angle(psi_max - psi_rest))
        tested = i_rest * max(1.0 / i_max, HEADING_TEST_STEPS * self.heading_q_step) >= 1.0
        if tested and d * d <= chi2_threshold(1, probability) * (1.0 / i_max + 1.0 / i_rest):
            var = budget
        else:
            total = i_max + i_rest
            spread = budget + i_max * i_rest / (total * total) * d * d
            alone = 1.0 / i_rest if i_rest > 0.0 else np.inf
            var = max(budget, min(max(alone, spread), HEADING_SUPPORT_MAX_VAR))
        if track_yaw is not None:
            off = float(wrap_angle(track_yaw - self.heading_frames_mean()))
            var = max(var, budget + off * off)
        return var

    def restarted(self, t_s: float, gap: float) -> str:
        """The fixes after a stale coast restart the track where it is (confirmation
        again, reset_counter + 1); returns the event."""
        self.accepted_since_init = 0
        self.n_inits += 1
        return (f"t={t_s:.2f} s: re-acquired after {gap:.2f} s without an "
                f"accepted fix (reset_counter {self.reset_counter})")

    def ended(self) -> None:
        """The track is lost: wait for a new start."""
        self.initialised = False
        self.t_first_fix = None


def _pooled(a: tuple[float, float], b: tuple[float, float]) -> tuple[float, float]:
    """Two groups of frame headings (information 1/rad^2, heading rad) as one."""
    total = a[0] + b[0]
    if total <= 0.0:
        return (0.0, a[1])
    return (total, float(wrap_angle(a[1] + b[0] / total * wrap_angle(b[1] - a[1]))))


# a frame whose own heading (from its fixes alone) is poorer than this tests no start
# (steps.confirm_start) and is no frame heading (heading.heading_budget): one marker's mono
# fixes, whose heading is free
CONFIRM_MAX_YAW_SIGMA_RAD = float(np.deg2rad(30.0))
# the widest heading variance the budget's support asks for (rad^2): beyond it a frame has no
# heading
HEADING_SUPPORT_MAX_VAR = CONFIRM_MAX_YAW_SIGMA_RAD ** 2
# the rest test the most informative frame where they know the heading as well as it does,
# or as well as the motion allows: within this many predictions' heading-variance growth
# (where each frame is more precise than one prediction, unaided near the markers, the
# rest are the prediction and the gate already tests the frame against it; requiring more
# widened every near frame: docking NEES 1.13 -> 0.81 unaided)
HEADING_TEST_STEPS = 2.0


def hull_prior(cfg: FilterConfig) -> tuple[list[int], np.ndarray, np.ndarray]:
    """The floating-hull prior the motion model reverts to: (state indices [D, roll,
    pitch], mean, covariance) from ``down_mean_m``, ``heave_sigma_m``, ``tilt_sigma_rad``."""
    return ([D, ROLL, PITCH], np.array([cfg.down_mean_m, 0.0, 0.0]),
            np.diag([cfg.heave_sigma_m ** 2, cfg.tilt_sigma_rad ** 2, cfg.tilt_sigma_rad ** 2]))


def start_prior(cfg: FilterConfig, attitude: AttitudeSample | None,
                tilt_bias: BiasEstimate) -> tuple[list[int], np.ndarray, np.ndarray]:
    """The prior a start holds height and tilt to: the hull prior (:func:`hull_prior`),
    with the autopilot's roll and pitch (less their bias) when it gives them, which are
    better than level trim and fused next anyway."""
    h_idx, mean, C = hull_prior(cfg)
    if attitude is not None and cfg.use_attitude:
        b, b_var = tilt_bias
        mean[1:] = attitude.roll_rad - b[0], attitude.pitch_rad - b[1]
        C[1, 1], C[2, 2] = cfg.attitude_tilt_sigma_rad ** 2 + b_var
    return h_idx, mean, C


def multi_start_state(f: Fix, cfg: FilterConfig, attitude: AttitudeSample | None,
                      tilt_bias: BiasEstimate, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(x, P) of a start from a multi fix: its pose and covariance, fused with the hull
    prior (height and tilt revert to the waterline and level trim, what the motion
    model pulls towards; roll and pitch from the autopilot when it gives them). Fused
    now, the prior resolves the direction two markers at one height leave weak (pitch
    against height) at the start, not seconds later. ``scale``: the fix's covariance is
    widened by it first (:func:`start_scale`)."""
    x = np.zeros(DIM)
    P = np.zeros((DIM, DIM))
    x[POSE_IDX] = np.concatenate([f.p_ned_m, f.rpy_rad])
    P[np.ix_(POSE_IDX, POSE_IDX)] = f.cov_pose * cfg.fix_noise_scale * scale
    h_idx, mean, C = start_prior(cfg, attitude, tilt_bias)
    H = np.zeros((3, DIM))
    H[[0, 1, 2], h_idx] = 1.0
    K = np.linalg.solve(H @ P @ H.T + C, H @ P).T
    x = x + K @ (mean - H @ x)
    IKH = np.eye(DIM) - K @ H
    P = IKH @ P @ IKH.T + K @ C @ K.T
    return x, 0.5 * (P + P.T)


def marker_start_state(f: Fix, c_ned_m: np.ndarray, cfg: FilterConfig, attitude: AttitudeSample | None,
                       tilt_bias: BiasEstimate, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """(x, P) of the pose part of a start from one marker's fix (marker centre ``c_ned_m``,
    dock NED, m): p = c - R_nb(roll, pitch, yaw) m_body. The position error is tied to the
    heading error (range x yaw): that correlation is kept, or the next fix of the same
    marker looks like an outlier. Roll and pitch from the autopilot when it gives them,
    else level within 3 degrees. ``scale``: the pose covariance is widened by it
    (:func:`start_scale`)."""
    x = np.zeros(DIM)
    P = np.zeros((DIM, DIM))
    x[YAW] = f.yaw_rad
    tilt_var = np.deg2rad(3.0) ** 2
    if attitude is not None and cfg.use_attitude:
        b, b_var = tilt_bias
        x[ROLL], x[PITCH] = attitude.roll_rad - b[0], attitude.pitch_rad - b[1]
        tilt_var = cfg.attitude_tilt_sigma_rad ** 2 + float(b_var.max())
    R_nb = ned_from_body_rpy(x[ROLL], x[PITCH], x[YAW])
    x[[N, E, D]] = c_ned_m - R_nb @ f.p_marker_body_m
    # d p / d [m_body, roll, pitch, yaw]
    J = np.zeros((3, 6))
    J[:, :3] = -R_nb
    for k, idx in enumerate((ROLL, PITCH, YAW)):
        xp, xm = x.copy(), x.copy()
        xp[idx] += 1e-6
        xm[idx] -= 1e-6
        J[:, 3 + k] = -(ned_from_body_rpy(xp[ROLL], xp[PITCH], xp[YAW]) -
                        ned_from_body_rpy(xm[ROLL], xm[PITCH], xm[YAW])) @ f.p_marker_body_m / 2e-6
    C_in = block_diag([f.cov_body_m2 + cfg.map_sigma_m ** 2 * np.eye(3),  # the map is a survey too
                       np.diag([tilt_var, tilt_var, f.yaw_var_rad2])])
    idx = [N, E, D, ROLL, PITCH, YAW]
    Jfull = np.zeros((6, 6))
    Jfull[:3] = J
    Jfull[3:, 3:] = np.eye(3)
    P[np.ix_(idx, idx)] = Jfull @ C_in @ Jfull.T * scale
    return x, P


# the flat start's prior on north, east (m) and, where the frame's fixes measure it, the
# heading (rad): wide enough to carry no information at any range we see markers from
FLAT_POS_SIGMA_M = 100.0
FLAT_YAW_SIGMA_RAD = 1.0


def flat_start_state(f: Fix | None, x_lin: np.ndarray, cfg: FilterConfig, attitude: AttitudeSample | None,
                     tilt_bias: BiasEstimate) -> tuple[np.ndarray, np.ndarray]:
    """(x, P) of the pose part of a start whose frame's fixes are fused into it next
    (``filter.advanced.start_prior: flat``): the start fix's pose ``x_lin`` is only where the
    update is linearised, the prior says nothing of north, east and (unless the start fix is
    mono) heading, and the hull prior (with the autopilot's roll and pitch when it gives them)
    holds height and tilt. The frame's fixes then give the covariance, once.

    Why not the fix's own covariance: it is linearised at the fix's pose, and at range that
    pose can be many degrees off (a lone marker's yaw: 21 deg at 16 m, its claimed sigma
    12 deg). The start's position-heading correlation is then a straight line where the truth
    is an arc about the marker, and fused with the same frame's fixes (the same corners
    again) it locked a heading 10.6 deg off at a claimed 0.34 deg; from the flat prior the
    same two stereo fixes give 4.1 deg at a claimed 2.0 (docs/faults.md "Long range").
    A mono fix's heading (IPPE) is never fused as a measurement, so a mono start keeps it,
    with its variance, as the heading prior: counted once. ``f`` None: the heading free
    too (a frame's own heading, steps.confirm_start)."""
    x = x_lin.copy()
    P = np.zeros((DIM, DIM))
    P[N, N] = P[E, E] = FLAT_POS_SIGMA_M ** 2
    P[YAW, YAW] = f.yaw_var_rad2 if f is not None and f.method.startswith("mono") else FLAT_YAW_SIGMA_RAD ** 2
    h_idx, mean, C = start_prior(cfg, attitude, tilt_bias)
    x[h_idx] = mean
    P[np.ix_(h_idx, h_idx)] = C
    return x, P


def flat_covered(f: Fix, frame: list[Fix]) -> bool:
    """Whether the frame's fixes fused next carry everything the start fix ``f`` knows, so
    that a flat start (:func:`flat_start_state`) loses nothing: a marker's own fix is fused
    next; a multi fix is covered when every marker it solved has a stereo fix in the frame.
    A multi fix over a marker whose stereo fix failed (only its monos left) knows more than
    the frame fuses: its pose's covariance is kept (a flat start there took its heading
    from the one stereo marker's orientation, heavy-tailed: 27 deg off at a claimed 2)."""
    if f.method != "multi":
        return True
    ids = set(f.marker_id) if isinstance(f.marker_id, tuple) else {f.marker_id}
    return ids <= {g.marker_id for g in frame if g.method == "stereo"}


def start_scale(cfg: FilterConfig, fused_next: bool) -> float:
    """How much the start fix's covariance is widened in the start state.

    A track started at the top of a frame (``fused_next``) has the frame's fixes fused into
    it at once, and the fix it started from shares its corners with them (the multi fix is
    every marker's corners; a stereo start is itself one of them): at full weight the frame
    is counted twice, and the start claims twice the information it has. Where the pose is
    weakly determined (two markers at 16 m: the heading rests on their depth difference)
    the start's heading was 5x too certain (a multi fix at 15.8 m: 2.9 deg off at a claimed
    0.54 deg, carried on by the autopilot's gyro). ``filter.advanced.start_prior_scale``
    widens it (100: the start is a linearisation point and its frame's fixes give the
    covariance). A start after the frame was gated (the lock-out detector's) adds what the
    frame did not: at full weight."""
    return cfg.advanced.start_prior_scale if fused_next else 1.0


class Starts:
    """Which fix a track starts from, with the start-up defences (a start the filter
    would then defend against every later fix is the costliest error it can make).
    ``events``: the filter's event list (appended to); ``attitude`` and ``tilt_bias``:
    callables giving the autopilot's latest sample and the tilt bias now."""

    def __init__(self, cfg: FilterConfig, model: FixModel, events: list[str],
                 attitude: Callable[[], AttitudeSample | None], tilt_bias: Callable[[], BiasEstimate],
                 gate_probability: Callable[[str], float]):
        self.cfg = cfg
        self.model = model
        self.events = events
        self.attitude = attitude
        self.tilt_bias = tilt_bias
        self.gate_probability = gate_probability

    def candidate(self, fixes: list[Fix]) -> Fix | None:
        """The first multi fix fit to start (or restart) a track: precise enough
        (``init_max_pos_sigma_m``), its attitude resolved (:meth:`resolve_by_attitude`),
        agreeing with the frame's stereo fixes (:meth:`agrees_with_stereo`)."""
        limit2 = self.cfg.init_max_pos_sigma_m ** 2
        for f in fixes:
            if f.method == "multi" and np.linalg.eigvalsh(f.cov_ned_m2[:2, :2]).max() < limit2:
                f = self.resolve_by_attitude(f)
                if f is not None and self.agrees_with_stereo(f, fixes):
                    return f
        return None

    def choose(self, t_s: float, t_first_fix: float | None, fixes: list[Fix]) -> Fix | None:
        """The fix to start a track from at ``t_s``, or None: a :meth:`candidate`, else a
        single marker's stereo fix (its pose triangulated, unique) at once, a mono fix only
        after ``init_wait_for_multi_s`` without a multi fix to start from."""
        limit2 = self.cfg.init_max_pos_sigma_m ** 2
        cand = self.candidate(fixes)
        if cand is not None:
            return cand
        waited = t_first_fix is not None and t_s - t_first_fix >= self.cfg.init_wait_for_multi_s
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

    def hull_plausible(self, f: Fix) -> bool:
        """Without the autopilot's attitude, a multi pose to start from must have a height,
        roll and pitch the hull prior finds plausible at the gate probability. A blurred
        solve can land on a wrong minimum (pitched by ~10 degrees and a metre low, the
        direction two markers at one height leave weak) with too small a covariance.
        (``filter.steps.start_checks``.)"""
        if not self.cfg.steps.start_checks:
            return True
        _, mean, C = hull_prior(self.cfg)
        z = np.array([f.p_ned_m[2], f.rpy_rad[0], f.rpy_rad[1]])
        d2 = nis(z - mean, C + f.cov_pose[2:5, 2:5])
        if d2 <= chi2_threshold(3, self.cfg.gate_probability):
            return True
        self.events.append(f"t={f.t_s:.2f} s: multi fix {f.marker_id} not used to start: down "
                           f"{f.p_ned_m[2]:.2f} m, roll {np.rad2deg(f.rpy_rad[0]):.1f} deg, pitch "
                           f"{np.rad2deg(f.rpy_rad[1]):.1f} deg are not plausible for a floating "
                           f"hull (filter.down_mean_m, heave_sigma_m, tilt_sigma_rad)")
        return False

    def resolve_by_attitude(self, f: Fix) -> Fix | None:
        """A multi fix fit to start from, checked against the autopilot's attitude when there
        is one: roll and pitch, with the compass yaw as a weak vote (sigma
        ``compass_sigma_rad`` plus 5 degrees). An ambiguous fix (two pose minima, the planar
        flip) is resolved by it; a fix (or both minima) that disagrees with it is refused.
        Without attitude an unambiguous fix with a plausible height and tilt is taken as
        it is, an ambiguous one refused."""
        a = self.attitude()
        if a is None or not self.cfg.use_attitude:
            return None if f.extra.get("ambiguous") or not self.hull_plausible(f) else f
        b, b_var = self.tilt_bias()
        s_tilt2 = self.cfg.attitude_tilt_sigma_rad ** 2 + float(b_var.max())
        s_yaw2 = (self.cfg.compass_sigma_rad + np.deg2rad(5.0)) ** 2

        def d2(g: Fix) -> float:
            e = wrap_angle(np.asarray(g.rpy_rad) - np.array([a.roll_rad - b[0], a.pitch_rad - b[1],
                                                               a.yaw_rad]))
            return float(e[0] ** 2 / (s_tilt2 + g.cov_pose[3, 3]) + e[1] ** 2 / (s_tilt2 + g.cov_pose[4, 4])
                         + e[2] ** 2 / (s_yaw2 + g.cov_pose[5, 5]))

        limit = chi2_threshold(3, self.cfg.gate_probability)
        cands = [f, alternative(f)] if f.extra.get("ambiguous") else [f]
        scored = sorted((d2(g), k, g) for k, g in enumerate(cands))
        best_d2, _, best = scored[0]
        if best_d2 > limit:
            return None  # neither pose agrees with the autopilot
        if len(scored) > 1 and scored[1][0] - best_d2 < self.cfg.advanced.multi_decide_d2:
            return None  # the attitude does not tell the flip apart
        return best

    def agrees_with_stereo(self, f: Fix, fixes: list[Fix]) -> bool:
        """A multi fix to start from must predict, from its start state, the frame's own
        stereo fixes of its markers (triangulated, independent of the pose solve's
        minimum) within the gate: a blurred solve on a wrong minimum does not.
        (``filter.steps.start_checks``.)"""
        if not self.cfg.steps.start_checks:
            return True
        ids = set(f.marker_id) if isinstance(f.marker_id, tuple) else {f.marker_id}
        x, P = multi_start_state(f, self.cfg, self.attitude(), self.tilt_bias())
        lin = Linearisation(x)
        limit = chi2_threshold(3, self.gate_probability("stereo"))
        for g in fixes:
            if g.method != "stereo" or g.marker_id not in ids or g.p_marker_body_m is None:
                continue
            z, H, h, R = self.model.model(g, lin, with_yaw=False)
            d2 = nis(residual(z, h, g.method), H @ P @ H.T + R)
            if d2 > limit:
                self.events.append(f"t={f.t_s:.2f} s: multi fix {f.marker_id} not used to start: "
                                   f"the stereo fix of marker {g.marker_id} disagrees with it "
                                   f"(NIS {d2:.1f} > {limit:.1f})")
                return False
        return True
