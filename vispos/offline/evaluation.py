"""Scoring logs against ground truth (``vispos metrics``, ``report`` and ``tune``).

Inputs are the public logs (docs/formats.md: fixes.jsonl and filtered.jsonl) and a truth track:

* ``truth.csv`` in the dock frame (docs/formats.md, recording:
  ``t_s,north_m,east_m,down_m,roll_rad,pitch_rad,yaw_rad``), or
* an RTK-style track in WGS84: ``t_s,lat_deg,lon_deg,alt_m`` (optionally
  ``roll_rad,pitch_rad,yaw_rad``), converted to dock NED through the config's
  datum with pymap3d (ellipsoidal). Without attitude columns roll, pitch and
  yaw are taken as 0: filtered output is still scored (the range bin then uses
  the camera position for a level, north-facing hull), raw per-marker fixes
  are not (they need the true attitude).

Truth is interpolated linearly in time (yaw unwrapped), as docs/formats.md says;
outputs outside its time span are not scored. Times must increase strictly:
an unsorted or repeated time is an error naming the file and line (or, with
``skip_bad``, the row is skipped and counted).

The error tables come from :mod:`vispos.offline.metrics` (``evaluate`` for the raw
fixes, ``score_estimates`` for the filtered output) so that ``vispos run``,
``vispos metrics`` and ``vispos tune`` score the same way.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vispos.errors import VisposError
from vispos.offline.metrics import BINS_M, CHI2_2DOF_999, Truth, evaluate, score_estimates
from vispos.offline.replay import LogError, iter_json_lines
from vispos.records import METHODS, STATUSES, Fix, GateReason, GateRecord, NavEstimate

CHI2_2DOF_95 = 5.991464547107979  # chi-square 95 % quantile, 2 dof
OUTLIER_M = 0.5
DOCK_COLUMNS = ("t_s", "north_m", "east_m", "down_m")
GEO_COLUMNS = ("t_s", "lat_deg", "lon_deg", "alt_m")
ATT_COLUMNS = ("roll_rad", "pitch_rad", "yaw_rad")


class TruthError(VisposError):
    """A truth file cannot be used; the message names the file and line."""


@dataclass
class TruthTrack:
    """Truth in the dock frame (Nx7: t, n, e, d, roll, pitch, yaw) and where it came from."""

    rows: np.ndarray
    path: Path
    frame: str            # "dock" | "wgs84"
    has_attitude: bool
    bad_rows: int = 0
    bad_examples: list[str] = field(default_factory=list)

    @property
    def truth(self) -> Truth:
        return Truth(self.rows)


def read_truth_track(path: str | Path, datum=None, skip_bad: bool = False) -> TruthTrack:
    """Read a dock-frame or WGS84 truth CSV (see the module docstring).

    ``datum``: the config's DatumConfig (lat_deg, lon_deg, alt_m), needed for WGS84.
    """
    p = Path(path)
    try:
        fh = p.open(newline="")
    except OSError as exc:
        raise TruthError(f"cannot read truth {p}: {exc.strerror}") from None
    bad: list[str] = []

    def problem(msg: str) -> None:
        if not skip_bad:
            raise TruthError(msg + "; --skip-bad-lines skips such rows")
        bad.append(msg)

    with fh:
        reader = csv.DictReader(fh)
        header = reader.fieldnames or []
        if all(c in header for c in DOCK_COLUMNS):
            frame, cols = "dock", DOCK_COLUMNS
        elif all(c in header for c in GEO_COLUMNS):
            frame, cols = "wgs84", GEO_COLUMNS
            if datum is None:
                raise TruthError(f"{p}: lat/lon truth needs the config's datum (--config)")
        else:
            raise TruthError(f"{p}: header {','.join(header) or '(empty)'}: expected "
                             f"{','.join(DOCK_COLUMNS)}[,roll_rad,pitch_rad,yaw_rad] (dock frame) "
                             f"or {','.join(GEO_COLUMNS)}[,...] (WGS84)")
        has_att = all(c in header for c in ATT_COLUMNS)
        use = cols + (ATT_COLUMNS if has_att else ())
        rows: list[list[float]] = []
        last_t, last_line = -math.inf, 0
        for n, r in enumerate(reader, start=2):
            try:
                v = [float(r[c]) for c in use]
                if not all(math.isfinite(x) for x in v):
                    raise ValueError("non-finite value")
            except (TypeError, ValueError) as exc:
                problem(f"{p}:{n}: bad number ({exc})")
                continue
            if v[0] <= last_t:
                what = "repeats" if v[0] == last_t else "is before"
                problem(f"{p}:{n}: time {v[0]!r} {what} the time on line {last_line} "
                        f"({last_t!r}): truth times must increase")
                continue
            last_t, last_line = v[0], n
            rows.append(v if has_att else v + [0.0, 0.0, 0.0])
    if len(rows) < 2:
        raise TruthError(f"{p}: needs at least 2 good rows, has {len(rows)}")
    a = np.array(rows, dtype=float)
    if frame == "wgs84":
        import pymap3d

        n_, e_, d_ = pymap3d.geodetic2ned(a[:, 1], a[:, 2], a[:, 3], datum.lat_deg,
                                          datum.lon_deg, datum.alt_m)
        a[:, 1], a[:, 2], a[:, 3] = n_, e_, d_
    a[:, 6] = np.unwrap(a[:, 6])
    return TruthTrack(a, p, frame, has_att, len(bad), bad[:5])


def estimate_from_dict(d: dict) -> NavEstimate:
    """Inverse of vispos.io.logs.estimate_to_dict (ValueError/KeyError/TypeError on bad input)."""
    cov = np.asarray(d["cov_ned_m2"], float)
    if cov.shape != (3, 3):
        raise ValueError("cov_ned_m2 must be 3x3")
    if d["status"] not in STATUSES:
        raise ValueError(f"unknown status {d['status']!r} (allowed: {', '.join(STATUSES)})")
    cp = d.get("cov_pose")
    return NavEstimate(
        t_s=float(d["t_s"]), p_ned_m=np.asarray(d["p_ned_m"], float),
        v_ned_mps=np.asarray(d["v_ned_mps"], float), roll_rad=float(d.get("roll_rad", 0.0)),
        pitch_rad=float(d.get("pitch_rad", 0.0)), yaw_rad=float(d["yaw_rad"]), cov_ned_m2=cov,
        yaw_var_rad2=float(d["yaw_var_rad2"]),
        cov_pose=np.asarray(cp, float) if cp is not None else np.full((6, 6), np.nan),
        status=str(d["status"]), reset_counter=int(d["reset_counter"]))


def gate_from_dict(g: dict) -> GateRecord:
    if g["method"] not in METHODS:
        raise ValueError(f"unknown method {g['method']!r} (allowed: {', '.join(METHODS)})")
    mid = g["marker_id"]
    return GateRecord(float(g["t_s"]), tuple(mid) if isinstance(mid, list) else int(mid),
                      str(g["method"]), bool(g["accepted"]),
                      None if g.get("nis") is None else float(g["nis"]),
                      None if g.get("threshold") is None else float(g["threshold"]),
                      str(g.get("reason", "")))


@dataclass
class FilteredLog:
    path: Path
    estimates: list[NavEstimate]
    gates: list[GateRecord]
    bad_lines: int = 0
    bad_examples: list[str] = field(default_factory=list)
    cut_off: str | None = None  # the last line, cut off mid-write and left out (iter_json_lines)


def read_filtered_log(path: str | Path, skip_bad: bool = False) -> FilteredLog:
    """Parse a filtered navigation log (docs/formats.md, filtered.jsonl): estimates and gate records."""
    bad: list[str] = []
    ests: list[NavEstimate] = []
    gates: list[GateRecord] = []
    cut: list[str] = []
    for n, d in iter_json_lines(path, skip_bad, bad, cut):
        try:
            if "gate" in d:
                gates.append(gate_from_dict(d["gate"]))
            else:
                ests.append(estimate_from_dict(d))
        except KeyError as exc:
            msg = f"{path}:{n}: missing key {exc.args[0]!r}"
        except (TypeError, ValueError, OverflowError) as exc:  # OverflowError: int(inf)
            msg = f"{path}:{n}: {exc}"
        else:
            continue
        if not skip_bad:
            raise LogError(msg + "; --skip-bad-lines skips such lines")
        bad.append(msg)
    return FilteredLog(Path(path), ests, gates, len(bad), bad[:5], cut[0] if cut else None)


def _stats(v) -> dict:
    a = np.asarray(v, float)
    if len(a) == 0:
        return {"count": 0, "median": None, "p95": None, "max": None}
    return {"count": int(len(a)), "median": float(np.median(a)),
            "p95": float(np.percentile(a, 95)), "max": float(a.max())}


def _nan_none(v):
    return None if v is None or (isinstance(v, float) and not math.isfinite(v)) else v


def compute_metrics(rig, truth: TruthTrack, estimates: list[NavEstimate], gates: list[GateRecord],
                    fixes: list[Fix] | None = None, frame_times_s: list[float] | None = None,
                    t_from_s: float = -math.inf, t_to_s: float = math.inf) -> dict:
    """All the numbers of ``vispos metrics`` as a JSON-ready dict (metres, seconds).

    Only outputs, gates and frames with ``t_from_s <= t < t_to_s`` count (tune's split).
    ``frame_times_s``: capture times of the processed frames (from the fixes log) for
    availability; without them availability is over the filtered log's outputs.
    """
    def inside(t):
        return t_from_s <= t < t_to_s

    ests = [e for e in estimates if inside(e.t_s)]
    gts = [g for g in gates if inside(g.t_s)]
    span = (truth.rows[0, 0], truth.rows[-1, 0])
    scored = score_estimates(rig, truth.truth, ests)
    by_bin = {}
    for lo, hi, label in BINS_M:
        s = [x for x in scored if lo <= x.range_m < hi]
        by_bin[label] = {"horizontal_m": _stats([x.horizontal_m for x in s]),
                         "vertical_m": _stats([x.vertical_m for x in s])}
    nees = np.array([x.nees_horizontal for x in scored])
    herr = np.array([x.horizontal_m for x in scored])
    out50 = herr > OUTLIER_M
    if frame_times_s is not None:
        frames = [t for t in frame_times_s if inside(t) and span[0] <= t <= span[1]]
    else:
        frames = [e.t_s for e in ests if span[0] <= e.t_s <= span[1]]
    statuses = {s: sum(1 for e in ests if e.status == s) for s in STATUSES}
    gate_stats = {}
    for m in METHODS:
        gm = [g for g in gts if g.method == m]
        if not gm:
            continue
        considered = [g for g in gm if g.kind is not GateReason.REDUNDANT]
        acc = sum(g.accepted for g in considered)
        with_nis = [g for g in considered if g.nis is not None and g.threshold is not None]
        dof = 6 if m == "multi" else 3
        gate_stats[m] = {
            "records": len(gm), "redundant": len(gm) - len(considered),
            "considered": len(considered), "accepted": int(acc),
            "rejected": len(considered) - int(acc),
            "acceptance": acc / len(considered) if considered else None,
            "nis_mean_per_dof": (float(np.mean([g.nis for g in with_nis])) / dof
                                 if with_nis else None),
            "nis_above_gate": sum(1 for g in with_nis if g.nis > g.threshold),
        }
    out = {
        "truth": {"file": str(truth.path), "frame": truth.frame,
                  "has_attitude": truth.has_attitude, "bad_rows_skipped": truth.bad_rows},
        "scored_outputs": len(scored),
        "filtered_by_range": by_bin,
        "filtered_all": {"horizontal_m": _stats(herr), "vertical_m": _stats(
            [x.vertical_m for x in scored])},
        "outliers_0_5m": {"count": int(out50.sum()),
                          "outside_own_99_9_ellipse": int((out50 & (nees > CHI2_2DOF_999)).sum())},
        "availability": {"frames": len(frames), "ok_outputs": len(scored),
                         "fraction": len(scored) / len(frames) if frames else None},
        "status_counts": statuses,
        "nees_horizontal": {"mean": float(nees.mean()) if len(nees) else None,
                            "median": float(np.median(nees)) if len(nees) else None,
                            "p95": float(np.percentile(nees, 95)) if len(nees) else None,
                            "fraction_above_chi2_95": (float(np.mean(nees > CHI2_2DOF_95))
                                                       if len(nees) else None),
                            "expected_mean": 2.0},
        "gates_by_method": gate_stats,
    }
    if fixes is not None and truth.has_attitude:
        rep = evaluate(rig, truth.truth, [f for f in fixes if inside(f.t_s)], [])
        out["raw_fixes_by_range"] = [
            {"group": r.group, "bin": r.bin, "count": r.count, "median_m": _nan_none(r.median_m),
             "p95_m": _nan_none(r.p95_m), "max_m": _nan_none(r.max_m),
             "mean_nees": _nan_none(r.mean_nees)}
            for r in rep.rows if r.group != "filtered"]
    return out


def format_metrics(m: dict) -> str:
    """The metrics dict as tables for people (cm)."""
    def cm(v):
        return "-" if v is None else f"{100 * v:.1f}"

    lines = [f"truth: {m['truth']['file']} ({m['truth']['frame']} frame"
             f"{'' if m['truth']['has_attitude'] else ', no attitude'})"
             + (f", {m['truth']['bad_rows_skipped']} bad rows skipped"
                if m['truth']['bad_rows_skipped'] else "")]
    head = (f"{'range':>8}{'count':>7}{'h median':>10}{'h p95':>8}{'h max':>8}"
            f"{'v median':>10}{'v p95':>8}{'v max':>8}")
    lines += ["filtered output (status ok) error by range, cm", head, "-" * len(head)]
    rows = list(m["filtered_by_range"].items()) + [("all", m["filtered_all"])]
    for label, b in rows:
        h, v = b["horizontal_m"], b["vertical_m"]
        lines.append(f"{label:>8}{h['count']:>7}{cm(h['median']):>10}{cm(h['p95']):>8}"
                     f"{cm(h['max']):>8}{cm(v['median']):>10}{cm(v['p95']):>8}{cm(v['max']):>8}")
    o, a, n = m["outliers_0_5m"], m["availability"], m["nees_horizontal"]
    frac = "-" if a["fraction"] is None else f"{100 * a['fraction']:.1f} %"
    lines.append(f"outliers > 50 cm: {o['count']} ({o['outside_own_99_9_ellipse']} outside their "
                 f"own 99.9 % ellipse)")
    lines.append(f"availability: {a['ok_outputs']} ok outputs / {a['frames']} frames = {frac}; "
                 "status counts " + ", ".join(f"{k} {v}" for k, v in m["status_counts"].items()))

    def f2(v):
        return "-" if v is None else f"{v:.2f}"

    above = n["fraction_above_chi2_95"]
    above_s = "-" if above is None else f"{100 * above:.1f} %"
    lines.append(f"NEES (horizontal, 2 = consistent): mean {f2(n['mean'])}, median "
                 f"{f2(n['median'])}, p95 {f2(n['p95'])}, above chi2 95 %: {above_s}")
    head = (f"{'method':<11}{'records':>8}{'redund.':>8}{'gated':>7}{'accept':>7}{'reject':>7}"
            f"{'accept %':>9}{'NIS/dof':>8}")
    lines += ["gate acceptance by method", head, "-" * len(head)]
    for meth, g in m["gates_by_method"].items():
        acc = "-" if g["acceptance"] is None else f"{100 * g['acceptance']:.1f}"
        lines.append(f"{meth:<11}{g['records']:>8}{g['redundant']:>8}{g['considered']:>7}"
                     f"{g['accepted']:>7}{g['rejected']:>7}{acc:>9}{f2(g['nis_mean_per_dof']):>8}")
    if "raw_fixes_by_range" in m:
        head = f"{'group':<8}{'range':>8}{'count':>7}{'median':>8}{'p95':>8}{'max':>8}{'NEES':>7}"
        lines += ["raw fixes, horizontal error by range, cm", head, "-" * len(head)]
        for r in m["raw_fixes_by_range"]:
            lines.append(f"{r['group']:<8}{r['bin']:>8}{r['count']:>7}{cm(r['median_m']):>8}"
                         f"{cm(r['p95_m']):>8}{cm(r['max_m']):>8}{f2(r['mean_nees']):>7}")
    return "\n".join(lines)
