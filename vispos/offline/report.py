"""Plots and a one-page summary of a filtered log against truth (``vispos report``).

PNG plots (matplotlib, Agg backend: no display needed), all in the dock frame
(NED; plots show east to the right and north up, as a chart):

* ``trajectory.png``  truth track, filtered output (status ok), raw fix
  positions (``p_ned_m``, with ``--fixes``) and the surveyed markers;
* ``error_time.png``  horizontal and vertical error of the ok outputs vs time;
* ``error_range.png`` horizontal error vs range (left camera to the nearest
  marker) with the per-bin medians;
* ``nis.png``         NIS / gate threshold of every gate record over time, per
  method (1 = on the gate: above it the fix was rejected);
* ``gates.png``       accepted / rejected / redundant fixes per method;
* ``ellipses.png``    95 % horizontal covariance ellipses of the ok outputs
  around the truth track.

``report.md`` embeds them with the ``vispos metrics`` tables. Each file is
written under a temporary name and renamed.

:func:`make_report` returns, per plot, the arrays it drew, so tests (and
notebooks) can check a figure shows the data.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from vispos.offline.evaluation import TruthTrack, compute_metrics, format_metrics
from vispos.offline.metrics import BINS_M, score_estimates
from vispos.records import METHODS, Fix, GateReason, GateRecord, NavEstimate

CHI2_2DOF_95 = 5.991464547107979
PLOTS = ("trajectory", "error_time", "error_range", "nis", "gates", "ellipses")
_COLOURS = {"stereo": "tab:blue", "mono_left": "tab:green", "mono_right": "tab:olive",
            "multi": "tab:purple"}


def _save(fig, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}.png")
    try:
        fig.savefig(tmp, dpi=100)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def ellipse_xy(cov_ne: np.ndarray, centre_ne: np.ndarray, k2: float = CHI2_2DOF_95,
               n: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """(east, north) points of the ellipse x^T C^-1 x = k2 around ``centre_ne`` (north, east)."""
    w, v = np.linalg.eigh(0.5 * (cov_ne + cov_ne.T))
    a = np.linspace(0, 2 * np.pi, n)
    pts = v @ (np.sqrt(np.maximum(w, 0.0) * k2)[:, None] * np.vstack([np.cos(a), np.sin(a)]))
    return centre_ne[1] + pts[1], centre_ne[0] + pts[0]


def make_report(rig, truth: TruthTrack, estimates: list[NavEstimate], gates: list[GateRecord],
                out_dir: str | Path, fixes: list[Fix] | None = None,
                frame_times_s: list[float] | None = None, title: str = "vispos report") -> dict:
    """Write the PNGs and report.md to ``out_dir``; return {plot name: {series: array}}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    drawn: dict[str, dict[str, np.ndarray]] = {}
    ok = [e for e in estimates if e.status == "ok"]
    scored = score_estimates(rig, truth.truth, estimates)
    tr = truth.rows

    # trajectory
    fig, ax = plt.subplots(figsize=(7, 6))
    d = drawn["trajectory"] = {"truth_east_m": tr[:, 2], "truth_north_m": tr[:, 1],
                               "ok_east_m": np.array([e.p_ned_m[1] for e in ok]),
                               "ok_north_m": np.array([e.p_ned_m[0] for e in ok])}
    ax.plot(d["truth_east_m"], d["truth_north_m"], "k-", lw=1.5, label="truth")
    if fixes:
        for m in METHODS:
            pts = np.array([f.p_ned_m for f in fixes if f.method == m and f.p_ned_m is not None])
            if len(pts):
                d[f"fix_{m}_east_m"] = pts[:, 1]
                ax.plot(pts[:, 1], pts[:, 0], ".", ms=3, alpha=0.4, color=_COLOURS[m],
                        label=f"raw {m}")
    ax.plot(d["ok_east_m"], d["ok_north_m"], "r.-", ms=4, lw=0.8, label="filtered (ok)")
    mk = np.array([m.center_ned_m for m in rig.markers.values()])
    d["markers_east_m"] = mk[:, 1]
    ax.plot(mk[:, 1], mk[:, 0], "s", color="orange", ms=9, mec="k", label="markers")
    for i, m in rig.markers.items():
        ax.annotate(str(i), (m.center_ned_m[1], m.center_ned_m[0]), textcoords="offset points",
                    xytext=(5, 5))
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("trajectory in the dock frame")
    fig.tight_layout()
    _save(fig, out / "trajectory.png")
    plt.close(fig)

    # error vs time
    fig, ax = plt.subplots(figsize=(8, 4))
    d = drawn["error_time"] = {"t_s": np.array([s.t_s for s in scored]),
                               "horizontal_m": np.array([s.horizontal_m for s in scored]),
                               "vertical_m": np.array([s.vertical_m for s in scored])}
    ax.plot(d["t_s"], 100 * d["horizontal_m"], ".-", label="horizontal")
    ax.plot(d["t_s"], 100 * d["vertical_m"], ".-", label="vertical |down|")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("error (cm)")
    ax.grid(alpha=0.3)
    ax.legend()
    ax.set_title("filtered output (status ok) error vs time")
    fig.tight_layout()
    _save(fig, out / "error_time.png")
    plt.close(fig)

    # error vs range
    fig, ax = plt.subplots(figsize=(8, 4))
    d = drawn["error_range"] = {"range_m": np.array([s.range_m for s in scored]),
                                "horizontal_m": np.array([s.horizontal_m for s in scored])}
    ax.plot(d["range_m"], 100 * d["horizontal_m"], ".", alpha=0.6, label="ok outputs")
    for lo, hi, label in BINS_M:
        sel = (d["range_m"] >= lo) & (d["range_m"] < hi)
        if sel.any():
            med = 100 * np.median(d["horizontal_m"][sel])
            ax.hlines(med, lo, hi, colors="r", lw=2)
            ax.annotate(f"{label}: median {med:.1f} cm", (lo, med), textcoords="offset points",
                        xytext=(2, 4), color="r", fontsize=8)
    ax.set_xlabel("range, left camera to nearest marker (m)")
    ax.set_ylabel("horizontal error (cm)")
    ax.grid(alpha=0.3)
    ax.set_title("filtered error vs range")
    fig.tight_layout()
    _save(fig, out / "error_range.png")
    plt.close(fig)

    # NIS against the gate
    fig, ax = plt.subplots(figsize=(8, 4))
    d = drawn["nis"] = {}
    for m in METHODS:
        g = [x for x in gates if x.method == m and x.nis is not None and x.threshold
             and x.kind is not GateReason.REDUNDANT]
        if not g:
            continue
        t = np.array([x.t_s for x in g])
        r = np.array([x.nis / x.threshold for x in g])
        acc = np.array([x.accepted for x in g])
        d[f"{m}_t_s"], d[f"{m}_nis_over_gate"] = t, r
        ax.semilogy(t[acc], r[acc], "o", ms=3, color=_COLOURS[m], label=f"{m} fused")
        if (~acc).any():
            ax.semilogy(t[~acc], r[~acc], "x", ms=6, color=_COLOURS[m], label=f"{m} rejected")
    ax.axhline(1.0, color="r", lw=1.5, label="gate")
    ax.set_xlabel("t (s)")
    ax.set_ylabel("NIS / gate threshold")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    ax.set_title("gating: NIS over time (above 1 = rejected)")
    fig.tight_layout()
    _save(fig, out / "nis.png")
    plt.close(fig)

    # accepted / rejected by method
    fig, ax = plt.subplots(figsize=(6, 4))
    meths = [m for m in METHODS if any(g.method == m for g in gates)]
    acc = np.array([sum(g.accepted for g in gates if g.method == m) for m in meths])
    red = np.array([sum(1 for g in gates if g.method == m and g.kind is GateReason.REDUNDANT)
                    for m in meths])
    rej = np.array([sum(1 for g in gates if g.method == m) for m in meths]) - acc - red
    drawn["gates"] = {"methods": np.array(meths), "accepted": acc, "rejected": rej,
                      "redundant": red}
    x = np.arange(len(meths))
    ax.bar(x, acc, color="tab:green", label="fused")
    ax.bar(x, rej, bottom=acc, color="tab:red", label="rejected")
    ax.bar(x, red, bottom=acc + rej, color="lightgray", label="redundant")
    ax.set_xticks(x, meths)
    ax.set_ylabel("fixes")
    ax.legend()
    ax.set_title("gate verdicts by method")
    fig.tight_layout()
    _save(fig, out / "gates.png")
    plt.close(fig)

    # covariance ellipses
    fig, ax = plt.subplots(figsize=(7, 6))
    ax.plot(tr[:, 2], tr[:, 1], "k-", lw=1, label="truth")
    step = max(1, len(ok) // 40)
    sizes = []
    for e in ok[::step]:
        xs, ys = ellipse_xy(e.cov_ned_m2[:2, :2], e.p_ned_m[:2])
        sizes.append(float(np.sqrt(np.linalg.eigvalsh(e.cov_ned_m2[:2, :2]).max())))
        ax.plot(xs, ys, "b-", lw=0.7, alpha=0.7)
    ax.plot([e.p_ned_m[1] for e in ok[::step]], [e.p_ned_m[0] for e in ok[::step]], "r.", ms=3,
            label="filtered (ok), 95 % ellipses")
    drawn["ellipses"] = {"count": np.array([len(sizes)]), "max_sigma_m": np.array(sizes)}
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("95 % horizontal covariance ellipses")
    fig.tight_layout()
    _save(fig, out / "ellipses.png")
    plt.close(fig)

    metrics = compute_metrics(rig, truth, estimates, gates, fixes=fixes,
                              frame_times_s=frame_times_s)
    md = [f"# {title}", "", f"Truth: `{truth.path}` ({truth.frame} frame). "
          f"{len(estimates)} filter outputs, {len(ok)} with status ok, {len(gates)} gate records.",
          "", "```", format_metrics(metrics), "```", ""]
    captions = {"trajectory": "Trajectory vs truth (dock frame) with the markers",
                "error_time": "Error vs time", "error_range": "Error vs range",
                "nis": "NIS over time against the gate",
                "gates": "Accepted / rejected fixes by method",
                "ellipses": "Covariance ellipses (95 %)"}
    for name in PLOTS:
        md += [f"## {captions[name]}", "", f"![{captions[name]}]({name}.png)", ""]
    tmp = out / f".report.md.tmp{os.getpid()}"
    tmp.write_text("\n".join(md))
    os.replace(tmp, out / "report.md")
    drawn["metrics"] = metrics
    return drawn
