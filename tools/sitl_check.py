"""What ArduPilot's EKF3 made of vispos' estimates: watches an ArduPilot (SITL or a bench
autopilot) on a second MAVLink link while ``vispos daemon`` feeds it on another.

    python tools/sitl_check.py --url tcp:127.0.0.1:5760 --seconds 120 [--json out.json]

Needs pymavlink only. It asks the autopilot (system 1) for LOCAL_POSITION_NED at 10 Hz,
EKF_STATUS_REPORT at 5 Hz and SYS_STATUS at 2 Hz, for GPS_GLOBAL_ORIGIN until one comes,
and runs the pre-arm checks every 10 s (their failures come back as STATUSTEXT
"PreArm: ..."). ArduPilot forwards vispos' broadcast messages (VISION_POSITION_ESTIMATE,
HEARTBEAT, STATUSTEXT from component 197) to this link too, so what vispos sent and what
EKF3 estimated are seen side by side. At the end it prints (and writes with ``--json``):

* when EKF3 first said "EKF3 IMUn is using external nav data" (s after the first vispos
  estimate arrived; other times below are counted from it too, negative: before it);
* EKF_STATUS_REPORT from 1 s after vispos' first estimate to its last message: the flags seen
  (how often each), the share with horizontal position (absolute), the position test ratio
  (median, max);
* LOCAL_POSITION_NED against vispos' VISION_POSITION_ESTIMATE at the same autopilot time
  (``usec`` is on the autopilot's clock once TIMESYNC maps it; interpolated between the two
  estimates around each LOCAL_POSITION_NED, none further than 0.5 s): horizontal difference
  median / p95 / max (m), and the same for down;
* the vision sensor's health in SYS_STATUS (``MAV_SYS_STATUS_SENSOR_VISION_POSITION``, which
  ArduPilot sets from ``AP_VisualOdom::healthy()``: a message within 300 ms), counted while
  vispos' HEARTBEAT said ACTIVE (its track ``ok``) and otherwise, up to vispos' last message;
  "VisOdom" pre-arm failures (all, and those between vispos' first estimate and its last
  message), "stopped aiding" and "lane switch" STATUSTEXTs;
* GPS_GLOBAL_ORIGIN (degE7, degE7, mm) and the number of "Field Elevation Set" messages;
* the gaps between vispos' estimates as they arrived here (over 0.3 s: how many).

A measuring tool, not a test: it asserts nothing.
"""

from __future__ import annotations

import argparse
import bisect
import collections
import json
import os
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

VISPOS_COMPONENT = 197  # MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
VISION_BIT = 128  # MAV_SYS_STATUS_SENSOR_VISION_POSITION
EKF_POS_HORIZ_ABS = 16  # EKF_STATUS_FLAGS
MAV_STATE_ACTIVE = 4
RUN_PREARM_CHECKS = 401  # MAV_CMD_RUN_PREARM_CHECKS
REQUEST_MESSAGE = 512  # MAV_CMD_REQUEST_MESSAGE
SET_MESSAGE_INTERVAL = 511  # MAV_CMD_SET_MESSAGE_INTERVAL
INTERVALS_HZ = {32: 10.0, 193: 5.0, 1: 2.0}  # LOCAL_POSITION_NED, EKF_STATUS_REPORT, SYS_STATUS


def quantile(values: list[float], p: float) -> float | None:
    if not values:
        return None
    s = sorted(values)
    return round(s[min(len(s) - 1, int(p * (len(s) - 1) + 0.5))], 4)


