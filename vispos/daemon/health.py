"""Daemon health: rolling timing statistics and the status file.

The daemon writes its status as one JSON object to ``daemon.status_file``
(atomically: a temporary file renamed over the old one) every
``daemon.status_period_s``; ``vispos status`` reads it. Keys are documented
in the README (section "vispos status"). Times are seconds, UNIX clock.
"""

from __future__ import annotations

import collections
import json
import os
import threading
from pathlib import Path

import numpy as np

STATUS_VERSION = 1


class Rolling:
    """The last ``n`` samples of one quantity (seconds), with median and p99."""

    def __init__(self, n: int = 2000):
        self._v: collections.deque[float] = collections.deque(maxlen=n)
        self._lock = threading.Lock()
        self.count = 0

    def add(self, v: float) -> None:
        with self._lock:
            self._v.append(float(v))
            self.count += 1

    def summary(self, scale: float = 1.0) -> dict:
        """``{"median", "p99", "max", "n"}`` over the window (None when empty), times ``scale``."""
        with self._lock:
            a = np.fromiter(self._v, dtype=float)
        if a.size == 0:
            return {"median": None, "p99": None, "max": None, "n": 0}
        return {"median": float(np.median(a)) * scale,
                "p99": float(np.percentile(a, 99)) * scale,
                "max": float(a.max()) * scale, "n": int(a.size)}


def write_status(path: str | Path, status: dict) -> None:
    """Replace ``path`` with ``status`` as JSON in one rename (readers never see half)."""
    p = Path(path)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(status, indent=1, allow_nan=False) + "\n", encoding="utf-8")
    os.replace(tmp, p)


def read_status(path: str | Path) -> dict:
    """The status a daemon wrote; OSError / ValueError when there is none or it is broken."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


def pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process (the service user): it exists
    return True


def _ms(v) -> str:
    return "-" if v is None else f"{1000.0 * v:.0f} ms"


def _age(v) -> str:
    return "never" if v is None else f"{v:.1f} s ago"


def format_status(s: dict, now_s: float) -> str:
    """The status for a person: one line per camera, filter, output; problems last."""
    age = now_s - s.get("updated_unix_s", 0.0)
    lines = [f"vispos daemon pid {s.get('pid')} {s.get('state', '?')}, up "
             f"{s.get('uptime_s', 0.0):.0f} s, health {s.get('health', '?')} "
             f"(status written {age:.1f} s ago)"]
    for name, c in s.get("cameras", {}).items():
        err = f", last error: {c['last_error']}" if c.get("last_error") else ""
        lines.append(f"  camera {name:5} {c['state']:12} {c['fps']:5.1f} fps, {c['frames']} frames, "
                     f"{c['dropped']} dropped, {c['skipped_late']} late, {c['corrupt']} corrupt, "
                     f"{c['reconnects']} reconnects, markers in view {c.get('markers_in_view', [])}"
                     f"{err}  [{c['source']}]")
    fr = s.get("frames", {})
    lines.append(f"  frames       {fr.get('stereo', 0)} stereo, {fr.get('mono_left', 0)} mono left, "
                 f"{fr.get('mono_right', 0)} mono right, {fr.get('dropped_overload', 0)} dropped "
                 f"(vision overloaded), {fr.get('bad', 0)} bad; {fr.get('fps', 0.0):.1f} fps")
    f = s.get("filter", {})
    lines.append(f"  filter       {f.get('status')} (reset_counter {f.get('reset_counter')}), "
                 f"{f.get('estimates', 0)} estimates, last accepted fix "
                 f"{_age(f.get('last_accepted_fix_age_s'))}")
    for name, o in s.get("outputs", {}).items():
        extra = ""
        if "autopilot_heartbeat_age_s" in o:
            extra = (f", autopilot heartbeat {_age(o['autopilot_heartbeat_age_s'])}, "
                     f"attitude {_age(o.get('attitude_age_s'))}")
        if "clients" in o:
            extra += (f", {o['clients']} clients connected ({o.get('clients_accepted', 0)} "
                      f"accepted, {o.get('clients_dropped', 0)} dropped"
                      + (f"; last: {o['last_client_dropped']}" if o.get("last_client_dropped")
                         else "") + ")")
        lines.append(f"  output {name:6} {o.get('url')}: {o.get('sent', 0)} sent, "
                     f"{o.get('withheld', 0)} withheld{extra}")
    lat = s.get("latency_s", {}).get("capture_to_message", {})
    lines.append(f"  latency      capture -> message median {_ms(lat.get('median'))}, "
                 f"p99 {_ms(lat.get('p99'))} ({lat.get('n', 0)} messages)")
    st = s.get("stages_s", {})
    lines.append("  stages       " + ", ".join(
        f"{k} {_ms(v.get('median'))} (p99 {_ms(v.get('p99'))})" for k, v in st.items()))
    rec = s.get("recording", {})
    if rec.get("enabled"):
        lines.append(f"  recording    {rec.get('state')}: {rec.get('frames', 0)} frames to "
                     f"{rec.get('dir')}, {rec.get('dropped', 0)} dropped"
                     + (f" ({rec['stopped_reason']})" if rec.get("stopped_reason") else ""))
    lines.append(f"  logs         {s.get('logs', {}).get('dir')}")
    if s.get("last_error"):
        lines.append(f"  last error   {s['last_error']}")
    for p in s.get("problems", []):
        lines.append(f"  ! {p}")
    return "\n".join(lines)
