"""``vispos process``: frames -> raw fixes only, many recordings in parallel (vispos/offline/process.py)."""

from __future__ import annotations

import sys


def add_parser(sub) -> None:
    p = sub.add_parser(
        "process", help="frames -> raw fixes (fixes.jsonl) for one or many recordings",
        description=(
            "Run detection and fixes (no filter) on each recording and write "
            "OUT/<recording name>/fixes.jsonl (with the attitude samples and one frame line per "
            "processed frame, so `vispos replay` reproduces `vispos run` exactly) and a copy of "
            "truth.csv. Recordings are processed in parallel, one per process; a progress bar "
            "per recording and a summary table at the end. Exit status 2 if any recording failed."))
    p.add_argument("--config", metavar="FILE",
                   help="YAML config for every recording (default: each recording's rig.json)")
    p.add_argument("--recording", metavar="DIR", nargs="+", required=True,
                   help="one or more docs/formats.md recording directories")
    p.add_argument("--out", metavar="DIR", required=True, help="output root directory")
    p.add_argument("--jobs", type=int, default=None,
                   help="processes at once (default: all cores, at most one per recording)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(handler=run)


def run(args) -> int:
    from vispos.config import load_config
    from vispos.errors import VisposError
    from vispos.offline.process import format_summary, process_many

    if args.jobs is not None and args.jobs < 1:
        raise VisposError(f"--jobs must be >= 1, got {args.jobs}")
    if args.config:
        load_config(args.config)  # fail once, here, with the key that is wrong
    rows = process_many(args.config, args.recording, args.out, jobs=args.jobs, quiet=args.quiet)
    print(format_summary(rows))
    failed = [r for r in rows if r.error]
    for r in failed:
        print(f"vispos: error: {r.recording}: {r.error}", file=sys.stderr)
    return 2 if failed else 0
