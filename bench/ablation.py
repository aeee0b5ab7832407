"""What each step and online adapter of the filter does: the fault scenes with one switched off.

    python bench/ablation.py [--full] [--scenes a,b] [--rig thesis|rig2|FILE] [--workers N]
                             [--only NAME,NAME]

Every fault scene (its ``_short`` variant unless ``--full``) is rendered once and run
through the pipeline aided (the simulated autopilot's attitude) and unaided, once with
everything on (``all on``: the product), once with each switch off (``filter.steps.*``,
the decision steps of filters/steps.py; ``filter.adaptive_*`` and
``filter.attitude_bias_auto``, the adapters of filters/adapters.py), and once with all of
them off (``plain``: gates, the iterated update and the track life cycle only). One row
per variant, aided | unaided, summed or averaged over the scenes:

    pass     raw fixes injected bad (vispos/offline/faults.py) that passed into the filter
    goodrej  good fixes rejected
    >50cm    ok outputs more than 50 cm off (in brackets: outside their own 99.9 % ellipse)
    avail    mean availability (share of frames with a marker in view that have an ok output)
    NEES     mean over the scenes of the mean horizontal NEES of ok outputs (2 = consistent)
    worst    the largest scene NEES, and its scene
    med      median over the scenes of the median horizontal error of ok outputs (cm)

Nothing is asserted; the table says which step costs or buys what (issue 23; issue 24 asks
which of them make a start at range overconfident). ``--only`` limits the variants
(``all on``, ``plain``, or switch names such as ``steps.lockout``, ``adaptive_noise``).
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ADAPTERS = ("adaptive_noise", "adaptive_heave", "adaptive_attitude_noise", "attitude_bias_auto",
            "adaptive_gyro_yaw_noise", "adaptive_yaw_accel")


def variants() -> dict[str, dict[str, object]]:
    """Variant name -> config overrides (dotted keys)."""
    from vispos.config import FilterStepsConfig

    steps = [f"steps.{k}" for k in FilterStepsConfig.model_fields]
    out: dict[str, dict[str, object]] = {"all on": {}}
    for k in (*steps, *ADAPTERS):
        out[f"{k} off"] = {f"filter.{k}": False}
    out["plain"] = {f"filter.{k}": False for k in (*steps, *ADAPTERS)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the full scenes (default: the short ones)")
    ap.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    ap.add_argument("--rig", default=None, help="run every scene on this rig (default: each scene's own)")
    ap.add_argument("--workers", type=int, default=None, help="render processes (default: all cores)")
    ap.add_argument("--only", default=None, help="comma-separated variants (default: all)")
    args = ap.parse_args(argv)

    from vispos.config import config_with_overrides
    from vispos.offline.faults import render_scene, run_pipeline, score, select_scenes

    try:
        names = select_scenes(args.scenes)
    except ValueError as exc:
        ap.error(f"--scenes: {exc}")
    todo = variants()
    if args.only:
        want = [w.strip() for w in args.only.split(",")]
        unknown = [w for w in want if w not in todo and f"{w} off" not in todo]
        if unknown:
            ap.error(f"--only: unknown {unknown}; choose from {sorted(todo)}")
        todo = {k: v for k, v in todo.items() if k in want or k.removesuffix(" off") in want}
    runs = []
    t0 = time.perf_counter()
    for base in names:
        name = base if args.full else f"{base}_short"
        run = render_scene(name, workers=args.workers, config=args.rig)
        runs.append((base, run, run.cfg or run.scenario.load_rig_config()))
    print(f"ablation over {len(runs)} {'full' if args.full else 'short'} fault scenes "
          f"(rendered in {time.perf_counter() - t0:.0f} s); rig: {args.rig or 'each scene own'}")
    cols = ("pass", "goodrej", ">50cm", "avail", "NEES", "worst", "med")
    width = (5, 8, 8, 6, 8, 30, 6)
    head = f"{'variant':<32}|" + "".join(c.rjust(w) for c, w in zip(cols, width, strict=True)) + " |" \
        + "".join(c.rjust(w) for c, w in zip(cols, width, strict=True))
    print(" " * 32 + "|" + "aided".center(sum(width)) + " |" + "unaided".center(sum(width)))
    print(head)
    print("-" * len(head))
    for label, overrides in todo.items():
        halves = []
        for aided in (True, False):
            scores = []
            for base, run, cfg in runs:
                c = config_with_overrides(cfg, overrides, "bench/ablation.py") if overrides else cfg
                scores.append((base, score(run, run_pipeline(run, aided, c), c)))
            halves.append(_cells(scores))
        line = f"{label:<32}|" + "".join(v.rjust(w) for v, w in zip(halves[0], width, strict=True)) \
            + " |" + "".join(v.rjust(w) for v, w in zip(halves[1], width, strict=True))
        print(line, flush=True)
    print(f"({time.perf_counter() - t0:.0f} s in all)")
    return 0


def _cells(scores) -> list[str]:
    nees = [(s.nees_filtered, b) for b, s in scores if not math.isnan(s.nees_filtered)]
    meds = [v for _, s in scores for v in [_median(s)] if not math.isnan(v)]
    worst = max(nees) if nees else (float("nan"), "-")
    return [str(sum(s.bad_passed for _, s in scores)),
            str(sum(s.good_rejected for _, s in scores)),
            f"{sum(s.off_50cm for _, s in scores)}({sum(s.off_50cm_outside_ellipse for _, s in scores)})",
            _mean([s.availability for _, s in scores], ".3f"),
            f"{statistics.mean(v for v, _ in nees):.2f}" if nees else "-",
            f"{worst[0]:.2f} {worst[1][:20]}",
            f"{100 * statistics.median(meds):.1f}" if meds else "-"]


def _mean(vals: list[float], fmt: str) -> str:
    vals = [v for v in vals if not math.isnan(v)]
    return format(statistics.mean(vals), fmt) if vals else "-"


def _median(s) -> float:
    """The scene's median error over its range bins' medians (m), weighting bins alike."""
    vals = [v for v in s.median_by_range_m.values() if not math.isnan(v)]
    return statistics.median(vals) if vals else float("nan")


if __name__ == "__main__":
    sys.exit(main())
