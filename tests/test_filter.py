"""The EKF on synthetic fixes drawn from their own covariance (seeded): accuracy,
consistency, gating records, status timeouts, reset_counter, out-of-order input."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vispos.config import FilterConfig
from vispos.filters.ekf import NavFilter
from vispos.filters.gating import chi2_threshold, gate
from vispos.filters.measurement import Linearisation
from vispos.filters.state import DIM, PITCH, PITCH_BIAS, ROLL_BIAS, YAW, D
from vispos.geometry import ned_from_body_rpy, wrap_angle
from vispos.records import AttitudeSample, Fix

MARKERS = {1: np.array([0.0, -0.4, -1.0]), 2: np.array([0.0, 0.4, -1.0])}


def truth(t):
    p = np.array([-10.0 + 0.5 * t, 0.2, 0.0])
    rpy = np.array([0.03 * np.sin(1.3 * t), 0.02 * np.sin(0.9 * t), 0.05])
    return p, rpy


def multi_fix(t, rng, sigma_pos=0.05, sigma_ang=0.01, offset=(0.0, 0.0, 0.0)):
    p, rpy = truth(t)
    offset = np.asarray(offset, float)
    sig = np.array([sigma_pos] * 3 + [sigma_ang] * 3)
    C = np.diag(sig ** 2)
    z = np.concatenate([p + offset, rpy]) + rng.normal(0, sig)
    return Fix(t, (1, 2), "multi", None, None, z[:3], C[:3, :3], float(z[5]), float(C[5, 5]),
               8.0, 0.2, rpy_rad=z[3:], cov_pose=C, extra={"cameras": ["left", "right"]})


def marker_fix(t, mid, rng, method="stereo", sigma=0.02):
    p, rpy = truth(t)
    m = ned_from_body_rpy(*rpy).T @ (MARKERS[mid] - p)
    C = np.diag([sigma ** 2, (sigma / 4) ** 2, (sigma / 4) ** 2])
    z = m + rng.multivariate_normal(np.zeros(3), C)
    R = ned_from_body_rpy(*rpy)
    return Fix(t, mid, method, z, C, MARKERS[mid] - R @ z, R @ C @ R.T, None, None,
               float(np.linalg.norm(m)), 0.2)


def run(filt, times, make):
    out = []
    for t in times:
        gates, est = filt.process_frame(t, make(t))
        out.append((t, gates, est))
    return out


@pytest.mark.parametrize("fuse", ["multi", "per_marker"])
def test_converges_and_is_consistent(fuse):
    rng = np.random.default_rng(7)
    f = NavFilter(MARKERS, FilterConfig(fuse=fuse))
    res = run(f, np.arange(0, 20, 0.2), lambda t: [multi_fix(t, rng), marker_fix(t, 1, rng),
                                                   marker_fix(t, 2, rng)])
    errs, nees, nees_v = [], [], []
    for t, gates, est in res:
        assert len(gates) == 3  # every fix has a record
        if est is None or est.status != "ok":
            continue
        e = est.p_ned_m[:2] - truth(t)[0][:2]
        errs.append(np.linalg.norm(e))
        nees.append(e @ np.linalg.solve(est.cov_ned_m2[:2, :2], e))
        ev = est.v_ned_mps[:2] - np.array([0.5, 0.0])  # truth: 0.5 m/s north
        nees_v.append(ev @ np.linalg.solve(est.cov_v_ned_m2ps2[:2, :2], ev))
    assert len(errs) > 90
    # 2 is consistent for a Gaussian error; the reported ellipse also holds the heading's arc
    # at filter.advanced.arc_coverage (99.9 %), which is conservative in the mean where the
    # heading is loose: per_marker (1.4 deg at 5-10 m) 0.98 with it, 1.11 with the
    # moment-matched 3/4 term; multi 1.44 either way
    assert 0.8 < np.mean(nees) < 3.5
    # the velocity covariance the bridges send (VISION_SPEED_ESTIMATE, ODOMETRY) is not
    # overconfident (the white-acceleration model is conservative on this steady track)
    assert 0.2 < np.mean(nees_v[20:]) < 4.0
    # fixes sharing corners are not fused twice
    redundant = "stereo" if fuse == "multi" else "multi"
    reasons = [g.reason for _, gates, _ in res[5:] for g in gates if g.method == redundant]
    assert reasons and all(r.startswith("redundant") for r in reasons)
    if fuse == "multi":
        # better than one fix alone (Rayleigh median of a 5 cm per-axis fix: 5.9 cm)
        assert np.median(errs) < 0.8 * 1.177 * 0.05
    else:
        # 2 cm range noise on markers 0.8 m apart at ~8 m: heading (and so the lateral
        # position) is only as good as the averaged depth difference
        assert np.median(errs) < 0.12


def test_outlier_is_gated_with_a_record_and_nis():
    rng = np.random.default_rng(1)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 5, 0.2), lambda t: [multi_fix(t, rng)])
    gates, est = f.process_frame(5.0, [multi_fix(5.0, rng, offset=np.array([3.0, 0, 0]))])
    (g,) = gates
    assert not g.accepted and g.nis > g.threshold
    assert g.threshold == pytest.approx(chi2_threshold(6, FilterConfig().gate_probability))
    assert "NIS" in g.reason
    assert abs(est.p_ned_m[0] - truth(5.0)[0][0]) < 0.2  # the outlier did not move it


def test_per_marker_fixes_alone_give_heading_and_position():
    rng = np.random.default_rng(3)
    f = NavFilter(MARKERS, FilterConfig(init_wait_for_multi_s=0.5, init_max_pos_sigma_m=2.0))
    res = run(f, np.arange(0, 20, 0.2), lambda t: [
        _with_yaw(marker_fix(t, 1, rng), rng), _with_yaw(marker_fix(t, 2, rng), rng)])
    ests = [(t, e) for t, _, e in res if e is not None and e.status == "ok"]
    assert len(ests) > 80
    t, e = ests[-1]
    assert np.linalg.norm(e.p_ned_m[:2] - truth(t)[0][:2]) < 0.1
    # the heading from two markers 0.8 m apart (5 mm across the line of sight) and their
    # 3-degree stereo yaws: ~1 deg, within 3 of its own sigma
    assert np.sqrt(e.yaw_var_rad2) < 0.025
    assert abs(e.yaw_rad - 0.05) < 3.0 * np.sqrt(e.yaw_var_rad2)


@pytest.mark.parametrize("method", ["stereo", "mono_left"])
def test_a_single_stereo_marker_starts_the_track_at_once_a_mono_waits(method):
    """One marker in view at the start, no multi fix: its stereo fix (a unique pose) starts
    the track on the first frame; its heading (the marker's orientation, 3 deg at 10 m) too
    poor to confirm the start at once, it is "ok" on the confirm_frames-th frame that
    follows (steps.confirm_start); a mono fix (IPPE's two-fold heading) only after
    init_wait_for_multi_s (2 s) without a multi fix."""
    rng = np.random.default_rng(6)
    f = NavFilter(MARKERS, FilterConfig(init_max_pos_sigma_m=2.0))
    res = run(f, np.arange(0, 3.01, 0.2), lambda t: [
        _with_yaw(marker_fix(t, 1, rng, method=method), rng)])
    statuses = [e.status if e is not None else None for _, _, e in res]
    if method == "stereo":
        n = FilterConfig().advanced.confirm_frames
        assert statuses[:n + 2] == ["init"] * n + ["ok", "ok"]
    else:
        first = next(k for k, st in enumerate(statuses) if st is not None)
        assert res[first][0] >= 2.0 - 1e-9 and statuses[first] == "init"
        assert all(g.reason == "waiting for initialisation" for _, gates, _ in res[:first] for g in gates)


def _with_yaw(f: Fix, rng: np.random.Generator) -> Fix:
    # per-marker fixes carry the marker's (poor, 3 deg) yaw: a stereo fix's is fused too
    return Fix(f.t_s, f.marker_id, f.method, f.p_marker_body_m, f.cov_body_m2, f.p_ned_m,
               f.cov_ned_m2 + np.diag([0.05, 0.05, 0]), float(0.05 + rng.normal(0, 0.05)),
               0.05 ** 2, f.range_m, f.reproj_px)


def test_status_coasting_lost_and_reset_counter():
    rng = np.random.default_rng(2)
    cfg = FilterConfig(coast_after_s=0.5, lost_after_s=2.0)
    f = NavFilter(MARKERS, cfg)
    res = run(f, np.arange(0, 3, 0.2), lambda t: [multi_fix(t, rng)])
    # the start is confirmed by the next capture's fixes passing their gates (filter.advanced.init_min_fixes 2)
    assert [e.status for _, _, e in res][:3] == ["init", "ok", "ok"]
    assert res[-1][2].status == "ok" and res[-1][2].reset_counter == 0
    # no fixes: ok -> coasting -> one "lost" record -> nothing
    statuses = [f.process_frame(t, [])[1] for t in np.arange(3.0, 6.0, 0.2)]
    names = [None if e is None else e.status for e in statuses]
    assert "coasting" in names and names.count("lost") == 1
    assert names[names.index("lost") + 1:] == [None] * (len(names) - names.index("lost") - 1)
    assert all(n in ("ok", "coasting") for n in names[:names.index("lost")])
    # fixes again: re-initialised with the next reset_counter
    gates, est = f.process_frame(6.0, [multi_fix(6.0, rng)])
    assert est.status == "init" and est.reset_counter == 1
    assert gates[0].accepted


def test_frame_older_than_the_history_is_rejected_with_records():
    rng = np.random.default_rng(4)
    f = NavFilter(MARKERS, FilterConfig(history_s=0.5))
    run(f, np.arange(0, 2, 0.2), lambda t: [multi_fix(t, rng)])
    before = f._ekf.x.copy()
    gates, est = f.process_frame(1.0, [multi_fix(1.0, rng), marker_fix(1.0, 1, rng)])
    assert est is None
    assert len(gates) == 2 and all(not g.accepted and g.reason.startswith("too_late")
                                   for g in gates)
    np.testing.assert_array_equal(f._ekf.x, before)


def _inputs(seed=12):
    """Attitude at 20 Hz and frames at 5 Hz, each a ("attitude"|"frame", t, payload)."""
    rng = np.random.default_rng(seed)
    items = []
    for k in range(1, 80):
        ta = round(0.05 * k, 9)
        p, rpy = truth(ta)
        items.append(("attitude", ta, AttitudeSample(ta, rpy[0] + rng.normal(0, 0.003),
                                                      rpy[1] + rng.normal(0, 0.003), 0.05,
                                                      0.0, 0.0, rng.normal(0, 0.002))))
        if k % 4 == 0:
            items.append(("frame", ta, [multi_fix(ta, rng), marker_fix(ta, 1, rng),
                                        marker_fix(ta, 2, rng)]))
    items.insert(0, ("frame", 0.0, [multi_fix(0.0, rng)]))
    return items


def _feed(f, items):
    last = None
    for kind, t, payload in items:
        if kind == "attitude":
            f.process_attitude(payload)
        else:
            last = f.process_frame(t, payload)
    return last


def test_late_inputs_replay_bit_identical_to_sorted():
    """Frames and attitude samples arriving up to 0.6 s late give, to the last bit, the
    state and estimates of processing the same inputs sorted by time."""
    items = _inputs()
    ref = NavFilter(MARKERS, FilterConfig(history_s=1.0))
    _feed(ref, items)
    # deliver a quarter of the inputs (after the first frame) 0.05-0.6 s late
    rng = np.random.default_rng(3)
    arrival = [t + (rng.uniform(0.05, 0.6) if n > 0 and rng.random() < 0.25 else 0.0)
               for n, (_, t, _) in enumerate(items)]
    order = sorted(range(len(items)), key=lambda n: (arrival[n], n))
    f = NavFilter(MARKERS, FilterConfig(history_s=1.0))
    _feed(f, [items[n] for n in order])
    assert f.replays > 15 and f.attitude_too_late == 0
    np.testing.assert_array_equal(f._ekf.x, ref._ekf.x)
    np.testing.assert_array_equal(f._ekf.P, ref._ekf.P)
    # and from here on both produce the same outputs
    rng1, rng2 = np.random.default_rng(5), np.random.default_rng(5)
    g1, e1 = ref.process_frame(4.2, [multi_fix(4.2, rng1)])
    g2, e2 = f.process_frame(4.2, [multi_fix(4.2, rng2)])
    assert g1 == g2
    np.testing.assert_array_equal(e1.p_ned_m, e2.p_ned_m)
    np.testing.assert_array_equal(e1.cov_pose, e2.cov_pose)


def test_late_frame_estimate_is_the_newest():
    rng = np.random.default_rng(13)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 2.01, 0.2), lambda t: [multi_fix(t, rng)])
    gates, est = f.process_frame(1.9, [multi_fix(1.9, rng)])
    assert gates[0].accepted and est.t_s == pytest.approx(2.0)


def test_not_initialised_fixes_get_records():
    f = NavFilter(MARKERS, FilterConfig())
    rng = np.random.default_rng(5)
    gates, est = f.process_frame(0.0, [marker_fix(0.0, 1, rng)])
    assert est is None and gates[0].reason == "waiting for initialisation"


def test_attitude_input_levels_roll_and_pitch():
    rng = np.random.default_rng(6)
    f = NavFilter(MARKERS, FilterConfig())
    errs = []
    for t in np.arange(0, 10, 0.2):
        for ta in (round(t - 0.15, 9), round(t - 0.1, 9), round(t - 0.05, 9)):
            if ta <= 0:
                continue
            p, rpy = truth(ta)
            f.process_attitude(AttitudeSample(ta, rpy[0] + rng.normal(0, 0.003),
                                              rpy[1] + rng.normal(0, 0.003), 0.0, 0.0, 0.0, 0.0))
        fixes = [marker_fix(t, 1, rng), marker_fix(t, 2, rng)]
        if t == 0:
            fixes.insert(0, multi_fix(t, rng))
        _, est = f.process_frame(t, fixes)
        if t > 3:
            errs.append(abs(est.roll_rad - truth(t)[1][0]))
    assert np.median(errs) < 0.006


def test_gate_function():
    g = gate(np.array([3.0]), np.eye(1), 0.999)  # chi2(1) 99.9 % = 10.83
    assert g.accepted and g.nis == pytest.approx(9.0)
    g = gate(np.array([3.0]), np.eye(1), 0.9)
    assert not g.accepted and g.threshold == pytest.approx(2.705543, rel=1e-5)
    with pytest.raises(ValueError):
        chi2_threshold(0, 0.9)


def test_lockout_reinitialises_after_a_teleport():
    """The vessel re-localises 4 m away (e.g. after a stall): every fix is gated away, but
    they agree with each other, so the filter re-initialises with reset_counter + 1 and is
    back to `ok` within 1 s."""
    rng = np.random.default_rng(8)
    cfg = FilterConfig(lockout_frames=3, coast_after_s=2.0, lost_after_s=10.0)
    f = NavFilter(MARKERS, cfg)
    run(f, np.arange(0, 4, 0.2), lambda t: [multi_fix(t, rng)])
    assert f.reset_counter == 0
    jump = np.array([0.0, 4.0, 0.0])
    back_ok = None
    for t in np.arange(4.0, 6.0, 0.2):
        gates, est = f.process_frame(t, [multi_fix(t, rng, offset=jump)])
        if est.reset_counter == 1 and est.status == "ok" and back_ok is None:
            back_ok = t
            assert gates[0].accepted and gates[0].reason.startswith("re-initialised")
            assert np.linalg.norm(est.p_ned_m - truth(t)[0] - jump) < 0.2
    assert back_ok is not None and back_ok - 4.0 < 1.0
    assert any("re-initialised" in e for e in f.events)


def test_the_lockout_step_switched_off_leaves_the_teleported_track_to_coast():
    """filter.steps.lockout off (bench/ablation.py): the same teleport is never
    re-initialised by the lock-out detector (with it on, reset_counter 1 within 1 s: above)."""
    from vispos.config import FilterStepsConfig

    rng = np.random.default_rng(8)
    cfg = FilterConfig(lockout_frames=3, coast_after_s=2.0, lost_after_s=10.0,
                       steps=FilterStepsConfig(lockout=False))
    f = NavFilter(MARKERS, cfg)
    run(f, np.arange(0, 4, 0.2), lambda t: [multi_fix(t, rng)])
    jump = np.array([0.0, 4.0, 0.0])
    for t in np.arange(4.0, 6.0, 0.2):
        gates, est = f.process_frame(t, [multi_fix(t, rng, offset=jump)])
        assert est.reset_counter == 0
        assert not any(g.reason.startswith("re-initialised") for g in gates)
    assert not any("re-initialised" in e for e in f.events)


def test_no_lockout_when_the_rejected_fixes_disagree():
    """Wild outliers that jump around are rejected one by one; they never re-initialise."""
    rng = np.random.default_rng(9)
    f = NavFilter(MARKERS, FilterConfig(lockout_frames=3))
    run(f, np.arange(0, 4, 0.2), lambda t: [multi_fix(t, rng)])
    for k, t in enumerate(np.arange(4.0, 5.0, 0.2)):
        off = np.array([0.0, 3.0 if k % 2 else -3.0, 0.0])
        gates, est = f.process_frame(t, [multi_fix(t, rng, offset=off)])
        assert not gates[0].accepted and gates[0].reason.startswith("NIS")
    assert f.reset_counter == 0 and not f.events


def test_estimate_is_stamped_with_the_newest_fused_time():
    """A skewed right image is fused at its own later time; the frame's estimate is that
    state, stamped with that time (not the later state under the left image's time)."""
    rng = np.random.default_rng(3)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 3, 0.2), lambda t: [multi_fix(t, rng)])
    t = 3.0
    left = multi_fix(t, rng)
    left.extra["cameras"] = ["left"]  # a skewed pair: the multi solve is the left camera's
    gates, est = f.process_frame(t, [left, marker_fix(t + 0.06, 1, rng, "mono_right")])
    assert est.t_s == pytest.approx(t + 0.06)
    assert [g.accepted for g in gates] == [True, True]


def test_adaptive_noise_scales_up_only_when_the_fused_fixes_say_so():
    """Fixes whose scatter is 3x what the model expects (a sea rougher than the motion model)
    keep the NIS per dof above 1: the process noise scale rises. Honest fixes leave it at 1,
    and with adaptive_noise off it never moves."""
    def scale_after(noise_factor, adaptive=True):
        rng = np.random.default_rng(5)
        f = NavFilter(MARKERS, FilterConfig(adaptive_noise=adaptive))
        for t in np.arange(0.0, 20.0, 0.2):
            p, rpy = truth(t)
            z = np.concatenate([p, rpy]) + rng.normal(0, 1, 6) * np.array([0.02] * 3 + [0.005] * 3) * noise_factor
            C = np.diag([0.02 ** 2] * 3 + [0.005 ** 2] * 3)
            f.process_frame(t, [Fix(t, (1, 2), "multi", None, None, z[:3], C[:3, :3], float(z[5]),
                                    float(C[5, 5]), 8.0, 0.2, rpy_rad=z[3:], cov_pose=C,
                                    extra={"cameras": ["left", "right"]})])
        return f.q_scale

    assert scale_after(1.0) < 1.5
    assert scale_after(3.0) > 3.0
    assert scale_after(3.0, adaptive=False) == 1.0


def test_reacquisition_away_from_the_coasted_track_restarts_it():
    """1.6 s without fixes (longer than 2 x coast_after_s, shorter than lost_after_s), then a
    multi fix 2 m east of the truth (1.5 m from where the coast puts the vessel, more than
    filter.advanced.resume_max_jump_m: somewhere else, a teleport): the track restarts from it: reset_counter + 1, an event, and status init until
    confirmed again."""
    rng = np.random.default_rng(9)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 3, 0.2), lambda t: [multi_fix(t, rng)])
    assert f.reset_counter == 0
    gates, est = f.process_frame(4.6, [multi_fix(4.6, rng, offset=(0.0, 2.0, 0.0))])
    assert gates[0].accepted and est.reset_counter == 1 and est.status == "init"
    assert any("re-acquired after 1.8" in e and "reset_counter 1" in e for e in f.events)
    res = run(f, [4.8, 5.0], lambda t: [multi_fix(t, rng, offset=(0.0, 2.0, 0.0))])
    assert res[-1][2].status == "ok" and res[-1][2].reset_counter == 1


