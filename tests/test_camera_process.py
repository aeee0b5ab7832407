"""The right camera's detection in a child process (vispos/daemon/camera_process.py), on the
shipped sample recording (an independent renderer's stereo frames): the child's observations
are the ones the vision thread would make; a child that dies or hangs hands its camera back
to the vision thread for that very frame (nothing lost), is told once as an event and is
restarted; a bad config value names the key and the choices."""

from __future__ import annotations

import dataclasses
import os
import signal
import time

import numpy as np
import pytest

from vispos.config import builtin_config_path, config_from_dict, load_config
from vispos.daemon import camera_process
from vispos.daemon.camera_process import ProcessFinder
from vispos.daemon.config import DaemonConfig, camera_processes_on
from vispos.errors import ConfigError
from vispos.io.sources import RecordingSource
from vispos.vision.tracking import make_finder

UP_S = 90.0  # the child's start on a loaded test machine (imports: ~1 s idle)


@pytest.fixture(scope="module")
def frames(sample_quay):
    return [f for f in RecordingSource(sample_quay) if f.error is None]


def _config(tracking: bool):
    cfg = load_config(builtin_config_path("sample_quay"))
    # in line: the ROI tracker's background search would make its results depend on timing
    return cfg.model_copy(update={"tracking": cfg.tracking.model_copy(
        update={"enabled": tracking, "background_search": "inline"})})


def _until_running(pf: ProcessFinder) -> None:
    proc = pf.processes["right"]
    t_end = time.monotonic() + UP_S
    while not proc.ready():
        assert time.monotonic() < t_end, f"child not up: {proc.describe()}"
        time.sleep(0.05)


def _same(a, b) -> None:
    """Observation lists equal field by field (arrays bit for bit)."""
    assert [o.marker_id for o in a] == [o.marker_id for o in b]
    for x, y in zip(a, b, strict=True):
        for fld in dataclasses.fields(x):
            u, v = getattr(x, fld.name), getattr(y, fld.name)
            if isinstance(u, np.ndarray) or isinstance(v, np.ndarray):
                assert np.array_equal(u, v), fld.name
            else:
                assert u == v, fld.name


def test_the_child_finds_what_the_vision_thread_would(frames):
    cfg = _config(tracking=True)
    events = []
    pf = ProcessFinder(make_finder(cfg), cfg, ("right",), lambda m, lvl: events.append((lvl, m)))
    reference = make_finder(cfg)  # a fresh ROI tracker, like the child's
    try:
        _until_running(pf)
        proc = pf.processes["right"]
        for f in frames:
            pending = pf.start_detect(f.right, f.t_right_s, "right")
            left = pf.detect(f.left, f.t_left_s, "left")  # beside the child, in this process
            got = pending()
            _same(got, reference.detect(f.right, f.t_right_s, "right"))
            assert got and all(o.camera == "right" for o in got)
            assert left and all(o.camera == "left" for o in left)
        assert proc.frames == len(frames) and proc.failures == 0
        assert any("running" in m for lvl, m in events if lvl == "info")
        pid = proc.pid
    finally:
        pf.close()
        reference.close()
    assert pf.processes["right"].state == "stopped"
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)  # stopped and reaped


@pytest.mark.parametrize("how", ["killed", "hung"])
def test_a_failed_child_hands_its_frame_back_and_is_restarted(frames, monkeypatch, how):
    monkeypatch.setattr(camera_process, "RESTART_FIRST_S", 0.2)
    monkeypatch.setattr(camera_process, "ANSWER_TIMEOUT_S", 1.0)
    cfg = _config(tracking=False)  # plain detection: the same from any finder, any history
    events = []
    pf = ProcessFinder(make_finder(cfg), cfg, ("right",), lambda m, lvl: events.append((lvl, m)))
    reference = make_finder(cfg)
    proc = pf.processes["right"]
    try:
        _until_running(pf)
        pid = proc.pid
        if how == "killed":
            os.kill(pid, signal.SIGKILL)
            time.sleep(0.2)
        f = frames[3]
        pending = pf.start_detect(f.right, f.t_right_s, "right")
        if how == "hung":
            os.kill(pid, signal.SIGSTOP)  # after the frame was sent: it never answers
        _same(pending(), reference.detect(f.right, f.t_right_s, "right"))  # in line
        assert proc.state == "failed" and proc.failures == 1
        warnings = [m for lvl, m in events if lvl == "warning"]
        assert len(warnings) == 1 and "detected in line" in warnings[0]
        assert ("no answer in 1 s" if how == "hung" else "exited") in warnings[0]
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)  # the hung one killed, both reaped
        # frames go on in line until the restart, then to a new child
        f = frames[4]
        _same(pf.start_detect(f.right, f.t_right_s, "right")(),
              reference.detect(f.right, f.t_right_s, "right"))
        assert proc.state in ("failed", "starting")  # not up again yet: in line
        time.sleep(0.25)
        _until_running(pf)
        assert proc.pid != pid
        f = frames[5]
        _same(pf.start_detect(f.right, f.t_right_s, "right")(),
              reference.detect(f.right, f.t_right_s, "right"))
        assert proc.frames >= 1 and proc.failures == 1
    finally:
        pf.close()


