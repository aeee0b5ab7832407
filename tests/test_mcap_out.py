"""``--mcap FILE`` (vispos/io/mcap_out.py), read back with the MCAP reference reader and its
protobuf decoder (tests/mcapread.py), never with the writer: channels, schemas, counts per
frame, the pose and covariance against the run's filtered.jsonl, the overlay's pixels
against an independent ArUco detection in the written JPEG, the rejected colour."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pymap3d
import pytest
from mcapread import FOXGLOVE_TOPICS, assert_pose_is, read_mcap
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from vispos.cli import main
from vispos.config import config_with_overrides, load_config
from vispos.errors import ConfigError
from vispos.io.mcap_out import COLOURS, McapRecorder
from vispos.io.view import Verdict, ellipse_ne_m, marker_views
from vispos.records import Fix, GateRecord, NavEstimate, StereoFrame

TOPICS = FOXGLOVE_TOPICS


@pytest.fixture(scope="module")
def quay_run(tmp_path_factory, sample_quay):
    """`vispos run` on the sample quay recording (24 frame pairs) with --mcap, and a replay
    of its fixes log with --mcap."""
    out = tmp_path_factory.mktemp("quay")
    cfg = str(sample_quay.parents[1] / "config" / "sample_quay.yaml")
    assert main(["run", "--recording", str(sample_quay), "--config", cfg, "--out", str(out),
                 "--no-mavlink", "--quiet", "--mcap", str(out / "run.mcap")]) == 0
    assert main(["replay", str(out / "fixes.jsonl"), "--config", cfg, "--out",
                 str(out / "replayed.jsonl"), "--quiet", "--mcap", str(out / "replay.mcap")]) == 0
    lines = [json.loads(x) for x in (out / "filtered.jsonl").read_text().splitlines()]
    frames = [json.loads(x)["frame"] for x in (out / "fixes.jsonl").read_text().splitlines()
              if x.startswith('{"frame"')]
    return {"out": out, "mcap": read_mcap(out / "run.mcap"), "replay": read_mcap(out / "replay.mcap"),
            "estimates": [d for d in lines if "gate" not in d],
            "gates": [d["gate"] for d in lines if "gate" in d], "frames": frames,
            "cfg": load_config(cfg)}


def test_channels_and_schemas_are_the_documented_ones(quay_run):
    m = quay_run["mcap"]
    assert m.schemas == TOPICS
    assert {t for t, e in m.encodings.items() if e == "json"} == {
        "/vispos/gates", "/vispos/filtered", "/vispos/status"}
    assert {e for t, e in m.encodings.items() if not t.startswith("/vispos/")} == {"protobuf"}


def test_messages_per_frame(quay_run):
    """Per processed frame one /tf, /scene and /vispos/status; per filter output one /pose,
    /location and /vispos/filtered; per gate record one /vispos/gates; images (and their
    overlays) on every 5th frame from the first (outputs.mcap.images.every_n_frames)."""
    m, frames = quay_run["mcap"], quay_run["frames"]
    n = len(frames)
    assert n == 24
    frame_ns = [round(f["t_s"] * 1e9) for f in frames]
    for topic in ("/tf", "/scene", "/vispos/status"):
        assert m.times(topic) == frame_ns, topic
    for topic in ("/pose", "/location", "/vispos/filtered"):
        assert m.times(topic) == [round(e["t_s"] * 1e9) for e in quay_run["estimates"]], topic
    assert m.counts["/vispos/gates"] == len(quay_run["gates"]) == 240
    for cam in ("left", "right"):
        for kind in ("image", "annotations"):
            assert m.times(f"/camera/{cam}/{kind}") == frame_ns[::5]
    status = m.on("/vispos/status")
    assert [s["fixes"] for s in status] == [f["fixes"] for f in frames]
    assert sum(s["fused"] for s in status) == sum(g["accepted"] for g in quay_run["gates"])


def test_pose_and_covariance_equal_the_filtered_log(quay_run):
    m, est = quay_run["mcap"], quay_run["estimates"]
    assert m.on("/vispos/filtered") == est  # the filtered.jsonl lines, value for value
    datum = quay_run["cfg"].datum
    for e, pose, loc in zip(est, m.on("/pose"), m.on("/location"), strict=True):
        assert_pose_is(pose, e)
        lat, lon, alt = pymap3d.ned2geodetic(*e["p_ned_m"], datum.lat_deg, datum.lon_deg, datum.alt_m)
        assert (loc.latitude, loc.longitude, loc.altitude) == pytest.approx((lat, lon, alt), abs=1e-9)
        # ENU, row-major: east-east is our east-east, east-north our east-north, up = -down
        c = np.asarray(e["cov_ned_m2"])
        enu = [[c[1, 1], c[1, 0], -c[1, 2]], [c[0, 1], c[0, 0], -c[0, 2]],
               [-c[2, 1], -c[2, 0], c[2, 2]]]
        assert np.allclose(np.reshape(loc.position_covariance, (3, 3)), enu, rtol=0, atol=0)
        assert loc.position_covariance_type == 3  # KNOWN


def test_the_rig_transforms(quay_run):
    cfg = quay_run["cfg"]
    tf = quay_run["mcap"].on("/tf")
    first = {(t.parent_frame_id, t.child_frame_id): t for t in tf[0].transforms}
    assert set(first) == {("map", "dock"), ("dock", "body"), ("body", "camera_left"),
                          ("body", "camera_right")}
    cam = first[("body", "camera_left")]
    assert [cam.translation.x, cam.translation.y, cam.translation.z] == cfg.mount.left_cam_in_body_m
    r = cam.rotation
    assert np.allclose(Rotation.from_quat([r.x, r.y, r.z, r.w]).as_matrix(),
                       cfg.mount.R_body_from_left_cam, atol=1e-12)
    r = first[("map", "dock")].rotation  # ENU <- NED: east = y_dock, north = x_dock, up = -z_dock
    assert np.allclose(Rotation.from_quat([r.x, r.y, r.z, r.w]).apply([1.0, 2.0, 3.0]), [2, 1, -3])


def test_overlay_outlines_lie_on_the_markers_in_the_written_image(quay_run):
    """Detect the markers in the written (shrunk) JPEG with OpenCV's own ArUco detector and
    find each one's corners under its outline: (OpenCV pixel + 0.5) in image-corner
    coordinates of the 640 x 512 JPEG (docs/foxglove.md)."""
    m = quay_run["mcap"]
    images, overlays = m.on("/camera/left/image"), m.on("/camera/left/annotations")
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX  # the markers are ~12 px
    params.cornerRefinementWinSize = 2
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    errors = []
    for img_msg, ann in zip(images, overlays, strict=True):
        assert img_msg.format == "jpeg" and img_msg.frame_id == "camera_left"
        img = cv2.imdecode(np.frombuffer(img_msg.data, np.uint8), cv2.IMREAD_GRAYSCALE)
        assert img.shape == (512, 640)  # outputs.mcap.images.max_side_px 640 of 1280 x 1024
        corners, ids, _ = det.detectMarkers(img)
        found = {int(i): c.reshape(4, 2) + 0.5 for i, c in zip(ids.ravel(), corners, strict=True)}
        outlines = {int(t.text.split()[0]): np.array([[p.x, p.y] for p in a.points])
                    for a, t in zip(ann.points, ann.texts, strict=False)}
        for mid, c in found.items():
            assert mid in outlines, (mid, list(outlines))
            errors.append(outlines[mid] - c)
        fused = [a for a in ann.points if a.outline_color.g > 0.8 and a.outline_color.r < 0.5]
        assert len(fused) == len(ann.points) == 3  # the sample's three stereo fixes, all fused
    errors = np.concatenate(errors)
    assert len(errors) >= 40  # 11 of the 15 outlines found again by OpenCV at 12 px
    # each corner within the detector's noise on a 12 px marker; on average within a tenth
    # of a pixel (a missed half-pixel shift would be 0.25 here, a wrong scale far more)
    assert np.abs(errors).max() < 1.5
    assert np.abs(errors.mean(axis=0)).max() < 0.1, errors.mean(axis=0)


def _fix(mid, method, corners, t=10.0, **extra):
    return Fix(t_s=t, marker_id=mid, method=method, p_marker_body_m=np.array([5.0, 0.0, 0.0]),
               cov_body_m2=np.eye(3) * 1e-4, p_ned_m=np.array([-5.0, float(mid), 0.0]),
               cov_ned_m2=np.eye(3) * 1e-4, yaw_rad=0.0, yaw_var_rad2=1e-4, range_m=5.0,
               reproj_px=0.1, frame_index=0, extra={corners: [[100.0 + 200 * mid, 100.0],
                                                             [200.0 + 200 * mid, 100.0],
                                                             [200.0 + 200 * mid, 180.0],
                                                             [100.0 + 200 * mid, 180.0]], **extra})


def test_rejected_fixes_are_drawn_in_another_colour_with_the_check_name(tmp_path, sample_quay):
    cfg = load_config(sample_quay.parents[1] / "config" / "sample_quay.yaml")
    cfg = config_with_overrides(cfg, {"outputs.mcap.images.every_n_frames": 1})
    fixes = [_fix(3, "mono_left", "corners_px", camera="left", check_failed="size: side 0.31 m"),
             _fix(4, "stereo", "corners_left_px"),
             _fix(5, "mono_left", "corners_px", camera="left")]
    gates = [GateRecord(10.0, 3, "mono_left", False, None, None, "check size: side 0.31 m"),
             GateRecord(10.0, 4, "stereo", True, 1.2, 21.0, "fused"),
             GateRecord(10.0, 5, "mono_left", False, 0.4, 16.0,
                        "redundant: its corners are in a fused fix of this frame")]
    est = NavEstimate(10.0, np.array([-5.0, 0.0, 0.0]), np.zeros(3), 0.0, 0.0, 0.1,
                      np.diag([4e-4, 1e-4, 1e-4]), 1e-4, np.eye(6) * 1e-4, "ok", 0)
    img = np.full((1024, 1280), 128, np.uint8)
    rec = McapRecorder(tmp_path / "x.mcap", cfg)
    rec.record(10.0, fixes, gates, est, frame=StereoFrame(0, 10.0, img, 10.0, img), index=0)
    rec.close()
    m = read_mcap(tmp_path / "x.mcap")
    (ann,) = m.on("/camera/left/annotations")
    by_id = {int(t.text.split()[0]): (a, t) for a, t in zip(ann.points, ann.texts, strict=False)}
    colour = {i: (a.outline_color.r, a.outline_color.g, a.outline_color.b, a.outline_color.a)
              for i, (a, _) in by_id.items()}
    assert colour[3] == pytest.approx(COLOURS[Verdict.REJECTED])
    assert colour[4] == pytest.approx(COLOURS[Verdict.FUSED])
    assert colour[5] == pytest.approx(COLOURS[Verdict.SEEN])
    assert len({colour[3], colour[4], colour[5]}) == 3
    assert by_id[3][1].text == "3 mono_left: check size"
    assert by_id[4][1].text == "4 stereo"
    # full-size corner (700, 100) -> (700.5, 100.5) x 0.5
    assert [(p.x, p.y) for p in by_id[3][0].points][0] == (350.25, 50.25)
    (right,) = m.on("/camera/right/annotations")
    assert [t.text for t in right.texts] == ["right: ok (reset 0)"]  # no corners for it
    (scene,) = m.on("/scene")
    fused = next(e for e in scene.entities if e.id == "fused_fixes")
    assert [(s.pose.position.x, s.pose.position.y) for s in fused.spheres] == [(-5.0, 4.0)]


def test_marker_views_without_a_filter_use_the_fix_check():
    """Vision only (no gate records): a fix that failed a check is still drawn rejected."""
    views = marker_views([_fix(3, "mono_left", "corners_px", check_failed="map: 0.9 m off")],
                         [], "left")
    assert [(v.marker_id, v.verdict, v.label) for v in views] == [
        (3, Verdict.REJECTED, "3 mono_left: check map")]


def test_the_ellipse_is_the_95_percent_contour():
    C = np.array([[0.04, 0.012], [0.012, 0.01]])
    pts = ellipse_ne_m(C)
    d2 = np.einsum("ij,jk,ik->i", pts, np.linalg.inv(C), pts)
    assert np.allclose(d2, chi2.ppf(0.95, 2), rtol=1e-12)


def test_replay_writes_the_same_pose_channels_without_images(quay_run):
    run, rep = quay_run["mcap"], quay_run["replay"]
    # the log has no images: their channels get no message, so the file does not list them
    assert rep.schemas == {t: s for t, s in TOPICS.items() if not t.startswith("/camera/")}
    for topic in ("/vispos/filtered", "/vispos/gates", "/vispos/status", "/tf"):
        assert rep.times(topic) == run.times(topic), topic
    assert rep.on("/vispos/filtered") == run.on("/vispos/filtered")
    assert rep.on("/vispos/gates") == run.on("/vispos/gates")


@pytest.mark.parametrize("key, value, says", [
    ("outputs.mcap.images.every_n_frames", 0, "outputs.mcap.images.every_n_frames: Input should be greater than or equal to 1"),
    ("outputs.mcap.compression", "gzip", "outputs.mcap.compression: Input should be 'zstd', 'lz4' or 'none'"),
    ("outputs.mcap.images.size", 3, "outputs.mcap.images.size: unknown key"),
])
def test_a_bad_option_names_the_key_and_what_is_allowed(sample_quay, key, value, says):
    cfg = load_config(sample_quay.parents[1] / "config" / "sample_quay.yaml")
    with pytest.raises(ConfigError, match=".*") as exc:
        config_with_overrides(cfg, {key: value})
    assert says in str(exc.value)


def test_an_unwritable_mcap_path_is_one_error_line(tmp_path, sample_quay, capsys):
    (tmp_path / "dir.mcap").mkdir()
    assert main(["run", "--recording", str(sample_quay), "--out", str(tmp_path / "o"),
                 "--no-mavlink", "--quiet", "--mcap", str(tmp_path / "dir.mcap")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vispos: error: --mcap ") and "cannot write" in err


def test_the_layout_shows_only_topics_the_file_has(quay_run):
    """docs/foxglove_layout.json: every topic a panel names is one the MCAP writes."""
    from pathlib import Path

    layout = json.loads((Path(__file__).resolve().parents[1] / "docs" /
                         "foxglove_layout.json").read_text())
    named = set()

    def walk(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k in ("imageTopic", "topicPath", "followTopic") and isinstance(v, str):
                    named.add(v)
                elif k in ("annotations", "topics") and isinstance(v, dict):
                    named.update(v)
                elif k == "value" and isinstance(v, str):
                    named.add(v.split(".")[0])
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(layout["configById"])
    assert named and named <= set(quay_run["mcap"].schemas), named - set(quay_run["mcap"].schemas)
    panels = set(layout["configById"])

    def leaves(node):
        return {node} if isinstance(node, str) else leaves(node["first"]) | leaves(node["second"])

    assert leaves(layout["layout"]) == panels
