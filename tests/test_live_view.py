"""``vispos run --live-view`` (vispos/io/live_view.py, vispos/io/mcap_out.py's recorder with a
live sink), watched by an independent Foxglove WebSocket viewer (tests/foxglove_ws.py:
``websockets`` + the MCAP reference protobuf decoder): the advertised channels are the
MCAP's, the poses the viewer receives are the run's filtered.jsonl, images arrive; a viewer
that never reads neither stops nor changes the run; a port in use and bad options fail
before anything is processed, naming the key. No timing is asserted (bench/live_view.py
measures the frame rate)."""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import threading

import cv2
import numpy as np
import pytest
from foxglove_ws import Viewer
from mcapread import FOXGLOVE_TOPICS, assert_pose_is, read_mcap

from vispos.cli import main
from vispos.config import builtin_config_path, config_with_overrides, load_config
from vispos.errors import ConfigError
from vispos.io.live_view import ImageHandoff, RateLimit
from vispos.io.mcap_out import FoxgloveRecorder

TOPICS = FOXGLOVE_TOPICS
# images on every frame, unthrottled by the clock, so a short run has several
RUN = ["run", "--scenario", "short", "--no-mavlink", "--quiet", "--workers", "1",
       "--live-port", "0", "--set", "outputs.live_view.wait_for_viewer_s=120",
       "--set", "outputs.live_view.images.every_n_frames=1",
       "--set", "outputs.live_view.max_image_rate_hz=1000"]


# `vispos run` with Ctrl-C as a terminal delivers it: a test suite started as a background job
# (`./dev.sh test &`, nohup) passes SIGINT down ignored, and Python then leaves it ignored
# (the Ctrl-C test waited out the whole wait for a viewer and ran the scene to the end)
_WITH_CTRL_C = ("import runpy, signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
                "sys.argv[0] = 'vispos'; runpy.run_module('vispos.cli', run_name='__main__')")


def _start(out, *extra: str) -> tuple[subprocess.Popen, str]:
    """`vispos run` in a process of its own; returns it and the live view's URL (printed
    before the first frame; the run then waits for a viewer)."""
    proc = subprocess.Popen([sys.executable, "-c", _WITH_CTRL_C, *RUN, "--out", str(out), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for line in iter(proc.stdout.readline, ""):
        m = re.match(r"live view: (ws://\S+) ", line)
        if m:
            return proc, m.group(1)
    proc.wait()
    raise AssertionError(f"no live view URL printed: {proc.stderr.read()}")


def _drain(proc: subprocess.Popen, timeout_s: float = 60.0) -> tuple[str, str]:
    """The process's remaining stdout and its stderr once it ended, both pipes read as it
    runs (a full stderr pipe would hold it). Not communicate(): stdout was read from, and
    communicate() reads the pipe past what the text reader has buffered."""
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.append(proc.stderr.read()), daemon=True)
    reader.start()
    out = proc.stdout.read()
    proc.wait(timeout=timeout_s)
    reader.join(timeout_s)
    return out, "".join(err)


def _finish(proc: subprocess.Popen) -> str:
    """The run's remaining stdout, after it ended with status 0."""
    out, err = _drain(proc)
    assert proc.returncode == 0, err
    return out


def _estimates(out) -> list[dict]:
    return [d for d in map(json.loads, (out / "filtered.jsonl").read_text().splitlines())
            if "gate" not in d]


@pytest.fixture(scope="module")
def watched(tmp_path_factory):
    """A short scenario run watched live by a viewer that reads everything."""
    out = tmp_path_factory.mktemp("watched")
    proc, url = _start(out)
    viewer = Viewer(url, set(TOPICS))
    got = viewer.read_until_closed()  # the server stops when the run ends
    stdout = _finish(proc)
    return {"out": out, "got": got, "stdout": stdout, "estimates": _estimates(out),
            "subprotocol": viewer.subprotocol}


def test_the_live_channels_are_the_mcaps(watched):
    assert watched["subprotocol"] == "foxglove.sdk.v1"  # foxglove.websocket.v1 renamed
    assert watched["got"].server_info["capabilities"] == []  # viewers cannot send anything
    ch = watched["got"].channels
    assert {t: c["schemaName"] for t, c in ch.items()} == TOPICS
    assert {t for t, c in ch.items() if c["encoding"] == "json"} == {
        "/vispos/gates", "/vispos/filtered", "/vispos/status"}
    assert {c["encoding"] for t, c in ch.items() if not t.startswith("/vispos/")} == {"protobuf"}


def test_the_viewer_receives_the_runs_poses(watched):
    """Each /pose and /vispos/filtered message is the filtered.jsonl output of its capture
    time; the viewer subscribed before the first frame (wait_for_viewer_s), so it has them
    all but, at most, those of the first frame."""
    est = {round(e["t_s"] * 1e9): e for e in watched["estimates"]}
    poses = watched["got"].on("/pose")
    assert len(poses) >= len(est) - 1 > 5
    for t_ns, pose in poses:
        e = est[t_ns]
        assert pose.timestamp.seconds * 10**9 + pose.timestamp.nanos == t_ns
        assert_pose_is(pose, e)
    filtered = watched["got"].on("/vispos/filtered")
    assert len(filtered) >= len(est) - 1
    assert all(d == est[t] for t, d in filtered)


def test_the_viewer_receives_images_with_their_overlays(watched):
    frames = {round(e["t_s"] * 1e9) for e in watched["estimates"]}
    for cam in ("left", "right"):
        images = watched["got"].on(f"/camera/{cam}/image")
        assert images, cam
        assert len(watched["got"].on(f"/camera/{cam}/annotations")) == len(images)
        for t_ns, img in images:
            assert img.format == "jpeg" and img.frame_id == f"camera_{cam}"
            pixels = cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_UNCHANGED)
            assert pixels is not None and max(pixels.shape[:2]) <= 640
            assert t_ns in frames or t_ns < min(frames)
    # the run's count is what the viewer got: each image handed to the server arrived, but
    # for the last one, which can still be in the server's queue when the run stops it
    # (foxglove-sdk has no flush; on a loaded machine the viewer read 14 of 15)
    sent = re.search(r"1 viewer\(s\); images of (\d+) frames sent", watched["stdout"])
    got = len(watched["got"].on("/camera/left/image"))
    assert sent and int(sent.group(1)) - 1 <= got <= int(sent.group(1)) and got > 1


