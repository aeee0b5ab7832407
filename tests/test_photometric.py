"""The photometric corner fit (vispos/vision/photometric.py) on markers drawn at 16x and
area-averaged down: exact corners known in OpenCV's pixel-centre convention."""

import dataclasses

import cv2
import numpy as np
import pytest

from vispos.fixes.noise import FixSettings
from vispos.records import MarkerObservation
from vispos.vision.detection import MarkerDetector
from vispos.vision.dictionaries import make_dictionary
from vispos.vision.photometric import marker_cells, refine_photometric

MID = 7
SUPER = 16


def _bits(mid=MID):
    d = make_dictionary("DICT_4X4_50")
    return d.getBitsFromByteList(d.bytesList[mid:mid + 1], d.markerSize)


def _render(side_px, shift, blur_px, noise=1.0, rng=None, rot90=0, correlated=0.0):
    """A 64 x 64 image of marker MID, ``side_px`` a side at (20, 22) + ``shift`` px, drawn at
    16x and area-averaged (the pixel's own area), blurred by a Gaussian of ``blur_px``,
    grey levels 40..190 with white noise ``noise`` (or noise blurred by ``correlated`` px:
    neighbours correlated), turned by ``rot90`` quarter turns; (image, exact 4x2 corners in
    the marker's own order)."""
    d = make_dictionary("DICT_4X4_50")
    n = 64 * SUPER
    big = np.full((n, n), 255, np.uint8)
    mk = cv2.aruco.generateImageMarker(d, MID, int(round(side_px * SUPER)))
    s = mk.shape[0]
    ox, oy = int(round((20 + shift[0]) * SUPER)), int(round((22 + shift[1]) * SUPER))
    big[oy:oy + s, ox:ox + s] = mk
    # a big-image edge at X (between its pixels X - 1 and X) is x = X / SUPER - 0.5
    x0, y0, e = ox / SUPER - 0.5, oy / SUPER - 0.5, s / SUPER
    exact = np.array([[x0, y0], [x0 + e, y0], [x0 + e, y0 + e], [x0, y0 + e]])
    img = cv2.resize(big, (64, 64), interpolation=cv2.INTER_AREA).astype(np.float64)
    if blur_px > 0.0:  # 0: a sharp renderer, the pixel's area alone
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img = 40.0 + img * (150.0 / 255.0)
    if rng is not None:
        z = rng.normal(0.0, 1.0, img.shape)
        if correlated > 0.0:
            z = cv2.GaussianBlur(z, (0, 0), correlated)
            z /= z.std()
        img += noise * z
    for _ in range(rot90 % 4):  # a quarter turn clockwise: (x, y) -> (63 - y, x)
        img = np.rot90(img, -1)
        exact = np.stack([63.0 - exact[:, 1], exact[:, 0]], axis=1)  # each corner keeps its index
    return np.clip(np.round(img), 0, 255).astype(np.uint8), exact


def _edge_fit(img):
    det = MarkerDetector("DICT_4X4_50", [MID], "edge_fit", min_marker_px=4, photometric_max_side_px=0)
    (o,) = det.detect(img, 0.0, "left")
    return o.corners_px


@pytest.mark.parametrize("side,blur", [(12, 0.6), (16, 0.5), (18, 0.8), (20, 1.0), (24, 0.8), (24, 1.3), (20, 0.0)])
def test_the_fit_finds_exact_corners_where_the_edge_fit_leans(side, blur):
    """Sub-pixel shifts of one marker, seeded noise: the photometric corners are within
    0.1 px of the exact ones and their rms over the shifts under 0.05 px (measured
    0.005-0.03), closer than the edge fit's they start from, and the fitted blur is the
    drawn one (within 25 %; the pixel's area is modelled apart)."""
    rng = np.random.default_rng(side * 10 + int(10 * blur))
    errs, start = [], []
    for shift in [(0.0, 0.0), (0.25, 0.5), (0.625, 0.125), (0.375, 0.875)]:
        img, exact = _render(side, shift, blur, rng=rng)
        c0 = _edge_fit(img)
        fit = refine_photometric(img, c0, marker_cells(_bits()))
        assert fit is not None
        errs.append(fit.corners_px - exact)
        start.append(c0 - exact)
        if blur >= 0.8:  # (a sampled kernel of a smaller sigma is narrower than its sigma)
            assert fit.blur_px == pytest.approx(blur, rel=0.25)
        assert fit.contrast == pytest.approx(150.0, rel=0.1)
    errs = np.array(errs)
    assert np.abs(errs).max() < 0.1
    assert np.sqrt(np.mean(errs ** 2)) < 0.05
    assert np.sqrt(np.mean(np.array(start) ** 2)) > np.sqrt(np.mean(errs ** 2))


