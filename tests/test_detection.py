"""Detection against OpenCV's own asserted values on real photos (shared/data/opencv_aruco)."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from vispos.detection import APRILTAG_OFFSET_PX, MarkerDetector, make_dictionary


def _expected(path):
    """Parse EXPECTED_opencv_tests.txt: {section: (image, dictionary, {id: 4x2 corners})}."""
    out, sec = {}, None
    for line in path.read_text().splitlines():
        if m := re.match(r"\[(\w+)\]", line):
            sec = m.group(1)
            out[sec] = {"ids": {}}
        elif sec and line.startswith("image = "):
            out[sec]["image"] = line.split("=", 1)[1].split()[0]
        elif sec and line.startswith("dictionary = "):
            out[sec]["dictionary"] = line.split("=", 1)[1].split()[0]
        elif sec and (m := re.match(r"id (\d+): ([\d .]+)$", line)):
            out[sec]["ids"][int(m.group(1))] = np.array(m.group(2).split(), float).reshape(4, 2)
    return out


CASES = ["singlemarkersoriginal", "choriginal", "chocclusion_original"]


@pytest.mark.parametrize("case", CASES)
@pytest.mark.parametrize("refinement", ["none", "apriltag_roi", "subpix"])
def test_opencv_tutorial_photos_ids_and_corners(shared_data, case, refinement):
    base = shared_data / "opencv_aruco"
    exp = _expected(base / "EXPECTED_opencv_tests.txt")[case]
    assert exp["dictionary"] == "DICT_6X6_250"
    img = cv2.imread(str(base / exp["image"]), cv2.IMREAD_GRAYSCALE)
    det = MarkerDetector("DICT_6X6_250", exp["ids"].keys(), refinement, min_marker_px=4)
    obs = det.detect(img, 0.0, "left")
    got = {o.marker_id: o.corners_px for o in obs}
    assert sorted(got) == sorted(exp["ids"])
    for mid, corners in exp["ids"].items():
        assert np.abs(got[mid] - corners).max() <= 1.0, (mid, got[mid], corners)


def test_unmapped_ids_are_counted_not_returned(shared_data):
    base = shared_data / "opencv_aruco"
    img = cv2.imread(str(base / "aruco_detection/singlemarkersoriginal.jpg"), cv2.IMREAD_GRAYSCALE)
    det = MarkerDetector("DICT_6X6_250", [40, 98], "none", min_marker_px=4)
    obs = det.detect(img, 1.5, "right")
    assert sorted(o.marker_id for o in obs) == [40, 98]
    assert all(o.camera == "right" and o.t_s == 1.5 for o in obs)
    assert det.stats.unmapped == 4
    assert det.stats.unmapped_ids == {62: 1, 23: 1, 124: 1, 203: 1}


def _render_marker(shift_px=(0.0, 0.0), scale=8):
    """A marker drawn at 8x, box-filtered down: exact corners known in OpenCV's convention."""
    d = make_dictionary("DICT_4X4_50")
    side = 6 * 20  # 4 bits + border, 20 px per cell at full resolution
    big = np.full((400 * scale, 400 * scale), 255, np.uint8)
    mk = cv2.aruco.generateImageMarker(d, 7, side * scale)
    ox = int(round((140 + shift_px[0]) * scale))
    oy = int(round((150 + shift_px[1]) * scale))
    big[oy:oy + side * scale, ox:ox + side * scale] = mk
    small = cv2.resize(big, (400, 400), interpolation=cv2.INTER_AREA)
    # full-res pixel k covers big pixels [k*s, (k+1)*s): its centre is at (k+0.5)*s - 0.5 in big
    # coordinates, so a big-image edge at X maps to x = (X + 0.5)/s - 0.5 (OpenCV pixel centres)
    x0 = ox / scale - 0.5
    y0 = oy / scale - 0.5
    exp = np.array([[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]])
    return small, exp


def test_apriltag_roi_refinement_is_unbiased_after_half_pixel_correction():
    """The +0.5 px AprilTag offset is removed; without the correction corners would be off."""
    errs = []
    for sx, sy in [(0.0, 0.0), (0.25, 0.5), (0.625, 0.125)]:
        img, exp = _render_marker((sx, sy))
        det = MarkerDetector("DICT_4X4_50", [7], "apriltag_roi")
        (o,) = det.detect(img, 0.0, "left")
        assert det.stats.refine_fallbacks == 0
        errs.append(o.corners_px - exp)
    e = np.concatenate(errs)
    assert np.abs(e.mean(axis=0)).max() < 0.1
    assert np.abs(e).max() < 0.2
    assert APRILTAG_OFFSET_PX == 0.5


def test_two_copies_of_one_id_in_an_image_are_not_trusted():
    img, _ = _render_marker()
    twin = img.copy()
    twin[:, 260:] = img[:, 0:140]  # second copy of the marker to the right
    det = MarkerDetector("DICT_4X4_50", [7], "none")
    both = np.hstack([img, img])
    assert det.detect(both, 0.0, "left") == []


def test_bad_refinement_name_is_a_clear_error():
    with pytest.raises(ValueError, match="apriltag_roi, subpix or none"):
        MarkerDetector("DICT_4X4_50", [1], "fancy")
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        MarkerDetector("DICT_9X9_1", [1])
