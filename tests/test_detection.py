"""Detection against OpenCV's own asserted values on real photos (data/opencv_aruco)."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from vispos.vision.detection import (
    MarkerDetector,
    make_dictionary,
    refine_edge_fit,
    refine_edge_fit_many,
)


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
@pytest.mark.parametrize("refinement", ["none", "edge_fit"])
def test_opencv_tutorial_photos_ids_and_corners(data_dir, case, refinement):
    base = data_dir / "opencv_aruco"
    exp = _expected(base / "EXPECTED_opencv_tests.txt")[case]
    assert exp["dictionary"] == "DICT_6X6_250"
    img = cv2.imread(str(base / exp["image"]), cv2.IMREAD_GRAYSCALE)
    det = MarkerDetector("DICT_6X6_250", exp["ids"].keys(), refinement, min_marker_px=4)
    obs = det.detect(img, 0.0, "left")
    # the edge fit's own corners (the photometric fit's replace them on these 20-44 px markers;
    # tests/test_photometric.py)
    got = {o.marker_id: o.corners_px if o.edge_corners_px is None else o.edge_corners_px
           for o in obs}
    assert sorted(got) == sorted(exp["ids"])
    # OpenCV asserts its contour corners (no refinement) within 1 px. Those are biased
    # ~0.5 px inward; edge_fit removes the bias, so on these small, JPEG-compressed
    # markers (cells of ~3 px) it may differ from the gold by up to ~1.5 px.
    tol = 1.0 if refinement == "none" else 1.5
    for mid, corners in exp["ids"].items():
        assert np.abs(got[mid] - corners).max() <= tol, (mid, got[mid], corners)


def test_unmapped_ids_are_counted_not_returned(data_dir):
    base = data_dir / "opencv_aruco"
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


@pytest.mark.parametrize("shift", [(0.0, 0.0), (0.25, 0.5), (0.625, 0.125), (0.375, 0.875)])
def test_edge_fit_corners_match_exact_subpixel_positions(shift):
    img, exp = _render_marker(shift)
    img = cv2.GaussianBlur(img, (0, 0), 0.7)  # optics: a sharp step is not a real edge
    det = MarkerDetector("DICT_4X4_50", [7], "edge_fit")
    (o,) = det.detect(img, 0.0, "left")
    assert det.stats.refine_fallbacks == 0
    assert np.abs(o.corners_px - exp).max() < 0.05
    raw = MarkerDetector("DICT_4X4_50", [7], "none").detect(img, 0.0, "left")[0]
    assert np.abs(raw.corners_px - exp).max() > 0.2  # the refinement is what makes it exact


def _exact_and_detected(sample_quay, refinement):
    from vispos.config import load_config
    from vispos.geometry import Rig, ned_from_body_rpy
    from vispos.io.sources import RecordingSource, read_truth
    from vispos.offline.metrics import Truth

    rig = Rig.from_config(load_config(sample_quay / "rig.json"))
    truth = Truth(read_truth(sample_quay / "truth.csv"))
    det = MarkerDetector("DICT_4X4_50", rig.markers.keys(), refinement,
                         intrinsics={c.name: (c.K, c.D) for c in rig.cameras})
    errs, radial = [], []
    for k, fr in enumerate(RecordingSource(sample_quay)):
        if k % 3:
            continue
        p, rpy = truth.at(fr.t_s)
        R = ned_from_body_rpy(*rpy)
        for cam, img in ((rig.left, fr.left), (rig.right, fr.right)):
            for o in det.detect(img, fr.t_s, cam.name):
                exact = cam.project_body((rig.markers[o.marker_id].corners_ned_m - p) @ R)
                e = o.corners_px - exact
                u = exact - exact.mean(axis=0)
                u /= np.linalg.norm(u, axis=1)[:, None]
                errs.append(e)
                radial.append(np.sum(e * u, axis=1))
    return np.concatenate(errs), np.concatenate(radial)


def test_refinements_on_independent_renders(sample_quay):
    """AprilTag's +0.5 px is removed (no mean shift); edge_fit beats it; none is biased inward."""
    e_a, r_a = _exact_and_detected(sample_quay, "apriltag_roi")
    assert np.abs(e_a.mean(axis=0)).max() < 0.1 and abs(r_a.mean()) < 0.05
    e_e, r_e = _exact_and_detected(sample_quay, "edge_fit")
    assert abs(r_e.mean()) < 0.03
    assert np.median(np.linalg.norm(e_e, axis=1)) < 0.7 * np.median(np.linalg.norm(e_a, axis=1))
    assert np.median(np.linalg.norm(e_e, axis=1)) < 0.25
    _, r_n = _exact_and_detected(sample_quay, "none")
    assert r_n.mean() < -0.4


