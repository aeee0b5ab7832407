"""The photometric corner fit: a small marker's corners from every pixel of its image.

The edge fit (vispos/vision/detection.py ``refine_edge_fit``) finds each side as the centroid
of the intensity gradient in a window of 0.7 cells across it. On a marker of 8-40 px a side
(a cell of 1.3-7 px) that window, the optics' blur and the next bits' edges overlap, and where
the window stands decides which way the centroid leans: against exact projections the edge
fit's corners were 0.07-0.23 px rms off on the long-range scenes (a radial bias of -0.05 to
-0.16 px at dusk), while its own scatter said 0.02-0.08.

Here the marker's whole image is the measurement. Its pattern is known (the id's bits inside
a black border of one cell, a quiet zone outside), so the image is modelled as

    I(x) = a + b T_s(G x) + e R_s(G x)

with ``G`` the homography from image pixels to the marker's cells, ``T_s`` the marker's
pattern (bits and border) and ``R_s`` the quiet zone's ring, both blurred by a Gaussian
(``s``: the optics' blur in pixels, carried into cell units by G's local scale) and averaged
over the pixel's area (a sharp renderer's or sensor's box: without it a sharp image's corners
were 0.1 px off), ``a`` the black level, ``b`` the contrast and ``e`` the quiet zone's own
level (a thin white ring on a darker wall, as on the independent sample, reads grey: with
the ring taken as white the fit leaned 0.05 px inward there). Gauss-Newton (Levenberg-Marquardt
where a step does not lower the cost) over the 8 entries of G, a, b, e and log s, from the
edge fit's corners, on the pixels within ``MARGIN_CELLS`` (a quarter cell) of the border;
the corners are G's image of the marker's corners. Closed forms: the blurred, box-averaged
pattern is separable per cell (differences of integrated normal CDFs), so the model and
its Jacobian are a few small matrix products per pixel set.

Its uncertainty is its own: the Gauss-Newton covariance of the corners (8x8) with the
residual's variance, as a sandwich over the residuals' correlation between pixels up to
``CORRELATION_LAG_PX`` apart (estimated from the residuals themselves; never narrower than
white noise): texture, compression and model error are not white. Against exact
projections (rms, px):

| source | side | edge fit | photometric | error / its own sigma |
|---|---|---|---|---|
| long-range day, seed rig | 8-24 px | 0.072-0.144 | 0.020-0.037 | 1.14-1.31 |
| long-range dusk, second rig | 8-24 px | 0.174-0.226 | 0.044-0.093 | 1.01-1.07 |
| the independent sample (another renderer, JPEG, textured wall) | 20-60 px | 0.132-0.143 | 0.029-0.065 | 3.0-3.8 |
| area-averaged synthetic renders, blur 0-1.3 px (tests/test_photometric.py) | 12-24 px | 0.041-0.126 | 0.007-0.030 | |

On the JPEG sample the sigma is a third of the error (JPEG's 8 px blocks lie beyond the lags
it sees), and at 12-16 px by day it claims 0.02 px; so the noise model (vispos/fixes/noise.py
``FixSettings.sigma_px``) takes it only as far as the camera's mono fits confirm it (a mono
fix never below ``corner_sigma_min_px``), and the FixMaker keeps the fit's corners only where they agree
with the edge fit's (``FixSettings.photometric_agrees``). The model holds where the marker
is nearly a homography of its pattern: lens distortion across a marker of at most
``aruco.photometric_max_side_px`` is neglected, and so is motion blur's direction (a smeared
edge raises the residual and its correlation, so the sigma grows); veiling glare across the
marker and occluders are not modelled (the agreement test catches what they move).

In: an 8-bit gray image, a marker's 4x2 corners (OpenCV pixel-centre convention, the
marker's own corner order as ArUco returns it) and its cell pattern (:func:`marker_cells`).
Out: :class:`PhotometricFit`, or None where the fit fails or leaves the edge fit's corners by
more than a tenth of a side (the edge fit's corners then stand).

Who may touch this: vispos.vision.detection calls :func:`refine_photometric` (edge-fit
markers within ``aruco.photometric_max_side_px``, and the learned detector's); the noise model (vispos/fixes/noise.py) reads the sigma and
correlation it leaves on the observation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import ndtr

_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)
# the fit's blur (px, 1-sigma of the optics' Gaussian; the pixel's area is modelled apart)
# is kept within these
BLUR_MIN_PX, BLUR_MAX_PX = 0.05, 5.0
# the blur the fit starts from (px)
BLUR_START_PX = 0.6
# pixels within this many cells outside the border take part (the quiet zone's white)
MARGIN_CELLS = 0.25
MAX_ITERATIONS = 20
# converged when no corner moves more than this (px) in a step
STEP_TOL_PX = 5e-3
# beyond this many sigma of a cell boundary a pixel's box-averaged normal CDF is 0 or 1
# (1 - Phi(8) ~ 6e-16)
NEAR_Z = 8.0
# the residuals' correlation is taken at pixel lags up to this in x and y
CORRELATION_LAG_PX = 3
# a fit's contrast (grey levels) must be at least this, and this many of its own standard
# errors: else there is no pattern to speak of
MIN_CONTRAST = 1.0
CONTRAST_SIGMAS = 5.0


@dataclass(frozen=True, slots=True)
class PhotometricFit:
    """One marker's photometric fit: ``corners_px`` (4x2, distorted px, the marker's order),
    ``sigma_px`` (1-sigma per corner coordinate, px: the root of the mean of the corner
    covariance's diagonal), ``correlation`` (8x8: u, v per corner, TL TR BR BL, of unit
    diagonal), ``blur_px`` (the fitted Gaussian blur, px), ``contrast`` (white less black,
    grey levels) and ``pixels`` (how many took part); ``values`` and ``residuals`` (P, grey
    levels): the fitted pixels' own values and what the model leaves of them (for
    vispos/setup/encoding.py, which asks how the camera encodes its pixels)."""

    corners_px: np.ndarray
    sigma_px: float
    correlation: np.ndarray
    blur_px: float
    contrast: float
    pixels: int
    values: np.ndarray
    residuals: np.ndarray


def marker_cells(bits: np.ndarray) -> np.ndarray:
    """The cell pattern of a marker with ``bits`` (n x n, 1 = white) that the fit models:
    (n + 4) x (n + 4) values, 0 black and 1 white, rows down and columns right: the quiet
    zone's ring (white, and everything beyond it), the black border, the bits."""
    bits = np.asarray(bits, dtype=np.float64)
    n = bits.shape[0]
    c = np.ones((n + 4, n + 4))
    c[1:n + 3, 1:n + 3] = 0.0
    c[2:n + 2, 2:n + 2] = bits
    return c


