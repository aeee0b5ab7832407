"""The in-memory transport: bytes written are kept, bytes fed are read back (tests, benches).

In: ``write(data)`` and :meth:`MemoryTransport.feed` (what a peer would send); out:
``written`` (one entry per write) and ``read``. No sockets, no clock. A newcomer may add
what a test needs to inspect; it must keep the :class:`~vispos.bridges.transports.base.
Transport` interface, since every bridge test drives a bridge through it.
"""

from __future__ import annotations

import threading
from collections import deque


class MemoryTransport:
    """Collects written bytes in ``written`` (one entry per write); for tests.

    Bytes given to :meth:`feed` are returned by :meth:`read`, as if the peer
    had sent them.
    """

    def __init__(self) -> None:
        self.written: list[bytes] = []
        self.errors = 0
        self.last_error: str | None = None
        self.closed = False
        self._incoming: deque[bytes] = deque()
        self._fed = threading.Event()

    @property
    def data(self) -> bytes:
        """All bytes written so far, concatenated."""
        return b"".join(self.written)

    def write(self, data: bytes) -> None:
        if self.closed:
            self.errors += 1
            self.last_error = "write on closed MemoryTransport"
            return
        self.written.append(bytes(data))

    def feed(self, data: bytes) -> None:
        """Queue bytes for :meth:`read` (what the peer would send back)."""
        self._incoming.append(bytes(data))
        self._fed.set()

    def wait_readable(self, timeout_s: float) -> None:
        """Until bytes are fed or ``timeout_s`` (s) passed."""
        if not self._incoming:
            self._fed.wait(timeout_s)
        self._fed.clear()

    def read(self, max_bytes: int = 65535) -> bytes:
        if not self._incoming:
            return b""
        chunk = self._incoming.popleft()
        if len(chunk) > max_bytes:
            self._incoming.appendleft(chunk[max_bytes:])
            chunk = chunk[:max_bytes]
        return chunk

    def close(self) -> None:
        self.closed = True
