"""Byte transports for the bridges: anything that moves bytes to a peer.

A transport has ``write(data) -> None``, ``read(max_bytes) -> bytes``
(non-blocking, ``b""`` when nothing has arrived) and ``close()``. Encoders such
as :class:`vispos.bridges.mavlink.MavlinkBridge` only see this interface, so a
UDP socket and an in-memory buffer (tests) are interchangeable.

Send failures never raise out of ``write``: a positioning sensor must keep
running when the autopilot link is down. They are counted in ``errors`` and the
last one is kept in ``last_error`` for health reporting.
"""

from __future__ import annotations

import socket
from collections import deque
from typing import Protocol

URL_FORMS = "udp:HOST:PORT (e.g. udp:127.0.0.1:14550)"


class Transport(Protocol):
    """What a bridge needs from a byte link."""

    errors: int
    last_error: str | None

    def write(self, data: bytes) -> None: ...

    def read(self, max_bytes: int = 65535) -> bytes: ...

    def close(self) -> None: ...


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


class UdpTransport:
    """Datagrams to ``host:port`` from a socket bound on ``bind_host:bind_port``.

    ``bind_port=0`` takes an ephemeral port. The socket is connected to the
    peer (lazily, on the first write), so :meth:`read` only returns datagrams
    from that peer, and the kernel reports ICMP errors: with nothing listening
    on a local port, some writes count a "Connection refused" error instead of
    vanishing unnoticed. To reach a peer on another host, bind to an address
    on that network (or ``0.0.0.0``): a socket bound on 127.0.0.1 cannot send
    off the machine.
    """

    def __init__(
        self, host: str, port: int, bind_host: str = "127.0.0.1", bind_port: int = 0
    ) -> None:
        if not 1 <= port <= 65535:
            raise ValueError(f"UDP port {port} outside 1 <= port <= 65535")
        self.host = host
        self.port = port
        self.errors = 0
        self.last_error: str | None = None
        self._connected = False
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setblocking(False)
            self._sock.bind((bind_host, bind_port))
        except OSError:
            self._sock.close()
            raise

    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) this socket sends from."""
        return self._sock.getsockname()

    def write(self, data: bytes) -> None:
        try:
            if not self._connected:
                self._sock.connect((self.host, self.port))
                self._connected = True
            self._sock.send(data)
        except OSError as exc:  # refused, unreachable, buffer full, closed, DNS
            self._record(f"send to {self.host}:{self.port}", exc)

    def read(self, max_bytes: int = 65535) -> bytes:
        """One datagram (truncated to ``max_bytes``), or ``b""`` if none is waiting."""
        try:
            return self._sock.recv(max_bytes)
        except BlockingIOError:
            return b""
        except OSError as exc:  # e.g. a pending ICMP "connection refused"
            self._record(f"receive from {self.host}:{self.port}", exc)
            return b""

    def close(self) -> None:
        self._sock.close()

    def _record(self, what: str, exc: OSError) -> None:
        self.errors += 1
        self.last_error = f"{what}: {exc}"


def open_transport(url: str) -> UdpTransport:
    """Open the transport a URL names; forms are listed in ``URL_FORMS``.

    Raises ``ValueError`` naming the URL and the accepted forms when the URL
    cannot be parsed.
    """
    scheme, sep, rest = url.partition(":")
    host, sep2, port_text = rest.rpartition(":")
    bad_host = not host or ":" in host  # IPv4 or a host name; no IPv6 yet
    if scheme != "udp" or not sep or not sep2 or bad_host or not port_text.isdigit():
        raise ValueError(f"cannot parse transport url {url!r}; accepted: {URL_FORMS}")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise ValueError(
            f"transport url {url!r}: port {port} outside 1 <= port <= 65535; accepted: {URL_FORMS}"
        )
    return UdpTransport(host, port)
