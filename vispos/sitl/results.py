"""What a closed-loop run shows a user: per-frame rows and their summary (pure functions).

One row per rendered frame (``closed_loop.jsonl``, the same columns flattened in
``closed_loop.csv``): autopilot time ``t_s`` (s since its boot), the mission's leg and
phase, whether the leg's target was reached (``holding``), the target, the truth the frame
was rendered from (dock NED m; yaw rad), our estimate (status, position, 1-sigma north/east
m, whether the bridge sent it and if not why: ``est_withheld``), the autopilot's own
position (LOCAL_POSITION_NED) and heading (ATTITUDE), its EKF flags and position, velocity
and yaw test ratios, and the loop's costs: render and pipeline wall milliseconds,
``lag_s`` (autopilot time between capture and the estimate going out).

The summary (``summary.json``, :func:`summarise`):

* berth error: while holding on a ``hold`` leg, from the leg's ``settle_s`` after the hold
  opened, the true horizontal distance of the body origin from the target (median, 95th
  percentile, max, m); the frames before that apart (``berth_entry_m``: the boat still
  closing on the target from the leg's arrive radius); also our estimate's and the
  autopilot's error against the truth while holding;
* cross-track error: on ``approach`` legs, the true distance from the straight line from
  where the leg began to its target (median, max, m);
* gaps: the longest time between estimates sent while our status stays ``ok`` (a stretch
  not ``ok`` is a refusal and ends the count; it is reported as ``not_ok_s``);
* honesty: the mean 2-D NEES of ``ok`` estimates against the truth (2 when the covariance
  is right);
* the EKF: its worst horizontal position, velocity and yaw (EKF_STATUS_REPORT
  ``compass_variance``: the external-nav yaw's) innovation test ratios (1 = its gate), and
  every STATUSTEXT that says failsafe or "not healthy".
"""

from __future__ import annotations

import math

import numpy as np

GAP_LIMIT_S = 0.3  # ArduPilot's external-nav health limit

CSV_COLUMNS = (
    "t_s", "index", "leg", "phase", "holding", "target_n_m", "target_e_m",
    "truth_n_m", "truth_e_m", "truth_d_m", "truth_yaw_rad",
    "est_status", "est_n_m", "est_e_m", "est_sigma_n_m", "est_sigma_e_m", "est_sent", "est_withheld",
    "ap_n_m", "ap_e_m", "ap_yaw_rad", "ekf_flags", "ekf_pos_ratio", "ekf_vel_ratio", "ekf_yaw_ratio",
    "render_ms", "vision_ms", "lag_s",
)


def flat_row(row: dict) -> list:
    """A row's values in :data:`CSV_COLUMNS` order (missing values empty)."""
    out = []
    for c in CSV_COLUMNS:
        v = row.get(c)
        out.append("" if v is None else (f"{v:.6f}" if isinstance(v, float) else v))
    return out


def _q(values, p: float) -> float | None:
    return None if not values else round(float(np.quantile(values, p)), 4)


def _stats(values) -> dict:
    return {"n": len(values), "median": _q(values, 0.5), "p95": _q(values, 0.95),
            "max": None if not values else round(float(np.max(values)), 4)}


def cross_track_m(p_ne, a_ne, b_ne) -> float:
    """Distance (m) of point p from the segment a -> b (north, east metres)."""
    p, a, b = (np.asarray(x, float) for x in (p_ne, a_ne, b_ne))
    ab = b - a
    L2 = float(ab @ ab)
    s = 0.0 if L2 == 0 else float(np.clip((p - a) @ ab / L2, 0.0, 1.0))
    return float(np.linalg.norm(p - (a + s * ab)))


def ok_gaps_s(rows: list[dict]) -> tuple[list[float], float]:
    """Gaps (s) between consecutive sent estimates inside stretches of ``ok`` status, and
    the total time (s) not ``ok`` (from a non-ok frame to the next frame)."""
    gaps, not_ok, last_sent = [], 0.0, None
    for prev, row in zip([None, *rows], rows, strict=False):
        if prev is not None and prev.get("est_status") != "ok":
            not_ok += row["t_s"] - prev["t_s"]
        if row.get("est_status") != "ok":
            last_sent = None
            continue
        if row.get("est_sent"):
            if last_sent is not None:
                gaps.append(row["t_s"] - last_sent)
            last_sent = row["t_s"]
    return gaps, not_ok


