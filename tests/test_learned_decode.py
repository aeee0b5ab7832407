"""The learned detector's fast paths (vispos/vision/learned.py): proposals from the logits, the cached
cell-model solve of decode_quad and the ArUco limits on the upscaled crop, each checked against
a plain reference written here or against markers drawn with known corners."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vispos.vision.detection import MarkerDetector, make_dictionary
from vispos.vision.learned import LearnedDetector, Proposal, cell_fit, proposals_from_maps


def _reference_proposals(heat_logit, log_side, threshold, max_proposals):
    """Sigmoid of the whole map, 3x3 local maxima by explicit loops, best first."""
    p = 1.0 / (1.0 + np.exp(-heat_logit.astype(np.float64)))
    h, w = p.shape
    out = []
    for y in range(h):
        for x in range(w):
            nb = p[max(0, y - 1):y + 2, max(0, x - 1):x + 2]
            if p[y, x] >= threshold and p[y, x] >= nb.max():
                out.append((-p[y, x], y, x))
    out.sort()
    return [(8 * x + 0.5, 8 * y + 0.5, float(np.clip(np.exp(log_side[y, x]) * 8, 4, 400)), -q)
            for q, y, x in out[:max_proposals]]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_proposals_from_logits_equal_the_sigmoid_map_reference(seed):
    rng = np.random.default_rng(seed)
    heat = cv2.GaussianBlur(rng.normal(-2.0, 2.5, (40, 52)).astype(np.float32), (0, 0), 1.2)
    heat[5, 7] = 30.0  # saturated: p rounds to 1
    log_side = rng.normal(0.5, 0.4, heat.shape).astype(np.float32)
    for threshold, k in ((0.3, 8), (0.05, 50), (0.9, 3)):
        got = [(q.x_px, q.y_px, q.side_px, q.score)
               for q in proposals_from_maps(heat, log_side, threshold, k)]
        ref = _reference_proposals(heat, log_side, threshold, k)
        assert len(got) == len(ref) > 0
        for g, r in zip(got, ref, strict=True):
            assert g[:2] == r[:2]
            assert g[2:] == pytest.approx(r[2:], rel=1e-6)


def _drawn_marker(mid=1, side=14.0, angle_deg=0.0, at=(300.0, 200.0), scale=10, seed=0):
    """A gray image with one marker (side px, rotated by angle_deg, white ring of one cell)
    drawn at 10x and area-averaged down, and its exact corners (OpenCV pixel centres)."""
    rng = np.random.default_rng(seed)
    h, w = 400, 600
    big = np.full((h * scale, w * scale), 150, np.uint8)
    n = int(round(side * scale))
    q = n // 6
    mk = cv2.aruco.generateImageMarker(make_dictionary("DICT_4X4_50"), mid, n, borderBits=1)
    tile = np.full((n + 2 * q, n + 2 * q), 235, np.uint8)
    tile[q:q + n, q:q + n] = np.where(mk > 127, 235, 20)
    mid_t = (n + 2 * q - 1) / 2
    A = cv2.getRotationMatrix2D((mid_t, mid_t), -angle_deg, 1.0)
    A[:, 2] += [(at[0] + 0.5) * scale - 0.5 - mid_t, (at[1] + 0.5) * scale - 0.5 - mid_t]
    inside = cv2.warpAffine(np.full_like(tile, 255), A, (w * scale, h * scale),
                            flags=cv2.INTER_NEAREST)
    big = np.where(inside > 0, cv2.warpAffine(tile, A, (w * scale, h * scale)), big)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, 1.5, (h, w))
    local = np.array([[q, q], [q + n, q], [q + n, q + n], [q, q + n]], float) - 0.5
    corners = local @ A[:, :2].T + A[:, 2]
    return np.clip(img, 0, 255).astype(np.uint8), (corners + 0.5) / scale - 0.5


def test_cell_fit_solve_equals_a_plain_least_squares_of_the_model():
    """cell_fit's cached pseudo-inverse solve: the same bits and residual as an explicit
    alternating least squares of mean = a + b * (K_beta * T) written out here."""
    img, exp = _drawn_marker(mid=7, side=24.0)
    rms, b, t, beta = cell_fit(img, exp, 4)
    bits = make_dictionary("DICT_4X4_50").getBitsFromByteList(
        make_dictionary("DICT_4X4_50").bytesList[7:8], 4).reshape(4, 4)
    assert np.array_equal((t > 0.5).reshape(4, 4), bits > 0)
    assert 150 < b < 230 and rms < 0.1 * b
    # reference: the same model solved with np.linalg.lstsq at the returned beta
    ext, k = 8, 8
    dst = np.array([[k, k], [7 * k, k], [7 * k, 7 * k], [k, 7 * k]], np.float32)
    H = cv2.getPerspectiveTransform(exp.astype(np.float32), dst)
    v = cv2.warpPerspective(img, H, (64, 64), flags=cv2.INTER_LINEAR,
                            borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    v = v.reshape(8, 8, 8, 8).mean(axis=(1, 3)).ravel()
    k1 = np.zeros((ext, ext))
    for i in range(ext):
        for d, wgt in ((-1, beta), (0, 1 - 2 * beta), (1, beta)):
            k1[i, min(max(i + d, 0), ext - 1)] += wgt
    M = np.kron(k1, k1)
    T = np.ones((ext, ext))
    T[1:-1, 1:-1] = 0
    T = T.ravel()
    U = np.array([y * ext + x for y in range(2, 6) for x in range(2, 6)])
    obs = np.array([1 <= y <= 6 and 1 <= x <= 6 for y in range(ext) for x in range(ext)])
    border = np.array([(1 <= y <= 6 and 1 <= x <= 6) and not (2 <= y <= 5 and 2 <= x <= 5)
                       for y in range(ext) for x in range(ext)])
    a_ = float(np.median(v[border]))
    b_ = float(np.median(v[T > 0.5])) - a_
    for _ in range(3):
        tt = np.linalg.lstsq(M[:, U][obs], (v[obs] - a_) / b_ - (M @ T)[obs], rcond=None)[0]
        Tf = T.copy()
        Tf[U] = np.clip(tt, 0, 1)
        G = np.column_stack([np.ones(obs.sum()), (M @ Tf)[obs]])
        a_, b_ = np.linalg.lstsq(G, v[obs], rcond=None)[0]
    Tf = T.copy()
    Tf[U] = tt
    rms_ref = float(np.sqrt(np.mean((v[obs] - (a_ + b_ * (M @ Tf)[obs])) ** 2)))
    assert np.allclose(t, tt, atol=1e-9)
    assert b == pytest.approx(b_, rel=1e-9) and rms == pytest.approx(rms_ref, rel=1e-9)


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 45.0])
@pytest.mark.parametrize("side_px", [13.0, 16.0])
def test_markers_just_above_min_size_decode_at_any_rotation(angle_deg, side_px):
    """ArUco's minimum contour length on the crop follows min_marker_px: a 45-degree marker's
    contour has 1/sqrt(2) points per px of side, so it must still pass just above the limit
    (min_marker_px 12 here)."""
    learned = LearnedDetector(MarkerDetector("DICT_4X4_50", [1, 2]), min_marker_px=12.0)
    img, exp = _drawn_marker(side=side_px, angle_deg=angle_deg)
    c = exp.mean(axis=0)
    o = learned.decode(img, Proposal(c[0] + 2.0, c[1] - 2.0, side_px, 0.9), 0.0, "left")
    assert o is not None and o.marker_id == 1
    assert np.abs(o.corners_px - exp).max() < 0.25


@pytest.mark.parametrize("size_error", [0.6, 1.0, 1.5])
def test_decoding_tolerates_the_networks_side_errors(size_error):
    """Proposed sides of decoded bench markers are 0.54-1.27 of the true side: crop,
    upscale and the rejected-quad size window must still find the marker."""
    learned = LearnedDetector(MarkerDetector("DICT_4X4_50", [1, 2]))
    img, exp = _drawn_marker(mid=2, side=15.0, angle_deg=10.0)
    c = exp.mean(axis=0)
    o = learned.decode(img, Proposal(c[0] - 3.0, c[1] + 2.0, 15.0 * size_error, 0.9), 0.0, "left")
    assert o is not None and o.marker_id == 2
    assert np.abs(o.corners_px - exp).max() < 0.3