def test_two_copies_of_one_id_in_an_image_are_flagged_duplicate():
    img, _ = _render_marker()
    det = MarkerDetector("DICT_4X4_50", [7], "none")
    obs = det.detect(np.hstack([img, img]), 0.0, "left")
    assert len(obs) == 2 and all(o.duplicate for o in obs)
    assert det.stats.duplicates == 1
    (single,) = det.detect(img, 0.0, "left")
    assert not single.duplicate


def test_bad_refinement_name_is_a_clear_error():
    with pytest.raises(ValueError, match="edge_fit, apriltag_roi, subpix, none"):
        MarkerDetector("DICT_4X4_50", [1], "fancy")
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        MarkerDetector("DICT_9X9_1", [1])


def test_edge_noise_estimate_follows_image_noise():
    """The adaptive corner sigma (edge_noise_scale x the edge-fit estimate) tracks the real
    corner error as the image gets noisier: it is not a constant."""
    rng = np.random.default_rng(11)
    est, err = {}, {}
    for noise_dn in (1.0, 4.0, 12.0):
        e_list, s_list = [], []
        for k in range(12):
            img, exp = _render_marker((0.1 * k, 0.07 * k))
            img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
            img = np.clip(img + rng.normal(0, noise_dn, img.shape), 0, 255).astype(np.uint8)
            (o,) = MarkerDetector("DICT_4X4_50", [7], "edge_fit").detect(img, 0.0, "left")
            e_list.append(o.corners_px - exp)
            s_list.append(o.edge_noise_px)
        est[noise_dn] = 5.0 * float(np.median(s_list))
        err[noise_dn] = float(np.sqrt(np.mean(np.concatenate(e_list) ** 2)))
    assert est[1.0] < est[4.0] < est[12.0]
    assert err[1.0] < err[12.0]
    # With pure white noise the unscaled estimate is the error itself, so the scaled sigma
    # (x5, measured on rendered quays where blur and texture add to the noise) is
    # conservative here, but never optimistic and not absurdly large.
    for n in (1.0, 4.0, 12.0):
        assert 1.0 < est[n] / err[n] < 7.0, (n, est[n], err[n])


@pytest.mark.parametrize("black,white", [(0, 255), (40, 200), (120, 160)])
def test_border_contrast_is_the_grey_step_from_border_to_quiet_zone(black, white):
    """Veiling glare lifts the black border and compresses the step: the observation's
    edge_contrast reads the step the image really has (independent of the noise)."""
    img, _ = _render_marker()
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    img = (black + (white - black) * img / 255.0).round().astype(np.uint8)
    (o,) = MarkerDetector("DICT_4X4_50", [7], "edge_fit").detect(img, 0.0, "left")
    assert o.edge_contrast == pytest.approx(white - black, abs=3.0)
    (raw,) = MarkerDetector("DICT_4X4_50", [7], "none").detect(img, 0.0, "left")
    assert raw.edge_contrast is None

