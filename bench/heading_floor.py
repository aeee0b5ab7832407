"""What the frames themselves allow at range: vispos' error at 12-20 m beside a reference
filter of the frames' own headings, tuned on the truth (issue 24).

    python bench/heading_floor.py [--seeds 2401,2402,2403] [--rigs thesis,rig2]
                                  [--scenes long_range,long_range_dusk] [--no-learned]
                                  [--workers N] [--lo 12] [--hi 20]

At range the horizontal error is almost all across the line of sight, range x heading error
(bench/long_range.py prints the split), and with two markers 0.8 m apart a frame's heading
rests on their depth difference: a few degrees a frame at 12-20 m. How much of that can any
heading filter take out? Each scene of bench/long_range.py is rendered once per rig and seed
and run unaided (vision only). For every capture time the filter fused, those fixes alone give
that frame's own heading and variance: the flat prior (vispos.filters.track.flat_start_state:
nothing of north, east and heading; the hull prior on height and tilt), linearised at the true
pose and iterated (vispos.filters.measurement.batch_update). A constant-yaw-rate Kalman filter
of those headings alone (white yaw acceleration), its noise density picked per run from
:data:`Q_GRID` as the one that gives the smallest median error there (chosen with the truth:
no filter running at sea can tune itself this well), and the same with a Rauch-Tung-Striebel
smoother (the frames after each one used too), are the references. One row per run, at
``--lo``-``--hi`` m (left camera to the nearest marker, true pose):

    frames     fused capture times in the bin
    sd         median of the frames' own heading sigma (deg)
    z          rms of (frame heading error / its sigma): 1 = the frames' claims are honest
    rate       rms of the true heading rate over the run (deg/s): the waves turning the hull
    vispos     median horizontal error of vispos' ok outputs (cm), and its mean NEES
               (2 dof: 2 = consistent)
    filter     median |range x heading error| (cm) of the reference filter, and its density
               (rad/s^2)
    smoother   the same for the smoother (not causal: a floor no real-time filter reaches)

then the medians pooled over the runs. Nothing is asserted: this is the yardstick for the
issue's 20 cm (vision-only 12-20 m median), not a test.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

# yaw-acceleration densities (rad/s^2) the reference filter is tried with
Q_GRID = (0.003, 0.005, 0.01, 0.02, 0.03, 0.05, 0.1, 0.2, 0.3)
# a frame heading poorer than this (rad) is no heading (one marker's mono fixes)
MAX_FRAME_SIGMA_RAD = math.radians(30.0)


def frame_headings(run, out, cfg) -> list[tuple[float, float, float, float, float]]:
    """(t_s, frame heading, its variance, true heading, range m) of each fused capture time:
    its fused fixes alone from the flat prior, linearised at the true pose, iterated (rad,
    rad^2; the frame heading unwrapped to within pi of the true one)."""
    from vispos.filters.measurement import FixModel, batch_update
    from vispos.filters.state import DIM, PITCH, ROLL, YAW, D, E, N
    from vispos.filters.track import flat_start_state
    from vispos.geometry import Rig, ned_from_body_rpy, wrap_angle
    from vispos.offline.faults import match_gates
    from vispos.offline.metrics import Truth, camera_range_m
    from vispos.records import GateReason

    rig, truth = Rig.from_config(cfg), Truth(run.truth_rows)
    model = FixModel({i: m.center_ned_m for i, m in rig.markers.items()}, cfg.filter)
    fused: dict[float, list] = {}
    for f, g in zip(out.fixes, match_gates(out.fixes, out.gates), strict=True):
        if g is not None and g.accepted and g.kind in (GateReason.FUSED, GateReason.REINITIALISED):
            fused.setdefault(f.t_s, []).append(f)
    tilt_prior = (np.zeros(2), np.full(2, cfg.filter.attitude_bias_sigma_rad ** 2))
    rows = []
    for t, fixes in sorted(fused.items()):
        tp = truth.at(t)
        if tp is None:
            continue
        p, rpy = tp
        x = np.zeros(DIM)
        x[[N, E, D]] = p
        x[[ROLL, PITCH, YAW]] = rpy
        xf, Pf = flat_start_state(None, x, cfg.filter, None, tilt_prior)
        xf, Pf = batch_update(xf, Pf, fixes, model, max_iter=10)
        if not Pf[YAW, YAW] < MAX_FRAME_SIGMA_RAD ** 2:
            continue
        psi = rpy[2] + float(wrap_angle(xf[YAW] - rpy[2]))
        rows.append((t, psi, float(Pf[YAW, YAW]), float(rpy[2]), camera_range_m(rig, p, ned_from_body_rpy(*rpy))))
    return rows


def heading_filter(t: np.ndarray, z: np.ndarray, r: np.ndarray, q: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(filtered, smoothed) heading (rad) of headings ``z`` (rad) at times ``t`` (s) with
    variances ``r`` (rad^2): constant yaw rate, white yaw acceleration of density ``q``
    (rad/s^2); the smoother is Rauch-Tung-Striebel over the filter's pass."""
    n = len(t)
    x = np.array([z[0], 0.0])
    P = np.diag([r[0], math.radians(5.0) ** 2])
    xs, Ps, xp, Pp, Fs = [], [], [], [], []
    for k in range(n):
        if k:
            dt = t[k] - t[k - 1]
            F = np.array([[1.0, dt], [0.0, 1.0]])
            Q = q * q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
            x, P = F @ x, F @ P @ F.T + Q
            Fs.append(F)
        xp.append(x)
        Pp.append(P)
        s = P[0, 0] + r[k]
        K = P[:, 0] / s
        x = x + K * (z[k] - x[0])
        P = P - np.outer(K, P[0])
        xs.append(x)
        Ps.append(P)
    smooth = [xs[-1]]
    for k in range(n - 2, -1, -1):
        C = Ps[k] @ Fs[k].T @ np.linalg.inv(Pp[k + 1])
        smooth.insert(0, xs[k] + C @ (smooth[0] - xp[k + 1]))
    return np.array([v[0] for v in xs]), np.array([v[0] for v in smooth])


