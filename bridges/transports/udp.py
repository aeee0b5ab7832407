"""UDP transports: datagrams to a fixed peer (``udp:``, ``udp-broadcast:``) and a listener
that answers whoever spoke last (``udpin:``).

In: bytes to send; out: datagrams received, one per ``read``. Connectionless, so nothing
reconnects: each distinct error is counted and logged once (:func:`UdpTransport._record`).
A newcomer may touch socket options and error accounting here; the URL forms are
:mod:`vispos.bridges.transports.url`.
"""

from __future__ import annotations

import socket

from .base import _wait_for, log


class _UdpSocket:
    """What both UDP transports share: their non-blocking socket, bound on ``bind_host:
    bind_port`` (closed again if that fails), its close and wait, and the error record
    (``errors``, ``last_error``, ``_logged_error``: the kind last logged, None once data
    flows again)."""

    def _open(self, bind_host: str, bind_port: int, broadcast: bool = False) -> None:
        self.errors = 0
        self.last_error: str | None = None
        self._logged_error: int | str | None = None
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setblocking(False)
            if broadcast:
                self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_BROADCAST, 1)
            self._sock.bind((bind_host, bind_port))
        except OSError:
            self._sock.close()
            raise

    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) this socket is bound on: it sends from and listens on it."""
        return self._sock.getsockname()

    def wait_readable(self, timeout_s: float) -> None:
        _wait_for([self._sock], timeout_s)

    def close(self) -> None:
        self._sock.close()

    def _record(self, what: str, exc: OSError) -> None:
        self.errors += 1
        self.last_error = f"{what}: {exc}"
        # UDP never says when a peer is back (a refused send is followed by a
        # successful one), so log each distinct error once, not per datagram;
        # a refusal reported on send or on receive is the same event
        kind = exc.errno if exc.errno is not None else str(exc)
        if kind != self._logged_error:
            log.warning("UDP %s (repeats are counted, not logged)", self.last_error)
            self._logged_error = kind


class UdpTransport(_UdpSocket):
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
        self, host: str, port: int, bind_host: str = "127.0.0.1", bind_port: int = 0,
        broadcast: bool = False,
    ) -> None:
        if not 1 <= port <= 65535:
            raise ValueError(f"UDP port {port} outside 1 <= port <= 65535")
        self.host = host
        self.port = port
        self._connected = False
        self._open(bind_host, bind_port, broadcast)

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
            data = self._sock.recv(max_bytes)
        except BlockingIOError:
            return b""
        except OSError as exc:  # e.g. a pending ICMP "connection refused"
            self._record(f"receive from {self.host}:{self.port}", exc)
            return b""
        if self._logged_error is not None:  # the peer is back: a new outage is a new event
            log.info("UDP %s:%s: receiving again", self.host, self.port)
            self._logged_error = None
        return data


class UdpListenTransport(_UdpSocket):
    """Listens on ``host:port`` and sends to whoever sent the last datagram.

    MAVProxy's ``udpin`` and ArduPilot/PX4 UDP clients work this way: the
    autopilot (or a router) sends first, and replies go to its address. Until a
    datagram has arrived, writes are dropped and counted in ``dropped_writes``
    (logged once). When the sender's address changes (a router restarted on a
    new port) the new peer is logged and used. ``port=0`` takes an ephemeral
    port (see :attr:`local_address`). ``host`` defaults to loopback: pass
    ``0.0.0.0`` to accept peers on other machines.
    """

    def __init__(self, host: str = "127.0.0.1", port: int = 14550) -> None:
        if not 0 <= port <= 65535:
            raise ValueError(f"UDP port {port} outside 0 <= port <= 65535")
        self.host = host
        self.dropped_writes = 0
        self.peer: tuple[str, int] | None = None
        self.peer_changes = 0
        self._no_peer_logged = False
        self._open(host, port)
        self.port = self._sock.getsockname()[1]

    def write(self, data: bytes) -> None:
        if self.peer is None:
            self.dropped_writes += 1
            if not self._no_peer_logged:
                log.info("UDP %s:%s: no peer has sent anything yet; output dropped until one "
                         "does", self.host, self.port)
                self._no_peer_logged = True
            return
        try:
            self._sock.sendto(data, self.peer)
        except OSError as exc:  # refused, unreachable, buffer full, closed
            self._record(f"send to {self.peer[0]}:{self.peer[1]}", exc)

    def read(self, max_bytes: int = 65535) -> bytes:
        """One datagram from anyone (its sender becomes the peer), or ``b""``."""
        try:
            data, address = self._sock.recvfrom(max_bytes)
        except BlockingIOError:
            return b""
        except OSError as exc:  # a pending ICMP error from an earlier send
            self._record(f"receive on {self.host}:{self.port}", exc)
            return b""
        address = (address[0], address[1])
        if address != self.peer:
            if self.peer is not None:
                self.peer_changes += 1
            log.info("UDP %s:%s: peer is now %s:%s", self.host, self.port, *address)
            self.peer = address
            self._logged_error = None
        return data
