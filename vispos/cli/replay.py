"""``vispos replay``: raw fixes log -> the live filter -> filtered log (vispos/offline/replay.py)."""

from __future__ import annotations

import sys
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "replay", help="raw fixes log -> filtered log (the live filter, other settings)",
        description=(
            "Feed FIXES.jsonl (fixes, attitude and frame lines, in file order) to the same filter "
            "as `vispos run` and write the filtered log with its gate records. With the run's "
            "config the output is byte-identical to the run's filtered.jsonl."))
    p.add_argument("fixes", metavar="FIXES.jsonl", help="raw fixes log (vispos run / process)")
    p.add_argument("--config", metavar="FILE", required=True, help="YAML config (or rig.json)")
    p.add_argument("--out", metavar="FILE", required=True, help="filtered log to write")
    p.add_argument("--skip-bad-lines", action="store_true",
                   help="skip lines that are not valid log lines (counted) instead of stopping")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    from vispos.cli import add_recording_arguments

    add_recording_arguments(p)
    p.set_defaults(handler=run)


def run(args) -> int:
    import time

    from vispos.cli import make_recorders
    from vispos.config import load_config
    from vispos.files import write_lines_atomic
    from vispos.offline.replay import read_fix_log, replay
    from vispos.progress import Progress

    t0 = time.perf_counter()
    cfg = load_config(args.config)
    log = read_fix_log(args.fixes, skip_bad=args.skip_bad_lines)
    recorders = make_recorders(cfg, args)
    try:
        with Progress(f"vispos replay {Path(args.fixes).name}", len(log.frames) or None,
                      args.quiet) as prog:
            res = replay(cfg, log, progress=prog.advance, recorders=recorders)
    finally:
        for rec in recorders:
            rec.close()
    write_lines_atomic(args.out, res.lines())
    gates = res.gates
    ok = sum(1 for e in res.estimates if e.status == "ok")
    print(f"vispos replay: {res.frames} frames, {len(log.fixes)} fixes, "
          f"{sum(g.accepted for g in gates)} fused, {len(gates) - sum(g.accepted for g in gates)} "
          f"not fused, {len(res.estimates)} outputs ({ok} ok) in {time.perf_counter() - t0:.1f} s "
          f"-> {args.out}")
    if log.bad_lines:
        print(f"  skipped {log.bad_lines} bad line(s), e.g. {log.bad_examples[0]}")
    if log.cut_off:
        print(f"  {log.cut_off}")
    for w in res.warnings[:10]:
        print(f"  warning: {w}", file=sys.stderr)
    return 0
