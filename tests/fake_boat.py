"""A fake ArduPilot boat for the closed-loop tests: MAVLink 2 over UDP, its own clock.

    python tests/fake_boat.py --port 14560 [--north -15 --east 0 --speedup 1]

It listens on UDP 127.0.0.1:PORT (give the harness ``--mavlink udp:127.0.0.1:PORT``) and
answers whoever spoke last, as system 1 component 1:

* its clock: ``boot_s + speedup * (wall seconds since start)`` (``time_boot_ms``); with
  ``speedup`` < 1 a slow machine still keeps up, which is what pacing on the autopilot's
  clock must allow;
* the boat: a first-order model, not ArduPilot's: heading fixed at the start yaw, the
  velocity follows ``min(speed, gain * distance)`` towards the GUIDED target with time
  constant ``tau_s`` once armed in GUIDED (mode 15); it steers on its own truth;
* every 1/rate_hz s of its clock, one datagram of SYSTEM_TIME, SIMSTATE (truth: lat/lng
  degE7 from the dock frame at the datum, pymap3d), ATTITUDE (roll, pitch 0; the start
  yaw) and, once a VISION_POSITION_ESTIMATE has arrived, LOCAL_POSITION_NED = the last one
  received (an EKF on vision alone); HEARTBEAT (armed flag, mode) and EKF_STATUS_REPORT once
  a second of its clock;
* COMMAND_LONG (message interval, mode, arm, speed, reverse) acknowledged; targets from
  SET_POSITION_TARGET_LOCAL_NED; GPS_GLOBAL_ORIGIN back for SET_GPS_GLOBAL_ORIGIN; TIMESYNC
  answered.

It keeps every datagram it received (``received``, for the independent decoder), its
truth at every integration step (``history``: t_s, north_m, east_m, yaw_rad) and the
vision messages with its clock on arrival (``vision``).
"""

from __future__ import annotations

import argparse
import math
import os
import socket
import threading
import time

import numpy as np
import pymap3d

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as apm  # noqa: E402

GUIDED = 15


