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
import time
from pathlib import Path

import numpy as np

from vispos import __version__
from vispos.daemon.viewers import status_lines as viewer_status_lines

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


# vision is *overloaded* where more than OVERLOAD_FRACTION of the frames paired in the last
# OVERLOAD_WINDOW_S seconds (at least OVERLOAD_MIN_FRAMES of them) were dropped because vision,
# or the filter behind it, was still busy (frames.dropped_overload): 2 % is the rate at which
# bench/throughput.py calls a camera rate not sustained. It is over once a window passes with
# no frame dropped.
OVERLOAD_WINDOW_S = 10.0
OVERLOAD_FRACTION = 0.02
OVERLOAD_MIN_FRAMES = 20


class DropWindow:
    """The frames paired, and of them dropped for overload, in the last ``window_s`` seconds
    (UNIX time; :meth:`add` from the pairing thread, :meth:`counts` from any)."""

    def __init__(self, window_s: float = OVERLOAD_WINDOW_S):
        self.window_s = window_s
        self._v: collections.deque[tuple[float, bool]] = collections.deque()
        self._dropped = 0
        self._lock = threading.Lock()

    def add(self, t_s: float, dropped: bool) -> None:
        with self._lock:
            self._v.append((t_s, dropped))
            self._dropped += dropped
            self._trim(t_s)

    def counts(self, now_s: float) -> tuple[int, int]:
        """(frames paired, frames dropped) within the window before ``now_s``."""
        with self._lock:
            self._trim(now_s)
            return len(self._v), self._dropped

    def overloaded(self, now_s: float, was: bool) -> bool:
        """Whether vision is overloaded now (see OVERLOAD_FRACTION), given whether it ``was``:
        it becomes so past the fraction and stops when the window holds no drop."""
        n, d = self.counts(now_s)
        if was:
            return d > 0
        return n >= OVERLOAD_MIN_FRAMES and d > OVERLOAD_FRACTION * n

    def _trim(self, now_s: float) -> None:
        while self._v and self._v[0][0] < now_s - self.window_s:
            self._dropped -= self._v.popleft()[1]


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


def _link_lines(o: dict) -> list[str]:
    """A MAVLink output's delay advice, clock sync and origin, for a person."""
    lines = []
    a = o.get("delay_advice")
    if a is not None:
        lines.append(f"  set on the autopilot: {a['parameter']} = {a['ms']} ms ({a['basis']}; "
                     f"{a['samples']} sends" + ("" if a["settled"] else ", still measuring")
                     + ")")
    c = o.get("clock_sync")
    if c is not None and c.get("enabled"):
        rtt = "" if c.get("rtt_s") is None else f", round trip {1000.0 * c['rtt_s']:.2f} ms"
        off = "" if c.get("offset_s") is None else f", offset {c['offset_s']:+.6f} s"
        lines.append(f"  clock sync   {c['source']}{off}{rtt}, {c.get('jumps', 0)} jumps, "
                     f"{c.get('requests_answered', 0)} autopilot TIMESYNC requests answered")
    g = o.get("origin")
    if g is not None:
        state = "confirmed by GPS_GLOBAL_ORIGIN" if g["confirmed"] else "not confirmed yet"
        lines.append(f"  origin       {state}, sent {g['sent']} x (alt {g['alt_mm_sent']} mm)")
    return lines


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
        lines.extend(_link_lines(o))
    lat = s.get("latency_s", {}).get("capture_to_message", {})
    lines.append(f"  latency      capture -> message median {_ms(lat.get('median'))}, "
                 f"p99 {_ms(lat.get('p99'))} ({lat.get('n', 0)} messages)")
    st = s.get("stages_s", {})
    lines.append("  stages       " + ", ".join(
        f"{k} {_ms(v.get('median'))} (p99 {_ms(v.get('p99'))})" for k, v in st.items()))
    for cam, c in s.get("camera_processes", {}).items():
        err = f", last error: {c['last_error']}" if c.get("last_error") else ""
        lines.append(f"  process {cam:5} {c['state']} (pid {c['pid']}): {c['frames']} images "
                     f"detected beside the vision thread, {c['failures']} failures{err}")
    rec = s.get("recording", {})
    if rec.get("enabled"):
        lines.append(f"  recording    {rec.get('state')}: {rec.get('frames', 0)} frames to "
                     f"{rec.get('dir')}, {rec.get('dropped', 0)} dropped"
                     + (f" ({rec['stopped_reason']})" if rec.get("stopped_reason") else ""))
    lines.extend(viewer_status_lines(s.get("viewers", {})))
    lines.append(f"  logs         {s.get('logs', {}).get('dir')}")
    if s.get("last_error"):
        lines.append(f"  last error   {s['last_error']}")
    for p in s.get("problems", []):
        lines.append(f"  ! {p}")
    return "\n".join(lines)


