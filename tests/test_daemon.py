"""`vispos daemon` end to end, as a subprocess, on a simulated recording and video files.

One simulated short scenario (3 s at 5 fps, `vispos simulate --scenario short`) is made
per module and written as two MJPG video files. The daemon sends MAVLink to a UDP port
read here with pymavlink, pings a fake $NOTIFY_SOCKET, loses its right camera (the file
renamed away) and gets it back, reports it in `vispos status --json`, and stops on SIGTERM
with rc 0 and complete logs. A second run plays a recording with a corrupt image and a
2 s gap in its timestamps (a stall), reopens its logs on SIGHUP, stops recording at the
disk-space guard, and exits by itself when the recording ends.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from vispos.io.sources import RecordingSource, read_truth
from vispos.records import StereoFrame
from vispos.rig_json import config_from_rig_json

ROOT = Path(__file__).resolve().parents[1]
VISPOS = [sys.executable, "-m", "vispos.cli"]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"}


@pytest.fixture(scope="module")
def short_rec(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("short") / "rec"
    subprocess.run([*VISPOS, "simulate", "--scenario", "short", "--quiet", "--workers", "1",
                    str(out)], check=True, env=ENV, capture_output=True, timeout=120)
    return out


@pytest.fixture(scope="module")
def videos(short_rec, tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("videos")
    out = {}
    for side in ("left", "right"):
        files = sorted((short_rec / side).glob("*.png"))
        first = cv2.imread(str(files[0]))
        path = d / f"{side}.avi"
        w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5.0,
                            (first.shape[1], first.shape[0]))
        for f in files:
            w.write(cv2.imread(str(f)))
        w.release()
        out[side] = path
    return out


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _write_config(rec: Path, path: Path, daemon: dict, mavlink_url: str | None = None) -> Path:
    base: dict = {"daemon": daemon}
    if mavlink_url:
        base["outputs"] = {"mavlink": {"url": mavlink_url}}
    else:
        base["outputs"] = {"mavlink": {"enabled": False}}
    cfg = config_from_rig_json(json.loads((rec / "rig.json").read_text()), base=base)
    path.write_text(yaml.safe_dump(cfg.model_dump(mode="json", exclude_none=True)))
    return path


class Collector(threading.Thread):
    """Collects datagrams from a socket in the background."""

    def __init__(self, recv):
        super().__init__(daemon=True)
        self.recv = recv
        self.items: list = []
        self.running = True

    def run(self) -> None:
        while self.running:
            item = self.recv()
            if item is not None:
                self.items.append((time.time(), item))


def _notify_socket(path: Path) -> tuple[socket.socket, Collector]:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(0.2)

    def recv():
        try:
            return s.recv(4096).decode()
        except TimeoutError:
            return None
        except OSError:  # closed at the end of the test
            c.running = False
            return None

    c = Collector(recv)
    c.start()
    return s, c


def _mavlink_receiver(port: int) -> Collector:
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)

    def recv():
        m = conn.recv_match(type=["VISION_POSITION_ESTIMATE", "HEARTBEAT"], blocking=True,
                            timeout=0.2)
        return m

    c = Collector(recv)
    c.conn = conn  # to answer as the autopilot (udpin replies to the daemon's address)
    c.start()
    return c


def _wait(pred, timeout_s: float, what: str, proc=None, log: Path | None = None):
    end = time.time() + timeout_s
    while time.time() < end:
        v = pred()
        if v:
            return v
        if proc is not None and proc.poll() is not None:
            break
        time.sleep(0.1)
    tail = log.read_text()[-3000:] if log is not None and log.exists() else ""
    pytest.fail(f"timed out waiting for {what}; daemon output:\n{tail}")


def _status(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _status_cli(path: Path) -> tuple[int, dict]:
    r = subprocess.run([*VISPOS, "status", "--json", "--file", str(path)], env=ENV,
                       capture_output=True, text=True, timeout=30)
    return r.returncode, json.loads(r.stdout)


def _jsonl(path: Path) -> list[dict]:
    # every line must be complete JSON: a torn last line fails here
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_daemon_video_files_mavlink_camera_loss_and_sigterm(tmp_path, short_rec, videos):
    vids = tmp_path / "vids"
    vids.mkdir()
    for p in videos.values():
        shutil.copy(p, vids / p.name)
    port = _free_udp_port()
    cfg = _write_config(short_rec, tmp_path / "daemon.yaml", {
        "sources": {"left": {"kind": "file", "location": "vids/left.avi", "loop": True},
                    "right": {"kind": "file", "location": "vids/right.avi", "loop": True}},
        "logs": {"dir": "logs"}, "status_file": "run/status.json", "status_period_s": 0.25,
        "reconnect_first_s": 0.2, "reconnect_max_s": 0.5,
        "record": {"enabled": True, "dir": "rec", "every_n_frames": 6, "min_free_mb": 0},
        "camera_processes": "on",
    }, mavlink_url=f"udp:127.0.0.1:{port}")
    status_file = tmp_path / "run" / "status.json"
    sock, notes = _notify_socket(tmp_path / "notify.sock")
    mav = _mavlink_receiver(port)
    out = tmp_path / "daemon.out"
    env = {**ENV, "NOTIFY_SOCKET": str(tmp_path / "notify.sock"), "WATCHDOG_USEC": "1500000"}
    with out.open("w") as fh:
        proc = subprocess.Popen([*VISPOS, "daemon", "--config", str(cfg)], stdout=fh,
                                stderr=subprocess.STDOUT, env=env, cwd=tmp_path)
    try:
        _wait(lambda: any("READY=1" in m for _, m in notes.items), 60, "READY=1", proc, out)

        def vpe():
            return [m for _, m in mav.items if m.get_type() == "VISION_POSITION_ESTIMATE"]
        _wait(lambda: len(vpe()) >= 5, 30, "5 VISION_POSITION_ESTIMATE", proc, out)
        # the autopilot (system 1) answers with ATTITUDE: the daemon feeds it to the filter
        mav.conn.mav.srcSystem, mav.conn.mav.srcComponent = 1, 1
        for k in range(10):
            mav.conn.mav.attitude_send(1000 + 50 * k, 0.01, -0.01, 0.02, 0.0, 0.0, 0.0)
            time.sleep(0.05)
        st = _wait(lambda: (lambda s: s if s and s["attitude"]["samples"] >= 5 else None)(
            _status(status_file)), 20, "link ATTITUDE fused", proc, out)
        assert st["attitude"]["source"] == "mavlink ATTITUDE"
        # the right camera's images detected in a process of its own (camera_process.py)
        st = _wait(lambda: (lambda s: s if s and s["camera_processes"]["right"]["frames"] > 0
                            else None)(_status(status_file)), 60, "camera process", proc, out)
        child = st["camera_processes"]["right"]
        assert child["state"] == "running" and child["failures"] == 0
        assert child["pid"] not in (None, proc.pid)
        # positions where the simulated vessel was (truth.csv, independent of the daemon)
        truth = read_truth(short_rec / "truth.csv")
        for m in vpe():
            assert truth[:, 1].min() - 0.3 < m.x < truth[:, 1].max() + 0.3
            assert truth[:, 2].min() - 0.3 < m.y < truth[:, 2].max() + 0.3

        # the right camera vanishes: retried with backoff, the left one goes on (mono)
        os.rename(vids / "right.avi", vids / "right.avi.gone")
        _wait(lambda: (_status(status_file) or {}).get("cameras", {}).get("right", {})
              .get("state") == "reconnecting", 20, "right camera reconnecting", proc, out)
        t_down = time.time()
        rc, st = _status_cli(status_file)
        assert st["running"] is True and rc == 3  # running, degraded
        assert st["cameras"]["right"]["state"] == "reconnecting"
        assert "no video file" in st["cameras"]["right"]["last_error"]
        assert any(p.startswith("camera right down") for p in st["problems"])
        assert st["cameras"]["left"]["state"] == "streaming"
        n_before = len(vpe())
        _wait(lambda: (_status(status_file) or {}).get("frames", {}).get("mono_left", 0) >= 5,
              20, "mono frames from the left camera", proc, out)
        _wait(lambda: len(vpe()) >= n_before + 3, 20, "MAVLink while the right camera is down",
              proc, out)
        os.rename(vids / "right.avi.gone", vids / "right.avi")
        st = _wait(lambda: (lambda s: s if s and s["cameras"]["right"]["state"] == "streaming"
                            and s["cameras"]["right"]["reconnects"] >= 1 else None)(
            _status(status_file)), 20, "right camera back", proc, out)
        t_up = time.time()
        assert st["cameras"]["right"]["attempts"] == 0
        lat = st["latency_s"]["capture_to_message"]
        assert lat["n"] > 0 and 0.0 < lat["median"] <= lat["p99"]
        assert st["outputs"]["mavlink"]["sent"] >= n_before
        n_stereo = st["frames"]["stereo"]
        _wait(lambda: (_status(status_file) or {}).get("frames", {}).get("stereo", 0)
              >= n_stereo + 3, 20,
              "stereo frames again", proc, out)
        _wait(lambda: any("WATCHDOG=1" in m for _, m in notes.items), 10, "WATCHDOG=1", proc, out)

        t_term = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        # the daemon's goal is 2 s; the bound here is loose for a loaded test machine
        rc = proc.wait(timeout=10)
        stop_s = time.monotonic() - t_term
    finally:
        if proc.poll() is None:
            proc.kill()
        mav.running = notes.running = False
        sock.close()
    assert rc == 0, out.read_text()[-2000:]
    print(f"daemon stopped {stop_s:.2f} s after SIGTERM")
    assert any("STOPPING=1" in m for _, m in notes.items)

    logs = tmp_path / "logs"
    final = _status(status_file)
    assert final["state"] == "stopped"
    assert final["camera_processes"]["right"]["state"] == "stopped"
    with pytest.raises(ProcessLookupError):
        os.kill(child["pid"], 0)  # the child went with the daemon
    lines = _jsonl(logs / "fixes.jsonl")
    fixes = [x for x in lines if "method" in x]  # not the attitude / frame lines
    # the link's ATTITUDE and one frame line per processed frame are logged (replayable)
    assert any("attitude" in x for x in lines) and any("frame" in x for x in lines)
    nav = _jsonl(logs / "filtered.jsonl")
    estimates = [r for r in nav if "gate" not in r]
    assert len(estimates) == final["filter"]["estimates"] > 0  # all flushed
    assert len([r for r in nav if "gate" in r]) > 0
    # while the right camera was away the fixes came from the left one alone
    while_down = {f["method"] for f in fixes if t_down + 0.3 < f["t_s"] < t_up - 0.5}
    assert while_down and while_down <= {"mono_left", "multi"}
    assert "stereo" in {f["method"] for f in fixes if f["t_s"] > t_up}
    events = (logs / "events.log").read_text()
    assert "camera right: no video file" in events and "camera right: back" in events
    assert "stopped in" in events.splitlines()[-1]

    # the frame recording is a recording (docs/formats.md) that `vispos run` can read
    (recdir,) = list((tmp_path / "rec").iterdir())
    rows = list(RecordingSource(recdir))
    assert rows and all(r.error is None for r in rows)
    assert rows[0].left.shape == (1024, 1280)
    assert (recdir / "rig.json").is_file()


def test_daemon_recording_corrupt_frame_stall_sighup_disk_guard(tmp_path, short_rec):
    rec = tmp_path / "rec"
    shutil.copytree(short_rec, rec)
    # three corrupt left images: a reader that falls behind on a loaded machine skips
    # late frames (as a camera driver would), so one of them may never be read
    for k in (4, 6, 8):
        (rec / "left" / f"{k:06d}.png").write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    with (rec / "frames.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    for r in rows[10:]:  # a 2 s hole in the capture times: a stall
        for k in ("t_left_s", "t_right_s"):
            r[k] = f"{float(r[k]) + 2.0:.6f}"
    with (rec / "frames.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    cfg = _write_config(rec, tmp_path / "daemon.yaml", {
        "sources": {"left": {"kind": "recording", "location": "rec"},
                    "right": {"kind": "recording", "location": "rec"}},
        "logs": {"dir": "logs"}, "status_file": "status.json", "status_period_s": 0.2,
        "stall_timeout_s": 0.8,
        "record": {"enabled": True, "dir": "out", "min_free_mb": 1e12},
    })
    out = tmp_path / "daemon.out"
    logs = tmp_path / "logs"
    status_file = tmp_path / "status.json"
    with out.open("w") as fh:
        proc = subprocess.Popen([*VISPOS, "daemon", "--config", str(cfg), "--no-mavlink"],
                                stdout=fh, stderr=subprocess.STDOUT, env=ENV, cwd=tmp_path)
    try:
        _wait(lambda: (logs / "fixes.jsonl").is_file() and (logs / "fixes.jsonl").stat().st_size,
              60, "first fixes", proc, out)
        os.rename(logs / "fixes.jsonl", logs / "fixes.moved.jsonl")
        proc.send_signal(signal.SIGHUP)
        stalled = _wait(lambda: (lambda s: s if s and s["health"] == "stalled" else None)(
            _status(status_file)), 20, "health stalled", proc, out)
        assert any(p.startswith("stalled: no frame for") for p in stalled["problems"])
        rc = proc.wait(timeout=30)  # the recording (no loop) ends: the daemon exits by itself
    finally:
        if proc.poll() is None:
            proc.kill()
    assert rc == 0, out.read_text()[-2000:]
    final = _status(status_file)
    assert final["state"] == "stopped"
    left, right = final["cameras"]["left"], final["cameras"]["right"]
    assert 1 <= left["corrupt"] <= 3 and right["corrupt"] == 0
    assert left["corrupt"] + left["skipped_late"] >= 1
    assert "corrupt frame: unreadable image left/0000" in left["last_error"]
    assert final["frames"]["mono_right"] >= 1  # a corrupt left image's partner went on alone
    assert final["frames"]["stereo"] >= 6 and final["frames"]["bad"] == 0
    assert final["recording"]["state"] == "stopped"
    assert "daemon.record.min_free_mb" in final["recording"]["stopped_reason"]
    moved, after = _jsonl(logs / "fixes.moved.jsonl"), _jsonl(logs / "fixes.jsonl")
    assert moved and after  # SIGHUP: the renamed file closed, a new one opened
    assert max(f["t_s"] for f in moved if "t_s" in f) <= min(f["t_s"] for f in after if "t_s" in f)
    # the recording's attitude.csv went to the filter with the frames, logged for replay
    att = [r["attitude"]["t_s"] for r in moved + after if "attitude" in r]
    assert len(att) == final["attitude"]["samples"] > 10 and att == sorted(att)
    events = (logs / "events.log").read_text()
    for text in ("SIGHUP: logs reopened", "stalled: no frame for", "stall over",
                 "recording stopped", "all sources ended"):
        assert text in events, text
    assert not list((tmp_path / "out").glob("*/left/*.png"))


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="/dev/full (Linux) stands for a full disk")
def test_daemon_with_a_full_disk_keeps_sending_positions(tmp_path, short_rec):
    """Issue 25: the log directory's disk is full (fixes.jsonl is /dev/full: every write
    fails with ENOSPC). The daemon runs to the end of the recording, MAVLink estimates keep
    going out, the status says the logs are not written and how many frames were lost, and
    events.log says so once, not once per frame."""
    port = _free_udp_port()
    rx = _mavlink_receiver(port)  # started
    cfg = _write_config(short_rec, tmp_path / "daemon.yaml", {
        "sources": {"left": {"kind": "recording", "location": str(short_rec)},
                    "right": {"kind": "recording", "location": str(short_rec)}},
        "logs": {"dir": "logs"}, "status_file": "status.json", "status_period_s": 0.2,
    }, mavlink_url=f"udp:127.0.0.1:{port}")
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "fixes.jsonl").symlink_to("/dev/full")
    out = tmp_path / "daemon.out"
    with out.open("w") as fh:
        proc = subprocess.Popen([*VISPOS, "daemon", "--config", str(cfg)], stdout=fh,
                                stderr=subprocess.STDOUT, env=ENV, cwd=tmp_path)
    try:
        rc = proc.wait(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
        rx.running = False
    assert rc == 0, out.read_text()[-2000:]
    final = _status(tmp_path / "status.json")
    assert final["logs"]["writing"] is False and final["logs"]["frames_lost"] >= 5
    assert final["logs"]["fixes_lines"] == 0
    vpe = [m for _, m in rx.items if m.get_type() == "VISION_POSITION_ESTIMATE"]
    assert len(vpe) >= 5  # positions went out all along
    events = (tmp_path / "logs" / "events.log").read_text()
    assert events.count("log write failed") == 1, events


def test_daemon_config_errors_are_one_line(tmp_path, short_rec, capsys):
    from vispos.cli import main

    rig = json.loads((short_rec / "rig.json").read_text())
    no_daemon = tmp_path / "a.yaml"
    no_daemon.write_text(yaml.safe_dump(config_from_rig_json(rig).model_dump(
        mode="json", exclude_none=True)))
    assert main(["daemon", "--config", str(no_daemon)]) == 2
    assert "has no daemon section" in capsys.readouterr().err
    bad = yaml.safe_load(no_daemon.read_text())
    bad["daemon"] = {"sources": {"left": {"kind": "webcam", "location": 0}}}
    no_daemon.write_text(yaml.safe_dump(bad))
    assert main(["daemon", "--config", str(no_daemon)]) == 2
    err = capsys.readouterr().err
    assert "daemon.sources.left.kind" in err and "'device'" in err and err.count("\n") == 1


def test_status_when_not_running(tmp_path):
    r = subprocess.run([*VISPOS, "status", "--file", str(tmp_path / "none.json")], env=ENV,
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 1 and "not running" in r.stderr
    stale = {"pid": 2 ** 22 + 12345, "state": "running", "updated_unix_s": time.time() - 60,
             "health": "ok"}
    (tmp_path / "s.json").write_text(json.dumps(stale))
    rc, st = _status_cli(tmp_path / "s.json")
    assert rc == 1 and st["running"] is False


def test_truth_bounds_are_meaningful(short_rec):
    """The position check above would catch a sign or axis error: the track is well off 0."""
    truth = read_truth(short_rec / "truth.csv")
    assert np.all(truth[:, 1] < -4.5)


def test_right_only_frames_give_mono_right_fixes(short_rec):
    """With the left camera down the daemon sends right-only frames: the pipeline makes
    mono_right (and right-only multi) fixes of them and the filter fuses them."""
    from vispos.config import load_config
    from vispos.pipeline import Pipeline

    cfg = load_config(short_rec / "rig.json")
    pipe = Pipeline(cfg, None)
    methods = set()
    est = None
    for f in RecordingSource(short_rec):
        right_only = StereoFrame(f.index, f.t_right_s, None, f.t_right_s, f.right)
        fixes = pipe.vision(right_only)
        assert fixes is not None
        methods |= {x.method for x in fixes}
        est = pipe.fuse(right_only, fixes) or est
    assert methods and methods <= {"mono_right", "multi"} and "mono_right" in methods
    assert pipe.result.bad_frames == 0
    assert est is not None and est.status == "ok"
    truth = read_truth(short_rec / "truth.csv")
    north = np.interp(est.t_s, truth[:, 0], truth[:, 1])
    assert abs(est.p_ned_m[0] - north) < 0.3
