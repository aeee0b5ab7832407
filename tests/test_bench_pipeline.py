"""bench/pipeline.py --markers: its scenes put the asked number of mapped markers in both
images (the cost-against-markers table means nothing otherwise). No timing asserted."""

from __future__ import annotations

import pytest


def test_wall_markers_are_distinct_grid_points_nearest_first(repo_script):
    b = repo_script("bench/pipeline.py")
    ms = b.wall_markers(30, 0.2628)
    assert [m["id"] for m in ms] == list(range(1, 31))
    assert len({tuple(m["center_ned_m"]) for m in ms}) == 30
    assert [m["center_ned_m"] for m in b.wall_markers(3, 0.2628)] == [m["center_ned_m"] for m in ms[:3]]
    with pytest.raises(ValueError, match="1 <= markers <= 30"):
        b.wall_markers(31, 0.2628)


def test_thirty_marker_scene_shows_all_thirty_in_both_images(tmp_path, repo_script):
    # also the detector on a frame whose edge points overflowed cv2.remap's map (one row of
    # > SHRT_MAX points)
    from vispos.geometry import Rig
    from vispos.simulator.frames import FrameMaker
    from vispos.simulator.source import render_frame
    from vispos.vision.detection import MarkerDetector

    sc, cfg = repo_script("bench/pipeline.py").wall_scene(30, tmp_path)
    assert len(cfg.markers) == 30
    rig = Rig.from_config(cfg)
    det = MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), cfg.aruco.corner_refinement,
                         cfg.aruco.min_marker_px, intrinsics={c.name: (c.K, c.D) for c in rig.cameras})
    f = render_frame(sc, sc.n_frames - 1, FrameMaker(sc))  # the nearest: 4.5 m off the wall
    for img, cam in ((f.left, "left"), (f.right, "right")):
        assert {o.marker_id for o in det.detect(img, f.t_left_s, cam)} == set(range(1, 31)), cam
