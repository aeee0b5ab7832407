"""NavEstimate -> MAVLink 2 for an autopilot's external-navigation input.

Why ~840 lines: one MavlinkBridge owns the link's whole conversation (sending estimates
with their profiles and rate limit, polling what the autopilot sends, the origin and
TIMESYNC handshakes, the signing verdicts, health), which share its state; time sync
(timesync.py), transports (transports.py), signing keys and timestamps (signing.py) and the
key command (mavlink_key.py) are their own modules.

What ArduPilot EKF3 (``VISO_TYPE=1``) and PX4 EKF2 consume: HEARTBEAT at 1 Hz,
SET_GPS_GLOBAL_ORIGIN (there is no GPS to give the EKF an origin; resent every
second until the autopilot reports GPS_GLOBAL_ORIGIN, and again after the autopilot
was silent for :data:`ORIGIN_REARM_S`, a reboot), STATUSTEXT on state changes (rate-limited
per kind, :mod:`vispos.bridges.statustext`), and for every healthy estimate the
profile's messages:

* ``ardupilot``: VISION_POSITION_ESTIMATE + VISION_SPEED_ESTIMATE;
* ``px4``: ODOMETRY (frame MAV_FRAME_LOCAL_FRD, child MAV_FRAME_BODY_FRD,
  quaternion w-x-y-z body -> local, body-frame velocity, estimator VISION).

Positions are NED metres from the dock datum, attitude is Z-Y-X Euler of body
FRD in NED (yaw clockwise from north), times are capture-clock seconds
converted to microseconds; with ``timesync`` on, ``usec`` is mapped to the
autopilot's clock (TIMESYNC round trips, SYSTEM_TIME as a fallback; see
:mod:`vispos.bridges.timesync`). The velocity covariance is sent when the
estimate carries one (``cov_v_ned_m2ps2``), otherwise as "unknown" (NaN first
element, as MAVLink defines it). From the autopilot it reads HEARTBEAT,
ATTITUDE (:meth:`MavlinkBridge.attitude_samples` hands them to the filter),
SYSTEM_TIME, TIMESYNC (and answers its requests) and GPS_GLOBAL_ORIGIN;
garbage on the link is counted and logged once per burst.

Rates: at most ``rate_hz`` estimates per second of capture time are sent
(:data:`PROFILE_RATE_HZ`); the rest are withheld as ``rate limit``. Time only goes
forward: an estimate not newer than the last one sent, or (with ``clock``) stamped after
"now", is withheld and counted, never sent twice or from the future.

The origin altitude: ArduPilot truncates SET_GPS_GLOBAL_ORIGIN's millimetres to whole
centimetres, and with ``BARO_FIELD_ELV`` = 0 its barometer takes the field elevation from
the EKF origin every second for as long as that reads exactly 0 (``AP_Baro::
update_field_elevation``: "Field Elevation Set: 0m" and a height-datum reset each second).
A datum within 1 cm of 0 m is therefore sent as 10 mm (logged once); positions are local
to the origin, so only the autopilot's idea of its altitude above MSL moves, by < 2 cm.

Threads: :meth:`MavlinkBridge.tick`, :meth:`~MavlinkBridge.send_estimate`,
:meth:`~MavlinkBridge.poll` and :meth:`~MavlinkBridge.receive` may be called from different
threads (the daemon reads the link on a thread of its own, so that a TIMESYNC request is
answered when it arrives, not at the next tick); one lock keeps them apart.
Latency (capture -> send, per estimate) is kept in :attr:`MavlinkBridge.latency`;
:meth:`MavlinkBridge.delay_advice` says what to set the autopilot's delay
parameter to. MAVLink 2 signing (:func:`load_signing_key`) signs every packet
and can refuse unsigned input.

MAVLink 2 only: MAVLink 1 has no ``covariance`` or ``reset_counter``.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# pymavlink's mavutil picks the wire version from this variable at import time;
# set it before anything in this process imports pymavlink.
os.environ["MAVLINK20"] = "1"

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from vispos.files import write_atomic  # noqa: E402
from vispos.records import AttitudeSample, NavEstimate  # noqa: E402

from .mavlink_fields import (  # noqa: E402
    UNKNOWN_COVARIANCE_9,
    UNKNOWN_COVARIANCE_21,
    body_from_ned,
    odometry_velocity_covariance,
    pose_covariance_upper_triangle,
    quaternion_wxyz_from_euler,
    velocity_covariance,
)
from .mavlink_time import LinkTime, due, next_due  # noqa: E402
from .signing import (  # noqa: E402
    NEW_STREAM_MAX_AGE,
    SIGNING_KEY_BYTES,
    SIGNING_TIMESTAMP_SAVE_S,
    read_signing_timestamp,
    signature_valid,
    signing_timestamp,
)
from .statustext import TextLimiter  # noqa: E402
from .timesync import ClockSync, DelayAdvice, LatencyStats  # noqa: E402
from .transports import Transport  # noqa: E402

if mavlink2.WIRE_PROTOCOL_VERSION != "2.0":  # an assert would vanish under python -O
    raise ImportError(
        f"vispos.bridges.mavlink needs MAVLink 2, pymavlink dialect is "
        f"{mavlink2.WIRE_PROTOCOL_VERSION}"
    )

log = logging.getLogger(__name__)

HEARTBEAT_PERIOD_S = 1.0
ORIGIN_PERIOD_S = 1.0
# The autopilot silent this long (no HEARTBEAT): it may have rebooted without an origin.
ORIGIN_REARM_S = 5.0
# |origin altitude| below this is sent as this (mm): ArduPilot's whole centimetre must not be 0.
ORIGIN_MIN_ABS_ALT_MM = 10
# An estimate stamped more than this after the clock's now is "in the future" (s).
FUTURE_TOLERANCE_S = 0.001
NOT_NEWER = "not newer than the last sent"
# An estimate no fix was fused into (the filter's prediction): the autopilot's EKF predicts
# as well, and fusing ours as a measurement would count the earlier fixes twice.
PREDICTION = "prediction, no fix fused"

# What each autopilot's external-navigation input takes, sent per healthy estimate.
PROFILES = {
    "ardupilot": ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"),
    "px4": ("ODOMETRY",),
}
# Per profile: default maximum send rate (Hz) and the least rate the autopilot
# needs to fuse it. ArduPilot's EKF3 wants external navigation at >= 4 Hz;
# PX4's EKF2 is tuned for about 30 Hz vision input.
PROFILE_RATE_HZ = {"ardupilot": 20.0, "px4": 30.0}
PROFILE_MIN_RATE_HZ = {"ardupilot": 4.0, "px4": 15.0}
# The autopilot parameter that compensates the capture -> arrival delay.
DELAY_PARAMETER = {"ardupilot": "VISO_DELAY_MS", "px4": "EKF2_EV_DELAY"}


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


def _locked(method):
    """Run ``method`` under the bridge's lock (see the module docstring, Threads)."""
    @functools.wraps(method)
    def run(self, *args, **kwargs):
        with self._lock:
            return method(self, *args, **kwargs)
    return run


