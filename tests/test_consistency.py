"""Consistency checks before the filter: each fault kind is kept out with a record naming
its check, the good fixes of the same frame pass, and the IPPE flip is resolved by
another view, not by the lower reprojection error."""

from __future__ import annotations

import copy
from dataclasses import replace

import numpy as np
import pytest
import yaml

from vispos.config import FilterConfig, builtin_config_path, config_from_dict
from vispos.errors import ConfigError
from vispos.filters.ekf import NavFilter
from vispos.filters.gating import chi2_threshold
from vispos.fixes.checks import (
    CheckSettings,
    check_agreement,
    check_epipolar,
    check_map,
    check_multi_agreement,
    square_side,
)
from vispos.fixes.maker import FixMaker, FixSettings
from vispos.geometry import Rig, marker_corners_local, ned_from_body_rpy, wrap_angle
from vispos.records import Fix, MarkerObservation, StereoFrame


@pytest.fixture(scope="module")
def thesis_dict():
    return yaml.safe_load(builtin_config_path("thesis").read_text())


def _rig(d, extra_markers=()):
    d = copy.deepcopy(d)
    d["markers"] += list(extra_markers)
    return Rig.from_config(config_from_dict(d, "test"))


def _observe(rig, p, rpy, rng, sigma=0.1, corners_of=None):
    """Observations of every mapped marker; ``corners_of[mid]`` replaces its NED corners
    (a decoy of another size, a phantom copy elsewhere)."""
    R_nb = ned_from_body_rpy(*rpy)
    out = {"left": [], "right": []}
    for cam in rig.cameras:
        for mid, m in rig.markers.items():
            X = (corners_of or {}).get(mid, m.corners_ned_m)
            px = cam.project_body((X - p) @ R_nb)
            out[cam.name].append(MarkerObservation(0.0, cam.name, mid, px + rng.normal(0, sigma, px.shape),
                                                   edge_noise_px=sigma / 5))
    return out


def _by(fixes, method, mid):
    return [f for f in fixes if f.method == method and f.marker_id == mid]


def test_decoy_of_the_wrong_size_fails_every_fix_of_its_marker(thesis_dict):
    rig = _rig(thesis_dict)
    fm = FixMaker(rig, FixSettings.defaults())
    m1 = rig.markers[1]
    small = m1.center_ned_m + 0.8 * (m1.corners_ned_m - m1.center_ned_m)  # printed at 80 %
    obs = _observe(rig, np.array([-4.0, 0.1, 0.0]), np.zeros(3), np.random.default_rng(1),
                   corners_of={1: small})
    fixes = fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0)
    for method in ("stereo", "mono_left", "mono_right"):
        (f1,) = _by(fixes, method, 1)
        assert f1.extra["check_failed"].startswith("size:"), (method, f1.extra.get("check_failed"))
        (f2,) = _by(fixes, method, 2)
        assert "check_failed" not in f2.extra
    # the multi solve leaves marker 1 out: one marker left, no multi
    assert not [f for f in fixes if f.method == "multi"]
    # the measured side is the printed one
    (st,) = _by(fixes, "stereo", 1)
    assert st.extra["side_m"] == pytest.approx(0.8 * m1.size_m, rel=0.02)


def test_right_image_off_the_epipolar_lines_fails_the_stereo_fixes_and_marks_the_pair(thesis_dict):
    """A right image from another instant stamped as the left's: the hull's heave moved every
    marker 1.5 px down in it (across the epipolar lines), too little for the size and agree
    checks. The stereo fixes fail ``epipolar`` and the pair is unsynchronised (its monos go on
    flagged); the same images of one instant pass, their chi2 (4 dof) of the size noise
    gives (0.1 px corners)."""
    rig = _rig(thesis_dict)
    p, rpy = np.array([-4.0, 0.1, 0.0]), np.zeros(3)
    obs = _observe(rig, p, rpy, np.random.default_rng(3), sigma=0.05)
    fm = FixMaker(rig, FixSettings.defaults())
    fixes = fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0)
    stereo = [f for f in fixes if f.method == "stereo"]
    assert len(stereo) == 2 and all("check_failed" not in f.extra for f in stereo)
    assert all(f.extra["epipolar_chi2"] < chi2_threshold(4, 0.9999) for f in stereo)
    moved = [MarkerObservation(o.t_s, o.camera, o.marker_id, o.corners_px + [0.0, 1.5],
                               edge_noise_px=o.edge_noise_px) for o in obs["right"]]
    fixes = FixMaker(rig, FixSettings.defaults()).frame_fixes(obs["left"], moved, 0.0, 0.0)
    stereo = [f for f in fixes if f.method == "stereo"]
    assert len(stereo) == 2
    assert all(f.extra["check_failed"].startswith(("epipolar", "pair")) for f in stereo)
    assert any(check_epipolar(f, CheckSettings.defaults()) for f in stereo)
    monos = [f for f in fixes if f.method.startswith("mono")]
    assert monos and all(f.extra.get("unsynchronised") for f in monos)