def _cell_weights(u: np.ndarray, s: float, h: float, nb: int):
    """For cell coordinates ``u`` (P), the blurred, pixel-averaged step at each of the ``nb``
    cell boundaries along one axis (at 0 .. nb - 1), as ``A`` (P x (nb + 1)): a column of ones,
    then per boundary ``F_j``, the box average of ``Phi((u - j) / s)`` over a pixel of
    half-width ``h`` cells (the pixel's area; exact for a pixel whose side runs along the axis,
    of the same variance otherwise) for a Gaussian blur of ``s`` cells. The weight of each of
    the nb + 1 cells in the pixel (the first and last reach to infinity) is ``A @ _STEPS[nb]``
    (the cell between boundaries j - 1 and j has ``F_(j-1) - F_j``), which the caller folds
    into its cell pattern (:func:`_folded`); and the derivatives of ``A``'s steps (its columns
    after the first) by u and by s, stacked (2 x P x nb). Per boundary
    ``F = s / (2 h) (Gi(z+) - Gi(z-))`` with ``Gi(z) = z Phi(z) + phi(z)``,
    ``z+- = (u +- h - b) / s``; its derivatives are ``(Phi(z+) - Phi(z-)) / (2 h)`` by u
    and ``(phi(z+) - phi(z-)) / (2 h)`` by s."""
    zp = (u[:, None] + h - _BOUNDS[nb]) / s
    zm = zp - 2.0 * h / s
    # where both ends of the box are beyond NEAR_Z sigma of the boundary the average is 0 or 1
    # and its derivatives 0: the normal CDF and density only where they are not
    near = (zp > -NEAR_Z) & (zm < NEAR_Z)
    zpn, zmn = zp[near], zm[near]
    Pp, Pm = ndtr(zpn), ndtr(zmn)
    qp = np.exp(-0.5 * zpn * zpn) * _INV_SQRT_2PI
    qm = np.exp(-0.5 * zmn * zmn) * _INV_SQRT_2PI
    k = 0.5 / h
    F = np.zeros(zp.shape)
    F[near] = zpn * Pp + qp - zmn * Pm - qm
    F *= s * k  # box average of Phi((u - b) / s)
    F[zm >= NEAR_Z] = 1.0
    A = np.empty((len(u), nb + 1))
    A[:, 0] = 1.0
    A[:, 1:] = F
    D = np.zeros((2,) + zp.shape)
    D[0][near] = Pp - Pm
    D[1][near] = qp - qm
    D *= k
    return A, D


