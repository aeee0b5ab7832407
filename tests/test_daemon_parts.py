"""The daemon's parts on their own: pairing, schedules, rotation, notify, recorder guard,
config validation, the systemd unit. No subprocess, no real time waits."""

from __future__ import annotations

import configparser
import copy
import json
import logging
import shlex
import socket
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml

from vispos.config import builtin_config_path, config_from_dict
from vispos.daemon.config import check_daemon_config
from vispos.daemon.health import (
    OVERLOAD_FRACTION,
    OVERLOAD_MIN_FRAMES,
    DropWindow,
    Rolling,
    format_status,
)
from vispos.daemon.logs import FrameRecorder, RotatingJsonl, event_logger
from vispos.daemon.sdnotify import Notifier, watchdog_period_s
from vispos.errors import ConfigError
from vispos.io.capture import Backoff, CapturedImage, FrameQueue, PlaybackClock
from vispos.io.pairing import pair_ready
from vispos.io.playback import Schedule
from vispos.records import StereoFrame

ROOT = Path(__file__).resolve().parents[1]
IMG = np.zeros((4, 4), np.uint8)


def _img(cam, t, arrival=None, bad=False):
    return CapturedImage(cam, 0, t, t if arrival is None else arrival, None if bad else IMG,
                         "corrupt frame: x" if bad else None)


def _queues(maxlen=8):
    cond = threading.Condition()
    return FrameQueue(maxlen, cond), FrameQueue(maxlen, cond)


def test_pairing_by_timestamp_with_skew_limit():
    left, right = _queues()
    for t in (10.0, 10.2, 10.4):
        left.put(_img("left", t))
    for t in (10.003, 10.3, 10.401):  # 3 ms: pair; 10.2 has no partner; 10.3 none either
        right.put(_img("right", t))
    pairs = pair_ready(left, right, now_s=10.41, max_skew_s=0.005, wait_s=0.1)
    assert [p.kind for p in pairs] == ["stereo", "mono_left", "mono_right", "stereo"]
    assert [round(p.t_capture_s, 3) for p in pairs] == [10.0, 10.2, 10.3, 10.4]
    f = pairs[0].frame(7)
    assert f.index == 7 and f.t_left_s == 10.0 and f.t_right_s == 10.003
    r = pairs[2].frame(8)  # right-only: its time is the frame's time
    assert r.left is None and r.t_s == r.t_right_s == 10.3


def test_pairing_waits_for_a_streaming_partner_only():
    left, right = _queues()
    left.put(_img("left", 5.0, arrival=5.0))
    assert pair_ready(left, right, 5.05, 0.005, wait_s=0.1) == []  # partner may still come
    assert [p.kind for p in pair_ready(left, right, 5.11, 0.005, wait_s=0.1)] == ["mono_left"]
    left.put(_img("left", 6.0, arrival=6.0))
    pairs = pair_ready(left, right, 6.0, 0.005, 0.1, right_live=False)  # right is down: no wait
    assert [p.kind for p in pairs] == ["mono_left"]
    right.put(_img("right", 7.0, arrival=7.0))
    assert [p.kind for p in pair_ready(left, right, 7.0, 0.005, 0.1, left_live=False)] == \
        ["mono_right"]


def test_corrupt_images_are_skipped_and_queue_drops_oldest():
    left, right = _queues(maxlen=2)
    left.put(_img("left", 1.0, bad=True))
    right.put(_img("right", 1.0))
    pairs = pair_ready(left, right, 1.2, 0.005, 0.1)
    assert [p.kind for p in pairs] == ["mono_right"]
    for t in (2.0, 2.2, 2.4):
        left.put(_img("left", t))
    assert left.dropped == 1 and left.peek().t_capture_s == 2.2


