"""``vispos status [--json]``: the running daemon's health, from its status file.

The file is ``daemon.status_file`` of the config (``--config``), or ``--file``,
or where a daemon with the default writes it: the service's ``/run/vispos/status.json``,
or, for a daemon run by a user who cannot write there, that user's
``$XDG_RUNTIME_DIR/vispos/status.json`` (else ``~/.local/state/vispos/status.json``); the
newer of the two when both exist. Exit status: 0 when the
daemon is running and its status is fresh, 1 when it is not running (no file,
its process gone, or the file older than three status periods plus 2 s), 3 when
it runs but reports a problem (health not ``ok``).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from vispos.errors import VisposError

DEFAULT_STATUS_FILE = "/run/vispos/status.json"  # == vispos.daemon.config.SERVICE_STATUS_FILE


def add_parser(sub) -> None:
    p = sub.add_parser("status", help="show the running daemon's health (cameras, filter, outputs)",
                       description=__doc__.splitlines()[0].split(": ", 1)[1])
    src = p.add_mutually_exclusive_group()
    src.add_argument("--config", metavar="FILE", help="the daemon's config (for daemon.status_file)")
    src.add_argument("--file", metavar="FILE",
                     help=f"the status file (default {DEFAULT_STATUS_FILE}, or the user's "
                          f"$XDG_RUNTIME_DIR/vispos/status.json)")
    p.add_argument("--json", action="store_true", help="print the status as JSON")
    p.set_defaults(handler=run_status)


def _status_path(args) -> Path:
    if args.file:
        return Path(args.file)
    if args.config:
        from vispos.config import load_config
        from vispos.daemon.config import check_daemon_config, resolve_paths, usable_paths

        cfg = load_config(args.config)
        d = resolve_paths(check_daemon_config(cfg, args.config), Path(args.config).resolve().parent)
        return Path(usable_paths(d)[0].status_file)
    return default_status_file()


def default_status_file() -> Path:
    """The status file of a daemon with the default ``daemon.status_file``: the existing
    candidate written last, else the one a daemon of this user would write."""
    from vispos.daemon.config import can_create, status_file_candidates

    found = []
    for p in status_file_candidates():
        try:
            found.append((p.stat().st_mtime, p))
        except OSError:
            continue
    if found:
        return max(found)[1]
    service, user = status_file_candidates()
    return service if can_create(service.parent) else user


def run_status(args) -> int:
    from vispos.daemon.health import format_status, pid_alive, read_status

    path = _status_path(args)
    try:
        s = read_status(path)
    except FileNotFoundError:
        return _not_running(args, path, f"no status file {path}: the daemon is not running "
                                        f"(or writes its status elsewhere: --config / --file)")
    except (OSError, ValueError) as exc:
        raise VisposError(f"cannot read status file {path}: {exc}") from None
    now = time.time()
    age = now - float(s.get("updated_unix_s", 0.0))
    period = 1.0
    running = s.get("state") == "running" and pid_alive(int(s.get("pid", 0)))
    fresh = age <= 3 * period + 2.0
    s["status_file"] = str(path)
    s["status_age_s"] = age
    s["running"] = bool(running and fresh)
    if args.json:
        print(json.dumps(s, indent=1))
    else:
        print(format_status(s, now))
        if not running:
            print(f"  ! not running (state {s.get('state')}, pid {s.get('pid')})")
        elif not fresh:
            print(f"  ! status is {age:.1f} s old: the daemon is hung or stopped")
    if not s["running"]:
        return 1
    return 0 if s.get("health") == "ok" else 3


def _not_running(args, path: Path, msg: str) -> int:
    if args.json:
        print(json.dumps({"running": False, "status_file": str(path), "error": msg}))
    else:
        print(f"vispos status: {msg}", file=sys.stderr)
    return 1
