"""TCP transports: a server that sends every write to every client (``tcp-server:``) and a
client that (re)connects with backoff (``tcp:``).

In: bytes to send; out: bytes the peers sent. Never blocking: what a socket does not take is
kept per peer up to ``max_pending_bytes``, then that client (or the connection) is dropped;
a stale position must not arrive late. A newcomer may touch the client handling, buffer
sizes and reconnect here; the backoff's timing is :mod:`vispos.bridges.transports.base`'s.
"""

from __future__ import annotations

import errno
import os
import socket
import time
from collections.abc import Callable

from .base import _Backoff, _wait_for, log


class _Client:
    __slots__ = ("sock", "name", "pending")

    def __init__(self, sock: socket.socket, name: str) -> None:
        self.sock = sock
        self.name = name
        self.pending = bytearray()  # the unsent tail of earlier writes


class TcpServerTransport:
    """A TCP server on ``host:port``; every write goes to every connected client.

    Never blocks: clients are accepted on each write or read, sends are
    non-blocking, and what a slow client's socket does not take is kept (up to
    ``max_pending_bytes``, then that client is dropped) so each client sees
    whole, in-order writes. A client that disconnects, even mid-sentence, is
    closed and logged once. ``port=0`` takes an ephemeral port (see
    :attr:`local_address`). Bytes clients send are returned by :meth:`read`.

    Counters for health: ``clients_accepted``, ``clients_dropped`` (a client that
    stopped reading or went away), ``last_dropped`` (``"<client>: <why>"`` of the
    last one), :attr:`client_count` and :attr:`pending_bytes`.
    """

    def __init__(self, host: str, port: int, max_pending_bytes: int = 65536,
                 max_clients: int = 16) -> None:
        if not 0 <= port <= 65535:
            raise ValueError(f"TCP port {port} outside 0 <= port <= 65535")
        self.host = host
        self.errors = 0
        self.last_error: str | None = None
        self.clients_accepted = 0
        self.clients_dropped = 0
        self.last_dropped: str | None = None
        self.max_pending_bytes = max_pending_bytes
        self.max_clients = max_clients
        self._clients: list[_Client] = []
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listener.bind((host, port))
            self._listener.listen(max_clients)
            self._listener.setblocking(False)
        except OSError:
            self._listener.close()
            raise
        self.port = self._listener.getsockname()[1]

    @property
    def local_address(self) -> tuple[str, int]:
        return self._listener.getsockname()

    @property
    def client_count(self) -> int:
        return len(self._clients)

    @property
    def pending_bytes(self) -> int:
        """Bytes written but not yet taken by a client's socket, all clients together."""
        return sum(len(c.pending) for c in list(self._clients))

    def _accept(self) -> None:
        while True:
            try:
                sock, address = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                self._error(f"accept on {self.host}:{self.port}", exc)
                return
            name = f"{address[0]}:{address[1]}"
            if len(self._clients) >= self.max_clients:
                log.warning("TCP server %s:%s: refusing client %s (%d clients already)",
                            self.host, self.port, name, self.max_clients)
                sock.close()
                continue
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            # a small send buffer: once a client's own receive buffer is full, it is
            # dropped within ~100 kB more rather than fed positions that are seconds old.
            # That receive buffer is the client's kernel's: Linux grows one that is never
            # read (to net.ipv4.tcp_rmem's maximum), so a reader that stalls with the
            # defaults may hold minutes of sentences first (bench/overload.py --nmea-stalled)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 32768)
            self._clients.append(_Client(sock, name))
            self.clients_accepted += 1
            log.info("TCP server %s:%s: client %s connected", self.host, self.port, name)

    def write(self, data: bytes) -> None:
        if self._listener.fileno() < 0:
            self._error("write", OSError(errno.EBADF, "server closed"))
            return
        self._accept()
        for client in list(self._clients):
            client.pending += data
            self._flush(client)

    def _flush(self, client: _Client) -> None:
        try:
            while client.pending:
                n = client.sock.send(client.pending)
                del client.pending[:n]
        except (BlockingIOError, InterruptedError):
            if len(client.pending) > self.max_pending_bytes:
                self._drop(client, f"not reading ({len(client.pending)} bytes pending)")
        except OSError as exc:  # reset, broken pipe: the client went away
            self._drop(client, str(exc))

    def _drop(self, client: _Client, why: str) -> None:
        self.clients_dropped += 1
        self.last_error = f"client {client.name}: {why}"
        self.last_dropped = f"{client.name}: {why}"
        log.warning("TCP server %s:%s: dropped client %s: %s", self.host, self.port,
                    client.name, why)
        client.sock.close()
        self._clients.remove(client)

    def wait_readable(self, timeout_s: float) -> None:
        """Until a client sends, one connects, or ``timeout_s`` (s) passed."""
        _wait_for([self._listener] + [c.sock for c in list(self._clients)], timeout_s)

    def read(self, max_bytes: int = 65535) -> bytes:
        self._accept()
        chunks = []
        for client in list(self._clients):
            try:
                data = client.sock.recv(max_bytes)
            except (BlockingIOError, InterruptedError):
                continue
            except OSError as exc:
                self._drop(client, str(exc))
                continue
            if data:
                chunks.append(data)
            else:
                self._drop(client, "closed the connection")
        return b"".join(chunks)[:max_bytes]

    def close(self) -> None:
        for client in self._clients:
            client.sock.close()
        self._clients.clear()
        self._listener.close()

    def _error(self, what: str, exc: OSError) -> None:
        self.errors += 1
        self.last_error = f"{what}: {exc}"


