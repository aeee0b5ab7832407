"""MAVLink bridge costs: per-estimate send cost, signing overhead, latency, clock sync.

    python bench/mavlink.py [--recording DIR] [--estimates N]

Prints absolute figures and ratios (nothing is asserted):
  send      tick + send_estimate per estimate (ardupilot: VPE + VSE; px4: ODOMETRY),
            to memory and to a UDP socket on 127.0.0.1, unsigned and signed;
            as a ratio signed/unsigned and as a share of a 30 Hz frame (33.3 ms)
  latency   capture -> send over the sample recording through the whole pipeline
            (the `vispos run` figure: frame delivery -> MAVLink write), median/p99
  timesync  offset error of the TIMESYNC estimate against a fake autopilot on
            UDP 127.0.0.1 (another thread, its clock = ours + a known offset)
"""

from __future__ import annotations

import argparse
import socket
import threading
import time
from pathlib import Path

import numpy as np

import vispos.bridges.mavlink_time as mavlink_time
from vispos.bridges.mavlink import MavlinkBridge
from vispos.bridges.timesync import ReplayClock
from vispos.bridges.transports import MemoryTransport, open_transport
from vispos.records import NavEstimate

HERE = Path(__file__).resolve().parent
SAMPLE = HERE.parent / "data" / "vispos_sample_quay"
DATUM = (-41.2923814, 174.7787463, 12.345)
FRAME_S = 1.0 / 30.0


def _estimate(t_s: float) -> NavEstimate:
    return NavEstimate(t_s=t_s, p_ned_m=np.array([12.3, -7.9, 0.4]),
                       v_ned_mps=np.array([0.5, -0.25, 0.0]), roll_rad=0.01, pitch_rad=-0.04,
                       yaw_rad=2.3, cov_ned_m2=np.eye(3) * 1e-4, yaw_var_rad2=1e-4,
                       cov_pose=np.eye(6) * 1e-4, status="ok", reset_counter=0)


def _send_cost_us(transport, profile: str, key: bytes | None, n: int) -> float:
    bridge = MavlinkBridge(transport, *DATUM, profile=profile, signing_key=key, rate_hz=1e3)
    estimates = [_estimate(1000.0 + k * FRAME_S) for k in range(n)]
    t0 = time.perf_counter()
    for est in estimates:
        bridge.tick(est.t_s)
        bridge.send_estimate(est)
    return (time.perf_counter() - t0) / n * 1e6


def bench_send(n: int) -> None:
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    port = sink.getsockname()[1]
    key = bytes(range(32))
    print(f"send cost per estimate ({n} estimates, tick + send_estimate):")
    for profile in ("ardupilot", "px4"):
        for where in ("memory", "udp"):
            costs = {}
            for signed in (False, True):
                transport = (MemoryTransport() if where == "memory"
                             else open_transport(f"udp:127.0.0.1:{port}"))
                costs[signed] = _send_cost_us(transport, profile, key if signed else None, n)
                transport.close()
                while True:  # drain the sink so the next run sees no full buffer
                    sink.setblocking(False)
                    try:
                        sink.recv(65535)
                    except BlockingIOError:
                        break
            print(f"  {profile:9s} {where:6s} unsigned {costs[False]:7.1f} us, signed "
                  f"{costs[True]:7.1f} us (x{costs[True] / costs[False]:.2f}); "
                  f"{costs[True] / (FRAME_S * 1e6) * 100:.2f} % of a 30 Hz frame")
    sink.close()


def bench_latency(recording: Path) -> None:
    from vispos.config import load_config
    from vispos.io.sources import RecordingSource
    from vispos.pipeline import Pipeline

    cfg = load_config(recording / "rig.json")
    clock = ReplayClock()
    bridge = MavlinkBridge(MemoryTransport(), cfg.datum.lat_deg, cfg.datum.lon_deg,
                           cfg.datum.alt_m, clock=clock)
    Pipeline(cfg, None, mavlink=bridge).run(clock.frames(RecordingSource(recording)))
    name, ms = bridge.delay_advice()
    print(f"capture -> send latency over {recording.name} ({bridge.latency.count} estimates "
          f"sent): median {bridge.latency_median_s * 1e3:.1f} ms, p99 "
          f"{bridge.latency_p99_s * 1e3:.1f} ms, min {bridge.latency.min_s * 1e3:.1f} ms; "
          f"advice {name} = {ms} ms")


def bench_timesync(seconds: float = 2.0) -> None:
    from pymavlink.dialects.v20 import common as mav2

    offset_s = 4321.123456
    ap_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap_sock.bind(("127.0.0.1", 0))
    ap_sock.settimeout(0.05)
    stop = threading.Event()

    def autopilot() -> None:
        ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        rx = mav2.MAVLink(None)
        while not stop.is_set():
            try:
                data, peer = ap_sock.recvfrom(65535)
            except TimeoutError:
                continue
            for msg in rx.parse_buffer(data) or []:
                if msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
                    now = time.monotonic() + offset_s
                    ap_sock.sendto(ap.timesync_encode(round(now * 1e9), msg.ts1).pack(ap), peer)

    thread = threading.Thread(target=autopilot, daemon=True)
    thread.start()
    period = mavlink_time.TIMESYNC_PERIOD_S
    mavlink_time.TIMESYNC_PERIOD_S = 0.05  # 20 requests a second, for the bench only
    transport = open_transport(f"udp:127.0.0.1:{ap_sock.getsockname()[1]}")
    try:
        bridge = MavlinkBridge(transport, *DATUM, clock=time.monotonic, timesync=True)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            bridge.tick(time.monotonic())
            time.sleep(0.002)
        sync = bridge.clock_sync
        print(f"timesync over UDP 127.0.0.1: {sync.timesync_samples} answers, offset error "
              f"{(sync.offset_s - offset_s) * 1e6:+.1f} us, fastest round trip "
              f"{sync.rtt_s * 1e6:.0f} us")
    finally:
        mavlink_time.TIMESYNC_PERIOD_S = period
        stop.set()
        thread.join()
        transport.close()
        ap_sock.close()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--recording", type=Path, default=SAMPLE)
    p.add_argument("--estimates", type=int, default=2000)
    args = p.parse_args()
    bench_send(args.estimates)
    if args.recording.is_dir():
        bench_latency(args.recording)
    else:
        print(f"latency: skipped, no recording at {args.recording}")
    bench_timesync()


if __name__ == "__main__":
    main()
