"""`vispos detect`: OpenCV's own asserted ids and corners on its photos, honest range and
bearing on the independent sample against its ground truth, what a user may hand it
(colour, 16-bit, other dictionary spellings, calibration files) and what it refuses."""

from __future__ import annotations

import csv
import json
import math
import re
import subprocess
import sys

import cv2
import numpy as np
import pytest
import yaml
from test_detection import _expected

from vispos.cli import main
from vispos.config import builtin_config_path

PHOTOS = ["singlemarkersoriginal", "choriginal", "chocclusion_original"]


def _detect_json(capsys, *argv) -> tuple[int, dict]:
    rc = main(["detect", *argv, "--json"])
    out = capsys.readouterr().out
    return rc, json.loads(out)


@pytest.mark.parametrize("spelling", ["DICT_6X6_250", "6x6_250"])
def test_opencv_photos_ids_and_corners_as_opencv_asserts(data_dir, capsys, tmp_path, spelling):
    base = data_dir / "opencv_aruco"
    exp = _expected(base / "EXPECTED_opencv_tests.txt")
    images = [str(base / exp[c]["image"]) for c in PHOTOS]
    assert cv2.imread(images[0], cv2.IMREAD_UNCHANGED).ndim == 3  # colour JPEGs
    rc, doc = _detect_json(capsys, *images, "--dict", spelling, "--out", str(tmp_path))
    assert rc == 0
    assert doc["dictionary"] == "DICT_6X6_250"
    for case, im in zip(PHOTOS, doc["images"], strict=True):
        gold = exp[case]["ids"]
        got = {m["id"]: np.array(m["corners_px"]) for m in im["markers"]}
        assert sorted(got) == sorted(gold), case
        assert all(m["status"] == "used" for m in im["markers"])
        for mid, corners in gold.items():
            assert np.abs(got[mid] - corners).max() <= 1.0, (case, mid)
        # every used marker has the pipeline's refined corners and a corner sigma
        for m in im["markers"]:
            assert np.abs(np.array(m["refined_corners_px"]) - got[m["id"]]).max() < 2.0
            assert 0.03 <= m["corner_sigma_px"] < 1.0
            assert m["range_m"] is None  # no intrinsics given
        assert any("no intrinsics" in n for n in im["notes"])


def test_text_report_and_overlay(data_dir, capsys, tmp_path):
    img = data_dir / "opencv_aruco" / "aruco_detection" / "singlemarkersoriginal.jpg"
    rc = main(["detect", str(img), "--dict", "DICT_6X6_250", "--size-m", "0.1", "--calibration",
               str(data_dir / "opencv_aruco" / "samples" / "tutorial_camera_params.yml"),
               "--out", str(tmp_path / "ov")])
    out = capsys.readouterr().out
    assert rc == 0
    assert "6 marker(s) decoded: 6 used" in out
    for mid in (23, 40, 62, 98, 124, 203):
        assert re.search(rf"^  id {mid}: side [\d.]+ px .*range [\d.]+ \+- [\d.]+ m, bearing ",
                         out, re.M), mid
    ov = cv2.imread(str(tmp_path / "ov" / "singlemarkersoriginal_detect.png"))
    src = cv2.imread(str(img))
    assert ov is not None and ov.shape == src.shape
    # green outlines where the markers are (the tutorial photo has no such saturated green)
    green = (ov[:, :, 1] > 150) & (ov[:, :, 0] < 100) & (ov[:, :, 2] < 100)
    src_green = (src[:, :, 1] > 150) & (src[:, :, 0] < 100) & (src[:, :, 2] < 100)
    assert green.sum() > 500 and src_green.sum() < 50
    # the outline of marker 40 (corners 359 310 .. 362 350) runs through its left side
    assert green[315:345, 355:366].any()


def _rot(r, p, y):
    """Body -> NED, Z-Y-X (the sample README's convention), written out here."""
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


