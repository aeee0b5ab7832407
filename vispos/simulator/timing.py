"""The frame stream of a scenario: which frames arrive, in which order, with which timestamps.

Nominal frame ``i`` is captured at ``t0_s + i / fps`` (left) and, on a stereo rig,
``stereo.right_time_offset_s`` later (right). The scenario's ``faults.timing``
events change that (see :class:`~vispos.simulator.scenario.TimingEvent`):
dropped frames and stalls, a missing right image, a skewed right capture,
duplicated, swapped (non-monotonic) and mis-stamped (jumping) frames.

Each delivered frame is a :class:`FrameSpec`: the true capture times (what the
images show) and the timestamps the recording carries. They differ only for a
``stamp_jump``; a skewed right image is stamped with its true capture time, as
docs/formats.md requires of ``frames.csv``.
"""

from __future__ import annotations

from dataclasses import dataclass

from vispos.simulator.scenario import Scenario


@dataclass(frozen=True, slots=True)
class FrameSpec:
    """One delivered frame (times in seconds on the capture clock)."""

    index: int                    # frame index (image file names, frames.csv ``index``)
    t_left_true_s: float          # when the left image was really captured
    t_right_true_s: float | None  # when the right image was really captured (None: no right image)
    t_left_s: float               # the timestamps frames.csv carries
    t_right_s: float | None
    faults: tuple[str, ...] = ()  # timing faults applied to this frame (event kinds)


def frame_schedule(scenario: Scenario, stereo: bool = True) -> list[FrameSpec]:
    """The delivered frames, in delivery order."""
    events = scenario.faults.timing
    seen = [0] * len(events)
    base = scenario.stereo.right_time_offset_s
    out: list[FrameSpec] = []
    swaps: list[int] = []
    dups: list[int] = []
    for i in range(scenario.n_frames):
        t_rel = i / scenario.fps
        t_l = scenario.frame_time_s(i)
        dropped = False
        right = stereo
        skew = base
        stamped_skew = True
        jump = 0.0
        tags: list[str] = []
        dup = swap = False
        for k, ev in enumerate(events):
            if not ev.active(t_rel):
                continue
            seen[k] += 1
            if (seen[k] - 1) % ev.every:
                continue
            tags.append(ev.kind)
            if ev.kind == "drop":
                dropped = True
            elif ev.kind == "drop_right":
                right = False
            elif ev.kind == "skew":
                skew = ev.offset_s
            elif ev.kind == "skew_unstamped":
                skew, stamped_skew = ev.offset_s, False
            elif ev.kind == "stamp_jump":
                jump += ev.offset_s
            elif ev.kind == "duplicate":
                dup = True
            elif ev.kind == "swap":
                swap = True
        if dropped:
            continue
        t_r = t_l + skew if right else None
        t_r_stamp = None if t_r is None else (t_r if stamped_skew else t_l + base) + jump
        spec = FrameSpec(i, t_l, t_r, t_l + jump, t_r_stamp, tuple(tags))
        if swap:
            swaps.append(len(out))
        if dup:
            dups.append(len(out))
        out.append(spec)
    # a swapped frame is delivered after the next one
    order = list(range(len(out)))
    for k in swaps:
        pos = order.index(k)
        if pos + 1 < len(order):
            order[pos], order[pos + 1] = order[pos + 1], order[pos]
    result: list[FrameSpec] = []
    dupset = set(dups)
    for k in order:
        result.append(out[k])
        if k in dupset:
            result.append(out[k])
    return result


def true_capture_times_s(scenario: Scenario, stereo: bool = True) -> list[float]:
    """Every true capture time of every delivered image (for truth.csv)."""
    ts: list[float] = []
    for s in frame_schedule(scenario, stereo):
        ts.append(s.t_left_true_s)
        if s.t_right_true_s is not None:
            ts.append(s.t_right_true_s)
    return ts