@pytest.mark.parametrize("kind", ["multi", "stereo"])
def test_fixes_that_continue_the_coasted_track_restart_nothing(kind):
    """The same 1.6 s gap (a few dropped frames), then fixes where the coast puts the vessel:
    the track goes on, status ok at once and the same reset_counter (each such gap was a
    restart, and at 2 fps two dropped frames cost an output each). Both paths: a multi fix
    fit to start from, and marker fixes only."""
    rng = np.random.default_rng(9)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 3, 0.2), lambda t: [multi_fix(t, rng)])

    def make(t):
        return [multi_fix(t, rng)] if kind == "multi" else [marker_fix(t, 1, rng), marker_fix(t, 2, rng)]
    gates, est = f.process_frame(4.6, make(4.6))
    assert all(g.accepted for g in gates)
    assert est.status == "ok" and est.reset_counter == 0
    assert any("re-acquired after 1.8" in e and "continue" in e for e in f.events)
    # turned by 30 degrees (5.5 coasted sigma), where it should be: a restart (the
    # configured yaw noise: the learned one, from 15 noisy yaws, is a draw that can widen the
    # coast past 30 degrees, which is not the rule under test)
    g = NavFilter(MARKERS, FilterConfig(adaptive_yaw_accel=False))
    run(g, np.arange(0, 3, 0.2), lambda t: [multi_fix(t, rng)])
    c = multi_fix(4.6, rng)
    c = dataclasses.replace(c, yaw_rad=c.yaw_rad + 0.5, rpy_rad=c.rpy_rad + [0.0, 0.0, 0.5])
    _, est = g.process_frame(4.6, [c])
    assert est.reset_counter == 1 and est.status == "init"


def _pitched_low_multi(t, pitch_err_rad, down_err_m, sd_pitch, sd_down):
    """A multi fix pitched by ``pitch_err_rad`` and ``down_err_m`` low (the weak direction
    two markers at one height leave), with a covariance correlating the two."""
    p, rpy = truth(t)
    z = np.concatenate([p + [0.0, 0.0, down_err_m], rpy + [0.0, pitch_err_rad, 0.0]])
    C = np.diag([0.01 ** 2, 0.01 ** 2, sd_down ** 2, 0.002 ** 2, sd_pitch ** 2, 0.005 ** 2])
    rho = 0.99 * np.sign(down_err_m * pitch_err_rad)
    C[2, 4] = C[4, 2] = rho * sd_down * sd_pitch
    return Fix(t, (1, 2), "multi", None, None, z[:3], C[:3, :3], float(z[5]), float(C[5, 5]),
               8.0, 0.2, rpy_rad=z[3:], cov_pose=C, extra={"cameras": ["left", "right"]})


def test_start_fuses_the_hull_prior_into_a_weak_pitch_height_direction():
    """A start pose 1 m low and pitched 10 deg along its own weak direction: the hull prior
    (heave 5 cm, tilt 3 deg) pulls height and pitch back together at the start."""
    cfg = FilterConfig(fuse="multi", use_attitude=False)
    f = NavFilter(MARKERS, cfg)
    fix = _pitched_low_multi(0.0, np.deg2rad(-10.0), -1.0, np.deg2rad(3.0), 0.3)
    f.process_frame(0.0, [fix])
    assert f.initialised
    x, P = f._ekf.x, f._ekf.P
    p, rpy = truth(0.0)
    # the fix alone is 3.3 sigma off in pitch; after the prior, within 1.5 sigma and < 3 deg
    assert abs(x[PITCH] - rpy[1]) < np.deg2rad(3.0)
    assert abs(x[PITCH] - rpy[1]) < 1.5 * np.sqrt(P[PITCH, PITCH])
    assert abs(x[D] - p[2]) < 0.3 and abs(x[D] - p[2]) < 1.5 * np.sqrt(P[D, D])


def test_implausible_start_pose_is_refused_without_attitude():
    """Pitched 30 deg with a tight covariance: no floating hull does that, so it does not
    start the filter (unaided) and the event says why; a plausible fix then does."""
    cfg = FilterConfig(fuse="multi", use_attitude=False)
    f = NavFilter(MARKERS, cfg)
    bad = _pitched_low_multi(0.0, np.deg2rad(30.0), 0.0, np.deg2rad(0.5), 0.02)
    gates, est = f.process_frame(0.0, [bad])
    assert not f.initialised and est is None
    assert any("not plausible for a floating hull" in e for e in f.events)
    assert [g.accepted for g in gates] == [False]
    f.process_frame(0.2, [multi_fix(0.2, np.random.default_rng(3))])
    assert f.initialised


def test_start_waits_when_the_multi_pose_disagrees_with_the_frames_stereo_fixes():
    """A multi solve on a wrong minimum (here 0.5 m off with a 1 cm covariance) does not
    predict the same frame's triangulated stereo fixes: it does not start the track; a
    frame whose multi and stereo fixes agree does."""
    rng = np.random.default_rng(5)
    f = NavFilter(MARKERS, FilterConfig(fuse="per_marker", use_attitude=False))
    frame = [multi_fix(0.0, rng, sigma_pos=0.01, sigma_ang=0.002, offset=(0.5, 0.0, 0.0)),
             marker_fix(0.0, 1, rng), marker_fix(0.0, 2, rng)]
    gates, est = f.process_frame(0.0, frame)
    assert not f.initialised and est is None
    assert any("disagrees with it" in e for e in f.events)
    assert len(gates) == 3 and not any(g.accepted for g in gates)
    frame = [multi_fix(0.2, rng, sigma_pos=0.01, sigma_ang=0.002),
             marker_fix(0.2, 1, rng), marker_fix(0.2, 2, rng)]
    f.process_frame(0.2, frame)
    assert f.initialised

# -- the linearised marker-in-body model and the iterated update, against plain references --

def _reference_marker_body(x, c, eps=1e-6):
    """h = R_body<-ned (c - p) and its Jacobian, one fix at a time: analytic in position,
    central differences (step eps) in yaw, roll and pitch."""
    def h(xx):
        return ned_from_body_rpy(xx[8], xx[9], xx[6]).T @ (c - xx[:3])

    H = np.zeros((3, DIM))
    H[:, :3] = -ned_from_body_rpy(x[8], x[9], x[6]).T
    for k in (6, 8, 9):
        xp, xm = x.copy(), x.copy()
        xp[k] += eps
        xm[k] -= eps
        H[:, k] = (h(xp) - h(xm)) / (2 * eps)
    return h(x), H


def _true_angle_columns(x, c):
    """d h / d (yaw, roll, pitch) in closed form: derivatives of Rz(yaw) Ry(pitch) Rx(roll)."""
    def rots(a):
        ca, sa = np.cos(a), np.sin(a)
        return ca, sa
    (cy, sy), (cp, sp), (cr, sr) = rots(x[6]), rots(x[9]), rots(x[8])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    dRz = np.array([[-sy, -cy, 0], [cy, -sy, 0], [0, 0, 0]])
    dRy = np.array([[-sp, 0, cp], [0, 0, 0], [-cp, 0, -sp]])
    dRx = np.array([[0, 0, 0], [0, -sr, -cr], [0, cr, -sr]])
    v = c - x[:3]
    return np.column_stack([(dRz @ Ry @ Rx).T @ v, (Rz @ Ry @ dRx).T @ v, (Rz @ dRy @ Rx).T @ v])


def test_marker_body_linearisation_matches_the_plain_formula():
    """The shared per-state linearisation gives each fix the h and H of the one-fix formula
    (the attitude columns to within central-difference rounding, and they are the true
    derivatives)."""

    rng = np.random.default_rng(21)
    for _ in range(50):
        x = rng.normal(0.0, 0.5, DIM)
        x[:3] *= 20.0
        c = rng.normal(0.0, 5.0, 3)
        h, H = Linearisation(x).marker_body(c)
        h_ref, H_ref = _reference_marker_body(x, c)
        np.testing.assert_allclose(h, h_ref, rtol=0, atol=1e-12)
        np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-8)
        np.testing.assert_allclose(H[:, [6, 8, 9]], _true_angle_columns(x, c), rtol=0, atol=1e-6)