def test_schedule_joins_live_position_and_skips_when_late():
    now = [100.0]
    clock = PlaybackClock(epoch_s=100.0, clock=lambda: now[0])
    s = Schedule([0.0, 0.2, 0.4, 0.6, 0.8], clock)
    assert s.duration_s == pytest.approx(1.0)
    now[0] = 102.45  # pass 2, between frames 2 and 3
    s.join()
    assert (s.pass_n, s.k) == (2, 3) and s.due_s() == pytest.approx(102.6)
    now[0] = 102.95  # late: frame 3 (102.6) and 4 (102.8) are due; read the newest
    assert s.wait_and_skip(threading.Event()) == 1
    now[0] = 102.99
    s.join()
    assert (s.pass_n, s.k) == (3, 0)


def test_a_recording_source_counts_frames_like_a_camera_that_kept_running(tmp_path):
    """The frame counter (the pipeline's frame index) of a played recording is the frame's
    number in the looping playback: frames skipped by a late read, and those missed while
    the source reopened at a loop's end, leave gaps, so the frame-time check still
    predicts every frame's time (with a count of frames read it saw clock jumps)."""
    from fakerec import ClockStop, left_recording

    from vispos.daemon.config import SourceConfig
    from vispos.io.capture import RecordingSide

    left_recording(tmp_path, [IMG] * 5)  # 5 frames 0.2 s apart: a pass is 1 s
    now = [102.25]
    stop = ClockStop(now)  # waiting moves the fake clock on

    src = RecordingSide("left", SourceConfig(kind="recording", location=str(tmp_path), loop=True,
                                             loop_mode="restart"),
                        PlaybackClock(epoch_s=100.0, clock=lambda: now[0]))
    src.open()  # joins pass 2 at frame 2 (due 102.4)
    first = src.read(stop)
    now[0] = 102.85  # late: frames 3 (102.6) and 4 (102.8) are due; the newest is read
    late = src.read(stop)
    assert src.read(stop) is None  # the pass ends; reopened late, it joins pass 3 at frame 2
    now[0] = 103.3
    src.open()
    again = src.read(stop)
    assert [i.seq for i in (first, late, again)] == [2 * 5 + 3, 2 * 5 + 5, 3 * 5 + 3]
    assert [i.t_capture_s for i in (first, late, again)] == pytest.approx([102.4, 102.8, 103.4])
    assert src.skipped_late == 1


def test_overload_is_more_than_two_percent_of_a_windows_frames_dropped_and_ends_without_drops():
    """DropWindow (the daemon's overload warning): 10 s of frames at 10 fps, times given."""
    assert OVERLOAD_FRACTION == 0.02 and OVERLOAD_MIN_FRAMES == 20
    w = DropWindow(10.0)
    t = 1000.0
    for k in range(100):  # 2 of 100 dropped: 2 %, not more
        w.add(t + 0.1 * k, k in (10, 60))
    now = t + 9.95
    assert w.counts(now) == (100, 2)
    assert not w.overloaded(now, False)
    w.add(t + 10.0, True)  # 50 ms later the window holds frames 1..100: 3 of 100 dropped
    assert w.counts(t + 10.05) == (100, 3)
    assert w.overloaded(t + 10.05, False)
    # once overloaded it stays so while any drop is in the window, even below 2 % ...
    assert w.overloaded(t + 16.05, True) and w.counts(t + 16.05) == (40, 1)
    # ... and is over when the last drop has left it (and the window is empty with no frames)
    assert not w.overloaded(t + 20.05, True)
    assert w.counts(t + 21.0) == (0, 0) and not w.overloaded(t + 21.0, True)
    # too few frames to speak of: 5 of 10 dropped is not an overload yet
    few = DropWindow(10.0)
    for k in range(10):
        few.add(t + k, k % 2 == 0)
    assert few.counts(t + 9.0) == (10, 5) and not few.overloaded(t + 9.0, False)


