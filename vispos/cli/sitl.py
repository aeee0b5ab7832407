"""``vispos sitl``: the closed loop with an autopilot (the harness is vispos/sitl/harness.py).

    vispos sitl run MISSION --mavlink URL [--out DIR] [--calm] [--no-attitude] [--fps HZ]
                                         [--max-s S]
    vispos sitl home MISSION          the --home argument for ArduPilot SITL
    vispos sitl plot RUN_DIR          track.png and errors.png
"""

from __future__ import annotations


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sitl", help="closed loop with an autopilot: render from its pose, send it our estimates",
        description=("Dock a simulated boat on vision alone: the autopilot's true pose -> "
                     "rendered stereo pair -> pipeline -> VISION_POSITION_ESTIMATE "
                     "(docs/closed_loop.md)."))
    s = p.add_subparsers(dest="sitl_command", required=True, metavar="SUBCOMMAND")
    r = s.add_parser("run", help="run a mission against an autopilot")
    r.add_argument("mission", metavar="MISSION", help="built-in mission (dock_15m, dock_25m) or YAML")
    r.add_argument("--mavlink", metavar="URL", default="tcp:127.0.0.1:5762",
                   help="the autopilot's link (default tcp:127.0.0.1:5762, SITL's SERIAL1)")
    r.add_argument("--config", metavar="FILE", help="rig config (default: the scenario's)")
    r.add_argument("--out", metavar="DIR", help="output directory (default ./vispos_out/sitl_<mission>)")
    r.add_argument("--calm", action="store_true", help="no waves (mission key waves: false)")
    r.add_argument("--no-attitude", action="store_true",
                   help="vision only (mission key use_autopilot_attitude: false)")
    r.add_argument("--fps", type=float, metavar="HZ",
                   help="camera frames per second of autopilot time (mission key fps)")
    r.add_argument("--max-s", type=float, metavar="S", help="stop after S autopilot seconds")
    r.set_defaults(handler=run)
    h = s.add_parser("home", help="print ArduPilot SITL's --home LAT,LON,ALT,HEADING for a mission")
    h.add_argument("mission", metavar="MISSION")
    h.add_argument("--config", metavar="FILE", help="rig config (default: the scenario's)")
    h.set_defaults(handler=home)
    g = s.add_parser("plot", help="track.png and errors.png of a run directory")
    g.add_argument("run_dir", metavar="RUN_DIR")
    g.add_argument("--out", metavar="DIR", help="where the PNGs go (default RUN_DIR)")
    g.set_defaults(handler=plot)


def _mission_and_config(args, overrides=None):
    from vispos.config import load_config
    from vispos.sitl.harness import mission_scenario
    from vispos.sitl.mission import load_mission

    mission = load_mission(args.mission, overrides)
    cfg = load_config(args.config) if args.config else mission_scenario(mission).load_rig_config()
    return mission, cfg


def mission_overrides(args) -> dict:
    """The mission keys the command line sets (validated with the mission)."""
    overrides: dict = {}
    if args.calm:
        overrides["waves"] = False
    if args.no_attitude:
        overrides["use_autopilot_attitude"] = False
    if args.fps is not None:
        overrides["fps"] = args.fps
    return overrides


def _interrupt(signum, frame):
    raise KeyboardInterrupt


def run(args) -> int:
    import json
    import signal
    from pathlib import Path

    from vispos.bridges.transports import open_transport
    from vispos.errors import VisposError
    from vispos.sitl.harness import ClosedLoop

    mission, cfg = _mission_and_config(args, mission_overrides(args))
    name = Path(mission.source).stem + ("_calm" if args.calm else "") + \
        ("_noatt" if args.no_attitude else "") + (f"_{args.fps:g}fps" if args.fps else "")
    out = Path(args.out) if args.out else Path("vispos_out") / f"sitl_{name}"
    try:
        transport = open_transport(args.mavlink)
    except (ValueError, OSError) as exc:
        raise VisposError(f"--mavlink: {exc}") from None
    loop = ClosedLoop(mission, transport, out, cfg=cfg, max_s=args.max_s,
                      log=lambda s: print(f"vispos sitl: {s}", flush=True))
    # SIGTERM (a script stopping the run; a background job ignores SIGINT) ends the run as
    # Ctrl-C does: with its summary written
    signal.signal(signal.SIGTERM, _interrupt)
    summary = loop.run()
    keys = ("frames", "frames_skipped", "mission_finished", "refused", "interrupted",
            "berth_error_m", "cross_track_m",
            "ok_gap_s", "not_ok_s", "nees_2d_mean", "ekf_pos_ratio_max", "ekf_vel_ratio_max",
            "ekf_yaw_ratio_max", "failsafe_texts",
            "viso_delay_ms_advice", "renders_ms", "vision_ms")
    print(json.dumps({k: summary[k] for k in keys}, indent=1))
    print(f"vispos sitl: {out / 'summary.json'}, closed_loop.csv; plots: vispos sitl plot {out}")
    return 0


def home(args) -> int:
    from vispos.sitl.geo import home_argument

    mission, cfg = _mission_and_config(args)
    s = mission.start
    print(home_argument(s.north_m, s.east_m, s.yaw_deg, cfg.datum))
    return 0


def plot(args) -> int:
    from vispos.sitl.plot import plot_run

    for p in plot_run(args.run_dir, args.out):
        print(p)
    return 0
