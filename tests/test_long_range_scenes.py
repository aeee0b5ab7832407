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
