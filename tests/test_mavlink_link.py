"""The MAVLink link end to end: a fake autopilot, clocks, latency, rates, signing.

The autopilot is pymavlink on the far end of a real UDP socket, TCP connection
or pty pair; our bytes are also checked by the independent node-mavlink decoder
(tests/decoders), signatures by node-mavlink and by SHA-256 computed here from
the MAVLink 2 signing spec. Time is driven by the tests (a fake capture clock
and lockstep delivery), so no assertion depends on wall-clock speed.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import socket
import subprocess
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import test_mavlink as tm  # the sibling test module: its decoder and estimates

from vispos.bridges.mavlink import MavlinkBridge
from vispos.bridges.signing import load_signing_key, signing_timestamp
from vispos.bridges.timesync import ClockSync, LatencyStats, ReplayClock
from vispos.bridges.transports import MemoryTransport, UdpListenTransport, open_transport
from vispos.errors import VisposError
from vispos.records import NavEstimate

DATUM, decode, decode_ok, estimate, f32 = tm.DATUM, tm.decode, tm.decode_ok, tm.estimate, tm.f32
node_decoder = tm.node_decoder  # the fixture, shared

MAVLINK_LOG = "vispos.bridges.mavlink"
TRANSPORT_LOG = "vispos.bridges.transports"


class FakeClock:
    def __init__(self, now_s: float = 0.0) -> None:
        self.now_s = now_s

    def __call__(self) -> float:
        return self.now_s


def wait_for(predicate, what: str, timeout_s: float = 5.0) -> None:
    """Poll until ``predicate()``; fail after a generous timeout (not a timing assertion)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.001)


def _mav2():
    from pymavlink.dialects.v20 import common as mav2

    return mav2


# -- the fake autopilot ---------------------------------------------------------------------


class FakeAutopilot:
    """pymavlink as ArduPilot would answer (system 1, component 1).

    ``send(bytes)`` / ``recv() -> bytes`` move bytes on its end of the link.
    Its clock is the capture clock plus ``offset_s`` (what TIMESYNC must find).
    It answers TIMESYNC requests, and SET_GPS_GLOBAL_ORIGIN with
    GPS_GLOBAL_ORIGIN from the ``ack_origin_after``-th one received on.
    ``received``: (capture time of the pump that read it, message).
    """

    def __init__(self, send, recv, offset_s: float = 5000.25, ack_origin_after: int = 3):
        mav2 = _mav2()
        self.mav2 = mav2
        self.mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mav2.MAVLink(None)
        self.rx.robust_parsing = True
        self._send, self._recv = send, recv
        self.offset_s = offset_s
        self.ack_origin_after = ack_origin_after
        self.received: list[tuple[float, object]] = []
        self.total_received = 0
        self.bytes_sent = 0

    def send(self, msg) -> None:
        data = msg.pack(self.mav)
        self._send(data)
        self.bytes_sent += len(data)

    def boot_ms(self, now_s: float) -> int:
        return round((now_s + self.offset_s) * 1000.0)

    def heartbeat(self):
        m = self.mav2
        return self.mav.heartbeat_encode(m.MAV_TYPE_SURFACE_BOAT, m.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                         0, 0, m.MAV_STATE_ACTIVE)

    def pump(self, now_s: float) -> None:
        """Read what has arrived, answer it, at capture time ``now_s``."""
        while True:
            data = self._recv()
            if not data:
                return
            for msg in self.rx.parse_buffer(data) or []:
                self.received.append((now_s, msg))
                self.total_received += 1
                kind = msg.get_type()
                if kind == "TIMESYNC" and msg.tc1 == 0:
                    self.send(self.mav.timesync_encode(round((now_s + self.offset_s) * 1e9),
                                                       msg.ts1))
                elif kind == "SET_GPS_GLOBAL_ORIGIN" and self.count(kind) >= self.ack_origin_after:
                    self.send(self.mav.gps_global_origin_encode(
                        msg.latitude, msg.longitude, msg.altitude, msg.time_usec))

    def count(self, kind: str) -> int:
        return sum(m.get_type() == kind for _, m in self.received)

    def times(self, kind: str) -> list[float]:
        return [t for t, m in self.received if m.get_type() == kind]

    def messages(self, kind: str) -> list:
        return [m for _, m in self.received if m.get_type() == kind]


class Counting:
    """Wraps a transport, counting writes, so the test can wait for delivery."""

    def __init__(self, inner) -> None:
        self.inner = inner
        self.writes = 0
        self.bytes_read = 0

    errors = property(lambda self: self.inner.errors)
    last_error = property(lambda self: self.inner.last_error)

    def write(self, data: bytes) -> None:
        self.writes += 1
        self.inner.write(data)

    def read(self, max_bytes: int = 65535) -> bytes:
        data = self.inner.read(max_bytes)
        self.bytes_read += len(data)
        return data

    def close(self) -> None:
        self.inner.close()

    @property
    def delivered(self) -> int:
        return self.writes - getattr(self.inner, "dropped_writes", 0)


def step(bridge: MavlinkBridge, link: Counting, ap: FakeAutopilot, clock: FakeClock, t: float,
         status: str = "ok") -> bool:
    """One frame in lockstep: tick + estimate at t; the autopilot reads everything
    at t + 2 ms and answers; the bridge reads the answers at t + 4 ms."""
    clock.now_s = t
    bridge.tick(t)
    sent = bridge.send_estimate(estimate(t_s=t, status=status))
    expected = link.delivered
    clock.now_s = t + 0.002
    wait_for(lambda: (ap.pump(t + 0.002), ap.total_received >= expected)[1],
             f"the autopilot to receive {expected} packets")
    clock.now_s = t + 0.004
    wait_for(lambda: (bridge.poll(t + 0.004), link.bytes_read >= ap.bytes_sent)[1],
             "the bridge to read the answers")
    return sent


def _udp_link(clock):
    transport = open_transport("udpin:127.0.0.1:0")
    assert isinstance(transport, UdpListenTransport)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    address = transport.local_address

    def recv():
        try:
            return sock.recv(65535)
        except BlockingIOError:
            return b""

    return transport, (lambda data: sock.sendto(data, address)), recv, sock.close