def _wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def _reference_iekf(x0, P0, fixes, scale=1.0, max_iter=5):
    """The iterated EKF update of one capture time written plainly (every fix relinearised
    on its own at every iterate)."""
    pose = [0, 1, 2, 8, 9, 6]
    R = np.zeros((0, 0))
    for f in fixes:
        C = (f.cov_pose if f.method == "multi" else f.cov_body_m2) * scale
        R = np.block([[R, np.zeros((len(R), len(C)))], [np.zeros((len(C), len(R))), C]])
    xi = x0
    for _ in range(max_iter):
        Hs, ys = [], []
        for f in fixes:
            if f.method == "multi":
                H = np.zeros((6, DIM))
                H[range(6), pose] = 1.0
                y = np.concatenate([f.p_ned_m, f.rpy_rad]) - xi[pose]
                y[3:] = _wrap(y[3:])
            else:
                h, H = _reference_marker_body(xi, MARKERS[f.marker_id])
                y = f.p_marker_body_m - h
            ys.append(y - H @ (x0 - xi))
            Hs.append(H)
        H, y = np.vstack(Hs), np.concatenate(ys)
        K = np.linalg.solve(H @ P0 @ H.T + R, H @ P0).T
        x_new = x0 + K @ y
        x_new[6] = _wrap(x_new[6])
        done = np.abs(x_new - xi).max() < 1e-10
        xi = x_new
        if done:
            break
    I_KH = np.eye(DIM) - K @ H
    P = I_KH @ P0 @ I_KH.T + K @ R @ K.T
    return xi, 0.5 * (P + P.T)


@pytest.mark.parametrize("kind", ["stereo", "multi", "mixed", "many"])
def test_batch_update_equals_the_plain_iterated_ekf(kind):
    # "many": 20 fixes of 3 rows (> measurement.LARGE_BATCH_ROWS: the information form)
    rng = np.random.default_rng(17)
    f = NavFilter(MARKERS, FilterConfig(fix_noise_scale=1.5))
    run(f, np.arange(0.0, 2.0, 0.2), lambda t: [multi_fix(t, rng)])
    t = 2.0
    f._predict(t)
    # a prior whose heading is off, so the update relinearises several times
    f._ekf.x[6] += 0.05
    f._ekf.P[6, 6] += 0.05 ** 2
    fixes = {"stereo": [marker_fix(t, 1, rng), marker_fix(t, 2, rng, method="mono_left")],
             "multi": [multi_fix(t, rng)],
             "mixed": [marker_fix(t, 2, rng), multi_fix(t, rng)],
             "many": [marker_fix(t, 1 + k % 2, rng, method=("stereo", "mono_left", "mono_right")[k % 3])
                      for k in range(19)] + [multi_fix(t, rng)]}[kind]
    x0, P0 = f._ekf.x.copy(), f._ekf.P.copy()
    x_ref, P_ref = _reference_iekf(x0, P0, fixes, scale=1.5)
    f._batch_update(fixes)
    assert np.abs(f._ekf.x - x0).max() > 1e-3  # the fixes moved the state
    # to rounding, amplified by the 1e-6 rad difference steps (the filter builds the
    # rotations by its own route, the reference by geometry.ned_from_body_rpy): ~1e-11
    # on the state, ~1e-8 relative on small cross-covariances
    np.testing.assert_allclose(f._ekf.x, x_ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(f._ekf.P, P_ref, rtol=1e-6, atol=1e-12)


def test_aided_yaw_noise_follows_the_measured_rate_changes():
    """With the autopilot's gyro, a steady yaw rate keeps the yaw-acceleration noise at the
    unaided floor (the heading covariance stays small while one marker is in view); a
    rate that changes fast (a hard turn) raises it, at most to the aided maximum."""
    cfg = FilterConfig(fuse="multi", yaw_accel_noise_radps2=0.05, yaw_accel_noise_aided_radps2=0.3,
                       gyro_noise_radps=0.003)
    f = NavFilter(MARKERS, cfg)
    rng = np.random.default_rng(2)

    def att(t, rate):
        return AttitudeSample(t, 0.0, 0.0, 0.05, 0.0, 0.0, rate)

    for k in range(20):  # steady: only gyro noise between samples
        f.process_attitude(att(0.05 * k, 0.02 + rng.normal(0, 0.003)))
    assert f.gyro.q == pytest.approx(0.05)
    f.process_attitude(att(0.97, 0.02))
    f.process_attitude(att(1.0, 0.05))  # 1 rad/s^2 over 30 ms
    expect = np.sqrt((0.03 ** 2 - 2 * 0.003 ** 2) / 0.03)
    assert f.gyro.q == pytest.approx(expect)
    f.process_attitude(att(1.05, 0.5))  # a jump beyond any boat: capped
    assert f.gyro.q == pytest.approx(0.3)
    f.process_attitude(att(2.0, 0.5))  # a gap: no difference, the aided maximum is used
    assert f.gyro.q is None


def test_steady_gyro_keeps_the_heading_covariance_smaller_than_a_shaking_one():
    """One marker in view, aided: with a steady gyro the heading sigma grows only as the
    gyro noise and bias allow; a gyro whose rate jumps sample to sample gets the aided
    maximum noise (with the old fixed 0.3 rad/s^2 both grew alike, ~0.3 deg/s)."""
    def heading_sd_deg(shake_radps):
        rng = np.random.default_rng(4)
        # a well-known bias, so the yaw-acceleration noise is what the heading sigma shows
        f = NavFilter(MARKERS, FilterConfig(fuse="per_marker", gyro_bias_sigma_radps=1e-4))
        for k in range(20):
            t = 0.2 * k
            for j in range(4):
                ta = t + 0.05 * j
                _, rpy = truth(ta)
                rate = rng.normal(0, 0.003) + shake_radps * (-1) ** j
                f.process_attitude(AttitudeSample(ta, rpy[0], rpy[1], rpy[2], 0.0, 0.0, rate))
            f.process_frame(t, [multi_fix(t, rng)] if k < 10 else [marker_fix(t, 1, rng)])
        return float(np.rad2deg(np.sqrt(f._ekf.P[6, 6])))

    steady, shaking = heading_sd_deg(0.0), heading_sd_deg(0.02)
    assert steady < 0.85 * shaking, (steady, shaking)


def test_stale_prior_restarts_from_the_first_multi_fix_after_a_stall():
    """A 2 s stall (no frames) during which the vessel moved 6 m: the coasted state is stale,
    so the first frame's multi fix (fit to start a track) restarts it at once, as at
    start-up: no fix is gated against the stale prediction, reset_counter + 1, status init
    for filter.advanced.init_min_fixes capture times, then ok at the new place. Before, one loosely gated fix
    was taken in and the lock-out detector needed three more frames."""
    rng = np.random.default_rng(12)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 3, 0.2), lambda t: [multi_fix(t, rng)])
    jump = np.array([-3.0, 5.0, 0.0])
    res = run(f, [5.0, 5.2, 5.4], lambda t: [multi_fix(t, rng, offset=jump)])
    assert [g[0].accepted for _, g, _ in res] == [True, True, True]
    assert [e.status for _, _, e in res] == ["init", "ok", "ok"]
    assert all(e.reset_counter == 1 for _, _, e in res)
    assert np.linalg.norm(res[-1][2].p_ned_m - truth(5.4)[0] - jump) < 0.2
    assert any("re-initialised from the multi fix (reset_counter 1)" in e for e in f.events)


def _tilt_scale_after(ahrs_sigma_rad, adaptive=True, seconds=30.0):
    """att_scale after `seconds` of 20 Hz autopilot roll/pitch with white noise
    `ahrs_sigma_rad` and 5 Hz multi fixes whose roll is good to 0.03 deg (the config says
    the autopilot is good to 0.006 rad)."""
    rng = np.random.default_rng(21)
    f = NavFilter(MARKERS, FilterConfig(adaptive_attitude_noise=adaptive))
    for t in np.arange(0.0, seconds, 0.2):
        for k in (3, 2, 1):
            ta = round(t - 0.05 * k, 9)
            if ta <= 0:
                continue
            _, rpy = truth(ta)
            f.process_attitude(AttitudeSample(ta, rpy[0] + rng.normal(0, ahrs_sigma_rad),
                                              rpy[1] + rng.normal(0, ahrs_sigma_rad), 0.05, 0.0, 0.0, 0.0))
        f.process_frame(t, [multi_fix(t, rng, sigma_pos=0.01, sigma_ang=0.0005)])
    return f.att_scale


def test_autopilot_tilt_noise_is_learned_from_the_vision_roll():
    """The autopilot's roll/pitch noise variance follows what the multi fixes' roll shows:
    an autopilot 3x better than configured scales it down, one 2.5x worse scales it up;
    with filter.adaptive_attitude_noise off it stays as configured."""
    assert _tilt_scale_after(0.002) < 0.5
    assert _tilt_scale_after(0.015) > 2.5
    assert _tilt_scale_after(0.015, adaptive=False) == 1.0


def test_reported_covariance_covers_the_heading_arc():
    """With one marker and a wide heading, the position lies on an arc about the marker, not
    on the linear covariance's tangent: the reported horizontal covariance adds
    F r^2 yaw_var^2 along the line to the marker, F = 9.81 at the default arc_coverage
    0.999 (k = 3.2905, chi-square 13.8155: k^4 / (4 (13.8155 - k^2)), worked by hand);
    with a held heading it is negligible."""
    rng = np.random.default_rng(4)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 2, 0.2), lambda t: [multi_fix(t, rng)])
    f._ekf.P[YAW, YAW] = np.deg2rad(15.0) ** 2
    _, est = f.process_frame(2.0, [])
    x = f._ekf.x
    d = MARKERS[1][:2] / 2 + MARKERS[2][:2] / 2 - x[:2]
    u = d / np.linalg.norm(d)
    added = est.cov_ned_m2[:2, :2] - f._ekf.P[:2, :2]
    want = 9.809 * (d @ d) * f._ekf.P[YAW, YAW] ** 2
    assert u @ added @ u == pytest.approx(want, rel=1e-3)
    assert want > 0.1  # 10 m, 15 deg: a 40 cm term
    np.testing.assert_allclose(est.cov_pose[:2, :2], est.cov_ned_m2[:2, :2])
    P = f._ekf.P.copy()
    P[YAW, YAW] = np.deg2rad(0.3) ** 2
    assert np.abs(f._arc_covariance(x, P)).max() < 1e-6  # 0.6 mm at 10 m
    f.cfg = f.cfg.model_copy(update={"steps": f.cfg.steps.model_copy(update={"arc_covariance": False})})
    assert np.all(f._arc_covariance(x, f._ekf.P) == 0.0)  # filter.steps.arc_covariance off


@pytest.mark.parametrize("coverage", [0.99, 0.999])
def test_the_reported_ellipse_holds_the_heading_arc_at_its_coverage(coverage):
    """The arc itself, sampled: a vessel 15 m from the markers whose heading error is
    Gaussian at its claimed 5 deg sigma sits on the exact circle about them (the tangent's
    variance r^2 s2 is the linear covariance). With the reported radial term at
    ``arc_coverage`` the ellipse at that probability holds at least that share of the
    positions; the moment-matched 3/4 held 97.6 % (a heading 2.26 sigma off is outside)."""
    from vispos.filters.ekf import arc_factor

    r, s = 15.0, np.deg2rad(5.0)
    d = np.random.default_rng(11).normal(0.0, s, 400_000)
    # estimate at (0, 0), markers at (r, 0) ahead; the truth turned by d about them
    err = np.column_stack([r - r * np.cos(d), r * np.sin(d)])  # (radial, tangent)
    c = -2.0 * np.log(1.0 - coverage)  # chi-square 2 dof quantile

    def outside(F):
        var = np.array([F * r ** 2 * s ** 4, r ** 2 * s ** 2])
        return float(np.mean((err ** 2 / var).sum(axis=1) > c))

    assert outside(arc_factor(coverage)) <= 1.0 - coverage
    assert outside(0.75) > 2.0 * (1.0 - coverage)  # the test can fail: 3/4 leaks

    # with linear radial noise of the arc term's own size the term is still added in full:
    # counting the linear variance towards it (reporting max(linear + 3/4, F) r^2 s2^2) leaks
    F = arc_factor(coverage)
    lin = F * r ** 2 * s ** 4
    noisy = err + np.column_stack([np.random.default_rng(12).normal(0.0, np.sqrt(lin), len(d)),
                                   np.zeros(len(d))])

    def outside_noisy(radial_var):
        var = np.array([radial_var, r ** 2 * s ** 2])
        return float(np.mean((noisy ** 2 / var).sum(axis=1) > c))

    assert outside_noisy(lin + F * r ** 2 * s ** 4) <= 1.0 - coverage
    assert outside_noisy(max(lin + 0.75 * r ** 2 * s ** 4, F * r ** 2 * s ** 4)) > 1.5 * (1.0 - coverage)


def _biased_autopilot_run(bias_sigma_rad: float, seed: int = 21, auto: bool = False):
    """20 s of two markers 0.8 m apart, 1 m above the body origin, ~6-10 m ahead, with an
    autopilot whose roll reads 1 deg high and pitch 1 deg low (its board not levelled to
    the cameras) plus 0.1 deg white noise at 20 Hz. The heave prior is not learned here
    (adaptive_heave off): a pitch bias also shows as height, and a learned heave would
    absorb part of it (NEES without the bias states 4.45 -> 3.61), blurring what is tested."""
    rng = np.random.default_rng(seed)
    cfg = FilterConfig(attitude_bias_sigma_rad=bias_sigma_rad, attitude_bias_auto=auto,
                       adaptive_heave=False)
    f = NavFilter(MARKERS, cfg)
    bias = np.deg2rad([1.0, -1.0])
    nees, errs = [], []
    for t in np.arange(0.0, 20.0, 0.2):
        for ta in t - 0.2 + np.arange(1, 5) * 0.05:
            if ta < 0:
                continue
            _, rpy = truth(ta)
            f.process_attitude(AttitudeSample(ta, rpy[0] + bias[0] + rng.normal(0, 0.0017),
                                              rpy[1] + bias[1] + rng.normal(0, 0.0017), rpy[2],
                                              0.0, 0.0, 0.0))
        _, est = f.process_frame(t, [multi_fix(t, rng, sigma_pos=0.02, sigma_ang=0.003),
                                     marker_fix(t, 1, rng, sigma=0.005),
                                     marker_fix(t, 2, rng, sigma=0.005)])
        if est is not None and est.status == "ok" and t > 5.0:
            e = est.p_ned_m[:2] - truth(t)[0][:2]
            errs.append(np.linalg.norm(e))
            nees.append(e @ np.linalg.solve(est.cov_ned_m2[:2, :2], e))
    return f, float(np.mean(nees)), float(np.median(errs))