def test_range_and_bearing_are_honest_on_the_independent_sample(sample_quay, capsys):
    """The sample's truth and rig.json give each marker's true range and bearing from the left
    camera; the reported ones are within their own 1-sigma in the rms (z-scores of 72
    markers: rms in [0.5, 2], i.e. the sigma within a factor 2 of the error, none beyond 7)."""
    rig = json.loads((sample_quay / "rig.json").read_text())
    truth = list(csv.DictReader((sample_quay / "truth.csv").open()))
    frames = list(csv.DictReader((sample_quay / "frames.csv").open()))
    R_bc = np.array(rig["R_body_from_left_cam"])
    t_bc = np.array(rig["left_cam_in_body_m"])
    centres = {m["id"]: np.array(m["center_ned_m"]) for m in rig["markers_map"]}
    rc, doc = _detect_json(capsys, *[str(sample_quay / f["left"]) for f in frames],
                           "--config", str(sample_quay / "rig.json"), "--no-overlay")
    assert rc == 0
    z = {"range": [], "bearing": [], "elevation": []}
    for t, im in zip(truth, doc["images"], strict=True):
        R_nb = _rot(float(t["roll_rad"]), float(t["pitch_rad"]), float(t["yaw_rad"]))
        p_cam = np.array([float(t[k]) for k in ("north_m", "east_m", "down_m")]) + R_nb @ t_bc
        assert sorted(m["id"] for m in im["markers"]) == [3, 4, 5]
        for m in im["markers"]:
            v = (R_nb @ R_bc).T @ (centres[m["id"]] - p_cam)  # camera frame
            truth_vals = {"range": np.linalg.norm(v),
                          "bearing": math.degrees(math.atan2(v[0], v[2])),
                          "elevation": math.degrees(math.atan2(-v[1], math.hypot(v[0], v[2])))}
            for k, tv in truth_vals.items():
                sig = m["range_sigma_m" if k == "range" else f"{k}_sigma_deg"]
                z[k].append((m["range_m" if k == "range" else f"{k}_deg"] - tv) / sig)
    for k, v in z.items():
        v = np.array(v)
        assert len(v) == 72
        rms = float(np.sqrt(np.mean(v ** 2)))
        assert 0.5 <= rms <= 2.0, (k, rms)
        assert np.abs(v).max() < 7.0, (k, np.abs(v).max())


def _sheet(ids_px: list[tuple[int, int]], dictionary=cv2.aruco.DICT_4X4_50) -> np.ndarray:
    """White image with markers (id, side px incl. the black border) in a row."""
    d = cv2.aruco.getPredefinedDictionary(dictionary)
    img = np.full((200, 120 * len(ids_px) + 40), 255, np.uint8)
    for k, (mid, side) in enumerate(ids_px):
        x0 = 40 + 120 * k
        img[60:60 + side, x0:x0 + side] = cv2.aruco.generateImageMarker(d, mid, side)
    return cv2.GaussianBlur(img, (0, 0), 0.6)


def test_unmapped_and_too_small_markers_are_listed(tmp_path, capsys):
    """The sample's map holds 3, 4, 5: id 9 is listed as not in the map, and a 9 px id 4 as
    too small for aruco.min_marker_px (12), each with its corners, not dropped."""
    img = _sheet([(3, 60), (9, 60), (4, 9)])
    p = tmp_path / "sheet.png"
    cv2.imwrite(str(p), img)
    cfg = tmp_path / "c.yaml"
    data = yaml.safe_load(builtin_config_path("sample_quay").read_text())
    data["cameras"]["left"]["size_px"] = [img.shape[1], img.shape[0]]
    data["cameras"]["right"]["size_px"] = [img.shape[1], img.shape[0]]
    data["aruco"] = {**data.get("aruco", {}), "min_marker_px": 12}
    cfg.write_text(yaml.safe_dump(data))
    rc, doc = _detect_json(capsys, str(p), "--config", str(cfg), "--no-overlay")
    assert rc == 0
    st = {m["id"]: m["status"] for m in doc["images"][0]["markers"]}
    decoded = {m["id"] for m in doc["images"][0]["markers"]}
    assert st.get(3) == "used" and st.get(9) == "unmapped"
    if 4 in decoded:  # OpenCV decodes a 9 px 4x4 marker on a clean render
        assert st[4] == "too_small"
    rc = main(["detect", str(p), "--config", str(cfg), "--no-overlay"])
    out = capsys.readouterr().out
    assert "id 9: not in the marker map, not used" in out
    # the unmapped marker is measured too (the map gives no size: no range for it)
    m9 = next(m for m in doc["images"][0]["markers"] if m["id"] == 9)
    assert m9["refined_corners_px"] is not None and m9["range_m"] is None
    rc, doc = _detect_json(capsys, str(p), "--config", str(cfg), "--no-overlay", "--size-m", "0.2")
    m9 = next(m for m in doc["images"][0]["markers"] if m["id"] == 9)
    assert m9["range_m"] is not None and m9["size_m"] == 0.2