def test_the_child_outlives_a_stop_signal_and_leaves_when_told(frames):
    # systemd's stop (KillMode=control-group) sends SIGTERM to every process of the service:
    # the child goes on until the daemon, finishing its own shutdown, stops it
    cfg = _config(tracking=False)
    events = []
    pf = ProcessFinder(make_finder(cfg), cfg, ("right",), lambda m, lvl: events.append((lvl, m)))
    proc = pf.processes["right"]
    try:
        _until_running(pf)
        pid = proc.pid
        for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
            os.kill(pid, sig)
        time.sleep(0.2)
        f = frames[2]
        assert pf.start_detect(f.right, f.t_right_s, "right")()
        assert proc.state == "running" and proc.pid == pid
        assert proc.frames == 1 and proc.failures == 0
        assert not [m for lvl, m in events if lvl == "warning"]
    finally:
        pf.close()
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)


def test_an_answer_never_collected_is_not_taken_for_a_later_frame(frames):
    # a caller that failed before collecting (its left image raised) leaves the child's
    # answer in the pipe: the next frame waits for it, drops it and gets its own
    cfg = _config(tracking=False)
    pf = ProcessFinder(make_finder(cfg), cfg, ("right",), lambda m, lvl: None)
    reference = make_finder(cfg)
    proc = pf.processes["right"]
    try:
        _until_running(pf)
        pf.start_detect(frames[3].right, frames[3].t_right_s, "right")  # never collected
        for f in (frames[8], frames[9]):
            got = pf.start_detect(f.right, f.t_right_s, "right")()
            _same(got, reference.detect(f.right, f.t_right_s, "right"))
            assert {o.t_s for o in got} == {f.t_right_s}
        assert proc.state == "running" and proc.failures == 0
        assert proc.frames == 3  # all three in the child: none handed back in line
    finally:
        pf.close()


class _LeftFails:
    """A finder whose left image raises once (a bad frame), the rest as ``inner``."""

    def __init__(self, inner):
        self.inner, self.failed = inner, False

    def detect(self, image, t_s, camera):
        if camera == "left" and not self.failed:
            self.failed = True
            raise ValueError("a bad left image")
        return self.inner.detect(image, t_s, camera)


def test_a_failed_left_image_leaves_the_right_cameras_process_in_use(frames):
    from vispos.pipeline import Pipeline

    cfg = _config(tracking=False)
    pipe = Pipeline(cfg, None)
    pf = ProcessFinder(_LeftFails(pipe.finder), cfg, ("right",), lambda m, lvl: None)
    pipe.finder = pf
    proc = pf.processes["right"]
    try:
        _until_running(pf)
        with pytest.raises(ValueError, match="bad left image"):
            pipe.vision(pipe.admit(frames[3]))
        assert not proc._waiting  # its answer was taken
        fixes = pipe.vision(pipe.admit(frames[4]))
        assert {f.method for f in fixes} >= {"mono_left", "mono_right"}
        assert proc.frames == 2 and proc.failures == 0 and proc.state == "running"
    finally:
        pf.close()


def test_camera_processes_setting():
    d = DaemonConfig.model_validate({"sources": {"left": {"kind": "device", "location": 0}}})
    assert d.camera_processes == "auto"
    on = d.model_copy(update={"camera_processes": "on"})
    off = d.model_copy(update={"camera_processes": "off"})
    assert camera_processes_on(on, stereo=True) and not camera_processes_on(off, stereo=True)
    assert not camera_processes_on(on, stereo=False)  # a mono rig has no right camera
    assert camera_processes_on(d, stereo=True) == (len(os.sched_getaffinity(0)) >= 2)
    base = load_config(builtin_config_path("thesis")).model_dump(mode="json")
    base["daemon"]["camera_processes"] = "sometimes"
    with pytest.raises(ConfigError) as e:
        config_from_dict(base)
    assert "daemon.camera_processes" in str(e.value)
    assert all(v in str(e.value) for v in ("'auto'", "'on'", "'off'"))


def test_vispos_status_shows_each_camera_process():
    from vispos.daemon.health import format_status

    s = {"camera_processes": {"right": {"state": "failed", "pid": None, "frames": 120,
                                        "failures": 2, "last_error": "no answer in 2 s"}}}
    text = format_status(s, 0.0)
    line = next(x for x in text.splitlines() if x.strip().startswith("process right"))
    assert "failed" in line and "120 images" in line and "2 failures" in line
    assert "no answer in 2 s" in line