def _tcp_link(clock):
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    transport = open_transport(f"tcp:127.0.0.1:{listener.getsockname()[1]}", clock=clock)
    transport.write(b"")  # start connecting
    wait_for(lambda: transport.connected, "the TCP connection")
    peer, _ = listener.accept()
    peer.setblocking(False)

    def recv():
        try:
            return peer.recv(65535)
        except BlockingIOError:
            return b""

    def close():
        peer.close()
        listener.close()

    return transport, peer.sendall, recv, close


def _new_pty_at(link: Path) -> tuple[int, int]:
    master, slave = os.openpty()
    if os.path.lexists(link):
        os.remove(link)
    os.symlink(os.ttyname(slave), link)
    os.set_blocking(master, False)
    return master, slave


def _pty_recv(fd: int) -> bytes:
    try:
        return os.read(fd, 65535)
    except (BlockingIOError, OSError):
        return b""


def _pty_link(clock, tmp_path):
    link = tmp_path / "ttyAP"
    master, slave = _new_pty_at(link)
    transport = open_transport(f"serial:{link}:115200", clock=clock)

    def close():
        for fd in (master, slave):
            os.close(fd)

    return transport, (lambda data: os.write(master, data)), (lambda: _pty_recv(master)), close


@pytest.mark.parametrize("kind", ["udpin", "tcp", "pty"])
def test_fake_autopilot_session(kind, tmp_path, caplog):
    """Over each transport: origin resent each second until the autopilot answers,
    heartbeat at 1 Hz, every 10 Hz estimate sent with usec on the autopilot's
    clock once TIMESYNC has answered, the autopilot's attitude handed to the
    filter on the capture clock; while lost only heartbeats, TIMESYNC and one
    STATUSTEXT go out. Line noise on the input is counted and logged once."""
    caplog.set_level(logging.WARNING, logger=MAVLINK_LOG)
    noise = np.random.default_rng(9).integers(0, 256, 200, dtype=np.uint8).tobytes()
    noise = noise.replace(b"\xfd", b"").replace(b"\xfe", b"")  # no start bytes: nothing lost
    clock = FakeClock()
    make = {"udpin": _udp_link, "tcp": _tcp_link,
            "pty": lambda c: _pty_link(c, tmp_path)}[kind]
    transport, send, recv, close = make(clock)
    link = Counting(transport)
    ap = FakeAutopilot(send, recv)
    bridge = MavlinkBridge(link, **DATUM, clock=clock, timesync=True)
    try:
        ap.send(ap.heartbeat())  # the autopilot speaks first (udpin needs it)
        wait_for(lambda: (bridge.poll(0.0), bridge.autopilot_heartbeat_s is not None)[1],
                 "the autopilot's heartbeat")
        attitudes = []
        for k in range(40):  # 4 s of 10 Hz frames
            t = 0.1 * k
            ap.send(ap.mav.attitude_encode(ap.boot_ms(t - 0.01), 0.01, -0.02, 1.5 + k * 1e-3,
                                           0.0, 0.0, 0.01))
            attitudes.append(t - 0.01)
            if k in (15, 16):  # two bursts of noise, between good packets
                send(noise)
                ap.bytes_sent += len(noise)
            assert step(bridge, link, ap, clock, t)
        assert bridge.origin_confirmed and ap.count("SET_GPS_GLOBAL_ORIGIN") == 3
        np.testing.assert_allclose(ap.times("SET_GPS_GLOBAL_ORIGIN"), [0.002, 1.002, 2.002])
        np.testing.assert_allclose(ap.times("HEARTBEAT"), [0.002, 1.002, 2.002, 3.002])
        assert ap.count("VISION_POSITION_ESTIMATE") == ap.count("VISION_SPEED_ESTIMATE") == 40
        # TIMESYNC found the offset (symmetric lockstep: exactly, to float rounding)
        assert bridge.clock_sync.source == "timesync"
        assert bridge.clock_sync.offset_s == pytest.approx(ap.offset_s, abs=1e-6)
        vpes = ap.messages("VISION_POSITION_ESTIMATE")
        assert vpes[0].usec == 0  # t = 0 went out before any answer: the capture clock
        for k, vpe in enumerate(vpes[1:], start=1):
            assert abs(vpe.usec - round((0.1 * k + ap.offset_s) * 1e6)) <= 1
        # attitude on the capture clock: read time before the sync, boot time mapped after
        samples = bridge.attitude_samples()
        assert len(samples) == 40
        assert samples[0].t_s == 0.0  # read by the first tick, before any TIMESYNC answer
        np.testing.assert_allclose([s.t_s for s in samples[1:]], attitudes[1:], atol=1e-3)
        assert samples[-1].yaw_rad == pytest.approx(1.5 + 39e-3)
        assert bridge.attitude_samples() == []  # handed over once

        ap.received.clear()
        for k in range(40, 60):  # 2 s lost
            assert not step(bridge, link, ap, clock, 0.1 * k, status="lost")
        kinds = {m.get_type() for _, m in ap.received}
        assert kinds == {"HEARTBEAT", "TIMESYNC", "STATUSTEXT"}
        assert ap.count("STATUSTEXT") == 1 and ap.count("HEARTBEAT") == 2
        assert link.errors == 0, link.last_error
        assert bridge.bad_packets >= 2  # (a burst split across reads counts per piece)
        assert sum("undecodable" in r.getMessage() for r in caplog.records) == 2  # per burst
    finally:
        link.close()
        close()