def test_autopilot_tilt_bias_is_learned_when_enabled():
    """filter.attitude_bias_sigma_rad > 0: the autopilot's roll/pitch bias is a state. Roll
    (markers side by side) learns it; the pitch bias moves the position along the line of
    sight by the markers' height above the body origin times the bias, and is carried in the
    covariance instead of being averaged away as white noise."""
    f_off, nees_off, med_off = _biased_autopilot_run(0.0)
    f_on, nees_on, med_on = _biased_autopilot_run(0.01)
    b = np.rad2deg(f_on._ekf.x[[ROLL_BIAS, PITCH_BIAS]])
    assert abs(b[0] - 1.0) < 0.3, b
    assert np.all(f_off._ekf.x[[ROLL_BIAS, PITCH_BIAS]] == 0.0)  # off: the bias stays 0
    assert nees_on <= 4.0, nees_on
    assert nees_off > 2.0 * nees_on, (nees_off, nees_on)
    assert med_on < 0.6 * med_off, (med_on, med_off)  # measured 0.54 vs 1.59 cm


def test_autopilot_tilt_bias_states_switch_on_when_its_roll_is_off():
    """filter.attitude_bias_auto (default on): the multi fixes' roll against the autopilot's
    shows the 1-degree misalignment, the bias states switch on (an event) and learn it; an
    autopilot that is level never switches them on."""
    f_auto, nees_auto, med_auto = _biased_autopilot_run(0.0, auto=True)
    _, nees_off, med_off = _biased_autopilot_run(0.0, auto=False)
    assert any("bias is estimated from now on" in e for e in f_auto.events)
    assert f_auto.bias_sigma_rad > 0.0
    assert abs(np.rad2deg(f_auto._ekf.x[ROLL_BIAS]) - 1.0) < 0.3
    assert nees_auto < 0.5 * nees_off and med_auto < 0.7 * med_off, (nees_auto, nees_off, med_auto, med_off)
    # level: the same run with an unbiased autopilot never switches on
    rng = np.random.default_rng(5)
    f = NavFilter(MARKERS, FilterConfig())
    for t in np.arange(0.0, 20.0, 0.2):
        for ta in t - 0.2 + np.arange(1, 5) * 0.05:
            if ta >= 0:
                _, rpy = truth(ta)
                f.process_attitude(AttitudeSample(ta, rpy[0] + rng.normal(0, 0.0017),
                                                  rpy[1] + rng.normal(0, 0.0017), rpy[2], 0.0, 0.0, 0.0))
        f.process_frame(t, [multi_fix(t, rng, sigma_pos=0.02, sigma_ang=0.003),
                            marker_fix(t, 1, rng, sigma=0.005), marker_fix(t, 2, rng, sigma=0.005)])
    assert f.bias_sigma_rad == 0.0 and not any("bias is estimated" in e for e in f.events)


def _one_marker_run(fuse_yaw: bool, seed: int = 31, seconds: float = 12.0):
    """Unaided: two markers for 2 s (a multi start), then marker 1 alone, its stereo fixes
    carrying the marker's yaw (truth + 1.5 deg noise, as the rigid square fit gives at
    5-10 m). Returns the filter and its ok estimates after the first 4 s."""
    rng = np.random.default_rng(seed)
    sig_yaw = np.deg2rad(1.5)

    def with_marker_yaw(f: Fix) -> Fix:
        return dataclasses.replace(f, yaw_rad=float(truth(f.t_s)[1][2] + rng.normal(0, sig_yaw)),
                                   yaw_var_rad2=float(sig_yaw ** 2))

    filt = NavFilter(MARKERS, FilterConfig(fuse_marker_yaw=fuse_yaw))
    res = run(filt, np.arange(0.0, seconds, 0.2), lambda t: (
        [multi_fix(t, rng)] if t < 2.0 else []) + [with_marker_yaw(marker_fix(t, 1, rng))])
    return filt, res


def test_stereo_fixes_also_fuse_the_marker_yaw():
    """filter.fuse_marker_yaw: with one marker in view and no gyro the heading is held by
    the stereo fixes' yaw (the marker's orientation) instead of coasting on the
    yaw-acceleration noise: its sigma stays near the fix's, the heading error small, and
    the fix's gate counts 4 degrees of freedom (3 without). Mono fixes never fuse theirs."""
    f_on, res_on = _one_marker_run(True)
    f_off, res_off = _one_marker_run(False)
    sig_on = np.sqrt([e.yaw_var_rad2 for t, _, e in res_on if t > 4 and e is not None])
    sig_off = np.sqrt([e.yaw_var_rad2 for t, _, e in res_off if t > 4 and e is not None])
    err_on = [abs(e.yaw_rad - truth(t)[1][2]) for t, _, e in res_on if t > 4 and e is not None]
    assert sig_on.max() < np.deg2rad(1.5) < np.deg2rad(5.0) < sig_off.max()
    assert np.sqrt(np.mean(np.square(err_on))) < 2.5 * np.sqrt(np.mean(sig_on ** 2))
    g_on = [g for t, gates, _ in res_on if t > 4 for g in gates if g.method == "stereo"]
    g_off = [g for t, gates, _ in res_off if t > 4 for g in gates if g.method == "stereo"]
    assert all(g.accepted for g in g_on + g_off)
    assert all(g.threshold == pytest.approx(chi2_threshold(4, 0.9999)) for g in g_on)
    assert all(g.threshold == pytest.approx(chi2_threshold(3, 0.9999)) for g in g_off)
    mono = dataclasses.replace(marker_fix(5.0, 1, np.random.default_rng(1), method="mono_left"),
                               yaw_rad=0.05, yaw_var_rad2=1e-4)
    assert not f_on.model.fuses_yaw(mono)
    assert f_on.model.model(mono, Linearisation(f_on._ekf.x))[0].shape == (3,)


def _heave_run(aided: bool, adaptive: bool = True, seconds: float = 14.0):
    """Multi and stereo fixes of a hull that does not heave (the truth's down is 0), the
    filter configured for 5 cm of heave; aided: the autopilot's roll/pitch at 10 Hz. The
    stereo fixes' range sigma is 4 cm (as at 5 m), so the range does not pin the pitch."""
    rng = np.random.default_rng(9)
    filt = NavFilter(MARKERS, FilterConfig(heave_sigma_m=0.05, adaptive_heave=adaptive))
    for t in np.arange(0.0, seconds, 0.2):
        if aided:
            for k in (1, 0):
                ta = round(t - 0.1 * k, 9)
                if ta > 0:
                    _, rpy = truth(ta)
                    filt.process_attitude(AttitudeSample(ta, rpy[0] + rng.normal(0, 0.002),
                                                         rpy[1] + rng.normal(0, 0.002), 0.05, 0, 0, 0))
        fixes = [marker_fix(t, 1, rng, sigma=0.04), marker_fix(t, 2, rng, sigma=0.04)]
        filt.process_frame(t, ([multi_fix(t, rng)] if t < 1.0 else []) + fixes)
    return filt


def test_heave_prior_is_learned_where_the_markers_observe_the_height():
    """filter.adaptive_heave: aided (pitch from the autopilot, so the markers fix the
    height) the heave variance moves towards what the estimates show: 5 cm configured, a
    hull that does not heave -> below 3 cm, never below the floor (0.25 x, 1.25 cm). Off,
    it stays. Unaided with two markers at one height and range (10 -> 3 m), height and pitch
    cannot be told apart (P_down stays near the prior): nothing is learned (but from the
    multi start's first frame)."""
    from vispos.config import FilterAdvancedConfig

    learned = np.sqrt(_heave_run(aided=True).heave_var_m2)
    assert FilterAdvancedConfig().heave_scale_min * 0.05 - 1e-12 <= learned < 0.03
    assert _heave_run(aided=True, adaptive=False).heave_var_m2 == 0.05 ** 2
    unaided = _heave_run(aided=False)
    assert np.sqrt(unaided.heave_var_m2) == pytest.approx(0.05, rel=0.02)
    assert unaided._ekf.P[D, D] > 0.5 * 0.05 ** 2


def test_right_image_from_an_earlier_instant_is_fused_at_its_own_time():
    """A pair whose right image is the previous trigger's (its fixes stamped 0.15 s before
    the frame), the autopilot's samples having already carried the filter to the frame
    time: the right fixes are fused, rewound into place (not refused as out of order), and
    the state equals, to the last bit, feeding them as their own earlier frame, sorted."""
    rng = np.random.default_rng(23)
    items = _inputs()
    t, t_r = 4.2, 4.05
    left = [marker_fix(t, 1, rng, method="mono_left")]
    p, rpy = truth(t_r)
    right = [dataclasses.replace(marker_fix(t_r, 2, rng, method="mono_right"), t_s=t_r)]
    late_att = [AttitudeSample(ta, *truth(ta)[1][:2], 0.05, 0.0, 0.0, 0.0) for ta in (4.0, 4.1, 4.2)]
    f = NavFilter(MARKERS, FilterConfig())
    _feed(f, items)
    for a in late_att:
        f.process_attitude(a)
    gates, est = f.process_frame(t, left + right)
    g_right = [g for g in gates if g.method == "mono_right"]
    assert g_right and all(g.accepted for g in g_right), [g.reason for g in g_right]
    assert f.replays >= 1 and est.t_s == pytest.approx(t)
    ref = NavFilter(MARKERS, FilterConfig())
    _feed(ref, items)
    ref.process_attitude(late_att[0])
    ref.process_frame(t_r, right)
    for a in late_att[1:]:
        ref.process_attitude(a)
    ref.process_frame(t, left)
    np.testing.assert_array_equal(f._ekf.x, ref._ekf.x)
    np.testing.assert_array_equal(f._ekf.P, ref._ekf.P)


def _phantom_mono(t, rng, shift_east_m: float) -> Fix:
    """A mono fix of marker 1 made from a physical copy ``shift_east_m`` east of it."""
    p, rpy = truth(t)
    R = ned_from_body_rpy(*rpy)
    m = R.T @ (MARKERS[1] + np.array([0.0, shift_east_m, 0.0]) - p)
    C = np.diag([0.3 ** 2, 0.02 ** 2, 0.02 ** 2])
    z = m + rng.multivariate_normal(np.zeros(3), C)
    return Fix(t, 1, "mono_left", z, C, MARKERS[1] - R @ z, R @ C @ R.T, None, None,
               float(np.linalg.norm(m)), 0.2)


@pytest.mark.parametrize("seed", range(4))
def test_fixes_that_disagree_together_are_kept_out(seed):
    """A track restarted a second ago (its velocity unknown: the prior spans metres) and a
    frame with three mono fixes at 10 m, one of them from a phantom copy of marker 1, 2.4 m
    aside: each passes its gate against the wide prior; together they disagree (joint NIS
    in the thousands), and the phantom is kept out with a record saying so. Without the
    joint check (filter.advanced.joint_margin huge) all three are fused and the state lands
    4-13 m off."""
    from vispos.config import FilterAdvancedConfig

    def frame(margin):
        rng = np.random.default_rng(seed)
        f = NavFilter(MARKERS, FilterConfig(advanced=FilterAdvancedConfig(joint_margin=margin)))
        f.process_frame(0.0, [multi_fix(0.0, rng)])
        fixes = [marker_fix(1.0, 2, rng, method="mono_right", sigma=0.3), _phantom_mono(1.0, rng, 2.4),
                 marker_fix(1.0, 1, rng, method="mono_right", sigma=0.3)]
        gates, _ = f.process_frame(1.0, fixes)
        return gates, np.linalg.norm(f._ekf.x[:2] - truth(1.0)[0][:2])

    gates, err = frame(FilterAdvancedConfig().joint_margin)
    (g,) = [g for g in gates if g.method == "mono_left"]
    assert not g.accepted and g.reason.startswith("inconsistent")
    assert all(g.accepted for g in gates if g.method == "mono_right")
    assert err < 0.5
    gates_off, err_off = frame(1e12)
    assert all(g.accepted for g in gates_off) and err_off > 3.0


def _unsync(f, shift_body_m=(0.0, 0.0, 0.0)):
    """``f`` flagged as one camera's fix of an unsynchronised pair, its marker seen shifted."""
    z = f.p_marker_body_m + np.asarray(shift_body_m)
    return dataclasses.replace(f, p_marker_body_m=z, p_ned_m=f.p_ned_m - (z - f.p_marker_body_m),
                               extra={"unsynchronised": True})


def test_an_unsynchronised_pair_gives_at_most_one_cameras_fixes():
    """A pair whose cameras disagree on every marker (vispos.fixes.maker flags its mono fixes
    ``unsynchronised``): the camera whose fixes fit the prediction is fused, the other is
    kept out with a record; with nothing to tell them apart, neither is fused."""
    rng = np.random.default_rng(4)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 3, 0.2), lambda t: [multi_fix(t, rng, sigma_pos=0.01), marker_fix(t, 1, rng),
                                            marker_fix(t, 2, rng)])
    t = 3.0
    left = [_unsync(marker_fix(t, m, rng, method="mono_left", sigma=0.01)) for m in (1, 2)]
    # the right image 0.6 s old at 0.5 m/s: every marker 30 cm further ahead in the body frame
    right = [_unsync(marker_fix(t, m, rng, method="mono_right", sigma=0.01), (0.3, 0.0, 0.0))
             for m in (1, 2)]
    gates, est = f.process_frame(t, left + right)
    by = {(g.method, g.marker_id): g for g in gates}
    assert all(by[("mono_left", m)].accepted for m in (1, 2))
    assert all(not by[("mono_right", m)].accepted and "right camera's fixes do not fit"
               in by[("mono_right", m)].reason for m in (1, 2))
    assert est.status == "ok"
    # both cameras alike: nothing tells which is of the pair's instant; with
    # unsynchronised_prefer "none", neither is fused
    t = 3.2
    same = [_unsync(marker_fix(t, m, rng, method=meth, sigma=0.01)) for m in (1, 2)
            for meth in ("mono_left", "mono_right")]
    f_none = NavFilter(MARKERS, FilterConfig(unsynchronised_prefer="none"))
    f_none._restore(f._snapshot())
    gates, _ = f_none.process_frame(t, same)
    assert len(gates) == 4 and all(not g.accepted and "does not tell" in g.reason for g in gates)
    # before initialisation there is no prediction to ask
    g0 = NavFilter(MARKERS, FilterConfig())
    gates, est = g0.process_frame(3.0, left + right)
    assert est is None and all("no prediction yet" in g.reason for g in gates)


