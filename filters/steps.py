"""One frame through the filter, as an ordered table of named steps.

:data:`FRAME_STEPS` run in order on a :class:`Frame` (the frame's fixes and the gate
records so far); a step returns the frame's result to end it early, or None to go on.
:func:`capture_times` runs :data:`CAPTURE_STEPS` on each capture time's fixes (fixes of
one capture time are fused together; a skewed right image is a later one).

Each step says what fault it handles and which scene shows it (the scenes are
vispos/simulator/scenarios, docs/faults.md). The steps that handle a fault can be
switched off (``filter.steps``; bench/ablation.py prints what each one does); the
others (time order, the checks, the gates, the fusion) are the filter itself.

Where a new check goes: a function here taking ``(nf, fr)`` (frame) or ``(nf, fr, ct)``
(capture time), its place in the table, a switch in ``FilterStepsConfig``
(vispos/config.py) and config/thesis.yaml, a scene in the fault bench that shows it.

Who may touch this: vispos.filters.ekf runs the tables; the steps read and change the
NavFilter they are handed (its EKF, track, adapters, events) and nothing else.
"""

from __future__ import annotations

import dataclasses
import math
from typing import TYPE_CHECKING

import numpy as np

from vispos.filters.association import (
    joint_inconsistent,
    lone_monos_off_the_rest,
    one_camera_of_unsynchronised,
    resolve_by_prediction,
)
from vispos.filters.gating import chi2_threshold, gate, nis
from vispos.filters.heading import heading_budget
from vispos.filters.measurement import Linearisation, Measurement, batch_update
from vispos.filters.state import TIME_EPS_S, YAW, E, N, residual
from vispos.filters.track import CONFIRM_MAX_YAW_SIGMA_RAD, flat_start_state
from vispos.geometry import wrap_angle
from vispos.records import Fix, GateReason, GateRecord, NavEstimate
from vispos.validity import check_finite, check_shape

if TYPE_CHECKING:
    from vispos.filters.ekf import NavFilter

Result = tuple[list[GateRecord], NavEstimate | None]

# a start is confirmed at once where this many of its own heading sigma move the position
# less than filter.advanced.confirm_offset_m across the line of sight: the long-range
# scenes' bad starts were 3.4-4 of their claimed sigma off (steps.confirm_start)
CONFIRM_START_SIGMAS = 4.0


def record(f: Fix, accepted: bool, d2, thr, reason: str) -> GateRecord:
    """The gate record of fix ``f`` (``d2``: its NIS, ``thr``: its gate, when gated)."""
    return GateRecord(f.t_s, f.marker_id, f.method, accepted,
                      None if d2 is None else float(d2), None if thr is None else float(thr), reason)


@dataclasses.dataclass(slots=True)
class Frame:
    """The frame being processed: its time ``t_s`` (s), the fixes still in play (input
    order), the gate records so far, and whether a stale coast was resumed without a
    restart (``resumed``)."""

    t_s: float
    fixes: list[Fix]
    gates: list[GateRecord] = dataclasses.field(default_factory=list)
    resumed: bool = False

    def ordered(self, priority: dict[str, int]) -> list[Fix]:
        """The fixes by fusion priority (filter.fuse), then input order."""
        order = sorted(range(len(self.fixes)), key=lambda i: (priority.get(self.fixes[i].method, 9), i))
        return [self.fixes[i] for i in order]

    def refuse(self, f: Fix, reason: str) -> None:
        self.gates.append(record(f, False, None, None, reason))


@dataclasses.dataclass(slots=True)
class CaptureTime:
    """One capture time's fixes (priority order) against the prior ``x0``, ``P0`` at its
    time ``t_g`` (``lin0``: the linearisation there); ``batch``: the measurements that
    passed their gates so far; ``yaw_multi``: the multi fix that teaches the yaw noise;
    ``repeats``: each fix's view repeats at the start of the capture time (steps.view_repeats)."""

    t_g: float
    fixes: list[Fix]
    x0: np.ndarray
    P0: np.ndarray
    lin0: Linearisation
    batch: list[Measurement] = dataclasses.field(default_factory=list)
    yaw_multi: Fix | None = None
    repeats: dict[int, int] = dataclasses.field(default_factory=dict)  # id(fix) -> ViewRepeats.repeats

    def drop(self, fr: Frame, dropped: dict[int, str]) -> None:
        """Keep the batch's ``dropped`` {index: reason} out, with their records."""
        for k, why in dropped.items():
            m = self.batch[k]
            fr.gates.append(record(m.fix, False, m.gate.nis, m.gate.threshold, why))
            m.verdict = why
        self.batch = [m for k, m in enumerate(self.batch) if k not in dropped]


