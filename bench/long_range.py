"""Honest at range (issue 24): the long-range scenes on both rigs, several seeds, aided and not.

    python bench/long_range.py [--seeds 2401,2402,2403] [--rigs thesis,rig2]
                               [--scenes long_range,long_range_dusk] [--no-learned]
                               [--workers N] [--set KEY=VALUE ...] [--variant NAME:KEY=VALUE,...]
                               [--starts 5,10,15,20,25] [--render KEY=VALUE ...]

Each scene (built-in ``long_range``: 18.5 -> 9.3 m in daylight; ``long_range_dusk``: 20.5 ->
10.3 m at dusk with veiling glare) is rendered once per rig and seed and run through the
pipeline aided (the simulated autopilot's attitude) and unaided, with the learned detector on
(``--no-learned``: off), once per variant (default one, the config as it is; ``--variant``
adds one, repeatable, e.g. ``--variant wide:filter.advanced.start_prior_scale=100``). One row
per variant and mode, pooled over the scenes:

    ok       ok outputs, and availability (ok outputs / frames)
    first    mean range (m) of each run's first ok output
    wait     mean seconds from a run's first frame with a usable fix to its first ok output
    >50cm    ok outputs more than 50 cm off (horizontal), and (in brackets) those outside
             their own 99.9 % ellipse (chi-square 2 dof 13.82): the issue wants 0 of those
    NEES     mean horizontal NEES of all ok outputs (2 dof: 2 = consistent; the issue: [1, 4])
    7-12 / 12-20 m
             median horizontal error (cm) and mean horizontal NEES (2 dof: 2 = consistent) of
             the ok outputs in the bin (left camera to the nearest marker, true pose)
    yawz     rms of (heading error / claimed heading sigma) over the ok outputs beyond 12 m
             (1 = honest; the issue: the claimed heading sigma is several times too small)
    along / across
             median |horizontal error| (cm) along and across the line of sight (left camera
             to the nearest marker, horizontal) of the ok outputs at 12-20 m: range comes from
             the markers' size and disparity, the across part from the heading (range x
             heading error) and the bearing

and then the same per scene, rig and seed for the first variant. ``--starts R,...`` runs, instead
of the whole approaches, each scene's light, waves and rig from a start R m from the nearest
marker (vispos.offline.faults.starting_at: 8 s closing a fifth of the range), one row per start
range: ``wait`` is then the cost of the start (track confirmation included) at that range, and
``silent`` counts the runs that never gave an ``ok`` output (an honest refusal where the markers
are too small to trust). ``--lone-marker SIZE_M`` replaces each rig's map by one marker of that
size at the map's centre (issue 24's lone far marker); ``--add-marker 0.6,3`` adds one 0.6 m
marker 3 m along the wall from the map's centre (issue 24's dusk scene). ``--render KEY=VALUE``
changes how every scene is rendered (the scenario's keys, e.g. ``photometric.blur_sigma_px=1.0``,
``photometric.exposure_s=0.01``): our renderer made unlike itself, as another renderer's scenes
are. Nothing is asserted; the
issue's targets are 0 outputs > 50 cm outside their ellipse, NEES within [1, 4], vision-only
12-20 m median <= 20 cm.
"""

from __future__ import annotations

import argparse
import math
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from vispos.offline.metrics import CHI2_2DOF_999  # noqa: E402 - after the path


