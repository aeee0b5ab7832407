"""What the autopilot sends the MAVLink bridge, message by message, and what it becomes.

One side of :class:`vispos.bridges.mavlink.MavlinkBridge` (a mixin like
:class:`~vispos.bridges.mavlink_time.LinkTime`: it shares the bridge's state, and runs under
its lock from :meth:`~vispos.bridges.mavlink.MavlinkBridge.poll`, which reads the transport
and parses the bytes). In: one decoded MAVLink message and the capture-clock time it was
read. Out: the signing verdict (refused packets counted by reason, logged once per burst);
HEARTBEAT -> ``autopilot_heartbeat_s`` and the origin re-armed after :data:`ORIGIN_REARM_S`
of silence; ATTITUDE -> :class:`LinkAttitude` and an :class:`~vispos.records.AttitudeSample`
queued for the filter (:meth:`LinkInput.attitude_samples`); GPS_GLOBAL_ORIGIN -> the origin
confirmed; TIMESYNC and SYSTEM_TIME handed to the time side (mavlink_time.py).

What a newcomer may touch: a new message the bridge should read is a branch of
:meth:`LinkInput._handle` and, if the filter takes it, a record of vispos/records.py.
The signing rules follow the MAVLink 2 specification; the keys and timestamps are signing.py's.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

from pymavlink.dialects.v20 import common as mavlink2

from vispos.records import AttitudeSample

from .signing import NEW_STREAM_MAX_AGE, signature_valid

# the bridge's logger (as signing.py's): its warnings are the link's, whichever module says them
log = logging.getLogger("vispos.bridges.mavlink")

# The autopilot silent this long (no HEARTBEAT): it may have rebooted without an origin.
ORIGIN_REARM_S = 5.0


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


class LinkInput:
    """The input-handling methods of MavlinkBridge (see the module docstring)."""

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
