"""NavEstimate -> MAVLink 2 for an autopilot's external-navigation input.

What ArduPilot EKF3 (``VISO_TYPE=1``) and PX4 consume: HEARTBEAT at 1 Hz,
SET_GPS_GLOBAL_ORIGIN (there is no GPS to give the EKF an origin) and
VISION_POSITION_ESTIMATE for every healthy estimate. Positions are NED metres
from the dock datum, attitude is Z-Y-X Euler of body FRD in NED (yaw clockwise
from north), times are capture-clock seconds converted to microseconds.

MAVLink 2 only: MAVLink 1 has no ``covariance`` or ``reset_counter``.
"""

from __future__ import annotations

import math
import os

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

HEARTBEAT_PERIOD_S = 1.0
ORIGIN_PERIOD_S = 1.0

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

    Counters for health: ``sent``, ``suppressed``, ``suppressed_by_reason``,
    ``last_suppressed_reason``, ``heartbeats_sent``, ``origins_sent``.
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
        origin_send_count: int = 5,
    ) -> None:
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
        self._mav = mavlink2.MAVLink(_TransportFile(transport), system_id, component_id)

        self.sent = 0
        self.suppressed = 0
        self.suppressed_by_reason: dict[str, int] = {}
        self.last_suppressed_reason: str | None = None
        self.heartbeats_sent = 0
        self.origins_sent = 0
        self.origin_confirmed = False
        self.last_status: str | None = None
        self._next_heartbeat_s: float | None = None
        self._next_origin_s: float | None = None

    # -- periodic messages -------------------------------------------------

    def tick(self, now_s: float) -> None:
        """Send whatever is due at capture-clock time ``now_s`` (seconds).

        HEARTBEAT once per second; SET_GPS_GLOBAL_ORIGIN once per second while
        :meth:`origin_wanted`. Call it at least a few times a second.
        """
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
        """Whether the origin still needs sending.

        Today: the first ``origin_send_count`` seconds. Hook for resending
        until the autopilot answers with GPS_GLOBAL_ORIGIN: call
        :meth:`confirm_origin` when it does.
        """
        return not self.origin_confirmed and self.origins_sent < self.origin_send_count

    def confirm_origin(self) -> None:
        """The autopilot reported GPS_GLOBAL_ORIGIN: stop sending ours."""
        self.origin_confirmed = True

    # -- estimates ---------------------------------------------------------

    def send_estimate(self, est: NavEstimate) -> bool:
        """Send ``est`` as VISION_POSITION_ESTIMATE; True if it was sent.

        Nothing is sent (False, counted under a reason) unless
        ``est.status == "ok"`` and every value is finite as float32: the
        autopilot must see the output stop, not a stale or invalid pose.
        ``usec`` is the capture time ``round(t_s * 1e6)``; ``reset_counter`` is
        sent modulo 256.
        """
        self.last_status = est.status
        reason = _suppress_reason(est)
        if reason is not None:
            self.suppressed += 1
            self.suppressed_by_reason[reason] = self.suppressed_by_reason.get(reason, 0) + 1
            self.last_suppressed_reason = reason
            return False
        x, y, z = (float(v) for v in est.p_ned_m)
        self._mav.vision_position_estimate_send(
            round(est.t_s * 1e6),
            x,
            y,
            z,
            float(est.roll_rad),
            float(est.pitch_rad),
            float(est.yaw_rad),
            covariance=pose_covariance_upper_triangle(est.cov_pose),
            reset_counter=est.reset_counter % 256,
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