def main(argv: list[str] | None = None) -> int:
    from long_range import _scored, add_scene_arguments, scene_grid  # bench/, beside this script

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(ap)
    ap.add_argument("--lo", type=float, default=12.0, help="range bin's lower end (m)")
    ap.add_argument("--hi", type=float, default=20.0, help="range bin's upper end (m)")
    args = ap.parse_args(argv)

    from vispos.config import config_with_overrides
    from vispos.offline.faults import render_scene, run_pipeline

    t0 = time.perf_counter()
    head = (f"{'run':34}{'frames':>7}{'sd':>6}{'z':>6}{'rate':>6}   {'vispos':>6} {'NEES':>5}"
            f"   {'config q':>8}   {'filter':>6} {'q':>5}   {'smoother':>8} {'q':>5}")
    print(f"unaided, learned detector {'off' if args.no_learned else 'on'}, at {args.lo:g}-{args.hi:g} m")
    print(head)
    pooled = {"vispos": [], "at config q": [], "filter": [], "smoother": []}
    for scene, rig_name, seed, sc in scene_grid(args):
        run = render_scene(sc, workers=args.workers)
        cfg = config_with_overrides(run.scenario.load_rig_config(),
                                    {"learned_detector.enabled": not args.no_learned},
                                    "bench/heading_floor.py")
        out = run_pipeline(run, False, cfg)
        name = f"{scene}@{rig_name} seed {seed}"
        # vispos' ok outputs in the bin as bench/long_range.py scores them: (range m,
        # horizontal error m, horizontal NEES, ...)
        scored = [row for row in _scored(run, out, cfg)["rows"] if args.lo <= row[0] < args.hi]
        rows = frame_headings(run, out, cfg)
        if len(rows) < 3:
            print(f"{name:34}  fewer than 3 frame headings")
            continue
        t, z, r, y, rng = (np.array(c) for c in zip(*rows, strict=True))
        inbin = (rng >= args.lo) & (rng < args.hi)
        if not inbin.any():
            print(f"{name:34}  no frame at {args.lo:g}-{args.hi:g} m")
            continue
        rate = np.degrees(np.std(np.diff(np.unwrap(y)) / np.diff(t)))
        q_cfg = cfg.filter.yaw_accel_noise_radps2
        # per noise density: (filter, smoother) median |range x heading error| in the bin
        med = {q: tuple(float(np.median(np.abs(rng[inbin] * (est[inbin] - y[inbin]))))
                        for est in heading_filter(t, z, r, q))
               for q in sorted({*Q_GRID, q_cfg})}
        # the smallest median over the grid, the smallest density among equals
        best = {kind: min((med[q][i], q) for q in Q_GRID)
                for i, kind in enumerate(("filter", "smoother"))}
        own = med[q_cfg][0]
        pooled["at config q"].append(own)
        zr = math.sqrt(float(np.mean((z[inbin] - y[inbin]) ** 2 / r[inbin])))
        sd = math.degrees(float(np.median(np.sqrt(r[inbin]))))
        vis = "     -     -"
        if scored:
            vis_med = float(np.median([row[1] for row in scored]))
            pooled["vispos"].append(vis_med)
            vis = f"{100 * vis_med:6.1f} {np.mean([row[2] for row in scored]):5.2f}"
        vis += f"   {100 * own:8.1f}"
        pooled["filter"].append(best["filter"][0])
        pooled["smoother"].append(best["smoother"][0])
        print(f"{name:34}{int(inbin.sum()):7d}{sd:6.2f}{zr:6.2f}{rate:6.2f}   {vis}"
              f"   {100 * best['filter'][0]:6.1f} {best['filter'][1]:5.3f}"
              f"   {100 * best['smoother'][0]:8.1f} {best['smoother'][1]:5.3f}", flush=True)
    print("median of the runs' medians (cm): " + ", ".join(
        f"{k} {100 * np.median(v):.1f}" for k, v in pooled.items() if v))
    print(f"({time.perf_counter() - t0:.0f} s in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
