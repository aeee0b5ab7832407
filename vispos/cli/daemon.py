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
    p.add_argument("--config", metavar="FILE", required=True,
                   help="YAML config with a daemon section (see config/thesis.yaml)")
    p.add_argument("--log-dir", metavar="DIR", help="override daemon.logs.dir")
    p.add_argument("--status-file", metavar="FILE", help="override daemon.status_file")
    p.add_argument("--mavlink", metavar="URL", help="override outputs.mavlink.url")
    p.add_argument("--no-mavlink", action="store_true", help="do not send MAVLink")
    p.add_argument("--nmea", metavar="URL", help="send NMEA 0183 to URL (enables outputs.nmea)")
    p.add_argument("--no-nmea", action="store_true", help="do not send NMEA")
    p.set_defaults(handler=run_daemon)


def run_daemon(args: argparse.Namespace) -> int:
    from vispos.cli import _make_mavlink, _make_nmea
    from vispos.config import load_config
    from vispos.daemon.config import check_daemon_config, resolve_paths
    from vispos.daemon.runner import Daemon

    cfg = load_config(args.config)
    d = check_daemon_config(cfg, args.config)
    d = resolve_paths(d, Path(args.config).resolve().parent)
    upd = {}
    if args.log_dir:
        upd["logs"] = d.logs.model_copy(update={"dir": str(Path(args.log_dir).resolve())})
    if args.status_file:
        upd["status_file"] = str(Path(args.status_file).resolve())
    if upd:
        d = d.model_copy(update=upd)
    outputs = []
    # the capture clock is UNIX time: latency, TIMESYNC and receive times on it, to the us
    mav = _make_mavlink(cfg, args, clock=time.time, receive_thread=True)
    if mav:
        outputs.append((mav[0], "mavlink", mav[1]))
    nmea = _make_nmea(cfg, args)
    if nmea:
        outputs.append((nmea[0], "nmea", nmea[1]))
    daemon = Daemon(cfg, d, outputs, config_path=str(Path(args.config).resolve()))
    return daemon.run()