def test_a_viewer_that_never_reads_neither_stops_nor_changes_the_run(tmp_path, watched):
    """A viewer with a 4 kB receive buffer that subscribes and then reads nothing, the images
    full size on every frame: the run ends, with the same filtered output as the watched
    run, and its MCAP (written beside the live view) is complete."""
    proc, url = _start(tmp_path, "--set", "outputs.live_view.images.max_side_px=16384",
                       "--mcap", str(tmp_path / "run.mcap"))
    stalled = Viewer(url, set(TOPICS), rcvbuf_bytes=4096, max_queue=1)
    try:
        stdout = _finish(proc)
    finally:
        stalled.close()
    assert (tmp_path / "filtered.jsonl").read_text() == (watched["out"] / "filtered.jsonl").read_text()
    assert "1 viewer(s)" in stdout
    m = read_mcap(tmp_path / "run.mcap")
    assert m.schemas == TOPICS
    assert m.counts["/pose"] == len(_estimates(tmp_path))
    assert m.counts["/camera/left/image"] == m.counts["/tf"] // 5 + (m.counts["/tf"] % 5 > 0)


def test_a_port_in_use_stops_before_anything_is_processed(tmp_path, capsys):
    busy = socket.socket()
    busy.bind(("127.0.0.1", 0))
    busy.listen()
    port = busy.getsockname()[1]
    try:
        rc = main(["run", "--scenario", "short", "--no-mavlink", "--quiet", "--workers", "1",
                   "--out", str(tmp_path / "o"), "--live-port", str(port),
                   "--mcap", str(tmp_path / "x.mcap"), "--ros2-bag", str(tmp_path / "bag")])
    finally:
        busy.close()
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith(f"vispos: error: outputs.live_view.port {port} on 127.0.0.1: already "
                          "in use") and "--live-port" in err and "nothing was processed" in err
    assert not any((tmp_path / n).exists() for n in ("o", "x.mcap", "bag"))


