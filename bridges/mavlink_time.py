"""Time on the MAVLink link: the capture clock, TIMESYNC, latency and the delay advice.

One side of :class:`vispos.bridges.mavlink.MavlinkBridge` (a mixin: it shares the bridge's
state and lock): what time ``usec`` carries (:meth:`LinkTime.link_time_s`), the TIMESYNC
conversation both ways (we ask once a second and time the answers; the autopilot's
questions are answered as they are read), SYSTEM_TIME as the fallback, the send cadence of
the rate limit, and the latency statistics with the delay to configure on the autopilot
(:func:`vispos.bridges.timesync.delay_advice`), told once as STATUSTEXT. The bookkeeping
itself is pure and lives in :mod:`vispos.bridges.timesync`.
"""

from __future__ import annotations

import time

from pymavlink.dialects.v20 import common as mavlink2

from .timesync import DelayAdvice, delay_advice

TIMESYNC_PERIOD_S = 1.0


class LinkTime:
    """The time-keeping methods of MavlinkBridge (see the module docstring)."""

    def _now(self) -> float:
        """Capture-clock now (s): ``clock()``, else the last tick's ``now_s``."""
        if self.clock is not None:
            return float(self.clock())
        return 0.0 if self._tick_now_s is None else self._tick_now_s

    def link_time_s(self, capture_s: float) -> float:
        """What a capture-clock time is sent as: the autopilot's clock once the
        offset is known and ``timesync`` is on, else unchanged (seconds)."""
        if not self.timesync_enabled:
            return capture_s
        return self.clock_sync.to_autopilot_s(capture_s)

    def _request_timesync(self, now_s: float) -> None:
        """A TIMESYNC request (``ts1`` = our time, ns) once per second with ``timesync`` on,
        then a short wait for a fast answer (:meth:`_await_timesync`)."""
        if not (self.timesync_enabled and due(now_s, self._next_timesync_s, TIMESYNC_PERIOD_S)):
            return
        sent_s = self._now()
        ts1 = round(sent_s * 1e9)
        if len(self._timesync_pending) >= 8:  # unanswered: forget the oldest
            self._timesync_pending.pop(next(iter(self._timesync_pending)))
        self._timesync_pending[ts1] = sent_s
        self._mav.timesync_send(0, ts1)
        self.timesync_requests_sent += 1
        self._next_timesync_s = next_due(now_s, self._next_timesync_s, TIMESYNC_PERIOD_S)
        self._await_timesync(ts1, now_s)

    def _await_timesync(self, ts1: int, now_s: float) -> None:
        """Read for at most ``timesync_wait_s`` (wall time) for the answer to ``ts1``.

        The answer's receive time is when it is *read*: read at the next tick, a
        frame later, its round trip is a frame period and the offset is off by
        up to half of it. A short bounded wait once per second catches fast
        answers (a local link answers in well under a millisecond); slow ones
        are read later and left out by the fastest-third filter.
        """
        if self.clock is None or self.timesync_wait_s <= 0.0:
            return  # test/replay time does not move while we wait
        deadline = time.monotonic() + self.timesync_wait_s
        while ts1 in self._timesync_pending and time.monotonic() < deadline:
            if not self.poll(now_s, max_reads=8):
                time.sleep(0.0002)

    def receive(self, timeout_s: float = 0.05) -> int:
        """Wait up to ``timeout_s`` (wall time) for input, then handle it (:meth:`poll` at
        ``clock`` now); returns the messages handled. For a thread that only reads the
        link: a TIMESYNC request is answered within the time it takes to parse it. Needs
        ``clock``."""
        if self.clock is None:
            raise ValueError("MavlinkBridge.receive needs a clock (the capture clock's now)")
        wait = getattr(self.transport, "wait_readable", None)
        if wait is not None:
            wait(timeout_s)
        else:
            time.sleep(min(timeout_s, 0.001))
        return self.poll(self._now())

    def _handle_timesync(self, msg, now_s: float) -> int:
        """A TIMESYNC read at ``now_s``: answer a request at once, or time our own request's
        answer; returns the messages handled (0: an answer to someone else)."""
        if msg.tc1 == 0:  # the autopilot asks for our time: answer on the usec clock
            # (tc1 = 0 would read as a request: never send it as an answer)
            tc1 = max(1, round(self.link_time_s(self._now()) * 1e9))
            self._mav.timesync_send(tc1, msg.ts1)
            self.timesync_requests_answered += 1
        else:
            sent_s = self._timesync_pending.pop(msg.ts1, None)
            if sent_s is None:
                return 0  # an answer to someone else (a GCS on the same link)
            self.clock_sync.add_timesync(sent_s, msg.tc1 / 1e9, now_s)
        return 1

    def _handle_system_time(self, msg, now_s: float) -> None:
        self.system_times_read += 1
        if msg.time_boot_ms > 0:
            self.clock_sync.add_system_time(msg.time_boot_ms, now_s)

    def _send_due(self, t_s: float) -> bool:
        """Rate limit: a send slot every 1/rate_hz s of capture time. A frame up to a
        quarter period early takes its slot (camera jitter must not drop frames at
        rate_hz); the clock going back (replay restart) opens one."""
        period = 1.0 / self.rate_hz
        next_s = self._next_send_s
        return next_s is None or t_s >= next_s - 0.25 * period or t_s < next_s - 2.0 * period

    def _next_send_after(self, t_s: float) -> float:
        period = 1.0 / self.rate_hz
        next_s = self._next_send_s
        if next_s is None or t_s - next_s >= period or t_s < next_s - 2.0 * period:
            return t_s + period  # first send, after a gap, or after a clock jump
        return next_s + period  # keep the cadence: the long-run rate stays <= rate_hz

    @property
    def latency_median_s(self) -> float | None:
        """Median capture -> send latency of the sent estimates (s), or None."""
        return self.latency.median_s

    @property
    def latency_p99_s(self) -> float | None:
        """99th percentile capture -> send latency (s), or None."""
        return self.latency.p99_s

    def delay_advice(self) -> tuple[str, int] | None:
        """(parameter, milliseconds) to set on the autopilot, or None before any send;
        how it is found: :func:`~vispos.bridges.timesync.delay_advice`."""
        advice = self.delay_report()
        return None if advice is None else (advice.parameter, advice.ms)

    def delay_report(self) -> DelayAdvice | None:
        """The delay advice with its basis and whether it is settled, or None."""
        return delay_advice(self.latency, self.profile, self.timesync_requests_answered,
                            self.delay_advice_samples)

    @property
    def achieved_rate_hz(self) -> float | None:
        """Estimates sent per second of capture time over the last 100 sends, or None."""
        if len(self._sent_times_s) < 2:
            return None
        span = self._sent_times_s[-1] - self._sent_times_s[0]
        return (len(self._sent_times_s) - 1) / span if span > 0 else None

    def _tell_link_state(self, now_s: float) -> None:
        """The delay advice once it is settled (once), and clock sync changes."""
        advice = self.delay_report()
        if self.delay_told is None and advice is not None and advice.settled:
            self.delay_told = advice
            self._offer_text("delay", mavlink2.MAV_SEVERITY_INFO,
                             f"vispos: set {advice.parameter} to {advice.ms} ms", now_s)
        if self.timesync_enabled:
            source = self.clock_sync.source
            text = {"timesync": "vispos: clock synced by TIMESYNC",
                    "system_time": "vispos: clock from SYSTEM_TIME only (coarse)",
                    "none": "vispos: no clock sync, usec on our clock"}[source]
            if self.clock_sync.jumps:
                text += f", {self.clock_sync.jumps} jump(s)"
            severity = (mavlink2.MAV_SEVERITY_INFO if source == "timesync"
                        else mavlink2.MAV_SEVERITY_NOTICE)
            if source != "none" or self.texts_told_clock:
                self._offer_text("clock", severity, text, now_s)
                self.texts_told_clock = True


def due(now_s: float, next_s: float | None, period_s: float) -> bool:
    """First call, time reached, or the clock went back past the last send (replay restart)."""
    return next_s is None or now_s >= next_s or now_s < next_s - period_s


def next_due(now_s: float, next_s: float | None, period_s: float) -> float:
    """Keep a fixed cadence (no drift with jittery ticks), without bursting to catch up."""
    if next_s is None or not 0.0 <= now_s - next_s < period_s:
        return now_s + period_s
    return next_s + period_s
