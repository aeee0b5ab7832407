"""The autopilot's side of the closed loop: one reader of the MAVLink link.

The harness is the only reader of the transport. Every chunk it reads is parsed here
(ArduPilot's dialect: SIMSTATE is not in ``common``) into immutable records on the
autopilot's clock, and queued unchanged for the :class:`~vispos.bridges.mavlink.
MavlinkBridge`, which reads it through :attr:`AutopilotLink.bridge_transport` and writes
through it to the real link. So the bridge answers TIMESYNC, confirms the origin and sends
estimates exactly as the daemon's does, while the harness also sees the truth.

The autopilot's clock: seconds since its boot, from the ``time_boot_ms`` of SYSTEM_TIME,
ATTITUDE, LOCAL_POSITION_NED and GLOBAL_POSITION_INT. SIMSTATE and SIM_STATE carry no time:
a truth sample is stamped with the latest time read before it (ArduPilot sends a stream's
messages in the same scheduler pass, so within one pass, 20 ms for Rover's 50 Hz loop;
at 0.5 m/s that is at most 1 cm along the track, and nothing while holding).

The harness also speaks as a ground station (system ``link.gcs_system_id``, component
MAV_COMP_ID_MISSIONPLANNER): stream rates (MAV_CMD_SET_MESSAGE_INTERVAL), GUIDED mode, arming,
speed, reverse, and SET_POSITION_TARGET_LOCAL_NED position targets.
"""

from __future__ import annotations

import os
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

os.environ["MAVLINK20"] = "1"  # before pymavlink is imported (MAVLink 2 only)

from pymavlink.dialects.v20 import ardupilotmega as apm  # noqa: E402

from vispos.config import DatumConfig  # noqa: E402
from vispos.records import AttitudeSample  # noqa: E402
from vispos.sitl.geo import geodetic2dock  # noqa: E402
from vispos.sitl.mission import LinkSettings  # noqa: E402

MAV_COMP_ID_MISSIONPLANNER = 190
# messages the harness asks for, at the stream rate unless given (Hz)
STREAMS = {"SYSTEM_TIME": None, "ATTITUDE": None, "LOCAL_POSITION_NED": None,
           "SIMSTATE": None, "SIM_STATE": None, "EKF_STATUS_REPORT": 2.0}
STREAM_REQUEST_PERIOD_S = 5.0  # wall seconds: asked again (a rebooted SITL forgets them)
# SET_POSITION_TARGET_LOCAL_NED type_mask: position only (ignore velocity, acceleration, yaw)
POSITION_ONLY_MASK = 0b0000_1101_1111_1000
TRUTH_HISTORY = 50  # truth samples kept for interpolation (2 s at link.stream_rate_hz 25)


@dataclass(frozen=True, slots=True)
class TruthSample:
    """The vehicle's pose from the simulator (or, ``source == "local_position"``, the
    autopilot's own estimate). ``t_s``: autopilot clock (s since boot); ``p_ned_m``: body
    origin in the dock frame (m; down 0: the hull floats at the water line, waves are added
    by the harness); Z-Y-X Euler angles of body FRD in NED (rad)."""

    t_s: float
    p_ned_m: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    source: str


def interpolate_truth(a: TruthSample, b: TruthSample, t_s: float) -> TruthSample:
    """The truth at ``t_s`` between samples ``a`` and ``b`` (``a.t_s <= t_s <= b.t_s``):
    linear in position and in the angles (yaw through the shorter way round)."""
    if not a.t_s <= t_s <= b.t_s or b.t_s <= a.t_s:
        raise ValueError(f"interpolation needs {a.t_s} <= t_s {t_s} <= {b.t_s}, a before b")
    w = (t_s - a.t_s) / (b.t_s - a.t_s)
    dyaw = (b.yaw_rad - a.yaw_rad + np.pi) % (2 * np.pi) - np.pi
    return TruthSample(t_s, (1 - w) * np.asarray(a.p_ned_m) + w * np.asarray(b.p_ned_m),
                       (1 - w) * a.roll_rad + w * b.roll_rad, (1 - w) * a.pitch_rad + w * b.pitch_rad,
                       a.yaw_rad + w * dyaw, b.source)


@dataclass(frozen=True, slots=True)
class AutopilotPosition:
    """LOCAL_POSITION_NED: the autopilot's EKF position (dock NED, m) and velocity (m/s)."""

    t_s: float
    p_ned_m: np.ndarray
    v_ned_mps: np.ndarray


@dataclass(frozen=True, slots=True)
class EkfStatus:
    """EKF_STATUS_REPORT: flags (EKF_STATUS_FLAGS bits) and test ratios (1 = the gate)."""

    t_s: float
    flags: int
    velocity_ratio: float
    pos_horiz_ratio: float
    pos_vert_ratio: float
    compass_ratio: float

    @property
    def horiz_pos_ok(self) -> bool:
        """EKF_POS_HORIZ_REL (8) and EKF_POS_HORIZ_ABS (16) both set."""
        return self.flags & 24 == 24


@dataclass(frozen=True, slots=True)
class StatusText:
    t_s: float | None
    severity: int
    text: str