class TcpClientTransport:
    """A TCP connection to ``host:port``, (re)connected in the background.

    The connect is non-blocking; while it is not up, writes are dropped and
    counted in ``dropped_writes`` (a stale position must not arrive late), and
    a new attempt is made after a backoff (0.5 s doubling to 8 s on
    ``clock``). A partial send keeps its tail for the next write, up to
    ``max_pending_bytes``.
    """

    def __init__(self, host: str, port: int, clock: Callable[[], float] = time.monotonic,
                 max_pending_bytes: int = 65536) -> None:
        if not 1 <= port <= 65535:
            raise ValueError(f"TCP port {port} outside 1 <= port <= 65535")
        self.host = host
        self.port = port
        self.errors = 0
        self.last_error: str | None = None
        self.dropped_writes = 0
        self.connects = 0
        self.max_pending_bytes = max_pending_bytes
        self._backoff = _Backoff(clock)
        self._sock: socket.socket | None = None
        self._connecting = False
        self._up = False
        self._pending = bytearray()
        self._closed = False

    @property
    def connected(self) -> bool:
        self._poll_connect()
        return self._up

    def _start_connect(self) -> None:
        if self._closed or not self._backoff.due():
            return
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setblocking(False)
        rc = sock.connect_ex((self.host, self.port))
        if rc not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
            sock.close()
            self._down(f"connect: {errno.errorcode.get(rc, rc)} {_strerror(rc)}")
            return
        self._sock = sock
        self._connecting = True
        self._poll_connect()

    def _poll_connect(self) -> None:
        if self._sock is None or not self._connecting:
            return
        rc = self._sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
        if rc == 0:
            try:
                self._sock.getpeername()
            except OSError:  # still in progress
                return
            self._connecting = False
            self._up = True
            self.connects += 1
            self._backoff.up()
            log.info("TCP %s:%s: connected", self.host, self.port)
        elif rc != errno.EINPROGRESS:
            self._down(f"connect: {_strerror(rc)}")

    def _down(self, why: str) -> None:
        self.errors += 1
        self.last_error = self._backoff.lost(f"TCP {self.host}:{self.port}: {why}")
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self._connecting = self._up = False
        self._pending.clear()

    def write(self, data: bytes) -> None:
        if self._sock is None:
            self._start_connect()
        else:
            self._poll_connect()
        if not self._up:
            self.dropped_writes += 1
            return
        self._pending += data
        try:
            while self._pending:
                n = self._sock.send(self._pending)
                del self._pending[:n]
        except (BlockingIOError, InterruptedError):
            if len(self._pending) > self.max_pending_bytes:
                self._down(f"peer not reading ({len(self._pending)} bytes pending)")
        except OSError as exc:
            self._down(f"send: {exc}")

    def wait_readable(self, timeout_s: float) -> None:
        """Until the peer sends or ``timeout_s`` (s) passed (not connected: the timeout)."""
        sock = self._sock
        _wait_for([sock] if self.connected and sock is not None else [], timeout_s)

    def read(self, max_bytes: int = 65535) -> bytes:
        if not self.connected:
            return b""
        try:
            data = self._sock.recv(max_bytes)
        except (BlockingIOError, InterruptedError):
            return b""
        except OSError as exc:
            self._down(f"receive: {exc}")
            return b""
        if not data:
            self._down("peer closed the connection")
        return data

    def close(self) -> None:
        self._closed = True
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self._up = self._connecting = False


def _strerror(code: int) -> str:
    return os.strerror(code)