@pytest.mark.parametrize("key, value, says", [
    ("outputs.live_view.host", "my host", "outputs.live_view.host: Value error, must be an IP "
                                          "address (127.0.0.1: this machine only, 0.0.0.0"),
    ("outputs.live_view.port", 70000, "outputs.live_view.port: Input should be less than or "
                                      "equal to 65535"),
    ("outputs.live_view.max_image_rate_hz", 0, "outputs.live_view.max_image_rate_hz: Input "
                                               "should be greater than 0"),
    ("outputs.live_view.images.every_n_frames", 0, "outputs.live_view.images.every_n_frames: "
                                                   "Input should be greater than or equal to 1"),
    ("outputs.live_view.wait_for_viewer_s", -1, "outputs.live_view.wait_for_viewer_s: Input "
                                                "should be greater than or equal to 0"),
    ("outputs.live_view.backlog_messages", 1, "outputs.live_view.backlog_messages: Input "
                                              "should be greater than or equal to 16"),
])
def test_a_bad_option_names_the_key_and_what_is_allowed(key, value, says):
    cfg = load_config(builtin_config_path("thesis"))
    with pytest.raises(ConfigError) as exc:
        config_with_overrides(cfg, {key: value})
    assert says in str(exc.value)


def test_a_bad_live_port_on_the_command_line_names_the_key(tmp_path, capsys):
    assert main(["run", "--scenario", "short", "--no-mavlink", "--quiet", "--out",
                 str(tmp_path / "o"), "--live-port", "-1"]) == 2
    assert ("outputs.live_view.port: Input should be greater than or equal to 0"
            in capsys.readouterr().err)


def test_the_defaults_are_localhost_8765_and_off():
    lv = load_config(builtin_config_path("thesis")).outputs.live_view
    assert (lv.enabled, lv.host, lv.port) == (False, "127.0.0.1", 8765)


def test_no_viewer_no_images_encoded(tmp_path, sample_quay):
    """A live view nobody subscribed to hands no image to the encoder."""
    from vispos.io.sources import RecordingSource
    from vispos.pipeline import Pipeline

    cfg = config_with_overrides(load_config(sample_quay.parents[1] / "config" / "sample_quay.yaml"),
                                {"outputs.live_view.port": 0})
    rec = FoxgloveRecorder(cfg, live=True)
    Pipeline(cfg, tmp_path, recorders=[rec]).run(list(RecordingSource(sample_quay))[:6])
    assert rec._handoff.offered == 0 and rec.frames == 6
    assert "0 viewer(s); images of 0 frames sent, 0 dropped" in rec.live_summary()


def test_waiting_for_a_viewer_that_does_not_come_says_so_and_all_interfaces_warn(tmp_path,
                                                                                capsys):
    assert main(["run", "--scenario", "short", "--no-mavlink", "--quiet", "--workers", "1",
                 "--out", str(tmp_path), "--live-port", "0",
                 "--set", "outputs.live_view.host=0.0.0.0",
                 "--set", "outputs.live_view.wait_for_viewer_s=0.01"]) == 0
    out, err = capsys.readouterr()
    assert re.search(r"^live view: ws://0\.0\.0\.0:\d+ ", out, re.M)
    assert "live view: no viewer came, running without one" in out
    assert ("vispos: warning: outputs.live_view.host 0.0.0.0: anyone who can reach this "
            "machine can watch") in err


def test_handoff_never_waits_replaces_the_waiting_item_and_counts_it():
    started, release = threading.Event(), threading.Event()
    worked = []

    def work(item):
        started.set()
        release.wait()
        worked.append(item)

    h = ImageHandoff(work)
    h.offer(1)
    assert started.wait(30)  # the worker holds item 1 and is stuck in it
    h.offer(2)
    h.offer(3)  # 2 was still waiting: replaced
    assert (h.offered, h.dropped, h.done) == (3, 1, 0)
    release.set()
    h.close()
    assert worked == [1, 3] and (h.done, h.failed) == (2, 0)


