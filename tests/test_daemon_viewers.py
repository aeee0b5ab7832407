"""The daemon for people watching (vispos/daemon/viewers.py): MCAP files beside its logs,
rotated, each one complete; ROS 2 bags likewise; the live view; a slow writer never holds
the filter. What was written is read back with the independent readers (tests/mcapread.py:
the MCAP reference reader; rosbags; tests/foxglove_ws.py: a WebSocket viewer of our own on
``websockets``), never with our writers. No timing is asserted."""

from __future__ import annotations

import copy
import json
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from foxglove_ws import Viewer
from mcapread import FOXGLOVE_TOPICS, assert_pose_is, read_mcap
from test_daemon import ENV, VISPOS, _status, _wait, _write_config, short_rec  # noqa: F401

from vispos.config import builtin_config_path, config_from_dict, load_config
from vispos.daemon.health import format_status
from vispos.daemon.viewers import RotatingRecorder, ViewerThread
from vispos.errors import ConfigError, VisposError
from vispos.records import StereoFrame

TOPICS = FOXGLOVE_TOPICS


@pytest.fixture(scope="module")
def watched_daemon(tmp_path_factory, short_rec):  # noqa: F811
    """`vispos daemon --recording DIR --loop` with daemon.mcap (rotated at 0.3 MB, images of
    every frame at full size, uncompressed: several files in one pass) and daemon.ros2_bag
    (rotated by age), serving the live view on a free port; a viewer reads it from the
    start; SIGTERM once two MCAP files were finished and the viewer has poses."""
    tmp = tmp_path_factory.mktemp("viewers")
    cfg = _write_config(short_rec, tmp / "daemon.yaml", {
        "sources": {"left": {"kind": "recording", "location": str(short_rec)}},
        "logs": {"dir": "logs"}, "status_file": "status.json", "status_period_s": 0.2,
        "mcap": {"enabled": True, "max_file_mb": 0.3},
        "ros2_bag": {"enabled": True, "max_file_age_s": 1.0},
    })
    data = yaml.safe_load(cfg.read_text())
    data["outputs"]["mcap"] = {"compression": "none", "images": {
        "every_n_frames": 1, "max_side_px": 16384, "jpeg_quality": 95}}
    data["outputs"]["live_view"] = {"images": {"every_n_frames": 1},
                                    "max_image_rate_hz": 1000.0}
    cfg.write_text(yaml.safe_dump(data))
    out = tmp / "daemon.out"
    status_file = tmp / "status.json"
    with out.open("w") as fh:
        proc = subprocess.Popen([*VISPOS, "daemon", "--config", str(cfg), "--recording",
                                 str(short_rec), "--loop", "--no-mavlink", "--live-port", "0"],
                                stdout=fh, stderr=subprocess.STDOUT, env=ENV, cwd=tmp)
    got, reader = {}, None
    try:
        st = _wait(lambda: (lambda s: s if s and "live_view" in s.get("viewers", {}) else None)(
            _status(status_file)), 60, "the live view in status.json", proc, out)
        viewer = Viewer(st["viewers"]["live_view"]["url"], set(TOPICS))

        def read():
            got["received"] = viewer.read_until_closed()  # the daemon's stop closes it

        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        _wait(lambda: (lambda s: s and s["viewers"]["mcap"]["rotations"] >= 2
                       and s["viewers"]["ros2_bag"]["rotations"] >= 1)(_status(status_file)),
              120, "two finished MCAP files and a finished bag", proc, out)
        _wait(lambda: len(viewer.got.on("/pose")) >= 3, 60, "poses at the viewer", proc, out)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
        reader.join(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, out.read_text()[-3000:]
    assert "received" in got, "the viewer was not disconnected at the daemon's stop"
    logs = tmp / "logs"
    nav = [json.loads(x) for x in (logs / "filtered.jsonl").read_text().splitlines()]
    return {"logs": logs, "status": _status(status_file), "got": got["received"],
            "estimates": {round(e["t_s"] * 1e9): e for e in nav if "gate" not in e},
            "out": out.read_text()}


def test_the_daemon_writes_complete_rotated_mcap_files_with_the_channels(watched_daemon):
    logs, st = watched_daemon["logs"], watched_daemon["status"]
    m = st["viewers"]["mcap"]
    files = sorted(logs.glob("vispos.*.mcap"))
    assert not (logs / "vispos.mcap").exists()  # finished and renamed at SIGTERM
    assert not [p for p in files if "unfinished" in p.name]
    assert len(files) == m["rotations"] >= 3  # two by size, one at the stop
    contents = [read_mcap(p) for p in files]  # each has its summary: a complete file
    seen = {}
    for c in contents:
        seen.update(c.schemas)
    assert seen == TOPICS
    # every frame the filter gave the writer is in exactly one file, or counted as dropped
    frames = [t for c in contents for t in c.times("/vispos/status")]
    assert len(frames) == len(set(frames)) == m["frames_written"]
    assert m["frames_written"] + m["frames_dropped"] == m["frames_offered"] > 0
    assert m["frames_failed"] == 0
    kinds = st["frames"]
    assert m["frames_offered"] == kinds["stereo"] + kinds["mono_left"] + kinds["mono_right"]
    # files follow each other in time
    spans = [(min(c.times("/vispos/status")), max(c.times("/vispos/status"))) for c in contents]
    assert all(a[1] < b[0] for a, b in zip(spans, spans[1:], strict=False))


def test_the_mcap_poses_are_the_daemons_filtered_log(watched_daemon):
    est = watched_daemon["estimates"]
    poses = filtered = 0
    for p in sorted(watched_daemon["logs"].glob("vispos.*.mcap")):
        c = read_mcap(p)
        for t_ns, msgs in c.by_time("/pose").items():
            (pose,) = msgs
            assert_pose_is(pose, est[t_ns])
            poses += 1
        for t_ns, msgs in c.by_time("/vispos/filtered").items():
            assert msgs == [est[t_ns]]  # the filtered.jsonl line, value for value
            filtered += 1
    assert poses == filtered > 5
    if watched_daemon["status"]["viewers"]["mcap"]["frames_dropped"] == 0:
        assert poses == len(est)


def test_the_daemon_writes_complete_rotated_ros2_bags(watched_daemon):
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    logs, b = watched_daemon["logs"], watched_daemon["status"]["viewers"]["ros2_bag"]
    bags = sorted(p for p in logs.glob("ros2_bag.*") if p.is_dir())
    assert not (logs / "ros2_bag").exists() and len(bags) == b["rotations"] >= 2
    ts = get_typestore(Stores.ROS2_JAZZY)
    est = watched_daemon["estimates"]
    n = 0
    for bag in bags:
        with Reader(bag) as r:  # metadata.yaml written: a finished bag
            conns = [c for c in r.connections if c.topic == "/vispos/odometry"]
            for conn, t_ns, raw in r.messages(connections=conns):
                odo = ts.deserialize_cdr(raw, conn.msgtype)
                e = est[t_ns]
                # REP-103: ENU x = our east, y = north, z = up
                p = odo.pose.pose.position
                assert [p.x, p.y, p.z] == [e["p_ned_m"][1], e["p_ned_m"][0], -e["p_ned_m"][2]]
                n += 1
    assert n > 5 and b["frames_failed"] == 0
    assert b["frames_written"] + b["frames_dropped"] == b["frames_offered"]
    if b["frames_dropped"] == 0:
        assert n == len(est)  # every filter output of the run, in one bag or another


def test_a_live_viewer_receives_the_daemons_poses(watched_daemon):
    got, est = watched_daemon["got"], watched_daemon["estimates"]
    assert {t: c["schemaName"] for t, c in got.channels.items()} == TOPICS
    poses = got.on("/pose")
    assert len(poses) >= 3
    for t_ns, pose in poses:
        assert_pose_is(pose, est[t_ns])
    assert all(d == est[t] for t, d in got.on("/vispos/filtered"))
    assert got.on("/camera/left/image")  # images every frame, no rate limit to speak of
    lv = watched_daemon["status"]["viewers"]["live_view"]
    assert lv["viewers"] >= 1 and lv["frames_written"] + lv["frames_dropped"] == lv["frames_offered"]


def test_vispos_status_shows_the_viewers(watched_daemon):
    text = format_status(watched_daemon["status"], time.time())
    assert "  live view    ws://127.0.0.1:" in text and "viewer(s)" in text
    assert "  mcap         idle " in text and "files finished" in text
    assert "  ros2_bag     idle " in text
    assert "live view: ws://127.0.0.1:" in watched_daemon["out"]  # in the event log


# --- the parts, in-process ---------------------------------------------------------------------


class _FakeRecorder:
    """Writes one line per frame to its path; ``close`` appends END (a complete file)."""

    def __init__(self, path: Path, fail_on: set[int] = frozenset()):
        self.path, self.fail_on = path, fail_on
        self.path.write_text("")

    def record(self, t_s, fixes, gates, est, frame=None, index=None):
        if index in self.fail_on:
            raise OSError(28, "No space left on device")
        with self.path.open("a") as fh:
            fh.write(f"{index}\n")

    def close(self):
        with self.path.open("a") as fh:
            fh.write("END\n")


def _settings(**kw):
    from vispos.daemon.config import RotatedViewConfig

    return RotatedViewConfig(enabled=True, **kw)


def test_rotation_by_age_finishes_each_file_and_keeps_n(tmp_path):
    now = [1000.0]
    events = []
    r = RotatingRecorder(tmp_path / "vispos.mcap", _FakeRecorder,
                         _settings(max_file_age_s=2.0, keep_files=3), "daemon.mcap",
                         lambda m, level="info": events.append(m), clock=lambda: now[0])
    for i in range(10):  # a frame a second: two frames per file
        r.record(float(i), [], [], None, index=i)
        now[0] += 1.0
    r.close()
    files = r.rotated_files()
    assert r.rotations == 5 and len(files) == 3  # the two oldest deleted
    assert [p.read_text() for p in files] == ["4\n5\nEND\n", "6\n7\nEND\n", "8\n9\nEND\n"]
    assert not r.path.exists() and not events


def test_rotation_by_size_and_a_crashed_runs_file_set_aside(tmp_path):
    (tmp_path / "vispos.mcap").write_text("half a file")
    events = []
    r = RotatingRecorder(tmp_path / "vispos.mcap", _FakeRecorder,
                         _settings(max_file_mb=4e-6), "daemon.mcap",  # 4 bytes
                         lambda m, level="info": events.append((level, m)))
    (left,) = r.rotated_files()
    assert left.name.endswith("-unfinished.mcap") and left.read_text() == "half a file"
    assert events[0][0] == "warning" and "did not stop cleanly" in events[0][1]
    assert "mcap recover" in events[0][1]
    for i in range(6):
        r.record(float(i), [], [], None, index=i)
    r.close()
    done = [p for p in r.rotated_files() if "unfinished" not in p.name]
    assert [p.read_text() for p in done] == ["0\n1\nEND\n", "2\n3\nEND\n", "4\n5\nEND\n"]


def test_a_failing_write_finishes_the_file_and_retries_later(tmp_path):
    now = [0.0]
    r = RotatingRecorder(tmp_path / "vispos.mcap", lambda p: _FakeRecorder(p, {2}),
                         _settings(), "daemon.mcap", clock=lambda: now[0])
    r.record(0.0, [], [], None, index=0)
    r.record(1.0, [], [], None, index=1)
    with pytest.raises(OSError):
        r.record(2.0, [], [], None, index=2)
    assert not r.writing and r.rotated_files()[0].read_text() == "0\n1\nEND\n"
    with pytest.raises(VisposError, match="daemon.mcap: not writing"):
        r.record(3.0, [], [], None, index=3)
    now[0] += 10.0  # past the retry pause
    r.record(4.0, [], [], None, index=4)
    r.close()
    assert [p.read_text() for p in r.rotated_files()][-1] == "4\nEND\n"


def test_a_file_whose_close_fails_is_not_named_finished(tmp_path):
    class _FailingClose(_FakeRecorder):
        def close(self):
            raise OSError(28, "No space left on device")

    r = RotatingRecorder(tmp_path / "vispos.mcap", _FailingClose, _settings(), "daemon.mcap")
    r.record(0.0, [], [], None, index=0)
    with pytest.raises(OSError):
        r.close()
    (left,) = r.rotated_files()
    assert left.name.endswith("-unfinished.mcap") and r.rotations == 0 and not r.finished


class _Blocking:
    """A sink stuck in its first write until released (a hung disk)."""

    def __init__(self):
        self.entered, self.release = threading.Event(), threading.Event()
        self.frames, self.closed = [], False

    def record(self, t_s, fixes, gates, est, frame=None, index=None):
        self.entered.set()
        self.release.wait(30)
        self.frames.append((index, frame is not None))

    def close(self):
        self.closed = True


def test_a_stuck_writer_never_holds_the_caller_drops_are_counted_and_images_stay_on_schedule():
    from vispos.config import ImageStreamConfig

    sink = _Blocking()
    t = ViewerThread("mcap", sink, ImageStreamConfig(every_n_frames=3), queue_frames=4)
    t.start()
    img = np.zeros((4, 4), np.uint8)
    for i in range(20):
        t.record(float(i), [], [], None, frame=StereoFrame(t_left_s=float(i), t_right_s=None,
                                                           left=img, right=None, index=i),
                 index=i)
        if i == 0:
            assert sink.entered.wait(30)  # the writer holds frame 0 and is stuck in it
    # every call returned while the writer was stuck: frame 0 taken, 4 queued, the rest dropped
    assert (t.offered, t.dropped, t.queued) == (20, 15, 4)
    sink.release.set()
    t.stop(time.monotonic() + 30)
    t.join(30)
    assert sink.closed and t.written == 5 and t.written + t.dropped == t.offered
    # images on every 3rd offered frame (0, 3, ..., 18), whatever was dropped
    assert sink.frames == [(0, True), (16, False), (17, False), (18, True), (19, False)]


def test_frames_still_queued_past_the_stop_deadline_are_dropped_and_the_sink_closed():
    from vispos.config import ImageStreamConfig

    sink = _Blocking()
    t = ViewerThread("mcap", sink, ImageStreamConfig(), queue_frames=8)
    t.start()
    for i in range(5):
        t.record(float(i), [], [], None, index=i)
    assert sink.entered.wait(30)
    t.stop(time.monotonic() - 1.0)  # no time left
    t.record(9.0, [], [], None, index=9)  # after the stop: not taken
    sink.release.set()
    t.join(30)
    assert sink.closed and (t.offered, t.written, t.dropped) == (5, 1, 4)


@pytest.fixture(scope="module")
def thesis_dict():
    return yaml.safe_load(builtin_config_path("thesis").read_text())


@pytest.mark.parametrize("key, value, says", [
    ("mcap.max_file_mb", 0, "daemon.mcap.max_file_mb: Input should be greater than 0"),
    ("mcap.keep_files", 0, "daemon.mcap.keep_files: Input should be greater than or equal to 1"),
    ("ros2_bag.max_file_age_s", -5, "daemon.ros2_bag.max_file_age_s: Input should be greater "
                                    "than 0"),
    ("mcap.enabled", "sometimes", "daemon.mcap.enabled: Input should be a valid boolean"),
    ("mcap.dir", "/tmp", "daemon.mcap.dir: unknown key"),
    ("viewer_queue_frames", 0, "daemon.viewer_queue_frames: Input should be greater than or "
                               "equal to 1"),
    ("viewer_queue_frames", 1000, "daemon.viewer_queue_frames: Input should be less than or "
                                  "equal to 256"),
])
def test_a_bad_value_names_the_key_and_what_is_allowed(thesis_dict, key, value, says):
    d = copy.deepcopy(thesis_dict)
    section, _, leaf = key.rpartition(".")
    node = d["daemon"]
    if section:
        node = node.setdefault(section, {})
    node[leaf] = value
    with pytest.raises(ConfigError) as exc:
        config_from_dict(d, "t.yaml")
    assert says in str(exc.value)


def test_the_documented_defaults(thesis_dict):
    d = load_config(builtin_config_path("thesis")).daemon
    assert (d.mcap.enabled, d.mcap.max_file_mb, d.mcap.max_file_age_s, d.mcap.keep_files) == (
        False, 256.0, 3600.0, 16)
    assert d.ros2_bag == d.mcap and d.viewer_queue_frames == 8


def test_a_live_port_in_use_stops_the_daemon_before_it_starts(tmp_path, short_rec, capsys):  # noqa: F811
    from vispos.cli import main

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        rc = main(["daemon", "--recording", str(short_rec), "--no-mavlink", "--live-port",
                   str(port), "--log-dir", str(tmp_path / "logs"),
                   "--status-file", str(tmp_path / "status.json")])
    err = capsys.readouterr().err
    assert rc == 2 and f"outputs.live_view.port {port} on 127.0.0.1: already in use" in err
    assert not (tmp_path / "status.json").exists()  # nothing ran
