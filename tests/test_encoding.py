"""How a camera encodes its pixels, read off its markers (vispos/setup/encoding.py): the
check's ``encoding`` line on linear markers and on the same markers encoded sRGB-like."""

from __future__ import annotations

import dataclasses

import cv2
import numpy as np
import pytest
from test_photometric import MID, _bits, _render

from vispos.config import builtin_config_path, load_config
from vispos.io.sources import RecordingSource
from vispos.setup.check import OK, WARN, gather
from vispos.setup.encoding import EncodingSurvey, encoding_lines
from vispos.vision.detection import MarkerDetector
from vispos.vision.photometric import marker_cells


def _encode(img: np.ndarray, gamma: float) -> np.ndarray:
    """``img`` (linear) written as 255 (linear / 255)^(1 / gamma)."""
    return np.clip(255.0 * (img / 255.0) ** (1.0 / gamma) + 0.5, 0, 255).astype(np.uint8)


def _survey(gamma: float | None) -> EncodingSurvey:
    rng = np.random.default_rng(5)
    det = MarkerDetector("DICT_4X4_50", [MID], "edge_fit", min_marker_px=4, photometric_max_side_px=0)
    sv = EncodingSurvey()
    for k in range(8):
        img, _ = _render(16 + 2 * k, (0.11 * k, 0.27 * k), 0.6 + 0.1 * k, noise=1.0, rng=rng)
        (o,) = det.detect(img, 0.0, "left")  # the fits start from the linear image's corners
        sv.add(img if gamma is None else _encode(img, gamma), o, marker_cells(_bits()))
    return sv


@pytest.mark.parametrize("gamma", [None, 1.8, 2.2])
def test_the_markers_say_how_their_image_is_encoded(gamma):
    sv = _survey(gamma)
    assert sv.markers == 8
    truth = 1.0 if gamma is None else gamma
    assert abs(sv.best_gamma() - truth) < 0.25
    (line,) = encoding_lines(sv, 1.0)
    if gamma is None:
        assert line.status == OK and sv.misfit_ratio(1.0) < 1.05
    else:  # read as linear it is questioned, with the value to set
        assert line.status == WARN and "set aruco.image_gamma" in line.message
        assert sv.misfit_ratio(1.0) > 1.5
        (ok,) = encoding_lines(sv, truth)
        assert ok.status == OK


def test_too_few_markers_give_no_verdict():
    sv = EncodingSurvey()
    assert encoding_lines(sv, 1.0) == []


def test_the_independent_sample_is_linear_and_its_encoded_copy_is_not(sample_quay):
    """Through vispos check's gather: the independent renderer's sample recording fits a
    linear encoding; its images written with gamma 2.2 (after their own rounding and JPEG:
    1.85 measured) fit 1.6-2.6 and the check says so."""
    cfg = load_config(builtin_config_path("sample_quay"))
    frames = list(RecordingSource(sample_quay))[:6]
    lin = gather(cfg, frames).encoding
    assert lin.markers >= 20 and abs(lin.best_gamma() - 1.0) < 0.2
    enc = gather(cfg, [dataclasses.replace(f, left=_encode(f.left, 2.2), right=_encode(f.right, 2.2))
                       for f in frames]).encoding
    assert 1.6 <= enc.best_gamma() <= 2.6
    (line,) = encoding_lines(enc, cfg.aruco.image_gamma)
    assert line.status == WARN
    assert gather(cfg, frames[:1], encoding=False).encoding is None


def test_a_marker_the_fit_cannot_take_is_left_out():
    sv = EncodingSurvey()
    det = MarkerDetector("DICT_4X4_50", [MID], "edge_fit", min_marker_px=4, photometric_max_side_px=0)
    img, _ = _render(20, (0.0, 0.0), 0.6)
    (o,) = det.detect(img, 0.0, "left")
    sv.add(np.full_like(img, 128), o, marker_cells(_bits()))  # a flat patch: no pattern
    assert sv.markers == 0
    sv.add(cv2.GaussianBlur(img, (0, 0), 0.1), o, marker_cells(_bits()))
    assert sv.markers == 1
