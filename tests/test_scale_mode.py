"""A photometric fit's scale mode (all four corners out from the centre together: a square's
size in the image, the mono range): its variance ``aruco.photometric_scale_factor`` times the
fit's, never beyond the edge fit's model's (vispos/fixes/noise.py ``scale_mode``,
``FixSettings.corner_correlation``)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from vispos.config import builtin_config_path, load_config
from vispos.fixes.maker import FixMaker, FixSettings
from vispos.fixes.noise import scale_mode
from vispos.geometry import Rig, ned_from_body_rpy
from vispos.records import MarkerObservation

SQUARE = np.array([[10.0, 10.0], [26.0, 10.0], [26.0, 26.0], [10.0, 26.0]])
KW = dict(edge_contrast=120.0, edge_blur_px=1.0, edge_window_px=2.0)


def _correlation(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(8, 8))
    C = A @ A.T + 8.0 * np.eye(8)
    d = np.sqrt(np.diag(C))
    return C / np.outer(d, d)


def _photometric(corners, fit_sigma=0.02, corr=None, confirmed=True, **fields):
    """A photometric fit's observation; ``confirmed``: its camera's fits have confirmed its
    sigma (``corner_sigma_sys_px``, here the fit's own)."""
    return MarkerObservation(0.0, "left", 1, np.asarray(corners, float), 0.02, **KW,
                             corner_fit_sigma_px=fit_sigma,
                             corner_fit_correlation=np.eye(8) if corr is None else corr,
                             corner_sigma_sys_px=fit_sigma if confirmed else None, **fields)


def test_the_scale_mode_is_each_corner_out_from_the_centre():
    """TL TR BR BL of an axis-aligned square: out along the diagonals, unit length."""
    h = 0.5 / math.sqrt(2.0)
    assert np.allclose(scale_mode(SQUARE), [-h, -h, h, -h, h, h, -h, h])


def test_a_fits_scale_mode_variance_is_raised_by_the_factor_up_to_the_edge_fits():
    """A confirmed fit's scale-mode variance (sigma^2 u^T S u, px^2) is photometric_scale_factor
    (4, the shipped default) times the fit's, at most the edge fit's model's (its sigma squared:
    a small marker's edge-fit corners are independent) and never below the fit's own; every
    mode orthogonal to it (the shifts, the rotation) as the fit's correlation had it. An
    unconfirmed fit (its sigma the edge fit's already), edge-fit corners and a factor of 1 are
    left as they were."""
    corr = _correlation(7)
    fs = FixSettings.defaults()
    own = FixSettings.defaults(photometric_scale_factor=1.0)
    assert fs.photometric_scale_factor == 4.0
    plain = MarkerObservation(0.0, "left", 1, SQUARE, 0.02, **KW)
    s_edge = fs.sigma_px(plain)
    u = scale_mode(SQUARE)
    v_fit = float(u @ corr @ u)  # the fit's scale-mode variance per unit corner variance

    def scale_var(settings, o):
        S = settings.corner_correlation([o])[0]
        return settings.sigma_px(o) ** 2 * float(u @ S @ u), S

    precise = _photometric(SQUARE, 0.02, corr)
    assert 4.0 * 0.02 ** 2 * v_fit < s_edge ** 2
    v, S = scale_var(fs, precise)
    assert v == pytest.approx(4.0 * 0.02 ** 2 * v_fit)
    shift_u = np.tile([1.0, 0.0], 4) / 2.0
    shift_v = np.tile([0.0, 1.0], 4) / 2.0
    rotation = np.array([1.0, -1.0, 1.0, 1.0, -1.0, 1.0, -1.0, -1.0]) / math.sqrt(8.0)
    for w in (shift_u, shift_v, rotation):
        assert abs(w @ u) < 1e-12
        assert w @ S @ w == pytest.approx(w @ corr @ w)
    # nearly as uncertain as the edge fit: raised only to it
    near_edge = _photometric(SQUARE, 0.8 * s_edge / math.sqrt(v_fit), corr)
    assert scale_var(fs, near_edge)[0] == pytest.approx(s_edge ** 2)
    # beyond it already, unconfirmed, edge-fit corners, or a factor of 1: unchanged
    coarse = _photometric(SQUARE, 2.0 * s_edge, corr)
    unconfirmed = _photometric(SQUARE, 0.02, corr, confirmed=False)
    for o in (coarse, unconfirmed, plain):
        assert np.allclose(fs.corner_correlation([o])[0], own.corner_correlation([o])[0])
    assert np.allclose(own.corner_correlation([precise])[0], corr)


def test_the_marker_scale_raises_the_edge_level_with_it():
    """A marker whose own fits scale its variance (``corner_sigma_fit_scale``) has the edge
    level scaled alike: a fit near the edge fit's, its variance doubled by that scale, has
    its scale mode raised to twice the edge fit's, not beyond."""
    fs = FixSettings.defaults()
    plain = MarkerObservation(0.0, "left", 1, SQUARE, 0.02, **KW)
    s_edge = fs.sigma_px(plain)
    scaled = dataclasses.replace(_photometric(SQUARE, 0.8 * s_edge), corner_sigma_fit_scale=2.0)
    u = scale_mode(SQUARE)
    S = fs.corner_correlation([scaled])[0]
    assert fs.sigma_px(scaled) ** 2 * (u @ S @ u) == pytest.approx(2.0 * s_edge ** 2)


def test_a_far_mono_range_rests_on_the_raised_scale():
    """Through the FixMaker: a mono fix of a small far marker (the seed rig, 15 m) whose
    corners carry a confirmed photometric fit of 0.02 px. Its range rests on the square's
    scale, so its range sigma grows with the scale mode's, by up to sqrt(4) with the shipped
    factor against the fit's own sigma in every mode, and stays under that of the same corners
    as edge-fit corners (0.145 m). The factor stands for the mono fix's corner_sigma_min_px,
    which a factor of 1 brings back."""
    cfg = load_config(builtin_config_path("thesis"))
    rig = Rig.from_config(cfg)
    m = rig.markers[1]
    px = rig.left.project_body((m.corners_ned_m - np.array([-15.0, 0.0, 0.0])) @ ned_from_body_rpy(0, 0, 0))

    def range_sigma(settings, o):
        fm = FixMaker(rig, settings)
        (f,) = [f for f in fm.frame_fixes([o], [], 0.0, None) if f.method == "mono_left"]
        n = f.p_marker_body_m / np.linalg.norm(f.p_marker_body_m)
        return math.sqrt(n @ f.cov_body_m2 @ n)

    base = FixSettings.from_config(cfg)
    photo = _photometric(px, 0.02)
    plain = MarkerObservation(0.0, "left", 1, px, 0.02, **KW)
    raised = range_sigma(base, photo)
    # the fit's own sigma in every mode: no factor, and no mono minimum in its place
    own = range_sigma(dataclasses.replace(base, photometric_scale_factor=1.0, corner_sigma_min_px=1e-6),
                      photo)
    reference = range_sigma(base, plain)
    # sqrt((4 s + r) / (s + r)) for a range variance of scale s and rest r: 2 were it all scale;
    # at 15 m the tilt IPPE leaves holds about half (1.6 x here), so more than 1.3
    assert 1.3 < raised / own <= 2.0 + 1e-9
    assert raised < reference
    # a mono fix's minimum corner sigma only where the scale mode is not widened
    assert base.sigma_px(photo, mono=True) == pytest.approx(0.02)
    assert dataclasses.replace(base, photometric_scale_factor=1.0).sigma_px(photo, mono=True) == \
        pytest.approx(base.corner_sigma_min_px)