def _reference_edge_fit(image, c, cell_px, K=None, D=None):
    """refine_edge_fit written side by side, one side at a time, with library fits
    (np.linalg.lstsq, SVD line, np.linalg.solve): what the vectorised version must equal."""
    c = np.asarray(c, float)
    half = float(np.clip(0.7 * cell_px, 1.5, 6.0))
    offs = np.arange(-half, half + 1e-9, 0.25)
    mids = 0.5 * (offs[:-1] + offs[1:])
    centre = c.mean(axis=0)
    lines, end_var = [], []
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        length = float(np.linalg.norm(b - a))
        if length < 1e-6:
            return None
        t = (b - a) / length
        n = np.array([-t[1], t[0]])
        if np.dot(centre - a, n) > 0:
            n = -n
        s = np.linspace(0.12, 0.88, int(np.clip(length / 1.5, 6, 60)))
        base = a + s[:, None] * (b - a)
        P = base[:, None, :] + offs[None, :, None] * n
        prof = cv2.remap(image, P[..., 0].astype(np.float32), P[..., 1].astype(np.float32),
                         cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(float)
        g = np.clip(np.diff(prof, axis=1), 0.0, None)
        w = np.clip(g - 0.25 * g.max(axis=1, keepdims=True), 0.0, None)
        ok = w.sum(axis=1) > 1e-6
        if ok.sum() < 3:
            return None
        off = (w[ok] @ mids) / w[ok].sum(axis=1)
        A = np.column_stack([s[ok], np.ones(ok.sum())])
        r = off - A @ np.linalg.lstsq(A, off, rcond=None)[0]
        end_var.append(4.0 * float(r @ r) / max(len(r) - 2, 1) / len(r))
        e = base[ok] + off[:, None] * n
        if K is not None:
            e = cv2.undistortPoints(e.reshape(-1, 1, 2), K, D).reshape(-1, 2)
        m0 = e.mean(axis=0)
        v = np.linalg.svd(e - m0)[2][0]
        lines.append((np.array([-v[1], v[0]]), float(np.array([-v[1], v[0]]) @ m0)))
    out = np.empty((4, 2))
    for i in range(4):
        (n1, d1), (n2, d2) = lines[i - 1], lines[i]
        if abs(np.linalg.det(np.array([n1, n2]))) < 1e-9:
            return None
        out[i] = np.linalg.solve(np.array([n1, n2]), [d1, d2])
    if K is not None:
        out = cv2.projectPoints(np.hstack([out, np.ones((4, 1))]).reshape(-1, 1, 3), np.zeros(3),
                                np.zeros(3), K, D)[0].reshape(-1, 2)
    return out, float(np.sqrt(np.mean(end_var)))


def _assert_fits_equal(got, ref):
    assert (got is None) == (ref is None)
    if ref is not None:
        assert np.abs(got[0] - ref[0]).max() < 1e-9  # px
        assert got[1] == pytest.approx(ref[1], rel=1e-9)


def test_vectorised_edge_fit_equals_per_side_reference_on_independent_renders(sample_quay):
    """All markers of an image in one call, with the lens model (sample recording's rig),
    give the per-side reference's corners and edge noise (to 1e-9 px)."""
    from vispos.config import load_config
    from vispos.geometry import Rig
    from vispos.io.sources import RecordingSource

    rig = Rig.from_config(load_config(sample_quay / "rig.json"))
    det = MarkerDetector("DICT_4X4_50", rig.markers.keys(), "none")
    n = 0
    for k, fr in enumerate(RecordingSource(sample_quay)):
        if k % 4:
            continue
        for cam, img in ((rig.left, fr.left), (rig.right, fr.right)):
            obs = det.detect(img, fr.t_s, cam.name)
            cells = [float(np.min(np.linalg.norm(o.corners_px - np.roll(o.corners_px, -1, 0), axis=1)))
                     / 6 for o in obs]
            got = refine_edge_fit_many(img, [o.corners_px for o in obs], cells, cam.K, cam.D)
            for o, cell, g in zip(obs, cells, got, strict=True):
                _assert_fits_equal(g, _reference_edge_fit(img, o.corners_px, cell, cam.K, cam.D))
                n += g is not None
    assert n >= 20


@pytest.mark.parametrize("cell_px", [1.0, 3.0, 20.0])  # window half-widths 1.5, 2.1, 6 px
def test_vectorised_edge_fit_equals_reference_without_lens_and_per_marker_failures(cell_px):
    """Without K/D, markers of different window sizes in one call; a degenerate box (two
    equal corners) and one on a flat patch (no edges) fail alone (None), the others match
    the reference and the single-marker call."""
    rng = np.random.default_rng(4)
    img, exp = _render_marker((0.3, 0.6))
    img = np.clip(cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
                  + rng.normal(0, 3.0, img.shape), 0, 255).astype(np.uint8)
    img[:60, :60] = 200  # a flat patch: no edge anywhere
    rough = exp + rng.uniform(-0.6, 0.6, exp.shape)
    flat = np.array([[5.0, 5.0], [40.0, 5.0], [40.0, 40.0], [5.0, 40.0]])
    degenerate = rough.copy()
    degenerate[1] = degenerate[0]
    batch = [rough, degenerate, flat, rough + 0.2]
    cells = [cell_px, cell_px, cell_px, 20.0]
    got = refine_edge_fit_many(img, batch, cells)
    assert got[1] is None and got[2] is None
    assert got[0] is not None and got[3] is not None
    for c, cell, g in zip(batch, cells, got, strict=True):
        _assert_fits_equal(g, _reference_edge_fit(img, c, cell))
    single = refine_edge_fit(img, rough, cell_px)
    np.testing.assert_allclose(single[0], got[0][0], rtol=0, atol=1e-12)
    assert refine_edge_fit_many(img, [], []) == []


def test_edge_fit_of_very_many_markers_in_one_image():
    """More edge samples than cv2.remap takes in one map (SHRT_MAX rows) are sampled in
    pieces: the same fits as one marker at a time."""
    img, exp = _render_marker((0.2, 0.4))
    img = cv2.GaussianBlur(img, (0, 0), 0.7)
    batch = [exp + 0.01 * k for k in range(150)]  # 150 x 4 sides x 60 samples = 36000 rows
    got = refine_edge_fit_many(img, batch, [20.0] * len(batch))
    for c, g in zip(batch[::37], got[::37], strict=True):
        _assert_fits_equal(g, _reference_edge_fit(img, c, 20.0))


@pytest.mark.parametrize("length", [4, 8, 12])
def test_edge_blur_reads_the_half_length_of_a_box_motion_blur(length):
    """A box blur of length L across two sides adds L^2 / 12 to the variance of their edge
    ramp: edge_blur (sqrt(3) x the widest ramp's rms width) becomes
    sqrt(sharp^2 + (L / 2)^2), whatever the sharp ramp was."""
    from vispos.vision.detection import edge_blur

    img, exp = _render_marker()
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7)
    cell = 20.0
    sharp = edge_blur(img, exp, cell)
    assert 0.5 < sharp < 2.0  # the optics' 0.7 px Gaussian: sqrt(3) x ~0.75 px
    moved = cv2.blur(img, (length, 1), borderType=cv2.BORDER_REPLICATE)  # horizontal motion
    assert edge_blur(moved, exp, cell) == pytest.approx(np.hypot(sharp, length / 2.0), rel=0.12)
    # the observation carries it, with the edge fit's search half-window
    (o,) = MarkerDetector("DICT_4X4_50", [7], "edge_fit").detect(
        np.clip(moved, 0, 255).astype(np.uint8), 0.0, "left")
    assert o.edge_blur_px == pytest.approx(np.hypot(sharp, length / 2.0), rel=0.15)
    assert o.edge_window_px == pytest.approx(6.0)  # 0.7 cells, at most 6 px
    (raw,) = MarkerDetector("DICT_4X4_50", [7], "none").detect(
        np.clip(moved, 0, 255).astype(np.uint8), 0.0, "left")
    assert raw.edge_blur_px is None


