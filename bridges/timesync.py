"""Map the capture clock to the autopilot's clock, and measure send latency.

Pure bookkeeping, no I/O: :class:`vispos.bridges.mavlink.MavlinkBridge` feeds
it what it sends and reads.

Clock offset (``offset_s`` = autopilot clock minus capture clock, seconds):

* TIMESYNC round trips (preferred). We send ``ts1`` = our time (ns) with
  ``tc1 = 0``; the autopilot answers ``tc1`` = its time (ns) and our ``ts1``
  back. With ``t_recv`` our time when the answer is read, the round trip is
  ``rtt = t_recv - ts1`` and, assuming a symmetric link,
  ``offset = tc1 - (ts1 + t_recv) / 2`` (error at most ``rtt / 2``). A window
  of the last samples is kept; the estimate is the median offset of its
  fastest third (slow round trips, delayed in a buffer, are the asymmetric
  ones). Answers older than ``max_rtt_s`` are discarded. A jump (the autopilot
  rebooted) is accepted after ``jump_confirmations`` consistent samples.
* SYSTEM_TIME ``time_boot_ms`` (fallback while no TIMESYNC answer has come):
  the autopilot's time when it sent, read at our ``t_recv`` >= its send time,
  so ``time_boot_ms / 1000 - t_recv`` is a lower bound of the offset; the
  largest over a window is used (error: the fastest delivery's latency,
  plus up to 1 ms of truncation).
* Neither: offset unknown, callers keep the capture clock.

Delay advice (:func:`delay_advice`): what to set the autopilot's delay parameter to, from
the capture -> send latencies of the estimates sent (:class:`LatencyStats`).
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)


class ClockSync:
    """Estimate of autopilot clock minus capture clock (see module docstring).

    ``window``: samples kept per method. ``max_rtt_s``: TIMESYNC answers with a
    longer round trip are ignored. ``jump_s``: a fast sample further than this
    from the estimate is a clock jump candidate.
    """

    def __init__(self, window: int = 16, max_rtt_s: float = 0.5, jump_s: float = 0.1,
                 jump_confirmations: int = 3) -> None:
        self.window = window
        self.max_rtt_s = max_rtt_s
        self.jump_s = jump_s
        self.jump_confirmations = jump_confirmations
        self._timesync: deque[tuple[float, float]] = deque(maxlen=window)  # (rtt, offset)
        self._system_time: deque[float] = deque(maxlen=window)  # offset lower bounds
        self._jump_candidates: list[float] = []
        self.timesync_samples = 0
        self.timesync_rejected = 0
        self.jumps = 0

    # -- samples -----------------------------------------------------------------

    def add_timesync(self, ts1_s: float, tc1_s: float, recv_s: float) -> bool:
        """One TIMESYNC answer: our send time ``ts1_s``, the autopilot's time
        ``tc1_s``, our receive time ``recv_s`` (seconds). True if used."""
        rtt = recv_s - ts1_s
        if not (math.isfinite(rtt) and math.isfinite(tc1_s)) or not 0.0 <= rtt <= self.max_rtt_s:
            self.timesync_rejected += 1
            return False
        offset = tc1_s - 0.5 * (ts1_s + recv_s)
        current = self._timesync_estimate()
        if current is not None and abs(offset - current) > self.jump_s:
            self._jump_candidates.append(offset)
            recent = self._jump_candidates[-self.jump_confirmations:]
            if (len(recent) == self.jump_confirmations
                    and max(recent) - min(recent) <= self.jump_s):
                log.warning("autopilot clock jumped by %.3f s (rebooted?): clock sync restarted",
                            offset - current)
                self.jumps += 1
                self._timesync.clear()
                self._system_time.clear()
                self._jump_candidates.clear()
                self._timesync.append((rtt, offset))
                self.timesync_samples += 1
                return True
            self.timesync_rejected += 1
            return False
        self._jump_candidates.clear()
        self._timesync.append((rtt, offset))
        self.timesync_samples += 1
        return True

    def add_system_time(self, time_boot_ms: int, recv_s: float) -> None:
        """One SYSTEM_TIME: the autopilot's boot time (ms) read at our ``recv_s``."""
        bound = time_boot_ms / 1000.0 - recv_s
        if self._system_time and bound < max(self._system_time) - 10.0:
            self._system_time.clear()  # went back by far more than any delay: a reboot
        self._system_time.append(bound)

    # -- the estimate --------------------------------------------------------------

    def _timesync_estimate(self) -> float | None:
        if not self._timesync:
            return None
        ordered = sorted(self._timesync)  # by round trip
        fastest = ordered[: max(1, len(ordered) // 3)]
        return float(np.median([offset for _, offset in fastest]))

    @property
    def source(self) -> str:
        """Where :attr:`offset_s` comes from: ``timesync``, ``system_time`` or ``none``."""
        if self._timesync:
            return "timesync"
        if self._system_time:
            return "system_time"
        return "none"

    @property
    def offset_s(self) -> float | None:
        """Autopilot clock minus capture clock (s), or None when unknown."""
        estimate = self._timesync_estimate()
        if estimate is not None:
            return estimate
        if self._system_time:
            return max(self._system_time)
        return None

    @property
    def rtt_s(self) -> float | None:
        """Fastest TIMESYNC round trip in the window (s), or None."""
        return min(rtt for rtt, _ in self._timesync) if self._timesync else None

    def to_autopilot_s(self, capture_s: float) -> float:
        """Capture-clock seconds -> autopilot-clock seconds (unchanged if unknown)."""
        offset = self.offset_s
        return capture_s if offset is None else capture_s + offset

    def to_capture_s(self, autopilot_s: float) -> float | None:
        """Autopilot-clock seconds -> capture-clock seconds, or None if unknown."""
        offset = self.offset_s
        return None if offset is None else autopilot_s - offset


# ArduPilot re-times vision messages by the least (arrival - usec) of each block of messages
# (AP_RTC/JitterCorrection.cpp); the advice mirrors that over blocks of this many sends.
ADVICE_BLOCK = 100
# The advice is "settled" (told to the operator) after this many sends.
ADVICE_SETTLED_SAMPLES = 300  # three blocks: their median
# PX4 has synchronised with us once it asked this many TIMESYNC questions.
PX4_SYNCED_REQUESTS = 5


class LatencyStats:
    """Capture -> send latency samples (seconds), the last ``keep`` of them."""

    def __init__(self, keep: int = 2000) -> None:
        self._samples: deque[float] = deque(maxlen=keep)
        self.count = 0

    def add(self, latency_s: float) -> None:
        if math.isfinite(latency_s):
            self._samples.append(latency_s)
            self.count += 1

    def quantile_s(self, q: float) -> float | None:
        """The ``q`` quantile (0..1) of the kept samples (s), or None without samples."""
        if not self._samples:
            return None
        return float(np.quantile(np.fromiter(self._samples, float), q))

    @property
    def median_s(self) -> float | None:
        return self.quantile_s(0.5)

    @property
    def p99_s(self) -> float | None:
        return self.quantile_s(0.99)

    @property
    def kept(self) -> int:
        """How many samples the window holds now."""
        return len(self._samples)

    @property
    def min_s(self) -> float | None:
        return min(self._samples) if self._samples else None

    def block_minimum_median_s(self, block: int = ADVICE_BLOCK) -> float | None:
        """The median, over the kept samples cut into blocks of ``block`` (newest last,
        an incomplete oldest block left out), of each block's least latency (s); with
        fewer than ``block`` samples, their least. None without samples.

        One sample far below the rest (a frame stamped late by its driver) moves the plain
        minimum for good; here it moves one block of many."""
        a = np.fromiter(self._samples, float)
        if a.size == 0:
            return None
        if a.size < block:
            return float(a.min())
        full = a[a.size % block:].reshape(-1, block)
        return float(np.median(full.min(axis=1)))


@dataclass(frozen=True, slots=True)
class DelayAdvice:
    """What to set the autopilot's delay parameter to.

    ``parameter``: ``VISO_DELAY_MS`` (ArduPilot) or ``EKF2_EV_DELAY`` (PX4); ``ms``: its
    value (integer milliseconds); ``basis``: how it was found, for people; ``samples``:
    latencies it rests on; ``settled``: enough of them (:data:`ADVICE_SETTLED_SAMPLES`) to
    tell the operator."""

    parameter: str
    ms: int
    basis: str
    samples: int
    settled: bool


def delay_advice(latency: LatencyStats, profile: str, timesync_requests_answered: int,
                 settled_samples: int = ADVICE_SETTLED_SAMPLES) -> DelayAdvice | None:
    """The delay parameter for ``profile`` (``ardupilot`` or ``px4``), or None before any send.

    * ArduPilot (``VISO_DELAY_MS``) re-times every vision message by its jitter correction:
      ``usec`` plus the least (arrival - usec) of the last block of messages, so a message
      is placed at its capture time plus the *least* latency, whatever its own latency and
      whatever our clock offset. The delay left to compensate is that least latency: the
      median over blocks of :data:`ADVICE_BLOCK` sends of each block's minimum
      (:meth:`LatencyStats.block_minimum_median_s`), robust where the plain minimum swung
      with single fast frames.
    * PX4 (``EKF2_EV_DELAY``) takes ``usec`` as the capture time once *it* has synchronised
      with us by TIMESYNC (it asks, we answer): then 0. Until then it stamps messages on
      arrival, and the delay is the median latency.
    """
    if latency.count == 0:
        return None
    n = latency.kept
    settled = latency.count >= settled_samples
    if profile == "px4":
        if timesync_requests_answered >= PX4_SYNCED_REQUESTS:
            return DelayAdvice("EKF2_EV_DELAY", 0, "PX4 synchronised by TIMESYNC: usec is "
                               "the capture time", n, settled)
        return DelayAdvice("EKF2_EV_DELAY", max(0, round(latency.median_s * 1000.0)),
                           "median capture -> send latency (PX4 not synchronised: it stamps "
                           "on arrival)", n, settled)
    seconds = latency.block_minimum_median_s()
    return DelayAdvice("VISO_DELAY_MS", max(0, round(seconds * 1000.0)),
                       f"median of the least capture -> send latency per {ADVICE_BLOCK} sends "
                       f"(what ArduPilot's jitter correction leaves)", n, settled)


class ReplayClock:
    """A capture clock for frames that are replayed or simulated, not live.

    Their capture times are not "now" on any clock this process can read, so
    "now" is the capture time of the frame being processed plus the wall time
    since the pipeline took it (:meth:`frames` marks each frame as it is handed
    over). Capture -> send latency measured on it is then the processing
    time from frame delivery to send, what a live run adds to the camera's
    own delay.
    """

    def __init__(self, wall: Callable[[], float] = time.perf_counter) -> None:
        self._wall = wall
        self._capture_s = 0.0
        self._wall_at_mark = wall()

    def mark(self, capture_s: float) -> None:
        """A frame captured at ``capture_s`` (s) is being handed over now."""
        self._capture_s = capture_s
        self._wall_at_mark = self._wall()

    def frames(self, frames: Iterable) -> Iterator:
        """Yield ``frames`` unchanged, marking each one's ``t_s`` as it is taken."""
        for frame in frames:
            self.mark(frame.t_s)
            yield frame

    def __call__(self) -> float:
        return self._capture_s + (self._wall() - self._wall_at_mark)
