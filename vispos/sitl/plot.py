"""Plots of a closed-loop run (``closed_loop.jsonl`` + ``summary.json``): the track against
the plan, and the errors over time. matplotlib's Agg backend (no display)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from vispos.sitl.results import GAP_LIMIT_S


def _col(rows: list[dict], key: str) -> np.ndarray:
    return np.array([np.nan if r.get(key) is None else float(r[key]) for r in rows])


def plot_run(run_dir: Path, out_dir: Path | None = None) -> list[Path]:
    """Write ``track.png`` and ``errors.png`` for the run in ``run_dir``; returns the paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir is not None else run_dir
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = [json.loads(x) for x in (run_dir / "closed_loop.jsonl").read_text().splitlines() if x]
    summary = json.loads((run_dir / "summary.json").read_text())
    if not rows:
        raise ValueError(f"{run_dir / 'closed_loop.jsonl'}: no frames")
    t = _col(rows, "t_s")
    t = t - t[0]
    ok = np.array([r.get("est_status") == "ok" for r in rows])
    tn, te = _col(rows, "truth_n_m"), _col(rows, "truth_e_m")
    en, ee = _col(rows, "est_n_m"), _col(rows, "est_e_m")
    an, ae = _col(rows, "ap_n_m"), _col(rows, "ap_e_m")

    fig, ax = plt.subplots(figsize=(7, 6))
    plan = [summary.get("leg_from", {}).get(r["leg"]) for r in rows if r.get("leg")]
    tgt = [(r["target_n_m"], r["target_e_m"]) for r in rows if r.get("leg")]
    for a, b in {(tuple(p), tg) for p, tg in zip(plan, tgt, strict=True) if p is not None}:
        ax.plot([a[1], b[1]], [a[0], b[0]], "k--", lw=1)
    ax.plot(te, tn, "-", color="tab:green", label="truth (simulator)")
    ax.plot(np.where(ok, ee, np.nan), np.where(ok, en, np.nan), ".", ms=3, color="tab:blue",
            label="vispos estimate (ok)")
    ax.plot(ae, an, "-", lw=1, color="tab:orange", label="autopilot EKF (LOCAL_POSITION_NED)")
    ax.axhline(0.0, color="gray", lw=3, label="quay wall")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_title(f"track against the plan (dashed): {Path(summary.get('mission', '')).stem}")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_aspect("equal", adjustable="datalim")
    track = out_dir / "track.png"
    fig.savefig(track, dpi=110, bbox_inches="tight")
    plt.close(fig)

    fig, axs = plt.subplots(4, 1, figsize=(9, 10), sharex=True)
    err = np.hypot(en - tn, ee - te)
    sig = np.hypot(_col(rows, "est_sigma_n_m"), _col(rows, "est_sigma_e_m"))
    axs[0].plot(t, np.where(ok, err, np.nan), label="|estimate - truth|")
    axs[0].plot(t, np.where(ok, 2 * sig, np.nan), "--", label="2 sigma (estimate)")
    axs[0].plot(t, np.hypot(an - tn, ae - te), label="|autopilot - truth|")
    axs[0].set_ylabel("horizontal error (m)")
    axs[0].legend(fontsize=8)
    dist = np.hypot(tn - _col(rows, "target_n_m"), te - _col(rows, "target_e_m"))
    axs[1].plot(t, dist, label="truth to the current target")
    hold = np.array([r.get("phase") == "hold" and bool(r.get("holding")) for r in rows])
    axs[1].plot(t, np.where(hold, dist, np.nan), "r.", ms=3, label="holding at the berth")
    axs[1].axhline(0.10, color="gray", ls=":", label="10 cm")
    axs[1].set_yscale("log")
    axs[1].set_ylabel("distance (m)")
    axs[1].legend(fontsize=8)
    sent_t = t[np.array([bool(r.get("est_sent")) for r in rows])]
    if sent_t.size > 1:
        axs[2].step(sent_t[1:], np.diff(sent_t), where="post", label="time between estimates sent")
    axs[2].axhline(GAP_LIMIT_S, color="r", ls=":", label=f"{GAP_LIMIT_S} s (EKF3 health)")
    axs[2].set_ylabel("gap (s)")
    axs[2].legend(fontsize=8)
    for key, label in (("ekf_pos_ratio", "horizontal position"), ("ekf_vel_ratio", "velocity"),
                       ("ekf_yaw_ratio", "yaw (compass_variance)")):
        axs[3].plot(t, _col(rows, key), label=label)
    axs[3].axhline(1.0, color="r", ls=":", label="1: the gate")
    axs[3].set_ylabel("EKF3 test ratio")
    axs[3].set_xlabel("time since the first frame (s, autopilot clock)")
    axs[3].legend(fontsize=8)
    errors = out_dir / "errors.png"
    fig.savefig(errors, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return [track, errors]