def test_edge_blur_of_sharp_independent_renders_stays_below_the_onset(sample_quay):
    """The independent renderer's markers (2 fps, no motion blur, a textured wall right
    beyond the quiet zone) at every range: the ramp stays well inside the edge fit's
    window, so the motion-blur term never fires (measured: at most 0.39 of the window)."""
    from vispos.config import load_config
    from vispos.fixes.maker import FixSettings
    from vispos.geometry import Rig
    from vispos.io.sources import RecordingSource

    rec = sample_quay
    cfg = load_config(rec / "rig.json")
    rig = Rig.from_config(cfg)
    det = MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), "edge_fit",
                         intrinsics={c.name: (c.K, c.D) for c in rig.cameras})
    fs = FixSettings.from_config(cfg)
    ratios = []
    for fr in list(RecordingSource(rec))[::2]:
        for cam, img in ((rig.left, fr.left), (rig.right, fr.right)):
            for o in det.detect(img, fr.t_s, cam.name):
                ratios.append(o.edge_blur_px / o.edge_window_px)
                assert fs.blur_sigma_px(o) == 0.0
    assert len(ratios) > 50
    assert max(ratios) < 0.6


def test_edge_blur_of_many_markers_equals_one_at_a_time():
    """Markers of different sizes in one image (different windows): the vectorised call
    gives each marker what the single call gives it."""
    from vispos.vision.detection import edge_blur, edge_blur_many

    img, exp = _render_marker()
    img = cv2.blur(cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7), (7, 1))
    small = (exp - exp.mean(axis=0)) * 0.5 + exp.mean(axis=0)  # not a marker: a smaller quad
    cells = [20.0, 3.0]
    many = edge_blur_many(img, [exp, small], cells)
    one = [edge_blur(img, exp, cells[0]), edge_blur(img, small, cells[1])]
    np.testing.assert_allclose(many, one, rtol=1e-12, equal_nan=True)
    assert np.isfinite(many[0])
    assert edge_blur_many(img, [], []) == []


