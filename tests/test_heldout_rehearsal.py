"""Issue 3's held-out kinds of fault on images the project did not render.

The independent renderer's sample (data/vispos_sample_quay) with dropped frames,
right images from an earlier trigger, a phantom copy of a mapped id, an unmapped id and a
mapped id of the wrong size drawn into both images, and the camera turned 20 degrees in the
body (vispos/offline/degrade.py), run through the CLI as the held-out evaluation would
(bench/heldout_rehearsal.py prints the table for every variant).
"""

from __future__ import annotations

import csv

import numpy as np
import pytest
import yaml

from vispos.config import Config, builtin_config_path
from vispos.geometry import Rig, ned_from_body_rpy
from vispos.io.sources import read_truth
from vispos.offline.degrade import (
    SAMPLE_SKEWED,
    TARGETS_CM,
    build_variant,
    read_frames,
    rehearse,
    yaw_mount,
)


@pytest.mark.parametrize("mode", ["unaided", "aided"])
def test_every_held_out_kind_at_once_meets_the_targets(sample_quay, tmp_path, mode):
    """Written (2026-12-14): unaided availability 0.944, medians 0.4 / 1.2 / 3.8 cm, NEES
    0.91; aided 0.944, 0.3 / 0.9 / 2.1 cm, NEES 1.59; no output > 50 cm off. (With more
    frames dropped, gaps of 1.5 s at 2 fps, the aided run once refused the earlier right
    images as out of order, the autopilot's samples having carried the filter past them,
    and a phantom among three mono fixes then put outputs 2 m off at a 1.5 cm sigma: those
    images are fused at their own time now, tests/test_filter.py.)"""
    m = rehearse("all", mode == "aided", tmp_path, sample_quay)
    assert m["frames"] == 18  # 24 less 3 dropped, less the 3 pairs before a skewed right image
    assert m["availability"]["fraction"] >= 0.90
    assert m["outliers_0_5m"]["outside_own_99_9_ellipse"] == 0 and m["outliers_0_5m"]["count"] == 0
    for b, target in zip(("< 4 m", "4-7 m", "7-12 m"), TARGETS_CM[mode], strict=True):
        med = m["filtered_by_range"][b]["horizontal_m"]["median"]
        assert med is not None and 100.0 * med <= target, (b, med)
    nees = m["nees_horizontal"]["mean"]
    assert nees <= 6.0 if mode == "unaided" else 1.0 <= nees <= 6.0  # aided: the issue's [0.5, 3] x 2
    # the phantom and the wrong-size copy were kept out before the filter, as duplicates
    assert m["check_rejections"].get("duplicate", 0) >= 10


@pytest.mark.parametrize("mode", ["unaided", "aided"])
def test_two_frames_dropped_at_a_time_restart_nothing(sample_quay, tmp_path, mode):
    """Two frames dropped three times (1.5 s gaps at 2 fps, longer than 2 x coast_after_s):
    the first fixes after each gap continue the coasted track. Each gap had been a restart
    (reset_counter + 1, an ``init`` output): availability 0.778, reset_counter 3."""
    m = rehearse("dropped2", mode == "aided", tmp_path, sample_quay)
    assert m["frames"] == 18
    assert m["resets"] == 0
    assert m["availability"]["fraction"] >= 0.90
    assert m["outliers_0_5m"]["count"] == 0


def test_yawed_mount_leaves_the_cameras_where_the_images_show_them(sample_quay, tmp_path):
    """yaw_mount turns the camera 20 deg in the body and the body under it: each camera's
    pose in the dock frame (what the images show) is unchanged, to rounding."""
    data = yaml.safe_load(builtin_config_path("sample_quay").read_text())
    rec, _ = build_variant("clean", sample_quay, tmp_path / "rec", data)
    new = yaw_mount(rec, data, 20.0)
    old_rig, new_rig = Rig.from_config(Config.model_validate(data)), Rig.from_config(Config.model_validate(new))
    t_old, t_new = read_truth(sample_quay / "truth.csv"), read_truth(rec / "truth.csv")
    assert np.abs(np.rad2deg(t_new[:, 6] - t_old[:, 6]) + 20.0).max() < 1.0  # the body turned back
    for a, b in zip(t_old, t_new, strict=True):
        Ra, Rb = ned_from_body_rpy(*a[4:7]), ned_from_body_rpy(*b[4:7])
        for ca, cb in zip(old_rig.cameras, new_rig.cameras, strict=True):
            np.testing.assert_allclose(Ra @ ca.R_body_from_cam, Rb @ cb.R_body_from_cam, atol=1e-8)
            np.testing.assert_allclose(a[1:4] + Ra @ ca.t_body_cam_m, b[1:4] + Rb @ cb.t_body_cam_m, atol=1e-8)


