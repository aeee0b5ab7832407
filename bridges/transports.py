"""Byte transports for the bridges: anything that moves bytes to a peer.

Why ~700 lines: the five transports (memory, UDP, UDP listen, TCP server and client,
serial) share one interface, one backoff and one way of counting failures; split one
per file they would restate those. A sixth transport is the point to split.

A transport has ``write(data) -> None``, ``read(max_bytes) -> bytes``
(non-blocking, ``b""`` when nothing has arrived) and ``close()``. Encoders such
as :class:`vispos.bridges.mavlink.MavlinkBridge` only see this interface, so a
UDP socket and an in-memory buffer (tests) are interchangeable.

Send failures never raise out of ``write``: a positioning sensor must keep
running when the autopilot link is down. They are counted in ``errors``, the
last one is kept in ``last_error`` for health reporting, and each *event* (a
link going down, a client dropping, a device vanishing) is logged once on the
``vispos.bridges.transports`` logger, not once per message. Nothing is
queued while a link is down: a position is worth sending only when it is new.

URLs (:func:`open_transport`), one grammar for every bridge:

* ``udp:HOST:PORT``: datagrams to HOST:PORT (from 127.0.0.1 when HOST is a
  loopback address, otherwise from all interfaces, an ephemeral port);
* ``udp-broadcast:ADDR:PORT``: datagrams to a broadcast address (from all
  interfaces: a loopback socket cannot broadcast);
* ``udpin:HOST:PORT``: listen on HOST:PORT and answer whoever sent the last
  datagram (what MAVProxy's ``udpin`` and an autopilot's UDP client mode
  expect); use 127.0.0.1 unless other machines must reach it, 0.0.0.0 for all
  interfaces. Nothing is sent until a peer has spoken;
* ``tcp-server:HOST:PORT``: listen on HOST:PORT (use 127.0.0.1 unless other
  machines must connect) and send to every connected client;
* ``tcp:HOST:PORT``: connect to a TCP server, reconnecting with backoff;
* ``serial:DEVICE:BAUD``: a serial port through pyserial, reopened with
  backoff when the device vanishes.
"""

from __future__ import annotations

import errno
import ipaddress
import logging
import os
import select
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Protocol

log = logging.getLogger(__name__)

URL_FORMS = (
    "udp:HOST:PORT (e.g. udp:127.0.0.1:14550), udp-broadcast:ADDR:PORT, "
    "udpin:HOST:PORT (e.g. udpin:127.0.0.1:14550, udpin:0.0.0.0:14550), "
    "tcp-server:HOST:PORT (e.g. tcp-server:127.0.0.1:10110), tcp:HOST:PORT, "
    "serial:DEVICE:BAUD (e.g. serial:/dev/ttyUSB0:38400)"
)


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
        self, host: str, port: int, bind_host: str = "127.0.0.1", bind_port: int = 0,
        broadcast: bool = False,
    ) -> None:
        if not 1 <= port <= 65535:
            raise ValueError(f"UDP port {port} outside 1 <= port <= 65535")
        self.host = host
        self.port = port
        self.errors = 0
        self.last_error: str | None = None
        self._connected = False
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
        """(host, port) this socket sends from."""
        return self._sock.getsockname()

    def wait_readable(self, timeout_s: float) -> None:
        _wait_for([self._sock], timeout_s)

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


class UdpListenTransport:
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
        self.errors = 0
        self.last_error: str | None = None
        self.dropped_writes = 0
        self.peer: tuple[str, int] | None = None
        self.peer_changes = 0
        self._logged_error: int | str | None = None
        self._no_peer_logged = False
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.setblocking(False)
            self._sock.bind((host, port))
        except OSError:
            self._sock.close()
            raise
        self.port = self._sock.getsockname()[1]

    @property
    def local_address(self) -> tuple[str, int]:
        """(host, port) this socket listens on."""
        return self._sock.getsockname()

    def wait_readable(self, timeout_s: float) -> None:
        _wait_for([self._sock], timeout_s)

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

    def close(self) -> None:
        self._sock.close()

    def _record(self, what: str, exc: OSError) -> None:
        self.errors += 1
        self.last_error = f"{what}: {exc}"
        kind = exc.errno if exc.errno is not None else str(exc)
        if kind != self._logged_error:
            log.warning("UDP %s (repeats are counted, not logged)", self.last_error)
            self._logged_error = kind


class _Backoff:
    """When to retry a lost link: doubling from ``first_s`` up to ``max_s``."""

    def __init__(self, clock: Callable[[], float], first_s: float = 0.5, max_s: float = 8.0):
        self._clock = clock
        self.first_s = first_s
        self.max_s = max_s
        self.delay_s = first_s
        self.next_try_s = float("-inf")

    def due(self) -> bool:
        return self._clock() >= self.next_try_s

    def failed(self) -> None:
        self.next_try_s = self._clock() + self.delay_s
        self.delay_s = min(2.0 * self.delay_s, self.max_s)

    def reset(self) -> None:
        self.delay_s = self.first_s
        self.next_try_s = float("-inf")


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
        self._down_logged = False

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
            self._backoff.reset()
            self._down_logged = False
            log.info("TCP %s:%s: connected", self.host, self.port)
        elif rc != errno.EINPROGRESS:
            self._down(f"connect: {_strerror(rc)}")

    def _down(self, why: str) -> None:
        self.errors += 1
        self.last_error = f"TCP {self.host}:{self.port}: {why}"
        if not self._down_logged:
            log.warning("%s (retrying with backoff, further errors not logged)",
                        self.last_error)
            self._down_logged = True
        if self._sock is not None:
            self._sock.close()
        self._sock = None
        self._connecting = self._up = False
        self._pending.clear()
        self._backoff.failed()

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


