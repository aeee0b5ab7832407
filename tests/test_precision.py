"""The precision check (checks.max_range_sigma_m) and the learned detector's corner-noise
calibration that it relies on: an imprecise per-marker fix is kept out with a record naming
the check, a precise one passes, the key validates, and the learned fixes' own range sigma
is honest (real error / predicted sigma near 1) on a short render at 13 m by day and at
dusk with glare."""

from __future__ import annotations

import copy
import dataclasses

import cv2
import numpy as np
import pytest
import yaml

from vispos.config import FilterConfig, builtin_config_path, config_from_dict, load_config
from vispos.errors import ConfigError
from vispos.filters.ekf import NavFilter
from vispos.fixes.checks import CheckSettings, check_precision, range_sigma_m
from vispos.fixes.maker import FixMaker, FixSettings
from vispos.geometry import Rig, ned_from_body_rpy
from vispos.records import Fix, MarkerObservation


def _fix(p_body_m, cov_body_m2, method="mono_left") -> Fix:
    p = np.asarray(p_body_m, float)
    return Fix(0.0, 1, method, p, np.asarray(cov_body_m2, float), None, None, None, None,
               float(np.linalg.norm(p)), 0.1)


def test_precision_check_limits_the_sigma_along_the_line_of_sight_only():
    # marker 10 m straight ahead (body x): the x variance is the range variance
    imprecise = _fix([10.0, 0.0, 0.0], np.diag([0.30 ** 2, 0.05 ** 2, 0.05 ** 2]))
    assert range_sigma_m(imprecise) == pytest.approx(0.30)
    assert check_precision(imprecise, 0.25) == "precision: range 1-sigma 0.30 m > 0.25 m at 10.0 m"
    # poor across the line of sight, precise along it: passes
    precise = _fix([10.0, 0.0, 0.0], np.diag([0.20 ** 2, 0.5 ** 2, 0.5 ** 2]))
    assert check_precision(precise, 0.25) is None
    # an oblique line of sight u = (0.6, 0.8, 0): sigma^2 = 0.3^2 + 0.01^2 along u
    u = np.array([0.6, 0.8, 0.0])
    oblique = _fix([3.0, 4.0, 0.0], 0.3 ** 2 * np.outer(u, u) + 0.01 ** 2 * np.eye(3))
    assert range_sigma_m(oblique) == pytest.approx(np.hypot(0.3, 0.01))
    assert check_precision(oblique, 0.30) is not None and check_precision(oblique, 0.31) is None
    # 0 = off; a multi fix has no line of sight
    assert check_precision(imprecise, 0.0) is None
    multi = Fix(0.0, (1, 2), "multi", None, None, np.zeros(3), np.eye(3), 0.0, 1.0, 10.0, 0.1)
    assert check_precision(multi, 0.01) is None


@pytest.fixture(scope="module")
def thesis_rig():
    return Rig.from_config(load_config(builtin_config_path("thesis")))


def _frame_fixes(rig, fm, range_m: float, seed: int = 1, seen=None) -> list[Fix]:
    """One stereo frame of the thesis rig's two markers from ``range_m`` in front of them,
    exact corners plus 0.05 px noise (the FixMaker assumes 0.3 px: fixed corner noise);
    ``seen``: {camera: marker ids it sees} (default: both markers in both cameras)."""
    g = np.random.default_rng(seed)
    p = np.array([-range_m, 0.1, 0.0])
    R = ned_from_body_rpy(0.0, 0.0, 0.02)
    obs = {cam.name: [MarkerObservation(0.0, cam.name, mid, cam.project_body(
        (m.corners_ned_m - p) @ R) + g.normal(0, 0.05, (4, 2))) for mid, m in rig.markers.items()
        if seen is None or mid in seen.get(cam.name, ())]
           for cam in rig.cameras}
    return fm.frame_fixes(obs["left"], obs["right"], 0.0, 0.0)


