"""Overload (issue 25): frames arriving faster than the daemon's vision, or its filter,
can take them. The daemon runs in-process on a fake camera whose frames come in seeded
bursts of 2-3 per frame the slow stage finishes (two to three times its rate). Stages
wait for each other's steps, never for a clock: a slow vision stays busy until the next
burst has been delivered, a slow filter until it has and vision has done all it may. Checked: the
newest frame is processed, the older ones are dropped and counted in the status, every
queue stays within its bound, and no frame's time is changed (the frame-time check once
took the drops for clock jumps and re-stamped frames: the daemon numbered the frames it
processed, not the camera's; and a filter behind vision let results pile up without
bound)."""

from __future__ import annotations

import json
import random
import signal
import socket
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from pymavlink.dialects.v20 import common as mavlink2
from sockreader import SocketReader

from vispos.bridges.mavlink import MavlinkBridge
from vispos.bridges.nmea import Datum, NmeaBridge, NmeaSettings
from vispos.bridges.transports import MemoryTransport, TcpServerTransport
from vispos.config import builtin_config_path, config_from_dict
from vispos.daemon.config import check_daemon_config
from vispos.daemon.health import format_status
from vispos.daemon.runner import Daemon
from vispos.io.capture import CapturedImage, Source
from vispos.records import NavEstimate

PERIOD_S = 0.1  # the fake camera's frame period (its stamps; nothing waits for it)
STEP_WAITS = 1000  # x 5 ms: a stage stuck waiting for another fails the checks, never hangs


def _until(pred, stop: threading.Event) -> None:
    for _ in range(STEP_WAITS):
        if pred() or stop.is_set():
            return
        stop.wait(0.005)


class BurstCamera(Source):
    """``n`` frames stamped k x PERIOD_S, in bursts of 2-3 (seeded): the first at once, each
    next one when the slow stage has finished one more frame (``done``). Within a burst a
    frame follows the one before when ``pace()`` says so."""

    finite = True

    def __init__(self, cfg, n: int, size_px: tuple[int, int], seed: int):
        self.name = "left"
        self.cfg = cfg
        self.n = n
        self.image = np.zeros((size_px[1], size_px[0]), np.uint8)
        self.done = threading.Semaphore(0)
        self.pace = lambda: True
        self.waiting = False  # between bursts, waiting for the slow stage
        rng = random.Random(seed)
        self.bursts: list[int] = []
        while sum(self.bursts) < n:
            self.bursts.append(rng.choice([2, 3]))
        self.k = 0
        self._left_in_burst = self.bursts.pop(0)
        self.t0 = 1.7e9

    def open(self) -> None:
        pass

    def describe(self) -> str:
        return "burst camera"

    def read(self, stop: threading.Event) -> CapturedImage | None:
        if self.k >= self.n:
            return None
        if self._left_in_burst == 0:
            self.waiting = True
            _until(lambda: self.done.acquire(blocking=False), stop)
            self.waiting = False
            self._left_in_burst = self.bursts.pop(0)
        elif self.k:
            _until(self.pace, stop)
        if stop.is_set():
            return None
        self._left_in_burst -= 1
        self.k += 1
        t = self.t0 + (self.k - 1) * PERIOD_S
        return CapturedImage("left", self.k, t, t, self.image)


def _daemon(tmp_path: Path, vision_threads: int, outputs: list | None = None) -> Daemon:
    doc = yaml.safe_load(builtin_config_path("thesis").read_text())
    doc["outputs"] = {"mavlink": {"enabled": False}}
    doc["daemon"] = {"sources": {"left": {"kind": "recording", "location": str(tmp_path / "none")}},
                     "vision_threads": vision_threads, "stall_timeout_s": 60,
                     "logs": {"dir": str(tmp_path / "logs")},
                     "status_file": str(tmp_path / "status.json")}
    cfg = config_from_dict(doc)
    return Daemon(cfg, check_daemon_config(cfg), outputs or [], stderr_log=False)


def _run(daemon: Daemon) -> None:
    handlers = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP)}
    watchdog = threading.Timer(300.0, daemon.stop_event.set)  # a hang fails, never blocks
    watchdog.start()
    try:
        assert daemon.run() == 0
    finally:
        watchdog.cancel()
        for s, h in handlers.items():
            signal.signal(s, h)
    assert daemon._all_ended(), "the daemon was stopped before its frames were through"