def test_square_side_sigma_matches_monte_carlo():
    rng = np.random.default_rng(5)
    X = marker_corners_local(0.3) + np.array([0.0, 0.0, 5.0])
    C = np.stack([np.diag([1e-6, 2e-6, 3e-5])] * 4)
    _, sigma = square_side(X, C)
    sides = [square_side(X + rng.multivariate_normal(np.zeros(3), C[0], size=4), C)[0]
             for _ in range(3000)]
    assert np.std(sides) == pytest.approx(sigma, rel=0.1)


def test_phantom_copy_fails_the_map_check_and_the_others_pass(thesis_dict):
    rig = _rig(thesis_dict, [{"id": 3, "size_m": 0.2628, "center_ned_m": [0.0, 1.2, -1.0],
                              "facing_deg": 180.0}])
    fm = FixMaker(rig, FixSettings.defaults())
    m3 = rig.markers[3]
    phantom = m3.corners_ned_m + np.array([0.0, -2.6, 0.0])  # a copy of id 3 left of marker 1
    obs = _observe(rig, np.array([-6.0, 0.0, 0.0]), np.array([0.0, 0.0, 0.1]),
                   np.random.default_rng(2), corners_of={3: phantom})
    fixes = fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0)
    for f in fixes:
        if f.method == "multi":
            assert f.marker_id == (1, 2) and "check_failed" not in f.extra
        elif f.marker_id == 3:
            assert f.extra["check_failed"].startswith("map: marker 3"), f.extra.get("check_failed")
        else:
            assert "check_failed" not in f.extra
    assert any(f.method == "multi" for f in fixes)


def test_two_markers_that_disagree_are_in_conflict_and_never_start_the_filter(thesis_dict):
    rig = _rig(thesis_dict)
    fm = FixMaker(rig, FixSettings.defaults())
    m2 = rig.markers[2]
    obs = _observe(rig, np.array([-5.0, 0.0, 0.0]), np.zeros(3), np.random.default_rng(3),
                   corners_of={2: m2.corners_ned_m + np.array([0.0, 1.0, 0.0])})
    fixes = fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0)
    assert not [f for f in fixes if f.method == "multi"]
    assert all(f.extra.get("map_conflict") and "check_failed" not in f.extra for f in fixes)
    filt = NavFilter({i: m.center_ned_m for i, m in rig.markers.items()},
                     FilterConfig(init_wait_for_multi_s=0.0))
    for k in range(5):
        t = 0.2 * k
        gates, est = filt.process_frame(t, [Fix(**{**{s: getattr(f, s) for s in f.__slots__}, "t_s": t})
                                            for f in fixes])
        assert est is None and all(g.reason == "waiting for initialisation" for g in gates)


def _body_fix(method, p, sigma):
    C = np.diag([sigma ** 2] * 3)
    return Fix(0.0, 1, method, np.asarray(p, float), C, None, None, None, None, 5.0, 0.1)


def test_agreement_names_the_odd_one_out():
    s = CheckSettings.defaults()
    fixes = [_body_fix("stereo", [5.0, 0.0, 0.0], 0.01), _body_fix("mono_left", [5.01, 0, 0], 0.02),
             _body_fix("mono_right", [5.5, 0.0, 0.0], 0.02)]
    out = check_agreement(fixes, [0, 1, 2], s)
    assert list(out) == [2] and "mono_right differs" in out[2]
    # two that disagree, nothing else to ask: both fail
    out = check_agreement(fixes, [0, 2], s)
    assert sorted(out) == [0, 2]
    # within the noise: nobody fails
    assert check_agreement(fixes, [0, 1], s) == {}


def test_a_fix_that_agrees_with_two_that_disagree_is_not_vouched_for():
    """Stereo and mono_left of a marker disagree while a loose mono_right agrees with both
    (a right image from another instant: its mono is off but its depth sigma is wide). The
    two fail each other and the third fails too: it shares the image one of them blames
    (the wrong-instant mono_right had been fused with NEES 530)."""
    s = CheckSettings.defaults()
    fixes = [_body_fix("stereo", [5.0, 0.0, 0.0], 0.005), _body_fix("mono_left", [5.05, 0, 0], 0.005),
             _body_fix("mono_right", [5.03, 0.0, 0.0], 0.05)]
    out = check_agreement(fixes, [0, 1, 2], s)
    assert sorted(out) == [0, 1, 2]
    assert "stereo differs from mono_left" in out[0] and "mono_left differs from stereo" in out[1]
    assert out[2] == ("agree: the stereo and mono_left fixes of marker 1 disagree, and this one "
                      "cannot tell which is right")


