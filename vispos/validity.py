"""Is a Fix record well-formed: the fields its method needs, array shapes, finite numbers,
symmetric positive-definite covariances.

The lowest layer of the fix checks: the FixMaker's consistency checks
(vispos/fixes/checks.py) run these first on every fix it makes, and the filter
(filters/ekf.py) runs them on every fix it is given, which may come from a log
written elsewhere, edited or corrupt. Each returns a reason (``shape: ...``,
``finite: ...``) or None.
"""

from __future__ import annotations

import math

import numpy as np

from vispos.records import Fix

_FINITE_ARRAYS = ("p_marker_body_m", "cov_body_m2", "p_ned_m", "cov_ned_m2", "rpy_rad", "cov_pose")
_FINITE_SCALARS = ("t_s", "range_m", "reproj_px", "yaw_rad", "yaw_var_rad2")
_COVARIANCES = ("cov_body_m2", "cov_ned_m2", "cov_pose")


# per field: the shape it must have when present
_SHAPES = {"p_marker_body_m": (3,), "cov_body_m2": (3, 3), "p_ned_m": (3,), "cov_ned_m2": (3, 3),
           "rpy_rad": (3,), "cov_pose": (6, 6)}
# per method: the fields the filter reads, which must be present
_REQUIRED = {"multi": ("p_ned_m", "cov_ned_m2", "rpy_rad", "cov_pose"),
             "stereo": ("p_marker_body_m", "cov_body_m2"),
             "mono_left": ("p_marker_body_m", "cov_body_m2"),
             "mono_right": ("p_marker_body_m", "cov_body_m2")}


def check_shape(f: Fix) -> str | None:
    """Reason the fix lacks a field its method needs or holds an array of the wrong shape
    (``shape: ...``), else None. The FixMaker never makes such a fix; a fix log from
    elsewhere, edited or corrupt, can hold one (a multi fix without ``cov_pose``, a 3 x 3
    ``cov_pose``), and the filter would otherwise fail on it."""
    if f.method == "multi":
        if not (isinstance(f.marker_id, tuple) and len(f.marker_id) >= 2):
            return f"shape: a multi fix names {f.marker_id!r}, not two or more marker ids"
    elif isinstance(f.marker_id, (tuple, list, bool)) or not isinstance(f.marker_id, (int, np.integer)):
        return f"shape: a {f.method} fix names {f.marker_id!r}, not one marker id"
    for name in _REQUIRED.get(f.method, ()):
        if getattr(f, name) is None:
            return f"shape: {f.method} fix without {name}"
    for name, shape in _SHAPES.items():
        v = getattr(f, name)
        if v is None:
            continue
        try:
            got = np.shape(np.asarray(v, float))
        except (TypeError, ValueError):
            return f"shape: {name} is not an array of numbers"
        if got != shape:
            return f"shape: {name} has shape {got}, want {shape}"
    if (f.p_ned_m is None) != (f.cov_ned_m2 is None):
        return "shape: p_ned_m and cov_ned_m2 come together"
    if f.method != "multi" and (f.yaw_rad is None) != (f.yaw_var_rad2 is None):
        return "shape: yaw_rad and yaw_var_rad2 come together"
    return None


def check_finite(f: Fix) -> str | None:
    """Reason the fix holds a non-finite number or a non-PD covariance, else None.

    Symmetric: ``|c - c^T| <= 1e-15 + 1e-6 |c^T|`` elementwise (``np.allclose``'s test,
    written out: this runs for every fix). Positive definite: a Cholesky factorisation
    exists (the lower triangle, as ``eigvalsh`` reads it; a matrix with an eigenvalue
    <= 0 has none)."""
    for name in _FINITE_ARRAYS:
        v = getattr(f, name)
        if v is not None and not all(map(math.isfinite, np.asarray(v, float).ravel().tolist())):
            return f"finite: non-finite {name}"
    for name in _FINITE_SCALARS:
        v = getattr(f, name)
        if v is not None and not math.isfinite(v):
            return f"finite: non-finite {name}"
    for name in _COVARIANCES:
        c = getattr(f, name)
        if c is None:
            continue
        c = np.asarray(c, float)
        if c.ndim != 2 or c.shape[0] != c.shape[1]:
            return f"finite: {name} not a symmetric matrix"
        if len(c) == 3:
            # the per-marker 3x3 (most checks): the tests below unrolled, same numbers
            why = _check_spd3(c.tolist())
            if why is not None:
                return f"finite: {name} {why}"
            continue
        if len(c) < 3:
            # small: the same tests on Python floats, no array temporaries
            a = c.tolist()
            n = len(a)
            if any(abs(a[i][j] - a[j][i]) > 1e-15 + 1e-6 * abs(a[j][i])
                   for i in range(n) for j in range(n) if i != j):
                return f"finite: {name} not a symmetric matrix"
            if not _cholesky_exists(a):
                return f"finite: {name} not positive definite"
            continue
        ct = c.T
        if not (np.abs(c - ct) <= 1e-15 + 1e-6 * np.abs(ct)).all():
            return f"finite: {name} not a symmetric matrix"
        try:
            np.linalg.cholesky(c)
        except np.linalg.LinAlgError:
            return f"finite: {name} not positive definite"
    if f.yaw_var_rad2 is not None and f.yaw_var_rad2 < 0:
        return "finite: negative yaw_var_rad2"
    return None


def _check_spd3(a: list[list[float]]) -> str | None:
    """``check_finite``'s symmetry and Cholesky tests of a 3x3 (nested lists), unrolled: the
    same comparisons and the same pivots as the loops (:func:`_cholesky_exists`), in the
    same order, without the generator and list overhead (this runs for every fix twice:
    in the FixMaker's checks and in the filter's)."""
    (a00, a01, a02), (a10, a11, a12), (a20, a21, a22) = a
    if (abs(a01 - a10) > 1e-15 + 1e-6 * abs(a10) or abs(a02 - a20) > 1e-15 + 1e-6 * abs(a20)
            or abs(a10 - a01) > 1e-15 + 1e-6 * abs(a01) or abs(a12 - a21) > 1e-15 + 1e-6 * abs(a21)
            or abs(a20 - a02) > 1e-15 + 1e-6 * abs(a02) or abs(a21 - a12) > 1e-15 + 1e-6 * abs(a12)):
        return "not a symmetric matrix"
    # the lower triangle, column by column, as _cholesky_exists (sum() starts from 0)
    if not a00 > 0.0:
        return "not positive definite"
    l00 = math.sqrt(a00)
    l10 = (a10 - 0) / l00
    l20 = (a20 - 0) / l00
    d = a11 - (0 + l10 * l10)
    if not d > 0.0:
        return "not positive definite"
    l11 = math.sqrt(d)
    l21 = (a21 - (0 + l20 * l10)) / l11
    d = a22 - (0 + l20 * l20 + l21 * l21)
    if not d > 0.0:
        return "not positive definite"
    return None


def _cholesky_exists(a: list[list[float]]) -> bool:
    """Whether the Cholesky factorisation of the lower triangle of a small square matrix
    (nested lists) exists: every pivot > 0 (the test ``np.linalg.cholesky`` makes)."""
    n = len(a)
    L = [[0.0] * n for _ in range(n)]
    for j in range(n):
        d = a[j][j] - sum(L[j][k] * L[j][k] for k in range(j))
        if not d > 0.0:  # also NaN
            return False
        L[j][j] = math.sqrt(d)
        for i in range(j + 1, n):
            L[i][j] = (a[i][j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    return True
