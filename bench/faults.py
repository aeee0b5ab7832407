"""The fault table (issue 3): every fault scene through the pipeline, aided and unaided.

    python bench/faults.py [--short] [--rig thesis|rig2|FILE] [--scenes a,b] [--workers N]
                           [--sea-state config|scene] [--set KEY=VALUE ...]
                           [--ahrs-tilt-bias ROLL_DEG,PITCH_DEG] [--seed N] [--start-range M]

``--seed N`` renders every scene with seed N instead of its own (other image noise and
wave phases, the same faults): the short scenes' NEES, a mean over ~24 correlated outputs,
spreads widely from seed to seed (0.6-4.6 over seeds 100-101, 2026-12-20), while
availability, outliers and rejections hold.

``--start-range M`` starts every scene M metres from the nearest marker (left camera to its
centre) instead of where the scene starts, approaching along the scene's first heading and
closing a fifth of the range over the scene's duration (vispos.offline.faults.starting_at),
with the scene's light, waves and faults: the fault suite from 15, 20 or 25 m (issue 24). The
time-windowed faults keep their times; a teleport's target is replaced by the straight path.

Each scene is rendered once (``--short``: its ``_short`` variant, the one the tests
run) and processed twice: *aided* (the simulated autopilot's attitude.csv
stream is given to the filter) and *unaided* (no attitude). One row per scene,
aided | unaided side by side:

    bad      raw fixes injected bad (error > 5 sigma of their own covariance and > 10 cm;
             see vispos/offline/faults.py)
    rej/pass of those, rejected (gate record accepted=false) / passed into the filter
    goodrej  good fixes rejected (not counting "redundant" and "waiting for initialisation")
    norec    raw fixes with no gate record (must be 0)
    >50cm    ok outputs more than 50 cm off (horizontal), and (in brackets) how many of
             those lay outside their own 99.9 % ellipse (chi2 2 dof 13.82; must be 0)
    avail    share of frames with a mapped marker in view that have an ok output
             (>= 0.90 except on the stall scene)
    recov    teleport: first frame seeing two markers -> first ok output with a new
             reset_counter (s; target <= 1)
    NEESf    mean horizontal NEES of ok outputs (2 = consistent; target [1, 4])
    NEESr    mean horizontal NEES of the raw fixes the filter accepted
    ms/f     pipeline milliseconds per frame

``--sea-state scene`` sets the filter's hull prior (``filter.heave_sigma_m``,
``tilt_sigma_rad``) to each scene's own waves (their RMS; vispos.simulator.scenario
WavesConfig.filter_sea_state), as a user who knew the water would; the default keeps the
config's (rougher water than most scenes). ``--set filter.heave_sigma_m=0.02`` overrides any
config key for every scene (the value is read as YAML). ``--ahrs-tilt-bias 1,-1`` gives the
simulated autopilot a constant roll/pitch error (degrees; ``attitude.tilt_bias_deg``, an
autopilot board not levelled to the cameras); ``--set filter.attitude_bias_sigma_rad=0.01``
lets the filter learn it.

After the table, the range of each NEES column and the scenes outside the issue's [1, 4],
then a second table: the median horizontal error of the ok outputs per range bin (left
camera to the nearest mapped marker), aided | unaided, against the issue's held-out
targets: aided <= 2 / 4 / 15 cm (< 4 / 4-7 / 7-12 m), unaided within 1.25 x the vertical
slice's 3 / 8 / 25 cm (3.75 / 10 / 31.25 cm). Medians above them are marked with '!'.
Absolute numbers and the time per frame are printed; nothing is asserted here
(tests/test_faults.py asserts the acceptance figures on the short scenes).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _f(v: float | None, fmt: str) -> str:
    if v is None:
        return "-"
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float) and math.isinf(v):
        return "never"
    return format(v, fmt)


def _cells(s, ms_per_frame: float) -> list[str]:
    return [f"{s.bad}", f"{s.bad_rejected}/{s.bad_passed}", f"{s.good_rejected}", f"{s.unrecorded}",
            f"{s.off_50cm}({s.off_50cm_outside_ellipse})", _f(s.availability, ".3f"),
            _f(s.recovery_s, ".2f"), _f(s.nees_filtered, ".2f"), _f(s.nees_raw, ".2f"),
            f"{ms_per_frame:.0f}"]


HEAD = ["bad", "rej/pass", "goodrej", "norec", ">50cm", "avail", "recov", "NEESf", "NEESr", "ms/f"]
WIDTH = [5, 9, 8, 6, 7, 6, 6, 9, 9, 5]


def _row(name: str, fixes: str, left: list[str], right: list[str]) -> str:
    a = "".join(c.rjust(w) for c, w in zip(left, WIDTH, strict=True))
    b = "".join(c.rjust(w) for c, w in zip(right, WIDTH, strict=True))
    return f"{name:<22}{fixes:>6} |{a} |{b}"


# issue 3's held-out medians (m) per range bin: aided, and 1.25 x the slice's (unaided)
# and issue 24's 12-20 m: vision-only median <= 20 cm (the fault scenes do not reach it)
MEDIAN_TARGET_M = {"aided": (0.02, 0.04, 0.15, 0.20), "unaided": (0.0375, 0.10, 0.3125, 0.20)}


def _median_cells(s, targets: tuple[float, ...]) -> list[str]:
    cells = []
    for v, lim in zip(s.median_by_range_m.values(), targets, strict=True):
        cells.append("-" if math.isnan(v) else f"{100 * v:.1f}{'!' if v > lim else ''}")
    return cells


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--short", action="store_true", help="the short variants (as the tests)")
    ap.add_argument("--rig", default=None,
                    help="run every scene on this rig (built-in config name or file; default: "
                         "each scene's own, the seed rig)")
    ap.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    ap.add_argument("--workers", type=int, default=None, help="render processes (default: all cores)")
    ap.add_argument("--sea-state", choices=("config", "scene"), default="config",
                    help="filter hull prior: the config's (default) or each scene's own waves")
    ap.add_argument("--ahrs-tilt-bias", default=None, metavar="ROLL_DEG,PITCH_DEG",
                    help="constant roll/pitch error of the simulated autopilot (degrees)")
    ap.add_argument("--seed", type=int, default=None,
                    help="render every scene with this seed instead of its own (noise, waves' phases)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a config key for every scene (repeatable; value read as YAML)")
    ap.add_argument("--start-range", type=float, default=None, metavar="M",
                    help="start every scene this far (m) from the nearest marker")
    args = ap.parse_args(argv)
    if args.start_range is not None and not 1.0 <= args.start_range <= 100.0:
        ap.error(f"--start-range {args.start_range:g}: metres from the nearest marker, 1 to 100")

    from vispos.config import config_with_overrides, parse_overrides
    from vispos.errors import ConfigError, ScenarioError
    from vispos.offline.faults import (
        AVAILABILITY_EXEMPT,
        render_scene,
        run_pipeline,
        score,
        select_scenes,
        starting_at,
        with_rig,
    )
    from vispos.simulator import load_scenario

    try:
        names = select_scenes(args.scenes)
    except ValueError as exc:
        ap.error(f"--scenes: {exc}")
    try:
        overrides = parse_overrides(args.set)
    except ConfigError as exc:
        ap.error(str(exc))
    tilt_bias = None
    if args.ahrs_tilt_bias:
        try:
            tilt_bias = [float(v) for v in args.ahrs_tilt_bias.split(",")]
        except ValueError:
            tilt_bias = []
        if len(tilt_bias) != 2:
            ap.error(f"--ahrs-tilt-bias {args.ahrs_tilt_bias!r}: expected ROLL_DEG,PITCH_DEG, e.g. 1,-1")
    rig = args.rig or "scene's own (seed rig)"
    print(f"fault scenes ({'short' if args.short else 'full'}) on rig: {rig}"
          + ("; filter sea state: each scene's waves" if args.sea_state == "scene" else "")
          + "".join(f"; {k} = {v}" for k, v in overrides.items())
          + (f"; autopilot tilt bias {tilt_bias} deg" if tilt_bias else "")
          + (f"; every scene from {args.start_range:g} m" if args.start_range is not None else ""))
    head = _row("scene", "fixes", HEAD, HEAD)
    print(" " * 28 + "|" + "aided (attitude.csv)".center(sum(WIDTH)) + " |"
          + "unaided (no attitude)".center(sum(WIDTH)))
    print(head)
    print("-" * len(head))
    problems = []
    nees: dict[str, list[tuple[str, float, float]]] = {"aided": [], "unaided": []}
    medians = []
    skipped: list[str] = []
    t_all = time.perf_counter()
    for base in names:
        name = f"{base}_short" if args.short else base
        scene = name
        rig_arg = args.rig
        if tilt_bias or args.seed is not None or args.start_range is not None:
            sc = load_scenario(name)
            if tilt_bias:
                sc = sc.model_copy(update={"attitude": sc.attitude.model_copy(
                    update={"tilt_bias_deg": tilt_bias})})
            if args.seed is not None:
                sc = sc.model_copy(update={"seed": args.seed})
            if args.start_range is not None:
                sc = starting_at(with_rig(sc, args.rig) if args.rig else sc, args.start_range,
                                 duration_s=sc.duration_s)
                rig_arg = None
            scene = sc
        try:
            run = render_scene(scene, workers=args.workers, config=rig_arg)
        except (ScenarioError, RuntimeError) as exc:
            # a scene this rig cannot hold (its phantom copies an id the rig's map lacks)
            why = str(exc).removeprefix("simulator worker set-up failed: ")
            print(f"{base:22} cannot run on this rig: {why}", flush=True)
            skipped.append(base)
            continue
        cfg = run.cfg or run.scenario.load_rig_config()
        extra = {}
        if args.sea_state == "scene":
            extra.update({f"filter.{k}": v for k, v in run.scenario.waves.filter_sea_state().items()})
        extra.update(overrides)
        try:
            cfg = config_with_overrides(cfg, extra, "--set / --sea-state") if extra else cfg
        except ConfigError as exc:
            ap.error(str(exc))
        cells = []
        scores = []
        for aided in (True, False):
            t0 = time.perf_counter()
            out = run_pipeline(run, aided, cfg)
            ms = 1000 * (time.perf_counter() - t0) / max(len(run.frames), 1)
            s = score(run, out, cfg)
            scores.append(s)
            cells.append(_cells(s, ms))
        print(_row(base, str(scores[0].fixes), cells[0], cells[1]), flush=True)
        medians.append((base, scores))
        for label, s in zip(("aided", "unaided"), scores, strict=True):
            nees[label].append((base, s.nees_filtered, s.nees_raw))
            why = []
            if s.off_50cm_outside_ellipse:
                why.append(f"{s.off_50cm_outside_ellipse} outputs > 50 cm off outside their ellipse")
            if base not in AVAILABILITY_EXEMPT and not s.availability >= 0.90:
                why.append(f"availability {s.availability:.3f} < 0.90")
            if s.unrecorded:
                why.append(f"{s.unrecorded} fixes without a gate record")
            if s.recovery_s is not None and not s.recovery_s <= 1.0:
                why.append(f"teleport recovery {_f(s.recovery_s, '.2f')} s > 1 s")
            if why:
                problems.append(f"{base} {label}: " + "; ".join(why))
    print("-" * len(head))
    print(f"{len(names) - len(skipped)} scenes in {time.perf_counter() - t_all:.0f} s"
          + (f" ({len(skipped)} cannot run on this rig: {', '.join(skipped)})" if skipped else ""))
    for label, rows in nees.items():
        # mean horizontal NEES against the issue's [1, 4] (2 dof x [0.5, 2])
        for what, k in (("filtered", 1), ("raw", 2)):
            vals = [(r[k], r[0]) for r in rows if math.isfinite(r[k])]
            if not vals:
                continue
            out = [f"{n} {v:.2f}" for v, n in sorted(vals) if not 1.0 <= v <= 4.0]
            print(f"NEES {label} {what}: {min(vals)[0]:.2f}-{max(vals)[0]:.2f}"
                  + (f"; outside [1, 4]: {', '.join(out)}" if out else "; all within [1, 4]"))
    bins = list(medians[0][1][0].median_by_range_m) if medians else []
    print()
    print("median horizontal error (cm) by range to the nearest marker; '!' above the target")
    sub = "".join(b.rjust(8) for b in bins)
    print(f"{'scene':<22} |{'aided (<= 2 / 4 / 15)'.center(len(sub))} |"
          f"{'unaided (<= 3.75 / 10 / 31.25)'.center(len(sub))}")
    print(f"{'':<22} |{sub} |{sub}")
    above = []
    for base, (sa, su) in medians:
        ca = _median_cells(sa, MEDIAN_TARGET_M["aided"])
        cu = _median_cells(su, MEDIAN_TARGET_M["unaided"])
        print(f"{base:<22} |" + "".join(c.rjust(8) for c in ca) + " |" + "".join(c.rjust(8) for c in cu))
        above += [f"{base} {lab} {b}" for lab, cells in (("aided", ca), ("unaided", cu))
                  for b, c in zip(bins, cells, strict=True) if c.endswith("!")]
    print("medians above the held-out targets: " + (", ".join(above) if above else "none"))
    if problems:
        print("not meeting the issue's targets:")
        for p in problems:
            print(f"  {p}")
    else:
        print("all scenes meet the issue's targets (no unexplained > 50 cm output, availability, "
              "gate records, recovery)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