def test_multi_pose_must_predict_the_stereo_fixes_of_its_markers():
    """A multi pose on a wrong minimum (blur in a hard turn) is named by the stereo fix it
    fails to predict; the right pose, or one off by less than the noise, passes."""
    s = CheckSettings.defaults()
    centres = {1: np.array([0.0, -0.5, -1.0]), 2: np.array([0.0, 0.5, -1.0])}
    p, rpy = np.array([-5.0, 0.2, 0.0]), np.array([0.02, -0.03, 0.3])
    R = ned_from_body_rpy(*rpy)
    C = np.diag([0.01 ** 2] * 3 + [0.002 ** 2] * 3)

    def multi(p_, rpy_):
        return Fix(0.0, (1, 2), "multi", None, None, p_, C[:3, :3], float(rpy_[2]), C[5, 5], 5.0,
                   0.1, rpy_rad=np.asarray(rpy_), cov_pose=C)

    stereos = [Fix(0.0, i, "stereo", R.T @ (c - p), np.eye(3) * 0.005 ** 2, None, None, None,
                   None, 5.0, 0.1) for i, c in centres.items()]
    assert check_multi_agreement(multi(p, rpy), stereos, centres, s) is None
    assert check_multi_agreement(multi(p + [0.005, 0, 0], rpy), stereos, centres, s) is None
    why = check_multi_agreement(multi(p, rpy + [0.0, 0.0, np.deg2rad(3.0)]), stereos, centres, s)
    assert why is not None and why.startswith("agree: multi differs from stereo of marker")
    # a stereo fix of another time or marker is not asked
    assert check_multi_agreement(multi(p + [0.3, 0, 0], rpy), [], centres, s) is None


def test_map_check_picks_the_largest_consistent_set():
    s = CheckSettings.defaults()
    C = np.eye(3) * 1e-4
    centres = {1: np.array([0.0, -1.0, 0.0]), 2: np.array([0.0, 0.0, 0.0]),
               3: np.array([0.0, 1.0, 0.0]), 4: np.array([0.0, 2.0, 0.0])}
    body = {i: (np.array([6.0, c[1], 1.0]), C) for i, c in centres.items()}
    assert check_map(body, centres, s) == ({}, set())
    body[4] = (np.array([6.0, 3.0, 1.0]), C)
    failed, conflict = check_map(body, centres, s)
    assert list(failed) == [4] and not conflict and "map: marker 4" in failed[4]
    failed, conflict = check_map({i: body[i] for i in (3, 4)}, centres, s)
    assert failed == {} and conflict == {3, 4}


def test_ippe_flip_resolved_by_the_multi_pose_not_the_reprojection_error(thesis_dict):
    """At 11 m with 0.3 px corner noise the lower-reprojection IPPE solution is often the
    flipped one; the chosen solution must agree with the frame's multi (or stereo) pose."""
    rig = _rig(thesis_dict)
    fm = FixMaker(rig, FixSettings.defaults(corner_noise="fixed", corner_sigma_px=0.3))
    rng = np.random.default_rng(11)
    rpy = np.array([0.0, 0.0, 0.35])
    p = np.array([-11.0, -3.0, 0.0])
    flipped = ambiguous = n_mono = 0
    for _ in range(60):
        obs = _observe(rig, p, rpy, rng, sigma=0.3)
        for f in fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0):
            if not f.method.startswith("mono") or "check_failed" in f.extra:
                continue
            n_mono += 1
            assert f.extra["ippe"] in ("multi", "stereo", "other_camera", "unique", "ambiguous")
            if f.extra["ippe"] == "ambiguous":
                ambiguous += 1
                continue
            flipped += bool(f.extra.get("ippe_flipped"))
            # the heading implied by the chosen solution is the true one, not the mirror
            err = abs(wrap_angle(f.yaw_rad - rpy[2]))
            assert err < abs(wrap_angle(f.extra["ippe_alt_yaw_rad"] - rpy[2])) or err < np.deg2rad(3)
    # undecided ones are marked (never start the filter), not guessed
    assert n_mono > 150 and ambiguous < 0.4 * n_mono
    assert flipped > 0, "the scene must contain IPPE flips for this test to mean anything"


def test_filter_keeps_failed_and_non_finite_fixes_out_with_records():
    markers = {1: np.array([0.0, -0.4, -1.0])}
    filt = NavFilter(markers, FilterConfig())
    bad = _body_fix("stereo", [5.0, 0.4, 1.0], 0.01)
    bad.extra["check_failed"] = "size: marker measures 0.200 m, map 0.263 m (9.0 sigma)"
    nan = _body_fix("stereo", [np.nan, 0.4, 1.0], 0.01)
    inf_cov = Fix(0.0, 1, "mono_left", np.array([5.0, 0.4, 1.0]), np.full((3, 3), np.inf),
                  None, None, None, None, 5.0, 0.1)
    gates, est = filt.process_frame(0.0, [bad, nan, inf_cov])
    assert est is None
    reasons = [g.reason for g in gates]
    assert reasons[0] == "check size: marker measures 0.200 m, map 0.263 m (9.0 sigma)"
    assert reasons[1] == "check finite: non-finite p_marker_body_m"
    assert reasons[2] == "check finite: non-finite cov_body_m2"
    assert not any(g.accepted for g in gates)


