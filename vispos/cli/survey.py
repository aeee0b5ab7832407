"""``vispos survey``: build the marker map from stereo recordings, or check a measured one.

    vispos survey --config CFG --recording DIR [--recording DIR2 ...] [--origin ID]
                  [--surveyed ID:N,E,D ...] [--ids 6,7 --size-m 0.2628] [--out map.yaml]
                  [--config-out FULL.yaml]
    vispos survey --config CFG --recording DIR --check [--tolerance-m 0.03]

The cameras, stereo extrinsics and dictionary come from ``--config``; the markers to
survey are its ``markers`` (sizes; positions only for the origin) plus ``--ids``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from vispos.errors import VisposError
from vispos.files import write_atomic

if TYPE_CHECKING:
    from vispos.setup.survey import SurveyResult
# numpy, yaml, scipy and vispos.setup.survey are imported when the command runs, not with the parser


def add_parser(sub) -> None:
    p = sub.add_parser(
        "survey", help="marker map from stereo recordings of the quay (or check a measured map)",
        description=("Fit the poses of markers seen together from several positions (bundle "
                     "adjustment over both cameras) relative to an origin marker or to surveyed "
                     "points, with the residual of each marker; or, with --check, compare the "
                     "config's hand-measured map with what the cameras see."))
    p.add_argument("--config", required=True, metavar="FILE",
                   help="config with the calibrated cameras/stereo, dictionary and the markers (sizes)")
    p.add_argument("--recording", required=True, action="append", metavar="DIR",
                   help="stereo recording of the quay (repeat for several)")
    p.add_argument("--ids", metavar="IDS", help="survey these ids too (not in the config's map)")
    p.add_argument("--size-m", type=float, metavar="M", help="black-square side of the --ids markers")
    p.add_argument("--origin", type=int, metavar="ID",
                   help="marker whose pose is held as given (default: the first mapped marker seen)")
    p.add_argument("--origin-pose", metavar="N,E,D,FACING_DEG",
                   help="the origin marker's pose (default: its center_ned_m/facing_deg in the config)")
    p.add_argument("--surveyed", action="append", default=[], metavar="ID:N,E,D",
                   help="a surveyed marker centre (dock NED, m); the map is re-aligned onto these "
                        "(rotation about down + translation); repeat")
    p.add_argument("--check", action="store_true",
                   help="compare the config's map with what the cameras see; exit 1 on a disagreement")
    p.add_argument("--tolerance-m", type=float, default=0.03,
                   help="--check: largest accepted disagreement (default 0.03 m)")
    p.add_argument("--out", default="survey.yaml", metavar="FILE",
                   help="the markers section (YAML, residuals as comments; default survey.yaml)")
    p.add_argument("--config-out", metavar="FILE", help="also write the whole config with the new map")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=run)


def _floats(text: str, n: int, what: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != n:
        raise VisposError(f"{what} must be {n} comma-separated numbers, got {text!r}")
    return v



def format_markers(res: SurveyResult) -> str:
    lines = [f"# vispos survey: {res.frames_used} frames, corner RMS {res.rms_px:.3f} px, "
             f"origin marker {res.origin_id}",
             "markers:"]
    for m in res.markers.values():
        c = ", ".join(f"{v:.4f}" for v in m.center_ned_m)
        note = "origin (pose given)" if m.fixed else f"1-sigma {m.sigma_m * 1000:.1f} mm"
        extra = ""
        if m.marker_id in res.surveyed_residuals_m:
            extra = f", {res.surveyed_residuals_m[m.marker_id] * 1000:.1f} mm from its surveyed point"
        lines.append(f"  - {{id: {m.marker_id}, size_m: {m.size_m:g}, center_ned_m: [{c}], "
                     f"facing_deg: {m.facing_deg:.2f}}}   # {m.views} views, RMS {m.rms_px:.2f} px, "
                     f"{note}{extra}")
    return "\n".join(lines) + "\n"


def run(args) -> int:
    import numpy as np
    import yaml

    from vispos.config import config_from_dict, load_config
    from vispos.io.sources import RecordingSource
    from vispos.progress import Progress
    from vispos.setup.markers import parse_ids
    from vispos.setup.survey import apply_surveyed_points, check_map, collect, fit_map

    cfg = load_config(args.config)
    sizes = {m.id: m.size_m for m in cfg.markers}
    if args.ids:
        extra = [i for i in parse_ids(args.ids) if i not in sizes]
        if extra and args.size_m is None:
            raise VisposError(f"--ids {', '.join(map(str, extra))} are not in the config's map: give --size-m")
        for i in extra:
            sizes[i] = float(args.size_m)
    surveyed = {}
    for s in args.surveyed:
        mid, _, rest = s.partition(":")
        if not mid.strip().isdigit():
            raise VisposError(f"--surveyed must be ID:N,E,D, got {s!r}")
        surveyed[int(mid)] = np.array(_floats(rest, 3, "--surveyed N,E,D"))
    if args.origin is not None and args.origin not in sizes:
        raise VisposError(f"--origin {args.origin} is not a survey marker (config map or --ids)")
    strangers = sorted(set(surveyed) - set(sizes))
    if strangers:
        raise VisposError(f"--surveyed markers {', '.join(map(str, strangers))} are not survey markers "
                          "(config map or --ids)")
    sources = [RecordingSource(r) for r in args.recording]
    frames_obs = []
    with Progress("vispos survey: detecting", sum(len(s) for s in sources), args.quiet) as prog:
        for src in sources:
            frames_obs += collect(cfg, sizes, src, progress=prog.advance)
    seen = sorted({o.marker_id for fo in frames_obs for o in fo})
    mapped = {m.id: m for m in cfg.markers}
    origin = args.origin
    if origin is None:
        candidates = [m.id for m in cfg.markers if m.id in seen] or seen
        if not candidates:
            raise VisposError("no frame shows two or more of the survey markers together")
        origin = candidates[0]
    if origin not in sizes:
        raise VisposError(f"--origin {origin} is not a survey marker (config map or --ids)")
    if args.origin_pose:
        n, e, d, fdeg = _floats(args.origin_pose, 4, "--origin-pose")
        o_center, o_facing = [n, e, d], fdeg
    elif origin in mapped:
        o_center, o_facing = mapped[origin].center_ned_m, mapped[origin].facing_deg
    else:
        raise VisposError(f"origin marker {origin} is not in the config's map: give --origin-pose")
    res = fit_map(cfg, frames_obs, sizes, origin, o_center, o_facing)
    if surveyed:
        res = apply_surveyed_points(res, surveyed)

    if args.check:
        rows = check_map(cfg, res, args.tolerance_m)
        bad = 0
        for r in rows:
            d = r.seen_center_ned_m - r.map_center_ned_m
            ok = r.distance_m <= args.tolerance_m
            bad += not ok
            mc = ", ".join(f"{v:.3f}" for v in r.map_center_ned_m)
            sc = ", ".join(f"{v:.3f}" for v in r.seen_center_ned_m)
            status = "OK" if ok else "PROBLEM"
            print(f"{status:<8} marker {r.marker_id}: map [{mc}], cameras see [{sc}]: "
                  f"{r.distance_m * 100:.1f} cm off (N {d[0] * 100:+.1f}, E {d[1] * 100:+.1f}, "
                  f"D {d[2] * 100:+.1f} cm), facing {r.facing_diff_deg:+.1f} deg"
                  + ("" if ok else f" > {args.tolerance_m * 100:g} cm"))
        unseen = sorted(set(mapped) - set(res.markers))
        for i in unseen:
            print(f"WARN     marker {i}: never seen together with other markers: not checked")
        print(f"vispos survey --check: {'PROBLEM' if bad else 'OK'} ({bad} of {len(rows)} markers "
              f"disagree by more than {args.tolerance_m * 100:g} cm; {res.frames_used} frames, corner RMS "
              f"{res.rms_px:.2f} px)")
        return 1 if bad else 0

    text = format_markers(res)
    full = None
    if args.config_out:
        # the config as written (comments aside); a rig.json: the config it stands for
        data = yaml.safe_load(Path(args.config).read_text()) if args.config.endswith((".yaml", ".yml")) \
            else cfg.model_dump(mode="json")
        data["markers"] = [{"id": m.marker_id, "size_m": m.size_m,
                            "center_ned_m": [round(float(v), 5) for v in m.center_ned_m],
                            "facing_deg": round(m.facing_deg, 3)} for m in res.markers.values()]
        config_from_dict(data, source=f"{args.config} + survey")
        full = yaml.safe_dump(data, sort_keys=False, default_flow_style=None)
    write_atomic(Path(args.out), text)
    report = Path(args.out).with_suffix(".json")
    write_atomic(report, json.dumps({
        "origin_id": res.origin_id, "frames_used": res.frames_used, "rms_px": res.rms_px,
        "surveyed_residuals_m": {str(k): v for k, v in res.surveyed_residuals_m.items()},
        "markers": [{"id": m.marker_id, "size_m": m.size_m, "center_ned_m": m.center_ned_m.tolist(),
                     "facing_deg": m.facing_deg, "views": m.views, "rms_px": m.rms_px,
                     "sigma_m": m.sigma_m, "fixed": m.fixed} for m in res.markers.values()]},
        indent=1) + "\n")
    if full is not None:
        write_atomic(Path(args.config_out), full)
    print(f"vispos survey: {len(res.markers)} markers from {res.frames_used} frames, corner RMS "
          f"{res.rms_px:.3f} px, origin marker {res.origin_id}")
    for m in res.markers.values():
        c = ", ".join(f"{v:+.3f}" for v in m.center_ned_m)
        note = "origin" if m.fixed else f"1-sigma {m.sigma_m * 1000:.1f} mm"
        sv = (f", {res.surveyed_residuals_m[m.marker_id] * 1000:.1f} mm from surveyed point"
              if m.marker_id in res.surveyed_residuals_m else "")
        print(f"  marker {m.marker_id}: [{c}] m, facing {m.facing_deg:.1f} deg, {m.views} views, "
              f"RMS {m.rms_px:.2f} px, {note}{sv}")
    missing = sorted(set(sizes) - set(res.markers))
    if missing:
        print(f"  not seen with other markers: {', '.join(map(str, missing))}")
    print(f"wrote {args.out}, {report}" + (f", {args.config_out}" if full else ""))
    return 0