@pytest.mark.parametrize("stale", ["right", "left"])
def test_an_undecided_unsynchronised_pair_fuses_the_preferred_camera_widened(stale):
    """After a coast (a dropped frame), both cameras of an unsynchronised pair pass their
    gates and neither fits clearly better: the preferred camera's fixes (default the left,
    filter.unsynchronised_prefer) are fused, their covariance widened by the other camera's
    disagreement, so that the estimate is honest whichever camera was of the pair's
    instant: the other camera's fixes (20 cm apart) get a record naming the preference."""
    rng = np.random.default_rng(5)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 3, 0.2), lambda t: [multi_fix(t, rng, sigma_pos=0.01), marker_fix(t, 1, rng),
                                            marker_fix(t, 2, rng)])
    t = 4.0  # 1 s without fixes: the coasted prediction is too loose to tell 20 cm apart
    shift = np.array([0.2, 0.0, 0.0])
    cams = {}
    for cam in ("left", "right"):
        cams[cam] = [_unsync(marker_fix(t, m, rng, method=f"mono_{cam}", sigma=0.01),
                             shift if cam == stale else (0.0, 0.0, 0.0)) for m in (1, 2)]
    gates, est = f.process_frame(t, cams["left"] + cams["right"])
    by = {(g.method, g.marker_id): g for g in gates}
    assert all(by[("mono_left", m)].accepted for m in (1, 2))
    assert all(not by[("mono_right", m)].accepted and "unsynchronised_prefer" in by[("mono_right", m)].reason
               for m in (1, 2))
    p, _ = truth(t)
    e = est.p_ned_m[:2] - p[:2]
    # honest whichever camera was stale: the error (about 0 or about 20 cm) inside 3 sigma
    assert float(e @ np.linalg.solve(est.cov_ned_m2[:2, :2], e)) < 11.8
    assert np.sqrt(np.linalg.eigvalsh(est.cov_ned_m2[:2, :2]).max()) > 0.05


def test_a_marker_off_in_both_cameras_does_not_decide_an_unsynchronised_pair():
    """A phantom copy of marker 2 kept in both images, 1 m off: its fixes fail the gate
    in either camera and tell the cameras nothing. Marker 1 does: the left camera's fits,
    the right camera's (30 cm off) does not, so the left's marker 1 is fused; marker 2 is
    gated away as usual (before, the left camera 'did not fit' for the phantom's sake and
    neither camera was fused)."""
    rng = np.random.default_rng(8)
    f = NavFilter(MARKERS, FilterConfig(unsynchronised_prefer="none"))
    run(f, np.arange(0, 3, 0.2), lambda t: [multi_fix(t, rng, sigma_pos=0.01), marker_fix(t, 1, rng),
                                            marker_fix(t, 2, rng)])
    t = 3.0
    phantom = (0.0, 1.0, 0.0)
    left = [_unsync(marker_fix(t, 1, rng, method="mono_left", sigma=0.01)),
            _unsync(marker_fix(t, 2, rng, method="mono_left", sigma=0.01), phantom)]
    right = [_unsync(marker_fix(t, 1, rng, method="mono_right", sigma=0.01), (0.3, 0.0, 0.0)),
             _unsync(marker_fix(t, 2, rng, method="mono_right", sigma=0.01), phantom)]
    gates, _ = f.process_frame(t, left + right)
    by = {(g.method, g.marker_id): g for g in gates}
    assert by[("mono_left", 1)].accepted
    assert not by[("mono_left", 2)].accepted and by[("mono_left", 2)].reason.startswith("NIS")
    assert all(not by[("mono_right", m)].accepted and "right camera's fixes do not fit"
               in by[("mono_right", m)].reason for m in (1, 2))


def test_a_fix_dropped_by_the_joint_check_after_a_stale_coast_is_not_a_crash():
    """After 1.6 s without fixes the gates are loose (coasted sigma ~0.7 m): two stereo fixes
    1 m apart both pass their own gate, the joint check keeps one out, and the re-acquisition
    test then looks at the fixes kept (it once zipped the kept NIS with every centre and
    raised, on the rehearsal's dropped2+skew+decoys+yawed variant)."""
    rng = np.random.default_rng(9)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 3, 0.2), lambda t: [multi_fix(t, rng), marker_fix(t, 1, rng), marker_fix(t, 2, rng)])
    good = marker_fix(4.6, 1, rng)
    bad = marker_fix(4.6, 2, rng)
    bad = dataclasses.replace(bad, p_marker_body_m=bad.p_marker_body_m + [0.0, 1.0, 0.0])
    gates, est = f.process_frame(4.6, [good, bad])
    assert len(gates) == 2 and est is not None
    assert sum(g.accepted for g in gates) == 1
    assert any(g.reason.startswith("inconsistent") for g in gates)


@pytest.mark.parametrize("offset_s", [5.0, 1000.0, -1000.0])
def test_a_fix_stamped_far_from_its_frame_is_not_of_it(offset_s):
    """One fix stamped seconds from its frame (a corrupt log line, a stamp glitch) is kept
    out with a record; fused, one stamped ahead carried the filter past every later frame
    (all out of order, the track lost)."""
    rng = np.random.default_rng(3)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 2, 0.2), lambda t: [multi_fix(t, rng), marker_fix(t, 1, rng)])
    odd = dataclasses.replace(marker_fix(2.0, 2, rng), t_s=2.0 + offset_s)
    gates, est = f.process_frame(2.0, [marker_fix(2.0, 1, rng), odd])
    why = [g.reason for g in gates if g.marker_id == 2]
    assert len(why) == 1 and why[0].startswith("check time: stamped") and "not of this frame" in why[0]
    assert est is not None and est.t_s == pytest.approx(2.0)
    res = run(f, np.arange(2.2, 3.0, 0.2), lambda t: [multi_fix(t, rng), marker_fix(t, 1, rng)])
    assert all(e.status == "ok" for _, _, e in res)
    assert all(any(g.accepted for g in gs) for _, gs, _ in res)
    assert not any(g.reason.startswith(("out_of_order", "too_late")) for _, gs, _ in res for g in gs)



@pytest.mark.parametrize("bad", ["nan_roll", "inf_rate", "nan_time", "nan_frame", "inf_frame"])
def test_non_finite_autopilot_samples_and_frame_times_are_kept_out(bad):
    """A NaN roll from the autopilot made the covariance NaN for good (every later fix gated
    away, status coasting); a NaN time raised IndexError; an infinite frame time lost the
    track. Each is kept out (a count, an event, or check-time records) and the track goes on."""
    rng = np.random.default_rng(1)
    f = NavFilter(MARKERS, FilterConfig())
    run(f, np.arange(0, 2, 0.2), lambda t: [multi_fix(t, rng), marker_fix(t, 1, rng)])
    nan, inf = float("nan"), float("inf")
    if bad.endswith("frame"):
        gates, est = f.process_frame(nan if bad == "nan_frame" else inf, [multi_fix(2.1, rng)])
        assert est is None and len(gates) == 1 and gates[0].reason.startswith("check time: its frame's time")
    else:
        a = {"nan_roll": AttitudeSample(2.05, nan, 0.0, 0.0, 0.0, 0.0, 0.0),
             "inf_rate": AttitudeSample(2.05, 0.0, 0.0, 0.0, 0.0, 0.0, inf),
             "nan_time": AttitudeSample(nan, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)}[bad]
        f.process_attitude(a)
        assert f.attitude_bad == 1 and any("non-finite" in e for e in f.events)
    res = run(f, np.arange(2.2, 3.0, 0.2), lambda t: [multi_fix(t, rng), marker_fix(t, 1, rng)])
    assert all(e.status == "ok" for _, _, e in res)
    assert np.isfinite(res[-1][2].cov_ned_m2).all()


def _swinging(t, amp_rad):
    """A hull going north at 0.5 m/s whose heading swings by amp_rad with a 2 s period."""
    p = np.array([-10.0 + 0.5 * t, 0.2, 0.0])
    return p, np.array([0.0, 0.0, 0.05 + amp_rad * np.sin(np.pi * t)])


@pytest.mark.parametrize("amp_deg", [0.0, 6.0])
def test_the_unaided_yaw_noise_follows_the_sea(amp_deg):
    """Without the autopilot the yaw-acceleration noise is learned from the multi fixes'
    yaw (never below yaw_accel_noise_radps2): a heading swinging 6 deg every 2 s (rough sea,
    ~0.6 rad/s^2) raises it, and after 0.6 s without fixes the heading is still inside its
    own 99.9 % bound (with 0.05 rad/s^2 it was 6 deg off at a 0.5 deg sigma: the position
    then swung 70 cm along the arc about the markers); a steady heading leaves it alone."""
    rng = np.random.default_rng(11)
    amp = np.deg2rad(amp_deg)
    f = NavFilter(MARKERS, FilterConfig())

    def fix(t):
        p, rpy = _swinging(t, amp)
        C = np.diag([0.01 ** 2] * 3 + [0.002 ** 2] * 3)
        z = np.concatenate([p, rpy]) + rng.multivariate_normal(np.zeros(6), C)
        return Fix(t, (1, 2), "multi", None, None, z[:3], C[:3, :3], float(z[5]), float(C[5, 5]),
                   8.0, 0.2, rpy_rad=z[3:], cov_pose=C, extra={"cameras": ["left", "right"]})
    for t in np.arange(0.0, 4.0, 0.2):
        f.process_frame(t, [fix(t)])
    learned = np.sqrt(max(f.yaw_accel.q2, 0.0))
    if amp_deg == 0.0:
        assert learned < FilterConfig().yaw_accel_noise_radps2
        return
    assert learned > 4 * FilterConfig().yaw_accel_noise_radps2
    worst = 0.0
    for t0 in (4.0, 6.0, 8.0):  # gaps at three phases of the swing
        for t in np.arange(t0, t0 + 1.4, 0.2):
            f.process_frame(t, [fix(t)])
        t = t0 + 2.0  # 0.6 s without fixes, the estimate coasted
        snap = f._snapshot()
        f._predict(t)
        err = wrap_angle(f._ekf.x[YAW] - _swinging(t, amp)[1][2])
        worst = max(worst, err ** 2 / f._ekf.P[YAW, YAW])
        f._restore(snap)
    assert worst < chi2_threshold(1, 0.999), worst


def test_the_unaided_yaw_noise_is_not_raised_by_fixes_that_under_claim_their_yaw():
    """A steady heading seen by multi fixes 1 deg noisy at 5 fps (two markers at 12-20 m),
    over 40 seeds: with their yaw sigma claimed right, the learned yaw-acceleration noise
    stays under the configured one; claimed at half the truth, under twice it (the lag-2
    second differences show the fixes' noise beyond their claims). Subtracting the claimed
    noise alone read the half claim as a rough sea: a median of 0.45 rad/s^2, 9x the
    configured 0.05."""
    from vispos.filters.adapters import YawAccel

    sigma, q_cfg = np.deg2rad(1.0), FilterConfig().yaw_accel_noise_radps2
    for claim, bound in ((1.0, q_cfg), (0.5, 2 * q_cfg)):
        learned = []
        for seed in range(40):
            rng = np.random.default_rng(seed)
            ya = YawAccel(FilterConfig())
            for t in np.arange(0.0, 6.0, 0.2):
                v = (claim * sigma) ** 2
                C = np.diag([0.01 ** 2] * 3 + [v] * 3)
                yaw = 0.05 + rng.normal(0.0, sigma)
                ya.learn(Fix(t, (1, 2), "multi", None, None, np.zeros(3), C[:3, :3], yaw, v, 8.0,
                             0.2, rpy_rad=np.array([0.0, 0.0, yaw]), cov_pose=C, extra={}))
            learned.append(np.sqrt(max(ya.q2, 0.0)))
        assert np.median(learned) < bound, (claim, np.median(learned))


def _turning_multi_fix(t, rng, alpha=0.0, t_turn=4.0, sigma_pos=0.01, sigma_ang=0.003):
    """multi_fix of a hull that starts turning at ``t_turn`` with yaw acceleration ``alpha``."""
    p, rpy = truth(t)
    dt = max(0.0, t - t_turn)
    rpy = rpy + np.array([0.0, 0.0, 0.5 * alpha * dt * dt])
    sig = np.array([sigma_pos] * 3 + [sigma_ang] * 3)
    C = np.diag(sig ** 2)
    z = np.concatenate([p, rpy]) + rng.normal(0, sig)
    return Fix(t, (1, 2), "multi", None, None, z[:3], C[:3, :3], float(z[5]), float(C[5, 5]),
               8.0, 0.2, rpy_rad=z[3:], cov_pose=C, extra={"cameras": ["left", "right"]})


@pytest.mark.parametrize("manoeuvre", [True, False, "step off"])
def test_a_turn_the_motion_model_did_not_expect_is_followed_without_a_reset(manoeuvre):
    """Unaided, a hull that starts a hard turn (yaw acceleration 1 rad/s^2 against a model of
    0.05) outruns the prediction: without the manoeuvre prior every fix of several frames is
    gated away and the lock-out detector re-initialises (reset_counter 1). With it, a multi
    fix that fits the motion noise raised filter.advanced.manoeuvre_q_scale times is fused, an
    event says so, nothing is rejected, and the heading follows the turn within its sigma."""
    from vispos.config import FilterAdvancedConfig, FilterStepsConfig

    adv = FilterAdvancedConfig() if manoeuvre else FilterAdvancedConfig(manoeuvre_q_scale=1.0)
    steps = FilterStepsConfig(manoeuvre=manoeuvre != "step off")
    if manoeuvre == "step off":  # the switch (filter.steps.manoeuvre) does what the scale of 1 does
        adv, manoeuvre = FilterAdvancedConfig(), False
    rng = np.random.default_rng(21)
    f = NavFilter(MARKERS, FilterConfig(use_attitude=False, adaptive_noise=False, advanced=adv,
                                        steps=steps))
    res = run(f, np.arange(0, 6.01, 0.2), lambda t: [_turning_multi_fix(t, rng, alpha=1.0)])
    rejected = [g for _, gates, _ in res for g in gates if not g.accepted]
    if not manoeuvre:
        assert len(rejected) >= 2 and f.reset_counter >= 1
        return
    assert rejected == [] and f.reset_counter == 0
    assert any("manoeuvre" in e for e in f.events)
    t, _, est = res[-1]
    true_yaw = truth(t)[1][2] + 0.5 * 1.0 * (t - 4.0) ** 2
    assert est.status == "ok"
    assert abs(wrap_angle(est.yaw_rad - true_yaw)) < 4.0 * np.sqrt(est.yaw_var_rad2)