# -- frame steps ----------------------------------------------------------------------

def out_of_order(nf: NavFilter, fr: Frame) -> Result | None:
    """A frame older than the filter's time (past the history's rewind): refused whole."""
    if nf.t_s is not None and fr.t_s < nf.t_s - TIME_EPS_S:
        for f in fr.fixes:
            fr.refuse(f, f"out_of_order: t {f.t_s:.3f} < filter time {nf.t_s:.3f}")
        return fr.gates, None
    return None


def checks(nf: NavFilter, fr: Frame) -> None:
    """The consistency checks (vispos/fixes/checks.py) were run by the FixMaker: a fix
    that failed one is refused here with its reason; a fix from a log is checked for its
    shape and non-finite values again (hostile input never reaches the EKF)."""
    usable = []
    for f in fr.fixes:
        why = f.extra.get("check_failed") or check_shape(f) or check_finite(f)
        if why:
            fr.refuse(f, f"check {why}")
        else:
            usable.append(f)
    fr.fixes = usable
    if fr.fixes and nf.track.t_first_fix is None:
        nf.track.t_first_fix = fr.t_s


def lost(nf: NavFilter, fr: Frame) -> Result | None:
    """With a track: predict to the frame; a track without a fused fix for
    ``lost_after_s`` ends here (one ``lost`` estimate, then a new start)."""
    if not nf.track.initialised:
        return None
    nf._predict(fr.t_s)
    if nf.track.status(fr.t_s) != "lost":
        return None
    est = nf._estimate(fr.t_s, "lost")
    for f in fr.fixes:
        fr.refuse(f, "lost: filter reset")
    nf.track.ended()
    return fr.gates, est


def unsynchronised(nf: NavFilter, fr: Frame) -> None:
    """An unsynchronised pair (the cameras stamped together but not of one instant: a
    dropped or free-running trigger; scenes fault_skew_unstamped): with a track, one
    camera's fixes are kept (association.one_camera_of_unsynchronised); without one there
    is no prediction to tell which camera is right, and none is kept.
    (``filter.steps.unsynchronised``; off: such fixes are gated like any other.)"""
    if not nf.cfg.steps.unsynchronised:
        return
    if nf.track.initialised:
        kept, refused = one_camera_of_unsynchronised(fr.fixes, nf._ekf.x, nf._ekf.P,
                                                     nf.model, nf.cfg, nf._priority,
                                                     nf._gate_probability)
        for f, why in refused:
            fr.refuse(f, why)
        fr.fixes = kept
        return
    if any(f.extra.get("unsynchronised") for f in fr.fixes):
        for f in fr.fixes:
            if f.extra.get("unsynchronised"):
                fr.refuse(f, "unsynchronised pair: no prediction yet to tell which camera is right")
        fr.fixes = [f for f in fr.fixes if not f.extra.get("unsynchronised")]


def stale_restart(nf: NavFilter, fr: Frame) -> None:
    """After more than ``2 x coast_after_s`` without any fix, accepted or not (a stall, a
    long occlusion: scenes fault_stall, fault_teleport), the coasted state is stale: the
    vessel may be anywhere its motion allows, or somewhere else entirely. When the frame
    has a fix fit to start a track (Starts.candidate: the start-up defences), the track
    restarts from it, as at start-up (reset_counter + 1, status ``init`` until confirmed),
    rather than gating the new fixes against the stale prediction, which can take in one
    loosely gated fix and then lock out the rest (teleport recovery 0.6 -> 0.4 s at 5 fps).
    Without such a fix the coasted state is kept and the first fused fixes restart the
    track (:func:`reacquire`). A fix that continues the coasted track (a few dropped
    frames, not a teleport: :func:`candidate_continues`) restarts nothing and marks the
    frame ``resumed``. (``filter.steps.stale_restart``.)"""
    tr = nf.track
    if not tr.initialised or not nf.cfg.steps.stale_restart:
        return
    t_s = fr.t_s
    stale = 2.0 * nf.cfg.coast_after_s
    if (tr.t_last_accept is None or t_s - tr.t_last_accept <= stale
            or tr.t_last_fixes is None or t_s - tr.t_last_fixes <= stale):
        return  # fixes kept coming and were gated away: the lock-out detector's case
    cand = nf.starts.candidate(fr.ordered(nf._priority))
    if cand is None:
        return
    gap = t_s - tr.t_last_accept
    if candidate_continues(nf, cand):
        nf.events.append(f"t={t_s:.2f} s: re-acquired after {gap:.2f} s without an accepted fix: "
                         f"the multi fix continues the coasted track (no restart)")
        fr.resumed = True
        return
    nf._initialise(t_s, cand, frame=fr.fixes)
    tr.lockout = []
    nf.events.append(f"t={t_s:.2f} s: re-acquired after {gap:.2f} s without an accepted fix: "
                     f"re-initialised from the multi fix (reset_counter {tr.reset_counter})")


