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
import threading
from pathlib import Path

import numpy as np
import pytest
import yaml

from vispos.config import builtin_config_path, config_from_dict
from vispos.daemon.config import check_daemon_config
from vispos.daemon.runner import Daemon
from vispos.io.capture import CapturedImage, Source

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


def _daemon(tmp_path: Path, vision_threads: int) -> Daemon:
    doc = yaml.safe_load(builtin_config_path("thesis").read_text())
    doc["outputs"] = {"mavlink": {"enabled": False}}
    doc["daemon"] = {"sources": {"left": {"kind": "recording", "location": str(tmp_path / "none")}},
                     "vision_threads": vision_threads, "stall_timeout_s": 60,
                     "logs": {"dir": str(tmp_path / "logs")},
                     "status_file": str(tmp_path / "status.json")}
    cfg = config_from_dict(doc)
    return Daemon(cfg, check_daemon_config(cfg), [], stderr_log=False)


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
    daemon = _daemon(tmp_path, vision_threads)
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
