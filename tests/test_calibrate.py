"""vispos calibrate: OpenCV's real chessboard pairs, simulated sequences of a known rig,
ChArUco boards, rejection of bad pairs, bad input.

Expected values come from OpenCV's own test (EXPECTED.txt, parsed here), from the rig
the images were rendered through (tests/setup_sim.py, an independent ray-caster), or
from first principles; never from vispos.setup.calibrate itself.
"""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml
from setup_sim import quay_config_dict, quay_recording, write_calibration_set

from vispos.cli import main
from vispos.config import builtin_config_path, config_from_dict, load_config
from vispos.setup.calibrate import (
    CalibrationError,
    calibrate_mono,
    detect_pairs,
    list_images,
    mount_rotation,
    pair_images,
    pair_key,
    parse_board,
)


def _expected(stereo_dir: Path) -> dict:
    text = (stereo_dir / "EXPECTED.txt").read_text()

    def nums(s):
        return [float(x) for x in re.findall(r"-?\d+\.\d+(?:e-?\d+)?|-?\d+", s)]

    rms_line = re.search(r"^rms = (.*)$", text, re.M).group(1)
    k_line = re.search(r"^K = (\[\[.*\]\])", text, re.M).group(1)
    d_line = re.search(r"^D = (\[.*?\])", text, re.M).group(1)
    rms, tol = nums(rms_line)
    return {"rms": rms, "rms_tol": tol, "K": np.array(nums(k_line)).reshape(3, 3),
            "D": np.array(nums(d_line))}


@pytest.fixture(scope="module")
def stereo_dir(data_dir) -> Path:
    return data_dir / "opencv_stereo"


def test_left_camera_matches_opencv_own_test(stereo_dir):
    exp = _expected(stereo_dir)
    spec = parse_board("chessboard:9x6:1.0")
    files = list_images(str(stereo_dir / "left[0-9]*.jpg"))
    assert [f.name for f in files] == [f"left{i:02d}.jpg" for i in (1, 2, 3, 4, 5, 6, 7, 8, 9, 11, 12, 13, 14)]
    recs, size = detect_pairs(pair_images(files, files), spec)
    assert all(r.rejected is None for r in recs)
    cal = calibrate_mono([r.view_left for r in recs], spec, size)
    assert abs(cal.rms_px - exp["rms"]) < exp["rms_tol"]
    assert np.abs(cal.K - exp["K"]).sum() < 10
    assert np.abs(cal.D - exp["D"]).sum() < 0.05


def test_cli_on_opencv_pairs(stereo_dir, tmp_path, capsys):
    out = tmp_path / "cal.yaml"
    rc = main(["calibrate", "--left", str(stereo_dir / "left[0-9]*.jpg"),
               "--right", str(stereo_dir / "right[0-9]*.jpg"),
               "--board", "chessboard:9x6:0.025", "--out", str(out), "--quiet"])
    assert rc == 0
    text = out.read_text()
    data = yaml.safe_load(text)
    rep = json.loads((tmp_path / "cal_report.json").read_text())
    exp = _expected(stereo_dir)
    assert abs(rep["left"]["rms_px"] - exp["rms"]) < exp["rms_tol"]
    assert np.abs(np.array(data["cameras"]["left"]["K"]) - exp["K"]).sum() < 10
    # RMS error stored beside the values (as a comment, so the YAML stays a valid config)
    assert re.search(r"left:.*mono RMS reprojection error 0\.19\d+ px", text)
    assert re.search(r"stereo:.*stereo RMS reprojection error", text)
    # plausible stereo result: 25 mm squares, OpenCV's sample rig is ~3.3 squares wide
    T = np.array(data["stereo"]["T_m"])
    assert 0.080 < np.linalg.norm(T) < 0.087
    assert T[0] < 0 and abs(T[0]) > 0.99 * np.linalg.norm(T)  # right camera to the right
    angle = np.degrees(np.linalg.norm(cv2.Rodrigues(np.array(data["stereo"]["R"]))[0]))
    assert angle < 2.0
    assert rep["rectification_rms_px"] < 0.5 and rep["epipolar_rms_px"] < 0.5
    assert rep["rms_stereo_px"] < 0.5
    assert all(p["rejected"] is None and p["rms_stereo_px"] < 0.5 for p in rep["pairs"])
    assert len(rep["pairs"]) == 13
    png = cv2.imread(str(tmp_path / "cal_coverage.png"))
    assert png is not None and png.shape[1] > 600
    # non-white pixels where corners were drawn
    assert (png.min(axis=2) < 200).sum() > 1000
    printed = capsys.readouterr().out
    assert "baseline 0.08" in printed and "13 of 13 pairs used" in printed


