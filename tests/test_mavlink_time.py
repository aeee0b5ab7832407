"""Time on the MAVLink link as the integrator needs it: never a time twice or from the
future, TIMESYNC answered on the receive path, an origin ArduPilot sets once, a delay
advice that does not swing with one fast frame, STATUSTEXT told once per change.

Our bytes are decoded by the independent node-mavlink decoder (tests/decoders); the
autopilot's are made with pymavlink. Clocks are fake: no assertion rests on wall time.
"""

from __future__ import annotations

import threading
from types import SimpleNamespace

import numpy as np
import pytest
import test_mavlink as tm  # the sibling test module: its decoder and estimates
from test_mavlink_link import FakeClock, wait_for

from vispos.bridges.mavlink import MavlinkBridge
from vispos.bridges.statustext import TextLimiter
from vispos.bridges.timesync import LatencyStats, delay_advice
from vispos.bridges.transports import MemoryTransport, UdpTransport
from vispos.daemon.health import format_status
from vispos.daemon.runner import Daemon

DATUM, decode_ok, estimate = tm.DATUM, tm.decode_ok, tm.estimate
node_decoder = tm.node_decoder  # the fixture, shared


def _ap():
    from pymavlink.dialects.v20 import common as mav2

    return mav2.MAVLink(None, srcSystem=1, srcComponent=1)


def _named(node_decoder, data: bytes, tmp_path, name: str) -> list[dict]:
    return [m["fields"] for m in decode_ok(node_decoder, data, tmp_path) if m["name"] == name]


# -- time only goes forward ------------------------------------------------------------


def test_an_estimate_is_never_sent_twice_or_stamped_in_the_future(node_decoder, tmp_path):
    clock = FakeClock(100.05)
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, clock=clock, rate_hz=100.0)
    assert bridge.send_estimate(estimate(t_s=100.0))
    assert not bridge.send_estimate(estimate(t_s=100.0))  # the same instant again
    assert bridge.last_suppressed_reason == "not newer than the last sent"
    assert not bridge.send_estimate(estimate(t_s=99.9, reset_counter=4))  # a reset too
    assert bridge.last_suppressed_reason == "not newer than the last sent"
    assert not bridge.send_estimate(estimate(t_s=100.2))  # captured after "now" (100.05)
    assert bridge.last_suppressed_reason == "stamped in the future"
    clock.now_s = 100.25
    assert bridge.send_estimate(estimate(t_s=100.2))
    assert bridge.suppressed_by_reason == {"not newer than the last sent": 2,
                                           "stamped in the future": 1}
    usecs = [m["usec"] for m in _named(node_decoder, transport.data, tmp_path,
                                       "VISION_POSITION_ESTIMATE")]
    assert usecs == [100_000_000, 100_200_000]


def test_usec_never_goes_back_when_the_clock_offset_moves_back(node_decoder, tmp_path):
    """The offset estimate moving back by more than the gap between two frames would
    send the later frame with an earlier usec: withheld. An autopilot clock jump (a
    reboot) is a new clock: usec may then start again lower."""
    clock = FakeClock(10.0)
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, clock=clock, timesync=True, rate_hz=100.0)
    for k in range(3):  # offset +1.0 s, round trips 10 ms
        bridge.clock_sync.add_timesync(9.0 + k, 10.005 + k, 9.01 + k)
    clock.now_s = 12.0
    assert bridge.send_estimate(estimate(t_s=11.95))
    for k in range(3):  # faster round trips saying +0.9 s: the estimate follows them
        bridge.clock_sync.add_timesync(11.0 + 0.01 * k, 11.9 + 0.01 * k + 0.0005,
                                       11.001 + 0.01 * k)
    assert bridge.clock_sync.offset_s == pytest.approx(0.9, abs=1e-3)
    clock.now_s = 12.05
    assert not bridge.send_estimate(estimate(t_s=12.0))  # 12.9 s < 12.95 s sent before
    assert bridge.last_suppressed_reason == "not newer than the last sent"
    clock.now_s = 12.2
    assert bridge.send_estimate(estimate(t_s=12.1))
    usecs = [m["usec"] for m in _named(node_decoder, transport.data, tmp_path,
                                       "VISION_POSITION_ESTIMATE")]
    assert usecs == [round(12.95e6), round(13.0e6)]
    assert np.all(np.diff(usecs) > 0)


# -- TIMESYNC on the receive path --------------------------------------------------------


