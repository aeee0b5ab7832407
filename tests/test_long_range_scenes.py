"""The long-range scenes (issue 24) are what they say, on both rigs: the approach starts
beyond 18 m (20 m at dusk) and ends inside 12 m, with every mapped marker (two on the seed
rig, three on the second) in view of both cameras throughout and 8-14 px on the seed rig at the start. Checked from the scenario's
trajectory and the rig's geometry alone (no rendering)."""

from __future__ import annotations

import numpy as np
import pytest

from vispos.geometry import Rig
from vispos.offline.faults import frame_truths, with_rig
from vispos.simulator import load_scenario
from vispos.simulator.trajectory import Trajectory


@pytest.mark.parametrize("name, start_m", [("long_range", 18.0), ("long_range_dusk", 20.0)])
@pytest.mark.parametrize("rig_name", ["thesis", "rig2"])
def test_a_long_range_scene_starts_far_and_keeps_the_markers_in_view(name, start_m, rig_name):
    sc = with_rig(load_scenario(name), rig_name)
    cfg = sc.load_rig_config()
    rig = Rig.from_config(cfg)
    traj = Trajectory(sc)

    def range_m(t_rel):
        p, R = traj.pose(sc.t0_s + t_rel)
        cam = p + R @ rig.left.t_body_cam_m
        return min(np.linalg.norm(m.center_ned_m - cam) for m in rig.markers.values())

    assert range_m(0.0) > start_m and range_m(sc.duration_s) < 12.0
    views = frame_truths(sc, rig, min_px=4.0)
    assert all(v == set(rig.markers) for ft in views for v in ft.in_view), "a marker leaves the view"
    if rig_name == "thesis":
        side = [cfg.markers[0].size_m * rig.left.K[0, 0] / range_m(t) for t in (0.0, sc.duration_s)]
        assert 8.0 < side[0] < 14.0 and side[1] > 18.0  # small at the start, not at the end


@pytest.fixture(scope="module")
def far_fixes():
    """The long-range scenes rendered on both rigs (seed 2401, learned detector on, as
    bench/long_range.py runs them) and their fixes: {(scene, rig): (run, fixes)}."""
    from vispos.config import config_with_overrides
    from vispos.offline.faults import render_scene, run_pipeline

    out = {}
    for name in ("long_range", "long_range_dusk"):
        for rig_name in ("thesis", "rig2"):
            run = render_scene(with_rig(load_scenario(name).model_copy(update={"seed": 2401}), rig_name))
            cfg = config_with_overrides(run.scenario.load_rig_config(), {"learned_detector.enabled": True},
                                        "test")
            out[(name, rig_name)] = (run, run_pipeline(run, False, cfg).fixes)
            run.frames = []  # the images are not needed again
    return out


@pytest.mark.parametrize("name", ["long_range", "long_range_dusk"])
@pytest.mark.parametrize("rig_name", ["thesis", "rig2"])
def test_a_far_mono_heading_is_as_uncertain_as_it_claims(far_fixes, name, rig_name):
    """Mono fixes beyond 8 m: heading error / claimed sigma has an rms under 1.75 (1 is
    honest). From the curvature of one IPPE solution it was 2.4-2.9 over these scenes
    (15-25 % beyond 3 sigma); spread over the two solutions as they fit
    (solver.ippe_yaw_variance), 0.57-1.49 over 28 runs (2 scenes, 2 rigs, 7 seeds)."""
    from vispos.geometry import wrap_angle
    from vispos.offline.metrics import Truth

    run, fixes = far_fixes[(name, rig_name)]
    truth = Truth(run.truth_rows)
    z = []
    for f in fixes:
        tr = truth.at(f.t_s)
        if (f.method.startswith("mono") and not f.extra.get("check_failed") and f.range_m >= 8.0
                and tr is not None):
            z.append(float(wrap_angle(f.yaw_rad - tr[1][2])) / np.sqrt(f.yaw_var_rad2))
    assert len(z) > 100
    assert np.sqrt(np.mean(np.square(z))) < 1.75