def summarise(rows: list[dict], leg_from: dict[str, tuple[float, float]],
              texts: list[str], truth_source: str,
              settle_s: dict[str, float] | None = None) -> dict:
    """The run's summary (see the module docstring); ``leg_from``: where each leg began
    (north, east m), ``texts``: the autopilot's STATUSTEXTs, ``settle_s``: each hold leg's
    settle time (s; Leg.settle_s, none: 0)."""
    berth, entry, est_hold, ap_hold, xtrack, nees = [], [], [], [], [], []
    by_leg: dict[str, dict] = {}
    opened: dict[str, float] = {}  # hold leg -> its first holding frame's time
    for r in rows:
        leg = r.get("leg")
        if leg is None or r.get("truth_n_m") is None:
            continue
        truth = np.array([r["truth_n_m"], r["truth_e_m"]])
        target = np.array([r["target_n_m"], r["target_e_m"]])
        if r["phase"] == "hold" and r.get("holding"):
            t_open = opened.setdefault(leg, r["t_s"])
            settled = r["t_s"] - t_open >= (settle_s or {}).get(leg, 0.0)
            (berth if settled else entry).append(float(np.linalg.norm(truth - target)))
            if r.get("est_status") == "ok":
                est_hold.append(float(np.hypot(r["est_n_m"] - truth[0], r["est_e_m"] - truth[1])))
            if r.get("ap_n_m") is not None:
                ap_hold.append(float(np.hypot(r["ap_n_m"] - truth[0], r["ap_e_m"] - truth[1])))
        if r["phase"] == "approach" and leg in leg_from:
            xtrack.append(cross_track_m(truth, leg_from[leg], target))
        by_leg.setdefault(leg, {"frames": 0, "ok": 0})
        by_leg[leg]["frames"] += 1
        by_leg[leg]["ok"] += r.get("est_status") == "ok"
    for r in rows:
        if r.get("est_status") == "ok" and r.get("truth_n_m") is not None and r.get("est_sigma_n_m"):
            dn = (r["est_n_m"] - r["truth_n_m"]) / r["est_sigma_n_m"]
            de = (r["est_e_m"] - r["truth_e_m"]) / r["est_sigma_e_m"]
            nees.append(dn * dn + de * de)
    gaps, not_ok = ok_gaps_s(rows)
    frame_dt = [b["t_s"] - a["t_s"] for a, b in zip(rows, rows[1:], strict=False)]
    def ekf_max(key: str) -> float | None:
        v = [r[key] for r in rows if r.get(key) is not None]
        return None if not v else round(float(max(v)), 3)

    lags = [r["lag_s"] for r in rows if r.get("lag_s") is not None]
    failsafes = [t for t in texts if "failsafe" in t.lower() or "not healthy" in t.lower()]
    return {
        "truth": truth_source if truth_source != "local_position" else "autopilot estimate (not truth)",
        "frames": len(rows),
        "frame_interval_s": _stats(frame_dt),
        "berth_error_m": _stats(berth),
        "berth_entry_m": _stats(entry),
        "estimate_error_holding_m": _stats(est_hold),
        "autopilot_error_holding_m": _stats(ap_hold),
        "cross_track_m": _stats(xtrack),
        "ok_gap_s": {**_stats(gaps), f"over_{GAP_LIMIT_S:g}_s": sum(g > GAP_LIMIT_S for g in gaps)},
        "not_ok_s": round(not_ok, 3),
        "nees_2d_mean": None if not nees else round(float(np.mean(nees)), 3),
        "ekf_pos_ratio_max": ekf_max("ekf_pos_ratio"),
        "ekf_vel_ratio_max": ekf_max("ekf_vel_ratio"),
        "ekf_yaw_ratio_max": ekf_max("ekf_yaw_ratio"),
        "lag_s": _stats(lags),
        "viso_delay_ms_advice": None if not lags else int(round(1000 * float(np.median(lags)))),
        "legs": by_leg,
        "failsafe_texts": failsafes,
        "estimates_sent": sum(bool(r.get("est_sent")) for r in rows),
        "renders_ms": _stats([r["render_ms"] for r in rows if r.get("render_ms") is not None]),
        "vision_ms": _stats([r["vision_ms"] for r in rows if r.get("vision_ms") is not None]),
    }


def finite_or_none(x) -> float | None:
    return None if x is None or not math.isfinite(float(x)) else float(x)