def test_udpin_sends_nothing_until_a_peer_speaks_then_follows_it(caplog):
    caplog.set_level(logging.INFO, logger=TRANSPORT_LOG)
    transport = UdpListenTransport("127.0.0.1", 0)
    a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    for s in (a, b):
        s.bind(("127.0.0.1", 0))
        s.settimeout(2.0)
    try:
        for _ in range(5):
            transport.write(b"nobody")
        assert transport.dropped_writes == 5 and transport.peer is None
        assert sum("no peer" in r.getMessage() for r in caplog.records) == 1
        a.sendto(b"hello", transport.local_address)
        wait_for(lambda: transport.read() == b"hello", "a's datagram")
        transport.write(b"to a")
        assert a.recv(100) == b"to a"
        b.sendto(b"me now", transport.local_address)
        wait_for(lambda: transport.read() == b"me now", "b's datagram")
        transport.write(b"to b")
        assert b.recv(100) == b"to b"
        assert transport.peer == b.getsockname() and transport.peer_changes == 1
    finally:
        transport.close()
        a.close()
        b.close()


def test_udpin_url_binds_where_told():
    t = open_transport("udpin:127.0.0.1:0")
    try:
        assert t.local_address[0] == "127.0.0.1"
    finally:
        t.close()
    with pytest.raises(ValueError, match="udpin:HOST:PORT"):
        open_transport("udpin:14550")


# -- faults ------------------------------------------------------------------------------


def test_serial_autopilot_vanishes_and_comes_back(tmp_path, caplog):
    """The pty is closed and its node removed mid-session: the bridge keeps
    stepping (nothing raised, nothing blocks), logs the outage once, and when
    the device is back it reopens and the autopilot hears heartbeats, the
    origin (still unconfirmed) and estimates again."""
    caplog.set_level(logging.WARNING, logger=TRANSPORT_LOG)
    clock = FakeClock()
    link_path = tmp_path / "ttyAP"
    master, slave = _new_pty_at(link_path)
    transport = open_transport(f"serial:{link_path}:57600", clock=clock)
    bridge = MavlinkBridge(transport, **DATUM, clock=clock)
    rx = _mav2().MAVLink(None)
    try:
        for k in range(10):
            clock.now_s = 0.1 * k
            bridge.tick(clock.now_s)
            bridge.send_estimate(estimate(t_s=clock.now_s))
        got = []
        wait_for(lambda: (got.extend(rx.parse_buffer(_pty_recv(master)) or []),
                          sum(m.get_type() == "VISION_POSITION_ESTIMATE" for m in got) == 10)[1],
                 "10 estimates")
        os.close(master)
        os.close(slave)
        os.remove(link_path)
        for k in range(10, 40):  # 3 s unplugged
            clock.now_s = 0.1 * k
            bridge.tick(clock.now_s)
            bridge.send_estimate(estimate(t_s=clock.now_s))
        assert not transport.is_open
        assert len([r for r in caplog.records if r.name == TRANSPORT_LOG]) == 1
        assert bridge.sent == 40  # the bridge does not know or care: nothing queued
        master, slave = _new_pty_at(link_path)
        rx = _mav2().MAVLink(None)
        got = []
        for k in range(40, 60):
            clock.now_s = 0.1 * k + 10.0  # past any backoff
            bridge.tick(clock.now_s)
            bridge.send_estimate(estimate(t_s=clock.now_s))
        wait_for(lambda: (got.extend(rx.parse_buffer(_pty_recv(master)) or []),
                          sum(m.get_type() == "VISION_POSITION_ESTIMATE" for m in got) >= 19)[1],
                 "estimates after the device came back")
        kinds = {m.get_type() for m in got}
        assert {"HEARTBEAT", "SET_GPS_GLOBAL_ORIGIN", "VISION_SPEED_ESTIMATE"} <= kinds
        assert transport.opens == 2
        assert len([r for r in caplog.records if r.name == TRANSPORT_LOG]) == 1
    finally:
        transport.close()
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass


def test_tcp_autopilot_drops_mid_packet_and_the_bridge_reconnects(caplog):
    """The autopilot's TCP server sends half a packet and closes: logged once,
    reconnected after the backoff, the half packet counted as garbage at most
    once, and the next session's origin answer is read."""
    caplog.set_level(logging.WARNING)
    clock = FakeClock()
    mav2 = _mav2()
    ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    listener.bind(("127.0.0.1", 0))
    listener.listen(1)
    transport = open_transport(f"tcp:127.0.0.1:{listener.getsockname()[1]}", clock=clock)
    bridge = MavlinkBridge(transport, **DATUM, clock=clock)
    try:
        transport.write(b"")
        wait_for(lambda: transport.connected, "the TCP connection")
        peer, _ = listener.accept()
        origin = ap.gps_global_origin_encode(1, 2, 3).pack(ap)
        peer.sendall(origin[: len(origin) // 2])
        peer.close()
        for k in range(30):  # the bridge notices, keeps going, retries on its clock
            clock.now_s = 0.1 * k
            bridge.tick(clock.now_s)
            bridge.send_estimate(estimate(t_s=clock.now_s))
        assert not bridge.origin_confirmed and bridge.sent == 30
        warnings = [r for r in caplog.records if r.name == TRANSPORT_LOG]
        assert len(warnings) == 1 and "closed" in warnings[0].getMessage()
        clock.now_s += 10.0
        wait_for(lambda: (bridge.tick(clock.now_s), transport.connected)[1], "the reconnect")
        peer, _ = listener.accept()
        peer.sendall(origin)
        wait_for(lambda: (bridge.tick(clock.now_s), bridge.origin_confirmed)[1],
                 "the origin answer on the new connection")
        assert bridge.bad_packets <= 1
        assert len([r for r in caplog.records if r.name == TRANSPORT_LOG]) == 1
        peer.close()
    finally:
        transport.close()
        listener.close()


def test_udp_autopilot_unreachable_then_listening(caplog):
    """Nothing listens at the autopilot's port for 3 s: sends are counted and
    logged once, the bridge keeps going; then it listens and hears everything new."""
    caplog.set_level(logging.WARNING, logger=TRANSPORT_LOG)
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    transport = open_transport(f"udp:127.0.0.1:{port}")
    bridge = MavlinkBridge(transport, **DATUM)
    try:
        for k in range(30):
            bridge.tick(0.1 * k)
            bridge.send_estimate(estimate(t_s=0.1 * k))
        assert bridge.sent == 30
        assert transport.errors >= 1  # Linux reports the ICMP refusals
        assert len([r for r in caplog.records if r.name == TRANSPORT_LOG]) == 1
        ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        ap.bind(("127.0.0.1", port))
        ap.settimeout(2.0)
        try:
            for k in range(30, 41):  # one more second: a heartbeat at 3.0 and at 4.0
                bridge.tick(0.1 * k)
                bridge.send_estimate(estimate(t_s=0.1 * k))
            rx = _mav2().MAVLink(None)
            kinds = []
            while kinds.count("VISION_SPEED_ESTIMATE") < 10:  # (a first send may meet
                # the last refusal still pending on the socket)
                kinds += [m.get_type() for m in rx.parse_buffer(ap.recv(65535)) or []]
            assert "HEARTBEAT" in kinds and kinds.count("VISION_POSITION_ESTIMATE") >= 10
        finally:
            ap.close()
    finally:
        transport.close()


# -- clock sync ---------------------------------------------------------------------------


def test_clock_sync_ignores_slow_asymmetric_round_trips():
    """Seeded link: each way 1-3 ms, and one answer in four delayed 50-200 ms on
    the way back. The estimate stays within 1.5 ms of the true offset."""
    rng = np.random.default_rng(11)
    true_offset = 12345.678
    sync = ClockSync()
    assert sync.offset_s is None and sync.source == "none"
    assert sync.to_autopilot_s(5.0) == 5.0 and sync.to_capture_s(5.0) is None
    t = 100.0
    for k in range(40):
        up = rng.uniform(0.001, 0.003)
        down = rng.uniform(0.001, 0.003) + (rng.uniform(0.05, 0.2) if k % 4 == 1 else 0.0)
        sync.add_timesync(t, t + up + true_offset, t + up + down)
        t += 1.0
        if k >= 2:
            assert abs(sync.offset_s - true_offset) < 1.5e-3
    assert sync.source == "timesync" and sync.rtt_s < 0.007
    assert sync.to_capture_s(sync.to_autopilot_s(7.0)) == pytest.approx(7.0)


def test_clock_sync_rejects_stale_answers_and_follows_a_reboot():
    sync = ClockSync(max_rtt_s=0.5, jump_s=0.1, jump_confirmations=3)
    for k in range(5):
        sync.add_timesync(k, k + 0.001 + 50.0, k + 0.002)
    assert not sync.add_timesync(10.0, 60.0, 11.0)  # a 1 s round trip
    assert sync.timesync_rejected == 1
    # the autopilot reboots: its clock now reads 1000 s less
    assert not sync.add_timesync(20.0, 20.001 - 950.0, 20.002)  # one outlier: held
    assert sync.offset_s == pytest.approx(50.0, abs=1e-3)
    sync.add_timesync(21.0, 21.001 - 950.0, 21.002)
    sync.add_timesync(22.0, 22.001 - 950.0, 22.002)
    assert sync.jumps == 1 and sync.offset_s == pytest.approx(-950.0, abs=1e-3)


def test_system_time_is_a_lower_bound_fallback():
    """SYSTEM_TIME is read after it was sent: the largest (boot - receive) of a
    window is closest to the true offset from below."""
    rng = np.random.default_rng(3)
    sync = ClockSync()
    true_offset = 200.0
    for k in range(20):
        sent = 10.0 + k
        sync.add_system_time(int((sent + true_offset) * 1000), sent + rng.uniform(0.002, 0.05))
    assert sync.source == "system_time"
    # below by the fastest delivery (>= 2 ms here) and the ms truncation
    assert true_offset - 0.01 < sync.offset_s <= true_offset - 0.002
    sync.add_timesync(40.0, 40.001 + 199.9995, 40.002)  # TIMESYNC takes over
    assert sync.source == "timesync" and sync.offset_s == pytest.approx(199.9995)


def test_bridge_uses_system_time_and_answers_the_autopilots_timesync(node_decoder, tmp_path):
    """No TIMESYNC answers, only SYSTEM_TIME: usec moves to the autopilot's clock
    anyway. A TIMESYNC request from the autopilot (PX4 asks) is answered with
    our time on the same clock as usec, decoded independently."""
    mav2 = _mav2()
    ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    clock = FakeClock(1000.0)
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, clock=clock, timesync=True, profile="px4")
    transport.feed(ap.system_time_encode(0, 60_000).pack(ap))  # boot 60 s at capture 1000 s
    transport.feed(ap.timesync_encode(0, 777).pack(ap))
    bridge.tick(1000.0)
    assert bridge.clock_sync.source == "system_time"
    assert bridge.clock_sync.offset_s == pytest.approx(60.0 - 1000.0)
    clock.now_s = 1000.5  # sent when it was captured (not before: that is the future)
    assert bridge.send_estimate(estimate(t_s=1000.5))
    msgs = decode_ok(node_decoder, transport.data, tmp_path)
    answers = [(m["fields"]["tc1"], m["fields"]["ts1"]) for m in msgs
               if m["name"] == "TIMESYNC" and m["fields"]["ts1"] == 777]
    assert answers == [(60_000_000_000, 777)]
    odo = next(m["fields"] for m in msgs if m["name"] == "ODOMETRY")
    assert odo["time_usec"] == 60_500_000
    assert bridge.timesync_requests_answered == 1


def test_timesync_answer_to_someone_else_is_ignored():
    mav2 = _mav2()
    ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, timesync=True)
    bridge.tick(10.0)
    transport.feed(ap.timesync_encode(123_000_000_000, 42).pack(ap))  # a GCS's ts1
    bridge.tick(10.1)
    assert bridge.clock_sync.source == "none"
    assert bridge.send_estimate(estimate(t_s=10.1))  # capture clock: usec 10100000


# -- latency and rates --------------------------------------------------------------------


