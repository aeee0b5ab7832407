"""``vispos metrics``: filtered log (+ raw fixes) against ground truth (vispos/offline/evaluation.py)."""

from __future__ import annotations

import json


def add_parser(sub) -> None:
    p = sub.add_parser(
        "metrics", help="score a filtered log against ground truth",
        description=(
            "Horizontal and vertical error of the filtered output (status ok) by range bin "
            "(median, p95, max), outliers > 0.5 m, availability, NEES, gate acceptance and NIS per "
            "method; with --fixes also the raw fixes' error table. Truth: truth.csv in the dock "
            "frame, or t_s,lat_deg,lon_deg,alt_m (RTK) converted through the config's datum."))
    p.add_argument("filtered", metavar="FILTERED.jsonl", help="filtered log (run / replay)")
    p.add_argument("--truth", metavar="CSV", required=True, help="truth track (see above)")
    p.add_argument("--config", metavar="FILE", required=True,
                   help="YAML config or rig.json: marker map (range bins) and datum")
    p.add_argument("--fixes", metavar="FIXES.jsonl",
                   help="raw fixes log: raw error table, availability over its frames")
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    p.add_argument("--skip-bad-lines", action="store_true",
                   help="skip bad log lines / truth rows (counted) instead of stopping")
    p.set_defaults(handler=run)


def load_inputs(args):
    """(rig, truth, filtered log, fix log or None) from the common options."""
    from vispos.config import load_config
    from vispos.geometry import Rig
    from vispos.offline.evaluation import read_filtered_log, read_truth_track
    from vispos.offline.replay import read_fix_log

    cfg = load_config(args.config)
    truth = read_truth_track(args.truth, cfg.datum, skip_bad=args.skip_bad_lines)
    filt = read_filtered_log(args.filtered, skip_bad=args.skip_bad_lines)
    fixlog = read_fix_log(args.fixes, skip_bad=args.skip_bad_lines) if args.fixes else None
    return cfg, Rig.from_config(cfg), truth, filt, fixlog


def metrics_of(rig, truth, filt, fixlog) -> dict:
    from vispos.offline.evaluation import compute_metrics

    m = compute_metrics(rig, truth, filt.estimates, filt.gates,
                        fixes=fixlog.fixes if fixlog else None,
                        frame_times_s=[f.t_s for f in fixlog.frames] if fixlog else None)
    m["bad_lines_skipped"] = {"filtered": filt.bad_lines,
                              "fixes": fixlog.bad_lines if fixlog else 0}
    # a last line cut off mid-write (a pulled plug) and left out, per log, or null
    m["cut_off_last_line"] = {"filtered": filt.cut_off, "fixes": fixlog.cut_off if fixlog else None}
    return m


def run(args) -> int:
    from vispos.offline.evaluation import format_metrics

    _, rig, truth, filt, fixlog = load_inputs(args)
    m = metrics_of(rig, truth, filt, fixlog)
    if args.json:
        print(json.dumps(m, indent=1, allow_nan=False))
    else:
        print(format_metrics(m))
        skipped = m["bad_lines_skipped"]
        if skipped["filtered"] or skipped["fixes"]:
            print(f"bad lines skipped: {skipped['filtered']} in the filtered log, "
                  f"{skipped['fixes']} in the fixes log")
        for cut in m["cut_off_last_line"].values():
            if cut:
                print(cut)
    return 0