@pytest.mark.parametrize("turns", [1, 2, 3])
def test_the_fit_reads_the_pattern_in_the_markers_own_corner_order(turns):
    """A marker turned in the image: ArUco returns its corners in the marker's own order,
    and the fit, which lays the id's bits along that order, converges on the exact ones."""
    img, exact = _render(18, (0.3, 0.6), 0.7, rng=np.random.default_rng(turns), rot90=turns)
    c0 = _edge_fit(img)
    assert np.abs(c0 - exact).max() < 0.5  # the same corner order as the exact one
    fit = refine_photometric(img, c0, marker_cells(_bits()))
    assert fit is not None
    assert np.abs(fit.corners_px - exact).max() < 0.05


def test_the_fit_refuses_what_is_not_the_marker():
    """The wrong pattern (another id's bits: the model cannot fit the image) moves the corners
    off or fails, and a flat patch has no contrast: both None (the edge fit's corners stand)
    or, where the wrong pattern still converges, its own sigma says it fits badly."""
    img, _ = _render(20, (0.2, 0.4), 0.7, rng=np.random.default_rng(3))
    c0 = _edge_fit(img)
    good = refine_photometric(img, c0, marker_cells(_bits()))
    wrong = refine_photometric(img, c0, marker_cells(_bits(MID + 1)))
    assert good is not None
    assert wrong is None or wrong.sigma_px > 3.0 * good.sigma_px
    flat = np.full_like(img, 120)
    assert refine_photometric(flat, c0, marker_cells(_bits())) is None


@pytest.mark.parametrize("correlated", [0.0, 1.0])
def test_the_fits_sigma_is_what_its_corners_scatter(correlated):
    """40 seeded renders (those ArUco finds) at 16 px with noise of 4 grey levels, white or correlated between
    neighbours (blurred by 1 px): rms(corner error / the fit's own sigma) within [0.6, 1.6]
    (the correlation factor: without it correlated noise would be overclaimed 2-3x)."""
    rng = np.random.default_rng(11 + int(correlated))
    z = []
    for _ in range(40):
        img, exact = _render(16, rng.uniform(0.0, 1.0, 2), 0.7, noise=4.0, rng=rng, correlated=correlated)
        det = MarkerDetector("DICT_4X4_50", [MID], "edge_fit", min_marker_px=4, photometric_max_side_px=0)
        found = det.detect(img, 0.0, "left")
        if not found:  # (ArUco misses a few of these noisy renders)
            continue
        fit = refine_photometric(img, found[0].corners_px, marker_cells(_bits()))
        assert fit is not None
        z.append((fit.corners_px - exact) / fit.sigma_px)
        assert np.allclose(np.diag(fit.correlation), 1.0)
    assert len(z) >= 30
    assert 0.6 < np.sqrt(np.mean(np.array(z) ** 2)) < 1.6


