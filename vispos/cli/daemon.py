"""``vispos daemon``: the command (argument parsing); the service is vispos/daemon/runner.py.

Kept apart so that building the CLI parser does not import OpenCV and the filter.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def add_parser(sub) -> None:
    p = sub.add_parser(
        "daemon", help="run unattended: cameras in, MAVLink/NMEA out (systemd service)",
        description=("Run the vessel service: the cameras (or files/recordings) of the config's "
                     "daemon.sources through the pipeline to the outputs, with rotating logs, a "
                     "status file for `vispos status`, systemd notify and watchdog. Stops "
                     "cleanly on SIGTERM; SIGHUP reopens the logs."))
    p.add_argument("--config", metavar="FILE",
                   help="YAML config with a daemon section (see config/thesis.yaml); with "
                        "--recording the daemon section may be left out (default then: the "
                        "recording's rig.json)")
    p.add_argument("--recording", metavar="DIR",
                   help="play this recording (docs/formats.md) at its capture times, paced on "
                        "the wall clock, instead of daemon.sources: a bench test against an "
                        "autopilot or SITL")
    p.add_argument("--loop", nargs="?", const="bounce", choices=("bounce", "restart"),
                   metavar="MODE",
                   help="with --recording: play it again at the end, as a new stretch of time "
                        "(times keep increasing); MODE bounce (default: backward, then forward "
                        "again, so the vessel's path has no jump and the autopilot no hole) or "
                        "restart (from the start: a jump, the filter re-initialises)")
    p.add_argument("--log-dir", metavar="DIR", help="override daemon.logs.dir")
    p.add_argument("--status-file", metavar="FILE", help="override daemon.status_file")
    p.add_argument("--mavlink", metavar="URL", help="override outputs.mavlink.url")
    p.add_argument("--no-mavlink", action="store_true", help="do not send MAVLink")
    p.add_argument("--nmea", metavar="URL", help="send NMEA 0183 to URL (enables outputs.nmea)")
    p.add_argument("--no-nmea", action="store_true", help="do not send NMEA")
    p.add_argument("--live-view", action="store_true",
                   help="serve the live view to Foxglove / Lichtblick (outputs.live_view; "
                        "docs/foxglove.md)")
    p.add_argument("--live-port", type=int, metavar="N",
                   help="the live view's port (implies --live-view; 0: any free port, in the "
                        "event log and status.json)")
    p.set_defaults(handler=run_daemon)


def _config_and_daemon(args: argparse.Namespace):
    """The config and its daemon section, the recording's sources put in with --recording."""
    from vispos.config import load_config
    from vispos.daemon.config import (
        DaemonConfig,
        check_daemon_config,
        recording_sources,
        resolve_paths,
    )
    from vispos.errors import ConfigError

    if args.loop is not None and not args.recording:
        raise ConfigError("--loop: only with --recording DIR")
    if args.recording is None:
        if args.config is None:
            raise ConfigError("give --config FILE (with a daemon section), or --recording DIR")
        cfg = load_config(args.config)
        d = check_daemon_config(cfg, args.config)
        return cfg, resolve_paths(d, Path(args.config).resolve().parent), args.config
    rec = Path(args.recording).resolve()
    source = args.config or rec / "rig.json"
    if args.config is None and not (rec / "rig.json").is_file():
        raise ConfigError(f"--recording {args.recording}: no rig.json there; give --config FILE")
    cfg = load_config(source)
    sources = recording_sources(rec, cfg.is_stereo, args.loop is not None,
                                args.loop or "bounce")
    if cfg.daemon is None:
        d = DaemonConfig(sources=sources)
    else:
        d = cfg.daemon.model_copy(update={"sources": sources})
        cfg = cfg.model_copy(update={"daemon": d})
        d = check_daemon_config(cfg, str(source))
    return cfg, resolve_paths(d, Path(source).resolve().parent), str(source)


def run_daemon(args: argparse.Namespace) -> int:
    from vispos.cli import _make_mavlink, _make_nmea, live_view_config
    from vispos.daemon.config import usable_paths
    from vispos.daemon.runner import Daemon

    cfg, d, config_path = _config_and_daemon(args)
    cfg = live_view_config(cfg, args)
    upd = {}
    if args.log_dir:
        upd["logs"] = d.logs.model_copy(update={"dir": str(Path(args.log_dir).resolve())})
    if args.status_file:
        upd["status_file"] = str(Path(args.status_file).resolve())
    if upd:
        d = d.model_copy(update=upd)
    d, notes = usable_paths(d)  # the service's default paths need root (or systemd)
    outputs = []
    # the capture clock is UNIX time: latency, TIMESYNC and receive times on it, to the us
    mav = _make_mavlink(cfg, args, clock=time.time, receive_thread=True)
    if mav:
        outputs.append((mav[0], "mavlink", mav[1]))
    nmea = _make_nmea(cfg, args)
    if nmea:
        outputs.append((nmea[0], "nmea", nmea[1]))
    daemon = Daemon(cfg, d, outputs, config_path=str(Path(config_path).resolve()))
    for note in notes:
        daemon.event(note)
    return daemon.run()
