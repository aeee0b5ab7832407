"""Byte transports: the URL grammar, UDP broadcast, the TCP server and client, serial.

Faults are provoked for real on 127.0.0.1 and on ptys: a TCP client drops
mid-sentence, a client stops reading, a server goes away and comes back, a
serial device vanishes and comes back. Each must be survived without blocking,
logged once per event, and resumed. Backoff runs on an injected clock, so no
test depends on wall-clock time.
"""

from __future__ import annotations

import logging
import os
import socket
import time

import pytest
from sockreader import SocketReader

from vispos.bridges.transports import (
    SerialTransport,
    TcpClientTransport,
    TcpServerTransport,
    UdpTransport,
    open_transport,
    parse_url,
)

LOGGER = "vispos.bridges.transports"


class FakeClock:
    def __init__(self) -> None:
        self.now_s = 0.0

    def __call__(self) -> float:
        return self.now_s


def wait_for(predicate, what: str, timeout_s: float = 5.0) -> None:
    """Poll until ``predicate()``; fail after a generous timeout (not a timing assertion)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.002)


def warnings_of(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records
            if r.name == LOGGER and r.levelno >= logging.WARNING]


# -- URL grammar ------------------------------------------------------------------


@pytest.mark.parametrize("url, parsed", [
    ("udp:127.0.0.1:14550", ("udp", "127.0.0.1", 14550)),
    ("udp-broadcast:192.168.1.255:10110", ("udp-broadcast", "192.168.1.255", 10110)),
    ("tcp-server:127.0.0.1:10110", ("tcp-server", "127.0.0.1", 10110)),
    ("tcp-server:0.0.0.0:0", ("tcp-server", "0.0.0.0", 0)),
    ("tcp:localhost:5760", ("tcp", "localhost", 5760)),
    ("udpin:127.0.0.1:14550", ("udpin", "127.0.0.1", 14550)),
    ("udpin:0.0.0.0:0", ("udpin", "0.0.0.0", 0)),
    ("serial:/dev/ttyUSB0:38400", ("serial", "/dev/ttyUSB0", 38400)),
    ("serial:/dev/serial/by-id/usb-FTDI:1-if00:115200",
     ("serial", "/dev/serial/by-id/usb-FTDI:1-if00", 115200)),
])
def test_url_grammar(url, parsed):
    assert parse_url(url) == parsed


@pytest.mark.parametrize("url", [
    "", "udp", "udp:127.0.0.1", "udp::14550", "udp:127.0.0.1:abc", "udp:127.0.0.1:0",
    "tcp:127.0.0.1:70000", "tcp-server:127.0.0.1", "serial:/dev/ttyUSB0",
    "serial:/dev/ttyUSB0:fast", "serial::38400", "carrier-pigeon:1", "/dev/ttyUSB0",
    "udpin:14550", "udpin:127.0.0.1:65536",
])
def test_bad_url_names_it_and_every_accepted_form(url):
    with pytest.raises(ValueError) as info:
        open_transport(url)
    msg = str(info.value)
    assert repr(url) in msg
    for form in ("udp:HOST:PORT", "udp-broadcast:", "udpin:HOST:PORT", "tcp-server:HOST:PORT",
                 "tcp:HOST:PORT", "serial:DEVICE:BAUD"):
        assert form in msg


def test_open_transport_binds_to_localhost_for_loopback_peers():
    t = open_transport("udp:127.0.0.1:14550")
    try:
        assert isinstance(t, UdpTransport) and t.local_address[0] == "127.0.0.1"
    finally:
        t.close()
    s = open_transport("tcp-server:127.0.0.1:0")
    try:
        assert isinstance(s, TcpServerTransport) and s.local_address[0] == "127.0.0.1"
    finally:
        s.close()


# -- UDP ----------------------------------------------------------------------------


def test_udp_broadcast_reaches_a_listener():
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.255.255.255", 0))  # loopback's broadcast address
    receiver.settimeout(2.0)
    t = open_transport(f"udp-broadcast:127.255.255.255:{receiver.getsockname()[1]}")
    try:
        t.write(b"$GPHDT,1.00,T*33\r\n")
        assert receiver.recv(100) == b"$GPHDT,1.00,T*33\r\n"
        assert t.errors == 0, t.last_error
    finally:
        t.close()
        receiver.close()


def test_udp_errors_logged_once_per_kind(caplog):
    caplog.set_level(logging.WARNING, logger=LOGGER)
    t = UdpTransport("192.0.2.1", 9, bind_host="127.0.0.1")  # loopback cannot send off-host
    for _ in range(50):
        t.write(b"x")
    t.close()
    assert t.errors == 50
    assert len(warnings_of(caplog)) == 1


# -- TCP server ------------------------------------------------------------------------


def _client(port: int) -> socket.socket:
    c = socket.create_connection(("127.0.0.1", port), timeout=2.0)
    return c


def _recv_exactly(sock: socket.socket, n: int) -> bytes:
    data = b""
    while len(data) < n:
        chunk = sock.recv(n - len(data))
        assert chunk, "server closed"
        data += chunk
    return data


def _sentence(k: int) -> bytes:
    return f"$GPTXT,01,01,02,sentence {k:06d}*00\r\n".encode()


def test_tcp_server_serves_many_clients_and_survives_one_dropping_mid_sentence(caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    server = TcpServerTransport("127.0.0.1", 0)
    clients = [_client(server.port) for _ in range(3)]
    try:
        wait_for(lambda: (server.write(b""), server.client_count)[1] == 3, "3 clients")
        size = len(_sentence(0))
        for k in range(10):
            server.write(_sentence(k))
        for c in clients:
            assert _recv_exactly(c, 10 * size) == b"".join(_sentence(k) for k in range(10))
        # client 0 reads half a sentence more, then resets the connection
        server.write(_sentence(10))
        assert _recv_exactly(clients[0], size // 2) == _sentence(10)[: size // 2]
        clients[0].setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        clients[0].close()
        for k in range(11, 200):
            server.write(_sentence(k))  # never raises, never blocks
        wait_for(lambda: (server.write(b""), server.client_count)[1] == 2, "the drop noticed")
        for c in clients[1:]:
            assert _recv_exactly(c, 190 * size) == b"".join(_sentence(k) for k in range(10, 200))
        assert server.clients_dropped == 1
        drops = [m for m in warnings_of(caplog) if "dropped client" in m]
        assert len(drops) == 1
        # a late client starts at a sentence boundary
        late = _client(server.port)
        clients.append(late)
        wait_for(lambda: (server.write(b""), server.client_count)[1] == 3, "the late client")
        server.write(_sentence(200))
        assert _recv_exactly(late, size) == _sentence(200)
    finally:
        for c in clients[1:]:
            c.close()
        server.close()


def test_tcp_server_drops_a_client_that_stops_reading_without_blocking(caplog):
    caplog.set_level(logging.WARNING, logger=LOGGER)
    server = TcpServerTransport("127.0.0.1", 0, max_pending_bytes=4096)
    stalled = _client(server.port)
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    reader = _client(server.port)
    reading = SocketReader(reader, poll_s=0.2)
    received = reading.data
    try:
        wait_for(lambda: (server.write(b""), server.client_count)[1] == 2, "2 clients")
        reading.start()
        payload = b"".join(_sentence(k) for k in range(40000))  # ~1.6 MB
        for k in range(40000):
            server.write(_sentence(k))
            if server.clients_dropped:
                break
        assert server.clients_dropped == 1 and server.client_count == 1
        last = k
        written = len(b"".join(_sentence(j) for j in range(last + 1)))
        for k in range(last + 1, 40000):
            server.write(_sentence(k))
            written += len(_sentence(k))
            if k % 50 == 0:
                # let the reader thread keep up on a loaded machine: never more than ~3 KB in
                # flight, under the 4096 bytes that drop a client (500 sentences / 16 KB in
                # flight dropped the reader too on a loaded 2-core machine, once)
                wait_for(lambda w=written: (server.write(b""), len(received))[1] >= w - 1024,
                         "the reader to keep up", timeout_s=30.0)
        wait_for(lambda: (server.write(b""), len(received))[1] >= len(payload), "all data",
                 timeout_s=30.0)
        assert bytes(received) == payload  # the reader lost nothing, in order
        assert len(warnings_of(caplog)) == 1 and "not reading" in warnings_of(caplog)[0]
    finally:
        reading.stop()
        stalled.close()
        reader.close()
        server.close()


def test_tcp_server_port_in_use_is_an_os_error():
    first = TcpServerTransport("127.0.0.1", 0)
    try:
        with pytest.raises(OSError):
            TcpServerTransport("127.0.0.1", first.port)
    finally:
        first.close()


# -- TCP client ------------------------------------------------------------------------


def test_tcp_client_drops_while_down_and_reconnects_with_backoff(caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    clock = FakeClock()
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    listener.bind(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    listener.close()  # nothing listens yet
    client = TcpClientTransport("127.0.0.1", port, clock=clock)
    try:
        for _ in range(20):
            client.write(b"lost\r\n")
        assert client.dropped_writes == 20 and client.errors >= 1
        assert len(warnings_of(caplog)) == 1  # once for the outage
        listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        listener.bind(("127.0.0.1", port))
        listener.listen(1)
        errors = client.errors
        client.write(b"x")
        assert client.errors == errors  # backoff: no attempt before the clock moves
        clock.now_s += 10.0
        wait_for(lambda: (client.write(b""), client.connected)[1], "reconnect")
        peer, _ = listener.accept()
        peer.settimeout(2.0)
        client.write(b"$GPHDT,1.00,T*33\r\n")
        assert _recv_exactly(peer, 18) == b"$GPHDT,1.00,T*33\r\n"  # nothing stale before it
        peer.close()
        wait_for(lambda: (client.write(b"y"), not client.connected)[1], "the drop noticed")
        assert len(warnings_of(caplog)) == 2  # and once for this outage
    finally:
        client.close()
        listener.close()


# -- serial --------------------------------------------------------------------------------


def _new_pty_at(link) -> tuple[int, int]:
    master, slave = os.openpty()
    if os.path.lexists(link):
        os.remove(link)
    os.symlink(os.ttyname(slave), link)
    return master, slave


def _read_fd(fd: int, n: int) -> bytes:
    data = b""
    deadline = time.monotonic() + 5.0
    os.set_blocking(fd, False)
    while len(data) < n and time.monotonic() < deadline:
        try:
            data += os.read(fd, n - len(data))
        except BlockingIOError:
            time.sleep(0.002)
    return data


def test_serial_device_vanishes_and_comes_back(tmp_path, caplog):
    caplog.set_level(logging.INFO, logger=LOGGER)
    clock = FakeClock()
    link = tmp_path / "ttyGPS"
    master, slave = _new_pty_at(link)
    t = open_transport(f"serial:{link}:38400", clock=clock)
    assert isinstance(t, SerialTransport) and t.is_open
    try:
        t.write(b"$GPHDT,1.00,T*33\r\n")
        assert _read_fd(master, 18) == b"$GPHDT,1.00,T*33\r\n"
        # unplugged: the other end and the device node vanish
        os.close(master)
        os.close(slave)
        os.remove(link)
        for _ in range(10):
            t.write(b"$GPHDT,2.00,T*30\r\n")
        assert not t.is_open and t.dropped_writes >= 9
        assert len(warnings_of(caplog)) == 1
        clock.now_s += 100.0
        t.write(b"still gone\r\n")  # one retry, fails, still one warning
        assert len(warnings_of(caplog)) == 1 and not t.is_open
        # plugged back in
        master, slave = _new_pty_at(link)
        clock.now_s += 100.0
        t.write(b"$GPHDT,3.00,T*31\r\n")
        assert t.is_open and t.opens == 2
        assert _read_fd(master, 18) == b"$GPHDT,3.00,T*31\r\n"
        assert any("open again" in r.getMessage() for r in caplog.records)
    finally:
        t.close()
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass


def test_serial_missing_at_start_is_retried_not_fatal(tmp_path):
    clock = FakeClock()
    t = SerialTransport(str(tmp_path / "nothing"), 38400, clock=clock)
    t.write(b"x")
    assert not t.is_open and t.errors == 1 and "nothing" in t.last_error
    t.close()


def test_the_default_outputs_listen_on_localhost_only():
    """README "Who may talk to it": the default MAVLink and NMEA URLs open UDP sockets bound
    on 127.0.0.1 (nothing reachable from another host), connected to their one peer; a
    non-local udp: URL is what binds every interface."""
    from vispos.bridges.transports import open_transport
    from vispos.config import MavlinkOutput, NmeaOutput

    for url in (MavlinkOutput().url, NmeaOutput().url):
        t = open_transport(url)
        try:
            assert t.local_address[0] == "127.0.0.1", url
        finally:
            t.close()
    t = open_transport("udp:192.0.2.1:14550")  # TEST-NET-1: never answers
    try:
        assert t.local_address[0] == "0.0.0.0"
    finally:
        t.close()
