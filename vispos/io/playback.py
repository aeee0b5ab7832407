"""The order and times in which files and recordings are played, and their schedule on the clock.

A recording played in a loop must not teleport the vessel: where its last frame is far
from its first (a 3 s drift from 6.2 m to 5.2 m, played again from the start, jumps
back 1 m), the filter rejects the jump, coasts and restarts, and the autopilot gets no
estimate for longer than its health limit (ArduPilot 0.3 s) at every restart. Played
``bounce`` (forward, then backward, then forward ...), the path is continuous: the
same images at new capture times, never a repeated one, and the velocity reverses at
each end as if the boat had stopped and gone back. ``restart`` plays it from the start
again, as a new stretch of time (the filter re-initialises, ``reset_counter`` + 1).

One *cycle* is what plays before the schedule repeats. With frames at relative times
``t_rel_s`` (s, first 0, sorted) and the last at ``T``:

* ``restart``: frames 0 .. N-1 at ``t_rel_s``; cycle ``T + period``.
* ``bounce``: frames 0 .. N-1 at ``t_rel_s``, then N-2 .. 1 at ``2 T - t_rel_s``
  (time mirrored about the last frame); cycle ``2 T``. Each end frame plays once per cycle,
  so no image is shown twice in a row. Fewer than 3 frames: as ``restart``.

The autopilot's attitude (``attitude.csv``) is mirrored the same way: a sample at
recording time ``tau`` plays at ``tau`` going forward and at ``2 T - tau`` going back, its
angular rates negated (the motion reversed).

On the capture clock (:class:`vispos.io.capture.PlaybackClock`): :class:`Schedule` (when
each frame of a file or recording is due, cycle after cycle, joined where the clock is)
and :class:`ScheduledAttitude` (a recording's ``attitude.csv`` on the same schedule).
"""

from __future__ import annotations

import math
import threading
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from vispos.errors import RecordingError

if TYPE_CHECKING:
    from vispos.daemon.config import SourceConfig
    from vispos.io.capture import PlaybackClock

LOOP_MODES = ("bounce", "restart")


def frame_cycle(t_rel_s: list[float], period_s: float,
                mode: str = "restart") -> tuple[list[int], list[float], float]:
    """(frame order, their times in the cycle (s), cycle duration (s)) for frames at
    ``t_rel_s`` (s, sorted, first 0) with the nominal frame period ``period_s`` (s, > 0)."""
    if mode not in LOOP_MODES:
        raise ValueError(f"loop mode {mode!r}: one of {', '.join(LOOP_MODES)}")
    if not period_s > 0:
        raise ValueError(f"frame period {period_s} s must be > 0")
    n = len(t_rel_s)
    order = list(range(n))
    times = list(t_rel_s)
    last = t_rel_s[-1] if n else 0.0
    if mode == "restart" or n < 3 or not last > 0:
        return order, times, last + period_s
    back = list(range(n - 2, 0, -1))
    return order + back, times + [2.0 * last - t_rel_s[k] for k in back], 2.0 * last


def attitude_cycle(samples: list, t0_s: float, turn_s: float | None) -> list[tuple[float, object]]:
    """``samples`` (:class:`~vispos.records.AttitudeSample`, recording clock) as
    (time in the cycle (s), sample) in play order. ``t0_s``: the recording's first frame
    time (s); ``turn_s``: the last frame's time relative to it for ``bounce`` (None:
    ``restart``, every sample once at its own relative time)."""
    if turn_s is None:
        return [(a.t_s - t0_s, a) for a in samples]
    eps = 1e-6  # s: a sample at the turn (or the start) plays once, whatever the rounding
    fwd = [(a.t_s - t0_s, a) for a in samples if a.t_s - t0_s < turn_s - eps]
    back = [(2.0 * turn_s - (a.t_s - t0_s),
             replace(a, rollspeed_radps=-a.rollspeed_radps, pitchspeed_radps=-a.pitchspeed_radps,
                     yawspeed_radps=-a.yawspeed_radps))
            for a in reversed(samples) if eps < a.t_s - t0_s < turn_s + eps]
    return fwd + back


def played_cycles(frames: list, attitude: list, mode: str, cycles: int):
    """A recording as ``vispos daemon --recording --loop MODE`` plays it, without the wall
    clock: ``frames`` [(StereoFrame, [Fix])] in recording order (fixes already made) and
    ``attitude`` samples, played ``cycles`` cycles in this module's order and times from
    the first frame's time. Returns the re-stamped [(frame, fixes)] (frame indices
    counting on like a camera's), the re-stamped attitude samples, and the capture times
    (s) where a cycle begins again. For the gap bench (bench/gaps.py) and its tests."""
    t0 = frames[0][0].t_s
    t_rel = [f.t_s - t0 for f, _ in frames]
    period = float(np.median(np.diff(t_rel))) if len(t_rel) > 1 else 0.1
    order, t_cycle, duration = frame_cycle(t_rel, period, mode)
    turn = t_rel[-1] if len(order) > len(t_rel) else None
    att_cycle = attitude_cycle(attitude, t0, turn)
    out, att, restarts = [], [], []
    for n in range(cycles):
        base = t0 + n * duration
        if n:
            restarts.append(base)
        for j, (k, tc) in enumerate(zip(order, t_cycle, strict=True)):
            frame, fixes = frames[k]
            dt = base + tc - frame.t_s
            index = n * len(order) + j + 1
            f2 = replace(frame, index=index, t_left_s=frame.t_left_s + dt,
                         t_right_s=None if frame.t_right_s is None else frame.t_right_s + dt)
            out.append((f2, [replace(x, t_s=x.t_s + dt, frame_index=index, extra=dict(x.extra))
                             for x in fixes]))
        att += [replace(a, t_s=base + tc) for tc, a in att_cycle]
    return out, att, restarts


