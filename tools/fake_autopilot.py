"""A stand-in autopilot for a bench test of ``vispos daemon``: what the link's timing looks
like from the autopilot's side, without building SITL.

    python tools/fake_autopilot.py --port 14550 --seconds 30 [--json out.json]

It listens on UDP ``127.0.0.1:PORT`` (give the daemon ``--mavlink udp:127.0.0.1:PORT``) and
behaves as ArduPilot does towards a companion computer (pymavlink, system 1 component 1):
HEARTBEAT once a second, its clock = seconds since it started (``time_boot_ms``), TIMESYNC
questions 10 times a second (PX4 asks; ArduPilot answers ours), TIMESYNC answers to the
daemon's questions, GPS_GLOBAL_ORIGIN back for the first SET_GPS_GLOBAL_ORIGIN (as
ArduPilot: a set origin ignores later ones, and keeps whole centimetres of the altitude).
At the end it prints (and writes with ``--json``):

* TIMESYNC: how long the daemon took to answer our questions (from our send to the
  kernel's arrival stamp of the answer, on loopback; median / p99 / max, ms): what
  "answered within a millisecond of arrival" comes to;
* vision messages: how many, ``usec`` going back or repeated (must be 0), ``usec`` later
  than our clock on arrival ("from the future", must be 0; the clocks mapped by TIMESYNC);
  the gaps between them (median, max, how many over ArduPilot's 300 ms health limit and
  when, a histogram);
* SET_GPS_GLOBAL_ORIGIN received (1-2 expected: sent until our answer arrives) and
  STATUSTEXTs received, by text.

A measuring tool, not a test: it asserts nothing.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import socket
import struct
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mav2  # noqa: E402

GAP_EDGES_S = (0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 2.0, float("inf"))


def gap_histogram(gaps_s: list[float]) -> dict[str, int]:
    """Gaps (s, rounded to the microsecond usec carries) counted per bin ``lo-hi`` (lo < g <= hi)."""
    out = {}
    for lo, hi in zip(GAP_EDGES_S, GAP_EDGES_S[1:], strict=False):
        out[f"{lo:g}-{hi:g}"] = sum(1 for g in gaps_s if lo < round(g, 6) <= hi)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=14550)
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", args.port))
    sock.settimeout(0.005)
    # the kernel's arrival time of each datagram: our own scheduling after it arrived is
    # then not counted in the daemon's answer time
    # (Python < 3.13 lacks the constant; Linux's value is 35)
    so_timestampns = getattr(socket, "SO_TIMESTAMPNS", 35)
    sock.setsockopt(socket.SOL_SOCKET, so_timestampns, 1)
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    rx = mav2.MAVLink(None)
    rx.robust_parsing = True
    boot = time.monotonic()
    peer = None
    asked: dict[int, float] = {}  # ts1 (ns, our clock) -> monotonic when sent
    rtts_ms: list[float] = []
    usecs: list[tuple[int, float]] = []  # (usec, our clock on arrival in us)
    origins = 0
    origin_set = False
    texts: collections.Counter = collections.Counter()
    next_hb = next_ask = 0.0

    def now_us() -> int:
        return int((time.monotonic() - boot) * 1e6)

    def send(msg) -> None:
        if peer is not None:
            sock.sendto(msg.pack(mav), peer)

    end = time.monotonic() + args.seconds
    while time.monotonic() < end:
        t = time.monotonic()
        if t >= next_hb:
            send(mav.heartbeat_encode(mav2.MAV_TYPE_SURFACE_BOAT, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                      0, 0, mav2.MAV_STATE_STANDBY))
            send(mav.system_time_encode(int(time.time() * 1e6), now_us() // 1000))
            next_hb = t + 1.0
        if t >= next_ask and peer is not None:
            ts1 = now_us() * 1000
            asked[ts1] = time.monotonic()
            send(mav.timesync_encode(0, ts1))
            next_ask = t + 0.1
        try:
            data, anc, _, addr = sock.recvmsg(65535, 64)
        except TimeoutError:
            continue
        kernel_wall_s = None
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == so_timestampns:
                sec, nsec = struct.unpack("qq", raw[:16])
                kernel_wall_s = sec + nsec * 1e-9
        # monotonic time the datagram arrived (the kernel stamps on the wall clock)
        arrived = (time.monotonic() if kernel_wall_s is None
                   else time.monotonic() - max(0.0, time.time() - kernel_wall_s))
        peer = addr
        arrival_us = now_us()
        for m in rx.parse_buffer(data) or []:
            kind = m.get_type()
            if kind == "TIMESYNC":
                if m.tc1 == 0:  # the daemon asks: answer on our clock
                    send(mav.timesync_encode(now_us() * 1000, m.ts1))
                elif m.ts1 in asked:
                    rtts_ms.append(1000.0 * (arrived - asked.pop(m.ts1)))
            elif kind in ("VISION_POSITION_ESTIMATE", "ODOMETRY"):
                usecs.append((m.usec if kind == "VISION_POSITION_ESTIMATE" else m.time_usec,
                              arrival_us))
            elif kind == "SET_GPS_GLOBAL_ORIGIN":
                origins += 1
                if not origin_set:
                    origin_set = True
                    send(mav.gps_global_origin_encode(m.latitude, m.longitude,
                                                      int(m.altitude / 10) * 10, now_us()))
            elif kind == "STATUSTEXT":
                texts[m.text] += 1

    def q(values, p):
        if not values:
            return None
        s = sorted(values)
        return round(s[min(len(s) - 1, int(p * (len(s) - 1) + 0.5))], 3)

    stamps = [u for u, _ in usecs]
    gaps_s = [(b - a) / 1e6 for a, b in zip(stamps, stamps[1:], strict=False)]
    report = {
        "timesync_answer_rtt_ms": {"n": len(rtts_ms), "median": q(rtts_ms, 0.5),
                                   "p99": q(rtts_ms, 0.99),
                                   "max": round(max(rtts_ms), 3) if rtts_ms else None,
                                   "unanswered": len(asked)},
        "vision": {"n": len(usecs),
                   "usec_not_increasing": sum(1 for g in gaps_s if g <= 0),
                   "usec_in_future": sum(1 for u, a in usecs if u > a),
                   "usec_age_on_arrival_ms_median": q([(a - u) / 1e3 for u, a in usecs], 0.5),
                   "gap_median_s": q(gaps_s, 0.5), "gap_max_s": q(gaps_s, 1.0),
                   "gaps_over_0.3_s": sum(1 for g in gaps_s if g > 0.3),
                   "gap_histogram_s": gap_histogram(gaps_s),
                   # (seconds since the first estimate arrived, gap s) of each gap over 0.3 s
                   "gaps_over_0.3_s_at": [
                       (round((usecs[i + 1][1] - usecs[0][1]) / 1e6, 2), round(g, 3))
                       for i, g in enumerate(gaps_s) if g > 0.3]},
        "set_gps_global_origin_received": origins,
        "statustext": dict(texts),
    }
    print(json.dumps(report, indent=1))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(report, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