def interpolate(times: list[float], values: list[tuple[float, float, float]], t: float,
                max_gap_s: float = 0.5) -> tuple[float, float, float] | None:
    """``values`` at ``t`` (s) between the neighbours in ``times`` (sorted), or None."""
    i = bisect.bisect_left(times, t)
    if i == 0 or i == len(times):
        return None
    t0, t1 = times[i - 1], times[i]
    if t1 - t0 > max_gap_s:
        return None
    w = (t - t0) / (t1 - t0) if t1 > t0 else 0.0
    a, b = values[i - 1], values[i]
    return tuple(x + w * (y - x) for x, y in zip(a, b, strict=True))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--url", default="tcp:127.0.0.1:5760", help="the autopilot's second link")
    ap.add_argument("--seconds", type=float, default=120.0)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()

    mav = mavutil.mavlink_connection(args.url, source_system=255, source_component=190,
                                     autoreconnect=True)
    mav.wait_heartbeat(timeout=60)
    target = (mav.target_system, mav.target_component)
    for msg_id, hz in INTERVALS_HZ.items():
        mav.mav.command_long_send(*target, SET_MESSAGE_INTERVAL, 0, msg_id, 1e6 / hz,
                                  0, 0, 0, 0, 0)
    texts: collections.Counter = collections.Counter()
    first_ext_nav_s = None
    vpe_t, vpe_xyz, vpe_arrival = [], [], []
    lpn = []  # (autopilot s, x, y, z)
    ekf_reports = []  # (monotonic s, flags, position test ratio)
    sys_status = []  # (monotonic s, vispos' heartbeat said ACTIVE, vision sensor healthy)
    last_vispos_s = None  # the last message from vispos (component 197) arrived
    prearm_visodom_at = []  # monotonic times of "PreArm: VisOdom" failures
    vispos_state = None
    vispos_state_s = None
    origin = None
    start = time.monotonic()
    next_prearm = next_origin = start + 2.0
    while time.monotonic() - start < args.seconds:
        now = time.monotonic()
        if now >= next_prearm:
            mav.mav.command_long_send(*target, RUN_PREARM_CHECKS, 0, 0, 0, 0, 0, 0, 0, 0)
            next_prearm = now + 10.0
        if origin is None and now >= next_origin:
            mav.mav.command_long_send(*target, REQUEST_MESSAGE, 0, 49, 0, 0, 0, 0, 0, 0)
            next_origin = now + 2.0
        m = mav.recv_match(blocking=True, timeout=0.1)
        if m is None:
            continue
        kind = m.get_type()
        comp = m.get_srcComponent()
        if comp == VISPOS_COMPONENT:
            last_vispos_s = now
        if kind == "STATUSTEXT":
            texts[m.text] += 1
            if "VisOdom" in m.text:
                prearm_visodom_at.append(now)
            if "using external nav" in m.text and first_ext_nav_s is None:
                first_ext_nav_s = now
        elif kind == "VISION_POSITION_ESTIMATE" and comp == VISPOS_COMPONENT:
            vpe_t.append(m.usec / 1e6)
            vpe_xyz.append((m.x, m.y, m.z))
            vpe_arrival.append(now)
        elif kind == "HEARTBEAT" and comp == VISPOS_COMPONENT:
            vispos_state, vispos_state_s = m.system_status, now
        elif kind == "LOCAL_POSITION_NED" and comp != VISPOS_COMPONENT:
            lpn.append((m.time_boot_ms / 1000.0, m.x, m.y, m.z))
        elif kind == "EKF_STATUS_REPORT":
            # pos_horiz_variance: ArduPilot sends the position innovation test ratio there
            ekf_reports.append((now, m.flags, m.pos_horiz_variance))
        elif kind == "SYS_STATUS" and m.onboard_control_sensors_enabled & VISION_BIT:
            ok = (vispos_state == MAV_STATE_ACTIVE and vispos_state_s is not None
                  and now - vispos_state_s < 1.5)
            sys_status.append((now, ok, bool(m.onboard_control_sensors_health & VISION_BIT)))
        elif kind == "GPS_GLOBAL_ORIGIN":
            origin = (m.latitude, m.longitude, m.altitude)

    # usec on the autopilot's clock (TIMESYNC) is seconds since its boot, like time_boot_ms
    mapped = bool(vpe_t) and vpe_t[-1] < 1e7
    diffs_h, diffs_d = [], []
    if mapped:
        for t, x, y, z in lpn:
            v = interpolate(vpe_t, vpe_xyz, t)
            if v is not None:
                diffs_h.append(((x - v[0]) ** 2 + (y - v[1]) ** 2) ** 0.5)
                diffs_d.append(abs(z - v[2]))
    gaps = [b - a for a, b in zip(vpe_t, vpe_t[1:], strict=False)]
    t_first = vpe_arrival[0] if vpe_arrival else None
    # after vispos stopped (its last message), its last HEARTBEAT still reads ACTIVE for up
    # to 1.5 s here: the autopilot's verdicts from then on are not about a running vispos
    health = {"vispos_ok": [0, 0], "vispos_not_ok": [0, 0]}  # [healthy, unhealthy]
    unhealthy_ok_at = []
    for t, ok, healthy in sys_status:
        if last_vispos_s is not None and t > last_vispos_s:
            continue
        health["vispos_ok" if ok else "vispos_not_ok"][0 if healthy else 1] += 1
        if ok and not healthy:
            unhealthy_ok_at.append(t)
    prearm_running = [t for t in prearm_visodom_at if t_first is not None and t_first <= t
                      and last_vispos_s is not None and t <= last_vispos_s]
    # EKF3's verdicts from 1 s after vispos' first estimate (time to switch) to its last message
    sending = [(f, r) for t, f, r in ekf_reports
               if t_first is not None and t_first + 1.0 <= t <= last_vispos_s]
    flags_seen = collections.Counter(hex(f) for f, _ in sending)

    def since_first(times: list[float]) -> list[float]:
        """Seconds after the first vispos estimate arrived (negative: before it)."""
        return [] if t_first is None else [round(t - t_first, 2) for t in times]

    report = {
        "vispos_estimates_seen": len(vpe_t),
        "ext_nav_after_first_estimate_s": None if first_ext_nav_s is None or not vpe_arrival
        else round(first_ext_nav_s - vpe_arrival[0], 3),
        "ekf_status_while_vispos_sent": {
            "reports": len(sending), "flags": dict(flags_seen),
            "share_pos_horiz_abs": round(sum(1 for f, _ in sending if f & EKF_POS_HORIZ_ABS)
                                         / len(sending), 4) if sending else None,
            "pos_horiz_test_ratio_median": quantile([r for _, r in sending], 0.5),
            "pos_horiz_test_ratio_max": round(max((r for _, r in sending), default=0.0), 4)},
        "local_position_vs_vispos": {
            "clock": "autopilot (TIMESYNC)" if mapped else "not mapped: no comparison",
            "n": len(diffs_h), "horiz_median_m": quantile(diffs_h, 0.5),
            "horiz_p95_m": quantile(diffs_h, 0.95),
            "horiz_max_m": round(max(diffs_h), 4) if diffs_h else None,
            "down_median_m": quantile(diffs_d, 0.5), "down_p95_m": quantile(diffs_d, 0.95)},
        "vision_health_in_sys_status": {
            "while_vispos_ok": {"healthy": health["vispos_ok"][0],
                                "unhealthy": health["vispos_ok"][1]},
            "while_vispos_not_ok": {"healthy": health["vispos_not_ok"][0],
                                    "unhealthy": health["vispos_not_ok"][1]},
            "unhealthy_while_vispos_ok_at_s": since_first(unhealthy_ok_at)},
        "visodom_prearm_failures": len(prearm_visodom_at),
        "visodom_prearm_failures_at_s": since_first(prearm_visodom_at),
        "visodom_prearm_failures_while_vispos_sent": len(prearm_running),
        "stopped_aiding": sum(n for t, n in texts.items() if "stopped aiding" in t),
        "lane_switches": sum(n for t, n in texts.items() if "lane switch" in t.lower()),
        "gps_global_origin": origin,
        "field_elevation_messages": sum(n for t, n in texts.items() if "Field Elevation" in t),
        "vispos_gaps": {"n": len(gaps), "max_s": round(max(gaps), 3) if gaps else None,
                        "over_0.3_s": sum(1 for g in gaps if g > 0.3)},
        "statustext": dict(texts),
    }
    print(json.dumps(report, indent=1))
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump(report, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
