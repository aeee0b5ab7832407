"""Accuracy against ground truth: error tables by range bin, with NEES.

* Raw per-marker fixes are scored as the thesis did: the horizontal error of
  the marker's position relative to the vessel (measured body vector minus the
  true one, rotated into a level frame with the true attitude), binned by the
  true range from the fix's camera to the marker.
* ``multi`` fixes and filtered output are scored in the dock frame:
  horizontal error of the body origin, binned by the true range from the left
  camera to the nearest mapped marker. Filtered output is scored where it is
  sent to the autopilot (status ``ok``).

NEES is the normalised estimation error squared of the horizontal error
under the reported covariance; a consistent estimator averages 2.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vispos.geometry import Rig, ned_from_body_rpy
from vispos.records import Fix, GateReason, NavEstimate

# range bins (m): the thesis's three, and beyond it 12-20 m (issue 24: starts and docking from afar)
BINS_M = ((0.0, 4.0, "< 4 m"), (4.0, 7.0, "4-7 m"), (7.0, 12.0, "7-12 m"), (12.0, 20.0, "12-20 m"))
CHI2_2DOF_999 = 13.815510557964274  # chi-square 99.9 % quantile, 2 dof

# The thesis's figures (raw, lidar ground truth +-5 cm; BRIEF table) and our first targets.
THESIS = {
    ("mono", "< 4 m"): "<= 6.5 cm (max)",
    ("mono", "4-7 m"): "< 20-25 cm",
    ("mono", "7-12 m"): "0.92 m worst",
    ("stereo", "< 4 m"): "<= 18.5 / 31.8 cm",
    ("stereo", "4-7 m"): "grows fast",
    ("stereo", "7-12 m"): "1.84 m worst",
    ("filtered", "< 4 m"): "target median <= 3 cm",
    ("filtered", "4-7 m"): "target median <= 8 cm",
    ("filtered", "7-12 m"): "target median <= 25 cm",
    ("mono", "12-20 m"): "beyond the thesis",
    ("stereo", "12-20 m"): "beyond the thesis",
    ("filtered", "12-20 m"): "target median <= 20 cm (vision only)",
}


class Truth:
    """truth.csv rows (Nx7: t, n, e, d, roll, pitch, yaw unwrapped), interpolated linearly."""

    def __init__(self, rows: np.ndarray):
        self.rows = np.asarray(rows, float)

    def at(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """(p_ned_m, rpy_rad) at t, or None outside the truth's time span."""
        t = self.rows[:, 0]
        if not (t[0] - 1e-9 <= t_s <= t[-1] + 1e-9):
            return None
        v = np.array([np.interp(t_s, t, self.rows[:, k]) for k in range(1, 7)])
        return v[:3], v[3:]


@dataclass(frozen=True, slots=True)
class Row:
    group: str
    bin: str
    count: int
    median_m: float
    p95_m: float
    max_m: float
    mean_nees: float


@dataclass(frozen=True, slots=True)
class Report:
    rows: list[Row]
    filtered_outliers_50cm: int           # filtered outputs > 0.5 m off
    filtered_outliers_unexplained: int    # ... and outside their own 99.9 % ellipse
    filtered_count: int
    mean_nees_filtered: float

    def row(self, group: str, bin_label: str) -> Row | None:
        for r in self.rows:
            if r.group == group and r.bin == bin_label:
                return r
        return None


def range_bin(r: float) -> str | None:
    """The BINS_M label of a range (m), None outside 0-20 m."""
    for lo, hi, label in BINS_M:
        if lo <= r < hi:
            return label
    return None