def test_latency_median_p99_and_the_delay_to_configure():
    """Seeded latencies through the bridge's clock: the reported median and p99
    are those of the latencies the test made (numpy's linear quantile)."""
    rng = np.random.default_rng(21)
    latencies = rng.gamma(4.0, 0.01, size=200)  # ~40 ms
    for profile in ("ardupilot", "px4"):
        clock = FakeClock()
        bridge = MavlinkBridge(MemoryTransport(), **DATUM, clock=clock, profile=profile,
                               rate_hz=100.0)
        assert bridge.delay_advice() is None and bridge.latency_median_s is None
        for k, lat in enumerate(latencies):
            t = 0.05 * k
            clock.now_s = t + lat
            assert bridge.send_estimate(estimate(t_s=t))
        assert bridge.latency_median_s == pytest.approx(np.median(latencies))
        assert bridge.latency_p99_s == pytest.approx(np.quantile(latencies, 0.99))
        name, ms = bridge.delay_advice()
        if profile == "ardupilot":  # each 100 sends' least latency, their median
            block_minima = latencies.reshape(2, 100).min(axis=1)
            assert (name, ms) == ("VISO_DELAY_MS", round(np.median(block_minima) * 1000))
        else:  # PX4 has not synchronised with us: it stamps on arrival
            assert (name, ms) == ("EKF2_EV_DELAY", round(np.median(latencies) * 1000))


def test_latency_stats_keep_a_window():
    stats = LatencyStats(keep=3)
    for v in (1.0, 2.0, 3.0, float("nan"), 10.0):
        stats.add(v)
    assert stats.count == 4 and stats.median_s == 3.0 and stats.min_s == 2.0


def test_replay_clock_measures_delivery_to_send():
    wall = FakeClock(50.0)
    clock = ReplayClock(wall=wall)
    frames = clock.frames([SimpleNamespace(t_s=7.0), SimpleNamespace(t_s=7.5)])
    next(frames)
    wall.now_s += 0.030
    assert clock() == pytest.approx(7.030)
    next(frames)
    assert clock() == pytest.approx(7.5)


@pytest.mark.parametrize("profile, rate_hz, expected", [
    ("ardupilot", None, 40),  # default 20 Hz from 30 Hz frames over 2 s
    ("px4", None, 60),  # default 30 Hz: every frame
    ("ardupilot", 5.0, 11),  # 0, 5/30 (within a quarter period early), then every 6th
])
def test_rate_limit_per_profile(profile, rate_hz, expected):
    bridge = MavlinkBridge(MemoryTransport(), **DATUM, profile=profile, rate_hz=rate_hz)
    times = [k / 30.0 for k in range(60)]
    sent = [t for t in times if bridge.send_estimate(estimate(t_s=t))]
    assert len(sent) == expected
    assert bridge.suppressed_by_reason.get("rate limit", 0) == 60 - expected
    assert np.diff(sent).min() >= 1.0 / bridge.rate_hz - 1.0 / 30.0 - 1e-9  # evenly spread
    assert len(sent) <= bridge.rate_hz * (sent[-1] - sent[0]) + 2  # never above the rate
    assert bridge.achieved_rate_hz == pytest.approx((len(sent) - 1) / (sent[-1] - sent[0]))


def test_a_reset_is_never_rate_limited():
    bridge = MavlinkBridge(MemoryTransport(), **DATUM, rate_hz=1.0)
    assert bridge.send_estimate(estimate(t_s=1.0, reset_counter=0))
    assert not bridge.send_estimate(estimate(t_s=1.1, reset_counter=0))
    assert bridge.send_estimate(estimate(t_s=1.2, reset_counter=1))


def test_bad_rate_is_rejected():
    with pytest.raises(ValueError, match="rate_hz"):
        MavlinkBridge(MemoryTransport(), **DATUM, rate_hz=0.0)


# -- velocity covariance -------------------------------------------------------------------


def _with_velocity_cov(est: NavEstimate, cov_v: np.ndarray) -> NavEstimate:
    """The estimate with ``cov_v_ned_m2ps2`` (the filter's velocity covariance) set."""
    from dataclasses import replace

    return replace(est, cov_v_ned_m2ps2=cov_v)


def test_velocity_covariance_is_sent_when_the_estimate_has_one(node_decoder, tmp_path):
    from scipy.spatial.transform import Rotation

    cov_v = np.array([[0.04, 0.001, 0.002], [0.001, 0.09, 0.003], [0.002, 0.003, 0.16]])
    est = _with_velocity_cov(estimate(roll_rad=0.1, pitch_rad=-0.2, yaw_rad=2.5), cov_v)
    ardu = MemoryTransport()
    assert MavlinkBridge(ardu, **DATUM).send_estimate(est)
    vse = next(m["fields"] for m in decode_ok(node_decoder, ardu.data, tmp_path)
               if m["name"] == "VISION_SPEED_ESTIMATE")
    np.testing.assert_array_equal(f32(vse["covariance"]), f32(cov_v.ravel()))  # row-major NED

    px4 = MemoryTransport()
    assert MavlinkBridge(px4, **DATUM, profile="px4").send_estimate(est)
    odo = next(m["fields"] for m in decode_ok(node_decoder, px4.data, tmp_path)
               if m["name"] == "ODOMETRY")
    ned_from_body = Rotation.from_euler("ZYX", [2.5, -0.2, 0.1]).as_matrix()
    cov_body = ned_from_body.T @ cov_v @ ned_from_body  # velocity is in the child (body) frame
    vc = odo["velocity_covariance"]
    # upper triangle of (vx vy vz p q r): indices 0,1,2 / 6,7 / 11 are the velocity block
    np.testing.assert_allclose([vc[0], vc[1], vc[2], vc[6], vc[7], vc[11]],
                               cov_body[np.triu_indices(3)], rtol=1e-5, atol=1e-9)
    assert [vc[15], vc[18], vc[20]] == [None] * 3  # body rates: unknown (NaN)


# -- signing ----------------------------------------------------------------------------------

KEY = bytes(range(32))
SIGNED = 0x01


def spec_signature(packet: bytes, key: bytes) -> bytes:
    """MAVLink 2 signing spec: signature = first 48 bits of SHA-256(secret key +
    header + payload + CRC + link id + timestamp); the packet's last 6 bytes."""
    return hashlib.sha256(key + packet[:-6]).digest()[:6]