def test_too_small_marker_is_named(tmp_path, capsys):
    img = _sheet([(3, 60), (4, 11)])
    p = tmp_path / "s.png"
    cv2.imwrite(str(p), img)
    # a large min_marker_px makes the 60 px marker "too small" regardless of what OpenCV decodes
    cfg = tmp_path / "c.yaml"
    data = yaml.safe_load(builtin_config_path("sample_quay").read_text())
    data["aruco"] = {**data.get("aruco", {}), "min_marker_px": 100}
    cfg.write_text(yaml.safe_dump(data))
    rc = main(["detect", str(p), "--config", str(cfg), "--no-overlay"])
    out = capsys.readouterr().out
    assert rc == 0
    assert re.search(r"id 3: too small, shortest side [\d.]+ px < aruco.min_marker_px 100, not used",
                     out)


@pytest.mark.parametrize("kind", ["bgr", "bgra", "gray16", "gray"])
def test_any_layout_gives_the_same_markers(data_dir, tmp_path, capsys, kind):
    src = cv2.imread(str(data_dir / "opencv_aruco" / "aruco_detection" / "singlemarkersoriginal.jpg"))
    img = {"bgr": src, "bgra": cv2.cvtColor(src, cv2.COLOR_BGR2BGRA),
           "gray16": cv2.cvtColor(src, cv2.COLOR_BGR2GRAY).astype(np.uint16) * 257,
           "gray": cv2.cvtColor(src, cv2.COLOR_BGR2GRAY)}[kind]
    p = tmp_path / f"x_{kind}.png"
    cv2.imwrite(str(p), img)
    rc, doc = _detect_json(capsys, str(p), "--dict", "DICT_6X6_250", "--out", str(tmp_path))
    assert rc == 0
    assert sorted(m["id"] for m in doc["images"][0]["markers"]) == [23, 40, 62, 98, 124, 203]
    assert (tmp_path / f"x_{kind}_detect.png").is_file()


def test_calibration_files_of_both_kinds_give_the_same_range(data_dir, tmp_path, capsys):
    """OpenCV's FileStorage camera file and the same K, D as `vispos calibrate` YAML."""
    base = data_dir / "opencv_aruco"
    fs_file = base / "samples" / "tutorial_camera_params.yml"
    fs = cv2.FileStorage(str(fs_file), cv2.FILE_STORAGE_READ)
    K, D = fs.getNode("camera_matrix").mat(), fs.getNode("distortion_coefficients").mat()
    fs.release()
    ours = tmp_path / "calibration.yaml"
    ours.write_text(yaml.safe_dump({"cameras": {"left": {
        "size_px": [640, 480], "K": K.tolist(), "D": D.ravel().tolist()}}}))
    img = str(base / "aruco_detection" / "singlemarkersoriginal.jpg")
    ranges = []
    for cal in (fs_file, ours):
        rc, doc = _detect_json(capsys, img, "--dict", "6x6_250", "--size-m", "0.1",
                               "--calibration", str(cal), "--no-overlay")
        assert rc == 0
        ranges.append({m["id"]: m["range_m"] for m in doc["images"][0]["markers"]})
        assert doc["intrinsics"]["K"][0][0] == pytest.approx(628.158)
    assert ranges[0] == ranges[1]
    # 10 cm markers on a sheet ~1.3-1.8 m away (OpenCV's own IPPE on the same corners agrees)
    assert all(1.2 < r < 1.9 for r in ranges[0].values())