def test_per_method_gate_thresholds():
    rng = np.random.default_rng(4)
    markers = {1: np.array([0.0, -0.4, -1.0]), 2: np.array([0.0, 0.4, -1.0])}
    cfg = FilterConfig(gate_probability_by_method={"mono": 0.99})
    filt = NavFilter(markers, cfg)
    C = np.diag([0.02 ** 2] * 6)
    for k in range(5):
        t = 0.2 * k
        z = np.array([-5.0, 0.0, 0.0, 0.0, 0.0, 0.0]) + rng.normal(0, 0.02, 6)
        multi = Fix(t, (1, 2), "multi", None, None, z[:3], C[:3, :3], float(z[5]), float(C[5, 5]),
                    5.0, 0.2, rpy_rad=z[3:], cov_pose=C, extra={"cameras": ["left"]})
        mono = Fix(t, 1, "mono_right", np.array([5.0, -0.4, -1.0]), np.eye(3) * 1e-4,
                   None, None, None, None, 5.0, 0.2)
        st = Fix(t, 2, "stereo", np.array([5.0, 0.4, -1.0]), np.eye(3) * 1e-4,
                 None, None, None, None, 5.0, 0.2)
        gates, _ = filt.process_frame(t, [multi, mono, st])
    by = {g.method: g for g in gates}
    assert by["mono_right"].threshold == pytest.approx(chi2_threshold(3, 0.99))
    assert by["stereo"].threshold == pytest.approx(chi2_threshold(3, cfg.gate_probability))


def test_frames_of_the_wrong_size_or_type_are_counted_and_skipped(tmp_path):
    from vispos.config import load_config
    from vispos.pipeline import Pipeline

    cfg = load_config(builtin_config_path("thesis"))
    w, h = cfg.cameras.left.size_px
    pipe = Pipeline(cfg, tmp_path)
    good = np.zeros((h, w), np.uint8)
    frames = [StereoFrame(0, 0.0, np.zeros((480, 640), np.uint8), 0.0, good),
              StereoFrame(1, 0.2, np.zeros((h, w, 3), np.uint8), 0.2, good),
              StereoFrame(2, 0.4, good.astype(np.float32), 0.4, good),
              StereoFrame(3, float("nan"), good, 0.6, good),
              StereoFrame(4, 0.8, good, 0.8, good),
              StereoFrame(5, 0.8, good, 0.8, good)]
    res = pipe.run(frames)
    assert res.frames == 6 and res.bad_frames == 5
    assert res.bad_frame_reasons == {"bad image size": 1, "bad image type": 2, "bad timestamp": 1,
                                     "duplicate timestamp": 1}
    assert any(f"left is 640x480, calibrated {w}x{h}" in e for e in res.events)


def test_marker_id_outside_the_dictionary_is_a_config_error(thesis_dict):
    d = copy.deepcopy(thesis_dict)
    d["markers"][1]["id"] = 50  # DICT_4X4_50 holds ids 0..49
    with pytest.raises(ConfigError, match=r"markers: ids \[50\] are outside aruco.dictionary "
                                          r"DICT_4X4_50 \(allowed 0..49\)"):
        config_from_dict(d, "test")


def _ambiguous_multi(t, true_rpy, flip_rpy, main_is_true: bool):
    C = np.diag([0.02 ** 2] * 3 + [0.005 ** 2] * 3)
    p = np.array([-11.0, 0.0, 0.0])
    a, b = (true_rpy, flip_rpy) if main_is_true else (flip_rpy, true_rpy)
    return Fix(t, (1, 2), "multi", None, None, p, C[:3, :3], float(a[2]), float(C[5, 5]), 11.0, 0.2,
               rpy_rad=np.array(a, float), cov_pose=C,
               extra={"cameras": ["left", "right"], "ambiguous": True, "alt_cost_delta": 2.0,
                      "alt_p_ned_m": p.tolist(), "alt_rpy_rad": list(b)})


