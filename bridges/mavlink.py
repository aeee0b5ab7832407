"""NavEstimate -> MAVLink 2 for an autopilot's external-navigation input.

What ArduPilot EKF3 (``VISO_TYPE=1``) and PX4 EKF2 consume: HEARTBEAT at 1 Hz,
SET_GPS_GLOBAL_ORIGIN (there is no GPS to give the EKF an origin; resent every
second until the autopilot reports GPS_GLOBAL_ORIGIN), STATUSTEXT when the
status changes, and for every healthy estimate the profile's messages:

* ``ardupilot``: VISION_POSITION_ESTIMATE + VISION_SPEED_ESTIMATE;
* ``px4``: ODOMETRY (frame MAV_FRAME_LOCAL_FRD, child MAV_FRAME_BODY_FRD,
  quaternion w-x-y-z body -> local, body-frame velocity, estimator VISION).

Positions are NED metres from the dock datum, attitude is Z-Y-X Euler of body
FRD in NED (yaw clockwise from north), times are capture-clock seconds
converted to microseconds. The estimate carries no velocity covariance, so the
velocity covariances are sent as "unknown" (NaN first element, as MAVLink
defines it). From the autopilot it reads HEARTBEAT, ATTITUDE and
GPS_GLOBAL_ORIGIN; garbage on the link is counted and logged once per burst.

MAVLink 2 only: MAVLink 1 has no ``covariance`` or ``reset_counter``.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass

import numpy as np

# pymavlink's mavutil picks the wire version from this variable at import time;
# set it before anything in this process imports pymavlink.
os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from vispos.records import NavEstimate  # noqa: E402

from .transports import Transport  # noqa: E402

if mavlink2.WIRE_PROTOCOL_VERSION != "2.0":  # an assert would vanish under python -O
    raise ImportError(
        f"vispos.bridges.mavlink needs MAVLink 2, pymavlink dialect is "
        f"{mavlink2.WIRE_PROTOCOL_VERSION}"
    )

log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 1.0
ORIGIN_PERIOD_S = 1.0

# What each autopilot's external-navigation input takes, sent per healthy estimate.
PROFILES = {
    "ardupilot": ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"),
    "px4": ("ODOMETRY",),
}
UNKNOWN_COVARIANCE_9 = [float("nan")] + [0.0] * 8
UNKNOWN_COVARIANCE_21 = [float("nan")] + [0.0] * 20

# Our status -> (MAV_SEVERITY, STATUSTEXT) when it changes; at most 50 characters.
STATUS_TEXT = {
    "init": (mavlink2.MAV_SEVERITY_NOTICE, "vispos: initialising, output withheld"),
    "ok": (mavlink2.MAV_SEVERITY_INFO, "vispos: tracking, sending vision position"),
    "coasting": (mavlink2.MAV_SEVERITY_WARNING, "vispos: coasting, no marker fix, withheld"),
    "lost": (mavlink2.MAV_SEVERITY_CRITICAL, "vispos: lost, output stopped"),
}

# Our status -> MAV_STATE in HEARTBEAT.system_status.
SYSTEM_STATUS_FOR = {
    None: mavlink2.MAV_STATE_BOOT,  # no estimate seen yet
    "init": mavlink2.MAV_STATE_STANDBY,
    "ok": mavlink2.MAV_STATE_ACTIVE,
    "coasting": mavlink2.MAV_STATE_CRITICAL,  # degraded, output stopped
    "lost": mavlink2.MAV_STATE_CRITICAL,
}

_UPPER_ROWS, _UPPER_COLS = np.triu_indices(6)


def pose_covariance_upper_triangle(cov6: np.ndarray) -> list[float]:
    """The 21 values MAVLink's pose ``covariance`` fields carry.

    ``cov6`` is 6x6 over (north, east, down, roll, pitch, yaw): m^2, m*rad,
    rad^2. Returns the upper triangle, row-major: (0,0), (0,1) ... (0,5),
    (1,1) ... (1,5), (2,2) ... (5,5). So index 0 is var(north), 6 var(east),
    11 var(down), 15 var(roll), 18 var(pitch), 20 var(yaw). The lower triangle
    is ignored (not checked for symmetry).
    """
    cov6 = np.asarray(cov6, dtype=float)
    if cov6.shape != (6, 6):
        raise ValueError(f"pose covariance must be 6x6, got shape {cov6.shape}")
    return [float(v) for v in cov6[_UPPER_ROWS, _UPPER_COLS]]


def pose_covariance_from_upper_triangle(values: list[float]) -> np.ndarray:
    """Inverse of :func:`pose_covariance_upper_triangle`: 21 values -> symmetric 6x6."""
    values = np.asarray(values, dtype=float)
    if values.shape != (21,):
        raise ValueError(f"need 21 upper-triangle values, got shape {values.shape}")
    cov6 = np.zeros((6, 6))
    cov6[_UPPER_ROWS, _UPPER_COLS] = values
    cov6[_UPPER_COLS, _UPPER_ROWS] = values
    return cov6


def quaternion_wxyz_from_euler(roll_rad: float, pitch_rad: float, yaw_rad: float) -> list[float]:
    """Z-Y-X Euler angles (rad) of body FRD in NED -> unit quaternion (w, x, y, z).

    The quaternion rotates body-frame vectors into the local (NED) frame, as
    MAVLink's ODOMETRY ``q`` and ATTITUDE_QUATERNION define it.
    """
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return [cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy]


def body_from_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """3x3 rotation taking NED vectors into body FRD (Z-Y-X Euler, rad)."""
    cr, sr = math.cos(roll_rad), math.sin(roll_rad)
    cp, sp = math.cos(pitch_rad), math.sin(pitch_rad)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    ned_from_body = np.array([
        [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
        [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
        [-sp, sr * cp, cr * cp],
    ])
    return ned_from_body.T


@dataclass(frozen=True, slots=True)
class LinkAttitude:
    """The autopilot's latest ATTITUDE: angles (rad), rates (rad/s), its boot time
    (ms), and ``received_s``, the capture-clock time of the tick that read it."""

    received_s: float
    time_boot_ms: int
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_radps: float
    pitchspeed_radps: float
    yawspeed_radps: float


class _TransportFile:
    """The file-like pymavlink writes packets to."""

    def __init__(self, transport: Transport) -> None:
        self._transport = transport

    def write(self, data: bytes) -> None:
        self._transport.write(bytes(data))


class MavlinkBridge:
    """Sends heartbeats, the EKF origin and vision position estimates.

    ``datum_*`` is the dock frame's origin: WGS84 degrees and metres above
    MSL (what SET_GPS_GLOBAL_ORIGIN carries, as degE7 and mm).
    ``component_id`` defaults to MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY (197);
    ``target_system`` is the autopilot's system id. The caller drives time: ``now_s`` and
    ``NavEstimate.t_s`` are capture-clock seconds, so output is deterministic.

    ``profile`` (:data:`PROFILES`) picks the messages sent per estimate.
    ``origin_send_count``: give up on the origin after this many sends (None:
    resend until the autopilot reports GPS_GLOBAL_ORIGIN).

    Counters for health: ``sent``, ``suppressed``, ``suppressed_by_reason``,
    ``last_suppressed_reason``, ``heartbeats_sent``, ``origins_sent``,
    ``status_texts_sent``, ``bad_packets``. From the autopilot:
    ``autopilot_heartbeat_s`` (capture-clock time of the tick that last read
    one), ``autopilot_type`` (MAV_AUTOPILOT), ``attitude``
    (:class:`LinkAttitude`), ``autopilot_origin`` (lat degE7, lon degE7, alt mm).
    """

    name = "mavlink"  # how the pipeline counts this output

    def __init__(
        self,
        transport: Transport,
        datum_lat_deg: float,
        datum_lon_deg: float,
        datum_alt_m: float,
        system_id: int = 1,
        component_id: int = mavlink2.MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY,
        target_system: int = 1,
        origin_send_count: int | None = None,
        profile: str = "ardupilot",
    ) -> None:
        if profile not in PROFILES:
            raise ValueError(f"MAVLink profile {profile!r}: one of {sorted(PROFILES)}")
        if not -90.0 <= datum_lat_deg <= 90.0:
            raise ValueError(f"datum latitude {datum_lat_deg} outside -90 <= lat <= 90 deg")
        if not -180.0 <= datum_lon_deg <= 180.0:
            raise ValueError(f"datum longitude {datum_lon_deg} outside -180 <= lon <= 180 deg")
        if not math.isfinite(datum_alt_m) or abs(datum_alt_m) > 2e6:  # int32 mm
            raise ValueError(f"datum altitude {datum_alt_m} outside -2e6 <= alt <= 2e6 m")
        for name, value in (
            ("system_id", system_id),
            ("component_id", component_id),
            ("target_system", target_system),
        ):
            if not 0 <= value <= 255:
                raise ValueError(f"{name} {value} outside 0 <= {name} <= 255")
        self.transport = transport
        self.datum_lat_degE7 = round(datum_lat_deg * 1e7)
        self.datum_lon_degE7 = round(datum_lon_deg * 1e7)
        self.datum_alt_mm = round(datum_alt_m * 1000.0)
        self.target_system = target_system
        self.origin_send_count = origin_send_count
        self.profile = profile
        self.messages = PROFILES[profile]
        self._mav = mavlink2.MAVLink(_TransportFile(transport), system_id, component_id)
        self._mav.robust_parsing = True  # garbage in -> BAD_DATA messages, not exceptions
        self.system_id = system_id
        self.component_id = component_id

        self.sent = 0
        self.suppressed = 0
        self.suppressed_by_reason: dict[str, int] = {}
        self.last_suppressed_reason: str | None = None
        self.heartbeats_sent = 0
        self.origins_sent = 0
        self.origin_confirmed = False
        self.status_texts_sent = 0
        self.bad_packets = 0
        self.autopilot_heartbeat_s: float | None = None
        self.autopilot_type: int | None = None
        self.attitude: LinkAttitude | None = None
        self.autopilot_origin: tuple[int, int, int] | None = None
        self.last_status: str | None = None
        self._last_reset_counter: int | None = None
        self._in_garbage = False
        self._next_heartbeat_s: float | None = None
        self._next_origin_s: float | None = None

    # -- periodic messages -------------------------------------------------

    def tick(self, now_s: float) -> None:
        """Send whatever is due at capture-clock time ``now_s`` (seconds).

        First reads what the autopilot sent (:meth:`poll`). Then HEARTBEAT once
        per second; SET_GPS_GLOBAL_ORIGIN once per second while
        :meth:`origin_wanted`. Call it at least a few times a second.
        """
        self.poll(now_s)
        if _due(now_s, self._next_heartbeat_s, HEARTBEAT_PERIOD_S):
            self._mav.heartbeat_send(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink2.MAV_AUTOPILOT_INVALID,
                0,  # base_mode: not a vehicle
                0,  # custom_mode
                SYSTEM_STATUS_FOR[self.last_status],
            )
            self.heartbeats_sent += 1
            self._next_heartbeat_s = _next_due(now_s, self._next_heartbeat_s, HEARTBEAT_PERIOD_S)
        if self.origin_wanted() and _due(now_s, self._next_origin_s, ORIGIN_PERIOD_S):
            self._mav.set_gps_global_origin_send(
                self.target_system,
                self.datum_lat_degE7,
                self.datum_lon_degE7,
                self.datum_alt_mm,
                time_usec=max(0, round(now_s * 1e6)),
            )
            self.origins_sent += 1
            self._next_origin_s = _next_due(now_s, self._next_origin_s, ORIGIN_PERIOD_S)

    def origin_wanted(self) -> bool:
        """Whether the origin still needs sending: until the autopilot reports
        GPS_GLOBAL_ORIGIN (:meth:`confirm_origin`), or ``origin_send_count`` sends."""
        if self.origin_confirmed:
            return False
        return self.origin_send_count is None or self.origins_sent < self.origin_send_count

    def confirm_origin(self) -> None:
        """The autopilot reported GPS_GLOBAL_ORIGIN: stop sending ours."""
        self.origin_confirmed = True

    # -- input from the autopilot ----------------------------------------------

    def poll(self, now_s: float, max_reads: int = 64) -> int:
        """Read and handle what the autopilot sent; returns the messages handled.

        Non-blocking (the transport's ``read``). Only messages from
        ``target_system`` count. Undecodable bytes are counted in
        ``bad_packets`` and logged once per burst.
        """
        handled = 0
        for _ in range(max_reads):
            data = self.transport.read()
            if not data:
                break
            try:
                msgs = self._mav.parse_buffer(data) or []
            except mavlink2.MAVError as exc:  # robust_parsing catches most; never crash
                msgs = [mavlink2.MAVLink_bad_data(data, str(exc))]
            for msg in msgs:
                handled += self._handle(msg, now_s)
        return handled

    def _handle(self, msg, now_s: float) -> int:
        kind = msg.get_type()
        if kind in ("BAD_DATA", "UNKNOWN"):
            self.bad_packets += 1
            if not self._in_garbage:
                log.warning("MAVLink input: undecodable bytes (%s); counted, not logged "
                            "again until a good packet arrives", getattr(msg, "reason", kind))
                self._in_garbage = True
            return 0
        self._in_garbage = False
        if msg.get_srcSystem() != self.target_system:
            return 0
        if kind == "HEARTBEAT" and msg.get_srcComponent() != self.component_id:
            if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                return 0  # a GCS or another companion, not the autopilot
            self.autopilot_heartbeat_s = now_s
            self.autopilot_type = msg.autopilot
        elif kind == "ATTITUDE":
            self.attitude = LinkAttitude(now_s, msg.time_boot_ms, msg.roll, msg.pitch, msg.yaw,
                                         msg.rollspeed, msg.pitchspeed, msg.yawspeed)
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.autopilot_origin = (msg.latitude, msg.longitude, msg.altitude)
            ours = (self.datum_lat_degE7, self.datum_lon_degE7, self.datum_alt_mm)
            if not self.origin_confirmed and self.autopilot_origin != ours:
                log.warning("autopilot's EKF origin %s differs from our datum %s (degE7, mm): "
                            "its global positions are offset from the dock survey",
                            self.autopilot_origin, ours)
            self.confirm_origin()
        else:
            return 0
        return 1

    def attitude_age_s(self, now_s: float) -> float | None:
        """Seconds (capture clock) since the last ATTITUDE was read, or None."""
        return None if self.attitude is None else now_s - self.attitude.received_s

    # -- status ------------------------------------------------------------------

    def _announce(self, est: NavEstimate) -> None:
        """STATUSTEXT when the status or the reset counter changes."""
        changed = est.status != self.last_status
        reset = (self._last_reset_counter is not None
                 and est.reset_counter != self._last_reset_counter)
        self._last_reset_counter = est.reset_counter
        if reset:
            severity, text = (mavlink2.MAV_SEVERITY_NOTICE,
                              f"vispos: re-initialised, reset_counter {est.reset_counter}")
        elif changed and est.status in STATUS_TEXT:
            severity, text = STATUS_TEXT[est.status]
        else:
            return
        self._mav.statustext_send(severity, text.encode("ascii")[:50])
        self.status_texts_sent += 1

    # -- estimates ---------------------------------------------------------

    def send_estimate(self, est: NavEstimate) -> bool:
        """Send ``est`` as the profile's messages; True if they were sent.

        Nothing is sent (False, counted under a reason) unless
        ``est.status == "ok"`` and every value is finite as float32: the
        autopilot must see the output stop, not a stale or invalid pose.
        ``usec`` is the capture time ``round(t_s * 1e6)``; ``reset_counter`` is
        sent modulo 256. A status change is announced with STATUSTEXT first.
        """
        self._announce(est)
        self.last_status = est.status
        reason = _suppress_reason(est)
        if reason is not None:
            self.suppressed += 1
            self.suppressed_by_reason[reason] = self.suppressed_by_reason.get(reason, 0) + 1
            self.last_suppressed_reason = reason
            return False
        usec = round(est.t_s * 1e6)
        x, y, z = (float(v) for v in est.p_ned_m)
        roll, pitch, yaw = float(est.roll_rad), float(est.pitch_rad), float(est.yaw_rad)
        covariance = pose_covariance_upper_triangle(est.cov_pose)
        reset = est.reset_counter % 256
        if "VISION_POSITION_ESTIMATE" in self.messages:
            self._mav.vision_position_estimate_send(
                usec, x, y, z, roll, pitch, yaw, covariance=covariance, reset_counter=reset)
        if "VISION_SPEED_ESTIMATE" in self.messages:
            vn, ve, vd = (float(v) for v in est.v_ned_mps)
            self._mav.vision_speed_estimate_send(
                usec, vn, ve, vd, covariance=UNKNOWN_COVARIANCE_9, reset_counter=reset)
        if "ODOMETRY" in self.messages:
            v_body = body_from_ned(roll, pitch, yaw) @ np.asarray(est.v_ned_mps, dtype=float)
            nan = float("nan")
            self._mav.odometry_send(
                usec, mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD, x, y, z,
                quaternion_wxyz_from_euler(roll, pitch, yaw),
                *(float(v) for v in v_body),
                nan, nan, nan,  # body rates: not estimated
                covariance, UNKNOWN_COVARIANCE_21,
                reset_counter=reset, estimator_type=mavlink2.MAV_ESTIMATOR_TYPE_VISION,
                quality=0,  # unknown: the covariance says how good it is
            )
        self.sent += 1
        return True


def _suppress_reason(est: NavEstimate) -> str | None:
    """Why ``est`` must not be sent, or None."""
    if est.status != "ok":
        return f"status {est.status}"
    if not math.isfinite(est.t_s) or est.t_s < 0.0:
        return "time not finite or negative"
    with np.errstate(over="ignore", invalid="ignore"):  # 1e39 -> inf is what we test for
        values = np.concatenate(
            [
                np.asarray(est.p_ned_m, dtype=np.float32).ravel(),
                np.asarray([est.roll_rad, est.pitch_rad, est.yaw_rad], dtype=np.float32),
                np.asarray(est.cov_pose, dtype=np.float32).ravel(),
            ]
        )
    if not np.all(np.isfinite(values)):
        return "non-finite value"
    return None


def _due(now_s: float, next_s: float | None, period_s: float) -> bool:
    """First call, time reached, or the clock went back past the last send (replay restart)."""
    return next_s is None or now_s >= next_s or now_s < next_s - period_s


def _next_due(now_s: float, next_s: float | None, period_s: float) -> float:
    """Keep a fixed cadence (no drift with jittery ticks), without bursting to catch up."""
    if next_s is None or not 0.0 <= now_s - next_s < period_s:
        return now_s + period_s
    return next_s + period_s
