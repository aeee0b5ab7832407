"""Covariance honesty over many renders: each fault scene's mean NEES, seed by seed.

    python bench/nees_seeds.py [--full] [--rig thesis|rig2|FILE] [--scenes a,b]
                               [--seeds N | --seeds a,b,c] [--workers N]

A short fault scene (the tests' ``_short`` variants, 5 s) has ~24 filtered outputs,
strongly correlated from one frame to the next: its mean NEES is a sample of one or two
independent stretches, and the same scene rendered with another seed (other image noise
and wave phases, the same faults and trajectory) moves it by a factor of 2-4. One seed's
value below 1 says little; the mean over many says whether the covariance is honest.

Each scene is rendered with its own seed and ``--seeds`` more (default 6: seeds 200-205;
a comma list names them) and processed aided and unaided (as bench/faults.py). Per scene:
the mean horizontal NEES of the ok outputs (filtered) and of the accepted raw fixes,
aided | unaided, as the mean over the seeds of each render's mean, with the lowest and
highest render in brackets; then the scenes whose mean over seeds lies outside the issue's
[1, 4] (2 dof x [0.5, 2]), the injected bad fixes that passed and the outputs > 50 cm off
outside their own 99.9 % ellipse over all renders (both must be 0). Nothing is asserted
here (tests/test_faults.py asserts the default seed's figures and the pooled NEES over the
seeds it names).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _job(args: tuple[str, int | None, str | None]) -> tuple[str, int | None, list[tuple]]:
    """(scene, seed, rig) -> per mode (aided, unaided): (NEES filtered, NEES raw, bad passed,
    unexplained > 50 cm)."""
    name, seed, rig = args
    from vispos.offline.faults import render_scene, run_pipeline, score
    from vispos.simulator import load_scenario

    sc = load_scenario(name)
    if seed is not None:
        sc = sc.model_copy(update={"seed": seed})
    run = render_scene(sc, workers=1, config=rig)
    cfg = run.cfg or run.scenario.load_rig_config()
    out = []
    for aided in (True, False):
        s = score(run, run_pipeline(run, aided, cfg), cfg)
        out.append((s.nees_filtered, s.nees_raw, s.bad_passed, s.off_50cm_outside_ellipse))
    return name, seed, out


def _cell(vals: list[float]) -> str:
    v = [x for x in vals if math.isfinite(x)]
    if not v:
        return "-".rjust(18)
    return f"{sum(v) / len(v):5.2f} ({min(v):4.2f}-{max(v):4.2f})".rjust(18)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--full", action="store_true", help="the full scenes (default: the short ones)")
    ap.add_argument("--rig", default=None, help="run every scene on this rig (default: the seed rig)")
    ap.add_argument("--scenes", default=None, help="comma-separated scene names (default: all)")
    ap.add_argument("--seeds", default="6",
                    help="how many seeds besides the scene's own (200, 201, ...), or a comma list")
    ap.add_argument("--workers", type=int, default=None, help="processes (default: all cores)")
    args = ap.parse_args(argv)

    from vispos.offline.faults import select_scenes

    try:
        names = select_scenes(args.scenes)
    except ValueError as exc:
        ap.error(f"--scenes: {exc}")
    try:
        if "," in args.seeds:
            seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
        else:
            seeds = list(range(200, 200 + int(args.seeds)))
    except ValueError:
        ap.error(f"--seeds {args.seeds!r}: a count or a comma list of integers")
    seeds = [None] + [s for s in seeds if s is not None]
    jobs = [(n if args.full else f"{n}_short", s, args.rig) for n in names for s in seeds]
    print(f"fault scenes ({'full' if args.full else 'short'}) on rig: {args.rig or 'seed rig'}; "
          f"{len(seeds)} renders each (own seed, {', '.join(str(s) for s in seeds[1:])})")
    cols = ["filtered aided", "raw", "filtered unaided"]
    print(f"{'scene':<22}" + "".join(c.rjust(18) for c in cols))
    t0 = time.perf_counter()
    results: dict[str, list[list[tuple]]] = {}
    skipped: set[str] = set()
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        futures = {n: [] for n in names}
        for job in jobs:
            base = job[0].removesuffix("_short")
            futures[base].append(pool.submit(_job, job))
        for base in names:
            rows = []
            for fut in futures[base]:
                try:
                    rows.append(fut.result()[2])
                except Exception as exc:  # a scene this rig cannot hold
                    print(f"{base:<22} cannot run: {exc}", flush=True)
                    skipped.add(base)
                    break
            if base in skipped:
                continue
            results[base] = rows
            print(f"{base:<22}" + _cell([r[0][0] for r in rows]) + _cell([r[0][1] for r in rows])
                  + _cell([r[1][0] for r in rows]), flush=True)
    print(f"{len(results)} scenes x {len(seeds)} renders in {time.perf_counter() - t0:.0f} s")
    outside = []
    bad = unexplained = 0
    for base, rows in results.items():
        for label, k, m in (("aided filtered", 0, 0), ("raw", 1, 0), ("unaided filtered", 0, 1)):
            v = [r[m][k] for r in rows if math.isfinite(r[m][k])]
            if v and not 1.0 <= sum(v) / len(v) <= 4.0:
                outside.append(f"{base} {label} {sum(v) / len(v):.2f}")
        bad += sum(r[m][2] for r in rows for m in (0, 1))
        unexplained += sum(r[m][3] for r in rows for m in (0, 1))
    print("mean over seeds outside [1, 4]: " + (", ".join(outside) if outside else "none"))
    print(f"injected bad fixes passed: {bad}; outputs > 50 cm off outside their 99.9 % ellipse: "
          f"{unexplained} (all renders, aided and unaided)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