def test_ambiguous_multi_pose_is_resolved_by_attitude_or_not_used():
    from vispos.records import AttitudeSample

    markers = {1: np.array([0.0, -0.4, -1.0]), 2: np.array([0.0, 0.4, -1.0])}
    true_rpy, flip_rpy = [0.01, -0.02, 0.35], [0.01, 0.12, -0.15]
    # without attitude: never initialises from it
    filt = NavFilter(markers, FilterConfig())
    for k in range(3):
        gates, est = filt.process_frame(0.2 * k, [_ambiguous_multi(0.2 * k, true_rpy, flip_rpy, False)])
        assert est is None and gates[0].reason == "waiting for initialisation"
    # with the autopilot's roll/pitch (and a compass 4 degrees off): the true minimum
    filt = NavFilter(markers, FilterConfig())
    filt.process_attitude(AttitudeSample(0.0, 0.012, -0.018, 0.35 + np.deg2rad(4), 0.0, 0.0, 0.0))
    gates, est = filt.process_frame(0.05, [_ambiguous_multi(0.05, true_rpy, flip_rpy, False)])
    assert est is not None and abs(est.yaw_rad - 0.35) < 0.02


def test_phantom_copy_in_the_same_image_is_resolved_by_the_map(thesis_dict):
    """Two copies of id 1 in view (the real one and a phantom 2 m to the east): the copy
    that fits marker 2's distance is kept, the multi pose is the true one."""
    rig = _rig(thesis_dict)
    fm = FixMaker(rig, FixSettings.defaults())
    p, rpy = np.array([-7.0, 0.3, 0.0]), np.array([0.0, 0.0, 0.05])
    rng = np.random.default_rng(8)
    obs = _observe(rig, p, rpy, rng)
    phantom = _observe(rig, p, rpy, rng, corners_of={1: rig.markers[1].corners_ned_m + [0.0, 2.0, 0.0]})
    for cam in ("left", "right"):
        ph = next(o for o in phantom[cam] if o.marker_id == 1)
        obs[cam] = [MarkerObservation(o.t_s, o.camera, o.marker_id, o.corners_px, o.edge_noise_px,
                                      duplicate=o.marker_id == 1) for o in obs[cam]]
        obs[cam].append(MarkerObservation(ph.t_s, cam, 1, ph.corners_px, ph.edge_noise_px, duplicate=True))
    fixes = fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0)
    (multi,) = [f for f in fixes if f.method == "multi"]
    assert np.linalg.norm(multi.p_ned_m[:2] - p[:2]) < 0.1
    assert fm.stats.duplicates_resolved == 2 and fm.stats.duplicates_dropped == 2
    used = [f for f in fixes if f.marker_id == 1 and "check_failed" not in f.extra]
    assert len(used) == 3  # stereo + two monos of the real copy
    # the phantom copies are logged as mono fixes that failed, with the reason
    ph = [f for f in fixes if f.marker_id == 1 and "check_failed" in f.extra]
    assert sorted(f.method for f in ph) == ["mono_left", "mono_right"]
    assert all(f.extra["check_failed"].startswith("duplicate: id 1 seen 2 times") for f in ph)
    assert all(np.linalg.norm(f.p_ned_m[:2] - p[:2]) > 1.0 for f in ph)  # they are the phantom
    # with no other marker in view, neither copy is trusted
    fm2 = FixMaker(rig, FixSettings.defaults())
    only1 = {cam: [o for o in obs[cam] if o.marker_id == 1] for cam in obs}
    out = fm2.frame_fixes(only1["left"], only1["right"], 0.0, 0.0)
    assert len(out) == 4 and all("no other marker in view" in f.extra["check_failed"] for f in out)


def test_two_duplicated_ids_are_resolved_together(thesis_dict):
    """Markers 1, 2, 3 on the quay (east -0.4, 0.4, 1.2), a phantom copy of 1 below marker
    2 (0.8 m from it, as the real 1 is) and one of 3 far to the east. Marker 2, the only one
    seen once, cannot tell the copies of 1 apart; together with the real 3 only the real 1
    fits the map (1.6 m to 3; the phantom is 1.13 m from it), so both ids keep their real
    copy. One id at a time (before), both copies of 1 were dropped."""
    rig = _rig(thesis_dict, [{"id": 3, "size_m": 0.2628, "center_ned_m": [0.0, 1.2, -1.0],
                              "facing_deg": 180.0}])
    ph1 = rig.markers[1].corners_ned_m + [0.0, 0.8, -0.8]
    ph3 = rig.markers[3].corners_ned_m + [0.0, 2.3, 0.0]
    c2 = rig.markers[2].center_ned_m
    assert abs(np.linalg.norm(ph1.mean(axis=0) - c2) - np.linalg.norm(rig.markers[1].center_ned_m - c2)) < 1e-9
    p, rpy = np.array([-6.0, 0.4, 0.0]), np.array([0.0, 0.0, 0.02])
    rng = np.random.default_rng(5)
    obs = _observe(rig, p, rpy, rng)
    phantom = _observe(rig, p, rpy, rng, corners_of={1: ph1, 3: ph3})
    for cam in ("left", "right"):
        obs[cam] = [replace(o, duplicate=o.marker_id in (1, 3)) for o in obs[cam]]
        obs[cam] += [replace(o, duplicate=True) for o in phantom[cam] if o.marker_id in (1, 3)]
    fm = FixMaker(rig, FixSettings.defaults())
    fixes = fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0)
    assert fm.stats.duplicates_resolved == 4 and fm.stats.duplicates_dropped == 4
    for mid in (1, 3):
        used = [f for f in fixes if f.marker_id == mid and "check_failed" not in f.extra]
        assert sorted(f.method for f in used) == ["mono_left", "mono_right", "stereo"]
        assert all(np.linalg.norm(f.p_ned_m[:2] - p[:2]) < 0.2 for f in used)
        dropped = [f for f in fixes if f.marker_id == mid and "check_failed" in f.extra]
        assert len(dropped) == 2 and all(f.extra["check_failed"].startswith("duplicate") for f in dropped)
    (multi,) = [f for f in fixes if f.method == "multi"]
    assert multi.marker_id == (1, 2, 3) and np.linalg.norm(multi.p_ned_m[:2] - p[:2]) < 0.1