def start(nf: NavFilter, fr: Frame) -> Result | None:
    """Without a track: start one from the frame's best fix (Starts.choose), or refuse
    the frame's fixes while waiting for one."""
    if fr.fixes:
        tr = nf.track
        tr.t_last_fixes = fr.t_s if tr.t_last_fixes is None else max(tr.t_last_fixes, fr.t_s)
    if nf.track.initialised:
        return None
    init_fix = nf.starts.choose(fr.t_s, nf.track.t_first_fix, fr.ordered(nf._priority))
    if init_fix is None:
        for f in fr.fixes:
            fr.refuse(f, "waiting for initialisation")
        return fr.gates, None
    nf._initialise(fr.t_s, init_fix, frame=fr.fixes)
    return None


def capture_times(nf: NavFilter, fr: Frame) -> None:
    """Each capture time of the frame in time order (a skewed right image is a later one):
    predict to it, then :data:`CAPTURE_STEPS`, then fuse what is left."""
    used: set[tuple[str, int]] = set()
    groups: dict[float, list[Fix]] = {}
    for f in sorted(fr.ordered(nf._priority), key=lambda f: f.t_s):
        groups.setdefault(f.t_s, []).append(f)
    for t_g, fixes in groups.items():
        if not nf.track.initialised:  # a start refuted by an earlier capture time (confirm_start)
            for f in fixes:
                fr.refuse(f, "start refuted: waiting for initialisation")
            continue
        if t_g < nf.t_s - TIME_EPS_S:
            for f in fixes:
                fr.refuse(f, f"out_of_order: t {t_g:.3f} < filter time {nf.t_s:.3f}")
            continue
        nf._predict(t_g)
        # the fixes' noise scale the frames' heading scatter shows (heading.heading_budget)
        nf.model.scatter_scale = nf.heading_scatter.scale if nf.cfg.steps.heading_budget else 1.0
        # the view repeats' factor on each fix's noise (steps.view_repeats)
        repeats = {id(f): nf.view_repeats.repeats(f) for f in fixes} \
            if nf.cfg.steps.view_repeats and nf.track.initialised else {}
        nf.model.fix_scale = {k: 1.0 + n for k, n in repeats.items()}
        x0, P0 = nf._ekf.x.copy(), nf._ekf.P.copy()
        ct = CaptureTime(t_g, fixes, x0, P0, Linearisation(x0), repeats=repeats)
        for step in CAPTURE_STEPS:
            step(nf, fr, ct, used)
        fuse(nf, fr, ct)