def test_backoff_doubles_to_its_limit_and_resets():
    b = Backoff(0.5, 3.0)
    assert [b.failed() for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    b.reset()
    assert b.failed() == 0.5


def test_rotating_jsonl_by_size_and_age_keeps_n(tmp_path):
    now = [1_800_000_000.0]
    w = RotatingJsonl(tmp_path / "fixes.jsonl", max_bytes=210, max_age_s=60.0, keep_files=2,
                      clock=lambda: now[0])
    for i in range(12):  # ~50 bytes each: rotates every 4 lines
        w.write_many([{"t_s": float(i), "pad": "x" * 30}])
        now[0] += 1.0
    assert w.rotations == 2
    now[0] += 100.0  # age limit
    w.write_many([{"t_s": 99.0}])
    assert w.rotations == 3
    w.close()
    rotated = w.rotated_files()
    assert len(rotated) == 2  # the oldest was deleted
    lines = [json.loads(x) for p in [*rotated, w.path] for x in p.read_text().splitlines()]
    assert [d["t_s"] for d in lines] == [4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 99.0]
    assert rotated[0].name.startswith("fixes.2027") and rotated[0].suffix == ".jsonl"


def test_rotating_jsonl_reopen_after_external_rename(tmp_path):
    w = RotatingJsonl(tmp_path / "f.jsonl", 10**6, 1e9, 3)
    w.write_many([{"a": 1}])
    (tmp_path / "f.jsonl").rename(tmp_path / "f.old")
    w.reopen()
    w.write_many([{"a": 2}])
    w.close()
    assert (tmp_path / "f.old").read_text() == '{"a":1}\n'
    assert (tmp_path / "f.jsonl").read_text() == '{"a":2}\n'


def test_a_second_daemon_logger_takes_the_first_ones_handlers_off_the_bridges(tmp_path):
    """The bridges' warnings (a TCP client dropped) go to the events.log of the daemon that
    runs now, not also to an earlier one's in the same process (they piled up: tests)."""
    bridges = logging.getLogger("vispos.bridges.transports")
    before = list(logging.getLogger("vispos.bridges").handlers)
    logs = []
    for k in range(2):
        (tmp_path / str(k)).mkdir()
        logs.append(event_logger(tmp_path / str(k), 10**6, 2, stderr=False))
    try:
        bridges.warning("TCP server: dropped client x")
        for _, handlers in logs:
            for h in handlers:
                h.flush()
        assert "dropped client" not in (tmp_path / "0" / "events.log").read_text()
        assert "dropped client" in (tmp_path / "1" / "events.log").read_text()
        own = logs[1][1]
        assert [h for h in logging.getLogger("vispos.bridges").handlers if h not in before] == own
    finally:
        for h in logs[1][1]:
            logging.getLogger("vispos.bridges").removeHandler(h)
            h.close()


@pytest.mark.parametrize("abstract", [False, True])
def test_notifier_sends_datagrams(tmp_path, abstract):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    if abstract:
        name = f"vispos-test-{id(s)}"
        s.bind("\0" + name)
        env = {"NOTIFY_SOCKET": "@" + name, "WATCHDOG_USEC": "4000000"}
    else:
        s.bind(str(tmp_path / "n.sock"))
        env = {"NOTIFY_SOCKET": str(tmp_path / "n.sock"), "WATCHDOG_USEC": "4000000"}
    s.settimeout(2.0)
    n = Notifier(env)
    assert n.enabled and n.watchdog_s == 4.0
    assert n.notify("READY=1") and n.notify("WATCHDOG=1")
    assert [s.recv(100), s.recv(100)] == [b"READY=1", b"WATCHDOG=1"]
    s.close()
    n.close()


def test_notifier_without_systemd_is_a_no_op():
    n = Notifier({})
    assert not n.enabled and n.notify("READY=1") is False and n.watchdog_s is None
    assert Notifier({"NOTIFY_SOCKET": "/nonexistent/sock"}).notify("READY=1") is False
    assert watchdog_period_s({"WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}) is None


def test_recorder_disk_guard_stops_recording_not_the_caller(tmp_path):
    free = [5e9]
    events = []
    r = FrameRecorder(tmp_path, {"rig": 1}, min_free_mb=1000.0, every_n=1, queue_frames=4,
                      on_event=events.append, free_bytes=lambda p: free[0])
    r.start()
    img = np.full((8, 8), 200, np.uint8)
    r.put(StereoFrame(0, 1.0, img, 1.001, img))
    _until(lambda: r.frames == 1)
    free[0] = 0.5e9
    r.put(StereoFrame(1, 1.2, img, 1.2, img))
    _until(lambda: r.state == "stopped")
    r.put(StereoFrame(2, 1.4, img, 1.4, img))  # ignored, no error
    r.stop()
    r.join(2)
    assert r.frames == 1 and "500 MB free" in r.stopped_reason and "< 1000 MB" in r.stopped_reason
    assert any("recording stopped" in e for e in events)
    rows = (r.dir / "frames.csv").read_text().splitlines()
    assert rows == ["index,t_left_s,t_right_s,left,right",
                    "0,1.000000,1.001000,left/000000.png,right/000000.png"]


def _until(pred, n=200):
    import time

    for _ in range(n):
        if pred():
            return
        time.sleep(0.01)
    raise AssertionError("condition not reached")


@pytest.fixture(scope="module")
def thesis_dict():
    return yaml.safe_load(builtin_config_path("thesis").read_text())


def _err(d) -> str:
    with pytest.raises(ConfigError) as exc:
        config_from_dict(d, "t.yaml")
    return str(exc.value)


def test_daemon_config_documented_example_and_errors(thesis_dict):
    cfg = config_from_dict(thesis_dict)
    assert cfg.daemon.sources.left.kind == "device" and cfg.daemon.logs.keep_files == 30
    d = copy.deepcopy(thesis_dict)
    d["daemon"]["sources"]["left"] = {"kind": "device", "location": "video0"}
    assert "daemon.sources.left" in _err(d) and "/dev/" in _err(d)
    d["daemon"]["sources"]["left"] = {"kind": "url", "location": "ftp://cam"}
    assert "rtsp://" in _err(d)
    d["daemon"]["sources"]["left"] = {"kind": "device", "location": 0, "loop": True}
    assert "loop: only for kind file or recording" in _err(d)
    d["daemon"]["sources"]["left"] = {"kind": "gstreamer", "location": "v4l2src ! fakesink"}
    assert "appsink" in _err(d)
    d["daemon"]["sources"]["left"] = {"kind": "file", "location": "a.avi", "fps": -1}
    assert "daemon.sources.left.fps" in _err(d)
    d = copy.deepcopy(thesis_dict)
    d["daemon"]["logs"]["max_size_mb"] = 3
    assert "daemon.logs.max_size_mb: unknown key" in _err(d)
    d = copy.deepcopy(thesis_dict)
    del d["cameras"]["right"], d["stereo"]
    mono = config_from_dict(d)
    with pytest.raises(ConfigError, match="daemon.sources.right: given, but the rig is mono"):
        check_daemon_config(mono)


def test_unit_file_is_a_notify_service_for_an_unprivileged_user():
    from vispos.cli import _parser

    ini = configparser.ConfigParser(strict=False, interpolation=None)
    ini.optionxform = str
    ini.read(ROOT / "systemd" / "vispos.service")
    svc = ini["Service"]
    assert svc["Type"] == "notify" and svc["Restart"] == "on-failure"
    assert float(svc["WatchdogSec"]) > 0 and svc["User"] not in ("root", "0")
    argv = shlex.split(svc["ExecStart"])
    assert argv[0].endswith("/vispos")
    args = _parser().parse_args(argv[1:])
    assert args.command == "daemon" and args.config
    # the defaults of the daemon section are the directories systemd makes for the service
    from vispos.daemon.config import DaemonConfig, DaemonLogsConfig

    assert DaemonConfig.model_fields["status_file"].default.startswith(
        "/run/" + svc["RuntimeDirectory"] + "/")
    assert DaemonLogsConfig.model_fields["dir"].default == "/var/log/" + svc["LogsDirectory"]


def test_rolling_stats_and_status_text():
    r = Rolling(100)
    for v in range(1, 101):
        r.add(v / 1000.0)
    s = r.summary()
    assert s["n"] == 100 and s["median"] == pytest.approx(0.0505) and s["p99"] > 0.099
    text = format_status({"pid": 1, "state": "running", "health": "degraded",
                          "updated_unix_s": 10.0, "uptime_s": 5.0,
                          "cameras": {"right": {"state": "reconnecting", "fps": 0.0, "frames": 3,
                                                "dropped": 0, "skipped_late": 0, "corrupt": 0,
                                                "reconnects": 0, "last_error": "gone",
                                                "source": "file x"}},
                          "problems": ["camera right down: gone (attempt 2)"]}, now_s=11.0)
    assert "camera right reconnecting" in text.replace("  ", " ").replace("  ", " ")
    assert "! camera right down: gone (attempt 2)" in text


class _FakeCap:
    def __init__(self, ms):
        self.ms = list(ms)

    def get(self, prop):
        return self.ms.pop(0)


def test_stream_timestamps_anchor_on_the_smallest_delay_and_fall_back():
    from vispos.daemon.config import SourceConfig
    from vispos.io.capture import VideoSource

    src = VideoSource("left", SourceConfig(kind="url", location="rtsp://cam/x"), PlaybackClock())
    # pts 0.0, 0.1, 0.2 s arriving with 50, 30, 40 ms of delay after t=1000 s
    src.cap = _FakeCap([0.0 + 1e-9, 100.0, 200.0, 0.0, 300.0])
    t0 = src._driver_time(1000.05)
    assert t0 == pytest.approx(1000.05)  # first frame: its delay is all we know
    t1 = src._driver_time(1000.13)  # smaller delay (30 ms): the anchor moves
    assert t1 == pytest.approx(1000.13)
    t2 = src._driver_time(1000.24)  # 40 ms delay: timed by the 30 ms anchor
    assert t2 == pytest.approx(1000.23)
    t3 = src._driver_time(1000.30)  # no timestamp (0): arrival time, counted
    assert t3 == pytest.approx(1000.30) and src.timestamp_fallbacks == 1
    t4 = src._driver_time(1000.34)  # pts 0.3 -> 1000.33
    assert t4 == pytest.approx(1000.33)
    arrival = SourceConfig(kind="device", location=0, timestamps="arrival")
    assert VideoSource("left", arrival, PlaybackClock())._driver_time(5.0) == 5.0


def test_recording_attitude_follows_the_frame_schedule_and_loops():
    from vispos.io.playback import ScheduledAttitude
    from vispos.records import AttitudeSample

    samples = [AttitudeSample(1000.0 + dt, 0.1, 0.0, 0.0, 0.0, 0.0, 0.0) for dt in (0.0, 0.5, 1.0)]
    att = ScheduledAttitude(samples, t0_s=1000.0, duration_s=1.5,
                            clock=PlaybackClock(epoch_s=100.0, clock=lambda: 0.0), loop=True)
    assert [a.t_s for a in att.until(100.0)] == [100.0]
    assert [a.t_s for a in att.until(100.6)] == [100.5]
    assert [a.t_s for a in att.until(101.6)] == [101.0, 101.5]  # the second pass begins
    assert att.until(101.6) == []  # each sample once
    late = ScheduledAttitude(samples, 1000.0, 1.5, PlaybackClock(100.0, lambda: 0.0), loop=False)
    assert [a.t_s for a in late.until(104.2, history_s=0.3)] == [104.0]  # joins pass 2
    assert late.until(110.0) == []  # no loop: the stream ends with the recording


def test_unreachable_stream_is_retried_with_backoff():
    from vispos.daemon.config import SourceConfig
    from vispos.io.capture import CaptureThread, VideoSource

    events = []
    stop = threading.Event()
    src = VideoSource("right", SourceConfig(kind="url", location="rtsp://127.0.0.1:1/none"),
                      PlaybackClock())
    q, _ = _queues()
    t = CaptureThread(src, q, stop, Backoff(0.05, 0.1), on_event=events.append)
    t.start()
    _until(lambda: t.attempts >= 3, n=1000)
    assert t.state == "reconnecting"
    stop.set()
    t.join(5)
    assert not t.is_alive() and t.state == "stopped" and t.frames == 0
    assert "cannot open url rtsp://127.0.0.1:1/none" in t.last_error
    assert len([e for e in events if "retrying with backoff" in e]) == 1  # logged once, not per try


class _FullDisk:
    """A file handle on a disk that fills up: after ``room`` bytes a write puts what fits on
    disk and raises ENOSPC (as a real full disk does to a buffered writer), until ``room``
    is raised again."""

    def __init__(self, fh, room: int):
        self.fh, self.room = fh, room
        self.closed = False

    def write(self, text: str) -> int:
        if len(text) > self.room:
            self.fh.write(text[: max(self.room, 0)])
            self.fh.flush()
            self.room = 0
            raise OSError(28, "No space left on device")
        self.room -= len(text)
        return self.fh.write(text)

    def flush(self):
        self.fh.flush()

    def close(self):
        self.closed = True
        self.fh.close()

    def tell(self):
        return self.fh.tell()

    def fileno(self):
        return self.fh.fileno()


def test_a_full_disk_loses_whole_batches_only_and_the_log_replays(tmp_path):
    """Issue 25: the disk fills mid-write. The batch that did not fit raises (the daemon
    counts it and goes on) and leaves no half line behind; once there is room again the
    next batches follow whole lines, and the file reads back line by line."""
    import errno
    import json

    w = RotatingJsonl(tmp_path / "fixes.jsonl", 10**6, 1e9, 3)
    w.write_many([{"t_s": 1.0, "k": "a" * 20}])
    w._fh = _FullDisk(w._fh, room=30)
    with pytest.raises(OSError) as exc:
        w.write_many([{"t_s": 2.0, "k": "b" * 40}, {"t_s": 2.1, "k": "c"}])
    assert exc.value.errno == errno.ENOSPC and w.failed_writes == 1
    w.write_many([{"t_s": 3.0, "k": "d"}])  # space again (the handle was reopened)
    w.close()
    lines = (tmp_path / "fixes.jsonl").read_text().splitlines(keepends=True)
    assert all(ln.endswith("\n") for ln in lines)
    assert [json.loads(ln)["t_s"] for ln in lines] == [1.0, 3.0]
    assert w.lines == 2


def test_a_frames_background_search_starts_once_its_estimate_is_out(monkeypatch):
    """The vision thread starts the ROI tracker's background search due in frame k after the
    outputs have sent frame k's estimate (Daemon._fused), not beside the frame's own vision,
    fusion and send; at once where a next frame waits for vision; if neither comes, after
    BACKGROUND_WAIT_S; with nothing due it does not wait at all. (The waits that must end
    by an event run with an hour's limit in a thread: a wait for the limit would show as a
    thread still alive, not as a timing.)"""
    import types

    from vispos.daemon import runner

    class Finder:
        background_due = True

        def __init__(self, d):
            self.d, self.started = d, []

        def start_background(self):
            self.started.append(self.d.fused_seq)

    d = types.SimpleNamespace(fcond=threading.Condition(), fused_seq=-1, stop_event=threading.Event(),
                              vqueue=[])
    d._fused = types.MethodType(runner.Daemon._fused, d)
    pipe = types.SimpleNamespace(finder=Finder(d))

    def start(seq):
        t = threading.Thread(target=runner.Daemon._start_background, args=(d, pipe, seq), daemon=True)
        t.start()
        return t

    monkeypatch.setattr(runner, "BACKGROUND_WAIT_S", 3600.0)
    t = start(3)
    assert not pipe.finder.started  # waiting for frame 3's estimate
    d._fused(3)  # sent
    t.join(10.0)
    assert not t.is_alive() and pipe.finder.started == [3]
    d.vqueue.append("the next frame")  # a frame waits for vision: frame 8's estimate not awaited
    t = start(8)
    t.join(10.0)
    assert not t.is_alive() and pipe.finder.started == [3, 3]
    d.vqueue.clear()
    monkeypatch.setattr(runner, "BACKGROUND_WAIT_S", 0.01)
    runner.Daemon._start_background(d, pipe, 9)  # frame 9's estimate never comes: started anyway
    assert pipe.finder.started == [3, 3, 3]
    pipe.finder.background_due = False
    runner.Daemon._start_background(d, pipe, 10)
    assert pipe.finder.started == [3, 3, 3]