def test_mismatched_pair_is_rejected_with_reason(stereo_dir, tmp_path, capsys):
    d = tmp_path / "imgs"
    d.mkdir()
    for f in stereo_dir.glob("*[0-9].jpg"):
        shutil.copy(f, d / f.name)
    shutil.copy(stereo_dir / "right05.jpg", d / "right03.jpg")  # pair 03 is now wrong
    out = tmp_path / "c.yaml"
    assert main(["calibrate", "--left", str(d / "left*.jpg"), "--right", str(d / "right*.jpg"),
                 "--board", "chessboard:9x6:0.025", "--out", str(out), "--quiet"]) == 0
    rep = json.loads((tmp_path / "c_report.json").read_text())
    verdicts = {p["key"]: p["rejected"] for p in rep["pairs"]}
    assert verdicts["03"] is not None and "stereo reprojection error" in verdicts["03"]
    assert sum(v is not None for v in verdicts.values()) == 1
    assert rep["rms_stereo_px"] < 0.5
    assert "REJECTED: stereo reprojection error" in capsys.readouterr().out


@pytest.fixture(scope="module")
def sim_cal(tmp_path_factory):
    """Calibrate the thesis rig from rendered chessboard pairs; returns (true cfg, out, report)."""
    true_cfg = config_from_dict(quay_config_dict())
    d = tmp_path_factory.mktemp("simcal")
    write_calibration_set(true_cfg, d, cols=9, rows=6, square_m=0.1, n=10, seed=1)
    base = d / "base.yaml"
    base_cfg = quay_config_dict()
    base_cfg["stereo"]["max_skew_s"] = 0.004  # a setting of the base that must survive
    base.write_text(yaml.safe_dump(base_cfg, sort_keys=False))
    out = d / "calibrated.yaml"
    rc = main(["calibrate", "--left", str(d / "left"), "--right", str(d / "right"),
               "--board", "chessboard:9x6:0.1", "--out", str(out), "--config", str(base),
               "--mount-xyz-m", "0.2,-0.31,-0.6", "--quiet"])
    assert rc == 0
    return true_cfg, out, json.loads((d / "calibrated_report.json").read_text())


def test_simulated_sequence_recovers_the_rig(sim_cal):
    true_cfg, out, rep = sim_cal
    cal = load_config(out)  # a complete, valid config
    for side in ("left", "right"):
        K = np.array(getattr(cal.cameras, side).K)
        Kt = np.array(getattr(true_cfg.cameras, side).K)
        assert abs(K[0, 0] / Kt[0, 0] - 1) < 0.005
        assert abs(K[1, 1] / Kt[1, 1] - 1) < 0.005
        assert np.hypot(K[0, 2] - Kt[0, 2], K[1, 2] - Kt[1, 2]) < 3.0
    base_true = np.linalg.norm(true_cfg.stereo.T_m)
    assert abs(np.linalg.norm(cal.stereo.T_m) - base_true) < 0.002
    assert np.linalg.norm(np.array(cal.stereo.T_m) - np.array(true_cfg.stereo.T_m)) < 0.01
    dR = np.array(cal.stereo.R) @ np.array(true_cfg.stereo.R).T
    assert np.degrees(np.linalg.norm(cv2.Rodrigues(dR)[0])) < 0.2
    assert rep["rms_stereo_px"] < 0.3
    assert cal.mount.R_body_from_left_cam == [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]
    assert cal.markers == true_cfg.markers  # the rest of --config carried over
    assert cal.stereo.max_skew_s == 0.004