def test_the_detector_fits_small_markers_only_and_counts_them():
    """Within ``photometric_max_side_px`` the observation carries the fit's corners, sigma and
    correlation; above it (or with 0) the edge fit's, and no sigma of its own."""
    img, exact = _render(20, (0.4, 0.1), 0.8, rng=np.random.default_rng(5))
    on = MarkerDetector("DICT_4X4_50", [MID], "edge_fit", min_marker_px=4, photometric_max_side_px=30)
    (o,) = on.detect(img, 0.0, "left")
    assert on.stats.photometric == 1 and on.stats.photometric_fallbacks == 0
    assert o.corner_fit_sigma_px is not None and o.corner_fit_correlation.shape == (8, 8)
    assert np.abs(o.corners_px - exact).max() < 0.05
    for limit in (0, 15):
        off = MarkerDetector("DICT_4X4_50", [MID], "edge_fit", min_marker_px=4,
                             photometric_max_side_px=limit)
        (p,) = off.detect(img, 0.0, "left")
        assert p.corner_fit_sigma_px is None and off.stats.photometric == 0
        assert np.array_equal(p.corners_px, _edge_fit(img))


def test_the_noise_model_takes_a_fits_own_sigma_once_the_camera_confirms_it():
    """A photometric observation's corner sigma is its fit's once the camera's photometric
    mono residuals are learned (``corner_sigma_sys_px``: then the larger of the two, and for a
    mono fix at least ``corner_sigma_min_px``); before, at least the edge fit's model. Its correlation is the
    fit's where the fit's sigma stands or the camera's or the marker's fits scale it (its
    covariance scaled as a whole; with ``photometric_scale_factor`` 1 its scale mode too:
    tests/test_scale_mode.py); an edge-fit observation keeps the edge model."""
    fs = FixSettings.defaults(photometric_scale_factor=1.0)
    c = np.array([[10.0, 10.0], [26.0, 10.0], [26.0, 26.0], [10.0, 26.0]])
    rng = np.random.default_rng(2)
    A = rng.normal(size=(8, 8))
    cov = A @ A.T + 8 * np.eye(8)
    corr = cov / np.sqrt(np.outer(np.diag(cov), np.diag(cov)))
    kw = dict(edge_contrast=120.0, edge_blur_px=1.0, edge_window_px=2.0)
    edge = MarkerObservation(0.0, "left", MID, c, 0.02, **kw)
    fresh = MarkerObservation(0.0, "left", MID, c, 0.02, corner_fit_sigma_px=0.041,
                              corner_fit_correlation=corr, **kw)
    learned = MarkerObservation(0.0, "left", MID, c, 0.02, corner_fit_sigma_px=0.041,
                                corner_fit_correlation=corr, corner_sigma_sys_px=0.035, **kw)
    worse = MarkerObservation(0.0, "left", MID, c, 0.02, corner_fit_sigma_px=0.041,
                              corner_fit_correlation=corr, corner_sigma_sys_px=0.06, **kw)
    tiny = MarkerObservation(0.0, "left", MID, c, 0.02, corner_fit_sigma_px=0.001,
                             corner_fit_correlation=corr, corner_sigma_sys_px=0.001, **kw)
    assert fs.sigma_px(edge) > 0.05  # the edge fit's model: 5 x w and more
    assert fs.sigma_px(fresh) == pytest.approx(fs.sigma_px(edge))
    assert fs.sigma_px(learned) == pytest.approx(0.041)
    assert fs.sigma_px(worse) == pytest.approx(0.06)
    assert fs.sigma_px(tiny) == pytest.approx(0.001)  # stereo and multi: the fit's shifts
    assert fs.sigma_px(tiny, mono=True) == pytest.approx(fs.corner_sigma_min_px)  # a square's scale
    assert fs.sigma_px(learned, mono=True) == pytest.approx(0.041)
    assert fs.sigma_px(edge, mono=True) == fs.sigma_px(edge)
    scaled = dataclasses.replace(worse, corner_sigma_fit_scale=1.5)
    S = fs.corner_correlation([learned, edge, fresh, worse, scaled])
    assert np.allclose(S[0], corr)
    assert not np.allclose(S[1], corr)
    assert np.allclose(S[2], np.eye(8), atol=0.1)  # the edge model's sigma, mostly independent
    # the camera's fits (0.06 px against the fit's 0.041) and the marker's own (x1.5 in
    # variance) scale the fit's covariance as a whole: its correlation stands
    assert np.allclose(S[3], corr) and np.allclose(S[4], corr)
    assert not fs.residual_speaks_for(learned) and fs.residual_speaks_for(edge)