def lockout(nf: NavFilter, fr: Frame) -> None:
    """Re-initialise when every fix is gated away frame after frame while the fixes agree
    with one another: the filter, not the fixes, is wrong (a bad start, a teleport after
    a stall: scenes fault_teleport, fault_unknown_heading). After ``lockout_frames`` such
    frames whose start candidates agree (within ``lockout_agree_m`` plus
    ``lockout_max_speed_mps`` per second) the track restarts from the newest, confirmed
    at once. Increments reset_counter and says so in the events.
    (``filter.steps.lockout``.)"""
    if not nf.cfg.steps.lockout:
        return
    tr, adv, records = nf.track, nf.cfg.advanced, fr.gates
    accepted = any(g.accepted for g in records)
    gated = [g for g in records if not g.accepted and g.kind is GateReason.NIS]
    if accepted or not gated:
        tr.lockout = []
        return
    cand = nf.starts.candidate(fr.fixes)
    if cand is None:
        return
    prev = tr.lockout[-1] if tr.lockout else None
    if prev is not None:
        dt = cand.t_s - prev.t_s
        jump = np.linalg.norm(cand.p_ned_m[:2] - prev.p_ned_m[:2])
        if jump > adv.lockout_agree_m + adv.lockout_max_speed_mps * dt:
            tr.lockout = []  # the fixes disagree among themselves: not a lock-out
    tr.lockout.append(cand)
    if len(tr.lockout) < nf.cfg.lockout_frames:
        return
    n = len(tr.lockout)
    nf._initialise(fr.t_s, cand, fused_next=False)  # the frame was gated already
    tr.accepted_since_init = adv.init_min_fixes  # confirmed by n agreeing frames
    tr.confirmed = True
    tr.lockout = []
    nf.events.append(f"t={fr.t_s:.2f} s: re-initialised (reset_counter {tr.reset_counter}): "
                     f"{n} frames of consistent fixes all rejected")
    for k, g in enumerate(records):
        if g.t_s == cand.t_s and g.method == cand.method and g.marker_id == cand.marker_id:
            records[k] = record(cand, True, g.nis, g.threshold,
                              f"re-initialised: lock-out after {n} rejected frames")


FRAME_STEPS = (out_of_order, checks, lost, unsynchronised, stale_restart, start, capture_times, lockout)


# -- capture-time steps ---------------------------------------------------------------

def manoeuvre(nf: NavFilter, fr: Frame, ct: CaptureTime, used: set) -> None:
    """A wider prior for a manoeuvre the motion model did not expect (scene
    fault_hard_turn).

    When the track is ``ok`` and fresh (a fix fused within ``coast_after_s``), and the
    capture time's multi fix (two or more markers, past the consistency checks, not
    ambiguous) fails its gate against the prediction but passes it with the motion noise
    since the last fused fix raised ``filter.advanced.manoeuvre_q_scale`` times, that prior
    is used for this capture time (an event says so). A hard turn's onset outruns a
    white-acceleration model in a few frames: unaided, every fix of three frames (NIS
    30-38 against gates of 24-28) was gated away and the track re-initialised with a
    reset. A teleport or a phantom pose is metres off and still fails; the fixes that
    pass are fused as usual. (``filter.steps.manoeuvre``.)"""
    adv, tr = nf.cfg.advanced, nf.track
    if (not nf.cfg.steps.manoeuvre or adv.manoeuvre_q_scale <= 1.0 or tr.t_last_accept is None
            or tr.status(ct.t_g) != "ok"):
        return
    gap = ct.t_g - tr.t_last_accept
    if not 0.0 < gap <= nf.cfg.coast_after_s:
        return
    multi = [f for f in ct.fixes if f.method == "multi" and f.cov_pose is not None
             and not any(f.extra.get(k) for k in ("ambiguous", "unsynchronised", "map_conflict"))]
    if not multi:
        return
    z, H, h, R = nf.model.model(multi[0], ct.lin0)
    y = residual(z, h, "multi")
    thr = chi2_threshold(len(z), nf._gate_probability("multi"))
    d2 = nis(y, H @ ct.P0 @ H.T + R)
    if d2 <= thr:
        return
    P_m = ct.P0 + (adv.manoeuvre_q_scale - 1.0) * nf.noise.q_scale * nf._motion_q(gap)
    d2_m = nis(y, H @ P_m @ H.T + R)
    if d2_m > thr:
        return
    nf.events.append(f"t={ct.t_g:.2f} s: manoeuvre: the multi fix {multi[0].marker_id} fits only a "
                     f"wider motion noise (NIS {d2:.1f} -> {d2_m:.1f}, gate {thr:.1f})")
    ct.P0 = 0.5 * (P_m + P_m.T)
    nf._ekf.P = ct.P0.copy()