def test_the_manoeuvre_prior_does_not_open_the_gate_to_a_pose_off_by_half_a_metre():
    """Steady motion, then one multi fix 0.6 m off (a phantom pose at 3 cm sigma): it fails
    its gate also against the wider prior; no manoeuvre is declared."""
    rng = np.random.default_rng(22)
    f = NavFilter(MARKERS, FilterConfig(use_attitude=False))
    run(f, np.arange(0, 4.01, 0.2), lambda t: [multi_fix(t, rng, sigma_pos=0.03)])
    gates, _ = f.process_frame(4.2, [multi_fix(4.2, rng, sigma_pos=0.03, offset=(0.0, 0.6, 0.0))])
    assert not gates[0].accepted and gates[0].reason.startswith("NIS")
    assert not any("manoeuvre" in e for e in f.events)


def test_a_lone_mono_fix_off_the_frames_stereo_fixes_is_kept_out():
    """A mono fix of a marker only one camera sees, 12 cm off along the line of sight (6
    of its own sigma): against the prior alone it passes its gate, but the frame's stereo
    fixes of two other markers pin the pose, and against that state it does not: kept out
    with a record. The same fix without the error is fused."""
    markers = {**MARKERS, 3: np.array([0.0, 1.4, -1.0])}

    def fix(t, mid, rng, method, sigma, off=0.0):
        p, rpy = truth(t)
        R = ned_from_body_rpy(*rpy)
        m = R.T @ (markers[mid] - p)
        C = np.diag([sigma ** 2, (sigma / 4) ** 2, (sigma / 4) ** 2])
        z = m + rng.multivariate_normal(np.zeros(3), C) + np.array([off, 0.0, 0.0])
        return Fix(t, mid, method, z, C, markers[mid] - R @ z, R @ C @ R.T, None, None,
                   float(np.linalg.norm(m)), 0.2)

    for off, kept_out in ((0.12, True), (0.0, False)):
        rng = np.random.default_rng(31)
        f = NavFilter(markers, FilterConfig())
        run(f, np.arange(0, 3, 0.2), lambda t, rng=rng: [multi_fix(t, rng, sigma_pos=0.05)])
        t = 3.0
        gates, _ = f.process_frame(t, [fix(t, 1, rng, "stereo", 0.005), fix(t, 2, rng, "stereo", 0.005),
                                       fix(t, 3, rng, "mono_left", 0.02, off)])
        by = {g.marker_id: g for g in gates}
        assert by[1].accepted and by[2].accepted
        if kept_out:
            assert by[3].nis < by[3].threshold  # it passed its gate against the prior
            assert not by[3].accepted and "other fixes give" in by[3].reason
        else:
            assert by[3].accepted


def test_every_filter_attribute_is_rewound_or_says_why_not():
    """A rewind restores every attribute later inputs can change: the filter's own
    (NavFilter._OWN_STATE) and every part's (a Rewindable's state() holds all its
    attributes but its CONFIG), or the attribute is listed in NavFilter._NOT_REWOUND with
    its reason: a new adaptive term that is neither would break the bit-identical replay of
    late inputs without a test noticing. And a snapshot put back gives every part's state
    as it was, after inputs that changed them."""
    from vispos.filters.state import Rewindable

    f = NavFilter(MARKERS, FilterConfig())
    rng = np.random.default_rng(3)
    for t in np.arange(0.0, 2.0, 0.2):  # initialised, fusing: every attribute exists
        f.process_frame(t, [multi_fix(t, rng)])
        f.process_attitude(AttitudeSample(t + 0.1, *truth(t + 0.1)[1], 0.0, 0.0, 0.01))
    parts = {k: v for k, v in vars(f).items() if isinstance(v, Rewindable)}
    assert {"track", "noise", "heave", "tilt_noise", "tilt_bias", "gyro", "yaw_accel"} <= set(parts)
    attrs = set(vars(f))
    assert attrs - set(parts) - set(f._OWN_STATE) - set(NavFilter._NOT_REWOUND) == set()
    assert set(NavFilter._NOT_REWOUND) <= attrs and set(f._OWN_STATE) <= attrs
    for name, p in parts.items():
        assert set(p.state()) == set(vars(p)) - set(p.CONFIG), name

    def everything():
        return repr((f._ekf.x.tolist(), f._ekf.P.tolist(), [getattr(f, k) for k in f._OWN_STATE],
                     {k: p.state() for k, p in parts.items()}))

    snap, before = f._snapshot(), everything()
    for t in np.arange(2.0, 3.0, 0.2):
        f.process_frame(t, [multi_fix(t, rng)])
        f.process_attitude(AttitudeSample(t + 0.1, *truth(t + 0.1)[1], 0.0, 0.0, 0.02))
    assert everything() != before
    f._restore(snap)
    assert everything() == before


def test_a_rewind_does_not_report_the_replayed_inputs_events_twice():
    """A late autopilot sample rewinds the filter and replays the later frame: the event that
    frame raised the first time ("re-acquired after a gap") was reported already and is not
    reported again; a rewind that changes nothing raises nothing new."""
    f = NavFilter(MARKERS, FilterConfig(history_s=5.0))
    rng = np.random.default_rng(5)
    for t in np.arange(0.0, 1.0, 0.2):
        f.process_frame(t, [multi_fix(t, rng)])
    f.events.clear()
    f.process_frame(3.0, [multi_fix(3.0, rng)])  # after a 2.2 s gap
    first = list(f.events)
    assert any("re-acquired after 2.20 s" in e for e in first), first
    f.events.clear()
    _, roll_pitch_yaw = truth(2.95)
    f.process_attitude(AttitudeSample(2.95, *roll_pitch_yaw, 0.0, 0.0, 0.0))  # late: rewinds
    assert f.replays == 1
    assert f.events == [], f.events


def test_every_documented_gate_reason_has_its_kind():
    """docs/formats.md lists every reason text the filter writes; each one classifies to the
    kind its leading words name (GateReason.of), none to OTHER, and the kinds the code
    decides on are told apart (NIS from "innovation covariance singular", "re-initialised"
    from "redundant")."""
    import re
    from pathlib import Path

    from vispos.records import GateReason, GateRecord

    doc = (Path(__file__).resolve().parents[1] / "docs" / "formats.md").read_text()
    table = doc[doc.index("| `reason` | accepted | meaning |"):]
    rows = re.findall(r"^\| `([^`]+)`(?:, `([^`]+)`)? \| (?:yes|no) \|", table, re.M)
    texts = [t for row in rows for t in row if t]
    assert len(texts) >= 15, texts
    want = {"fused": GateReason.FUSED, "NIS 41.2 > gate 21.1": GateReason.NIS,
            "innovation covariance singular": GateReason.SINGULAR,
            "re-initialised: lock-out after N rejected frames": GateReason.REINITIALISED,
            "redundant: its corners are in a fused fix of this frame": GateReason.REDUNDANT,
            "check time: ...": GateReason.CHECK, "waiting for initialisation": GateReason.WAITING,
            "lost: filter reset": GateReason.LOST, "marker not in map": GateReason.UNKNOWN_MARKER}
    for t in texts:
        assert GateReason.of(t) is not GateReason.OTHER, t
        if t in want:
            assert GateReason.of(t) is want[t], t
    assert GateReason.of("something a newer version writes") is GateReason.OTHER
    g = GateRecord(0.0, 1, "stereo", False, None, None, "check size: side 0.21 m vs 0.26 m")
    assert g.kind is GateReason.CHECK and g.check_name == "size"
    assert GateRecord(0.0, 1, "stereo", False, 3.0, 2.0, "NIS 3.0 > gate 2.0").check_name is None


def test_a_start_at_the_top_of_a_frame_can_count_that_frame_once():
    """filter.advanced.start_prior_scale: a track started from a frame's multi fix has that
    frame's fixes fused into it at once, and they share the multi fix's corners. Widened
    100x, the start leaves the covariance to them: after the first frame the heading and
    position variance are those of the frame's fixes, not half of them (the default 1 keeps
    the start at full weight). A start after the frame was gated (the lock-out detector's)
    is never widened. With the heading budget on (the default), the start at full weight
    claims no less heading variance than the frame alone gives either."""
    from vispos.config import FilterAdvancedConfig, FilterStepsConfig

    def first_frame(scale, budget=False):
        rng = np.random.default_rng(12)
        f = NavFilter(MARKERS, FilterConfig(use_attitude=False, fuse="multi",
                                            advanced=FilterAdvancedConfig(start_prior_scale=scale),
                                            steps=FilterStepsConfig(heading_budget=budget)))
        f.process_frame(0.0, [multi_fix(0.0, rng)])  # the multi fix starts the track and is fused
        return f._ekf.P.copy(), f

    P1, _ = first_frame(1.0)
    P100, f = first_frame(100.0)
    # the multi fix's own yaw variance is 0.01^2: at full weight and fused again, the start
    # claims half of it; widened, the fix is counted once (within the 1 % the prior adds)
    assert P1[YAW, YAW] == pytest.approx(0.5 * 0.01 ** 2, rel=0.02)
    assert P100[YAW, YAW] == pytest.approx(0.01 ** 2, rel=0.02)
    P1_budget, _ = first_frame(1.0, budget=True)
    assert P1_budget[YAW, YAW] == pytest.approx(0.01 ** 2, rel=0.02)
    rng = np.random.default_rng(3)
    f._initialise(1.0, multi_fix(1.0, rng), fused_next=False)
    assert f._ekf.P[YAW, YAW] == pytest.approx(0.01 ** 2, rel=1e-6)  # full weight: nothing fused after


def _far_stereo(t, mid, rng, yaw_err_rad=0.0):
    """A stereo fix of marker ``mid`` 15 m ahead (depth sigma 4 cm, across 2 mm: a
    two-marker heading of about 4 deg), with a marker yaw ``yaw_err_rad`` off (its sigma
    12 deg, what a 0.26 m marker's orientation gives at 16 m)."""
    p = np.array([-15.0, 0.2, 0.0])
    rpy = np.array([0.0, 0.0, 0.05])
    R = ned_from_body_rpy(*rpy)
    m = R.T @ (MARKERS[mid] - p)
    C = np.diag([0.04 ** 2, 0.002 ** 2, 0.002 ** 2])
    z = m + rng.multivariate_normal(np.zeros(3), C)
    return Fix(t, mid, "stereo", z, C, MARKERS[mid] - R @ z, R @ C @ R.T, 0.05 + yaw_err_rad,
               np.deg2rad(12.0) ** 2, float(np.linalg.norm(m)), 0.2)


def _flat_reference_yaw_var(fixes, cfg):
    """The heading variance two stereo centres give from nothing (north, east and heading
    free; height and tilt held by the hull prior), by plain Fisher information at the truth."""
    x = np.zeros(DIM)
    x[:3] = [-15.0, 0.2, 0.0]
    x[6] = 0.05
    rows, W = [], []
    for f in fixes:
        _, H = _reference_marker_body(x, MARKERS[f.marker_id])
        rows.append(H)
        W.append(np.linalg.inv(f.cov_body_m2))
    idx = [0, 1, 2, 8, 9, 6]  # north, east, down, roll, pitch, yaw
    info = sum(H[:, idx].T @ Wk @ H[:, idx] for H, Wk in zip(rows, W, strict=True))
    info[2, 2] += 1.0 / cfg.heave_sigma_m ** 2
    info[3, 3] += 1.0 / cfg.tilt_sigma_rad ** 2
    info[4, 4] += 1.0 / cfg.tilt_sigma_rad ** 2
    return float(np.linalg.inv(info)[5, 5])


@pytest.mark.parametrize("prior", ["flat", "fix"])
def test_a_far_start_takes_its_heading_sigma_from_the_frame_not_from_one_markers_yaw(prior):
    """filter.advanced.start_prior: a track started at 15 m from one marker's stereo fix
    whose orientation is 20 deg off (12 deg claimed) has the frame's two stereo fixes fused
    into it. Flat (the default), the start is only a linearisation point: the heading
    variance is what the two centres give from nothing (plain Fisher information, within
    the factor the linearisation point makes), the error inside 3 sigma. ``fix`` (the start fix's covariance,
    linearised at its wrong heading, and the same fix again) claims a heading several
    times too sure, and is off by more than 3 of its sigma (measured on the long-range
    scenes: 10.6 deg off at a claimed 0.34)."""
    from vispos.config import FilterAdvancedConfig

    cfg = FilterConfig(use_attitude=False, fuse_marker_yaw=False, init_max_pos_sigma_m=5.0,
                       advanced=FilterAdvancedConfig(start_prior=prior))
    rng = np.random.default_rng(24)
    fixes = [_far_stereo(0.0, 1, rng, yaw_err_rad=np.deg2rad(20.0)), _far_stereo(0.0, 2, rng)]
    f = NavFilter(MARKERS, cfg)
    gates, est = f.process_frame(0.0, fixes)
    assert est is not None and est.status == "init"
    assert [g.accepted for g in gates] == [True, True]
    ref = _flat_reference_yaw_var(fixes, cfg)
    err = abs(wrap_angle(est.yaw_rad - 0.05))
    if prior == "flat":
        # the information depends on where it is linearised (the heading couples to the
        # tilt through the markers' height): within a factor 2 of the value at the truth
        assert 0.5 * ref < est.yaw_var_rad2 < 2.0 * ref
        assert err < 3.0 * np.sqrt(est.yaw_var_rad2)
    else:
        assert est.yaw_var_rad2 < 0.25 * ref
        assert err > 3.0 * np.sqrt(est.yaw_var_rad2)


def test_a_flat_start_needs_the_frame_to_cover_the_start_fixs_markers():
    """A multi fix over a marker whose stereo fix is missing knows more than the frame
    fuses: its covariance is kept (track.flat_covered); a marker's own fix always is."""
    from vispos.filters.track import flat_covered

    rng = np.random.default_rng(5)
    multi = multi_fix(0.0, rng)
    st1, st2 = marker_fix(0.0, 1, rng), marker_fix(0.0, 2, rng)
    mono2 = marker_fix(0.0, 2, rng, method="mono_left")
    assert flat_covered(multi, [multi, st1, st2])
    assert not flat_covered(multi, [multi, st1, mono2])
    assert flat_covered(st1, [st1]) and flat_covered(mono2, [mono2])