def _dispatched(daemon: Daemon, cam: BurstCamera) -> bool:
    """Every frame the camera gave has left its queue (to vision's queue, or dropped)."""
    return daemon.cameras["left"].frames == cam.k and not daemon.queues["left"]


def _burst_through(daemon: Daemon, cam: BurstCamera) -> bool:
    """The camera gave its whole burst and the frames have left its queue."""
    return (cam.waiting or cam.k == cam.n) and _dispatched(daemon, cam)


def _vision_done_what_it_may(daemon: Daemon, cam: BurstCamera) -> bool:
    """The burst is through and vision has run as far ahead of the filter as it may
    (next_seq - filter_seq: the frames it took that the filter has not yet), or has
    nothing left to take."""
    ahead = daemon.next_seq - daemon.filter_seq
    return _burst_through(daemon, cam) and (
        ahead >= daemon.filter_slots or (not daemon.vqueue and len(daemon.results) == ahead))


def _instrument(daemon: Daemon, cam: BurstCamera, slow: str):
    """Vision (no detection: no fixes) and the filter's fuse replaced by stubs that note
    what they got and the queue lengths. The slow one lets the camera go on to its next
    burst when it finished a frame, and is busy until the others have done their part."""
    seen: list[tuple[int, float]] = []
    depth = {"vqueue": 0, "results": 0, "camera_queue": 0}
    stop = daemon.stop_event

    def note():
        depth["vqueue"] = max(depth["vqueue"], len(daemon.vqueue))
        depth["results"] = max(depth["results"], len(daemon.results))
        depth["camera_queue"] = max(depth["camera_queue"], len(daemon.queues["left"]))

    def vision(frame):
        note()
        if slow == "vision":  # busy while the next burst arrives
            cam.done.release()
            _until(lambda: _burst_through(daemon, cam), stop)
            note()
        return []

    def fuse(frame, fixes):
        note()
        seen.append((frame.index, frame.t_s))
        if slow == "filter":  # busy while vision goes ahead
            _until(lambda: _vision_done_what_it_may(daemon, cam), stop)
            note()
            cam.done.release()
        return None

    if slow == "filter":  # vision is fast: each frame goes once vision took the one before
        cam.pace = lambda: _dispatched(daemon, cam) and (
            not daemon.vqueue or daemon.next_seq - daemon.filter_seq >= daemon.filter_slots)
    for p in daemon.vision_pipelines:
        p.vision = vision
    daemon.pipeline.fuse = fuse
    return seen, depth


@pytest.mark.parametrize("slow, vision_threads", [("vision", 1), ("filter", 1), ("filter", 2)])
def test_frames_faster_than_the_pipeline_drop_the_oldest_counted_and_bounded(tmp_path, slow,
                                                                             vision_threads):
    n = 120
    link = MemoryTransport()  # the MAVLink bridge: tells the ground station of the overload
    daemon = _daemon(tmp_path, vision_threads,
                     [(MavlinkBridge(link, 52.0, 4.0, 0.0), "mavlink", "memory")])
    cam = BurstCamera(daemon.d.sources.left, n, tuple(daemon.cfg.cameras.left.size_px), seed=25)
    daemon.cameras["left"].source = cam
    seen, depth = _instrument(daemon, cam, slow)
    _run(daemon)

    status = json.loads((tmp_path / "status.json").read_text())
    fr, c = status["frames"], status["cameras"]["left"]
    captured = {cam.t0 + k * PERIOD_S: k + 1 for k in range(n)}
    # every frame the camera gave is processed or dropped and counted, none twice
    assert c["frames"] == n
    processed = fr["mono_left"] + fr["bad"]
    assert processed == len(seen) and fr["bad"] == 0
    assert fr["paired"] == processed + fr["dropped_overload"]
    assert c["dropped"] + fr["paired"] == n
    assert fr["dropped_overload"] + c["dropped"] >= n // 3  # 2-3 frames per one processed
    # the newest is processed: the last frame is, and frames come in capture order
    assert seen[-1][1] == cam.t0 + (n - 1) * PERIOD_S
    assert [t for _, t in seen] == sorted(t for _, t in seen)
    # no frame re-stamped or refused as a clock jump: each keeps its time and counter
    assert all(captured.get(t) == index for index, t in seen)
    assert fr["restamped"] == 0
    # bounded: one waiting frame per vision thread, two per vision thread for the filter
    assert depth["vqueue"] <= vision_threads
    assert depth["results"] <= 2 * vision_threads
    assert depth["camera_queue"] <= daemon.d.sources.left.queue_frames
    assert fr["in_vision"] == 0 and fr["in_filter"] == 0
    # the stages in the data's order, the two queue waits among them, one sample per frame
    # vision took (every processed frame waited for vision, and then for the filter)
    st = status["stages_s"]
    assert list(st) == ["capture", "pair_wait", "vision_wait", "vision", "filter_wait", "filter",
                        "output"]
    assert st["vision_wait"]["n"] == st["vision"]["n"] == processed
    assert st["filter_wait"]["n"] == processed
    assert st["vision_wait"]["max"] >= st["vision_wait"]["median"] >= 0.0
    # a third of the frames dropped: vision overloaded, said in the status and the event log
    assert fr["overloaded"] is True
    assert any(p.startswith("vision overloaded: ") and "lower the camera rate" in p
               for p in status["problems"]) and status["health"] != "ok"
    events = (tmp_path / "logs" / "events.log").read_text()
    assert events.count("vision overloaded: ") == 1
    parser = mavlink2.MAVLink(None)
    texts = [(m.severity, m.text) for m in parser.parse_buffer(bytes(link.data)) or []
             if m.get_type() == "STATUSTEXT"]
    assert texts.count((mavlink2.MAV_SEVERITY_WARNING, "vispos: vision overloaded, lower fps")) == 1