def test_kept_copy_of_a_duplicated_id_has_its_edge_noise_smoothed(thesis_dict):
    """The copy kept as the real marker has its edge noise smoothed on its track like any
    marker's: a frame whose real copy of 1 shows a tenth of its usual edge scatter gives the
    same stereo covariance with a phantom in view as without. Unsmoothed (before), the kept
    copy's fixes were overconfident (held-out rehearsal, decoys, aided: NEES 6.4 -> 2.3).
    The phantom stands 4 m west of marker 1."""
    rig = _rig(thesis_dict, [{"id": 3, "size_m": 0.2628, "center_ned_m": [0.0, 1.2, -1.0],
                              "facing_deg": 180.0}])
    p, rpy = np.array([-6.0, 0.4, 0.0]), np.array([0.0, 0.0, 0.02])
    history = [_observe(rig, p, rpy, np.random.default_rng(k)) for k in range(3)]
    obs = _observe(rig, p, rpy, np.random.default_rng(9))
    phantom = _observe(rig, p, rpy, np.random.default_rng(10),
                       corners_of={1: rig.markers[1].corners_ned_m + [0.0, -4.0, 0.0]})
    stereo_cov = []
    for with_phantom in (False, True):
        fm = FixMaker(rig, FixSettings.defaults(edge_noise_smoothing=0.3))  # the config's default
        for k, h in enumerate(history):  # an edge scatter of 1 px (above the sigma floor)
            fm.frame_fixes([replace(o, t_s=0.2 * k, edge_noise_px=1.0) for o in h["left"]],
                           [replace(o, t_s=0.2 * k, edge_noise_px=1.0) for o in h["right"]],
                           0.2 * k, 0.2 * k)
        cur = {}
        for cam in ("left", "right"):
            cur[cam] = [replace(o, t_s=0.6, duplicate=with_phantom and o.marker_id == 1,
                                edge_noise_px=0.1 if o.marker_id == 1 else 1.0) for o in obs[cam]]
            if with_phantom:
                cur[cam] += [replace(o, t_s=0.6, duplicate=True, edge_noise_px=1.0)
                             for o in phantom[cam] if o.marker_id == 1]
        fixes = fm.frame_fixes(cur["left"], cur["right"], 0.6, 0.6)
        (st,) = [f for f in fixes if f.method == "stereo" and f.marker_id == 1]
        assert "check_failed" not in st.extra
        stereo_cov.append(st.cov_body_m2)
    np.testing.assert_allclose(stereo_cov[1], stereo_cov[0], rtol=1e-12)


def test_frame_clock_flags_jumps_not_drops_or_swaps():
    from vispos.fixes.checks import FrameClock

    clock = FrameClock(0.5)
    period = 0.2
    ok = [clock.check(i, 100.0 + i * period + 0.001 * (-1) ** i) for i in range(6)]
    assert ok == [None] * 6
    assert clock.check(9, 100.0 + 9 * period) is None  # frames 6-8 dropped: same clock
    assert clock.check(8, 100.0 + 8 * period) is None  # delivered late (swapped)
    why = clock.check(10, 100.0 + 10 * period + 0.4)  # a clock glitch of +0.4 s
    assert why is not None and why.startswith("timestamp jump: t 102.400 s is +400 ms from frame 10")
    assert clock.check(11, 100.0 + 11 * period) is None  # back on the clock
    assert FrameClock(0.0).check(3, 1e9) is None  # check off


def test_frame_clock_learns_a_new_clock_after_consistent_frames():
    from vispos.fixes.checks import FrameClock

    clock = FrameClock(0.5, settle=3)
    for i in range(6):
        assert clock.check(i, 10.0 + 0.1 * i) is None
    assert clock.expected_s(7) == pytest.approx(10.7)
    # the counter restarts at 0 after a reconnect: two frames look like jumps, the third
    # agreeing with them is a new clock
    assert clock.check(0, 20.0) is not None
    assert clock.check(1, 20.1) is not None
    assert clock.check(2, 20.2) is None
    assert clock.expected_s(3) == pytest.approx(20.3)