def _far_frame(t, rng):
    """Two stereo fixes 15 m ahead (depth sigma 4 cm: a heading of about 1.5 deg)."""
    return [_far_stereo(t, 1, rng), _far_stereo(t, 2, rng)]


def _far_capture_time(yaw_offset_rad=0.0, yaw_multi=None):
    """(filter, capture time) for heading.heading_budget: an unaided filter after four far
    frames (seed 12), and the fifth far frame's capture time against its state with the
    heading ``yaw_offset_rad`` off, every fix in the batch, ``yaw_multi`` its multi fix."""
    from types import SimpleNamespace

    from vispos.filters.steps import CaptureTime

    rng = np.random.default_rng(12)
    f = NavFilter(MARKERS, FilterConfig(use_attitude=False, init_max_pos_sigma_m=5.0))
    for k in range(4):
        f.process_frame(0.2 * k, _far_frame(0.2 * k, rng))
    x = f._ekf.x.copy()
    x[YAW] += yaw_offset_rad
    fixes = _far_frame(0.8, rng)
    ct = CaptureTime(0.8, fixes, x, f._ekf.P.copy(), Linearisation(x),
                     batch=[SimpleNamespace(fix=fx) for fx in fixes], yaw_multi=yaw_multi)
    return f, ct


def test_a_far_start_believing_a_wrong_heading_is_refuted_by_the_next_frames_and_restarts():
    """steps.confirm_start: a track started at 15 m that believes a heading 10 deg off at its
    claimed sigma (the start frame's heavy tail, set here into the state after it) is "init"
    while the next frames, each with its own heading from nothing, disagree; their
    chi-square refutes it and the track restarts from that frame (reset_counter 1, an event
    says why), "ok" only once confirmed and then within 3 sigma of its heading. With the
    step off the wrong start is vouched "ok" on the second frame."""
    from vispos.config import FilterStepsConfig

    def run_it(on):
        rng = np.random.default_rng(31)
        cfg = FilterConfig(use_attitude=False, init_max_pos_sigma_m=5.0,
                           steps=FilterStepsConfig(start_confirmation=on))
        f = NavFilter(MARKERS, cfg)
        out = [f.process_frame(0.0, _far_frame(0.0, rng))[1]]
        f._ekf.x[YAW] += np.deg2rad(10.0)  # the start's heading, wrong at its own sigma
        for k in range(1, 8):
            out.append(f.process_frame(0.2 * k, _far_frame(0.2 * k, rng))[1])
        return f, out

    f, out = run_it(True)
    assert [e.status for e in out[:2]] == ["init", "init"]
    assert any("start not confirmed" in e for e in f.events)
    assert f.n_inits == 2 and out[-1].reset_counter == 1
    first_ok = next(k for k, e in enumerate(out) if e.status == "ok")
    for e in out[first_ok:]:
        assert abs(wrap_angle(e.yaw_rad - 0.05)) < 3.0 * np.sqrt(e.yaw_var_rad2)
    f_off, out_off = run_it(False)
    assert out_off[1].status == "ok" and f_off.n_inits == 1
    assert not any("start not confirmed" in e for e in f_off.events)


def test_a_refuted_start_with_no_fix_fit_to_start_from_ends_the_track():
    """steps.confirm_start: where the frame that refutes a start has no fix that the start
    rule (Starts.choose: ``init_max_pos_sigma_m``) would start from, the track ends instead of
    restarting from it: that frame's fixes are refused ("start refuted"), no estimate is
    reported for it, an event says why, and the next frame fit to start from starts a new
    track. The refuting frames here are far stereo fixes whose position across the line of
    sight rests on their own 12-deg marker yaw (3 m at 15 m, as a lone small marker's is):
    before, the track restarted from such a frame, 55 deg off on the second rig at dusk."""
    rng = np.random.default_rng(31)
    f = NavFilter(MARKERS, FilterConfig(use_attitude=False, init_max_pos_sigma_m=1.0))
    across = np.diag([0.0, (15.0 * np.deg2rad(12.0)) ** 2, 0.0])

    def unfit(t):
        return [dataclasses.replace(fx, cov_ned_m2=fx.cov_ned_m2 + across) for fx in _far_frame(t, rng)]

    assert f.process_frame(0.0, _far_frame(0.0, rng))[1].status == "init"
    f._ekf.x[YAW] += np.deg2rad(10.0)  # the start's heading, wrong at its own sigma
    ended = None
    for k in range(1, 8):
        gates, est = f.process_frame(0.2 * k, unfit(0.2 * k))
        if not f.initialised:
            ended = k
            break
        assert est.status == "init"
    assert ended is not None and est is None
    assert gates and all(not g.accepted and "start refuted" in g.reason for g in gates)
    assert any("the track ended" in e for e in f.events) and f.n_inits == 1
    _, est = f.process_frame(0.2 * ended + 0.2, unfit(0.2 * ended + 0.2))
    assert est is None and not f.initialised  # nothing fit to start from: still waiting
    _, est = f.process_frame(0.2 * ended + 0.4, _far_frame(0.2 * ended + 0.4, rng))
    assert f.initialised and f.n_inits == 2 and est.status == "init"


def test_a_far_start_that_the_next_frames_agree_with_is_confirmed_after_them():
    """At 15 m a right start is "init" until the confirm_frames-th frame after it (its
    1.5-deg heading leaves a 0.5 m offset possible at 4 sigma), then "ok", with no
    restart; near the markers (10 m, stereo depths of 3 mm) the start's own heading rules
    the offset out and it is "ok" on the next frame."""
    rng = np.random.default_rng(7)
    f = NavFilter(MARKERS, FilterConfig(use_attitude=False, init_max_pos_sigma_m=5.0))
    n = f.cfg.advanced.confirm_frames
    statuses = [f.process_frame(0.2 * k, _far_frame(0.2 * k, rng))[1].status for k in range(n + 3)]
    assert statuses == ["init"] * n + ["ok"] * 3 and f.n_inits == 1
    rng = np.random.default_rng(7)
    near = NavFilter(MARKERS, FilterConfig(use_attitude=False))
    res = run(near, np.arange(0, 1.0, 0.2), lambda t: [
        _with_yaw(marker_fix(t, 1, rng, sigma=0.003), rng), _with_yaw(marker_fix(t, 2, rng, sigma=0.003), rng)])
    assert [e.status for _, _, e in res][:2] == ["init", "ok"]


def test_the_map_sigma_widens_a_per_marker_fix_and_not_a_multi_fix():
    """filter.map_sigma_m: the marker centre's R is the fix's own covariance (times
    fix_noise_scale) plus map_sigma_m^2 on each axis (hand values); with the stereo yaw fused
    the yaw's variance is untouched; a multi fix's pose covariance is its own."""
    from vispos.config import FilterConfig
    from vispos.filters.measurement import FixModel

    cov = np.diag([4e-6, 1e-6, 9e-6])
    f = Fix(t_s=0.0, marker_id=1, method="stereo", p_marker_body_m=np.array([10.0, 0.2, 0.5]),
            cov_body_m2=cov, p_ned_m=None, cov_ned_m2=None, yaw_rad=0.1, yaw_var_rad2=0.01,
            range_m=10.0, reproj_px=0.1)
    off = FixModel({1: np.zeros(3)}, FilterConfig(fuse_marker_yaw=True))
    on = FixModel({1: np.zeros(3)}, FilterConfig(fuse_marker_yaw=True, map_sigma_m=0.002,
                                                 fix_noise_scale=2.0))
    np.testing.assert_allclose(off.noise(f)[:3, :3], cov)
    np.testing.assert_allclose(on.noise(f)[:3, :3], 2.0 * cov + 4e-6 * np.eye(3))
    assert on.noise(f)[3, 3] == pytest.approx(2.0 * 0.01)
    mono = dataclasses.replace(f, method="mono_left")
    np.testing.assert_allclose(on.noise(mono), 2.0 * cov + 4e-6 * np.eye(3))
    multi = Fix(t_s=0.0, marker_id=(1, 2), method="multi", p_marker_body_m=None, cov_body_m2=None,
                p_ned_m=np.zeros(3), cov_ned_m2=np.eye(3), yaw_rad=0.0, yaw_var_rad2=1e-4,
                rpy_rad=np.zeros(3), cov_pose=np.eye(6) * 1e-4,
                range_m=10.0, reproj_px=0.1)
    np.testing.assert_allclose(on.noise(multi), 2.0 * np.eye(6) * 1e-4)
def test_an_estimate_says_whether_a_fix_was_fused_at_its_time():
    """A frame whose fixes are all gated away (or that has none) within coast_after_s is
    still reported ``ok``, but as a prediction (``fused`` False): the bridges must not send
    it to an autopilot as a new measurement."""
    rng = np.random.default_rng(5)
    f = NavFilter(MARKERS, FilterConfig(coast_after_s=0.5, lost_after_s=2.0))
    res = run(f, np.arange(0, 1.0, 0.2), lambda t: [multi_fix(t, rng)])
    assert [e.fused for _, _, e in res] == [True] * 5 and res[-1][2].status == "ok"
    _, none = f.process_frame(1.0, [])
    gates, far = f.process_frame(1.2, [multi_fix(1.2, rng, offset=(3.0, 0.0, 0.0))])
    assert not any(g.accepted for g in gates)
    assert (none.status, none.fused) == ("ok", False) and far.fused is False
    _, back = f.process_frame(1.4, [multi_fix(1.4, rng)])
    assert back.fused is True


def test_the_heading_scatter_learns_how_far_the_frames_headings_scatter_beyond_their_claims():
    """adapters.HeadingScatter: consecutive frame headings of a heading that stands still.
    Claims honest: the scale stays near 1 and the frames count as independent; errors 1.5
    times their claimed sigma (variance 2.25 x): the scale comes near 2.25 (the window's mean
    shrunk towards 1 by HEADING_SCATTER_N0), each over 20 seeds; errors that last (AR(1),
    0.8 from frame to frame) make each frame's information worth less than an independent
    one's; a capture time that does not continue the track forms no pair, nor does one
    across which the prediction turned the heading by more than the frames' noise."""
    from vispos.filters.adapters import HEADING_SCATTER_N0, HEADING_SCATTER_WINDOW, HeadingScatter

    v = np.deg2rad(3.0) ** 2

    def scatter(factor, n=HEADING_SCATTER_WINDOW + 6, seed=3, rho=0.0):
        rng = np.random.default_rng(seed)
        s = HeadingScatter()
        e = float(rng.normal(0.0, factor * np.sqrt(v)))
        for k in range(n):
            s.predicted(0.0, 0.0)
            s.observe(e, v, continues=k > 0)
            e = rho * e + float(rng.normal(0.0, factor * np.sqrt(v * (1.0 - rho * rho))))
        return s

    assert len(scatter(1.0).z1) == HEADING_SCATTER_WINDOW
    honest = [scatter(1.0, seed=k) for k in range(20)]
    assert min(h.scale for h in honest) >= 1.0 and np.mean([h.scale for h in honest]) < 1.3
    assert np.mean([h.information_factor for h in honest]) > 0.8
    wide = np.mean([scatter(1.5, seed=k).scale for k in range(20)])
    expected = (HEADING_SCATTER_N0 + 2.25 * HEADING_SCATTER_WINDOW) / (HEADING_SCATTER_N0 + HEADING_SCATTER_WINDOW)
    assert 0.8 * expected < wide < 1.2 * expected
    lasting = [scatter(1.0, seed=k, rho=0.8) for k in range(20)]
    assert np.mean([s.information_factor for s in lasting]) < 0.5
    s = HeadingScatter()
    pairs = lambda w: [z for z in w if z is not None]  # noqa: E731
    s.observe(0.1, 1e-4, continues=False)
    s.observe(-0.1, 1e-4, continues=False)
    assert pairs(s.z1) == [] and s.scale == 1.0
    s.forget_last()
    s.observe(0.2, 1e-4, continues=True)
    assert pairs(s.z1) == []
    s.predicted(0.05, 0.0)  # a turn of 3 deg between frames of 0.6 deg: the pair tests the model
    s.observe(0.25, 1e-4, continues=True)
    assert pairs(s.z1) == []


def test_the_heading_scatter_raises_the_noise_only_where_its_pairs_show_an_excess():
    """adapters.HeadingScatter.scale: honest frame headings (400 seeds, a full window each)
    leave the scale at exactly 1 in all but about the test's false-alarm rate (1 % per
    window, two windows: <= 4 % here), where the untested sill read above 1 in over half of
    them (a window's mean scatters ~0.4 about 1 and only its excess counted); frames whose
    errors are 2 times their claimed sigma (4 x the variance) pass the test in >= 90 % of
    windows and the scale then reads their excess (mean 2.5-4.5: the window's mean shrunk
    towards 1). Satterthwaite's quantile (filters.adapters._shows_excess) is checked against
    the sum's own sampled quantile: honest pairs that share frames (neighbouring
    differences) exceed it in 0.5-2 % of 20-pair windows."""
    from vispos.filters.adapters import (
        HEADING_SCATTER_TEST_PROBABILITY,
        HEADING_SCATTER_WINDOW,
        HeadingScatter,
        _shows_excess,
    )

    v = np.deg2rad(3.0) ** 2

    def final_scale(factor, seed):
        rng = np.random.default_rng(seed)
        s = HeadingScatter()
        for k in range(HEADING_SCATTER_WINDOW + 6):
            s.predicted(0.0, 0.0)
            s.observe(float(rng.normal(0.0, factor * np.sqrt(v))), v, continues=k > 0)
        return s, s.scale

    honest = [final_scale(1.0, k) for k in range(400)]
    assert np.mean([sc > 1.0 for _, sc in honest]) <= 0.04
    untested = [max(s._mean(s.zL), s._mean(s.z1)) for s, _ in honest]  # the sill as it was
    assert np.mean([u > 1.0 for u in untested]) > 0.5
    wide = np.array([final_scale(2.0, k)[1] for k in range(400)])
    assert np.mean(wide > 1.0) >= 0.9 and 2.5 < wide.mean() < 4.5

    rng = np.random.default_rng(5)
    e = rng.normal(0.0, 1.0, (20_000, HEADING_SCATTER_WINDOW + 1))
    z = (np.diff(e, axis=1) ** 2 / 2.0).tolist()  # lag-1 pairs of honest unit-variance frames
    exceeded = np.mean([_shows_excess(w) for w in z])
    assert 0.005 <= exceeded <= 0.02 and HEADING_SCATTER_TEST_PROBABILITY == 0.99
    assert not _shows_excess([]) and not _shows_excess([None, None])