class Schedule:
    """Real-time playback of frames at relative times ``t_rel_s`` (sorted), looping every
    cycle (``mode``, :func:`vispos.io.playback.frame_cycle`: ``restart`` or ``bounce``),
    joined at the clock's current position. ``k`` is the position in the cycle,
    ``order[k]`` the frame played there."""

    def __init__(self, t_rel_s: list[float], clock: PlaybackClock, mode: str = "restart"):
        gaps = np.diff(t_rel_s) if len(t_rel_s) > 1 else np.array([0.1])
        self.period_s = float(np.median(gaps)) if len(gaps) else 0.1
        if not self.period_s > 0:
            self.period_s = 0.1
        self.order, self.t_rel_s, self.duration_s = frame_cycle(list(t_rel_s), self.period_s,
                                                                mode)
        self.turn_s = t_rel_s[-1] if len(self.order) > len(t_rel_s) else None
        self.clock = clock
        self.pass_n = 0
        self.k = 0

    def join(self) -> None:
        """Position at the first frame not yet due."""
        rel = self.clock.now() - self.clock.epoch_s
        self.pass_n = max(0, math.floor(rel / self.duration_s))
        within = rel - self.pass_n * self.duration_s
        # a frame due exactly now was read before the reopen (its due time passed): the next
        self.k = int(np.searchsorted(self.t_rel_s, within, side="right")) if rel > 0 else 0
        if self.k >= len(self.t_rel_s):
            self.pass_n += 1
            self.k = 0

    def due_s(self, k: int | None = None) -> float:
        k = self.k if k is None else k
        return self.clock.epoch_s + self.pass_n * self.duration_s + self.t_rel_s[k]

    def counter(self) -> int:
        """Frame k's number since the epoch (1, 2, ...): what the frame counter of a camera
        that kept running would read, across loops, late reads and reopens alike."""
        return self.pass_n * len(self.t_rel_s) + self.k + 1

    def wait_and_skip(self, stop: threading.Event) -> int:
        """Sleep until frame k is due; return how many frames to skip because the
        reader is more than one period late (the newest due frame is read)."""
        delay = self.due_s() - self.clock.now()
        if delay > 0:
            stop.wait(delay)
            return 0
        skip = 0
        while (self.k + skip + 1 < len(self.t_rel_s)
               and self.due_s(self.k + skip + 1) <= self.clock.now()):
            skip += 1
        return skip


class ScheduledAttitude:
    """A recording's ``attitude.csv`` played on the same schedule as its frames
    (what the autopilot would have sent alongside them), looping with them.

    :meth:`until` returns the samples due up to a capture time, each once, in
    time order, with ``t_s`` mapped onto the capture clock.
    """

    def __init__(self, samples: list, t0_s: float, duration_s: float, clock: PlaybackClock,
                 loop: bool, turn_s: float | None = None):
        # (time in the cycle, sample) in play order; ``turn_s``: played bounce, mirrored
        # about the last frame at turn_s (s after t0_s), vispos.io.playback.attitude_cycle
        self.cycle = attitude_cycle(samples, t0_s, turn_s if loop else None)
        self.samples = [a for _, a in self.cycle]
        self.t0_s = t0_s
        self.duration_s = duration_s
        self.clock = clock
        self.loop = loop
        self._pass = 0
        self._k: int | None = None

    def _mapped(self, k: int, n: int) -> float:
        return self.clock.epoch_s + n * self.duration_s + self.cycle[k][0]

    def until(self, t_s: float, history_s: float = 0.5) -> list:
        from dataclasses import replace

        out: list = []
        if not self.samples:
            return out
        if self._k is None:  # join: nothing older than history_s before the first frame
            self._pass = max(0, math.floor((t_s - history_s - self.clock.epoch_s)
                                           / self.duration_s))
            self._k = 0
            while (self._k < len(self.samples)
                   and self._mapped(self._k, self._pass) < t_s - history_s):
                self._k += 1
        while True:
            if self._k >= len(self.samples):
                if not self.loop:
                    return out
                self._pass += 1
                self._k = 0
            t = self._mapped(self._k, self._pass)
            if t > t_s:
                return out
            out.append(replace(self.samples[self._k], t_s=t))
            self._k += 1


def recording_attitude(cfg: SourceConfig, clock: PlaybackClock) -> ScheduledAttitude | None:
    """The attitude stream of a ``recording`` source, or None (no attitude.csv, unreadable)."""
    from vispos.io.sources import RecordingSource

    try:
        rec = RecordingSource(str(cfg.location))
        samples = rec.attitude()
    except RecordingError:
        return None
    times = []
    for row in rec.rows:
        try:
            times.append(float(row["t_left_s"]))
        except (TypeError, ValueError):
            continue
    times = sorted(t for t in times if math.isfinite(t))
    if not samples or not times:
        return None
    sched = Schedule([t - times[0] for t in times], clock,
                      cfg.loop_mode if cfg.loop else "restart")
    return ScheduledAttitude(samples, times[0], sched.duration_s, clock, cfg.loop, sched.turn_s)