def test_edge_measures_of_many_markers_equal_the_single_calls_bit_for_bit():
    """Blur and border contrast of several markers in one remap (the pipeline's path) are
    exactly edge_blur's and border_contrast's one marker at a time, for markers of varied
    sizes, orientations and cells (seeded), including ones partly off the image."""
    from vispos.vision.detection import border_contrast, edge_blur, edge_measures_many

    img, exp = _render_marker()
    img = cv2.blur(cv2.GaussianBlur(img.astype(np.float32), (0, 0), 0.7), (7, 1))
    img = np.clip(img, 0, 255).astype(np.uint8)
    rng = np.random.default_rng(7)
    centre = exp.mean(axis=0)
    quads = [exp]
    for _ in range(7):
        ang = rng.uniform(-0.5, 0.5)
        R = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
        q = (exp - centre) @ R.T * rng.uniform(0.3, 1.2) + centre + rng.uniform(-40, 40, 2)
        quads.append(q + rng.normal(0.0, 0.7, q.shape))
    quads.append(exp + [img.shape[1] * 0.8, 0.0])  # partly outside: border replicated
    cells = list(rng.uniform(1.0, 25.0, len(quads)))
    blurs, contrasts = edge_measures_many(img, quads, cells)
    for q, c, b, k in zip(quads, cells, blurs, contrasts, strict=True):
        one_b, one_k = edge_blur(img, q, c), border_contrast(img, q, c)
        assert (b == one_b) or (np.isnan(b) and np.isnan(one_b))
        assert k == one_k
    assert len({round(k, 6) for k in contrasts}) > 3  # the quads read different points
    assert edge_measures_many(img, [], []) == ([], [])


def test_median_rows_equals_numpy_median():
    """The border contrast's median from one sort equals np.median row by row, with ties
    (grey-level differences are integers), fractions, odd lengths and non-finite rows."""
    from vispos.vision.detection import _median_rows

    rng = np.random.default_rng(3)
    cases = [rng.integers(-40, 40, (6, 32)).astype(float), rng.normal(0, 30, (5, 32)),
             rng.normal(0, 1, (3, 7)), np.array([[1.0, np.nan, 2.0, 3.0], [np.inf, 1.0, 2.0, 3.0]])]
    for a in cases:
        want = np.median(a, axis=1)
        got = np.array(_median_rows(a))
        assert np.array_equal(got, want, equal_nan=True)


@pytest.mark.parametrize("name", ["DICT_ARUCO_MIP_36h12", "DICT_APRILTAG_36h11", "DICT_5X5_100"])
def test_every_configurable_dictionary_is_detected_with_edge_fit_corners(name):
    """A marker of each kind OpenCV generates (6x6-cell AprilTag 36h11 and ArUco MIP 36h12,
    another bit count) is found by id with sub-pixel corners: a rig description may name any
    dictionary in config.ARUCO_DICTIONARIES."""
    from vispos.config import ARUCO_DICTIONARIES

    assert name in ARUCO_DICTIONARIES
    d = make_dictionary(name)
    cells = d.markerSize + 2
    cell = 16
    side = cells * cell
    scale = 8
    big = np.full((400 * scale, 400 * scale), 255, np.uint8)
    big[80 * scale:(80 + side) * scale, 90 * scale:(90 + side) * scale] = \
        cv2.aruco.generateImageMarker(d, 11, side * scale)
    img = cv2.resize(big, (400, 400), interpolation=cv2.INTER_AREA)
    exp = np.array([[90, 80], [90 + side, 80], [90 + side, 80 + side], [90, 80 + side]], float) - 0.5
    (o,) = MarkerDetector(name, [11], "edge_fit").detect(img, 0.0, "left")
    assert o.marker_id == 11
    assert np.abs(o.corners_px - exp).max() < 0.1


@pytest.mark.parametrize("spelling, canon", [
    ("DICT_6X6_250", "DICT_6X6_250"), ("6x6_250", "DICT_6X6_250"),
    ("dict_5x5_1000", "DICT_5X5_1000"), ("apriltag_36h11", "DICT_APRILTAG_36h11"),
    ("DICT_APRILTAG_36H11", "DICT_APRILTAG_36h11"), (" aruco_mip_36h12 ", "DICT_ARUCO_MIP_36h12"),
])
def test_dictionary_names_are_taken_in_any_spelling(spelling, canon):
    from vispos.vision.dictionaries import canonical_dictionary, dictionary_size

    assert canonical_dictionary(spelling) == canon
    # the same OpenCV dictionary as its own constant
    want = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, canon))
    assert np.array_equal(make_dictionary(spelling).bytesList, want.bytesList)
    assert dictionary_size(spelling) == want.bytesList.shape[0]