def test_recording_with_calibrated_config_is_as_accurate(sim_cal, tmp_path_factory):
    from vispos.io.sources import RecordingSource, read_truth
    from vispos.pipeline import Pipeline

    true_cfg, out, _ = sim_cal
    rec = quay_recording(tmp_path_factory)
    truth = read_truth(rec / "truth.csv")

    def errors(cfg):
        src = RecordingSource(rec)
        res = Pipeline(cfg, None).run(src, src.attitude())
        e = []
        for f in res.fixes:
            if f.method != "stereo":
                continue
            i = np.argmin(np.abs(truth[:, 0] - f.t_s))
            e.append(np.linalg.norm(np.asarray(f.p_ned_m[:2]) - truth[i, 1:3]))
        return np.array(e)

    e_true = errors(true_cfg)
    e_cal = errors(load_config(out))
    assert len(e_cal) >= 0.9 * len(e_true) > 10
    assert np.median(e_cal) <= np.median(e_true) + 0.02
    assert np.median(e_cal) < 0.10


def _warp_charuco(board, K, R, t, size, px_per_m):
    """Image of a ChArUco board (no distortion) posed at R, t in the camera frame."""
    img = board.generateImage((int(board.getChessboardSize()[0] * board.getSquareLength() * px_per_m),
                               int(board.getChessboardSize()[1] * board.getSquareLength() * px_per_m)),
                              marginSize=0)
    S = np.diag([1 / px_per_m, 1 / px_per_m, 1.0])  # board image px -> board metres
    H = K @ np.column_stack([R[:, 0], R[:, 1], t]) @ S
    return cv2.warpPerspective(img, H, size, flags=cv2.INTER_AREA, borderValue=128)


def test_charuco_board(tmp_path):
    spec = parse_board("charuco:7x5:0.04:0.03:DICT_4X4_50")
    board = cv2.aruco.CharucoBoard((7, 5), 0.04, 0.03,
                                   cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    size = (640, 480)
    K = np.array([[600.0, 0, 322.0], [0, 600.0, 238.0], [0, 0, 1]])
    T = np.array([-0.06, 0.0, 0.0])
    rng = np.random.default_rng(5)
    (tmp_path / "L").mkdir()
    (tmp_path / "R").mkdir()
    for k in range(8):
        R, _ = cv2.Rodrigues(np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.4, 0.4),
                                       rng.uniform(-0.2, 0.2)]))
        centre = np.array([rng.uniform(-0.05, 0.05), rng.uniform(-0.04, 0.04), rng.uniform(0.45, 0.6)])
        t = centre - R @ np.array([0.14, 0.10, 0.0])
        cv2.imwrite(str(tmp_path / "L" / f"img_{k}_left.png"), _warp_charuco(board, K, R, t, size, 2000))
        cv2.imwrite(str(tmp_path / "R" / f"img_{k}_right.png"),
                    _warp_charuco(board, K, R, t + T, size, 2000))
    out = tmp_path / "ch.yaml"
    assert main(["calibrate", "--left", str(tmp_path / "L"), "--right", str(tmp_path / "R"),
                 "--board", "charuco:7x5:0.04:0.03:DICT_4X4_50", "--out", str(out), "--quiet"]) == 0
    data = yaml.safe_load(out.read_text())
    fx = data["cameras"]["left"]["K"][0][0]
    assert abs(fx / 600.0 - 1) < 0.01
    assert abs(np.linalg.norm(data["stereo"]["T_m"]) - 0.06) < 0.002
    assert spec.n_corners == 24