def test_pipeline_restamps_a_clock_glitch_from_the_frame_counter(tmp_path):
    from vispos.config import load_config
    from vispos.pipeline import Pipeline

    cfg = load_config(builtin_config_path("thesis"))
    w, h = cfg.cameras.left.size_px
    img = np.zeros((h, w), np.uint8)
    frames = [StereoFrame(i, 100.0 + 0.2 * i, img, 100.0 + 0.2 * i, img) for i in range(6)]
    frames.append(StereoFrame(6, 100.0 + 1.2 + 0.4, img, 100.0 + 1.2 + 0.4, img))  # +0.4 s glitch
    frames.append(StereoFrame(7, 100.0 + 1.4, img, 100.0 + 1.4, img))
    res = Pipeline(cfg, tmp_path).run(frames)
    assert res.bad_frames == 0 and res.restamped == 1
    assert any("frame 6: timestamp jump: t 101.600 s is +400 ms" in e and "re-stamped 101.200 s" in e
               for e in res.events)
    cfg_skip = cfg.model_copy(update={"checks": cfg.checks.model_copy(update={"stamp_repair": False})})
    res = Pipeline(cfg_skip, tmp_path / "skip").run(frames)
    assert res.bad_frames == 1 and res.bad_frame_reasons == {"timestamp jump": 1}


def test_multi_pose_that_disagrees_with_the_autopilot_never_starts_the_filter():
    """A blurred first frame gives a multi pose 12 degrees off in pitch with a small claimed
    sigma: the autopilot's roll/pitch refuse it; a consistent one is taken."""
    from vispos.records import AttitudeSample

    markers = {1: np.array([0.0, -0.4, -1.0]), 2: np.array([0.0, 0.4, -1.0])}
    C = np.diag([0.02 ** 2] * 3 + [0.003 ** 2] * 3)

    def multi(t, rpy):
        return Fix(t, (1, 2), "multi", None, None, np.array([-6.0, 0.0, 0.0]), C[:3, :3], rpy[2],
                   float(C[5, 5]), 6.0, 0.2, rpy_rad=np.array(rpy, float), cov_pose=C,
                   extra={"cameras": ["left", "right"]})

    filt = NavFilter(markers, FilterConfig())
    filt.process_attitude(AttitudeSample(0.0, -0.05, -0.035, 0.03, 0.0, 0.0, 0.0))
    gates, est = filt.process_frame(0.01, [multi(0.01, [-0.05, -0.25, 0.0])])
    assert est is None and gates[0].reason == "waiting for initialisation"
    gates, est = filt.process_frame(0.2, [multi(0.2, [-0.05, -0.036, 0.01])])
    assert est is not None and gates[0].accepted


def test_rejection_summary_counts_what_was_kept_out():
    from vispos.offline.metrics import rejection_summary
    from vispos.records import GateRecord

    def g(acc, reason):
        return GateRecord(0.0, 1, "stereo", acc, None, None, reason)

    gates = [g(True, "fused"), g(False, "redundant: ..."), g(False, "waiting for initialisation"),
             g(False, "NIS 41.2 > gate 21.1"), g(False, "NIS 30.0 > gate 21.1"),
             g(False, "check size: marker measures 0.18 m"), g(False, "too_late: t 1.0")]
    assert rejection_summary(gates) == [("NIS gate", 2), ("check size", 1), ("too_late", 1)]


def test_check_finite_symmetry_and_definiteness():
    from vispos.validity import check_finite

    def fix(cov):
        return Fix(t_s=0.0, marker_id=1, method="stereo", p_marker_body_m=np.zeros(3),
                   cov_body_m2=cov, p_ned_m=None, cov_ned_m2=None, yaw_rad=0.0, yaw_var_rad2=0.1,
                   range_m=5.0, reproj_px=0.1)

    good = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.1], [0.0, 0.1, 3.0]])
    assert check_finite(fix(good)) is None
    assert check_finite(fix(good + np.diag([0.0, 0.0, 1e-9]))) is None
    lopsided = good.copy()
    lopsided[0, 1] *= 1.0 + 1e-5  # beyond the 1e-6 relative tolerance
    assert check_finite(fix(lopsided)) == "finite: cov_body_m2 not a symmetric matrix"
    assert check_finite(fix(np.diag([1.0, 0.0, 1.0]))) == "finite: cov_body_m2 not positive definite"
    assert check_finite(fix(np.diag([1.0, -1e-12, 1.0]))) == "finite: cov_body_m2 not positive definite"
    assert check_finite(fix(np.ones((3, 2)))) == "finite: cov_body_m2 not a symmetric matrix"
    nan = good.copy()
    nan[2, 2] = np.nan
    assert check_finite(fix(nan)) == "finite: non-finite cov_body_m2"