def test_a_receiving_thread_answers_timesync_when_it_arrives_without_a_tick(node_decoder,
                                                                            tmp_path):
    """The daemon reads the link on a thread of its own (MavlinkBridge.receive): the
    autopilot's question is answered with the capture clock's time at arrival, before
    any tick. The fake clock stands still: the answer carries exactly that time."""
    clock = FakeClock(500.0)
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, clock=clock)
    stop = threading.Event()

    def read():
        while not stop.is_set():
            bridge.receive(0.5)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        ap = _ap()
        transport.feed(ap.timesync_encode(0, 4242).pack(ap))
        wait_for(lambda: bridge.timesync_requests_answered == 1, "the TIMESYNC answer")
    finally:
        stop.set()
        transport.feed(b"")  # wake the reader
        reader.join(2.0)
    assert bridge.heartbeats_sent == 0  # no tick ran
    answers = _named(node_decoder, transport.data, tmp_path, "TIMESYNC")
    assert [(a["tc1"], a["ts1"]) for a in answers] == [(500_000_000_000, 4242)]


def test_receive_needs_a_clock():
    with pytest.raises(ValueError, match="clock"):
        MavlinkBridge(MemoryTransport(), **DATUM).receive(0.0)


def test_udp_wait_readable_returns_when_a_datagram_is_there():
    import socket

    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    t = UdpTransport("127.0.0.1", peer.getsockname()[1])
    try:
        t.write(b"hello")  # connects our socket to the peer
        _, our_port = t.local_address
        peer.sendto(b"answer", ("127.0.0.1", our_port))
        t.wait_readable(5.0)
        assert t.read() == b"answer"
        t.wait_readable(0.0)  # nothing there: returns, reads nothing
        assert t.read() == b""
    finally:
        t.close()
        peer.close()


# -- the origin -------------------------------------------------------------------------


@pytest.mark.parametrize(("alt_m", "sent_mm"), [(0.0, 10), (0.004, 10), (-0.004, -10),
                                                (-0.01, -10), (12.345, 12345)])
def test_an_origin_altitude_within_a_centimetre_of_zero_is_sent_as_10_mm(
        node_decoder, tmp_path, alt_m, sent_mm):
    """ArduPilot keeps SET_GPS_GLOBAL_ORIGIN's altitude / 10 (whole cm); at 0 cm its
    barometer takes the field elevation from the origin again every second."""
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, DATUM["datum_lat_deg"], DATUM["datum_lon_deg"], alt_m)
    bridge.tick(1.0)
    origins = _named(node_decoder, transport.data, tmp_path, "SET_GPS_GLOBAL_ORIGIN")
    assert [o["altitude"] for o in origins] == [sent_mm]
    assert int(sent_mm / 10) != 0  # C's truncating division, as ArduPilot does it


def test_the_origin_stops_when_reported_back_and_returns_after_a_silent_autopilot(
        node_decoder, tmp_path, caplog):
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, DATUM["datum_lat_deg"], DATUM["datum_lon_deg"], 0.0)
    ap = _ap()
    transport.feed(ap.heartbeat_encode(10, 3, 0, 0, 4).pack(ap))  # ArduPilot, rover
    bridge.tick(1.0)
    # ArduPilot's answer: its whole centimetre back as mm (1 cm -> 10 mm)
    transport.feed(ap.gps_global_origin_encode(bridge.datum_lat_degE7, bridge.datum_lon_degE7,
                                               10).pack(ap))
    with caplog.at_level("WARNING", logger="vispos.bridges.mavlink"):
        for k in range(2, 5):
            transport.feed(ap.heartbeat_encode(10, 3, 0, 0, 4).pack(ap))
            bridge.tick(float(k))
    assert bridge.origin_confirmed and bridge.origins_sent == 1
    assert "differs" not in caplog.text  # 10 mm back for the 10 mm sent: ours
    bridge.tick(10.5)  # the autopilot silent since 4 s: nothing yet
    assert bridge.origins_sent == 1
    transport.feed(ap.heartbeat_encode(10, 3, 0, 0, 4).pack(ap))
    bridge.tick(11.0)  # back after 7 s > 5 s: it may have rebooted without an origin
    assert bridge.origin_rearms == 1 and bridge.origins_sent == 1  # sent again at once
    bridge.tick(11.5)
    bridge.tick(12.0)  # and every second until reported
    origins = _named(node_decoder, transport.data, tmp_path, "SET_GPS_GLOBAL_ORIGIN")
    assert [o["time_usec"] for o in origins] == [1_000_000, 11_000_000, 12_000_000]
    assert bridge.health()["origin"]["rearms"] == 1


# -- the delay advice -------------------------------------------------------------------


