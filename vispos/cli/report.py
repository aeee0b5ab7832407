"""``vispos report``: PNG plots and a one-page Markdown summary (vispos/offline/report.py)."""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser(
        "report", help="plots (PNG) and a one-page summary of a filtered log against truth",
        description=(
            "Write trajectory.png, error_time.png, error_range.png, nis.png, gates.png, "
            "ellipses.png and report.md (embedding them, with the `vispos metrics` tables) "
            "to --out."))
    p.add_argument("filtered", metavar="FILTERED.jsonl", help="filtered log (run / replay)")
    p.add_argument("--truth", metavar="CSV", required=True,
                   help="truth track (dock-frame truth.csv or t_s,lat_deg,lon_deg,alt_m)")
    p.add_argument("--config", metavar="FILE", required=True,
                   help="YAML config or rig.json (markers, datum)")
    p.add_argument("--fixes", metavar="FIXES.jsonl", help="raw fixes log (raw fixes on the map)")
    p.add_argument("--out", metavar="DIR", required=True, help="output directory")
    p.add_argument("--title", default="vispos report", help="report title")
    p.add_argument("--skip-bad-lines", action="store_true",
                   help="skip bad log lines / truth rows (counted) instead of stopping")
    p.set_defaults(handler=run)


def run(args) -> int:
    from pathlib import Path

    from vispos.cli.metrics import load_inputs
    from vispos.offline.report import PLOTS, make_report

    _, rig, truth, filt, fixlog = load_inputs(args)
    make_report(rig, truth, filt.estimates, filt.gates, args.out,
                fixes=fixlog.fixes if fixlog else None,
                frame_times_s=[f.t_s for f in fixlog.frames] if fixlog else None,
                title=args.title)
    out = Path(args.out)
    print(f"vispos report: {out / 'report.md'} with " + ", ".join(f"{p}.png" for p in PLOTS))
    return 0