class SerialTransport:
    """A serial port (pyserial), e.g. ``/dev/ttyUSB0`` at 38400 baud.

    Writes never block (``write_timeout=0``): what the port cannot take now is
    counted as an error and dropped. When the device vanishes (unplugged USB
    adapter) the port is closed, the event is logged once, and it is reopened
    on a later write after a backoff (0.5 s doubling to 8 s on ``clock``);
    writes in between are dropped and counted in ``dropped_writes``.
    """

    def __init__(self, device: str, baud: int, clock: Callable[[], float] = time.monotonic,
                 open_now: bool = True) -> None:
        if baud <= 0:
            raise ValueError(f"serial baud {baud} must be > 0")
        self.device = device
        self.baud = baud
        self.errors = 0
        self.last_error: str | None = None
        self.dropped_writes = 0
        self.opens = 0
        self._backoff = _Backoff(clock)
        self._port = None
        self._down_logged = False
        self._closed = False
        if open_now:
            self._open()

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def _open(self) -> bool:
        import serial  # pyserial; imported here to keep it off the start-up path

        if self._closed or not self._backoff.due():
            return False
        try:
            self._port = serial.Serial(self.device, self.baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._lost(f"open: {exc}")
            return False
        self.opens += 1
        self._backoff.reset()
        if self._down_logged:
            log.info("serial %s: open again", self.device)
        self._down_logged = False
        return True

    def _lost(self, why: str) -> None:
        self.errors += 1
        self.last_error = f"serial {self.device}: {why}"
        if not self._down_logged:
            log.warning("%s (retrying with backoff, further errors not logged)",
                        self.last_error)
            self._down_logged = True
        if self._port is not None:
            try:
                self._port.close()
            except Exception:  # noqa: BLE001 - closing a vanished device may fail any way
                pass
        self._port = None
        self._backoff.failed()

    def write(self, data: bytes) -> None:
        import serial

        if self._port is None and not self._open():
            self.dropped_writes += 1
            return
        try:
            self._port.write(data)
        except serial.SerialTimeoutException:  # output buffer full: drop, keep the port
            self.errors += 1
            self.dropped_writes += 1
            self.last_error = f"serial {self.device}: output buffer full"
        except (serial.SerialException, OSError) as exc:
            self._lost(f"write: {exc}")

    def wait_readable(self, timeout_s: float) -> None:
        """Until the port has bytes or ``timeout_s`` (s) passed (closed: the timeout)."""
        port = self._port
        try:
            fds = [port.fileno()] if port is not None else []
        except (AttributeError, OSError, ValueError):  # a port without a descriptor
            fds = []
        _wait_for(fds, timeout_s)

    def read(self, max_bytes: int = 65535) -> bytes:
        import serial

        if self._port is None and not self._open():
            return b""
        try:
            return self._port.read(max_bytes)
        except (serial.SerialException, OSError) as exc:
            self._lost(f"read: {exc}")
            return b""

    def close(self) -> None:
        self._closed = True
        if self._port is not None:
            self._port.close()
        self._port = None


def _bad_url(url: str, why: str = "") -> ValueError:
    detail = f": {why}" if why else ""
    return ValueError(f"cannot parse transport url {url!r}{detail}; accepted: {URL_FORMS}")


def _host_port(url: str, rest: str, min_port: int = 1) -> tuple[str, int]:
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host or ":" in host:  # IPv4 or a host name; no IPv6 yet
        raise _bad_url(url)
    if not port_text.isdigit():
        raise _bad_url(url, f"port {port_text!r} is not a number")
    port = int(port_text)
    if not min_port <= port <= 65535:
        raise _bad_url(url, f"port {port} outside {min_port} <= port <= 65535")
    return host, port


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_url(url: str) -> tuple[str, str, int]:
    """``url`` -> (scheme, host or device, port or baud); ValueError if malformed."""
    scheme, sep, rest = url.partition(":")
    if not sep:
        raise _bad_url(url)
    if scheme in ("udp", "udp-broadcast", "tcp"):
        return (scheme, *_host_port(url, rest))
    if scheme in ("tcp-server", "udpin"):
        return (scheme, *_host_port(url, rest, min_port=0))
    if scheme == "serial":
        device, sep2, baud_text = rest.rpartition(":")
        if not sep2 or not device:
            raise _bad_url(url)
        if not baud_text.isdigit() or int(baud_text) <= 0:
            raise _bad_url(url, f"baud {baud_text!r} is not a positive number")
        return scheme, device, int(baud_text)
    raise _bad_url(url, f"unknown scheme {scheme!r}")


def open_transport(url: str, clock: Callable[[], float] = time.monotonic) -> Transport:
    """Open the transport a URL names; forms are listed in ``URL_FORMS``.

    Raises ``ValueError`` naming the URL and the accepted forms when the URL
    cannot be parsed, and ``OSError`` when a socket cannot be bound (a TCP
    server's port in use). A serial device that is missing at start is not an
    error: it is retried like one that vanishes later.
    """
    scheme, where, number = parse_url(url)
    if scheme == "udp":
        bind_host = "127.0.0.1" if _is_loopback(where) else "0.0.0.0"
        return UdpTransport(where, number, bind_host=bind_host)
    if scheme == "udp-broadcast":
        return UdpTransport(where, number, bind_host="0.0.0.0", broadcast=True)
    if scheme == "udpin":
        return UdpListenTransport(where, number)
    if scheme == "tcp-server":
        return TcpServerTransport(where, number)
    if scheme == "tcp":
        return TcpClientTransport(where, number, clock=clock)
    return SerialTransport(where, number, clock=clock)