def test_a_cameras_photometric_residuals_are_learned_apart():
    """Mono residuals of photometric corners go into their camera's own running mean, as a
    ratio to the fit's own sigma (2 x residual / sigma; its rms once residual_min_fixes are
    in), not into the edge fit's learned sigma, and come back on that camera's photometric
    observations only, each as that ratio times its own sigma."""
    from vispos.config import builtin_config_path, load_config
    from vispos.fixes.maker import FixMaker
    from vispos.geometry import Rig

    cfg = load_config(builtin_config_path("thesis"))
    fm = FixMaker(Rig.from_config(cfg), FixSettings.from_config(cfg))
    c = np.array([[10.0, 10.0], [26.0, 10.0], [26.0, 26.0], [10.0, 26.0]])
    photo = MarkerObservation(0.0, "left", MID, c, 0.02, edge_contrast=120.0, edge_blur_px=1.0,
                              edge_window_px=2.0, corner_fit_sigma_px=0.04,
                              corner_fit_correlation=np.eye(8))
    edge = MarkerObservation(0.0, "left", MID, c, 0.02, edge_contrast=120.0, edge_blur_px=1.0,
                             edge_window_px=2.0)
    n = fm.s.residual_min_fixes
    for _ in range(n - 1):
        fm.learn_residual_sigma(photo, 0.03)
    assert fm.residual_fit_scale("left") is None
    fm.learn_residual_sigma(photo, 0.03)
    # 2 x 0.03 px of residual over the fit's own 0.04: its corners err 1.5 x their claim
    assert fm.residual_fit_scale("left") == pytest.approx(1.5)
    assert fm.residual_sigma_px("left") is None  # the edge fit's: nothing learned
    assert fm.residual_fit_scale("right") is None
    # a ratio, not a level: a fit claiming 0.02 px (a nearer, brighter marker) is raised to
    # 1.5 x its own claim, not to the 0.06 px of the fits it was learned from
    near = dataclasses.replace(photo, corner_fit_sigma_px=0.02)
    p, e, q = fm.with_residual_sigma([photo, edge, near])
    assert p.corner_sigma_sys_px == pytest.approx(0.06) and e.corner_sigma_sys_px is None
    assert q.corner_sigma_sys_px == pytest.approx(0.03)
    assert fm.s.sigma_px(p) == pytest.approx(0.06) and fm.s.sigma_px(q) == pytest.approx(0.03)


def test_a_fit_that_leaves_the_edge_fit_is_put_back():
    """The photometric corners are kept only within the 99.9 % chi-square (8 dof) of the edge
    fit's and both sigmas: a fit 0.05 px off agrees; one whose corners moved 2 px (veiling
    glare across the marker, an occluder) is put back to the edge fit's corners and noise
    model by the FixMaker, and counted."""
    from vispos.config import builtin_config_path, load_config
    from vispos.fixes.maker import FixMaker
    from vispos.geometry import Rig

    cfg = load_config(builtin_config_path("thesis"))
    fm = FixMaker(Rig.from_config(cfg), FixSettings.from_config(cfg))
    edge = np.array([[10.0, 10.0], [26.0, 10.0], [26.0, 26.0], [10.0, 26.0]])
    kw = dict(edge_contrast=120.0, edge_blur_px=1.0, edge_window_px=2.0,
              corner_fit_sigma_px=0.02, corner_fit_correlation=np.eye(8), edge_corners_px=edge)
    near = MarkerObservation(0.0, "left", MID, edge + 0.05, 0.02, **kw)
    far = MarkerObservation(0.0, "left", MID, edge + [[2.0, 0.0], [2.0, 0.0], [0.0, 0.0], [0.0, 0.0]],
                            0.02, **kw)
    assert fm.s.photometric_agrees(near) and not fm.s.photometric_agrees(far)
    a, b = fm.photometric_checked([near, far])
    assert a is near
    assert np.array_equal(b.corners_px, edge) and b.corner_fit_sigma_px is None
    assert b.edge_corners_px is None and fm.photometric_rejected == 1
    assert fm.s.sigma_px(b) == pytest.approx(fm.s.sigma_px(
        MarkerObservation(0.0, "left", MID, edge, 0.02, edge_contrast=120.0, edge_blur_px=1.0,
                          edge_window_px=2.0)))


