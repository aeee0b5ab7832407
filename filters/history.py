"""Late inputs: the last ``history_s`` of inputs with the filter's state before each, so
that an input older than the newest is fused in time order by rewinding and replaying
(bit-identical to processing everything sorted).

Who may touch this: vispos.filters.ekf owns one; it knows inputs as opaque items and the
state as an opaque snapshot.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable
from typing import Any

# canonical order of inputs of one time: autopilot samples before a frame (as the
# pipeline feeds them), then arrival order
RANK = {"attitude": 0, "frame": 1}


class History:
    """Entries ``((t_s, rank), item, snapshot before it, events it raised)``, in order.

    ``apply(key, item, reported)`` processes one input and returns (output, events raised);
    ``snapshot()`` / ``restore(snap)`` take and put back the filter's state."""

    def __init__(self, history_s: float, apply: Callable, snapshot: Callable[[], Any],
                 restore: Callable[[Any], None]):
        self.history_s = history_s
        self.entries: list = []
        self.replays = 0  # the rewinds so far
        self._apply = apply
        self._snapshot = snapshot
        self._restore = restore

    def newest(self) -> float | None:
        return self.entries[-1][0][0] if self.entries else None

    def too_late(self, key: tuple[float, int]) -> bool:
        """Whether an input of this key is older than the history holds."""
        hist = self.entries
        return bool(hist) and key < hist[-1][0] and (
            key[0] < hist[-1][0][0] - self.history_s or key < hist[0][0])

    def input(self, key: tuple[float, int], item) -> tuple[Any, Any]:
        """Process ``item`` at ``key`` in time order (the caller checked :meth:`too_late`):
        (its own output, the output of the newest frame input after the replay, or its own
        when nothing was replayed)."""
        hist = self.entries
        if not hist or key >= hist[-1][0]:
            out = self._logged(key, item)
            self._trim()
            return out, out
        # late but within the history: rewind to the state before the first later input
        i = bisect.bisect_right([h[0] for h in hist], key)
        later = hist[i:]
        del hist[i:]
        self._restore(later[0][2])
        out = self._logged(key, item)
        last_frame_out = out
        for k_h, it, _, reported in later:
            o = self._logged(k_h, it, reported)
            if it[0] == "frame":
                last_frame_out = o
        self.replays += 1
        return out, last_frame_out

    def _logged(self, key, item, reported: tuple[str, ...] = ()):
        snap = self._snapshot()
        out, raised = self._apply(key, item, reported)
        self.entries.append((key, item, snap, raised))
        return out

    def _trim(self) -> None:
        hist = self.entries
        cut = hist[-1][0][0] - self.history_s
        k = 0
        while k < len(hist) - 1 and hist[k][0][0] < cut:
            k += 1
        if k:
            del hist[:k]