def test_skewed_pairs_take_the_previous_right_image(sample_quay, tmp_path):
    data = yaml.safe_load(builtin_config_path("sample_quay").read_text())
    rec, _ = build_variant("skew", sample_quay, tmp_path / "rec", data)
    rows = {int(r["index"]): r for r in read_frames(rec)}
    with (sample_quay / "frames.csv").open() as f:
        orig = {int(r["index"]): r for r in csv.DictReader(f)}
    for k in SAMPLE_SKEWED:
        assert k - 1 not in rows  # no image is seen twice
        assert rows[k]["right"] == orig[k - 1]["right"] and rows[k]["t_right_s"] == orig[k - 1]["t_right_s"]
        assert rows[k]["left"] == orig[k]["left"] and rows[k]["t_left_s"] == orig[k]["t_left_s"]


@pytest.mark.parametrize("style", ["in_matrix", "extra_angles"])
def test_a_yawed_rig_json_is_read_either_way(sample_quay, tmp_path, style):
    """The held-out recordings carry their own rig.json (the sample's data/vispos_sample_quay/README.md: the matrix
    ``R_body_from_left_cam`` and the mount's ``left_cam_rpy_in_body_deg``). A camera yawed 20
    deg may come as the matrix holding the yaw, or as the plain straight-ahead matrix with the
    yaw beside it: both run without --config and meet the unaided targets. (Reading the
    matrix alone, the second put the track metres off.)"""
    import io
    import json
    from contextlib import redirect_stdout

    from vispos.cli import main
    from vispos.cli.metrics import metrics_of
    from vispos.config import load_config
    from vispos.offline.evaluation import read_filtered_log, read_truth_track
    from vispos.offline.replay import read_fix_log
    from vispos.rig_json import CAMERA_AXES_IN_BODY

    rec, data = build_variant("yawed", sample_quay, tmp_path / "rec", yaml.safe_load(
        builtin_config_path("sample_quay").read_text()))
    rig = json.loads((sample_quay / "rig.json").read_text())
    rig["left_cam_in_body_m"] = data["mount"]["left_cam_in_body_m"]
    rig["left_cam_rpy_in_body_deg"] = [0.0, 0.0, 20.0]
    rig["R_body_from_left_cam"] = (data["mount"]["R_body_from_left_cam"] if style == "in_matrix"
                                   else [list(r) for r in CAMERA_AXES_IN_BODY])
    (rec / "rig.json").write_text(json.dumps(rig))
    (rec / "attitude.csv").unlink()
    out = tmp_path / "out"
    with redirect_stdout(io.StringIO()):
        assert main(["run", "--recording", str(rec), "--out", str(out), "--no-mavlink", "--no-nmea",
                     "--quiet"]) == 0
    cfg = load_config(rec / "rig.json")
    assert np.allclose(cfg.mount.R_body_from_left_cam, data["mount"]["R_body_from_left_cam"], atol=1e-9)
    m = metrics_of(Rig.from_config(cfg), read_truth_track(str(rec / "truth.csv"), cfg.datum),
                   read_filtered_log(str(out / "filtered.jsonl")), read_fix_log(str(out / "fixes.jsonl")))
    assert m["availability"]["fraction"] >= 0.90
    for b, target in zip(("< 4 m", "4-7 m", "7-12 m"), TARGETS_CM["unaided"], strict=True):
        med = m["filtered_by_range"][b]["horizontal_m"]["median"]
        assert med is not None and 100.0 * med <= target, (b, med)


def test_a_rig_json_whose_matrix_and_angles_disagree_keeps_the_matrix_and_warns(sample_quay):
    import json

    from vispos.rig_json import config_from_rig_json

    rig = json.loads((sample_quay / "rig.json").read_text())
    rig["R_body_from_left_cam"] = [[0.0, -0.34202014, 0.93969262], [1.0, 0.0, 0.0], [0.0, 0.93969262, 0.34202014]]
    rig["left_cam_rpy_in_body_deg"] = [0.0, 0.0, 20.0]  # the matrix is a 20 deg tilt, not a yaw
    with pytest.warns(UserWarning, match="left_cam_rpy_in_body_deg"):
        cfg = config_from_rig_json(rig)
    assert np.allclose(cfg.mount.R_body_from_left_cam, rig["R_body_from_left_cam"])


@pytest.mark.parametrize("bad", [[0.0, 20.0], "twenty", [0.0, 0.0, "x"]])
def test_a_rig_json_with_malformed_mount_angles_is_one_clear_error(sample_quay, bad):
    import json

    from vispos.errors import ConfigError
    from vispos.rig_json import config_from_rig_json

    rig = json.loads((sample_quay / "rig.json").read_text())
    rig["left_cam_rpy_in_body_deg"] = bad
    with pytest.raises(ConfigError, match=r"rig.json: left_cam_rpy_in_body_deg must be \[roll, pitch, yaw\]"):
        config_from_rig_json(rig)