def test_one_gross_frame_does_not_read_as_lasting_errors_in_the_heading_scatter():
    """adapters.HeadingScatter: honest frames, one of them 8.6 of its sigma off, then a slow
    steady turn (each step half the frames' noise: lag-1 pairs go on, lag-5 pairs are left
    out). The gross frame's pairs leave both windows together and count at most their 99.9 %
    quantile, so the scale stays near 1 and the frames count as independent. Before, its
    lag-5 pair (d^2 / v ~ 70) outlived its lag-1 pairs in the window that skipped pairs, the
    ratio of the two read as a correlation of 0.95, and every fix's noise was scaled ~10x
    (here: scale up to ~23). What is left is the window's own chance scatter (a few pairs of
    20 at the 8 % level: up to ~3 over these seeds)."""
    from vispos.filters.adapters import HEADING_SCATTER_WINDOW, HeadingScatter

    v = np.deg2rad(1.0) ** 2
    worst_scale, worst_info = [], []
    for seed in range(10):
        rng = np.random.default_rng(seed)
        s = HeadingScatter()
        psi, scales, infos = 0.0, [], []
        for k in range(12 + 2 * HEADING_SCATTER_WINDOW):
            step = 0.5 * np.sqrt(2.0 * v) if k > 12 else 0.0
            s.predicted(step, 0.0)
            psi += step
            e = 8.6 * np.sqrt(v) if k == 10 else float(rng.normal(0.0, np.sqrt(v)))
            s.observe(psi + e, v, continues=k > 0)
            if k >= 12 + HEADING_SCATTER_WINDOW:  # the gross frame's pairs are out of both windows
                scales.append(s.scale)
                infos.append(s.information_factor)
        worst_scale.append(max(scales))
        worst_info.append(min(infos))
    assert np.median(worst_scale) < 2.0 and max(worst_scale) < 4.0 and np.median(worst_info) > 0.4


def test_the_heading_budget_widens_a_heading_the_frames_do_not_support():
    """steps.heading_budget: at 15 m two stereo centres give a heading of about 4 deg a
    frame. A track that claims 20 times less heading variance than that (the cross-terms'
    overconfidence, set here into its covariance with its correlations kept) has it widened
    back, along the frame's own valley (heading.heading_budget), to what the frames' own headings support
    (their information sum, grown by the heading's process noise): the position's variance
    across the line of sight grows with it. With the step off it stays under half of that."""
    from vispos.config import FilterStepsConfig
    from vispos.filters.state import E

    def run_it(on):
        rng = np.random.default_rng(12)
        cfg = FilterConfig(use_attitude=False, init_max_pos_sigma_m=5.0,
                           steps=FilterStepsConfig(heading_budget=on))
        f = NavFilter(MARKERS, cfg)
        for k in range(4):
            f.process_frame(0.2 * k, _far_frame(0.2 * k, rng))
        P = f._ekf.P
        s = np.ones(DIM)
        s[[0, 1, YAW]] = 1.0 / np.sqrt(20.0)  # north, east and heading 20 x too sure together
        f._ekf.P = P * np.outer(s, s)
        claimed = f._ekf.P[YAW, YAW]
        f.process_frame(0.8, _far_frame(0.8, rng))
        return f, claimed

    on, claimed = run_it(True)
    off, _ = run_it(False)
    budget = on.track.heading_var_budget
    assert budget is not None and on._ekf.P[YAW, YAW] >= budget * (1 - 1e-9)
    assert on._ekf.P[YAW, YAW] > 2.0 * off._ekf.P[YAW, YAW]
    assert off._ekf.P[YAW, YAW] < 0.5 * budget and claimed < 0.5 * budget
    assert on._ekf.P[E, E] > 2.0 * off._ekf.P[E, E]
    assert off.track.heading_var_budget is None


def test_the_heading_budget_widens_along_the_frames_own_valley():
    """heading.heading_budget: the widened covariance couples position and heading as the
    frame's fixes do (their own regression of position on heading; at 15 m from two
    markers, a turn about the markers: east about -15 m per rad, north about 0), not as the
    track's covariance did. A track whose covariance says north moves 2 m per rad of heading
    (set here after its update, with its heading 20 times too sure) keeps most of that slope
    when widened along its own regression, and a later precise range is then read as
    heading; widened along the frame's valley its north slope is within 0.5 m/rad of the
    turn about the markers, its east slope within 10 %."""
    from vispos.filters.heading import heading_budget
    from vispos.filters.state import E, N

    f, ct = _far_capture_time()
    x = ct.x0
    s = np.ones(DIM)
    s[[N, E, YAW]] = 1.0 / np.sqrt(20.0)  # north, east and heading 20 x too sure together
    P = f._ekf.P * np.outer(s, s)
    # a wrong slope: north 2 m per rad of heading (kept positive definite)
    P[N, N] += 4.0 * P[YAW, YAW]
    P[N, YAW] = P[YAW, N] = P[N, YAW] + 2.0 * P[YAW, YAW]
    f._ekf.P = P
    heading_budget(f, ct)
    P = f._ekf.P
    assert P[YAW, YAW] > 10.0 * ct.P0[YAW, YAW] / 20.0  # widened
    m = np.mean(list(MARKERS.values()), axis=0) - x[:3]  # d(north, east)/d heading = (m_e, -m_n)
    assert abs(P[N, YAW] / P[YAW, YAW] - m[1]) < 0.5
    assert abs(P[E, YAW] / P[YAW, YAW] + m[0]) < 0.1 * abs(m[0])


def test_the_heading_budget_takes_a_frames_heading_at_the_frames_own_pose():
    """heading.frame_linearisation: a far frame's own heading and variance (what the budget
    and the heading scatter take) come from its fixes linearised at its multi fix's pose, not
    at the prediction. With the prediction 10 deg off, linearised there the two stereo fixes
    at 15 m claim 0.8 deg and keep half the prediction's error (5 of that sigma off); at the
    frame's own pose their sigma is the plain Fisher information's at the truth (within
    10 %) and their heading within 2 of its sigma. Without a multi fix, the prediction."""
    from vispos.filters.heading import frame_linearisation, heading_budget

    def frame_heading(offset_deg, multi):
        f, ct = _far_capture_time(np.deg2rad(offset_deg), multi)
        if multi is None:
            assert frame_linearisation(ct) is ct.x0
        heading_budget(f, ct)
        psi, v = f.heading_scatter.history[-1][:2]
        return wrap_angle(psi - 0.05), v, _flat_reference_yaw_var(ct.fixes, f.cfg)

    at_truth = Fix(t_s=0.8, marker_id=(1, 2), method="multi", p_marker_body_m=None, cov_body_m2=None,
                   p_ned_m=np.array([-15.0, 0.2, 0.0]), cov_ned_m2=0.01 * np.eye(3), yaw_rad=0.05,
                   yaw_var_rad2=1e-3, range_m=15.0, reproj_px=0.2, rpy_rad=np.array([0.0, 0.0, 0.05]),
                   cov_pose=1e-3 * np.eye(6))
    err, v, ref = frame_heading(10.0, at_truth)
    assert np.sqrt(v) == pytest.approx(np.sqrt(ref), rel=0.1)
    assert abs(err) < 2.0 * np.sqrt(v)
    err, v, ref = frame_heading(10.0, None)  # at the prediction
    assert v < 0.2 * ref and abs(err) > 4.0 * np.sqrt(v)


def test_the_heading_budget_believes_no_frame_alone():
    """Track.heading_var_supported (heading.heading_budget): a young track whose heading
    rests on one sharp frame (2 deg) after wide ones (15 deg) is given what the others
    support, not the sharp frame's 2 deg; once further frames as sharp agree with it, the
    budget stands; sharp groups that disagree by 6 of their sigma give at least their
    spread. Where each frame is sharper than one prediction (0.3 deg frames, the heading
    walking 1 deg a prediction, unaided near the markers) the rest are the prediction and
    the budget stands."""
    from vispos.filters.track import HEADING_SUPPORT_MAX_VAR, Track

    deg2 = np.deg2rad(1.0) ** 2
    t = Track(FilterConfig())
    assert t.heading_var_supported(0.99) == 0.0  # no budget yet
    t.heading_frame(0.0, 15.0 ** 2 * deg2)  # the start's own frame
    t.heading_frame(np.deg2rad(3.0), 15.0 ** 2 * deg2)
    t.heading_frame(np.deg2rad(8.0), 2.0 ** 2 * deg2)
    assert t.heading_var_budget < 2.1 ** 2 * deg2
    alone = 1.0 / (2.0 / (15.0 ** 2 * deg2))  # the two wide frames
    assert t.heading_var_supported(0.99) == pytest.approx(alone, rel=1e-9)
    t.heading_frame(np.deg2rad(7.0), 2.0 ** 2 * deg2)
    t.heading_frame(np.deg2rad(9.0), 2.2 ** 2 * deg2)
    assert t.heading_var_supported(0.99) == pytest.approx(t.heading_var_budget, rel=1e-12)

    t = Track(FilterConfig())
    t.heading_frame(0.0, 1.0 * deg2)
    t.heading_frame(np.deg2rad(0.2), 1.0 * deg2)
    t.heading_frame(np.deg2rad(6.0), 0.5 * deg2)  # sharper than each, 6 sigma from both
    supported = t.heading_var_supported(0.99)
    assert supported > 4.0 * t.heading_var_budget and supported <= HEADING_SUPPORT_MAX_VAR

    # the frames' own heading: both groups pooled by their information
    mean = np.deg2rad((0.0 + 0.2 + 6.0 * 2.0) / 4.0)
    assert t.heading_frames_mean() == pytest.approx(mean, abs=1e-9)
    # a track heading 10 deg off the frames' own: at least budget + (10 deg)^2; on them, as without
    off = t.heading_var_budget + (10.0 * np.pi / 180.0) ** 2
    assert t.heading_var_supported(0.99, mean + np.deg2rad(10.0)) == pytest.approx(max(off, supported))
    assert t.heading_var_supported(0.99, mean) == pytest.approx(supported, rel=1e-12)

    t = Track(FilterConfig())
    assert t.heading_frames_mean() is None
    t.heading_frame(0.0, 0.3 ** 2 * deg2)
    rng = np.random.default_rng(5)
    for _ in range(10):
        t.heading_predicted(0.0, 1.0 * deg2)
        t.heading_frame(float(rng.normal(0.0, np.deg2rad(0.3))), 0.3 ** 2 * deg2)
        assert t.heading_var_supported(0.99) == pytest.approx(t.heading_var_budget, rel=1e-12)


def test_a_track_heading_off_its_frames_own_is_widened_by_the_offset():
    """heading.heading_budget: a track whose heading the joint update put 5 deg off what its
    frames' own headings say (15 m out, frames of about 4 deg each; set here into its state
    by turning it about the markers, the covariance kept) is given at
    least the offset's square on its heading variance (its squared error under the frames),
    along the frame's own valley; a track on its frames' heading is not."""
    from vispos.filters.track import Track  # noqa: F401  (the budget's record)

    def run_it(offset_deg):
        rng = np.random.default_rng(12)
        f = NavFilter(MARKERS, FilterConfig(use_attitude=False, init_max_pos_sigma_m=5.0))
        for k in range(5):
            f.process_frame(0.2 * k, _far_frame(0.2 * k, rng))
        # turned about the markers' centroid: the fixes' centres barely see it, their geometry does
        c = np.mean([m for m in MARKERS.values()], axis=0)
        a = np.deg2rad(offset_deg)
        Rz = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        x = f._ekf.x
        x[:2] = c[:2] + Rz @ (x[:2] - c[:2])  # north, east
        x[YAW] += a
        _, est = f.process_frame(1.0, _far_frame(1.0, rng))
        assert est.fused
        d = float(wrap_angle(f._ekf.x[YAW] - f.track.heading_frames_mean()))
        return f, d

    off, d = run_it(5.0)
    assert abs(d) > np.deg2rad(1.0)  # the update did not take it all back
    assert off._ekf.P[YAW, YAW] >= off.track.heading_var_budget + d * d - 1e-12
    on, d0 = run_it(0.0)
    assert on._ekf.P[YAW, YAW] < off._ekf.P[YAW, YAW] and abs(d0) < abs(d)


def test_a_view_seen_again_counts_less_each_time():
    """adapters.ViewRepeats (filter.steps.view_repeats): a stereo fix whose corners lie within
    a quarter pixel of its marker's last fused fix repeats that view (the same pixel-grid
    errors); moved further, or another method, it is a new view. A parked boat's track, fed
    the same view 20 times, keeps a position variance several times what averaging the
    copies as independent frames claims."""
    from vispos.config import FilterStepsConfig
    from vispos.filters.adapters import VIEW_SAME_PX, ViewRepeats
    from vispos.filters.state import E

    corners = np.array([[100.0, 200.0], [120.0, 200.0], [120.0, 220.0], [100.0, 220.0]])

    def with_corners(f, shift):
        return dataclasses.replace(f, extra={"corners_left_px": (corners + shift).tolist(),
                                             "corners_right_px": (corners - [30.0, 0.0] + shift).tolist()})

    rng = np.random.default_rng(2)
    v = ViewRepeats()
    f0 = with_corners(marker_fix(0.0, 1, rng), 0.0)
    assert v.repeats(f0) == 0
    v.fused([f0], {})
    assert v.repeats(with_corners(f0, 0.1 * VIEW_SAME_PX)) == 1
    v.fused([with_corners(f0, 0.1 * VIEW_SAME_PX)], {})
    assert v.repeats(with_corners(f0, 0.2 * VIEW_SAME_PX)) == 2
    assert v.repeats(with_corners(f0, 2.0 * VIEW_SAME_PX)) == 0
    assert v.repeats(dataclasses.replace(f0, method="mono_left", extra={"corners_px": corners.tolist()})) == 0

    def parked(on):
        rng = np.random.default_rng(4)
        f = NavFilter(MARKERS, FilterConfig(use_attitude=False,
                                            steps=FilterStepsConfig(view_repeats=on)))
        p, rpy = truth(0.0)
        for k in range(21):
            t = 0.2 * k
            fixes = [with_corners(dataclasses.replace(marker_fix(0.0, m, rng), t_s=t), 0.01 * k)
                     for m in (1, 2)]
            f.process_frame(t, [dataclasses.replace(multi_fix(0.0, rng), t_s=t)] + fixes)
        return f._ekf.P[E, E]

    assert parked(True) > 3.0 * parked(False)