# -- a NMEA TCP reader that never reads ----------------------------------------------------


class _CountingServer(TcpServerTransport):
    """The NMEA TCP server, noting every byte written (the stream each client should get)."""

    def __init__(self):
        super().__init__("127.0.0.1", 0, max_pending_bytes=4096)
        self.stream = bytearray()

    def write(self, data: bytes) -> None:
        self.stream += data
        super().write(data)


class PacedCamera(Source):
    """Frames stamped k x PERIOD_S from the first one's wall time, each next one once
    ``ready()`` (the last one is through the outputs), until ``enough()``."""

    finite = True

    def __init__(self, cfg, size_px: tuple[int, int], ready, enough):
        self.name = "left"
        self.cfg = cfg
        self.image = np.zeros((size_px[1], size_px[0]), np.uint8)
        self.ready, self.enough = ready, enough
        self.k = 0
        self.t0: float | None = None

    def open(self) -> None:
        pass

    def describe(self) -> str:
        return "paced camera"

    def read(self, stop: threading.Event) -> CapturedImage | None:
        _until(self.ready, stop)
        if stop.is_set() or self.enough():
            return None
        now = time.time()
        self.t0 = self.t0 or now
        self.k += 1
        return CapturedImage("left", self.k, self.t0 + (self.k - 1) * PERIOD_S, now, self.image)


def _connect(port: int, rcvbuf: int | None = None) -> socket.socket:
    c = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if rcvbuf:
        c.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    c.settimeout(5.0)
    c.connect(("127.0.0.1", port))
    return c


