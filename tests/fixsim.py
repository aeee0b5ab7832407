"""A fix-level simulator for fast filter tests (no rendering): scenario truth -> raw fixes log.

Stereo fixes of every mapped marker (and one all-marker ``multi`` pose fix) in front of the left camera, with a
range-dependent anisotropic covariance (sigma along the line of sight
0.002 m * (r / 1 m)^2, across it 0.001 m * r / 1 m), noise drawn from exactly
that covariance (seeded), and a fraction of gross outliers (0.4 m off) that
the gate should reject; the scenario's autopilot attitude stream interleaved
as the pipeline does (samples up to each frame time first), one frame line
per frame. Written with vispos.io.logs's serialisers, so it is a real fixes log.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import yaml

from vispos.config import load_config
from vispos.geometry import Rig, ned_from_body_rpy
from vispos.io.logs import attitude_to_dict, fix_to_dict, frame_to_dict
from vispos.records import AttitudeSample, Fix
from vispos.simulator import load_scenario
from vispos.simulator.autopilot import attitude_rows
from vispos.simulator.trajectory import truth_rows


def approach_scenario(tmp: Path, duration_s: float = 24.0, fps: float = 5.0):
    """The `short` scenario stretched: 9 m -> 3 m in front of the quay in ``duration_s``."""
    d = load_scenario("short").model_dump(mode="json")
    d.update(duration_s=duration_s, fps=fps)
    d["trajectory"]["waypoints"] = [
        {"t_s": 0.0, "north_m": -9.0, "east_m": 0.4, "yaw_deg": 5.0},
        {"t_s": duration_s / 2, "north_m": -6.0, "east_m": -0.3, "yaw_deg": -3.0},
        {"t_s": duration_s, "north_m": -3.0, "east_m": 0.2, "yaw_deg": 2.0}]
    p = tmp / "approach.yaml"
    p.write_text(yaml.safe_dump(d))
    return load_scenario(p)


def write_synthetic_log(scenario, out_dir: Path, seed: int = 3, outlier_rate: float = 0.05):
    """Write fixes.jsonl and truth.csv for ``scenario``; returns (fixes path, truth path)."""
    cfg = load_config(scenario.config_path())
    rig = Rig.from_config(cfg)
    truth = truth_rows(scenario)
    att = [AttitudeSample(*map(float, r)) for r in attitude_rows(scenario)]
    rng = np.random.default_rng(seed)
    t_frames = scenario.t0_s + np.arange(scenario.n_frames) / scenario.fps
    lines: list[dict] = []
    k = 0
    for i, t in enumerate(t_frames):
        while k < len(att) and att[k].t_s <= t:
            lines.append(attitude_to_dict(att[k]))
            k += 1
        x = np.array([np.interp(t, truth[:, 0], truth[:, c]) for c in range(1, 7)])
        p, R = x[:3], ned_from_body_rpy(*x[3:])
        n_fix = 0
        for mid, m in rig.markers.items():
            m_body = R.T @ (m.center_ned_m - p)
            los = m_body - rig.left.t_body_cam_m
            r = float(np.linalg.norm(los))
            u = los / r
            a = np.cross(u, [0.0, 0.0, 1.0])
            a /= np.linalg.norm(a)
            b = np.cross(u, a)
            U = np.column_stack([u, a, b])
            C = U @ np.diag([(0.002 * r * r) ** 2, (0.001 * r) ** 2, (0.001 * r) ** 2]) @ U.T
            z = m_body + np.linalg.cholesky(C) @ rng.standard_normal(3)
            if rng.random() < outlier_rate:
                z = z + np.array([0.0, 0.4, 0.0])
            p_fix = m.center_ned_m - R @ z
            lines.append(fix_to_dict(Fix(
                t_s=float(t), marker_id=int(mid), method="stereo", p_marker_body_m=z,
                cov_body_m2=C, p_ned_m=p_fix, cov_ned_m2=R @ C @ R.T, yaw_rad=None,
                yaw_var_rad2=None, range_m=r, reproj_px=0.2, frame_index=i)))
            n_fix += 1
        # the frame's all-marker pose fix (initialises the filter; redundant afterwards)
        r0 = float(np.linalg.norm(p - np.mean([m.center_ned_m for m in rig.markers.values()], 0)))
        sig = np.array([0.003 * r0 * r0] * 3 + [0.01, 0.01, 0.004 * r0])
        e = sig * rng.standard_normal(6)
        cov_pose = np.diag(sig ** 2)
        lines.append(fix_to_dict(Fix(
            t_s=float(t), marker_id=tuple(rig.markers), method="multi", p_marker_body_m=None,
            cov_body_m2=None, p_ned_m=p + e[:3], cov_ned_m2=cov_pose[:3, :3],
            yaw_rad=float(x[5] + e[5]), yaw_var_rad2=float(sig[5] ** 2), range_m=r0,
            reproj_px=0.2, frame_index=i, rpy_rad=x[3:] + e[3:], cov_pose=cov_pose)))
        n_fix += 1
        lines.append(frame_to_dict(float(t), i, n_fix))
    out_dir.mkdir(parents=True, exist_ok=True)
    fixes = out_dir / "fixes.jsonl"
    fixes.write_text("".join(json.dumps(d, separators=(",", ":")) + "\n" for d in lines))
    tpath = out_dir / "truth.csv"
    with tpath.open("w") as fh:
        fh.write("t_s,north_m,east_m,down_m,roll_rad,pitch_rad,yaw_rad\n")
        for row in truth:
            fh.write(",".join(repr(float(v)) for v in row) + "\n")
    return fixes, tpath
