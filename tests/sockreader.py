"""A test helper: read a socket on a thread into a buffer (a client that keeps up).

Used by the TCP server transport test and the daemon's stalled-reader test, beside a client
that never reads."""

from __future__ import annotations

import socket
import threading


class SocketReader:
    """Reads ``sock`` on a daemon thread into :attr:`data` until :meth:`stop` or the peer
    closes; ``poll_s`` is how often it looks at the stop flag."""

    def __init__(self, sock: socket.socket, poll_s: float = 0.1):
        self.sock = sock
        self.poll_s = poll_s
        self.data = bytearray()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        self.sock.settimeout(self.poll_s)
        while not self._stop.is_set():
            try:
                chunk = self.sock.recv(65536)
            except TimeoutError:
                continue
            if not chunk:
                return
            self.data.extend(chunk)

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=timeout_s)