def test_unknown_dictionary_names_the_allowed_values():
    with pytest.raises(ValueError, match=r"unknown ArUco dictionary 'DICT_9X9_50'.*DICT_4X4_50"):
        make_dictionary("DICT_9X9_50")
    with pytest.raises(ValueError, match="unknown ArUco dictionary"):
        MarkerDetector("tag36h11_typo", [1])


def _one_marker_image(dictionary="DICT_4X4_50", mid=7):
    d = make_dictionary(dictionary)
    img = np.full((240, 320), 255, np.uint8)
    img[60:180, 100:220] = cv2.aruco.generateImageMarker(d, mid, 120)
    return img


def test_colour_and_16_bit_images_give_the_gray_result():
    """A user hands the detector what cv2.imread returns (BGR), a PNG with alpha or a 16-bit
    camera frame: the same markers and corners as the 8-bit gray image."""
    gray = _one_marker_image()
    (want,) = MarkerDetector("DICT_4X4_50", [7]).detect(gray, 0.0, "left")
    layouts = {
        "bgr": cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR),
        "bgra": cv2.cvtColor(gray, cv2.COLOR_GRAY2BGRA),
        "gray_hw1": gray[:, :, None],
        "gray16": gray.astype(np.uint16) * 257,
    }
    for name, img in layouts.items():
        (got,) = MarkerDetector("DICT_4X4_50", [7]).detect(img, 0.0, "left")
        assert got.marker_id == 7, name
        assert np.abs(got.corners_px - want.corners_px).max() < 1e-9, name


@pytest.mark.parametrize("bad", [np.zeros((10, 10), np.float32), np.zeros((10, 10, 2), np.uint8),
                                 np.zeros((0, 0), np.uint8), np.zeros((10, 10), np.int16)])
def test_unusable_image_layouts_are_a_clear_error(bad):
    from vispos.vision.detection import gray8

    with pytest.raises(ValueError, match="image must be 8- or 16-bit gray, BGR or BGRA"):
        gray8(bad)
    with pytest.raises(ValueError, match="image must be"):
        MarkerDetector("DICT_4X4_50", [7]).detect(bad, 0.0, "left")


def test_edge_fit_for_a_camera_without_intrinsics_is_an_error():
    """Intrinsics given for 'left' only: asking for 'right' must not silently fit in pixels."""
    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    det = MarkerDetector("DICT_4X4_50", [7], intrinsics={"left": (K, np.zeros(5))})
    img = _one_marker_image()
    assert [o.marker_id for o in det.detect(img, 0.0, "left")] == [7]
    with pytest.raises(ValueError, match=r"no intrinsics for camera 'right' \(have: left\)"):
        det.detect(img, 0.0, "right")


def test_sampling_a_point_list_longer_than_opencv_maps_allow():
    # 30 markers' edge points in one flat list are > SHRT_MAX points: cv2.remap refused the
    # one-row map ("dst.cols < SHRT_MAX"); sampled in rows, every point is the bilinear value
    from vispos.vision.detection import _sample

    rng = np.random.default_rng(7)
    image = rng.integers(0, 256, (64, 80), dtype=np.uint8)
    n = 40_000
    px = rng.uniform(0.0, 79.0, n).astype(np.float32)
    py = rng.uniform(0.0, 63.0, n).astype(np.float32)
    got = _sample(image, px, py)
    x0, y0 = np.floor(px).astype(int), np.floor(py).astype(int)
    fx, fy = px - x0, py - y0
    im = image.astype(float)
    x1, y1 = np.minimum(x0 + 1, 79), np.minimum(y0 + 1, 63)
    want = ((1 - fy) * ((1 - fx) * im[y0, x0] + fx * im[y0, x1])
            + fy * ((1 - fx) * im[y1, x0] + fx * im[y1, x1]))
    assert got.shape == (n,)
    assert np.abs(got - want).max() < 0.02 * 255  # OpenCV's 5-bit interpolation weights
    # the first points as one short row give the same numbers as in the long list
    np.testing.assert_array_equal(_sample(image, px[:100], py[:100]), got[:100])