def test_signed_session_decodes_and_verifies_independently(node_decoder, tmp_path):
    wall = FakeClock(1.7e9)
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, signing_key=KEY, signing_link_id=7,
                           wall_clock=wall, timesync=True)
    bridge.tick(0.0)
    assert bridge.send_estimate(estimate(t_s=0.05))
    wall.now_s += 1.0
    bridge.tick(1.0)
    assert bridge.send_estimate(estimate(t_s=1.05))
    msgs = decode_ok(node_decoder, transport.data, tmp_path)  # no key: decodes
    names = [m["name"] for m in msgs]
    assert {"HEARTBEAT", "SET_GPS_GLOBAL_ORIGIN", "TIMESYNC", "STATUSTEXT",
            "VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"} <= set(names)
    assert len(msgs) == len(transport.written)
    rc, with_key = decode(node_decoder, transport.data, tmp_path, key=KEY)
    assert rc == 0 and all(m["signature"]["valid"] is True for m in with_key)
    epoch_2015 = 1420070400.0
    stamps = []
    for packet, m in zip(transport.written, with_key, strict=True):
        assert m["header"]["incompat_flags"] & SIGNED
        assert packet[-6:] == spec_signature(packet, KEY)
        assert m["signature"]["link_id"] == packet[-13] == 7
        stamps.append(m["signature"]["timestamp"])
    assert stamps == sorted(set(stamps))  # strictly increasing
    # 10 us units since 2015: the first is the wall clock at start, the later
    # ones follow it (a second later, at least 1e5 more)
    assert stamps[0] == int((1.7e9 - epoch_2015) * 1e5)
    assert stamps[-1] >= int((1.7e9 + 1.0 - epoch_2015) * 1e5)
    vpe = next(m["fields"] for m in with_key if m["name"] == "VISION_POSITION_ESTIMATE")
    assert vpe["usec"] == 50_000 and vpe["reset_counter"] == 3

    rc, wrong = decode(node_decoder, transport.data, tmp_path, key=bytes(32))
    assert rc == 1 and any(m.get("error") == "bad_signature" for m in wrong)


WALL_S = 1.7e9  # the bridges' wall clock in the signing tests (UNIX s)


def _signed_autopilot(key: bytes, timestamp: int = signing_timestamp(WALL_S)):
    mav2 = _mav2()
    ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    ap.signing.secret_key = key
    ap.signing.sign_outgoing = True
    ap.signing.timestamp = timestamp
    return mav2, ap


def test_signing_refuses_bad_and_optionally_unsigned_input(caplog):
    caplog.set_level(logging.WARNING, logger=MAVLINK_LOG)
    mav2, signed_ap = _signed_autopilot(KEY)
    _, wrong_ap = _signed_autopilot(bytes(32))
    plain_ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)

    def origin(ap):
        return ap.gps_global_origin_encode(1, 2, 3).pack(ap)

    for accept_unsigned in (True, False):
        caplog.clear()
        transport = MemoryTransport()
        bridge = MavlinkBridge(transport, **DATUM, signing_key=KEY,
                               accept_unsigned=accept_unsigned, wall_clock=lambda: WALL_S)
        transport.feed(origin(wrong_ap))
        transport.feed(origin(wrong_ap))
        bridge.tick(0.0)
        assert not bridge.origin_confirmed
        assert bridge.rejected_by_reason == {"bad signature": 2}
        transport.feed(origin(plain_ap))
        bridge.tick(0.1)
        assert bridge.origin_confirmed is accept_unsigned
        replayed = origin(signed_ap)
        transport.feed(replayed)
        bridge.tick(0.2)
        assert bridge.origin_confirmed
        transport.feed(replayed)  # the same signed packet again
        bridge.tick(0.3)
        assert bridge.rejected_by_reason.get("replayed signature timestamp") == 1
        refusals = [r.getMessage() for r in caplog.records if "refused" in r.getMessage()]
        assert refusals[0].count("bad signature") == 1
        assert len(refusals) == (3 if not accept_unsigned else 2)  # once per burst


def test_a_signed_packet_recorded_before_a_restart_is_refused_after_it(tmp_path):
    """The replay hole (issue 25): a HEARTBEAT the autopilot signed an hour ago, captured by
    anyone on the link and replayed to a freshly started daemon. Its stream is new to the
    new bridge, so the per-stream rule cannot refuse it; the MAVLink 2 rule for new streams
    does (more than a minute older than our own signing timestamp: the wall clock). Where
    the clock cannot be trusted (it came up at the epoch, or behind), the timestamp saved in
    signing_timestamp_file before the restart refuses it; without that file it would pass.
    A fresh packet of the real autopilot passes in every case, and the stream rule still
    refuses its own replay."""
    mav2 = _mav2()
    hour_ago = WALL_S - 3600.0
    _, old_ap = _signed_autopilot(KEY, timestamp=signing_timestamp(hour_ago))
    captured = old_ap.heartbeat_encode(mav2.MAV_TYPE_SURFACE_BOAT, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                       0, 0, mav2.MAV_STATE_ACTIVE).pack(old_ap)

    def started(wall_s: float, stamp_file=None):
        transport = MemoryTransport()
        bridge = MavlinkBridge(transport, **DATUM, signing_key=KEY, wall_clock=lambda: wall_s,
                               signing_timestamp_file=stamp_file)
        return transport, bridge

    # the clock is right: an hour-old packet on a new stream is refused
    transport, bridge = started(WALL_S)
    transport.feed(captured)
    bridge.tick(0.0)
    assert bridge.autopilot_heartbeat_s is None
    assert bridge.rejected_by_reason == {"stale signature timestamp on a new stream": 1}

    # the clock came up wrong (the epoch) and there is no saved timestamp: nothing to refuse by
    transport, bridge = started(1420070400.0)
    transport.feed(captured)
    bridge.tick(0.0)
    assert bridge.autopilot_heartbeat_s == 0.0

    # the daemon ran with the right clock and saved its timestamp; restarted with a wrong one
    stamp_file = tmp_path / "signing.timestamp"
    transport, bridge = started(WALL_S, stamp_file)
    bridge.tick(0.0)
    assert int(stamp_file.read_text()) == signing_timestamp(WALL_S)
    transport, bridge = started(1420070400.0, stamp_file)
    transport.feed(captured)
    bridge.tick(0.0)
    assert bridge.autopilot_heartbeat_s is None
    assert bridge.rejected_by_reason == {"stale signature timestamp on a new stream": 1}
    # the real autopilot, signing with its current timestamp, is taken; its replay is not
    _, ap = _signed_autopilot(KEY, timestamp=signing_timestamp(WALL_S) + 10)
    fresh = ap.heartbeat_encode(mav2.MAV_TYPE_SURFACE_BOAT, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                0, 0, mav2.MAV_STATE_ACTIVE).pack(ap)
    transport.feed(fresh)
    bridge.tick(1.0)
    assert bridge.autopilot_heartbeat_s == 1.0
    transport.feed(fresh)
    bridge.tick(2.0)
    assert bridge.autopilot_heartbeat_s == 1.0
    assert bridge.rejected_by_reason["replayed signature timestamp"] == 1