def test_fixmaker_keeps_imprecise_far_monos_out_and_the_filter_records_the_check(thesis_rig):
    """A far frame whose fixes are all imprecise monos (the right camera sees nothing): each
    fails the precision check, and the filter refuses them naming it. With both cameras the
    far monos have precise stereo fixes of the other marker beside them: they are flagged
    ``imprecise``, not failed (FixMaker._precision_companion), and the filter takes none
    of them (their corners are in the stereo fixes: redundant)."""
    fm = FixMaker(thesis_rig, FixSettings.defaults(corner_noise="fixed", corner_sigma_px=0.3),
                  CheckSettings.defaults(max_range_sigma_m=0.25))
    near = _frame_fixes(thesis_rig, fm, 6.0)
    ids = set(thesis_rig.markers)
    alone = _frame_fixes(thesis_rig, fm, 16.0, seen={"left": ids})
    # near: every fix precise (mono range sigma ~0.05 m), none failed
    assert all("check_failed" not in f.extra and "imprecise" not in f.extra for f in near)
    # far, left camera only: the monos (range sigma ~0.39 m, 0.2628 m markers at 16 m with
    # 0.3 px corners) fail, and the multi solve still has their corners (it exists and passes)
    assert {f.method for f in alone} == {"multi", "mono_left"}
    for f in alone:
        if f.method.startswith("mono"):
            assert range_sigma_m(f) > 0.3
            assert f.extra["check_failed"].startswith("precision: range 1-sigma 0.3"), f.extra
        else:
            assert "check_failed" not in f.extra, (f.method, f.extra.get("check_failed"))
    # with the check off the same far monos pass
    off = FixMaker(thesis_rig, FixSettings.defaults(corner_noise="fixed", corner_sigma_px=0.3),
                   CheckSettings.defaults(max_range_sigma_m=0.0))
    assert all("check_failed" not in f.extra
               for f in _frame_fixes(thesis_rig, off, 16.0, seen={"left": ids}))
    # the filter keeps them out with a gate record naming the check
    filt = NavFilter({i: m.center_ned_m for i, m in thesis_rig.markers.items()}, FilterConfig())
    gates, _ = filt.process_frame(0.0, alone)
    monos = [g for g in gates if g.method.startswith("mono")]
    assert len(monos) == 2
    assert all(not g.accepted and g.reason.startswith("check precision: range 1-sigma")
               for g in monos), [g.reason for g in monos]
    # both cameras: the stereo fixes (0.62 m baseline, ~0.12 m) pass, the monos beside them
    # are imprecise, not failed, and redundant in the filter
    far = _frame_fixes(thesis_rig, fm, 16.0)
    assert {f.method for f in far} == {"multi", "stereo", "mono_left", "mono_right"}
    for f in far:
        assert "check_failed" not in f.extra, (f.method, f.extra.get("check_failed"))
        assert f.extra.get("imprecise", "").startswith("precision: range 1-sigma 0.3") \
            == f.method.startswith("mono"), (f.method, f.extra)
    gates, _ = NavFilter({i: m.center_ned_m for i, m in thesis_rig.markers.items()},
                         FilterConfig()).process_frame(0.0, far)
    assert all(not g.reason.startswith("check") for g in gates), [g.reason for g in gates]


