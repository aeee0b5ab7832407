"""NavEstimate -> MAVLink 2 for an autopilot's external-navigation input.

One MavlinkBridge owns the link's whole conversation, which shares its state and lock:
here the bridge itself (its construction, the transport and the parser, HEARTBEAT and the
origin, STATUSTEXT, health) and the encoding of each estimate as the profile's messages
(:meth:`MavlinkBridge.send_estimate`). Its other sides are modules of their own:
what the autopilot sends and what it becomes (mavlink_input.py, a mixin), time on the link
(mavlink_time.py, a mixin; the bookkeeping in timesync.py), the profiles, status tables and
withheld reasons (mavlink_profiles.py), each field's value (mavlink_fields.py), signing keys
and timestamps (signing.py), STATUSTEXT rate limits (statustext.py), the byte transports
(transports/) and the key command (mavlink_key.py).

What ArduPilot EKF3 (``VISO_TYPE=1``) and PX4 EKF2 consume: HEARTBEAT at 1 Hz,
SET_GPS_GLOBAL_ORIGIN (there is no GPS to give the EKF an origin; resent every
second until the autopilot reports GPS_GLOBAL_ORIGIN, and again after the autopilot
was silent for :data:`~vispos.bridges.mavlink_input.ORIGIN_REARM_S`, a reboot), STATUSTEXT on state changes (rate-limited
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
(:data:`~vispos.bridges.mavlink_profiles.PROFILE_RATE_HZ`); the rest are withheld as ``rate limit``. Time only goes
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
from .mavlink_input import LinkAttitude, LinkInput  # noqa: E402
from .mavlink_profiles import (  # noqa: E402
    DELAY_PARAMETER,
    FUTURE_TOLERANCE_S,
    NOT_NEWER,
    PROFILE_MIN_RATE_HZ,
    PROFILE_RATE_HZ,
    PROFILES,
    STATUS_TEXT,
    SYSTEM_STATUS_FOR,
    _suppress_reason,
)
from .mavlink_time import LinkTime, due, next_due  # noqa: E402
from .signing import (  # noqa: E402
    SIGNING_KEY_BYTES,
    SIGNING_TIMESTAMP_SAVE_S,
    read_signing_timestamp,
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
# |origin altitude| below this is sent as this (mm): ArduPilot's whole centimetre must not be 0.
ORIGIN_MIN_ABS_ALT_MM = 10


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


class MavlinkBridge(LinkInput, LinkTime):
    """Sends heartbeats, the EKF origin and vision position estimates.

    ``datum_*`` is the dock frame's origin: WGS84 degrees and metres above
    MSL (what SET_GPS_GLOBAL_ORIGIN carries, as degE7 and mm).
    ``component_id`` defaults to MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY (197);
    ``target_system`` is the autopilot's system id. The caller drives time: ``now_s`` and
    ``NavEstimate.t_s`` are capture-clock seconds, so output is deterministic.

    ``profile`` (:data:`~vispos.bridges.mavlink_profiles.PROFILES`) picks the messages sent per estimate.
    ``origin_send_count``: give up on the origin after this many sends (None:
    resend until the autopilot reports GPS_GLOBAL_ORIGIN).
    ``rate_hz``: at most this many estimates per second of capture time
    (None: the profile's :data:`~vispos.bridges.mavlink_profiles.PROFILE_RATE_HZ`).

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
    (:class:`~vispos.bridges.mavlink_input.LinkAttitude`), ``autopilot_origin`` (lat degE7, lon degE7, alt mm),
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

    @_locked
    def tell(self, kind: str, warning: bool, text: str, now_s: float) -> None:
        """STATUSTEXT ``text`` (at most 50 characters) as the new state of ``kind``: a state
        of the caller's (the daemon's vision overload, ``kind`` "vision"), rate-limited per
        kind like the bridge's own (:class:`~vispos.bridges.statustext.TextLimiter`);
        severity WARNING if ``warning``, else NOTICE. ``now_s``: capture-clock time (s)."""
        self._offer_text(kind, mavlink2.MAV_SEVERITY_WARNING if warning
                         else mavlink2.MAV_SEVERITY_NOTICE, text, now_s)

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