def gates(nf: NavFilter, fr: Frame, ct: CaptureTime, used: set) -> None:
    """Each fix against the prior, one by one: refused when its method or marker is
    unknown, when its corners are in a fix fused already in this capture time (fused
    twice, the covariance would lie: ``redundant``), or when its NIS exceeds the gate of
    its method (``gate_probability``, ``gate_probability_by_method``). An ambiguous multi
    fix takes the pose minimum that fits the prediction. The multi fix also teaches the
    tilt-noise and tilt-bias adapters (whether or not it is fused: what counts there is
    that it fits the prediction) and the yaw-acceleration one."""
    for f in ct.fixes:
        if f.method not in nf._priority:
            fr.refuse(f, f"unknown method {f.method!r}")
            continue
        if f.method != "multi" and f.marker_id not in nf.markers:
            fr.refuse(f, "marker not in map")
            continue
        if f.method == "multi":
            f = resolve_by_prediction(f, ct.x0, ct.P0, nf.model, ct.lin0)
        m = nf.model.measure(f, ct.lin0, ct.P0, nf._gate_probability(f.method))
        m.gate = gate(m.y, m.S, m.p_gate)  # its NIS against the prior, whatever becomes of it
        if f.method == "multi":
            aided = nf._aided()
            nf.tilt_noise.update(f, m.gate.accepted, nf.last_attitude, aided, nf._ekf.x, nf._ekf.P)
            event = nf.tilt_bias.update(f, m.gate.accepted, nf.last_attitude, aided, nf._ekf.P)
            if event:
                nf.events.append(event)
            if ct.yaw_multi is None and not f.extra.get("ambiguous"):
                # it passed the checks; not its gate: a heading the prediction lost
                # (the case that matters) must still teach the yaw noise
                ct.yaw_multi = f
        if m.cover & used:
            m.verdict = "redundant: its corners are in a fused fix of this frame"
            fr.gates.append(record(f, False, m.gate.nis, m.gate.threshold, m.verdict))
            continue
        if not m.gate.accepted:
            m.verdict = m.gate.reason
            fr.gates.append(record(f, False, m.gate.nis, m.gate.threshold, m.gate.reason))
            continue
        used |= m.cover
        ct.batch.append(m)
    if ct.yaw_multi is not None:
        nf.yaw_accel.learn(ct.yaw_multi)


def joint_consistency(nf: NavFilter, fr: Frame, ct: CaptureTime, used: set) -> None:
    """Fixes that passed their gates one by one but disagree together (a phantom copy
    among monos under a wide prior: scenes fault_phantom, the held-out rehearsal):
    association.joint_inconsistent. (``filter.steps.joint_consistency``.)"""
    if nf.cfg.steps.joint_consistency and len(ct.batch) > 1:
        ct.drop(fr, joint_inconsistent(ct.batch, ct.P0, nf.cfg))


def lone_monos(nf: NavFilter, fr: Frame, ct: CaptureTime, used: set) -> None:
    """A mono fix of a marker no other fused fix covers, off the state the others give
    (second rig, seed 101: a small marker's mono fix 16 cm off):
    association.lone_monos_off_the_rest. (``filter.steps.lone_monos``.)"""
    if nf.cfg.steps.lone_monos and len(ct.batch) > 1:
        ct.drop(fr, lone_monos_off_the_rest(ct.batch, ct.P0, nf._gate_probability))