def test_an_imprecise_fix_beside_another_markers_precise_one_is_fused_for_its_bearing(thesis_rig):
    """FixMaker._precision_companion: at 16 m the right camera sees marker 1 only. Marker 1's
    stereo fix passes the precision check; marker 2, seen by the left camera alone, has only
    an imprecise mono fix (range sigma > 0.3 m): flagged ``imprecise`` and fused by the
    filter (its gate accepts it), where alone (the test above) it fails the check. Marker 1's
    own monos are flagged too and redundant beside its stereo fix."""
    fm = FixMaker(thesis_rig, FixSettings.defaults(corner_noise="fixed", corner_sigma_px=0.3),
                  CheckSettings.defaults(max_range_sigma_m=0.25))
    first, second = sorted(thesis_rig.markers)
    frames = [_frame_fixes(thesis_rig, fm, 16.0 - 0.1 * k, seed=k,
                           seen={"left": {first, second}, "right": {first}}) for k in range(4)]
    f0 = frames[0]
    lone = [f for f in f0 if f.method == "mono_left" and f.marker_id == second]
    assert len(lone) == 1 and range_sigma_m(lone[0]) > 0.3
    assert "check_failed" not in lone[0].extra
    assert lone[0].extra["imprecise"].startswith("precision: range 1-sigma")
    assert any(f.method == "stereo" and f.marker_id == first and "check_failed" not in f.extra
               and "imprecise" not in f.extra for f in f0)
    filt = NavFilter({i: m.center_ned_m for i, m in thesis_rig.markers.items()},
                     FilterConfig(init_max_pos_sigma_m=5.0))
    accepted = []
    for k, fixes in enumerate(frames):
        gates, _ = filt.process_frame(0.2 * k, [dataclasses.replace(f, t_s=0.2 * k) for f in fixes])
        accepted += [g.accepted for g in gates if g.method == "mono_left" and g.marker_id == second]
    assert len(accepted) == 4 and all(accepted[1:]), accepted


@pytest.fixture(scope="module")
def thesis_dict():
    return yaml.safe_load(builtin_config_path("thesis").read_text())


def test_max_range_sigma_key_validates_and_reaches_the_fixmaker(thesis_dict):
    from vispos.pipeline import Pipeline

    cfg = config_from_dict(copy.deepcopy(thesis_dict), "test.yaml")
    assert cfg.checks.max_range_sigma_m == 0.25
    d = copy.deepcopy(thesis_dict)
    d["checks"]["max_range_sigma_m"] = 0.4
    cfg = config_from_dict(d, "test.yaml")
    assert CheckSettings.from_config(cfg).max_range_sigma_m == 0.4
    assert Pipeline(cfg).fixmaker.checks.max_range_sigma_m == 0.4
    for bad, why in ((-0.1, "greater than or equal to 0"), ("far", "valid number")):
        d["checks"]["max_range_sigma_m"] = bad
        with pytest.raises(ConfigError) as exc:
            config_from_dict(d, "test.yaml")
        msg = str(exc.value)
        assert "checks.max_range_sigma_m" in msg and why in msg and "\n" not in msg
    d = copy.deepcopy(thesis_dict)
    d["learned_detector"]["sigma_floor_px"] = -1.0
    with pytest.raises(ConfigError, match="learned_detector.sigma_floor_px"):
        config_from_dict(d, "test.yaml")


# Six 0.2628 m markers on the wall, 13 m away: far enough that plain ArUco misses many at dusk
# and the learned detector's lower-resolution corners decide the range sigma.
_WALL = [(-1.8, -1.0), (-0.6, -1.3), (0.6, -1.0), (1.8, -1.3), (-1.2, -0.5), (1.2, -0.5)]


