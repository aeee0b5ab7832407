"""Stereo pairing of two cameras' captured images by capture timestamp.

Pure logic over two :class:`~vispos.io.capture.FrameQueue` heads (no threads, no
clocks: ``now_s`` is passed in), so it is tested on its own:

* heads within ``max_skew_s`` of each other -> one stereo frame;
* the older head's partner is missing (dropped, or its camera is slower) ->
  it goes on alone, as a mono frame;
* a head with no partner yet waits ``wait_s`` (arrival time) for one, unless
  the other camera is not streaming, then it goes on at once as mono;
* a corrupt image (``error`` set) is skipped here; its camera counted it.

Frames come out in capture-time order.
"""

from __future__ import annotations

from dataclasses import dataclass

from vispos.io.capture import CapturedImage, FrameQueue
from vispos.records import StereoFrame


@dataclass(frozen=True, slots=True)
class Pair:
    """What the pairer emits: one or two images of one capture."""

    left: CapturedImage | None
    right: CapturedImage | None

    @property
    def kind(self) -> str:
        if self.left is not None and self.right is not None:
            return "stereo"
        return "mono_left" if self.left is not None else "mono_right"

    @property
    def t_capture_s(self) -> float:
        return (self.left or self.right).t_capture_s  # type: ignore[union-attr]

    def frame(self, index: int) -> StereoFrame:
        """The pipeline's record; a right-only pair carries its time as t_left_s too."""
        l, r = self.left, self.right
        if l is None:
            assert r is not None
            return StereoFrame(index, r.t_capture_s, None, r.t_capture_s, r.image)
        if r is None:
            return StereoFrame(index, l.t_capture_s, l.image)
        return StereoFrame(index, l.t_capture_s, l.image, r.t_capture_s, r.image)


def pair_ready(left: FrameQueue, right: FrameQueue | None, now_s: float, max_skew_s: float,
               wait_s: float, left_live: bool = True, right_live: bool = True) -> list[Pair]:
    """Pop every pair that is ready at ``now_s`` (UNIX s) from the queue heads.

    Call with the queues' shared condition held. ``*_live``: whether that
    camera is streaming (a frame from the other one need not wait for it).
    """
    out: list[Pair] = []
    while True:
        l = left.peek()
        r = right.peek() if right is not None else None
        if l is not None and l.image is None:
            left.pop()
            continue
        if r is not None and r.image is None:
            right.pop()  # type: ignore[union-attr]
            continue
        if l is not None and r is not None:
            dt = r.t_capture_s - l.t_capture_s
            if abs(dt) <= max_skew_s:
                out.append(Pair(left.pop(), right.pop()))  # type: ignore[union-attr]
            elif dt > 0:
                out.append(Pair(left.pop(), None))
            else:
                out.append(Pair(None, right.pop()))  # type: ignore[union-attr]
            continue
        if l is not None and (right is None or not right_live or now_s - l.t_arrival_s >= wait_s):
            out.append(Pair(left.pop(), None))
            continue
        if r is not None and (not left_live or now_s - r.t_arrival_s >= wait_s):
            out.append(Pair(None, right.pop()))  # type: ignore[union-attr]
            continue
        return out