def _scored(run, out, cfg) -> dict:
    from vispos.geometry import Rig, ned_from_body_rpy, wrap_angle
    from vispos.offline.metrics import Truth, nearest_marker_ned_m, score_estimates

    rig, truth = Rig.from_config(cfg), Truth(run.truth_rows)
    ok = [e for e in out.estimates if e.status == "ok"]
    rows = []
    for s, est in zip(score_estimates(rig, truth, ok), (e for e in ok if truth.at(e.t_s) is not None),
                      strict=True):
        p, rpy = truth.at(est.t_s)
        yz = float(wrap_angle(est.yaw_rad - rpy[2])) / math.sqrt(est.yaw_var_rad2)
        cam, centre = nearest_marker_ned_m(rig, p, ned_from_body_rpy(*rpy))
        los = centre[:2] - cam[:2]
        u = los / max(float(np.linalg.norm(los)), 1e-9)
        e = np.asarray(est.p_ned_m, float)[:2] - p[:2]
        along, across = float(e @ u), float(e[1] * u[0] - e[0] * u[1])
        rows.append((s.range_m, s.horizontal_m, s.nees_horizontal, yz, est.t_s, along, across))
    seen = [f.t_s for f in out.fixes if not f.extra.get("check_failed")]
    # seconds from the first frame with a usable fix to the first ok output
    wait = rows[0][4] - min(seen) if rows and seen else None
    return {"rows": rows, "frames": len(run.frames), "wait": wait}


def _cells(results: list[dict]) -> str:
    rows = [r for res in results for r in res["rows"]]
    silent = sum(not res["rows"] for res in results)
    frames = sum(res["frames"] for res in results)
    firsts = [res["rows"][0][0] for res in results if res["rows"]]
    off = [r for r in rows if r[1] > 0.5]
    waits = [res["wait"] for res in results if res["wait"] is not None]
    out = [f"{len(rows):4d} {len(rows) / max(frames, 1):5.2f}",
           f"{np.mean(firsts):6.1f}" if firsts else "     -",
           f"{np.mean(waits):5.1f}" if waits else "    -",
           f"{silent:3d}/{len(results):<3d}",
           f"{len(off):4d}({sum(r[2] > CHI2_2DOF_999 for r in off):3d})",
           f"{np.mean([r[2] for r in rows]):5.2f}" if rows else "    -"]
    for lo, hi in ((7.0, 12.0), (12.0, 20.0)):
        b = [r for r in rows if lo <= r[0] < hi]
        out.append(f"{100 * np.median([r[1] for r in b]):6.1f} {np.mean([r[2] for r in b]):6.2f}"
                   if b else "     -      -")
    far = [r[3] for r in rows if r[0] >= 12.0]
    out.append(f"{math.sqrt(np.mean(np.square(far))):5.2f}" if far else "    -")
    b = [r for r in rows if 12.0 <= r[0] < 20.0]
    out.append(f"{100 * np.median(np.abs([r[5] for r in b])):5.1f} {100 * np.median(np.abs([r[6] for r in b])):6.1f}"
               if b else "    -      -")
    return "  ".join(out)


HEAD = ("  ok avail   first  wait silent   >50cm   NEES   7-12 m NEES  12-20 m NEES   yawz"
        "  along across")


def add_scene_arguments(ap: argparse.ArgumentParser) -> None:
    """The scenes' options, shared with bench/heading_floor.py: seeds, rigs, scenes, the
    learned detector and the render processes."""
    ap.add_argument("--seeds", default="2401,2402,2403")
    ap.add_argument("--rigs", default="thesis,rig2")
    ap.add_argument("--scenes", default="long_range,long_range_dusk")
    ap.add_argument("--no-learned", action="store_true", help="without the learned detector")
    ap.add_argument("--workers", type=int, default=None, help="render processes (default: all cores)")
    ap.add_argument("--render", action="append", default=[], metavar="KEY=VALUE",
                    help="override a scenario key in every scene (repeatable; value read as YAML), "
                         "e.g. photometric.blur_sigma_px=1.0: the scenes rendered unlike ours")