def confirm_start(nf: NavFilter, fr: Frame, ct: CaptureTime, used: set) -> None:
    """A new track is not vouched ``ok`` until the frames after its start confirm its
    heading: a start rests on one frame, and at range one frame's heading rests on two
    markers' depth difference, heavy-tailed (long-range scenes: a frame 3.4 of its sigma off
    started a track 5.9 deg off at a claimed 1.5, carried for seconds by the gyro).

    Each fused capture time after the start gives its own heading from nothing (its fixes
    alone, from a flat prior: track.flat_start_state), independent of the track's:
    ``dpsi = psi_frame - psi_track``, ``s^2 = var_frame + var_track``. Two questions:

    * refuted: the squared distances ``dpsi^2 / s^2`` summed over the frames tested exceed
      the chi-square quantile ``confirm_probability`` (1 % false alarms): the track restarts
      from this frame (reset_counter + 1; it was never ``ok``);
    * confirmed early: a sequential probability ratio test of "the heading is right"
      against "it is off by ``delta`` either way", ``delta`` the heading error that would put
      the position ``confirm_offset_m`` off across the line of sight at the frame's range,
      reaches its lower bound (``ln(0.01 / 0.99)`` at 0.99): near the markers one frame does it
      (a 0.5 deg heading at 5 m against 5.7 deg), far away it takes several;
    * else confirmed after ``confirm_frames`` frames without a refutation.

    A start precise enough that ``CONFIRM_START_SIGMAS`` of its heading sigma stay under
    ``confirm_offset_m`` at its range is confirmed at once (:func:`confirm_at_once`: near the
    markers, no delay).

    A frame whose own heading is poorer than ``CONFIRM_MAX_YAW_SIGMA_RAD`` (one mono marker)
    tests nothing but counts. (``filter.steps.start_confirmation``.)"""
    tr = nf.track
    if tr.confirmed or not ct.batch or tr.accepted_since_init == 0:
        return  # confirmed, nothing to fuse, or the start's own frame
    adv = nf.cfg.advanced
    fixes = [m.fix for m in ct.batch]
    rng = _nearest_range_m(fixes)
    x_f, P_f = flat_start_state(None, ct.x0, nf.cfg, nf.last_attitude, nf._tilt_bias())
    x_f, P_f = batch_update(x_f, P_f, fixes, nf.model)
    tr.confirm_frames += 1
    if P_f[YAW, YAW] <= CONFIRM_MAX_YAW_SIGMA_RAD ** 2:
        dpsi = float(wrap_angle(x_f[YAW] - ct.x0[YAW]))
        s2 = float(P_f[YAW, YAW] + ct.P0[YAW, YAW])
        tr.confirm_d2 += dpsi * dpsi / s2
        tr.confirm_n += 1
        limit = chi2_threshold(tr.confirm_n, adv.confirm_probability)
        if tr.confirm_d2 > limit:
            why = (f"t={ct.t_g:.2f} s: start not confirmed: the heading of the {tr.confirm_n} frames "
                   f"after it disagrees (sum d^2 {tr.confirm_d2:.1f} > {limit:.1f}; this frame's "
                   f"{np.rad2deg(x_f[YAW]):.1f} deg against the track's {np.rad2deg(ct.x0[YAW]):.1f})")
            start_fix = nf.starts.choose(ct.t_g, tr.t_first_fix, fixes)
            if start_fix is None:
                nf.events.append(f"{why}: no fix of this frame fit to start from "
                                 f"(filter.init_max_pos_sigma_m): the track ended")
                ct.drop(fr, dict.fromkeys(range(len(ct.batch)), "start refuted: waiting for initialisation"))
                tr.ended()
                return
            nf.events.append(f"{why}: restarted from this frame")
            nf._initialise(ct.t_g, start_fix, frame=fixes)
            ct.x0, ct.P0 = nf._ekf.x.copy(), nf._ekf.P.copy()
            ct.lin0 = Linearisation(ct.x0)
            return
        if rng is not None:
            delta = adv.confirm_offset_m / rng
            # ln of [N(dpsi; +-delta, s^2) / 2 + ...] / N(dpsi; 0, s^2), two-sided
            a = delta * dpsi / s2
            tr.confirm_llr += -0.5 * delta * delta / s2 + abs(a) + math.log1p(math.exp(-2.0 * abs(a))) - math.log(2.0)
            p = adv.confirm_probability
            if tr.confirm_llr <= math.log((1.0 - p) / p):
                tr.confirmed = True
                return
    if tr.confirm_frames >= adv.confirm_frames:
        tr.confirmed = True


def confirm_at_once(nf: NavFilter, ct: CaptureTime) -> None:
    """After a start's own frame is fused (from :func:`fuse`): the start is confirmed at
    once where it rules out the offset itself, ``CONFIRM_START_SIGMAS`` of its heading
    sigma putting the position less than ``confirm_offset_m`` off at this range (near the
    markers, where the fixes are precise and honest). Else :func:`confirm_start` tests it."""
    tr = nf.track
    rng = _nearest_range_m([m.fix for m in ct.batch])
    if not tr.confirmed and rng is not None and \
            CONFIRM_START_SIGMAS * math.sqrt(nf._ekf.P[YAW, YAW]) * rng <= nf.cfg.advanced.confirm_offset_m:
        tr.confirmed = True


CAPTURE_STEPS = (manoeuvre, gates, joint_consistency, lone_monos, confirm_start)