def test_small_covariance_definiteness_agrees_with_numpy_cholesky():
    """The 3x3 path of check_finite (Python floats) against np.linalg.cholesky on positive
    definite, nearly singular, indefinite and lopsided (upper triangle ignored) matrices of
    1, 2 and 3 rows (exactly singular ones are decided by rounding, in both)."""
    from vispos.validity import _cholesky_exists

    rng = np.random.default_rng(12)
    n_pd = n_not = 0
    for _ in range(3000):
        n = int(rng.integers(1, 4))
        A = rng.normal(size=(n, n))
        w = rng.choice([1.0, 1e-4, -1e-4, -1.0], size=n)
        C = A @ np.diag(w) @ A.T
        C[np.triu_indices(n, 1)] += rng.normal(0.0, 0.1, size=n * (n - 1) // 2)
        try:
            np.linalg.cholesky(C)
            ref = True
        except np.linalg.LinAlgError:
            ref = False
        assert _cholesky_exists(C.tolist()) == ref, C
        n_pd += ref
        n_not += not ref
    assert n_pd > 300 and n_not > 300


def test_default_mono_gate_is_tighter_than_the_stereo_gate():
    """A mono fix rests on one camera's four corners (motion blur in a hard turn passed the
    0.9999 gate): by default it is gated at 0.999, the other fixes at 0.9999."""
    cfg = FilterConfig()
    assert cfg.gate_probability_by_method == {"mono": 0.999}
    filt = NavFilter({1: np.zeros(3)}, cfg)
    assert filt._gate_probability("mono_left") == filt._gate_probability("mono_right") == 0.999
    assert filt._gate_probability("stereo") == filt._gate_probability("multi") == 0.9999
    assert chi2_threshold(3, 0.999) < 17.0 < chi2_threshold(3, 0.9999)


def test_check_shape_names_what_a_fix_lacks():
    from vispos.validity import check_shape

    C = np.eye(3) * 1e-4
    mono = Fix(1.0, 3, "mono_left", np.array([5.0, 0.0, 0.0]), C, None, None, None, None, 5.0, 0.2)
    assert check_shape(mono) is None
    assert check_shape(replace(mono, marker_id=(3, 4))) == \
        "shape: a mono_left fix names (3, 4), not one marker id"
    assert check_shape(replace(mono, p_ned_m=np.zeros(3))) == \
        "shape: p_ned_m and cov_ned_m2 come together"
    assert check_shape(replace(mono, yaw_rad=0.1)) == "shape: yaw_rad and yaw_var_rad2 come together"
    assert check_shape(replace(mono, cov_body_m2=None)) == "shape: mono_left fix without cov_body_m2"
    assert check_shape(replace(mono, p_marker_body_m=np.zeros(2))) == \
        "shape: p_marker_body_m has shape (2,), want (3,)"
    multi = Fix(1.0, (3, 4), "multi", None, None, np.zeros(3), C, 0.0, 1e-4, 5.0, 0.2,
                rpy_rad=np.zeros(3), cov_pose=np.eye(6) * 1e-4)
    assert check_shape(multi) is None
    assert check_shape(replace(multi, marker_id=(3,))) == \
        "shape: a multi fix names (3,), not two or more marker ids"
    assert check_shape(replace(multi, cov_pose=np.eye(3))) == \
        "shape: cov_pose has shape (3, 3), want (6, 6)"


def test_the_tables_range_is_from_the_left_camera_to_the_nearest_marker():
    """Thesis rig (markers at east -0.4 and +0.4 m, down -1.0 m; left camera 0.2 m ahead,
    0.31 m to port, 0.6 m up of the body origin): body 10 m south of the wall at east 0, bow
    north, then turned to face east. The numbers are worked by hand."""
    from vispos.config import load_config
    from vispos.offline.metrics import camera_range_m, nearest_marker_ned_m

    rig = Rig.from_config(load_config(builtin_config_path("thesis")))
    p = np.array([-10.0, 0.0, 0.0])
    cam, centre = nearest_marker_ned_m(rig, p, ned_from_body_rpy(0.0, 0.0, 0.0))
    assert cam == pytest.approx([-9.8, -0.31, -0.6])
    assert centre == pytest.approx([0.0, -0.4, -1.0])  # the port marker is nearer
    assert camera_range_m(rig, p, ned_from_body_rpy(0.0, 0.0, 0.0)) == pytest.approx(
        np.sqrt(9.8 ** 2 + 0.09 ** 2 + 0.4 ** 2))
    # facing east the camera is 0.2 m east and 0.31 m north of the body: the east marker
    cam, centre = nearest_marker_ned_m(rig, p, ned_from_body_rpy(0.0, 0.0, np.pi / 2))
    assert cam == pytest.approx([-9.69, 0.2, -0.6])
    assert centre == pytest.approx([0.0, 0.4, -1.0])
