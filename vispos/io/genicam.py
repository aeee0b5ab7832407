"""GenICam / GigE Vision cameras (e.g. the seed rig's FLIR Blackfly S) through harvesters.

An optional extra: ``pip install 'vispos[genicam]'`` adds `harvesters
<https://github.com/genicam/harvesters>`_; the camera maker's GenTL producer
(a ``.cti`` file, e.g. Spinnaker's ``FLIR_GenTL.cti``) comes with their SDK
and is named by ``daemon.sources.<cam>.cti`` or ``$GENICAM_GENTL64_PATH``.

Capture times are the camera's own (the buffer's device timestamp, taken at
exposure; with ``trigger: hardware`` the trigger pulse starts the exposure, so
both cameras of a hardware-triggered pair carry the same instant). The device
clock is mapped onto the capture clock (UNIX s) by :class:`DeviceClockMap`.
"""

from __future__ import annotations

import os
import threading
from collections import deque

from vispos.errors import ConfigError
from vispos.io.capture import CapturedImage, CaptureError, PlaybackClock, Source, to_gray

INSTALL_HINT = "pip install 'vispos[genicam]' (harvesters) and the camera maker's GenTL producer"


class DeviceClockMap:
    """Camera clock (s) -> capture clock (s).

    Each image arrives ``delay >= 0`` after its exposure, so ``arrival - device``
    overestimates the clock offset by the transfer delay; the smallest value
    over the last ``window`` images is the best estimate (the fastest transfer).
    A device clock that jumps back (a camera reboot or timestamp reset) restarts
    the window."""

    def __init__(self, window: int = 100):
        self._diffs: deque[float] = deque(maxlen=window)
        self._last_device_s: float | None = None
        self.resets = 0

    def to_capture_s(self, device_s: float, arrival_s: float) -> float:
        if self._last_device_s is not None and device_s < self._last_device_s:
            self._diffs.clear()
            self.resets += 1
        self._last_device_s = device_s
        self._diffs.append(arrival_s - device_s)
        return device_s + min(self._diffs)


class GenICamSource(Source):
    """``kind: genicam``: ``location`` is the camera's serial number, or ``first``."""

    def __init__(self, name: str, cfg, clock: PlaybackClock, size_px: tuple[int, int] | None = None,
                 fetch_timeout_s: float = 1.0):
        self.name = name
        self.cfg = cfg
        self.clock = clock
        self.size_px = size_px
        self.fetch_timeout_s = fetch_timeout_s
        self.seq = 0
        self.clock_map = DeviceClockMap()
        self._h = None
        self._ia = None
        # configuration problems fail at start-up (one line naming the key), not in the thread
        try:
            from harvesters.core import Harvester
        except ImportError:
            raise ConfigError(f"daemon.sources.{name}.kind: genicam needs harvesters: "
                              f"{INSTALL_HINT}") from None
        self._harvester_cls = Harvester
        self.cti = cfg.cti or os.environ.get("GENICAM_GENTL64_PATH", "").split(os.pathsep)[0]
        if not self.cti:
            raise ConfigError(f"daemon.sources.{name}.cti: give the GenTL producer (.cti) file, "
                              f"or set GENICAM_GENTL64_PATH")
        if not os.path.isfile(self.cti):
            raise ConfigError(f"daemon.sources.{name}.cti: no such file {self.cti!r}")

    def describe(self) -> str:
        return f"genicam {self.cfg.location}"

    def open(self) -> None:
        self.close()
        cti = self.cti
        h = self._harvester_cls()
        h.add_file(cti)
        h.update()
        if not h.device_info_list:
            h.reset()
            raise CaptureError(f"no GenICam camera found through {cti}")
        loc = str(self.cfg.location)
        try:
            ia = h.create(0) if loc == "first" else h.create({"serial_number": loc})
        except Exception as exc:  # harvesters raises its own and GenTL exceptions
            h.reset()
            raise CaptureError(f"camera {loc}: {exc}") from None
        nodes = ia.remote_device.node_map
        try:
            if self.cfg.trigger == "hardware":
                nodes.TriggerMode.value = "Off"  # SFNC: select the source with the trigger off
                nodes.TriggerSelector.value = "FrameStart"
                nodes.TriggerSource.value = self.cfg.trigger_line
                nodes.TriggerActivation.value = "RisingEdge"
                nodes.TriggerMode.value = "On"
            else:
                nodes.TriggerMode.value = "Off"
            if self.cfg.fps is not None and self.cfg.trigger != "hardware":
                nodes.AcquisitionFrameRateEnable.value = True
                nodes.AcquisitionFrameRate.value = float(self.cfg.fps)
        except Exception as exc:
            ia.destroy()
            h.reset()
            raise CaptureError(f"camera {loc}: cannot set {self.cfg.trigger} trigger / rate: {exc}") \
                from None
        ia.start()
        self._h, self._ia = h, ia

    def read(self, stop: threading.Event) -> CapturedImage | None:
        if self._ia is None:
            raise CaptureError("not open")
        try:
            with self._ia.fetch(timeout=self.fetch_timeout_s) as buf:
                comp = buf.payload.components[0]
                img = comp.data.reshape(comp.height, comp.width).copy()
                device_s = buf.timestamp_ns * 1e-9
        except Exception as exc:  # timeout, unplugged: the capture thread retries with backoff
            raise CaptureError(f"camera {self.cfg.location}: {type(exc).__name__}: {exc}") from None
        arrival_s = self.clock.now()
        t_s = (self.clock_map.to_capture_s(device_s, arrival_s) if self.cfg.timestamps == "driver"
               else arrival_s)
        self.seq += 1
        if img.dtype != "uint8":  # Mono12/16: keep the top 8 bits
            img = (img >> (img.dtype.itemsize * 8 - 8)).astype("uint8")
        return CapturedImage(self.name, self.seq, t_s, arrival_s, to_gray(img))

    def close(self) -> None:
        ia, h = self._ia, self._h
        self._ia = self._h = None
        for f in (lambda: ia.stop(), lambda: ia.destroy(), lambda: h.reset()):
            try:
                f()
            except Exception:  # already gone (unplugged): nothing to release
                pass