class FakeBoat:
    def __init__(self, datum: tuple[float, float, float], north_m: float, east_m: float,
                 yaw_deg: float = 0.0, speedup: float = 1.0, boot_s: float = 100.0,
                 rate_hz: float = 25.0, tau_s: float = 0.8, gain_per_s: float = 0.8,
                 port: int = 0) -> None:
        self.datum = datum
        self.p = np.array([north_m, east_m], float)
        self.v = np.zeros(2)
        self.yaw = math.radians(yaw_deg)
        self.speedup, self.boot_s, self.rate_hz = speedup, boot_s, rate_hz
        self.tau_s, self.gain = tau_s, gain_per_s
        self.speed = 0.5
        self.targets_at: list[float] = []  # the boat's time of every position target
        self.target: np.ndarray | None = None
        self.armed = False
        self.mode = 0
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.002)
        self.port = self.sock.getsockname()[1]
        self.mav = apm.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = apm.MAVLink(None)
        self.rx.robust_parsing = True
        self.peer = None
        self.received: list[bytes] = []
        self.history: list[tuple[float, float, float, float]] = []
        self.vision: list[tuple[int, float, float, float]] = []  # usec, x, y, our t on arrival
        self.intervals: dict[int, float] = {}
        self.commands: list[int] = []
        self.last_vision: tuple[float, float] | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="fake-boat", daemon=True)
        self._wall0 = time.monotonic()
        self.t_s = boot_s

    def now_s(self) -> float:
        return self.boot_s + self.speedup * (time.monotonic() - self._wall0)

    def start(self) -> FakeBoat:
        self._wall0 = time.monotonic()
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop the boat, after reading what is still queued on its socket.

        The loop reads one datagram per turn; one sent just before ``stop`` may still be
        queued, and a test comparing what was sent with what was received must see it.
        """
        self._stop.set()
        self._thread.join(5.0)
        self.sock.settimeout(0.05)
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                break
            self._receive(data, addr)
        self.sock.close()

    def truth_at(self, t_s: float) -> np.ndarray:
        """(north_m, east_m) of the truth at ``t_s`` (linear between integration steps)."""
        h = np.array(self.history)
        return np.array([np.interp(t_s, h[:, 0], h[:, 1]), np.interp(t_s, h[:, 0], h[:, 2])])

    # -- the boat ------------------------------------------------------------------------
    def _integrate(self, t_end: float, dt: float = 0.01) -> None:
        while self.t_s < t_end:
            h = min(dt, t_end - self.t_s)
            cmd = np.zeros(2)
            if self.armed and self.mode == GUIDED and self.target is not None:
                d = self.target - self.p
                cmd = self.gain * d
                n = np.linalg.norm(cmd)
                if n > self.speed:
                    cmd *= self.speed / n
            self.v += (cmd - self.v) * (h / self.tau_s)
            self.p = self.p + self.v * h
            self.t_s += h
            self.history.append((self.t_s, float(self.p[0]), float(self.p[1]), self.yaw))

    def _send(self, *msgs) -> None:
        if self.peer is not None:
            self.sock.sendto(b"".join(m.pack(self.mav) for m in msgs), self.peer)

    def _run(self) -> None:
        self.history.append((self.t_s, float(self.p[0]), float(self.p[1]), self.yaw))
        next_fast = next_slow = self.boot_s
        while not self._stop.is_set():
            now = self.now_s()
            self._integrate(now)
            ms = int(self.t_s * 1000)
            if self.t_s >= next_fast:
                lat, lon, _ = pymap3d.ned2geodetic(self.p[0], self.p[1], 0.0, *self.datum)
                msgs = [apm.MAVLink_system_time_message(int(time.time() * 1e6), ms),
                        apm.MAVLink_simstate_message(0, 0, self.yaw, 0, 0, -9.81, 0, 0, 0,
                                                     round(lat * 1e7), round(lon * 1e7)),
                        apm.MAVLink_attitude_message(ms, 0.0, 0.0, self.yaw, 0.0, 0.0, 0.0)]
                if self.last_vision is not None:
                    msgs.append(apm.MAVLink_local_position_ned_message(
                        ms, *self.last_vision, 0.0, float(self.v[0]), float(self.v[1]), 0.0))
                self._send(*msgs)
                next_fast += 1.0 / self.rate_hz
            if self.t_s >= next_slow:
                base = apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (
                    apm.MAV_MODE_FLAG_SAFETY_ARMED if self.armed else 0)
                flags = 24 if self.last_vision is not None else 0
                self._send(apm.MAVLink_heartbeat_message(
                    apm.MAV_TYPE_SURFACE_BOAT, apm.MAV_AUTOPILOT_ARDUPILOTMEGA, base, self.mode,
                    apm.MAV_STATE_ACTIVE, 3),
                    apm.MAVLink_ekf_status_report_message(flags, 0.1, 0.1, 0.1, 0.1, 0.0))
                next_slow += 1.0
            try:
                data, addr = self.sock.recvfrom(65535)
            except (TimeoutError, OSError):
                continue
            self._receive(data, addr)

    def _receive(self, data: bytes, addr) -> None:
        self.peer = addr
        self.received.append(data)
        for m in self.rx.parse_buffer(data) or []:
            self._handle(m)

    def _handle(self, m) -> None:
        kind = m.get_type()
        t = self.now_s()
        if kind == "VISION_POSITION_ESTIMATE":
            self.vision.append((m.usec, m.x, m.y, t))
            self.last_vision = (m.x, m.y)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            self.target = np.array([m.x, m.y], float)
            self.targets_at.append(t)
        elif kind == "COMMAND_LONG":
            self.commands.append(m.command)
            if m.command == apm.MAV_CMD_SET_MESSAGE_INTERVAL:
                self.intervals[int(m.param1)] = m.param2
            elif m.command == apm.MAV_CMD_DO_SET_MODE:
                self.mode = int(m.param2)
            elif m.command == apm.MAV_CMD_COMPONENT_ARM_DISARM:
                self.armed = m.param1 == 1
            elif m.command == apm.MAV_CMD_DO_CHANGE_SPEED and m.param2 > 0:
                self.speed = m.param2
            self._send(apm.MAVLink_command_ack_message(m.command, apm.MAV_RESULT_ACCEPTED))
        elif kind == "SET_GPS_GLOBAL_ORIGIN":
            self._send(apm.MAVLink_gps_global_origin_message(m.latitude, m.longitude,
                                                             m.altitude // 10 * 10, int(t * 1e6)))
        elif kind == "TIMESYNC" and m.tc1 == 0:
            self._send(apm.MAVLink_timesync_message(int(t * 1e9), m.ts1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--port", type=int, default=14560)
    ap.add_argument("--north", type=float, default=-15.0, help="start north (m, dock frame)")
    ap.add_argument("--east", type=float, default=0.0)
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--datum", default="63.4305,10.3951,0", help="LAT,LON,ALT of the dock frame")
    ap.add_argument("--seconds", type=float, default=600.0, help="wall seconds to run")
    args = ap.parse_args()
    datum = tuple(float(x) for x in args.datum.split(","))
    boat = FakeBoat(datum, args.north, args.east, speedup=args.speedup, port=args.port).start()
    try:
        time.sleep(args.seconds)
    except KeyboardInterrupt:
        pass
    boat.stop()
    print(f"fake boat: {len(boat.vision)} vision estimates, ended at {boat.p.round(3)} m")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