class BridgeFeed:
    """The transport the MavlinkBridge sees: what the harness read, in order; writes go to
    the real link."""

    def __init__(self, transport) -> None:
        self._transport = transport
        self._queue: deque[bytes] = deque()

    def feed(self, data: bytes) -> None:
        self._queue.append(data)

    def write(self, data: bytes) -> None:
        self._transport.write(data)

    def read(self, max_bytes: int = 65535) -> bytes:
        return self._queue.popleft() if self._queue else b""

    def close(self) -> None:
        self._transport.close()


class AutopilotLink:
    """Reads the autopilot (:meth:`pump`) into records; sends ground-station commands."""

    def __init__(self, transport, datum: DatumConfig, settings: LinkSettings,
                 target_system: int = 1) -> None:
        self.transport = transport
        self.datum = datum
        self.settings = settings
        self.target_system = target_system
        self.bridge_transport = BridgeFeed(transport)
        self._rx = apm.MAVLink(None)
        self._rx.robust_parsing = True
        self._tx = apm.MAVLink(_Writer(transport), settings.gcs_system_id,
                               MAV_COMP_ID_MISSIONPLANNER)
        self.t_s: float | None = None  # the autopilot's latest time (s since boot)
        self.truth: TruthSample | None = None
        self.previous_truth: TruthSample | None = None  # the one before ``truth``
        # the latest samples, oldest first (TRUTH_HISTORY: ~2 s at 25 Hz): a loop that fell
        # behind still finds the two around a frame's grid time
        self.truth_history: deque[TruthSample] = deque(maxlen=TRUTH_HISTORY)
        self.truth_count = 0
        self.position: AutopilotPosition | None = None
        self.ekf: EkfStatus | None = None
        self.ekf_history: list[EkfStatus] = []
        self.texts: list[StatusText] = []
        self.acks: dict[int, int] = {}  # command -> last MAV_RESULT
        self.custom_mode: int | None = None
        self.armed = False
        self.heartbeats = 0
        self.origin: tuple[int, int, int] | None = None
        self._attitude: deque[AttitudeSample] = deque(maxlen=2000)
        self._last_att: AttitudeSample | None = None
        self._streams_asked_wall: float | None = None

    # -- reading ------------------------------------------------------------------
    def pump(self, timeout_s: float = 0.005) -> int:
        """Wait up to ``timeout_s`` (wall) for input, read all that is waiting; returns the
        messages parsed."""
        wait = getattr(self.transport, "wait_readable", None)
        if wait is not None:
            wait(timeout_s)
        n = 0
        for _ in range(256):
            data = self.transport.read()
            if not data:
                break
            self.bridge_transport.feed(data)
            for msg in self._rx.parse_buffer(data) or []:
                n += self._handle(msg)
        return n

    def _handle(self, msg) -> int:
        kind = msg.get_type()
        if kind in ("BAD_DATA", "UNKNOWN") or msg.get_srcSystem() != self.target_system:
            return 0
        if hasattr(msg, "time_boot_ms") and kind in (
                "SYSTEM_TIME", "ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT"):
            t = msg.time_boot_ms / 1000.0
            self.t_s = t if self.t_s is None else max(self.t_s, t)
        if kind == "HEARTBEAT":
            if msg.autopilot != apm.MAV_AUTOPILOT_INVALID:
                self.heartbeats += 1
                self.custom_mode = msg.custom_mode
                self.armed = bool(msg.base_mode & apm.MAV_MODE_FLAG_SAFETY_ARMED)
        elif kind == "ATTITUDE":
            a = AttitudeSample(msg.time_boot_ms / 1000.0, msg.roll, msg.pitch, msg.yaw,
                               msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            self._attitude.append(a)
            self._last_att = a
        elif kind == "LOCAL_POSITION_NED":
            t = msg.time_boot_ms / 1000.0
            self.position = AutopilotPosition(t, np.array([msg.x, msg.y, msg.z], float),
                                              np.array([msg.vx, msg.vy, msg.vz], float))
            if self.settings.truth == "local_position" and self._last_att is not None:
                a = self._last_att
                self._set_truth(TruthSample(t, np.array([msg.x, msg.y, 0.0]), a.roll_rad,
                                            a.pitch_rad, a.yaw_rad, "local_position"))
        elif kind == "SIMSTATE" and self.settings.truth == "simstate" and self.t_s is not None:
            p = geodetic2dock(msg.lat * 1e-7, msg.lng * 1e-7, self.datum.alt_m, self.datum)
            self._set_truth(TruthSample(self.t_s, np.array([p[0], p[1], 0.0]), msg.roll,
                                        msg.pitch, msg.yaw, "simstate"))
        elif kind == "SIM_STATE" and self.settings.truth == "sim_state" and self.t_s is not None:
            lat_i, lon_i = getattr(msg, "lat_int", 0), getattr(msg, "lon_int", 0)
            lat, lon = (lat_i * 1e-7, lon_i * 1e-7) if (lat_i or lon_i) else (msg.lat, msg.lon)
            p = geodetic2dock(lat, lon, self.datum.alt_m, self.datum)
            self._set_truth(TruthSample(self.t_s, np.array([p[0], p[1], 0.0]), msg.roll,
                                        msg.pitch, msg.yaw, "sim_state"))
        elif kind == "EKF_STATUS_REPORT":
            e = EkfStatus(self.t_s if self.t_s is not None else float("nan"), msg.flags,
                          msg.velocity_variance, msg.pos_horiz_variance, msg.pos_vert_variance,
                          msg.compass_variance)
            self.ekf = e
            self.ekf_history.append(e)
        elif kind == "STATUSTEXT":
            self.texts.append(StatusText(self.t_s, msg.severity, msg.text))
        elif kind == "COMMAND_ACK":
            self.acks[msg.command] = msg.result
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.origin = (msg.latitude, msg.longitude, msg.altitude)
        else:
            return 0
        return 1

    def _set_truth(self, s: TruthSample) -> None:
        if self.truth is not None and s.t_s > self.truth.t_s:
            self.previous_truth = self.truth
        if not self.truth_history or s.t_s > self.truth_history[-1].t_s:
            self.truth_history.append(s)
        self.truth = s
        self.truth_count += 1

    def truth_at(self, t_s: float) -> TruthSample | None:
        """The truth at ``t_s`` interpolated between the two kept samples around it (a
        sample exactly at ``t_s`` as it is); None when ``t_s`` is outside the history."""
        h = self.truth_history
        if not h or not h[0].t_s <= t_s <= h[-1].t_s:
            return None
        for a, b in zip(h, list(h)[1:], strict=False):
            if a.t_s <= t_s <= b.t_s:
                return a if t_s == a.t_s else interpolate_truth(a, b, t_s)
        return h[-1]  # t_s == the only sample's time

    @property
    def attitude(self) -> AttitudeSample | None:
        """The latest ATTITUDE (the autopilot's own attitude estimate: EKF3's)."""
        return self._last_att

    def attitude_samples(self, up_to_s: float | None = None) -> list[AttitudeSample]:
        """ATTITUDE samples read since the last call with ``t_s <= up_to_s`` (autopilot
        clock); later ones stay queued."""
        out = []
        while self._attitude and (up_to_s is None or self._attitude[0].t_s <= up_to_s):
            out.append(self._attitude.popleft())
        return out

    # -- speaking as a ground station ---------------------------------------------
    def _command(self, command: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        self._tx.command_long_send(self.target_system, 1, command, 0, *p)

    def request_streams(self, wall_now_s: float | None = None) -> bool:
        """Ask for every message of :data:`STREAMS` (again every
        :data:`STREAM_REQUEST_PERIOD_S` wall seconds); True when asked now."""
        now = time.monotonic() if wall_now_s is None else wall_now_s
        if self._streams_asked_wall is not None and now - self._streams_asked_wall < STREAM_REQUEST_PERIOD_S:
            return False
        self._streams_asked_wall = now
        for name, rate in STREAMS.items():
            msg_id = getattr(apm, f"MAVLINK_MSG_ID_{name}")
            hz = rate or self.settings.stream_rate_hz
            self._command(apm.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, 1e6 / hz)
        return True

    def heartbeat(self) -> None:
        self._tx.heartbeat_send(apm.MAV_TYPE_GCS, apm.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def set_guided(self) -> None:
        self.set_mode(self.settings.guided_mode)

    def set_mode(self, custom_mode: int) -> None:
        """MAV_CMD_DO_SET_MODE with an autopilot custom mode (ArduPilot Rover: 15 GUIDED, 4 HOLD)."""
        self._command(apm.MAV_CMD_DO_SET_MODE, apm.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, custom_mode)

    def arm(self) -> None:
        self._command(apm.MAV_CMD_COMPONENT_ARM_DISARM, 1)

    def disarm(self) -> None:
        self._command(apm.MAV_CMD_COMPONENT_ARM_DISARM, 0)

    def change_speed(self, speed_mps: float) -> None:
        self._command(apm.MAV_CMD_DO_CHANGE_SPEED, 1, speed_mps, -1)  # 1: ground speed

    def set_reverse(self, reverse: bool) -> None:
        self._command(apm.MAV_CMD_DO_SET_REVERSE, 1 if reverse else 0)

    def send_target(self, north_m: float, east_m: float) -> None:
        """A GUIDED position target in the autopilot's local NED (= the dock frame, m)."""
        t_ms = 0 if self.t_s is None else int(self.t_s * 1000) & 0xFFFFFFFF
        self._tx.set_position_target_local_ned_send(
            t_ms, self.target_system, 1, apm.MAV_FRAME_LOCAL_NED, POSITION_ONLY_MASK,
            north_m, east_m, 0.0, 0, 0, 0, 0, 0, 0, 0, 0)

    @property
    def guided(self) -> bool:
        return self.custom_mode == self.settings.guided_mode


class _Writer:
    def __init__(self, transport) -> None:
        self._transport = transport

    def write(self, data: bytes) -> None:
        self._transport.write(bytes(data))
