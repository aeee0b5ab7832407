"""Gaps between the vision estimates an autopilot receives, on a looping recording.

    python bench/gaps.py [--recording DIR | --scenario NAME] [--fps 5,30]
                         [--modes restart,bounce] [--cycles 3] [--json FILE]

What ``vispos daemon --recording DIR --loop MODE`` sends, frame for frame but without the
wall clock: the recording's frames go through detection and fixes once (cached), then
cycle after cycle through one filter and one MAVLink bridge (profile ardupilot, its rate
limit, time only forward), in the daemon's own play order and times
(:mod:`vispos.io.playback`: ``restart`` from the start, ``bounce`` backward and forward
again). With ``--fps`` the
recording is re-timed to that camera rate first (``bench/daemon_run.retimed``: the same
images 1/fps s apart, the attitude stretched to match). Late frames and overload drops are
the wall clock's; ``tools/fake_autopilot.py`` measures those from a running daemon.

Printed per rate: the histogram of the gaps between the capture times of consecutive
estimates sent (s), how many exceed ArduPilot's 0.3 s vision health limit
(``AP_VISUALODOM_TIMEOUT_MS``) and PX4's 0.2 s EV interval (``EV_MAX_INTERVAL``), the
longest, and for each gap over 0.3 s what the withheld estimates were (status and reason)
and whether it contains a loop restart. Default recording: the thesis docking, rendered
on first use into a temporary folder (``vispos simulate --scenario NAME``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter
from pathlib import Path

from daemon_run import retimed, simulated_recording, workdir

EDGES_S = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0, float("inf"))
ARDUPILOT_HEALTH_S = 0.3  # AP_VisualOdom_Backend::healthy(), AP_VISUALODOM_TIMEOUT_MS
PX4_EV_INTERVAL_S = 0.2  # PX4 ekf2 common.h EV_MAX_INTERVAL (200e3 us)


class _NullTransport:
    errors = 0
    last_error = None

    def write(self, data: bytes) -> None:
        pass

    def read(self) -> bytes:
        return b""


class _Watch:
    """An output beside the bridge: what was sent, what was withheld and why."""

    def __init__(self, bridge):
        self.bridge = bridge
        self.name = "mavlink"
        self.events: list[tuple[float, bool, str]] = []  # (t_s, sent, why)
        self.resets: list[int] = []  # reset_counter of each estimate sent

    def tick(self, now_s: float) -> None:
        self.bridge.tick(now_s)

    def send_estimate(self, est) -> bool:
        ok = self.bridge.send_estimate(est)
        if ok:
            self.resets.append(est.reset_counter)
        self.events.append((est.t_s, ok, "" if ok else (self.bridge.last_suppressed_reason
                                                         or est.status)))
        return ok


def vision_once(rec: Path):
    """(config, [(frame, fixes)], attitude samples) of one recording, its frames through
    detection and fixes once, in order."""
    from vispos.config import load_config
    from vispos.io.sources import RecordingSource
    from vispos.pipeline import Pipeline

    cfg = load_config(rec / "rig.json")
    pipe = Pipeline(cfg, None, fuse=False)
    src = RecordingSource(rec)
    frames = []
    for frame in src:
        admitted = pipe.admit(frame)
        if admitted is not None:
            frames.append((admitted, pipe.vision(admitted)))
    return cfg, frames, src.attitude()


def run(rec: Path, cycles: int, mode: str) -> dict:
    from vispos.bridges.mavlink import MavlinkBridge
    from vispos.io.playback import played_cycles
    from vispos.pipeline import Pipeline

    cfg, frames, attitude = vision_once(rec)
    bridge = MavlinkBridge(_NullTransport(), cfg.datum.lat_deg, cfg.datum.lon_deg,
                           cfg.datum.alt_m, profile="ardupilot")
    watch = _Watch(bridge)
    pipe = Pipeline(cfg, None, outputs=[watch])
    play, att, restarts = played_cycles(frames, attitude, mode, cycles)
    k = 0
    delay = pipe.filter.attitude_delay_s
    for frame, fixes in play:
        while k < len(att) and att[k].t_s - delay <= frame.t_s:
            pipe.filter.process_attitude(att[k])
            k += 1
        pipe.fuse(frame, fixes)
    sent = [t for t, ok, _ in watch.events if ok]
    gaps = []
    for a, b in zip(sent, sent[1:], strict=False):
        why = Counter(w for t, ok, w in watch.events if a < t < b and not ok)
        # to the microsecond, as usec carries it (0.2 s must not bin as 0.2000001)
        gaps.append({"from_s": a, "gap_s": round(b - a, 6), "withheld": dict(why),
                     "loop_restart": any(a < r <= b for r in restarts)})
    hist = Counter()
    for g in gaps:
        for lo, hi in zip(EDGES_S, EDGES_S[1:], strict=False):
            if lo < g["gap_s"] <= hi:
                hist[f"{lo:g}-{hi:g}"] += 1
    long = [g for g in gaps if g["gap_s"] > ARDUPILOT_HEALTH_S]
    return {"recording": str(rec), "mode": mode, "frames": len(frames), "cycles": cycles,
            "played": len(play), "sent": len(sent), "reset_counter_max": max(watch.resets, default=None),
            "withheld": dict(Counter(w for _, ok, w in watch.events if not ok)),
            "histogram_s": {f"{lo:g}-{hi:g}": hist.get(f"{lo:g}-{hi:g}", 0)
                            for lo, hi in zip(EDGES_S, EDGES_S[1:], strict=False)},
            "at_least_0.2_s": sum(1 for g in gaps if g["gap_s"] >= PX4_EV_INTERVAL_S),
            "over_0.3_s": len(long),
            "max_gap_s": max((g["gap_s"] for g in gaps), default=None),
            "first_sent_after_s": None if not sent else sent[0] - play[0][0].t_s,
            "long_gaps": [{**g, "from_s": round(g["from_s"] - play[0][0].t_s, 3),
                           "gap_s": round(g["gap_s"], 3)} for g in long]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", help="default: the thesis docking, simulated")
    ap.add_argument("--scenario", default="thesis",
                    help="without --recording: the built-in scenario to simulate")
    ap.add_argument("--fps", default="5,30", help="camera rates to re-time to (comma list)")
    ap.add_argument("--modes", default="restart,bounce", help="loop modes (comma list)")
    ap.add_argument("--cycles", type=int, default=3)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    work = workdir()
    rec = Path(args.recording) if args.recording else simulated_recording(work, args.scenario)
    out = {}
    for fps in (float(f) for f in args.fps.split(",")):
        for mode in args.modes.split(","):
            r = run(retimed(rec, fps, work), args.cycles, mode)
            out[f"{fps:g} fps {mode}"] = r
            print(f"\n{rec.name} at {fps:g} fps, --loop {mode}: {r['frames']} frames, "
                  f"{r['cycles']} cycles, {r['played']} played, {r['sent']} sent, highest "
                  f"reset_counter {r['reset_counter_max']}, withheld {r['withheld']}")
            print(f"  first sent {r['first_sent_after_s']:.2f} s after the first frame")
            for b, n in r["histogram_s"].items():
                print(f"  gap {b:>9} s  {n:6d}")
            print(f"  >= 0.2 s (PX4 needs < EV_MAX_INTERVAL): {r['at_least_0.2_s']}, > 0.3 s "
                  f"(ArduPilot health): {r['over_0.3_s']}, longest {r['max_gap_s']:.3f} s")
            for g in r["long_gaps"]:
                print(f"    at {g['from_s']:8.2f} s: {g['gap_s']:.3f} s"
                      f"{' (cycle boundary)' if g['loop_restart'] else ''}, "
                      f"withheld {g['withheld']}")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
