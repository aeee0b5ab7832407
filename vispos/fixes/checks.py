"""Consistency checks on one frame's raw fixes, before the filter sees them.

Pure maths on arrays and Fix records (no clocks, no logging). Each check
returns reasons, keyed by the index of the fix in the frame's list; the
FixMaker writes a failing fix's reason into ``fix.extra["check_failed"]``, the
filter keeps such a fix out and logs a gate record ``"check <reason>"``.

The checks, in the order they run (names as they appear in the records):

``shape``   (vispos/validity.py) the fields the fix's method needs present, every array of its shape
            (a fix log from elsewhere, edited or corrupt).
``finite``  (vispos/validity.py) every number of the fix finite, covariances symmetric positive
            definite (a hostile or corrupt fix never reaches the filter).
``reproj``  RMS reprojection error at most ``max_reproj_px``.
``size``    the stereo-triangulated square's mean side against the marker's
            mapped ``size_m``, within its propagated sigma (chi-square 1 dof at
            ``probability``) or within ``size_min_rel_error``. A decoy printed
            at another size, or a reflection, fails; the failure applies to
            every fix of that marker in the frame (the mono fixes assume the
            mapped size, so they are wrong too).
``agree``   mono left, mono right and stereo of one marker at one capture time
            agree in the body frame (chi-square 3 dof on the difference with
            the sum of the covariances, which overstates it: the fixes share
            corners, so this errs towards passing). A fix that disagrees with
            the others while they agree fails; two that disagree both fail, and
            a third that "agrees" with both (loosely) fails with them: it shares
            the image one of them blames.
``map``     distances between the markers in view against the map (rotation
            free, so no attitude is needed). The markers in every largest
            mutually consistent set pass; markers in none fail; markers in some
            but not all (two markers that disagree, nothing else to ask) are
            marked ``map_conflict``: not failed, but never used to initialise.
``pair``    (vispos.fixes.maker) a stereo pair whose cameras disagree on every marker
            triangulated (at least two, each failing ``size`` or ``agree``): its
            images are not of one instant whatever the stamps say. Its stereo
            fixes fail; its mono fixes are cleared of those failures and go on
            flagged ``unsynchronised`` (the filter takes at most one camera's).
``precision`` a per-marker fix (stereo or mono) whose own 1-sigma along its line of
            sight (``sqrt(u^T cov_body_m2 u)``, ``u`` the unit vector to the marker
            in the body frame) exceeds ``max_range_sigma_m``. Such a fix may be
            honest but is too imprecise to be worth the risk: a marker seen a few
            pixels large at range, 0.5 m off in its 2-sigma tail. It runs
            after the others on the fixes they passed, and only keeps the fix out of
            the filter: its corners still take part in the other checks and in the
            multi-marker solve (they are not wrong, only noisy, and weighed so there).
            Beside a fix of another marker of the same capture time that passed every
            check, this one included, the fix is not failed but flagged ``imprecise``
            (the reason) and fused: the range is the precise fix's, the imprecise one
            adds its bearing (vispos.fixes.maker ``FixMaker._precision_companion``).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass, replace

import numpy as np

from vispos.config import ArucoConfig, ChecksConfig
from vispos.filters.gating import chi2_threshold
from vispos.geometry import ned_from_body_rpy_derivatives
from vispos.records import Fix


@dataclass(frozen=True, slots=True)
class CheckSettings:
    """The consistency checks' limits, built from the config's ``checks`` section and
    ``aruco.max_reproj_px`` (:meth:`from_config`; :meth:`defaults` for the shipped values).
    No defaults of its own: a parameter lives once, in the config model."""

    enabled: bool
    probability: float
    max_reproj_px: float
    size_min_rel_error: float
    agree_min_error_m: float
    map_min_error_m: float
    max_range_sigma_m: float  # 0: the precision check is off

    @classmethod
    def defaults(cls, **overrides) -> CheckSettings:
        """The shipped limits (the config model's defaults), ``overrides`` replaced."""
        return replace(cls.from_sections(ChecksConfig(), ArucoConfig().max_reproj_px), **overrides)

    @classmethod
    def from_config(cls, cfg) -> CheckSettings:
        """The settings of a validated VisposConfig (its ``checks`` section and
        ``aruco.max_reproj_px``)."""
        return cls.from_sections(cfg.checks, cfg.aruco.max_reproj_px)

    @classmethod
    def from_sections(cls, c: ChecksConfig, max_reproj_px: float) -> CheckSettings:
        """The settings of a validated ``checks`` section and ``aruco.max_reproj_px`` (px)."""
        return cls(enabled=c.enabled, probability=c.probability, max_reproj_px=max_reproj_px,
                   size_min_rel_error=c.size_min_rel_error, agree_min_error_m=c.agree_min_error_m,
                   map_min_error_m=c.map_min_error_m, max_range_sigma_m=c.max_range_sigma_m)


def check_reproj(f: Fix, max_reproj_px: float) -> str | None:
    if f.reproj_px > max_reproj_px:
        return f"reproj: {f.reproj_px:.2f} px > {max_reproj_px:.2f} px"
    return None


# the epipolar check fails a stereo fix beyond this multiple of the chi-square quantile: the
# corner sigmas are the fixes' (correlated corners, a heavy tail); synchronised pairs of the
# fault scenes reached 0.4 (seed rig) and 0.7 (second rig) of the doubled 0.9999 quantile
EPIPOLAR_MARGIN = 2.0


def check_epipolar(f: Fix, s: CheckSettings) -> str | None:
    """A stereo fix whose right corners lie off their left corners' epipolar lines
    (``extra["epipolar_chi2"]``, 4 dof, vispos.fixes.stereo.StereoFixes._epipolar_chi2) beyond
    ``EPIPOLAR_MARGIN`` x the chi-square quantile of ``probability``: the two images are
    not of one instant (a right image from another trigger, stamped as the left's: the
    hull's heave and pitch moved the marker across the epipolar lines), or the stereo
    calibration is off. Motion along the epipolar lines does not show here (the ``agree``
    and ``pair`` checks see what it does to range)."""
    c2 = f.extra.get("epipolar_chi2") if f.method == "stereo" else None
    if c2 is None or not math.isfinite(c2):
        return None
    limit = EPIPOLAR_MARGIN * chi2_threshold(4, s.probability)
    if c2 > limit:
        return (f"epipolar: the right corners lie off the left corners' epipolar lines "
                f"(chi2 {c2:.1f} > {limit:.1f} on 4 dof): the images are not of one instant, "
                "or the stereo calibration is off")
    return None


def range_sigma_m(f: Fix) -> float:
    """1-sigma (m) of a per-marker fix along its line of sight: ``sqrt(u^T C u)`` with ``u``
    the unit vector from the body origin to the measured marker centre (body frame) and
    ``C`` the fix's ``cov_body_m2``. For a mono fix this is its range uncertainty (its
    covariance is long along the line of sight)."""
    p = np.asarray(f.p_marker_body_m, float)
    u = p / max(float(np.linalg.norm(p)), 1e-12)
    return float(np.sqrt(max(float(u @ np.asarray(f.cov_body_m2, float) @ u), 0.0)))


def check_precision(f: Fix, max_range_sigma_m: float) -> str | None:
    """Reason a per-marker fix is too imprecise along its line of sight, else None (also
    for multi fixes, which have no line of sight, and with ``max_range_sigma_m`` 0: off)."""
    if max_range_sigma_m <= 0 or f.p_marker_body_m is None or f.cov_body_m2 is None:
        return None
    sigma = range_sigma_m(f)
    if sigma > max_range_sigma_m:
        return (f"precision: range 1-sigma {sigma:.2f} m > {max_range_sigma_m:.2f} m "
                f"at {f.range_m:.1f} m")
    return None


def square_side(corners_m: np.ndarray, cov_corners_m2: np.ndarray) -> tuple[float, float]:
    """Mean side (m) of a triangulated square (4x3 corners, any frame) and its 1-sigma (m).

    ``cov_corners_m2``: (4, 3, 3), the corners' covariances (independent corners).
    """
    side, sigma = square_sides(np.asarray(corners_m, float)[None], np.asarray(cov_corners_m2)[None])
    return float(side[0]), float(sigma[0])


_NEXT = [1, 2, 3, 0]
_PREV = [3, 0, 1, 2]


def square_sides(corners_m: np.ndarray, cov_corners_m2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`square_side` of K squares at once: corners K x 4 x 3, covariances
    K x 4 x 3 x 3; returns the K mean sides (m) and their K 1-sigmas (m)."""
    X = np.asarray(corners_m, float)
    d = X[:, _NEXT] - X
    lengths = np.sqrt(np.einsum("kni,kni->kn", d, d))
    u = d / np.maximum(lengths, 1e-12)[:, :, None]
    # d mean / d X_j = (u_{j-1} - u_j) / 4
    g = (u[:, _PREV] - u) / 4.0
    var = np.einsum("kni,knij,knj->k", g, cov_corners_m2, g)
    return lengths.mean(axis=1), np.sqrt(np.maximum(var, 0.0))


def check_size(side_m: float, sigma_m: float, size_m: float, s: CheckSettings) -> str | None:
    err = side_m - size_m
    if abs(err) <= s.size_min_rel_error * size_m:
        return None
    z2 = err * err / max(sigma_m * sigma_m, 1e-18)
    if z2 > chi2_threshold(1, s.probability):
        return (f"size: marker measures {side_m:.3f} m, map {size_m:.3f} m "
                f"({np.sqrt(z2):.1f} sigma)")
    return None


def _disagreement(a: Fix, b: Fix, thr: float, min_err_m: float) -> float | None:
    """Mahalanobis d2 of two per-marker fixes' body vectors if they disagree, else None."""
    d = a.p_marker_body_m - b.p_marker_body_m
    if np.linalg.norm(d) <= min_err_m:
        return None
    S = a.cov_body_m2 + b.cov_body_m2
    d2 = float(d @ np.linalg.solve(S, d))
    return d2 if d2 > thr else None


def check_agreement(fixes: list[Fix], idx: list[int], s: CheckSettings) -> dict[int, str]:
    """Reasons for the per-marker fixes ``fixes[i] for i in idx`` (one marker, one time) that
    disagree with the others."""
    thr = chi2_threshold(3, s.probability)
    bad: dict[int, list[tuple[int, float]]] = {i: [] for i in idx}
    for i, j in itertools.combinations(idx, 2):
        d2 = _disagreement(fixes[i], fixes[j], thr, s.agree_min_error_m)
        if d2 is not None:
            bad[i].append((j, d2))
            bad[j].append((i, d2))
    out: dict[int, str] = {}
    for i in idx:
        others = [j for j in idx if j != i]
        if not bad[i]:
            continue
        against = {j for j, _ in bad[i]}
        # fails when it disagrees with every other, or when the others agree with each other
        rest_agree = all(not any(k == j2 for k, _ in bad[j1])
                         for j1, j2 in itertools.combinations(others, 2))
        if against == set(others) or rest_agree:
            j, d2 = max(bad[i], key=lambda t: t[1])
            dist = float(np.linalg.norm(fixes[i].p_marker_body_m - fixes[j].p_marker_body_m))
            out[i] = (f"agree: {fixes[i].method} differs from {fixes[j].method} of marker "
                      f"{fixes[i].marker_id} by {dist:.3f} m (d2 {d2:.1f} > {thr:.1f})")
    if len(idx) == 3 and len(out) == 2:
        # two fail against each other while the third "agrees" with both, loosely (a mono's
        # depth sigma is wide): the fault is in an image it shares with one of them (stereo
        # against mono_left points at the right image, which mono_right is made of; a right
        # image from another instant had its mono_right fused, 530 in NEES): it fails too
        (k,) = set(idx) - set(out)
        a, b = sorted(out)
        out[k] = (f"agree: the {fixes[a].method} and {fixes[b].method} fixes of marker "
                  f"{fixes[k].marker_id} disagree, and this one cannot tell which is right")
    return out


def check_multi_agreement(multi: Fix, stereos: list[Fix], centres_ned_m: dict[int, np.ndarray],
                          s: CheckSettings) -> str | None:
    """Reason the multi-marker pose fails to predict the same time's stereo fixes of its
    markers (each triangulated on its own, independent of the pose solve's minimum), or
    None. A solve on a wrong minimum (motion blur in a hard turn) is kept out: it would
    otherwise decide the IPPE flip of the mono fixes for the wrong side."""
    ids = set(multi.marker_id) if isinstance(multi.marker_id, tuple) else {multi.marker_id}
    thr = chi2_threshold(3, s.probability)
    R, dR = ned_from_body_rpy_derivatives(*multi.rpy_rad)
    worst = None
    for f in stereos:
        if f.marker_id not in ids or f.p_marker_body_m is None or f.t_s != multi.t_s:
            continue
        v = centres_ned_m[f.marker_id] - multi.p_ned_m
        m = R.T @ v  # predicted centre in the body frame
        J = np.zeros((3, 6))
        J[:, :3] = -R.T
        for k in range(3):
            J[:, 3 + k] = dR[k].T @ v
        d = f.p_marker_body_m - m
        if np.linalg.norm(d) <= s.agree_min_error_m:
            continue
        d2 = float(d @ np.linalg.solve(f.cov_body_m2 + J @ multi.cov_pose @ J.T, d))
        if d2 > thr and (worst is None or d2 > worst[0]):
            worst = (d2, f.marker_id, float(np.linalg.norm(d)))
    if worst is None:
        return None
    return (f"agree: multi differs from stereo of marker {worst[1]} by {worst[2]:.3f} m "
            f"(d2 {worst[0]:.1f} > {thr:.1f})")


def check_map(positions: dict[int, tuple[np.ndarray, np.ndarray]],
              centres_ned_m: dict[int, np.ndarray], s: CheckSettings
              ) -> tuple[dict[int, str], set[int]]:
    """Map-geometry check of one capture time.

    ``positions``: marker id -> (centre in body frame (m), its 3x3 covariance).
    Returns (marker id -> reason for markers that fail, ids in conflict).
    """
    ids = sorted(positions)
    if len(ids) < 2:
        return {}, set()
    thr = chi2_threshold(1, s.probability)
    # every pair at once (itertools.combinations' order), element by element the numbers
    # the per-pair loop computed (norm over a row, the same matrix products: checked on
    # random pairs): 30 markers in view are 435 pairs a frame
    ia, ib = np.triu_indices(len(ids), 1)
    P = np.array([positions[i][0] for i in ids], dtype=float)
    C = np.array([positions[i][1] for i in ids], dtype=float)
    Z = np.array([centres_ned_m[i] for i in ids], dtype=float)
    d = P[ia] - P[ib]
    dist = np.linalg.norm(d, axis=1)
    u = d / np.maximum(dist, 1e-12)[:, None]
    var = (u[:, None, :] @ (C[ia] + C[ib]) @ u[:, :, None])[:, 0, 0]
    ref = np.linalg.norm(Z[ia] - Z[ib], axis=1)
    err = dist - ref
    good = (np.abs(err) <= s.map_min_error_m) | (err * err / np.maximum(var, 1e-18) <= thr)
    if good.all():
        return {}, set()
    ok_pair: dict[tuple[int, int], bool] = {}
    pair_index: dict[tuple[int, int], int] = {}
    for k, (i, j) in enumerate(zip(ia.tolist(), ib.tolist(), strict=True)):
        a, b = ids[i], ids[j]
        ok_pair[(a, b)] = ok_pair[(b, a)] = bool(good[k])
        pair_index[(a, b)] = pair_index[(b, a)] = k

    def detail(a: int, b: int) -> str:
        k = pair_index[(a, b)]
        return (f"{dist[k]:.2f} m from marker {b}, map {ref[k]:.2f} m "
                f"({abs(err[k]) / np.sqrt(max(var[k], 1e-18)):.1f} sigma)")

    best: list[tuple[int, ...]] = []
    for k in range(len(ids), 0, -1):
        best = [c for c in itertools.combinations(ids, k)
                if all(ok_pair[(a, b)] for a, b in itertools.combinations(c, 2))]
        if best:
            break
    in_all = set(best[0]).intersection(*best[1:]) if best else set()
    in_some = set().union(*best) if best else set()
    failed: dict[int, str] = {}
    for i in ids:
        if i in in_some:
            continue
        other = next(j for j in best[0] if not ok_pair[(i, j)])
        failed[i] = f"map: marker {i} is " + detail(i, other)
    return failed, in_some - in_all


class FrameClock:
    """Timestamp check of whole frames against the camera's frame counter.

    A camera counts frames (``StereoFrame.index``, docs/formats.md ``index``) and stamps
    them; a clock glitch moves the stamp but not the count. With the frame
    period and the offset ``t - index x period`` taken as medians over the last
    ``window`` accepted frames, a frame whose stamp is more than ``tolerance``
    periods from its predicted time is a timestamp jump. Dropped frames (gaps in
    the count), late delivery and swapped order keep the offset and pass.
    ``settle`` consecutive frames that agree on a new offset are a new clock (a
    counter reset after a reconnect), not a glitch: the model restarts on them.
    """

    def __init__(self, tolerance_periods: float = 0.5, window: int = 15, settle: int = 3):
        self.tolerance = tolerance_periods
        self._hist: list[tuple[int, float]] = []
        self._window = window
        self._settle = settle
        self._pending: list[tuple[int, float]] = []
        self._period: float | None = None
        self._offset: float | None = None

    def expected_s(self, index: int) -> float | None:
        """The capture time the model predicts for frame ``index`` (None while learning)."""
        if self._period is None or self._offset is None:
            return None
        return self._offset + index * self._period

    def check(self, index: int, t_s: float) -> str | None:
        """Reason the frame's stamp is a jump, else None (and the frame joins the model)."""
        if self.tolerance <= 0:
            return None
        self._fit()
        t_exp = self.expected_s(index)
        if t_exp is not None:
            err = t_s - t_exp
            if abs(err) > self.tolerance * self._period:
                self._pending.append((index, t_s))
                if self._new_clock():
                    self._hist = list(self._pending)
                    self._pending = []
                    self._offset = float(np.median([t - i * self._period for i, t in self._hist]))
                    return None
                return (f"timestamp jump: t {t_s:.3f} s is {err * 1e3:+.0f} ms from frame "
                        f"{index}'s expected time (period {self._period * 1e3:.1f} ms)")
        self._pending = []
        self._hist.append((index, t_s))
        if len(self._hist) > self._window:
            del self._hist[0]
        return None

    def _fit(self) -> None:
        h = self._hist
        if len(h) < 4:
            return
        srt = sorted(h)
        rates = [(t2 - t1) / (i2 - i1) for (i1, t1), (i2, t2) in zip(srt, srt[1:], strict=False)
                 if i2 > i1]
        if rates and float(np.median(rates)) > 0:
            self._period = float(np.median(rates))
            self._offset = float(np.median([t - i * self._period for i, t in h]))

    def _new_clock(self) -> bool:
        p = self._pending
        if len(p) < self._settle or self._period is None:
            return False
        offs = [t - i * self._period for i, t in p[-self._settle:]]
        return max(offs) - min(offs) <= self.tolerance * self._period
