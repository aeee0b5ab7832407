"""STATUSTEXT for the autopilot's operator: state changes only, rate-limited per kind.

Pure bookkeeping, no I/O: :class:`vispos.bridges.mavlink.MavlinkBridge` offers a text
per *kind* (``status``, ``reset``, ``delay``, ``clock``, ``origin``) whenever its state
may have changed and sends what :class:`TextLimiter` hands back. A ground station shows
every STATUSTEXT and ArduPilot forwards them to every link, so a filter flapping between
``ok`` and ``coasting`` at the frame rate must not become a text per frame:

* a text equal to the last one sent for its kind is dropped (no change, nothing to say);
* a changed text within ``min_interval_s`` of the kind's last send is held back; a later
  change replaces it (only the newest state is worth telling) and it goes out when the
  interval is over (:meth:`TextLimiter.due`), unless the state has meanwhile returned to
  what was last sent.

So each kind sends at most one text per ``min_interval_s`` and the operator always ends up
seeing the current state. Times are capture-clock seconds; a clock that goes back (a replay
restarted) opens the interval at once.
"""

from __future__ import annotations

from dataclasses import dataclass

MAX_TEXT_CHARS = 50  # STATUSTEXT.text without the chunked extension


@dataclass(frozen=True, slots=True)
class StatusText:
    """One text to send: its kind, MAV_SEVERITY and at most 50 ASCII characters."""

    kind: str
    severity: int
    text: str


class TextLimiter:
    """Which STATUSTEXTs to send now (see module docstring); ``min_interval_s`` > 0."""

    def __init__(self, min_interval_s: float = 5.0) -> None:
        if not min_interval_s > 0.0:
            raise ValueError(f"STATUSTEXT min_interval_s {min_interval_s} must be > 0")
        self.min_interval_s = float(min_interval_s)
        self._last_text: dict[str, str] = {}
        self._last_s: dict[str, float] = {}
        self._pending: dict[str, StatusText] = {}
        self.held_back = 0  # texts replaced while waiting (never sent)

    def _open(self, kind: str, now_s: float) -> bool:
        last = self._last_s.get(kind)
        return last is None or not 0.0 <= now_s - last < self.min_interval_s

    def offer(self, kind: str, severity: int, text: str, now_s: float) -> list[StatusText]:
        """The state of ``kind`` is ``text`` at ``now_s`` (s): what to send now (0 or 1)."""
        text = text[:MAX_TEXT_CHARS]
        if text == self._last_text.get(kind):
            if self._pending.pop(kind, None) is not None:
                self.held_back += 1  # back to what the operator saw last: nothing to say
            return []
        item = StatusText(kind, severity, text)
        if self._open(kind, now_s):
            self._pending.pop(kind, None)
            return [self._sent(item, now_s)]
        if kind in self._pending:
            self.held_back += 1
        self._pending[kind] = item
        return []

    def due(self, now_s: float) -> list[StatusText]:
        """Held-back texts whose kind's interval is over at ``now_s`` (s), to send now."""
        out = [self._sent(item, now_s) for kind, item in list(self._pending.items())
               if self._open(kind, now_s)]
        for item in out:
            del self._pending[item.kind]
        return out

    def _sent(self, item: StatusText, now_s: float) -> StatusText:
        self._last_text[item.kind] = item.text
        self._last_s[item.kind] = now_s
        return item
