"""``vispos tune``: optuna search of the filter's noises and gate (vispos/offline/tune.py)."""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser(
        "tune", help="search the filter's noise and gate settings against ground truth (optuna)",
        description=(
            "Replay FIXES.jsonl with candidate filter settings, score each against the truth on "
            "the first part of the log (objective J = median horizontal error + 0.05 m * "
            "|ln(NEES/2)| + 0.5 m * (1 - availability)), report it on the held-back last part "
            "too, and write best.yaml (the whole config with the best filter settings), "
            "tune_report.md and trials.csv to --out."))
    p.add_argument("--config", metavar="FILE", required=True, help="starting config (YAML/rig.json)")
    p.add_argument("--fixes", metavar="FIXES.jsonl", required=True, help="raw fixes log")
    p.add_argument("--truth", metavar="CSV", required=True,
                   help="truth track (dock-frame truth.csv or t_s,lat_deg,lon_deg,alt_m)")
    p.add_argument("--out", metavar="DIR", default="vispos_tune", help="output directory")
    p.add_argument("--trials", type=int, default=50,
                   help="trials run by this command (all workers together; 0: only write the "
                        "best of an existing --storage study)")
    p.add_argument("--workers", type=int, default=1, help="worker processes on this machine")
    p.add_argument("--storage", metavar="URL",
                   help="optuna RDB storage shared by many workers/machines, e.g. "
                        "postgresql://user:pw@host:5432/db or sqlite:///study.db")
    p.add_argument("--study-name", default="vispos-tune", help="study name in --storage")
    p.add_argument("--seed", type=int, default=0, help="sampler seed (default 0)")
    p.add_argument("--worker-index", type=int, default=0,
                   help="this worker's index among machines sharing --storage (seed offset)")
    p.add_argument("--holdout", type=float, default=0.3,
                   help="fraction of the log's frames, at its end, held back (default 0.3)")
    p.add_argument("--skip-bad-lines", action="store_true",
                   help="skip bad log lines / truth rows (counted) instead of stopping")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=run)


def run(args) -> int:
    from pathlib import Path

    from vispos.config import load_config
    from vispos.offline.tune import Problem, format_result, tune, write_outputs

    cfg = load_config(args.config)
    problem = Problem(cfg, args.fixes, args.truth, args.holdout, args.skip_bad_lines)
    out = Path(args.out)
    result, study = tune(problem, args.trials, workers=args.workers, storage=args.storage,
                         study_name=args.study_name, seed=args.seed,
                         worker_index=args.worker_index, out_dir=out, quiet=args.quiet)
    best, report = write_outputs(result, study, out, f"{args.fixes} + {args.truth}")
    print(format_result(result))
    print(f"wrote {best}, {report}, {out / 'trials.csv'}")
    return 0