def test_intrinsics_for_another_image_size_give_no_range(data_dir, capsys):
    img = str(data_dir / "opencv_aruco" / "aruco_detection" / "singlemarkersoriginal.jpg")
    rc, doc = _detect_json(capsys, img, "--config", str(data_dir / "vispos_sample_quay" / "rig.json"),
                           "--no-overlay")
    assert rc == 0
    assert any("are for 1280x1024 px" in n for n in doc["images"][0]["notes"])


def _cli(*argv):
    return subprocess.run([sys.executable, "-m", "vispos.cli", *argv], capture_output=True,
                          text=True, timeout=60)


def test_not_an_image_is_one_error_line(tmp_path, data_dir):
    bad = tmp_path / "notes.png"
    bad.write_text("these are not pixels\n")
    r = _cli("detect", str(bad), "--no-overlay")
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f"vispos: error: {bad}: not an image OpenCV can read"]
    # one bad file among good ones: the good ones are reported, the bad one named, status 2
    good = data_dir / "opencv_aruco" / "aruco_detection" / "singlemarkersoriginal.jpg"
    r = _cli("detect", str(good), str(tmp_path / "missing.jpg"), "--dict", "6x6_250",
             "--no-overlay")
    assert r.returncode == 2
    assert r.stderr.splitlines() == [f"vispos: error: {tmp_path / 'missing.jpg'}: no such file"]
    assert "6 marker(s) decoded" in r.stdout


@pytest.mark.parametrize("argv, says", [
    (["--dict", "DICT_9X9_1"], "--dict: unknown ArUco dictionary 'DICT_9X9_1'"),
    (["--calibration", "NOFILE"], "--calibration NOFILE: no such file"),
    (["--size-m", "-1"], "--size-m must be in (0, 10] m"),
])
def test_bad_options_are_one_error_line(data_dir, argv, says):
    img = data_dir / "opencv_aruco" / "aruco_detection" / "singlemarkersoriginal.jpg"
    r = _cli("detect", str(img), "--no-overlay", *argv)
    assert r.returncode == 2
    assert len(r.stderr.splitlines()) == 1 and r.stderr.startswith("vispos: error: ")
    assert says in r.stderr


def test_a_file_that_is_no_calibration_is_one_error_line(data_dir, tmp_path):
    img = data_dir / "opencv_aruco" / "aruco_detection" / "singlemarkersoriginal.jpg"
    junk = tmp_path / "cal.yml"
    junk.write_text("just: [a, list]\n")
    r = _cli("detect", str(img), "--no-overlay", "--calibration", str(junk))
    assert r.returncode == 2
    assert r.stderr.splitlines() == [
        f"vispos: error: --calibration {junk}: no camera_matrix (3x3) in it"]


def test_the_camera_encoding_is_read_off_the_shots(sample_quay, tmp_path, capsys):
    """vispos detect's encoding line: the independent sample's shots are linear (OK, 1.0);
    the same shots written sRGB-like (gamma 2.2) draw a WARN naming aruco.image_gamma, and
    --json carries the estimate."""
    shots = sorted((sample_quay / "left").glob("*.jpg"))[:3]
    cfg = str(builtin_config_path("sample_quay"))
    assert main(["detect", *map(str, shots), "--config", cfg, "--no-overlay"]) == 0
    out = capsys.readouterr().out
    assert re.search(r"^OK: encoding: .* gamma 1\.0 best", out, re.M)
    enc = []
    for p in shots:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        q = tmp_path / f"{p.stem}.png"
        cv2.imwrite(str(q), np.clip(255.0 * (img / 255.0) ** (1 / 2.2) + 0.5, 0, 255).astype(np.uint8))
        enc.append(str(q))
    assert main(["detect", *enc, "--config", cfg, "--no-overlay"]) == 0
    assert re.search(r"^WARN: encoding: .*set aruco\.image_gamma: (1\.[6-9]|2\.\d)", capsys.readouterr().out, re.M)
    rc, doc = _detect_json(capsys, *enc, "--config", cfg, "--no-overlay")
    assert rc == 0 and doc["encoding"]["markers"] == 9 and 1.6 <= doc["encoding"]["best_gamma"] <= 2.6
    assert doc["encoding"]["misfit_ratio"] > 1.2
    rc, doc = _detect_json(capsys, enc[0], "--config", cfg, "--no-overlay")
    assert doc["encoding"] is None  # 3 markers: too few for a verdict