_BOUNDS = {nb: np.arange(nb, dtype=np.float64)[None, :] for nb in range(4, 16)}


def _steps(nb: int) -> np.ndarray:
    """(nb + 1) x (nb + 1): the cells' weights from :func:`_cell_weights`' ``A`` (a row per
    column of A: the ones go to the first cell, each boundary's step moves weight from the
    cell before it to the cell after)."""
    T = np.zeros((nb + 1, nb + 1))
    T[0, 0] = 1.0
    for j in range(nb):
        T[j + 1, j] = -1.0
        T[j + 1, j + 1] = 1.0
    return T


_STEPS = {nb: _steps(nb) for nb in range(4, 16)}


def _folded(cells: np.ndarray) -> np.ndarray:
    """``T cells T^T`` (T = ``_STEPS``): a pattern of cells (rows v, columns u) as it
    weighs the steps' ``A`` of both axes, so that a pixel's value is
    ``sum_rc A_v[r] folded[r, c] A_u[c]``."""
    T = _STEPS[cells.shape[0] - 1]
    return T @ cells @ T.T


def _homography(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The 3x3 homography (h33 = 1) taking the 4 points ``src`` to ``dst``."""
    A = np.zeros((8, 8))
    for k, ((x, y), (u, v)) in enumerate(zip(src, dst, strict=True)):
        A[2 * k] = (x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y)
        A[2 * k + 1] = (0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y)
    return np.append(np.linalg.solve(A, dst.ravel()), 1.0).reshape(3, 3)


def refine_photometric(image: np.ndarray, corners_px: np.ndarray, cells: np.ndarray,
                       ) -> PhotometricFit | None:
    """The photometric fit of one marker (module docstring) from its edge-fit ``corners_px``
    (4x2 px) with pattern ``cells`` (:func:`marker_cells`) on the 2-D uint8 ``image``; None
    where it is singular, its contrast is not positive, it fails to converge, or a corner
    ends more than a tenth of the mean side (at least 1 px) from where it started."""
    c0 = np.asarray(corners_px, dtype=np.float64)
    m = cells.shape[0] - 2  # marker side in cells (bits + border)
    nb = m + 1  # cell boundaries along one axis: 0 .. m
    side = float(np.mean(np.linalg.norm(np.roll(c0, -1, axis=0) - c0, axis=1)))
    if not side > 2.0:
        return None
    centre = c0.mean(axis=0)
    scale = 0.5 * side  # image coordinates are taken about the centre, in half-sides
    tc = np.array([[0.0, 0.0], [m, 0.0], [m, m], [0.0, m]])
    try:
        G = _homography((c0 - centre) / scale, tc)
    except np.linalg.LinAlgError:
        return None
    # the pixels within MARGIN_CELLS of the border, chosen once at the start
    reach = (MARGIN_CELLS + 1.0) * side / m
    h, w = image.shape[:2]
    lo = np.maximum(np.floor(c0.min(axis=0) - reach).astype(int), 0)
    hi = np.minimum(np.ceil(c0.max(axis=0) + reach).astype(int), [w - 1, h - 1])
    if (hi - lo < 3).any():
        return None
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
    xn = (gx.ravel() - centre[0]) / scale
    yn = (gy.ravel() - centre[1]) / scale
    den = G[2, 0] * xn + G[2, 1] * yn + 1.0
    u = (G[0, 0] * xn + G[0, 1] * yn + G[0, 2]) / den
    v = (G[1, 0] * xn + G[1, 1] * yn + G[1, 2]) / den
    keep = (u > -MARGIN_CELLS) & (u < m + MARGIN_CELLS) & (v > -MARGIN_CELLS) & (v < m + MARGIN_CELLS)
    shape = gx.shape
    idx = np.flatnonzero(keep)
    xn, yn = xn[idx], yn[idx]
    img = image[gy.ravel()[idx], gx.ravel()[idx]].astype(np.float64)
    n_px = len(img)
    if n_px < 20:
        return None
    # the quiet zone's level is the fit's own: a thin white ring on a darker wall shows
    # as a grey one within the margin (the independent sample's markers)
    ring = np.zeros_like(cells)
    ring[0, :] = ring[-1, :] = ring[:, 0] = ring[:, -1] = 1.0
    inner = _folded(cells * (1.0 - ring))
    ring = _folded(ring)

    both = np.hstack([inner, ring])
    X3 = np.column_stack([xn, yn, np.ones(n_px)])

    def weights(g: np.ndarray, log_s: float) -> tuple:
        """The inner pattern's and the ring's blurred, pixel-averaged images ``t_in``,
        ``t_ring`` (P) for homography ``g`` and blur ``log s``, and the parts of the model's
        Jacobian that do not depend on the levels (:func:`jacobian` adds them)."""
        iw = 1.0 / (g[6] * xn + g[7] * yn + 1.0)
        u = (g[0] * xn + g[1] * yn + g[2]) * iw
        v = (g[3] * xn + g[4] * yn + g[5]) * iw
        # the blur and the pixel's extent in cells along u and v: through G's local scale
        # at the centre (its shear left out)
        du = math.hypot(g[0] - g[2] * g[6], g[1] - g[2] * g[7]) / scale
        dv = math.hypot(g[3] - g[5] * g[6], g[4] - g[5] * g[7]) / scale
        s = math.exp(log_s)
        su, sv = s * du, s * dv
        Au, Du = _cell_weights(u, su, 0.5 * du, nb)
        Av, Dv = _cell_weights(v, sv, 0.5 * dv, nb)
        t_in, t_ring = np.einsum("pki,pi->kp", (Av @ both).reshape(n_px, 2, nb + 1), Au)
        return t_in, t_ring, (u, v, iw, su, sv, Au, Du, Av, Dv)

    def jacobian(parts: tuple, t_in: np.ndarray, t_ring: np.ndarray, b: float, e: float
                 ) -> np.ndarray:
        """d model / d (g, a, b, e, log s), P x 12, from :func:`weights`' parts and images."""
        u, v, iw, su, sv, Au, Du, Av, Dv = parts
        C = b * inner + e * ring
        # by u, and by s through the u axis (the steps' derivatives: A's first column is 1)
        Tu, Tsu = np.einsum("pi,kpi->kp", (Av @ C)[:, 1:], Du)
        Tv, Tsv = np.einsum("kpi,pi->kp", Dv @ C[1:], Au)
        tu, tv = Tu * iw, Tv * iw
        tw = -(Tu * u + Tv * v) * iw
        J = np.empty((n_px, 12))
        J[:, 0:3] = tu[:, None] * X3
        J[:, 3:6] = tv[:, None] * X3
        J[:, 6:8] = tw[:, None] * X3[:, :2]
        J[:, 8] = 1.0
        J[:, 9] = t_in
        J[:, 10] = t_ring
        J[:, 11] = Tsu * su + Tsv * sv
        return J

    def corners(g: np.ndarray) -> np.ndarray:
        H = np.linalg.inv(np.append(g, 1.0).reshape(3, 3))
        p = tc @ H[:, :2].T + H[:, 2]
        return p[:, :2] / p[:, 2:] * scale + centre

    g = G.ravel()[:8].copy()
    log_s = math.log(BLUR_START_PX)
    t_in, t_ring, parts = weights(g, log_s)
    # the black level, contrast and ring level that fit the starting pattern best
    a, b, e = np.linalg.lstsq(np.column_stack([np.ones(n_px), t_in, t_ring]), img, rcond=None)[0]
    Jf = jacobian(parts, t_in, t_ring, b, e)
    r = img - a - b * t_in - e * t_ring
    cost = float(r @ r)
    lam = 0.0
    converged = False
    pts = corners(g)
    for _ in range(MAX_ITERATIONS):
        A = Jf.T @ Jf
        grad = Jf.T @ r
        while True:
            try:
                step = np.linalg.solve(A + lam * np.diag(np.diag(A)), grad)
            except np.linalg.LinAlgError:
                return None
            g2 = g + step[:8]
            a2, b2, e2 = a + step[8], b + step[9], e + step[10]
            ls2 = min(max(log_s + step[11], math.log(BLUR_MIN_PX)), math.log(BLUR_MAX_PX))
            ti2, tr2, parts = weights(g2, ls2)
            r2 = img - a2 - b2 * ti2 - e2 * tr2
            c2 = float(r2 @ r2)
            if c2 <= cost:
                break
            lam = max(lam * 10.0, 1e-4)
            if lam > 1e4:
                break
        if not c2 <= cost:
            converged = True  # no smaller cost along any damping: at the minimum
            break
        g, a, b, e, log_s, t_in, t_ring, r, cost = g2, a2, b2, e2, ls2, ti2, tr2, r2, c2
        Jf = jacobian(parts, t_in, t_ring, b, e)
        lam *= 0.1 if lam > 1e-4 else 0.0
        new = corners(g)
        moved = float(np.abs(new - pts).max())
        pts = new
        if moved < STEP_TOL_PX:
            converged = True
            break
    if not (converged and np.isfinite(pts).all()):
        return None
    if np.abs(pts - c0).max() > max(1.0, 0.1 * side):
        return None
    # covariance: Gauss-Newton with the residual's own variance and correlation
    try:
        Ai = np.linalg.inv(Jf.T @ Jf)
    except np.linalg.LinAlgError:
        return None
    var = cost / max(n_px - 12, 1)
    if not (var > 0.0 and b > max(MIN_CONTRAST, CONTRAST_SIGMAS * math.sqrt(var * Ai[9, 9]))):
        return None  # no pattern to speak of: a flat or a featureless patch
    try:
        cov = var * (Ai @ _correlated_information(Jf, r, idx, shape, var) @ Ai)[:8, :8]
    except np.linalg.LinAlgError:
        return None
    Jc = _corner_jacobian(g, tc, scale)
    C = Jc @ cov @ Jc.T
    C = 0.5 * (C + C.T)
    if not np.isfinite(C).all() or not np.diag(C).min() > 0.0:
        return None
    sd = np.sqrt(np.diag(C))
    return PhotometricFit(pts, float(math.sqrt(np.mean(np.diag(C)))), C / np.outer(sd, sd),
                          float(math.exp(log_s)), float(b), n_px, img, r)


def _corner_jacobian(g: np.ndarray, tc: np.ndarray, scale: float) -> np.ndarray:
    """d (the 4 corners, px, 8) / d g (8): the corners are ``H t`` (``t`` the corners ``tc`` in
    cells, homogeneous) dehomogenised and times ``scale``, ``H`` the inverse of the homography
    ``g`` (h33 = 1). With ``p = H t``, ``d H = -H dM H`` gives ``dp / dM_ij = -H[:, i] p_j``;
    analytic (the central differences it replaces, relative step 1e-6, carried the rounding of
    the corners' offset, ~1e-6 of the correlation)."""
    H = np.linalg.inv(np.append(g, 1.0).reshape(3, 3))
    P = np.column_stack([tc, np.ones(len(tc))]) @ H.T  # 4 x 3: p per corner
    w = P[:, 2]
    # g_k is M[i, j] (k = 3 i + j): dp / dg_k = -H[:, i] p_j, all 8 at once (4 x 3 x 8)
    dp = -H[None, :, _G_ROW] * P[:, None, _G_COL]
    out = (dp[:, :2, :] * w[:, None, None] - P[:, :2, None] * dp[:, 2:, :]) / (w * w)[:, None, None]
    return (out * scale).reshape(-1, 8)


# the homography entry (row, column) of each of the fit's 8 parameters g
_G_ROW = np.arange(8) // 3
_G_COL = np.arange(8) % 3


def _correlated_information(J: np.ndarray, r: np.ndarray, idx: np.ndarray,
                            shape: tuple[int, int], var: float) -> np.ndarray:
    """``J^T J + sum_l rho(l) (X_l + X_l^T)``, ``X_l = sum_p J_p J_(p+l)^T``, over the pixel
    lags ``l`` = (dx, dy) within ``CORRELATION_LAG_PX`` (each unordered lag once): the middle
    of the sandwich ``A^-1 J^T R J A^-1`` that gives the fit's covariance (in units of the
    residual variance ``var``) when the residuals ``r`` of pixels ``l`` apart correlate by
    ``rho(l)`` (estimated from the residuals themselves over the pairs of fitted pixels; lags
    with ``rho <= 0`` or fewer than 10 pairs left out). Untapered: a Bartlett taper (weights
    2/3, 1/3) left noise blurred by 1 px claimed 1.2-1.6x too precise, none 1.0-1.3.
    White residuals give ``J^T J`` back. ``J`` (P x p) and ``r`` (P) are the fitted
    pixels ``idx`` of a grid of ``shape``. Not below ``J^T J``: the correlation may widen the
    covariance, never shrink it (a residual that happens to alternate in sign)."""
    h, w = shape
    L = CORRELATION_LAG_PX
    p = J.shape[1]
    yy, xx = np.divmod(idx, w)
    Jg = np.zeros((h, w, p))
    Jg[yy, xx] = J
    # the residuals and the fitted pixels' mask, zero-padded (L below, L either side) so
    # that a lag never wraps; zero off the fitted pixels, so that a plain correlation over
    # the grid is the sum over the pairs of fitted pixels
    rg = np.zeros((h + L, w + 2 * L), dtype=np.float32)
    mg = np.zeros((h + L, w + 2 * L), dtype=np.float32)
    rg[yy, xx + L] = r
    mg[yy, xx + L] = 1.0
    # per lag (dy, dx) at [dy, L + dx]: the pairs of fitted pixels, and their residuals' sum
    # of products
    pairs = cv2.matchTemplate(mg, mg[:h, L:L + w], cv2.TM_CCORR)
    prods = cv2.matchTemplate(rg, rg[:h, L:L + w], cv2.TM_CCORR)
    rho = np.where(pairs >= 10.0, prods / (np.maximum(pairs, 1.0) * var), 0.0)
    # each unordered lag once (dy > 0, or dy = 0 and dx > 0), added with its transpose;
    # the negative ones left out
    rho[0, :L + 1] = 0.0
    rho = np.maximum(rho, 0.0).astype(np.float64)
    info = J.T @ J
    # sum_l rho(l) X_l = J^T sum_l rho(l) J_(.+l): the lags' shifted Jacobians weighted first
    # (one correlation of the Jacobian's grid with rho), one product after
    K = cv2.filter2D(Jg, -1, rho, anchor=(L, 0), borderType=cv2.BORDER_CONSTANT)
    X = Jg.reshape(-1, p).T @ K.reshape(-1, p)
    M = info + X + X.T
    # info + the part of (M - info) that widens: its negative directions (in info's metric)
    # clipped to zero
    Lc = np.linalg.cholesky(info)
    Li = np.linalg.inv(Lc)
    lam, V = np.linalg.eigh(Li @ (M - info) @ Li.T)
    Lv = Lc @ V
    return info + (Lv * np.maximum(lam, 0.0)) @ Lv.T