def daemon_status(daemon, state: str = "running") -> dict:
    """The status of the running :class:`~vispos.daemon.runner.Daemon` ``daemon`` as one
    JSON-ready dict (keys: README, "vispos status"); ``state`` running or stopped."""
    now = time.time()
    cams = {}
    for name, c in daemon.cameras.items():
        src = c.source
        cams[name] = {
            "state": c.state, "source": src.describe(), "fps": round(c.fps, 2),
            "frames": c.frames, "dropped": daemon.queues[name].dropped,
            "skipped_late": getattr(src, "skipped_late", 0), "corrupt": c.corrupt,
            "reconnects": c.reconnects, "attempts": c.attempts,
            "last_error": c.last_error,
            "last_frame_age_s": None if c.last_frame_s is None else now - c.last_frame_s,
            "next_retry_in_s": (max(0.0, c.next_retry_s - now)
                                if c.state == "reconnecting" and c.next_retry_s else None),
            "timestamps": src.cfg.timestamps if src.cfg.kind in ("device", "gstreamer", "url")
            else "schedule",
            "timestamp_fallbacks": getattr(src, "timestamp_fallbacks", 0),
            "markers_in_view": (daemon.markers_in_view.get(name, [])
                                if c.state == "streaming" else []),
        }
    pt = [t for t in list(daemon._pair_times) if t > now - 5.0]
    fps = (len(pt) - 1) / (pt[-1] - pt[0]) if len(pt) >= 2 and pt[-1] > pt[0] else 0.0
    est = daemon.last_estimate
    outs = {}
    for bridge, name, url in daemon.outputs:
        o = {"url": url, "sent": daemon.sent[name], "withheld": daemon.withheld[name],
             "withheld_reasons": dict(daemon.withheld_reasons[name])}
        if name == "mavlink":
            hb = getattr(bridge, "autopilot_heartbeat_s", None)
            o["autopilot_heartbeat_age_s"] = None if hb is None else now - hb
            o["attitude_age_s"] = bridge.attitude_age_s(now)
            o["heartbeats_sent"] = bridge.heartbeats_sent
            o["profile"] = bridge.profile
            link = bridge.health()
            # what the integrator sets and checks: the delay parameter, clock sync, origin
            for key in ("delay_advice", "clock_sync", "origin", "latency_median_s",
                        "latency_p99_s", "rate_hz", "withheld_by_reason", "status_texts_sent"):
                o[key] = link[key]
        link = getattr(bridge, "transport", None)
        if hasattr(link, "clients_dropped"):  # a TCP server: its readers
            o["clients"] = link.client_count
            o["clients_accepted"] = link.clients_accepted
            o["clients_dropped"] = link.clients_dropped
            o["last_client_dropped"] = link.last_dropped
        outs[name] = o
    problems = []
    for name, c in cams.items():
        if c["state"] == "reconnecting":
            nxt = c["next_retry_in_s"]
            problems.append(f"camera {name} down: {c['last_error']} (attempt {c['attempts']}"
                            + (f", next try in {nxt:.1f} s)" if nxt is not None else ")"))
        elif c["state"] == "ended":
            problems.append(f"camera {name}: its source ended")
    if daemon.stalled:
        age = now - (daemon.last_frame_s or daemon.run_started_s)
        problems.append(f"stalled: no frame for {age:.2f} s > {daemon.d.stall_timeout_s} s "
                        f"(daemon.stall_timeout_s): no output")
    if est is not None and est.status != "ok":
        problems.append(f"filter {est.status}: positions withheld")
    if daemon.overloaded:
        n, d = daemon.drops.counts(now)
        problems.append(f"vision overloaded: {d} of the {n} frames paired in the last "
                        f"{daemon.drops.window_s:g} s dropped (vision or the filter slower than "
                        "the cameras on this machine; the latency grows by the wait, "
                        "stages_s.vision_wait): lower the camera rate")
    health = "stalled" if daemon.stalled else (
        "ok" if not problems and est is not None else "degraded")
    last_fix_age = None if daemon.last_accepted_fix_s is None else now - daemon.last_accepted_fix_s
    return {
        "version": 1, "vispos": __version__, "pid": os.getpid(), "state": state,
        "health": health, "config": daemon.config_path,
        "started_unix_s": daemon.started_s, "updated_unix_s": now,
        "uptime_s": now - daemon.started_s,
        "cameras": cams,
        "frames": {**daemon.frame_counts, "paired": daemon.paired,
                   "dropped_overload": daemon.dropped_overload,
                   "overloaded": daemon.overloaded,
                   "restamped": sum(p.result.restamped for p in daemon.vision_pipelines),
                   "fps": round(fps, 2), "in_vision": len(daemon.vqueue),
                   "in_filter": len(daemon.results),
                   "last_frame_age_s": None if daemon.last_frame_s is None
                   else now - daemon.last_frame_s},
        "filter": {"status": None if est is None else est.status,
                   "reset_counter": None if est is None else est.reset_counter,
                   "estimates": daemon.estimates, "last_accepted_fix_age_s": last_fix_age,
                   "estimates_dropped": daemon.output_dropped,
                   "p_ned_m": None if est is None else [float(v) for v in est.p_ned_m]},
        "outputs": outs,
        "attitude": {"source": daemon.attitude_source, "samples": daemon.attitude_samples},
        "latency_s": {"capture_to_message": daemon.latency.summary()},
        "stages_s": {k: v.summary() for k, v in daemon.stages.items()},
        "camera_processes": _camera_processes(daemon),
        "recording": _recording_status(daemon),
        "viewers": daemon.viewers.status(),
        "logs": {"dir": str(daemon.log_dir), "fixes_lines": daemon.fix_log.lines,
                 "filtered_lines": daemon.nav_log.lines,
                 "rotations": daemon.fix_log.rotations + daemon.nav_log.rotations,
                 "frames_lost": daemon.log_frames_lost, "writing": not daemon._logs_failing},
        "watchdog": {"systemd": daemon.notifier.enabled, "period_s": daemon.notifier.watchdog_s},
        "last_error": daemon.last_error,
        "problems": problems,
        "events": list(daemon.events)[-10:],
    }

def _camera_processes(daemon) -> dict:
    """Per camera detected in a child process (vispos/daemon/camera_process.py), its state;
    with several vision threads, ``right``, ``right.1``, ... one per thread."""
    out = {}
    for k, p in enumerate(daemon.vision_pipelines):
        describe = getattr(p.finder, "describe", None)
        if describe is not None:
            for cam, d in describe().items():
                out[cam if k == 0 else f"{cam}.{k}"] = d
    return out


def _recording_status(daemon) -> dict:
    r = daemon.recorder
    if r is None:
        return {"enabled": False}
    return {"enabled": True, "state": r.state, "dir": str(r.dir), "frames": r.frames,
            "dropped": r.dropped, "stopped_reason": r.stopped_reason}
