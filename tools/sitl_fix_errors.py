"""Each vision fix of a closed-loop run against the harness's truth (docs/closed_loop.md).

    python tools/sitl_fix_errors.py RUN_DIR [--mission dock_15m] [--from-s T --to-s T]

For every stereo / mono fix in ``RUN_DIR/fixes.jsonl`` it takes the truth of the frame it
came from (``closed_loop.jsonl``: body origin in dock NED, yaw; roll and pitch are taken as 0,
so use it on ``--calm`` runs, where SITL's boat is level) and the marker's surveyed centre
(the mission's ``markers``), and prints the marker's true position in the body frame
against the fix's ``p_marker_body_m``: the error along body x (range, forward) and y
(lateral), each with the fix's own 1-sigma (``cov_body_m2``, plus the truth's own degE7 step:
~3 mm rms north, which dominates the z of fixes nearer than ~6 m) and z = error / sigma. Then a
table per method and range bin: rms z of x and y (1 when the sigma is right), the largest
|error|, the median claimed sigma. Fixes of the filter's own fused estimate are not
scored here (``filtered.jsonl`` is, by vispos sitl's summary).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def marker_in_body_m(marker_ned_m, p_ned_m, yaw_rad: float) -> np.ndarray:
    """A dock-NED point in body FRD of a level vessel at ``p_ned_m`` heading ``yaw_rad``."""
    d = np.asarray(marker_ned_m, float) - np.asarray(p_ned_m, float)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([c * d[0] + s * d[1], -s * d[0] + c * d[1], d[2]])


M_PER_DEG = 111_320.0  # metres per degree of latitude (and of longitude at the equator)


def fix_errors(run_dir: Path, markers: dict[int, list[float]], lat_deg: float = 63.43) -> list[dict]:
    """One row per single-marker fix: t_s, method, marker, range_m, err_x/y_m (body x
    forward, y right), sigma_x/y_m (the fix's own, with the truth's degE7 step added)."""
    truth = {}
    for line in (run_dir / "closed_loop.jsonl").read_text().splitlines():
        r = json.loads(line)
        truth[round(r["t_s"], 4)] = r
    out = []
    for line in (run_dir / "fixes.jsonl").read_text().splitlines():
        f = json.loads(line)
        if f.get("p_marker_body_m") is None or f.get("marker_id") not in markers:
            continue
        r = truth.get(round(f["t_s"], 4))
        if r is None:
            continue
        p = [r["truth_n_m"], r["truth_e_m"], r["truth_d_m"]]
        true_b = marker_in_body_m(markers[f["marker_id"]], p, r["truth_yaw_rad"])
        err = np.asarray(f["p_marker_body_m"]) - true_b
        # the truth's own step: SIMSTATE's lat/lng are degE7 (1.1 cm north, 0.5 cm east at
        # 63 deg N), a uniform error of step^2 / 12 added to the fix's variance (level boat:
        # rotated into body x, y by the yaw)
        q_ned = np.diag([(1e-7 * M_PER_DEG) ** 2,
                         (1e-7 * M_PER_DEG * math.cos(math.radians(lat_deg))) ** 2]) / 12.0
        c, s = math.cos(r["truth_yaw_rad"]), math.sin(r["truth_yaw_rad"])
        rot = np.array([[c, s], [-s, c]])
        cov = np.asarray(f["cov_body_m2"], float).copy()
        cov[:2, :2] += rot @ q_ned @ rot.T
        out.append({"t_s": f["t_s"], "method": f["method"], "marker": f["marker_id"],
                    "range_m": float(np.linalg.norm(true_b)), "err_x_m": float(err[0]),
                    "err_y_m": float(err[1]), "sigma_x_m": float(math.sqrt(cov[0, 0])),
                    "sigma_y_m": float(math.sqrt(cov[1, 1]))})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_dir", type=Path)
    ap.add_argument("--mission", default=None, help="mission name or YAML (default: the run's)")
    ap.add_argument("--from-s", type=float, default=-math.inf)
    ap.add_argument("--to-s", type=float, default=math.inf)
    ap.add_argument("--rows", action="store_true", help="print every fix, not only the table")
    a = ap.parse_args(argv)
    from vispos.sitl.harness import mission_scenario, with_mission_markers
    from vispos.sitl.mission import load_mission

    name = a.mission or json.loads((a.run_dir / "summary.json").read_text())["mission"]
    m = load_mission(name)
    cfg = with_mission_markers(mission_scenario(m).load_rig_config(), m)
    rows = [x for x in fix_errors(a.run_dir, {k.id: k.center_ned_m for k in cfg.markers},
                                  cfg.datum.lat_deg)
            if a.from_s <= x["t_s"] <= a.to_s]
    if a.rows:
        for x in rows:
            print(f"{x['t_s']:8.3f} {x['method']:10s} id {x['marker']} {x['range_m']:6.2f} m  "
                  f"x {x['err_x_m']:+.3f} (sigma {x['sigma_x_m']:.3f}, z {x['err_x_m'] / x['sigma_x_m']:+.1f})  "
                  f"y {x['err_y_m']:+.3f} (sigma {x['sigma_y_m']:.3f}, z {x['err_y_m'] / x['sigma_y_m']:+.1f})")
    print("method      range m    n  rms z_x  rms z_y  max|err_x|  max|err_y|  med sigma_x  med sigma_y")
    groups: dict[tuple[str, int], list[dict]] = {}
    for x in rows:
        groups.setdefault((x["method"], int(x["range_m"] // 3) * 3), []).append(x)
    for (meth, lo), g in sorted(groups.items()):
        zx = np.array([x["err_x_m"] / x["sigma_x_m"] for x in g])
        zy = np.array([x["err_y_m"] / x["sigma_y_m"] for x in g])
        print(f"{meth:10s} {lo:3d}-{lo + 3:<3d} {len(g):5d} {np.sqrt(np.mean(zx ** 2)):8.2f} "
              f"{np.sqrt(np.mean(zy ** 2)):8.2f} {max(abs(x['err_x_m']) for x in g):11.3f} "
              f"{max(abs(x['err_y_m']) for x in g):11.3f} {np.median([x['sigma_x_m'] for x in g]):12.4f} "
              f"{np.median([x['sigma_y_m'] for x in g]):12.4f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