def scene_grid(args):
    """(scene name, rig name, seed, scenario) per scene x rig x seed of
    :func:`add_scene_arguments`' options, each scenario on its rig with its seed."""
    from vispos.config import parse_overrides
    from vispos.offline.faults import with_rig
    from vispos.simulator import load_scenario
    from vispos.simulator.scenario import scenario_with_overrides

    render = parse_overrides(args.render)
    for scene in args.scenes.split(","):
        for rig in args.rigs.split(","):
            for seed in (int(s) for s in args.seeds.split(",")):
                sc = load_scenario(scene).model_copy(update={"seed": seed})
                if render:
                    sc = scenario_with_overrides(sc, render, "--render")
                yield scene, rig, seed, with_rig(sc, rig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_scene_arguments(ap)
    ap.add_argument("--starts", default="", metavar="R,...",
                    help="start each scene this far (m) from the nearest marker instead (8 s runs)")
    ap.add_argument("--lone-marker", type=float, default=None, metavar="SIZE_M",
                    help="replace each rig's map by one marker this size (m) at its centre")
    ap.add_argument("--add-marker", default=None, metavar="SIZE_M,ALONG_M",
                    help="add one mapped marker this size (m) this far along the wall (m, + = right) "
                         "from each rig's map centre")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key in every variant (repeatable; value read as YAML)")
    ap.add_argument("--variant", action="append", default=[], metavar="NAME:KEY=VALUE,...",
                    help="one more variant with these overrides (repeatable)")
    args = ap.parse_args(argv)

    from vispos.config import config_with_overrides, parse_overrides
    from vispos.errors import ConfigError, ScenarioError
    from vispos.offline.faults import (
        render_scene,
        run_pipeline,
        starting_at,
        with_added_marker,
        with_lone_marker,
    )

    try:
        grid = list(scene_grid(args))  # scenarios only (cheap): a bad --render fails here
        base = parse_overrides(args.set)
        variants = {"config": base}
        for v in args.variant:
            name, _, spec = v.partition(":")
            variants[name] = {**base, **parse_overrides([s for s in spec.split(",") if s])}
    except (ConfigError, ScenarioError) as exc:
        ap.error(str(exc))
    for v in variants.values():
        v.setdefault("learned_detector.enabled", not args.no_learned)

    try:
        starts = [float(r) for r in args.starts.split(",") if r.strip()]
    except ValueError:
        ap.error(f"--starts: comma-separated ranges in metres, got {args.starts!r}")
    added = None
    if args.add_marker is not None:
        try:
            added = tuple(float(v) for v in args.add_marker.split(","))
            if len(added) != 2 or added[0] <= 0:
                raise ValueError
        except ValueError:
            ap.error(f"--add-marker: SIZE_M,ALONG_M with SIZE_M > 0, got {args.add_marker!r}")
    t0 = time.perf_counter()
    tmp = tempfile.TemporaryDirectory(prefix="vispos-long-range-")
    runs = []  # (group, name, run)
    for start in starts or [None]:
        for scene, rig, seed, sc in grid:
            if args.lone_marker is not None:
                sc = with_lone_marker(sc, args.lone_marker, tmp.name)
            if added is not None:
                sc = with_added_marker(sc, *added, tmp.name)
            group = "approach" if start is None else f"from {start:g} m"
            if start is not None:
                sc = starting_at(sc, start)
            runs.append((group, f"{scene}@{rig} seed {seed} {group}",
                         render_scene(sc, workers=args.workers)))
    print(f"{len(runs)} long-range runs rendered in {time.perf_counter() - t0:.0f} s; learned detector "
          f"{'off' if args.no_learned else 'on'}")
    print(f"{'variant':24}{'mode':9}{'runs':11}{HEAD}")
    per_run: dict[str, list] = {}
    for vname, over in variants.items():
        for aided in (True, False):
            by_group: dict[str, list] = {}
            for group, name, run in runs:
                cfg = config_with_overrides(run.scenario.load_rig_config(), over, "bench/long_range.py")
                res = _scored(run, run_pipeline(run, aided, cfg), cfg)
                by_group.setdefault(group, []).append(res)
                if vname == "config":
                    per_run.setdefault(name, []).append(res)
            for group, results in by_group.items():
                print(f"{vname:24}{'aided' if aided else 'unaided':9}{group:11}{_cells(results)}",
                      flush=True)
    print(f"\nper run, variant 'config' (aided | unaided):\n{'run':44}{HEAD} |{HEAD}")
    for name, (a, u) in per_run.items():
        print(f"{name:44}{_cells([a])} |{_cells([u])}")
    print(f"({time.perf_counter() - t0:.0f} s in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