def _nearest_range_m(fixes: list[Fix]) -> float | None:
    ranges = [f.range_m for f in fixes if f.range_m is not None and f.range_m > 0.0]
    return min(ranges) if ranges else None


def fuse(nf: NavFilter, fr: Frame, ct: CaptureTime) -> None:
    """Fuse the capture time's remaining fixes in one iterated update (after
    :func:`reacquire`), then the adapters that learn from the fused state. After a start's
    own frame: :func:`confirm_at_once`."""
    if not ct.batch:
        return
    reacquire(nf, fr, ct)
    nf.noise.update([m.nis_centre for m in ct.batch])
    nf._batch_update([m.fix for m in ct.batch], lin0=ct.lin0)
    if nf.cfg.steps.view_repeats:
        nf.view_repeats.fused([m.fix for m in ct.batch], ct.repeats)
    nf.heave.update(nf._ekf.x, nf._ekf.P)
    nf._anchor = nf._marker_centroid([m.fix for m in ct.batch])
    nf.track.t_last_accept = ct.t_g
    nf.track.accepted_since_init += 1  # fused capture times, not fixes
    if nf.track.accepted_since_init == 1:
        confirm_at_once(nf, ct)
    if nf.cfg.steps.heading_budget:
        heading_budget(nf, ct)
    for m in ct.batch:
        fr.gates.append(record(m.fix, True, m.gate.nis, m.gate.threshold, m.gate.reason))


def reacquire(nf: NavFilter, fr: Frame, ct: CaptureTime) -> None:
    """The first fused fixes after more than ``2 x coast_after_s`` without one (and no
    stale restart of the frame): when they continue the coasted track
    (:func:`coast_continues`: a few dropped frames) nothing restarts; otherwise the prior
    was stale (a stall, a teleport: scenes fault_stall, fault_teleport), so the track is
    confirmed again over ``filter.advanced.init_min_fixes`` capture times before it is
    vouched ``ok``, and the autopilot is told it restarts (reset_counter + 1): the new
    position need not continue the old one. (``filter.steps.reacquire``.)"""
    tr = nf.track
    gap = None if tr.t_last_accept is None else ct.t_g - tr.t_last_accept
    if not nf.cfg.steps.reacquire or gap is None or gap <= 2.0 * nf.cfg.coast_after_s or fr.resumed:
        return
    if coast_continues(nf, ct.batch):
        nf.events.append(f"t={ct.t_g:.2f} s: re-acquired after {gap:.2f} s without an "
                         "accepted fix: the fixes continue the coasted track")
    else:
        nf.events.append(tr.restarted(ct.t_g, gap))


def coast_continues(nf: NavFilter, batch: list[Measurement]) -> bool:
    """After a stale coast without a fix to start from, whether the fixes just gated in
    continue the track: every fused fix's centre within ``resume_max_jump_m`` of its
    prediction and inside its ``resume_probability`` region (per dof; filter.advanced).
    Two frames dropped at 2 fps (a 1.5 s gap) were each a restart."""
    adv = nf.cfg.advanced
    limit = chi2_threshold(3, adv.resume_probability) / 3.0
    return all(np.linalg.norm(m.centre[0][:3]) <= adv.resume_max_jump_m and m.nis_centre <= limit
               for m in batch)


def candidate_continues(nf: NavFilter, cand: Fix) -> bool:
    """Whether the multi fix ``cand``, after a stale coast, continues the coasted track:
    within ``resume_max_jump_m`` (horizontal) of where the coast puts the vessel, and its
    north, east and yaw inside the prediction's ``resume_probability`` region
    (filter.advanced; a teleport moves the vessel or turns it beyond where its motion
    could have)."""
    adv = nf.cfg.advanced
    x, P = nf._ekf.x, nf._ekf.P
    idx = [N, E, YAW]
    y = np.array([cand.p_ned_m[0] - x[N], cand.p_ned_m[1] - x[E],
                  wrap_angle(cand.rpy_rad[2] - x[YAW])])
    S = P[np.ix_(idx, idx)] + np.asarray(cand.cov_pose)[np.ix_([0, 1, 5], [0, 1, 5])]
    return (np.linalg.norm(y[:2]) <= adv.resume_max_jump_m
            and nis(y, S) <= chi2_threshold(3, adv.resume_probability))