def test_pair_keys_and_mount_rotation():
    assert pair_key(Path("left07.png")) == pair_key(Path("right07.png")) == "07"
    assert pair_key(Path("img_3_left.png")) == pair_key(Path("img_3_right.png"))
    pairs = pair_images([Path("frameL001.png"), Path("frameL002.png")],
                        [Path("frameR002.png"), Path("frameR001.png")])
    assert [(a.name, b.name) for _, a, b in pairs] == [("frameL001.png", "frameR001.png"),
                                                       ("frameL002.png", "frameR002.png")]
    with pytest.raises(CalibrationError, match="left03.png \\(no right partner\\)"):
        pair_images([Path("left03.png"), Path("left04.png")], [Path("right04.png")])
    assert np.allclose(mount_rotation(0, 0, 0), [[0, 0, 1], [1, 0, 0], [0, 1, 0]])
    # camera turned 90 deg to starboard looks along body +y; tilted 10 deg down: axis has +down
    assert np.allclose(mount_rotation(0, 0, 90)[:, 2], [0, 1, 0])
    axis = mount_rotation(0, -10, 0)[:, 2]
    assert np.allclose(axis, [np.cos(np.radians(10)), 0, np.sin(np.radians(10))])
    # roll: image x axis (camera right) leans down for a positive roll
    assert mount_rotation(10, 0, 0)[2, 0] > 0


@pytest.mark.parametrize("spec, words", [
    ("chessboard:9x6", "chessboard:COLSxROWS:SQUARE_M"),
    ("chessboard:9by6:0.025", "COLSxROWS"),
    ("chessboard:6x6:0.025", "cols != rows"),
    ("charuco:5x7:0.04:0.05:DICT_4X4_50", "marker_m < square_m"),
    ("charuco:5x7:0.04:0.03:DICT_9X9_1", "unknown ArUco dictionary"),
    ("circles:4x11:0.02", "board must be"),
])
def test_bad_board_specs(spec, words):
    with pytest.raises(CalibrationError, match=re.escape(words)):
        parse_board(spec)


def _run_err(args, capsys) -> str:
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.startswith("vispos: error: ") and err.count("\n") == 1
    return err


def test_bad_inputs_write_nothing(stereo_dir, tmp_path, capsys):
    d = tmp_path / "in"
    (d / "L").mkdir(parents=True)
    (d / "R").mkdir()
    for i in (1, 2, 3, 4):
        shutil.copy(stereo_dir / f"left0{i}.jpg", d / "L" / f"left0{i}.jpg")
        shutil.copy(stereo_dir / f"right0{i}.jpg", d / "R" / f"right0{i}.jpg")
    out = tmp_path / "o" / "c.yaml"
    base = ["calibrate", "--left", str(d / "L"), "--right", str(d / "R"), "--out", str(out), "--quiet"]
    # wrong board: never found
    err = _run_err(base + ["--board", "chessboard:7x5:0.025"], capsys)
    assert "0 usable image pairs" in err and "chessboard 7x5 not found" in err
    # a pair without a partner
    shutil.copy(stereo_dir / "left05.jpg", d / "L" / "left05.jpg")
    err = _run_err(base + ["--board", "chessboard:9x6:0.025"], capsys)
    assert "left05.jpg (no right partner)" in err
    (d / "L" / "left05.jpg").unlink()
    # --config base with a section missing: the merged config would not load
    base_cfg = yaml.safe_load(open(builtin_config_path("thesis")).read())
    del base_cfg["markers"]
    (d / "base.yaml").write_text(yaml.safe_dump(base_cfg))
    err = _run_err(base + ["--board", "chessboard:9x6:0.025", "--config", str(d / "base.yaml")], capsys)
    assert "markers: required key missing" in err
    # images of different sizes
    img = cv2.imread(str(d / "R" / "right04.jpg"))
    cv2.imwrite(str(d / "R" / "right04.jpg"), cv2.resize(img, (320, 240)))
    err = _run_err(base + ["--board", "chessboard:9x6:0.025"], capsys)
    assert "images of different sizes" in err and "320x240" in err
    # empty directory, bad mount option
    (d / "E").mkdir()
    err = _run_err(["calibrate", "--left", str(d / "E"), "--right", str(d / "R"),
                    "--board", "chessboard:9x6:0.025", "--out", str(out)], capsys)
    assert "no images" in err
    err = _run_err(base + ["--board", "chessboard:9x6:0.025", "--mount-xyz-m", "1,2"], capsys)
    assert "--mount-xyz-m must be three" in err
    assert not out.parent.exists()  # nothing written, not even the folder
