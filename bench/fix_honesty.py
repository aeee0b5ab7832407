"""How honest each kind of fix is at range, against truth: the long-range scenes' raw fixes.

    python bench/fix_honesty.py [--seeds 2401,2402,2403] [--rigs thesis,rig2]
                                [--scenes long_range,long_range_dusk] [--no-learned]
                                [--workers N] [--set KEY=VALUE ...]

Each scene of bench/long_range.py (the same options) is rendered once per rig and seed and run
through the pipeline (no autopilot attitude); every fix that passed its checks is compared with
the true pose at its capture time through the filter's own measurement model
(vispos/filters/measurement.py ``FixModel``: what the EKF would be told). One row per rig,
light, method and range bin (left camera to the nearest marker, true pose):

    n              fixes
    NEES/dof       mean of the fix's centre innovation's NEES per degree of freedom (3: the
                   marker centre in the body frame for per-marker fixes, north / east / down
                   for a multi fix; 1 = honest, above it over-sure)
    yaw z          rms of (yaw error / claimed yaw sigma) of the fixes that measure yaw (the
                   stereo fix's marker orientation, the multi fix's heading; 1 = honest)

docs/faults.md "The photometric fit's scale" quotes these. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from long_range import add_scene_arguments, scene_grid  # noqa: E402

BINS = ((0.0, 7.0, "< 7 m"), (7.0, 12.0, "7-12 m"), (12.0, 20.0, "12-20 m"), (20.0, math.inf, "> 20 m"))


def fix_rows(cfg, run) -> list[tuple[str, str, float, float]]:
    """(method, range bin, centre NEES per dof, yaw z or nan) of each checked fix of one
    rendered run through a fresh pipeline of ``cfg`` (unaided: vispos.offline.faults.run_pipeline)."""
    from vispos.filters.measurement import FixModel, Linearisation
    from vispos.filters.state import DIM, PITCH, ROLL, YAW, D, E, N
    from vispos.geometry import Rig, wrap_angle
    from vispos.offline.faults import run_pipeline
    from vispos.offline.metrics import Truth

    rig = Rig.from_config(cfg)
    truth = Truth(run.truth_rows)
    model = FixModel({i: m.center_ned_m for i, m in rig.markers.items()}, cfg.filter)
    rows = []
    for f in run_pipeline(run, aided=False, cfg=cfg).fixes:
        if (f.extra or {}).get("check_failed"):
            continue
        g = truth.at(f.t_s)
        if g is None:
            continue
        pos, rpy = g
        rng = min(float(np.linalg.norm(m.center_ned_m[:2] - pos[:2])) for m in rig.markers.values())
        band = next(b for lo, hi, b in BINS if lo <= rng < hi)
        x = np.zeros(DIM)
        x[[N, E, D]] = pos
        x[ROLL], x[PITCH], x[YAW] = rpy
        lin = Linearisation(x)
        if f.method == "multi":
            z, _, h, R = model.model(f, lin)
            y = z - h
            y[3:] = wrap_angle(y[3:])
            yaw_z = float(y[5]) / math.sqrt(R[5, 5])
        else:
            z, _, h, R = model.model(f, lin, with_yaw=True)
            y = z - h
            yaw_z = float(wrap_angle(y[3])) / math.sqrt(R[3, 3]) if len(z) == 4 else math.nan
        c = y[:3]
        rows.append((f.method, band, float(c @ np.linalg.solve(R[:3, :3], c)) / 3.0, yaw_z))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(ap)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="config override for every run (repeatable)")
    args = ap.parse_args(argv)
    import cv2

    from vispos.config import config_with_overrides, parse_overrides
    from vispos.offline.faults import render_scene

    cv2.setNumThreads(1)
    over = {"learned_detector.enabled": not args.no_learned, **parse_overrides(args.set)}
    groups: dict[tuple[str, str, str, str], list[tuple[float, float]]] = {}
    for scene, rig, _seed, sc in scene_grid(args):
        run = render_scene(sc, workers=args.workers)
        cfg = config_with_overrides(run.scenario.load_rig_config(), over, "bench/fix_honesty.py")
        light = "dusk" if "dusk" in scene else "day"
        for method, band, nees, yaw_z in fix_rows(cfg, run):
            method = "mono" if method.startswith("mono") else method
            groups.setdefault((rig, light, method, band), []).append((nees, yaw_z))
    print(f"fix honesty against truth: scenes {args.scenes}, rigs {args.rigs}, seeds {args.seeds}, "
          f"learned detector {'off' if args.no_learned else 'on'}")
    print(f"{'rig':8}{'light':6}{'method':8}{'range':>9}{'n':>7}{'NEES/dof':>10}{'yaw z':>8}")
    for (rig, light, method, band), vals in sorted(groups.items()):
        a = np.array(vals)
        yz = a[:, 1][np.isfinite(a[:, 1])]
        yaw = f"{math.sqrt(float(np.mean(yz ** 2))):8.2f}" if len(yz) else f"{'-':>8}"
        print(f"{rig:8}{light:6}{method:8}{band:>9}{len(a):7d}{np.mean(a[:, 0]):10.2f}{yaw}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
