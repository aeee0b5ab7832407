"""The GenICam source against a stand-in for harvesters (no camera or GenTL producer here):
device timestamps become capture times through the fastest-transfer offset, hardware
trigger settings reach the camera's nodes, and every failure is a clear error."""

from __future__ import annotations

import sys
import threading
import types

import numpy as np
import pytest

from vispos.daemon.config import SourceConfig
from vispos.errors import ConfigError
from vispos.io.capture import CaptureError, PlaybackClock, make_source
from vispos.io.genicam import DeviceClockMap


class _Node:
    def __init__(self, log, name):
        self._log, self._name = log, name

    @property
    def value(self):
        return None

    @value.setter
    def value(self, v):
        self._log.append((self._name, v))


class _NodeMap:
    def __init__(self, log):
        self._log = log

    def __getattr__(self, name):
        return _Node(self._log, name)


class _Buffer:
    def __init__(self, img, t_ns):
        comp = types.SimpleNamespace(data=img.ravel(), height=img.shape[0], width=img.shape[1])
        self.payload = types.SimpleNamespace(components=[comp])
        self.timestamp_ns = t_ns

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


class _Acquirer:
    def __init__(self, frames, log):
        self.frames, self.log = list(frames), log
        self.remote_device = types.SimpleNamespace(node_map=_NodeMap(log))

    def start(self):
        self.log.append(("start", None))

    def fetch(self, timeout):
        if not self.frames:
            raise TimeoutError("no buffer within the timeout")
        return self.frames.pop(0)

    def stop(self):
        self.log.append(("stop", None))

    def destroy(self):
        pass


def _fake_harvesters(monkeypatch, frames, devices=("SN1",)):
    log = []

    class Harvester:
        def __init__(self):
            self.device_info_list = []

        def add_file(self, path):
            log.append(("cti", path))

        def update(self):
            self.device_info_list = list(devices)

        def create(self, which):
            log.append(("create", which))
            if isinstance(which, dict) and which["serial_number"] not in devices:
                raise ValueError(f"no device {which['serial_number']}")
            return _Acquirer(frames, log)

        def reset(self):
            pass

    core = types.ModuleType("harvesters.core")
    core.Harvester = Harvester
    pkg = types.ModuleType("harvesters")
    pkg.core = core
    monkeypatch.setitem(sys.modules, "harvesters", pkg)
    monkeypatch.setitem(sys.modules, "harvesters.core", core)
    return log


def test_device_clock_map_takes_the_fastest_transfer_and_restarts_on_a_reset():
    m = DeviceClockMap()
    # exposure at device 10.0, 10.1, 10.2 s; arrival 1000 s later plus 30 / 12 / 50 ms
    assert m.to_capture_s(10.0, 1010.030) == pytest.approx(1010.030)
    assert m.to_capture_s(10.1, 1010.112) == pytest.approx(1010.112)
    assert m.to_capture_s(10.2, 1010.250) == pytest.approx(1010.212)  # 12 ms, not 50
    assert m.to_capture_s(0.5, 2000.6) == pytest.approx(2000.6) and m.resets == 1


def test_genicam_source_reads_images_on_the_camera_clock(monkeypatch, tmp_path):
    cti = tmp_path / "Producer.cti"
    cti.write_bytes(b"")
    img = (np.arange(12, dtype=np.uint16).reshape(3, 4) << 8)  # Mono16: top 8 bits kept
    frames = [_Buffer(img, 5_000_000_000), _Buffer(img, 5_100_000_000)]
    log = _fake_harvesters(monkeypatch, frames)
    clock = PlaybackClock(epoch_s=0.0, clock=iter([100.02, 100.15]).__next__)
    cfg = SourceConfig(kind="genicam", location="SN1", cti=str(cti), trigger="hardware",
                       trigger_line="Line2")
    src = make_source("left", cfg, clock)
    src.open()
    stop = threading.Event()
    a, b = src.read(stop), src.read(stop)
    assert a.image.dtype == np.uint8 and a.image.shape == (3, 4) and a.image[0, 1] == 1
    assert a.t_capture_s == pytest.approx(100.02)
    assert b.t_capture_s == pytest.approx(100.12)  # the faster transfer (20 ms, not 50) maps both
    assert ("TriggerSource", "Line2") in log and log.index(("TriggerMode", "On")) > \
        log.index(("TriggerSource", "Line2"))
    assert ("create", {"serial_number": "SN1"}) in log
    with pytest.raises(CaptureError, match="TimeoutError"):
        src.read(stop)  # no buffer: the capture thread retries with backoff
    src.close()


def test_genicam_errors_are_clear(monkeypatch, tmp_path):
    cfg = SourceConfig(kind="genicam", location="first", cti=str(tmp_path / "missing.cti"))
    monkeypatch.setitem(sys.modules, "harvesters", None)
    monkeypatch.setitem(sys.modules, "harvesters.core", None)
    with pytest.raises(ConfigError, match=r"pip install 'vispos\[genicam\]'"):
        make_source("left", cfg, PlaybackClock(0.0))
    _fake_harvesters(monkeypatch, [], devices=())
    with pytest.raises(ConfigError, match="cti: no such file"):
        make_source("left", cfg, PlaybackClock(0.0))
    cti = tmp_path / "p.cti"
    cti.write_bytes(b"")
    src = make_source("left", SourceConfig(kind="genicam", location="first", cti=str(cti)),
                      PlaybackClock(0.0))
    with pytest.raises(CaptureError, match="no GenICam camera found"):
        src.open()
    with pytest.raises(ValueError, match="only for kind genicam"):
        SourceConfig(kind="device", location=0, trigger="hardware")