class _TransportFile:
    """The file-like pymavlink writes packets to."""

    def __init__(self, transport: Transport) -> None:
        self._transport = transport

    def write(self, data: bytes) -> None:
        self._transport.write(bytes(data))


class MavlinkBridge(LinkTime):
    """Sends heartbeats, the EKF origin and vision position estimates.

    ``datum_*`` is the dock frame's origin: WGS84 degrees and metres above
    MSL (what SET_GPS_GLOBAL_ORIGIN carries, as degE7 and mm).
    ``component_id`` defaults to MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY (197);
    ``target_system`` is the autopilot's system id. The caller drives time: ``now_s`` and
    ``NavEstimate.t_s`` are capture-clock seconds, so output is deterministic.

    ``profile`` (:data:`PROFILES`) picks the messages sent per estimate.
    ``origin_send_count``: give up on the origin after this many sends (None:
    resend until the autopilot reports GPS_GLOBAL_ORIGIN).
    ``rate_hz``: at most this many estimates per second of capture time
    (None: the profile's :data:`PROFILE_RATE_HZ`).

    ``clock``: the capture clock's "now" (seconds, same clock as
    ``NavEstimate.t_s``), used for latency, TIMESYNC and receive times; None:
    the ``now_s`` of the last :meth:`tick` (deterministic, for tests and replays).
    ``timesync``: send a TIMESYNC request every second and map ``usec`` to the
    autopilot's clock once an offset is known (TIMESYNC, else SYSTEM_TIME);
    requests from the autopilot are always answered, on the same clock as ``usec``.
    ``timesync_wait_s``: after each request, read for at most this long (wall
    time, only with ``clock``) so that a fast answer is timed when it arrives.

    ``text_interval_s``: STATUSTEXT at most once per this many seconds per kind
    (:class:`~vispos.bridges.statustext.TextLimiter`).
    ``delay_advice_samples``: sends before the delay advice is settled and told once as
    STATUSTEXT (:func:`~vispos.bridges.timesync.delay_advice`).

    ``signing_key`` (32 bytes): sign every packet (MAVLink 2 signing, link
    ``signing_link_id``, timestamps from ``wall_clock``, UNIX seconds). Incoming
    signed packets must then verify (else counted in ``rejected_packets``);
    unsigned ones are accepted unless ``accept_unsigned`` is False.

    Counters for health: ``sent``, ``suppressed``, ``suppressed_by_reason``,
    ``last_suppressed_reason``, ``heartbeats_sent``, ``origins_sent``,
    ``status_texts_sent``, ``bad_packets``. From the autopilot:
    ``autopilot_heartbeat_s`` (capture-clock time of the tick that last read
    one), ``autopilot_type`` (MAV_AUTOPILOT), ``attitude``
    (:class:`LinkAttitude`), ``autopilot_origin`` (lat degE7, lon degE7, alt mm),
    ``clock_sync`` (:class:`~vispos.bridges.timesync.ClockSync`),
    ``timesync_requests_answered``, ``rejected_packets``.
    Latency: ``latency`` (:class:`~vispos.bridges.timesync.LatencyStats`),
    ``latency_median_s``, ``latency_p99_s``, :meth:`delay_advice`.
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
        rate_hz: float | None = None,
        clock: Callable[[], float] | None = None,
        timesync: bool = False,
        signing_key: bytes | None = None,
        accept_unsigned: bool = True,
        signing_link_id: int = 0,
        wall_clock: Callable[[], float] = time.time,
        timesync_wait_s: float = 0.01,
        signing_timestamp_file: str | Path | None = None,
        text_interval_s: float = 5.0,
        delay_advice_samples: int = 300,
    ) -> None:
        if profile not in PROFILES:
            raise ValueError(f"MAVLink profile {profile!r}: one of {sorted(PROFILES)}")
        if not -90.0 <= datum_lat_deg <= 90.0:
            raise ValueError(f"datum latitude {datum_lat_deg} outside -90 <= lat <= 90 deg")
        if not -180.0 <= datum_lon_deg <= 180.0:
            raise ValueError(f"datum longitude {datum_lon_deg} outside -180 <= lon <= 180 deg")
        if not math.isfinite(datum_alt_m) or abs(datum_alt_m) > 2e6:  # int32 mm
            raise ValueError(f"datum altitude {datum_alt_m} outside -2e6 <= alt <= 2e6 m")
        if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0.0):
            raise ValueError(f"MAVLink rate_hz {rate_hz} must be > 0")
        if signing_key is not None and len(signing_key) != SIGNING_KEY_BYTES:
            raise ValueError(f"signing key must be {SIGNING_KEY_BYTES} bytes, got "
                             f"{len(signing_key)}")
        for name, value in (
            ("system_id", system_id),
            ("component_id", component_id),
            ("target_system", target_system),
            ("signing_link_id", signing_link_id),
        ):
            if not 0 <= value <= 255:
                raise ValueError(f"{name} {value} outside 0 <= {name} <= 255")
        self.transport = transport
        self.datum_lat_degE7 = round(datum_lat_deg * 1e7)
        self.datum_lon_degE7 = round(datum_lon_deg * 1e7)
        self.datum_alt_mm = round(datum_alt_m * 1000.0)
        self.origin_alt_mm = self.datum_alt_mm  # what SET_GPS_GLOBAL_ORIGIN carries
        if abs(self.datum_alt_mm) < ORIGIN_MIN_ABS_ALT_MM:
            self.origin_alt_mm = ORIGIN_MIN_ABS_ALT_MM if self.datum_alt_mm >= 0 \
                else -ORIGIN_MIN_ABS_ALT_MM
            log.info("origin altitude %d mm sent as %d mm: ArduPilot truncates it to whole cm "
                     "and re-sets its field elevation every second while that is 0",
                     self.datum_alt_mm, self.origin_alt_mm)
        self.target_system = target_system
        self.origin_send_count = origin_send_count
        self.profile = profile
        self.messages = PROFILES[profile]
        self.rate_hz = PROFILE_RATE_HZ[profile] if rate_hz is None else float(rate_hz)
        self.min_rate_hz = PROFILE_MIN_RATE_HZ[profile]
        self.delay_parameter = DELAY_PARAMETER[profile]
        self._mav = mavlink2.MAVLink(_TransportFile(transport), system_id, component_id)
        self.system_id = system_id
        self.component_id = component_id
        # A parser of its own: it never verifies signatures (we do, see
        # _signing_verdict), and its state is not the sender's.
        self._rx = self._new_parser()
        self._epoch = _link_epoch(transport)
        self.clock = clock
        self.timesync_enabled = timesync
        self.timesync_wait_s = timesync_wait_s
        self.signing_key = signing_key
        self.accept_unsigned = accept_unsigned
        self._wall_clock = wall_clock
        if signing_key is not None:
            self._mav.signing.secret_key = bytes(signing_key)
            self._mav.signing.sign_outgoing = True
            self._mav.signing.link_id = signing_link_id
            self._mav.signing.timestamp = max(signing_timestamp(wall_clock()),
                                              read_signing_timestamp(signing_timestamp_file))
        self.signing_timestamp_file = None if signing_timestamp_file is None else Path(signing_timestamp_file)
        self._timestamp_saved_s: float | None = None

        self.sent = 0
        self.suppressed = 0
        self.suppressed_by_reason: dict[str, int] = {}
        self.last_suppressed_reason: str | None = None
        self.heartbeats_sent = 0
        self.origins_sent = 0
        self.origin_confirmed = False
        self.status_texts_sent = 0
        self.texts = TextLimiter(text_interval_s)
        self.delay_advice_samples = int(delay_advice_samples)
        self.delay_told: DelayAdvice | None = None  # the advice sent as STATUSTEXT
        self.origin_rearms = 0
        self.texts_told_clock = False  # "no clock sync" is said only after a sync was lost
        self._lock = threading.RLock()
        self._last_sent_t_s: float | None = None
        self._last_sent_usec: int | None = None
        self._last_sent_jumps = 0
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
        self._next_timesync_s: float | None = None
        self._next_send_s: float | None = None
        self._tick_now_s: float | None = None
        self._last_sent_reset: int | None = None

        self.clock_sync = ClockSync()
        self._timesync_pending: dict[int, float] = {}  # ts1 (ns) -> our send time (s)
        self.timesync_requests_sent = 0
        self.timesync_requests_answered = 0
        self.system_times_read = 0
        self.latency = LatencyStats()
        self._sent_times_s: deque[float] = deque(maxlen=100)
        self._attitude_queue: deque[AttitudeSample] = deque(maxlen=1000)
        self.rejected_packets = 0
        self.rejected_by_reason: dict[str, int] = {}
        self._rejecting: str | None = None
        self._stream_timestamps: dict[tuple[int, int, int], int] = {}

    def _new_parser(self):
        rx = mavlink2.MAVLink(None, self.system_id, self.component_id)
        rx.robust_parsing = True  # garbage in -> BAD_DATA messages, not exceptions
        return rx

    def _refresh_signing(self) -> None:
        """Signature timestamps: never below wall-clock time, always increasing; the highest
        one is saved to ``signing_timestamp_file`` every ``SIGNING_TIMESTAMP_SAVE_S``."""
        if self.signing_key is not None:
            signing = self._mav.signing
            now = self._wall_clock()
            signing.timestamp = max(signing.timestamp, signing_timestamp(now))
            if self.signing_timestamp_file is not None and (
                    self._timestamp_saved_s is None or not 0.0 <= now - self._timestamp_saved_s
                    < SIGNING_TIMESTAMP_SAVE_S):
                self.save_signing_timestamp()
                self._timestamp_saved_s = now

    def save_signing_timestamp(self) -> None:
        """Write the highest signing timestamp to ``signing_timestamp_file`` (if set): the
        next start never accepts a packet recorded before it (see :meth:`_signing_verdict`).
        A failed write is logged, not raised: the link goes on."""
        if self.signing_key is None or self.signing_timestamp_file is None:
            return
        try:
            write_atomic(self.signing_timestamp_file, f"{self._mav.signing.timestamp}\n")
        except OSError as exc:
            log.warning("MAVLink signing: cannot save the signing timestamp to %s: %s",
                        self.signing_timestamp_file, exc)

    # -- periodic messages -------------------------------------------------

    @_locked
    def tick(self, now_s: float) -> None:
        """Send whatever is due at capture-clock time ``now_s`` (seconds).

        First reads what the autopilot sent (:meth:`poll`). Then HEARTBEAT once
        per second; SET_GPS_GLOBAL_ORIGIN once per second while
        :meth:`origin_wanted`; held-back and new STATUSTEXTs (the delay advice once
        settled, clock sync changes). Call it at least a few times a second.
        """
        self._tick_now_s = now_s
        self.poll(now_s)
        self._refresh_signing()
        self._tell_link_state(now_s)
        for item in self.texts.due(now_s):
            self._send_text(item.severity, item.text)
        if due(now_s, self._next_heartbeat_s, HEARTBEAT_PERIOD_S):
            self._mav.heartbeat_send(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink2.MAV_AUTOPILOT_INVALID,
                0,  # base_mode: not a vehicle
                0,  # custom_mode
                SYSTEM_STATUS_FOR[self.last_status],
            )
            self.heartbeats_sent += 1
            self._next_heartbeat_s = next_due(now_s, self._next_heartbeat_s, HEARTBEAT_PERIOD_S)
        if self.origin_wanted() and due(now_s, self._next_origin_s, ORIGIN_PERIOD_S):
            self._mav.set_gps_global_origin_send(
                self.target_system,
                self.datum_lat_degE7,
                self.datum_lon_degE7,
                self.origin_alt_mm,
                time_usec=max(0, round(now_s * 1e6)),
            )
            self.origins_sent += 1
            self._next_origin_s = next_due(now_s, self._next_origin_s, ORIGIN_PERIOD_S)
        self._request_timesync(now_s)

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

    @_locked
    def poll(self, now_s: float, max_reads: int = 64) -> int:
        """Read and handle what the autopilot sent; returns the messages handled.

        Non-blocking (the transport's ``read``). Only messages from
        ``target_system`` count. Undecodable bytes are counted in
        ``bad_packets`` and logged once per burst; with signing on, packets
        that fail it are counted in ``rejected_packets`` (by reason), logged
        once per burst.
        """
        handled = 0
        epoch = _link_epoch(self.transport)
        for _ in range(max_reads):
            data = self.transport.read()
            if epoch != self._epoch:  # reconnected: a packet cut by the drop is not continued
                self._rx = self._new_parser()
                self._epoch = epoch
            if not data:
                break
            recv_s = self._now() if self.clock is not None else now_s
            try:
                msgs = self._rx.parse_buffer(data) or []
            except Exception as exc:  # noqa: BLE001 - robust_parsing catches most; never crash
                msgs = [mavlink2.MAVLink_bad_data(bytearray(data), str(exc))]
            for msg in msgs:
                handled += self._handle(msg, recv_s)
        return handled

    def _reject(self, msg, reason: str) -> None:
        """Signing said no: count it, log once per burst of the same reason."""
        self.rejected_packets += 1
        self.rejected_by_reason[reason] = self.rejected_by_reason.get(reason, 0) + 1
        if self._rejecting != reason:
            log.warning("MAVLink input: refused %s from system %d (%s); counted, not logged "
                        "again until an accepted packet arrives", msg.get_type(),
                        msg.get_srcSystem(), reason)
            self._rejecting = reason

    def _signing_verdict(self, msg) -> str | None:
        """None if ``msg`` passes signing, else why not (signing off: always None).

        The MAVLink 2 rules for accepting signed packets: the signature must verify; a
        stream (link id, system, component) seen before must have a higher timestamp than
        its last; a stream not seen before (as every stream is after a restart) must not be
        more than a minute (``NEW_STREAM_MAX_AGE``) older than our own signing timestamp,
        which is the wall clock, the highest timestamp accepted so far, and (with
        ``signing_timestamp_file``) the highest one saved before a restart. Without that
        last rule a packet signed an hour ago, recorded by anyone on the link and replayed
        to a freshly started daemon, was taken as the autopilot's."""
        if self.signing_key is None:
            return None
        packet = bytes(msg.get_msgbuf())
        if not msg.get_header().incompat_flags & mavlink2.MAVLINK_IFLAG_SIGNED:
            return None if self.accept_unsigned else "unsigned"
        if not signature_valid(packet, self.signing_key):
            return "bad signature"
        stream = (packet[-13], msg.get_srcSystem(), msg.get_srcComponent())
        stamp = int.from_bytes(packet[-12:-6], "little")
        last = self._stream_timestamps.get(stream)
        if last is not None and stamp <= last:
            return "replayed signature timestamp"
        local = self._mav.signing.timestamp
        if last is None and stamp < local - NEW_STREAM_MAX_AGE:
            return "stale signature timestamp on a new stream"
        self._stream_timestamps[stream] = stamp
        self._mav.signing.timestamp = max(local, stamp)
        return None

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
        verdict = self._signing_verdict(msg)
        if verdict is not None:
            self._reject(msg, verdict)
            return 0
        self._rejecting = None
        if msg.get_srcSystem() != self.target_system:
            return 0
        if kind == "HEARTBEAT" and msg.get_srcComponent() != self.component_id:
            if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID:
                return 0  # a GCS or another companion, not the autopilot
            last = self.autopilot_heartbeat_s
            if self.origin_confirmed and last is not None and now_s - last > ORIGIN_REARM_S:
                # silent that long, it may have rebooted without an origin: send ours until
                # it reports one again (a set origin ignores ours: no harm if it did not)
                log.warning("autopilot heartbeat back after %.1f s: sending the origin again "
                            "until the autopilot reports it", now_s - last)
                self.origin_confirmed = False
                self.origins_sent = 0
                self.origin_rearms += 1
            self.autopilot_heartbeat_s = now_s
            self.autopilot_type = msg.autopilot
        elif kind == "ATTITUDE":
            self.attitude = LinkAttitude(now_s, msg.time_boot_ms, msg.roll, msg.pitch, msg.yaw,
                                         msg.rollspeed, msg.pitchspeed, msg.yawspeed)
            # its time on the capture clock: from its boot time when the clocks are
            # mapped, else when we read it
            t_s = self.clock_sync.to_capture_s(msg.time_boot_ms / 1000.0)
            self._attitude_queue.append(AttitudeSample(
                now_s if t_s is None else min(t_s, now_s), msg.roll, msg.pitch, msg.yaw,
                msg.rollspeed, msg.pitchspeed, msg.yawspeed))
        elif kind == "TIMESYNC":
            return self._handle_timesync(msg, now_s)
        elif kind == "SYSTEM_TIME":
            self._handle_system_time(msg, now_s)
        elif kind == "GPS_GLOBAL_ORIGIN":
            self.autopilot_origin = (msg.latitude, msg.longitude, msg.altitude)
            ours = (self.datum_lat_degE7, self.datum_lon_degE7, self.origin_alt_mm)
            # ArduPilot keeps whole centimetres of what we sent: mm within 10 are ours
            same = (ours[:2] == self.autopilot_origin[:2]
                    and abs(msg.altitude - self.origin_alt_mm) < 10)
            if not self.origin_confirmed and not same:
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

    def attitude_samples(self, up_to_s: float | None = None) -> list[AttitudeSample]:
        """The ATTITUDE messages read since the last call, as filter input.

        Each is an :class:`~vispos.records.AttitudeSample` on the capture clock:
        the autopilot's ``time_boot_ms`` mapped through :attr:`clock_sync` when an
        offset is known (never later than when it was read), else the time it was
        read (so its age is at least the link latency). Only samples with
        ``t_s <= up_to_s`` are returned (None: all); later ones stay queued.
        At most the last 1000 are kept between calls.
        """
        out = []
        while self._attitude_queue and (up_to_s is None
                                        or self._attitude_queue[0].t_s <= up_to_s):
            out.append(self._attitude_queue.popleft())
        return out

    def health(self) -> dict:
        """What a daemon reports about this link: counters, rate, latency (s), the
        delay parameter to set, clock sync and the transport's errors; JSON-ready."""
        advice = self.delay_report()
        sync = self.clock_sync
        return {
            "profile": self.profile,
            "sent": self.sent,
            "withheld_by_reason": dict(self.suppressed_by_reason),
            "rate_hz": self.achieved_rate_hz,
            "max_rate_hz": self.rate_hz,
            "latency_median_s": self.latency_median_s,
            "latency_p99_s": self.latency_p99_s,
            "delay_parameter": None if advice is None else {advice.parameter: advice.ms},
            "delay_advice": None if advice is None else {
                "parameter": advice.parameter, "ms": advice.ms, "basis": advice.basis,
                "samples": advice.samples, "settled": advice.settled},
            "heartbeats_sent": self.heartbeats_sent,
            "origin": {"confirmed": self.origin_confirmed, "sent": self.origins_sent,
                       "alt_mm_sent": self.origin_alt_mm, "rearms": self.origin_rearms,
                       "autopilot_reports": None if self.autopilot_origin is None
                       else list(self.autopilot_origin)},
            "origin_confirmed": self.origin_confirmed,
            "autopilot_heartbeat_s": self.autopilot_heartbeat_s,
            "clock_sync": {"enabled": self.timesync_enabled, "source": sync.source,
                           "offset_s": sync.offset_s, "rtt_s": sync.rtt_s, "jumps": sync.jumps,
                           "timesync_samples": sync.timesync_samples,
                           "requests_answered": self.timesync_requests_answered},
            "status_texts_sent": self.status_texts_sent,
            "signed": self.signing_key is not None,
            "bad_packets": self.bad_packets,
            "rejected_by_reason": dict(self.rejected_by_reason),
            "transport_errors": self.transport.errors,
            "transport_last_error": self.transport.last_error,
        }

    # -- status ------------------------------------------------------------------

    def _send_text(self, severity: int, text: str) -> None:
        self._refresh_signing()
        self._mav.statustext_send(severity, text.encode("ascii", "replace")[:50])
        self.status_texts_sent += 1

    def _offer_text(self, kind: str, severity: int, text: str, now_s: float) -> None:
        for item in self.texts.offer(kind, severity, text, now_s):
            self._send_text(item.severity, item.text)

    def _announce(self, est: NavEstimate) -> None:
        """STATUSTEXT when the status or the reset counter changes (rate-limited per kind)."""
        reset = (self._last_reset_counter is not None
                 and est.reset_counter != self._last_reset_counter)
        self._last_reset_counter = est.reset_counter
        if reset:
            self._offer_text("reset", mavlink2.MAV_SEVERITY_NOTICE,
                             f"vispos: re-initialised, reset_counter {est.reset_counter}",
                             est.t_s)
        elif est.status in STATUS_TEXT and est.status != self.last_status:
            severity, text = STATUS_TEXT[est.status]
            self._offer_text("status", severity, text, est.t_s)

    # -- estimates ---------------------------------------------------------

    @_locked
    def send_estimate(self, est: NavEstimate) -> bool:
        """Send ``est`` as the profile's messages; True if they were sent.

        Nothing is sent (False, counted under a reason) unless
        ``est.status == "ok"``, a fix was fused at ``est.t_s`` (``est.fused``; else
        ``prediction, no fix fused``) and every value is finite as float32: the
        autopilot must see the output stop, not a stale or invalid pose. Past
        ``rate_hz`` the estimate is withheld as ``rate limit`` (unless its
        ``reset_counter`` changed). An estimate not newer than the last one sent
        (``t_s``, and ``usec`` while the autopilot's clock has not jumped) is withheld as
        ``not newer than the last sent``, and with ``clock`` one stamped after now as
        ``stamped in the future``: the autopilot never gets a time twice or one to come.
        ``usec`` is ``round(link_time_s(t_s) * 1e6)`` (the capture time, on
        the autopilot's clock when mapped); ``reset_counter`` is sent modulo
        256. A status change is announced with STATUSTEXT first. The capture ->
        send latency (``clock`` now minus ``t_s``) is added to :attr:`latency`.
        """
        self._announce(est)
        self.last_status = est.status
        reason = _suppress_reason(est)
        if reason is None and self._last_sent_t_s is not None and est.t_s <= self._last_sent_t_s:
            reason = NOT_NEWER
        if (reason is None and self.clock is not None
                and est.t_s > self._now() + FUTURE_TOLERANCE_S):
            reason = "stamped in the future"
        if (reason is None and est.reset_counter == self._last_sent_reset
                and not self._send_due(est.t_s)):
            reason = "rate limit"  # a reset is never held back: the autopilot must see it
        usec = None
        if reason is None:
            usec = round(self.link_time_s(est.t_s) * 1e6)
            if usec < 0:
                reason = "time before the autopilot's clock starts"
            elif (self._last_sent_usec is not None and usec <= self._last_sent_usec
                  and self.clock_sync.jumps == self._last_sent_jumps):
                reason = NOT_NEWER  # the clock offset moved back by more than the frame gap
        if reason is not None:
            self.suppressed += 1
            self.suppressed_by_reason[reason] = self.suppressed_by_reason.get(reason, 0) + 1
            self.last_suppressed_reason = reason
            return False
        self._next_send_s = self._next_send_after(est.t_s)
        self._last_sent_reset = est.reset_counter
        self._last_sent_t_s = est.t_s
        self._last_sent_usec = usec
        self._last_sent_jumps = self.clock_sync.jumps
        self._refresh_signing()
        x, y, z = (float(v) for v in est.p_ned_m)
        roll, pitch, yaw = float(est.roll_rad), float(est.pitch_rad), float(est.yaw_rad)
        covariance = pose_covariance_upper_triangle(est.cov_pose)
        reset = est.reset_counter % 256
        if "VISION_POSITION_ESTIMATE" in self.messages:
            self._mav.vision_position_estimate_send(
                usec, x, y, z, roll, pitch, yaw, covariance=covariance, reset_counter=reset)
        cov_v = velocity_covariance(est)
        if "VISION_SPEED_ESTIMATE" in self.messages:
            vn, ve, vd = (float(v) for v in est.v_ned_mps)
            self._mav.vision_speed_estimate_send(
                usec, vn, ve, vd, reset_counter=reset,
                covariance=(UNKNOWN_COVARIANCE_9 if cov_v is None
                            else [float(c) for c in cov_v.ravel()]))
        if "ODOMETRY" in self.messages:
            c_body_from_ned = body_from_ned(roll, pitch, yaw)
            v_body = c_body_from_ned @ np.asarray(est.v_ned_mps, dtype=float)
            nan = float("nan")
            self._mav.odometry_send(
                usec, mavlink2.MAV_FRAME_LOCAL_FRD, mavlink2.MAV_FRAME_BODY_FRD, x, y, z,
                quaternion_wxyz_from_euler(roll, pitch, yaw),
                *(float(v) for v in v_body),
                nan, nan, nan,  # body rates: not estimated
                covariance,
                UNKNOWN_COVARIANCE_21 if cov_v is None
                else odometry_velocity_covariance(c_body_from_ned @ cov_v @ c_body_from_ned.T),
                reset_counter=reset, estimator_type=mavlink2.MAV_ESTIMATOR_TYPE_VISION,
                quality=0,  # unknown: the covariance says how good it is
            )
        self.sent += 1
        self._sent_times_s.append(est.t_s)
        self.latency.add(self._now() - est.t_s)
        return True



def _link_epoch(transport) -> int:
    """Changes when a stream transport (re)connects or reopens (TCP client, serial)."""
    return getattr(transport, "connects", 0) + getattr(transport, "opens", 0)


def _suppress_reason(est: NavEstimate) -> str | None:
    """Why ``est`` must not be sent, or None."""
    if est.status != "ok":
        return f"status {est.status}"
    if not est.fused:
        return PREDICTION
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
