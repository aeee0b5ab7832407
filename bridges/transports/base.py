"""What every transport shares: the interface, the wait for input, the retry backoff, the log.

In: nothing (no bytes pass here). Out: :class:`Transport`, the interface a bridge sees;
``_wait_for`` (block until a socket or descriptor is readable); ``_Backoff`` (when a lost
TCP connection or serial port is tried again: 0.5 s doubling to 8 s, and the outage's
one warning and its end); ``log``, the one
logger of every transport. A newcomer may touch the backoff's timing here (every
reconnecting transport uses it) and add to the interface only what every transport can do.
"""

from __future__ import annotations

import logging
import select
import time
from collections.abc import Callable
from typing import Protocol

# one logger for every transport, whatever module it lives in: operators and the tests
# filter on this name, and the daemon's events.log takes the bridges' warnings from it
log = logging.getLogger("vispos.bridges.transports")


class Transport(Protocol):
    """What a bridge needs from a byte link."""

    errors: int
    last_error: str | None

    def write(self, data: bytes) -> None: ...

    def read(self, max_bytes: int = 65535) -> bytes: ...

    def close(self) -> None: ...

    # optional: block until ``read`` may return bytes or ``timeout_s`` (s) passed
    # def wait_readable(self, timeout_s: float) -> None: ...


def _wait_for(objs: list, timeout_s: float) -> None:
    """Block until one of ``objs`` (sockets, file descriptors) is readable or ``timeout_s``
    (s) passed; a closed one (the link being shut down) just ends the wait early."""
    if not objs:
        time.sleep(timeout_s)
        return
    try:
        select.select(objs, [], [], timeout_s)
    except (OSError, ValueError):  # closed under us: the caller's read says what happened
        time.sleep(min(timeout_s, 0.01))



class _Backoff:
    """When to retry a lost link (doubling from ``first_s`` up to ``max_s``), and the
    outage's log: its first error a warning, the rest of it silent (:meth:`lost`), until
    the link is up again (:meth:`up`)."""

    def __init__(self, clock: Callable[[], float], first_s: float = 0.5, max_s: float = 8.0):
        self._clock = clock
        self.first_s = first_s
        self.max_s = max_s
        self.delay_s = first_s
        self.next_try_s = float("-inf")
        self.down = False  # an outage is on (its first error was logged)

    def lost(self, message: str) -> str:
        """The link failed with ``message`` (logged if it is the outage's first): the next
        try waits; returns ``message`` (the transport's ``last_error``)."""
        if not self.down:
            log.warning("%s (retrying with backoff, further errors not logged)", message)
            self.down = True
        self.failed()
        return message

    def up(self) -> bool:
        """The link is up: the next loss retries at once again. Whether an outage ended."""
        was_down, self.down = self.down, False
        self.reset()
        return was_down

    def due(self) -> bool:
        return self._clock() >= self.next_try_s

    def failed(self) -> None:
        self.next_try_s = self._clock() + self.delay_s
        self.delay_s = min(2.0 * self.delay_s, self.max_s)

    def reset(self) -> None:
        self.delay_s = self.first_s
        self.next_try_s = float("-inf")
