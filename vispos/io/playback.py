"""The order and times in which a looping recording is played (pure functions, no clock).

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
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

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