def test_the_ardupilot_delay_advice_does_not_swing_with_one_fast_frame():
    """300 latencies of 20-40 ms (seeded): the advice is the median of the three blocks'
    minima; one frame at 1 ms moves the plain minimum by ~19 ms and the advice by < 1 ms."""
    rng = np.random.default_rng(5)
    lat = 0.020 + rng.gamma(2.0, 0.005, size=300)
    stats, spiked = LatencyStats(), LatencyStats()
    for k, v in enumerate(lat):
        stats.add(v)
        spiked.add(0.001 if k == 150 else v)
    want = round(1000 * np.median(lat.reshape(3, 100).min(axis=1)))
    a = delay_advice(stats, "ardupilot", 0)
    b = delay_advice(spiked, "ardupilot", 0)
    assert (a.parameter, a.ms, a.settled, a.samples) == ("VISO_DELAY_MS", want, True, 300)
    assert b.ms == a.ms
    assert round(1000 * spiked.min_s) == 1 and round(1000 * stats.min_s) >= 20
    px4 = delay_advice(stats, "px4", 0)
    assert (px4.parameter, px4.ms) == ("EKF2_EV_DELAY", round(1000 * np.median(lat)))
    assert delay_advice(stats, "px4", 5).ms == 0  # PX4 synchronised with us: usec is right
    few = LatencyStats()
    few.add(0.03)
    assert not delay_advice(few, "ardupilot", 0).settled
    assert delay_advice(LatencyStats(), "ardupilot", 0) is None


def test_the_delay_advice_is_told_once_as_statustext_when_settled(node_decoder, tmp_path):
    clock = FakeClock()
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, clock=clock, rate_hz=100.0,
                           delay_advice_samples=20)
    for k in range(60):
        t = 1.0 + 0.05 * k
        clock.now_s = t + 0.030 + 0.001 * (k % 5)  # 30-34 ms
        assert bridge.send_estimate(estimate(t_s=t))
        bridge.tick(clock.now_s)
    texts = [m["text"] for m in _named(node_decoder, transport.data, tmp_path, "STATUSTEXT")]
    assert texts.count("vispos: set VISO_DELAY_MS to 30 ms") == 1
    assert [t for t in texts if "DELAY" in t] == ["vispos: set VISO_DELAY_MS to 30 ms"]
    assert bridge.health()["delay_advice"]["settled"]


# -- STATUSTEXT limiter on its own ------------------------------------------------------


def test_text_limiter_holds_back_replaces_and_forgets_a_change_undone():
    lim = TextLimiter(5.0)
    assert [i.text for i in lim.offer("status", 6, "a", 0.0)] == ["a"]
    assert lim.offer("status", 6, "b", 1.0) == []  # held back
    assert lim.offer("status", 6, "a", 2.0) == []  # back to what was told: nothing pending
    assert lim.due(6.0) == []
    assert lim.offer("status", 6, "c", 7.0) != []  # interval over: at once
    assert lim.offer("other", 6, "x", 7.0) != []  # each kind its own interval
    assert lim.offer("status", 6, "d", 8.0) == []
    assert [i.text for i in lim.due(11.9)] == []
    assert [i.text for i in lim.due(12.0)] == ["d"]
    assert [i.text for i in lim.offer("status", 6, "e", 3.0)] == ["e"]  # clock went back
    with pytest.raises(ValueError, match="> 0"):
        TextLimiter(0.0)


# -- the daemon tells the integrator ----------------------------------------------------


def test_the_daemon_logs_the_delay_clock_sync_and_origin_once_each(tmp_path):
    """Daemon._link_events on a bridge driven by a fake clock: one event per change."""
    clock = FakeClock()
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, clock=clock, timesync=True, rate_hz=100.0,
                           delay_advice_samples=10)
    events: list[str] = []
    stub = SimpleNamespace(outputs=[(bridge, "mavlink", "udp:x")], _link_seen={},
                           event=lambda msg, level="info": events.append(msg))
    for k in range(20):
        t = 1.0 + 0.05 * k
        clock.now_s = t + 0.025
        bridge.send_estimate(estimate(t_s=t))
        Daemon._link_events(stub)
    assert [e for e in events if "VISO_DELAY_MS" in e] == [events[0]]
    assert "set VISO_DELAY_MS = 25 ms on the autopilot" in events[0]
    bridge.clock_sync.add_timesync(2.0, 3.0, 2.002)
    bridge.confirm_origin()
    Daemon._link_events(stub)
    Daemon._link_events(stub)
    assert len(events) == 3
    assert "clock sync timesync" in events[1] and "round trip 2.00 ms" in events[1]
    assert "origin confirmed by the autopilot" in events[2]
    status = {"pid": 1, "state": "running", "updated_unix_s": 0.0,
              "outputs": {"mavlink": {"url": "udp:x", **{
                  k: bridge.health()[k] for k in ("delay_advice", "clock_sync", "origin")}}}}
    text = format_status(status, 0.0)
    assert "set on the autopilot: VISO_DELAY_MS = 25 ms" in text
    assert "clock sync   timesync, offset +0.999000 s, round trip 2.00 ms" in text
    assert "origin       confirmed by GPS_GLOBAL_ORIGIN, sent 0 x (alt 12345 mm)" in text