def test_a_stalled_nmea_tcp_reader_is_dropped_and_counted_while_mavlink_and_the_other_go_on(
        tmp_path):
    """NMEA on a TCP server with two clients, one never reading; MAVLink beside it. Each
    frame goes once the one before is through both outputs and the reading client has all
    of it. The stalled client is dropped (its kernel buffers, then the server's 4 kB,
    full), counted in the status and logged once; until then and after it the reading
    client gets every sentence in order and MAVLink every estimate."""
    doc = yaml.safe_load(builtin_config_path("thesis").read_text())
    doc["outputs"] = {"mavlink": {"enabled": False}}
    doc["daemon"] = {"sources": {"left": {"kind": "recording", "location": str(tmp_path / "none")}},
                     "stall_timeout_s": 60, "max_output_latency_s": 10,
                     "logs": {"dir": str(tmp_path / "logs")},
                     "status_file": str(tmp_path / "status.json")}
    cfg = config_from_dict(doc)
    server = _CountingServer()
    stalled = _connect(server.port, rcvbuf=4096)
    reader = _connect(server.port)
    for _ in range(STEP_WAITS):  # both accepted before the first sentence
        server.write(b"")
        if server.client_count == 2:
            break
        threading.Event().wait(0.005)
    assert server.client_count == 2

    mav_link = MemoryTransport()
    during_stall = []  # per MAVLink write: bytes the server held for the stalled client
    plain_write = mav_link.write
    mav_link.write = lambda data: (during_stall.append(server.pending_bytes), plain_write(data))
    mav = MavlinkBridge(mav_link, cfg.datum.lat_deg, cfg.datum.lon_deg, cfg.datum.alt_m)
    datum = Datum(cfg.datum.lat_deg, cfg.datum.lon_deg, cfg.datum.alt_m)
    nmea = NmeaBridge(server, datum, NmeaSettings(), rate_hz=10.0)
    daemon = Daemon(cfg, check_daemon_config(cfg), [(mav, "mavlink", "memory"),
                                                    (nmea, "nmea", "tcp-server:test")],
                    stderr_log=False)

    reading = SocketReader(reader, poll_s=0.05)
    got = reading.data
    after_drop = {"frames": 0}
    cap = 5000

    def ready():  # the frame before is through both outputs, the reader has all of it
        through = daemon.sent["mavlink"] + daemon.withheld["mavlink"] == cam.k
        return through and daemon.sent["nmea"] + daemon.withheld["nmea"] == cam.k \
            and len(got) == len(server.stream)

    running = {}

    def enough():
        if server.clients_dropped:
            after_drop["frames"] += 1
        if after_drop["frames"] > 20:
            running.update(daemon.status())  # the last frame through: as `vispos status` sees it
            return True
        return cam.k >= cap

    rng = np.random.default_rng(25)

    def fuse(frame, fixes):  # a filter that always has a fresh, good estimate
        p = rng.normal(0.0, 5.0, 3)
        return NavEstimate(frame.t_s, p, rng.normal(0.0, 0.3, 3), 0.0, 0.0, float(rng.uniform(-3, 3)),
                           np.eye(3) * 0.01, 1e-3, np.eye(6) * 1e-3, "ok", 0)

    cam = PacedCamera(daemon.d.sources.left, tuple(cfg.cameras.left.size_px), ready, enough)
    daemon.cameras["left"].source = cam
    for p in daemon.vision_pipelines:
        p.admit = lambda frame: frame
        p.vision = lambda frame: []
    daemon.pipeline.fuse = fuse
    reading.start()
    try:
        _run(daemon)
        stalled_got = bytearray()
        while chunk := stalled.recv(65536):  # what it had been sent, then the server's close
            stalled_got.extend(chunk)
    finally:
        reading.stop(2.0)
        reader.close()
        stalled.close()

    n = cam.k
    assert cam.k < cap, "the stalled client was never dropped"
    # dropped, counted, logged once; the reading client still connected (until the stop)
    o = running["outputs"]["nmea"]
    assert (o["clients"], o["clients_accepted"], o["clients_dropped"]) == (1, 2, 1)
    assert "not reading" in o["last_client_dropped"]
    text = format_status(running, running["updated_unix_s"])
    assert "1 clients connected (2 accepted, 1 dropped; last: " in text
    events = (tmp_path / "logs" / "events.log").read_text()
    assert events.count("dropped client") == 1 and "not reading" in events
    status = json.loads((tmp_path / "status.json").read_text())  # at the stop
    o = status["outputs"]
    assert (o["nmea"]["clients"], o["nmea"]["clients_dropped"]) == (0, 1)
    # every estimate went out as MAVLink and NMEA; the reader got the whole stream in order
    assert status["filter"]["estimates"] == n
    assert (o["mavlink"]["sent"], o["mavlink"]["withheld"]) == (n, 0)
    assert (o["nmea"]["sent"], o["nmea"]["withheld"]) == (n, 0)
    assert bytes(got) == bytes(server.stream)
    lines = bytes(got).split(b"\r\n")
    assert lines[-1] == b"" and len(lines) - 1 == 5 * n
    assert sum(line.startswith(b"$GPGGA,") for line in lines) == n
    # the stalled client got a prefix of the same stream, then the close
    assert 0 < len(stalled_got) < len(got) and bytes(got).startswith(bytes(stalled_got))
    # MAVLink went on while the server held bytes for the stalled client, and after the drop
    assert sum(1 for b in during_stall if b > 0) >= 10
    assert mav.sent == n and after_drop["frames"] > 20
    # frames paced by the outputs are never dropped: no overload
    assert status["frames"]["dropped_overload"] == 0 and status["frames"]["overloaded"] is False
    assert "overloaded" not in events