def test_a_bad_saved_signing_timestamp_is_ignored_with_a_warning(tmp_path, caplog):
    caplog.set_level(logging.WARNING, logger=MAVLINK_LOG)
    bad = tmp_path / "signing.timestamp"
    bad.write_text("not a number\n")
    MavlinkBridge(MemoryTransport(), **DATUM, signing_key=KEY, wall_clock=lambda: WALL_S,
                  signing_timestamp_file=bad)
    assert any("does not hold a signing timestamp" in r.getMessage() for r in caplog.records)


def test_signing_key_file_round_trip_and_errors(tmp_path):
    from vispos import cli

    path = tmp_path / "mav.key"
    assert cli.main(["mavlink-key", "--out", str(path)]) == 0
    text = path.read_text()
    assert len(text.strip()) == 64 and text.endswith("\n")
    assert path.stat().st_mode & 0o777 == 0o600
    assert len(load_signing_key(path)) == 32
    assert cli.main(["mavlink-key", "--out", str(path)]) == 2  # exists: not overwritten
    assert path.read_text() == text
    assert cli.main(["mavlink-key", "--out", str(path), "--force", "--passphrase", "harbour"]) == 0
    assert load_signing_key(path) == hashlib.sha256(b"harbour").digest()  # as MAVProxy makes it
    bad = tmp_path / "bad.key"
    bad.write_text("abc\n")
    with pytest.raises(VisposError, match="bad.key.*64 hex digits"):
        load_signing_key(bad)
    with pytest.raises(VisposError, match="cannot read"):
        load_signing_key(tmp_path / "missing.key")