def test_handoff_counts_failed_work_and_goes_on():
    worked, taken = [], threading.Semaphore(0)

    def work(item):
        try:
            if item == "bad":
                raise ValueError("JPEG encoding failed")
            worked.append(item)
        finally:
            taken.release()

    h = ImageHandoff(work)
    h.offer("bad")
    assert taken.acquire(timeout=30)
    h.offer("good")
    h.close()
    assert (h.failed, h.done, h.last_error) == (1, 1, "ValueError: JPEG encoding failed")
    assert worked == ["good"]


def test_rate_limit_admits_one_per_period():
    now = [10.0]
    r = RateLimit(4.0, clock=lambda: now[0])
    got = []
    for _ in range(10):
        got.append(r.allow())
        now[0] += 0.1
    assert got == [True, False, False, True, False, False, True, False, False, True]
    with pytest.raises(ValueError, match="rate_hz must be > 0"):
        RateLimit(0.0)


def test_a_shutdown_held_by_a_viewer_is_not_waited_for_and_is_said():
    """foxglove-sdk's stop waits for a viewer that does not read (bench/live_view.py): the
    live view waits for it ``wait_s`` at most, and says so in the run's summary."""
    from vispos.io.live_view import LiveServer

    release = threading.Event()

    class HeldServer:
        def stop(self):
            release.wait()

    live = LiveServer.__new__(LiveServer)
    live._server, live.stop_pending = HeldServer(), False
    assert live.stop(wait_s=0.01) is False and live.stop_pending
    release.set()
    cfg = config_with_overrides(load_config(builtin_config_path("thesis")),
                                {"outputs.live_view.port": 0})
    rec = FoxgloveRecorder(cfg, live=True)
    rec.close()
    assert rec.live.stop_pending is False and "holds the server" not in rec.live_summary()
    rec.live.stop_pending = True
    assert rec.live_summary().endswith("a viewer that does not read holds the server's "
                                       "shutdown (left to finish in the background)")


def test_a_stalled_viewer_under_heavy_images_never_blocks_the_recorder(tmp_path):
    """In-process, far more image data than the sockets can buffer (seeded noise frames,
    full size, quality 100, every frame, a backlog of 16) for a viewer that never reads:
    every record() returns, the close returns, and the summary says whether the SDK's stop
    was left to finish in the background."""
    from vispos.records import StereoFrame

    cfg = config_with_overrides(load_config(builtin_config_path("thesis")), {
        "outputs.live_view.port": 0, "outputs.live_view.backlog_messages": 16,
        "outputs.live_view.images.every_n_frames": 1,
        "outputs.live_view.images.max_side_px": 16384,
        "outputs.live_view.images.jpeg_quality": 100,
        "outputs.live_view.max_image_rate_hz": 1000.0})
    w, h = cfg.cameras.left.size_px
    rng = np.random.default_rng(27)
    rec = FoxgloveRecorder(cfg, live=True)
    stalled = Viewer(rec.live.url, set(TOPICS), rcvbuf_bytes=4096, max_queue=1)
    try:
        assert rec.live.wait_for_viewer(30)
        for i in range(40):
            left = rng.integers(0, 256, (h, w), dtype=np.uint8)
            frame = StereoFrame(t_left_s=100.0 + 0.1 * i, t_right_s=100.0 + 0.1 * i,
                                left=left, right=left[::-1].copy(), index=i)
            rec.record(frame.t_s, [], [], None, frame=frame, index=i)
        rec.close()
        h_ = rec._handoff
        assert rec.frames == 40 and h_.done + h_.dropped + h_.failed == h_.offered > 0
        assert h_.failed == 0
        held = "a viewer that does not read holds the server's shutdown" in rec.live_summary()
        assert held == rec.live.stop_pending
        print(f"stalled viewer: {rec.live_summary()}")
    finally:
        stalled.close()


def test_ctrl_c_while_waiting_for_a_viewer_still_completes_the_mcap(tmp_path):
    import signal

    proc, _ = _start(tmp_path, "--mcap", str(tmp_path / "run.mcap"))
    while "waiting up to" not in proc.stdout.readline():
        pass
    proc.send_signal(signal.SIGINT)
    _, err = _drain(proc)
    assert proc.returncode == 130, err
    assert "vispos: interrupted" in err
    m = read_mcap(tmp_path / "run.mcap")  # complete: it has its summary (asserted there)
    assert m.messages == []  # no frame was processed