def _learned_range_z(condition: str, frames: int = 16, seed: int = 5,
                     photometric: bool = False) -> np.ndarray:
    """(error along the line of sight) / (own predicted range 1-sigma) of the mono fixes of
    every marker the learned detector decodes (every proposal) in ``frames`` renders at
    12-14 m, with the thesis config's noise model and learned_detector defaults; the edge
    fit's corners, or with ``photometric`` the photometric fit's (aruco defaults), their
    sigma confirmed by the camera's mono residuals (every render's fits learned first)."""
    from vispos.simulator import scenario_from_dict
    from vispos.simulator.effects import veiling_glare
    from vispos.simulator.render import SceneRenderer
    from vispos.simulator.scenario import PhotometricConfig
    from vispos.vision.detection import MarkerDetector
    from vispos.vision.learned import load_learned

    cv2.setNumThreads(1)
    data = load_config(builtin_config_path("thesis")).model_dump()
    data["markers"] = [{"id": i + 1, "size_m": 0.2628, "center_ned_m": [0.0, e, d],
                        "facing_deg": 180.0} for i, (e, d) in enumerate(_WALL)]
    cfg = config_from_dict(data)
    rig = Rig.from_config(cfg)
    det = MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(),
                         intrinsics={c.name: (c.K, c.D) for c in rig.cameras},
                         photometric_max_side_px=None if photometric else 0.0)
    learned = load_learned(det, cfg)
    assert learned is not None
    fm = FixMaker(rig, FixSettings.from_config(cfg))
    sc = scenario_from_dict({"config": "thesis", "seed": seed, "duration_s": 1.0, "trajectory": {
        "waypoints": [{"t_s": 0.0, "north_m": -5.0, "east_m": 0.0, "yaw_deg": 0.0}]}})
    r = SceneRenderer(sc, cfg)
    dusk = condition == "dusk+glare"
    if dusk:  # bench/learned.py's dusk: dark exposure, more noise and blur, veiling glare
        r.ph = PhotometricConfig(white_dn=55.0, noise_sigma_dn=3.0, shot_noise_dn=0.5,
                                 blur_sigma_px=0.9)
    g = np.random.default_rng([seed, int(dusk)])
    z, seen = [], []
    for k in range(frames):
        p = np.array([-13.0 + g.uniform(-1, 1), g.uniform(-0.3, 0.3), g.uniform(-0.1, 0.1)])
        R = ned_from_body_rpy(g.normal(0, 0.02), g.normal(0, 0.02), g.normal(0, 0.03))
        img = r.render(0, p, R, 1000.0 + k, k)
        if dusk:
            img = veiling_glare(img, g, float(g.uniform(50, 90)))
        seen += [(o, p, R) for o in learned.detect(img, 0.0, "left")]
    if photometric:
        assert sum(o.corner_fit_sigma_px is not None for o, _, _ in seen) >= 0.8 * len(seen)
        for o, _, _ in seen:
            fm.learn_residual_sigma(o, fm.mono_fix(rig.left, o, None).reproj_px)
        seen = [(fm.with_residual_sigma([o])[0], p, R) for o, p, R in seen]
    for o, p, R in seen:
        f = fm.mono_fix(rig.left, o, None)
        assert f is not None
        d = f.p_marker_body_m - (rig.markers[o.marker_id].center_ned_m - p) @ R
        u = f.p_marker_body_m / np.linalg.norm(f.p_marker_body_m)
        z.append(float(u @ d) / range_sigma_m(f))
    return np.array(z)


@pytest.mark.parametrize("condition", ["day", "dusk+glare"])
def test_learned_range_sigma_is_honest_at_13_m(condition):
    """rms(real range error / own range sigma) within [0.75, 1.35] (measured 1.12 by day,
    1.07 at dusk). Without learned_detector.sigma_floor_px (0) the day value is 1.88: the
    corners then claim 1.7x the precision they have, and the precision check would trust
    fixes it should keep out; a sigma overstated 2x (0.55) would keep out good ones."""
    z = _learned_range_z(condition)
    assert len(z) >= 60, "the render must give the learned detector enough markers"
    rms = float(np.sqrt(np.mean(z ** 2)))
    assert 0.75 <= rms <= 1.35, rms


@pytest.mark.parametrize("condition", ["day", "dusk+glare"])
def test_photometric_range_sigma_is_honest_at_13_m(condition):
    """The same renders with the photometric fit on the learned detector's markers (12-16 px
    at 13 m) and its sigma confirmed by the camera's mono residuals: rms(real range error /
    own range sigma) within [0.75, 1.35] as for the edge fit (measured 0.94 by day, 0.98 at
    dusk with the square's scale mode widened by aruco.photometric_scale_factor; 1.10 / 1.11
    with corner_sigma_min_px in its place, 0.61 by day with both, 1.57 by day with neither,
    where the fit claimed 0.02 px)."""
    z = _learned_range_z(condition, photometric=True)
    assert len(z) >= 60
    rms = float(np.sqrt(np.mean(z ** 2)))
    assert 0.75 <= rms <= 1.35, rms