def test_run_with_a_bad_key_file_is_a_one_line_error(tmp_path, capsys):
    import yaml

    from vispos import cli
    from vispos.config import builtin_config_path

    cfg = yaml.safe_load(builtin_config_path("sample_quay").read_text())
    cfg.setdefault("outputs", {}).setdefault("mavlink", {})["signing_key_file"] = str(
        tmp_path / "nope.key")
    path = tmp_path / "cfg.yaml"
    path.write_text(yaml.safe_dump(cfg))
    assert cli.main(["run", "--config", str(path), "--scenario", "thesis", "--quiet",
                     "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "signing_key_file" in err[0] and err[0].startswith("vispos: error:")


# -- attitude to the filter ---------------------------------------------------------------------


def test_pipeline_fuses_link_attitude_through_the_hook(tmp_path, sample_quay):
    """Attitude samples pulled from the bridge each frame reach the filter and the
    fixes log, before the frame (only those up to its capture time)."""
    from vispos.config import builtin_config_path, load_config
    from vispos.io.logs import read_jsonl
    from vispos.io.sources import RecordingSource
    from vispos.pipeline import Pipeline

    mav2 = _mav2()
    ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    cfg = load_config(builtin_config_path("sample_quay"))
    source = RecordingSource(sample_quay)
    frames = [f for _, f in zip(range(3), source, strict=False)]
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, cfg.datum.lat_deg, cfg.datum.lon_deg, cfg.datum.alt_m)
    pipeline = Pipeline(cfg, tmp_path, mavlink=bridge, attitude_source=bridge.attitude_samples)
    seen = []
    for k, frame in enumerate(frames):
        transport.feed(ap.attitude_encode(1000 + k, 0.01, 0.02, 0.5 + 0.1 * k, 0, 0, 0).pack(ap))
        pipeline.step(frame)
        seen.append(bridge.attitude.yaw_rad)
    pipeline.close()
    rows = [d["attitude"] for d in read_jsonl(tmp_path / "fixes.jsonl") if "attitude" in d]
    # read at frame k's tick (its t_s, no clock mapping), fused at frame k+1
    assert [r["t_s"] for r in rows] == pytest.approx([f.t_s for f in frames[:2]])
    assert [r["yaw_rad"] for r in rows] == pytest.approx([0.5, 0.6])


def _json_lines(text: str) -> list[dict]:
    return [json.loads(line) for line in text.splitlines() if line.startswith("{")]


def test_decoder_usage_errors(node_decoder, tmp_path):
    path = tmp_path / "x.bin"
    path.write_bytes(b"")
    proc = subprocess.run([*node_decoder, str(path), "abcd"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "64 hex digits" in proc.stderr


class InstantAutopilot(MemoryTransport):
    """A link whose far end answers TIMESYNC requests at once (its clock = ours +
    ``offset_s``); each read takes 0.5 ms of the fake clock."""

    def __init__(self, clock: FakeClock, offset_s: float) -> None:
        super().__init__()
        mav2 = _mav2()
        self.clock, self.offset_s = clock, offset_s
        self.ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
        self.rx = mav2.MAVLink(None)

    def write(self, data: bytes) -> None:
        super().write(data)
        for msg in self.rx.parse_buffer(data) or []:
            if msg.get_type() == "TIMESYNC" and msg.tc1 == 0:
                # it answers half-way through the read that delivers it: symmetric
                tc1 = round((self.clock() + 0.00025 + self.offset_s) * 1e9)
                self.feed(self.ap.timesync_encode(tc1, msg.ts1).pack(self.ap))

    def read(self, max_bytes: int = 65535) -> bytes:
        self.clock.now_s += 0.0005
        return super().read(max_bytes)


@pytest.mark.parametrize("wait_s", [0.01, 0.0])
def test_timesync_answer_is_timed_when_it_arrives_not_a_frame_later(wait_s):
    """With the short wait after each request the answer is read on arrival (a
    0.5 ms round trip, offset exact); without it, it is read at the next 10 Hz
    tick and the offset is biased by half the frame period."""
    clock = FakeClock(100.0)
    link = InstantAutopilot(clock, offset_s=-42.0)
    bridge = MavlinkBridge(link, **DATUM, clock=clock, timesync=True, timesync_wait_s=wait_s)
    for k in range(30):
        clock.now_s = 100.0 + 0.1 * k
        bridge.tick(clock.now_s)
    sync = bridge.clock_sync
    if wait_s:
        assert sync.rtt_s == pytest.approx(0.0005)
        assert sync.offset_s == pytest.approx(-42.0, abs=1e-6)
    else:
        assert sync.rtt_s == pytest.approx(0.1, abs=2e-3)
        assert sync.offset_s == pytest.approx(-42.0 - 0.05, abs=2e-3)


def test_health_is_json_ready_and_says_what_happened():
    clock = FakeClock()
    bridge = MavlinkBridge(MemoryTransport(), **DATUM, clock=clock, rate_hz=10.0)
    for k in range(20):
        t = 0.05 * k
        clock.now_s = t + 0.03
        bridge.tick(t)
        bridge.send_estimate(estimate(t_s=t, status="ok" if k < 16 else "lost"))
    h = json.loads(json.dumps(bridge.health()))
    assert h["sent"] == 8 and h["withheld_by_reason"] == {"rate limit": 8, "status lost": 4}
    assert h["latency_median_s"] == pytest.approx(0.03)
    assert h["delay_parameter"] == {"VISO_DELAY_MS": 30}
    assert h["rate_hz"] == pytest.approx(10.0)
    assert h["clock_sync"]["source"] == "none" and h["transport_errors"] == 0


def test_vispos_run_prints_latency_and_the_delay_to_set(sample_quay, tmp_path, capsys):
    """The CLI over the sample recording to a UDP listener: the MAVLink summary
    names the median/p99 latency and the VISO_DELAY_MS value; TIMESYNC (on by
    default) is requested on the link."""
    from vispos import cli

    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    sink.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
    sink.setblocking(False)
    try:
        rc = cli.main(["run", "--recording", str(sample_quay), "--quiet", "--out",
                       str(tmp_path / "out"), "--mavlink",
                       f"udp:127.0.0.1:{sink.getsockname()[1]}"])
        out = capsys.readouterr().out
        kinds = set()
        rx = _mav2().MAVLink(None)
        while True:
            try:
                kinds |= {m.get_type() for m in rx.parse_buffer(sink.recv(65535)) or []}
            except BlockingIOError:
                break
    finally:
        sink.close()
    assert rc == 0
    assert "capture -> send latency: median " in out and " ms, p99 " in out
    line = next(x for x in out.splitlines() if "set VISO_DELAY_MS = " in x)
    assert int(line.split("= ")[1].split()[0]) >= 0
    assert "withheld: 1 x status init" in out  # the start, until the next frame confirms it
    assert {"TIMESYNC", "VISION_POSITION_ESTIMATE", "HEARTBEAT"} <= kinds


def test_a_flood_of_garbage_and_attitude_does_not_hold_back_the_estimates():
    """Issue 25's flood, in small: over one second 9 000 garbage datagrams and 1 000 valid
    ATTITUDE (50x the 20 Hz an autopilot sends) reach the bridge's UDP link while it ticks
    at 20 Hz and sends an estimate each tick. Every estimate is sent (nothing trusted lost),
    the garbage is counted, attitude gets through, each tick reads a bounded number of
    datagrams (a flood cannot starve vision or the outputs: the rest the kernel drops) and
    the attitude queue stays bounded (memory)."""
    import threading

    mav2 = _mav2()
    ap_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap_sock.bind(("127.0.0.1", 0))
    transport = open_transport(f"udp:127.0.0.1:{ap_sock.getsockname()[1]}")
    bridge = MavlinkBridge(transport, **DATUM, rate_hz=50.0)
    bridge.tick(0.0)  # the first packet out: the bridge's address is known to the autopilot
    address = transport.local_address
    reads = []  # datagrams read, per tick
    real_read = transport.read

    def counted_read(max_bytes=65535):
        data = real_read(max_bytes)
        if data:
            reads[-1] += 1
        return data

    transport.read = counted_read
    ap = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    rng = np.random.default_rng(25)
    garbage = [rng.integers(0, 256, int(rng.integers(1, 200)), dtype=np.uint8).tobytes()
               for _ in range(9000)]
    attitude = [ap.attitude_encode(k, 0.01, 0.02, 0.5, 0.0, 0.0, 0.01).pack(ap) for k in range(1000)]
    done = threading.Event()

    def flood():
        for k in range(10_000):
            ap_sock.sendto(attitude[k // 10] if k % 10 == 0 else garbage[k - k // 10 - 1], address)
            if k % 100 == 0:
                time.sleep(0.01)  # ~10 000 datagrams a second
        done.set()

    flooder = threading.Thread(target=flood, daemon=True)
    flooder.start()
    ticks = 0
    while not done.is_set() or ticks < 20:
        ticks += 1
        t = 0.05 * ticks
        reads.append(0)
        bridge.tick(t)
        bridge.send_estimate(estimate(t_s=t, reset_counter=0))
        assert len(bridge._attitude_queue) <= 1000
        time.sleep(0.05)
        if ticks > 400:
            break
    flooder.join(timeout=5)
    ap_sock.close()
    assert bridge.sent == ticks  # every estimate out, none held back by the flood
    assert bridge.bad_packets > 0 and bridge.attitude is not None
    assert max(reads) <= 64 and sum(reads) > 64  # bounded work per tick (poll's max_reads)