def nearest_marker_ned_m(rig: Rig, p_ned_m: np.ndarray,
                         R_ned_from_body: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(left camera centre, nearest mapped marker's centre), both dock NED (m), with the body
    at ``p_ned_m`` turned by ``R_ned_from_body``: the line of sight the tables measure along."""
    cam_ned = p_ned_m + R_ned_from_body @ rig.left.t_body_cam_m
    centre = min((m.center_ned_m for m in rig.markers.values()),
                 key=lambda c: float(np.linalg.norm(c - cam_ned)))
    return cam_ned, centre


def camera_range_m(rig: Rig, p_ned_m: np.ndarray, R_ned_from_body: np.ndarray) -> float:
    """Distance (m) from the left camera to the nearest mapped marker's centre with the body
    at ``p_ned_m`` (dock NED) turned by ``R_ned_from_body``: the range the tables bin by."""
    cam_ned, centre = nearest_marker_ned_m(rig, p_ned_m, R_ned_from_body)
    return float(np.linalg.norm(centre - cam_ned))


def _horizontal_nees(e: np.ndarray, C: np.ndarray) -> float:
    try:
        return float(e[:2] @ np.linalg.solve(C[:2, :2], e[:2]))
    except np.linalg.LinAlgError:
        return float("inf")


@dataclass(frozen=True, slots=True)
class ScoredEstimate:
    """One filter output against truth: error (dock NED, m), range bin key, horizontal NEES."""

    t_s: float
    range_m: float           # left camera to the nearest mapped marker (true pose)
    error_ned_m: np.ndarray  # estimate minus truth
    horizontal_m: float
    vertical_m: float        # |down error|
    nees_horizontal: float   # 2 dof


def score_estimates(rig: Rig, truth: Truth, estimates: list[NavEstimate],
                    statuses: tuple[str, ...] = ("ok",)) -> list[ScoredEstimate]:
    """Score the outputs with a status in ``statuses`` inside the truth's time span."""
    out = []
    for est in estimates:
        if est.status not in statuses:
            continue
        tr = truth.at(est.t_s)
        if tr is None:
            continue
        p, rpy = tr
        e = est.p_ned_m - p
        rng = camera_range_m(rig, p, ned_from_body_rpy(*rpy))
        out.append(ScoredEstimate(float(est.t_s), rng, e, float(np.linalg.norm(e[:2])),
                                  float(abs(e[2])), _horizontal_nees(e, est.cov_ned_m2)))
    return out


def evaluate(rig: Rig, truth: Truth, fixes: list[Fix], estimates: list[NavEstimate]) -> Report:
    samples: dict[tuple[str, str], list[tuple[float, float]]] = {}

    def add(group: str, rng: float, err: float, nees: float) -> None:
        b = range_bin(rng)
        if b is not None:
            samples.setdefault((group, b), []).append((err, nees))

    cams = {"left": rig.left, "right": rig.right}
    for f in fixes:
        tr = truth.at(f.t_s)
        if tr is None:
            continue
        p, rpy = tr
        R_nb = ned_from_body_rpy(*rpy)
        if f.method == "multi":
            e = f.p_ned_m - p
            cam_ned = p + R_nb @ rig.left.t_body_cam_m
            rng = min(np.linalg.norm(rig.markers[i].center_ned_m - cam_ned) for i in f.marker_id)
            add("multi", rng, float(np.linalg.norm(e[:2])), _horizontal_nees(e, f.cov_ned_m2))
            continue
        m = rig.markers.get(f.marker_id)
        if m is None or f.p_marker_body_m is None:
            continue
        cam = rig.left if f.method == "stereo" else cams.get(f.method.removeprefix("mono_"))
        if cam is None:
            continue
        m_true = R_nb.T @ (m.center_ned_m - p)
        e = R_nb @ (f.p_marker_body_m - m_true)
        C = R_nb @ f.cov_body_m2 @ R_nb.T
        rng = float(np.linalg.norm(m_true - cam.t_body_cam_m))
        group = "stereo" if f.method == "stereo" else "mono"
        add(group, rng, float(np.linalg.norm(e[:2])), _horizontal_nees(e, C))

    out50 = unexplained = n_filt = 0
    all_nees = []
    for s in score_estimates(rig, truth, estimates):
        n_filt += 1
        all_nees.append(s.nees_horizontal)
        if s.horizontal_m > 0.5:
            out50 += 1
            if s.nees_horizontal > CHI2_2DOF_999:
                unexplained += 1
        add("filtered", s.range_m, s.horizontal_m, s.nees_horizontal)

    rows = []
    for group in ("mono", "stereo", "multi", "filtered"):
        for _, _, label in BINS_M:
            s = samples.get((group, label))
            if not s:
                rows.append(Row(group, label, 0, float("nan"), float("nan"), float("nan"),
                                float("nan")))
                continue
            a = np.array(s)
            rows.append(Row(group, label, len(a), float(np.median(a[:, 0])),
                            float(np.percentile(a[:, 0], 95)), float(a[:, 0].max()),
                            float(np.mean(a[:, 1]))))
    return Report(rows, out50, unexplained, n_filt,
                  float(np.mean(all_nees)) if all_nees else float("nan"))


def format_report(report: Report, title: str = "horizontal error by range") -> str:
    """The error table as plain text (what `vispos run` prints)."""
    def cm(v: float) -> str:
        return "-" if v != v else f"{100 * v:.1f}"

    head = (f"{'':9}{'range':>8}{'count':>7}{'median':>9}{'p95':>9}{'max':>9}{'NEES':>7}"
            f"   thesis / target")
    lines = [title + " (cm; NEES: mean horizontal, 2 = consistent)", head, "-" * len(head)]
    for r in report.rows:
        nees = "-" if r.mean_nees != r.mean_nees else f"{r.mean_nees:.2f}"
        lines.append(f"{r.group:9}{r.bin:>8}{r.count:>7}{cm(r.median_m):>9}{cm(r.p95_m):>9}"
                     f"{cm(r.max_m):>9}{nees:>7}   {THESIS.get((r.group, r.bin), '')}")
    lines.append(f"filtered outputs scored (status ok): {report.filtered_count}, "
                 f"mean horizontal NEES {report.mean_nees_filtered:.2f}, "
                 f"> 50 cm off: {report.filtered_outliers_50cm} "
                 f"(outside own 99.9 % ellipse: {report.filtered_outliers_unexplained})")
    return "\n".join(lines)


def rejection_summary(gates) -> list[tuple[str, int]]:
    """(reason kind, count) of the fixes kept out of the filter, most frequent first.

    The kind is the reason up to its first ``:`` (``check size``, ``check duplicate``,
    ``too_late``), or ``NIS gate`` for a gate rejection; ``redundant`` and ``waiting for
    initialisation`` are not rejections of bad data and are left out."""
    counts: dict[str, int] = {}
    for g in gates:
        if g.accepted or g.kind in (GateReason.REDUNDANT, GateReason.WAITING):
            continue
        kind = "NIS gate" if g.kind is GateReason.NIS else g.reason.split(":")[0]
        counts[kind] = counts.get(kind, 0) + 1
    return sorted(counts.items(), key=lambda kv: (-kv[1], kv[0]))