def test_the_corners_jacobian_is_the_homographys_own():
    """photometric._corner_jacobian (the fit's covariance maps the homography's to the
    corners' through it): against central differences of the corners computed here from the
    inverse homography, on perspective homographies near a 6-cell marker of 14 px."""
    from vispos.vision.photometric import _corner_jacobian

    rng = np.random.default_rng(4)
    tc = np.array([[0.0, 0.0], [6.0, 0.0], [6.0, 6.0], [0.0, 6.0]])
    for _ in range(10):
        g = np.array([3.0, 0.0, 3.0, 0.0, 3.0, 3.0, 0.0, 0.0]) + rng.normal(0.0, 0.05, 8)
        g[6:] = rng.normal(0.0, 0.02, 2)

        def corners(gg):
            H = np.linalg.inv(np.append(gg, 1.0).reshape(3, 3))
            p = np.column_stack([tc, np.ones(4)]) @ H.T
            return (p[:, :2] / p[:, 2:] * 7.0).ravel()

        num = np.empty((8, 8))
        for k in range(8):
            d = np.zeros(8)
            d[k] = 1e-5
            num[:, k] = (corners(g + d) - corners(g - d)) / 2e-5
        np.testing.assert_allclose(_corner_jacobian(g, tc, 7.0), num, rtol=1e-6, atol=1e-6 * np.abs(num).max())


@pytest.mark.parametrize("photometric", [0, 40])
def test_an_encoded_image_is_refined_as_linear_with_its_gamma(photometric):
    """aruco.image_gamma: a marker written sRGB-like (gamma 2.2) and read as linear changes
    size under either corner fit (the edge fit's square shrinks: the blurred step's gradient
    leans towards the black; the photometric fit's grows: its linear model of the step fits
    the encoded one wider); taken back to linear with its gamma, the corners are where the
    linear image puts them. Mean signed offset of the corners from the marker's centre,
    against the exact (px)."""
    rng = np.random.default_rng(11)
    shrink = {}
    for gamma_detector in (1.0, 2.2, "linear"):
        offs = []
        for k in range(6):
            img, exact = _render(24, (0.13 * k, 0.29 * k), 1.0, noise=0.5, rng=rng)
            if gamma_detector != "linear":  # encoded: 255 (linear / 255)^(1 / 2.2)
                img = np.clip(255.0 * (img / 255.0) ** (1 / 2.2) + 0.5, 0, 255).astype(np.uint8)
            det = MarkerDetector("DICT_4X4_50", [MID], "edge_fit", min_marker_px=4,
                                 photometric_max_side_px=photometric,
                                 image_gamma=1.0 if gamma_detector == "linear" else gamma_detector)
            (o,) = det.detect(img, 0.0, "left")
            assert (o.corner_fit_sigma_px is not None) == (photometric > 0)
            c = exact.mean(axis=0)
            offs.append(np.mean(np.linalg.norm(o.corners_px - c, axis=1) - np.linalg.norm(exact - c, axis=1)))
        shrink[gamma_detector] = float(np.mean(offs))
    assert abs(shrink[1.0]) > 0.1  # read as linear: more than 0.1 px per corner off in size
    assert abs(shrink[2.2] - shrink["linear"]) < 0.04
    assert abs(shrink[2.2]) < 0.05
