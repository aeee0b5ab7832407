"""Live frame sources for the daemon: one camera each, one capture thread each.

Why ~530 lines: the sources and the capture thread that reopens them share the
CapturedImage record and the capture clock; the GenICam source is its own module
(genicam.py), the schedule files and recordings are played on is playback.py. The next
source kind is the point to split sources from the thread.

Every source turns its frames into :class:`CapturedImage` records on one
clock, the *capture clock* of the daemon: UNIX seconds (``time.time()``).

* ``device`` (V4L2 index or ``/dev/videoN``), ``gstreamer`` (a pipeline string
  ending in ``appsink``), ``url`` (RTSP/HTTP): OpenCV ``VideoCapture``. With
  ``timestamps: driver`` the capture time is the driver's
  (``CAP_PROP_POS_MSEC``): for V4L2 the kernel's buffer timestamp
  (CLOCK_MONOTONIC, mapped onto UNIX time), for streams the presentation
  timestamp, anchored to the capture clock by the smallest observed delay.
  A timestamp that makes no sense (zero, going back, > 1 s from arrival) falls
  back to the arrival time and is counted.
* ``file`` (a video file) and ``recording`` (a recording directory, docs/formats.md,
  one side each): played in real time at their own timestamps as if live,
  cycle after cycle when looping (playback.py: a recording bounces back and forth by
  default, ``loop_mode``); a source that (re)opens joins at the current position, one
  that falls behind skips frames (counted), so both behave like a camera that keeps
  running.

:class:`CaptureThread` opens a source, reads it into a bounded
:class:`FrameQueue` (the oldest frame is dropped and counted when the consumer
falls behind), and reopens it with exponential backoff when it fails or its
stream ends. Corrupt frames become records with ``error`` set: counted and
skipped downstream, never fatal.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vispos.daemon.config import SourceConfig
from vispos.errors import ConfigError, RecordingError
from vispos.io.playback import Schedule

STREAM_OPEN_TIMEOUT_MS = 5000
STREAM_READ_TIMEOUT_MS = 2000


class CaptureError(Exception):
    """The source cannot deliver (not there, unplugged, stream broken): retried."""


@dataclass(frozen=True, slots=True)
class CapturedImage:
    """One camera image on the capture clock.

    ``t_capture_s``: when it was exposed (driver or schedule), UNIX seconds;
    ``t_arrival_s``: when the capture thread had it. ``image``: 8-bit gray
    (H x W), or None with ``error`` set for a corrupt frame. ``seq``: the camera's frame
    counter (1, 2, ...; for a file or recording the frame's number in its looping playback,
    so frames skipped or missed while reopening are counted), the frame's index in the
    pipeline.
    """

    camera: str
    seq: int
    t_capture_s: float
    t_arrival_s: float
    image: np.ndarray | None
    error: str | None = None
    read_s: float = 0.0  # seconds spent reading + decoding it


def to_gray(img: np.ndarray) -> np.ndarray:
    if img.ndim == 2:
        return img
    if img.shape[2] == 1:
        return img[:, :, 0]
    code = cv2.COLOR_BGRA2GRAY if img.shape[2] == 4 else cv2.COLOR_BGR2GRAY
    return cv2.cvtColor(img, code)


class PlaybackClock:
    """The one epoch every file and recording source is scheduled from (UNIX s),
    so the left and right files of a stereo pair stay paired."""

    def __init__(self, epoch_s: float | None = None, clock: Callable[[], float] = time.time):
        self.clock = clock
        self.epoch_s = clock() + 0.2 if epoch_s is None else epoch_s

    def now(self) -> float:
        return self.clock()


class Source:
    """One camera. ``open`` and ``read`` raise :class:`CaptureError` when the
    source is unusable; ``read`` returns None at the end of a stream."""

    name: str
    loops = False      # end of stream -> reopen at once (files, recordings with loop)
    finite = False     # end of stream without loop -> the camera is done

    def open(self) -> None:
        raise NotImplementedError

    def read(self, stop: threading.Event) -> CapturedImage | None:
        raise NotImplementedError

    def close(self) -> None:
        pass

    def describe(self) -> str:
        raise NotImplementedError


class VideoSource(Source):
    """``device``, ``gstreamer``, ``url`` and ``file`` sources through cv2.VideoCapture."""

    def __init__(self, name: str, cfg: SourceConfig, clock: PlaybackClock,
                 size_px: tuple[int, int] | None = None):
        self.name = name
        self.cfg = cfg
        self.clock = clock
        self.size_px = size_px
        self.loops = cfg.kind == "file" and cfg.loop
        self.finite = cfg.kind == "file" and not cfg.loop
        self.cap: cv2.VideoCapture | None = None
        self.seq = 0
        self.timestamp_fallbacks = 0
        self.skipped_late = 0
        self._offset_s: float | None = None  # stream pts -> capture clock
        self._last_t: float = -math.inf
        self._schedule: Schedule | None = None

    def describe(self) -> str:
        return f"{self.cfg.kind} {self.cfg.location}"

    def open(self) -> None:
        cfg = self.cfg
        if cfg.kind == "file":
            if not Path(cfg.location).is_file():
                raise CaptureError(f"no video file {cfg.location}")
            cap = cv2.VideoCapture(str(cfg.location), cv2.CAP_FFMPEG)
        elif cfg.kind == "device":
            cap = cv2.VideoCapture(cfg.location, cv2.CAP_V4L2)
        elif cfg.kind == "gstreamer":
            cap = cv2.VideoCapture(cfg.location, cv2.CAP_GSTREAMER)
        else:
            # a stalled stream must fail within seconds (and be reopened), not hang a thread
            cap = cv2.VideoCapture(cfg.location, cv2.CAP_FFMPEG,
                                   [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, STREAM_OPEN_TIMEOUT_MS,
                                    cv2.CAP_PROP_READ_TIMEOUT_MSEC, STREAM_READ_TIMEOUT_MS])
        if not cap.isOpened():
            cap.release()
            raise CaptureError(f"cannot open {self.describe()}")
        if cfg.kind == "device":
            if cfg.fourcc:
                cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*cfg.fourcc))
            if self.size_px is not None:
                cap.set(cv2.CAP_PROP_FRAME_WIDTH, self.size_px[0])
                cap.set(cv2.CAP_PROP_FRAME_HEIGHT, self.size_px[1])
            if cfg.fps:
                cap.set(cv2.CAP_PROP_FPS, cfg.fps)
            cap.set(cv2.CAP_PROP_BUFFERSIZE, 2)  # old frames are worse than none
        if cfg.kind == "file":
            fps = cfg.fps or cap.get(cv2.CAP_PROP_FPS)
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            if not fps or not math.isfinite(fps) or fps <= 0 or n <= 0:
                cap.release()
                raise CaptureError(f"{cfg.location}: no frame rate or frame count "
                                   f"(set daemon.sources.{self.name}.fps)")
            self._schedule = Schedule([k / fps for k in range(n)], self.clock)
            self._schedule.join()
            if self._schedule.k:
                cap.set(cv2.CAP_PROP_POS_FRAMES, self._schedule.k)
        self._offset_s = None
        self.cap = cap

    def read(self, stop: threading.Event) -> CapturedImage | None:
        if self.cap is None:
            raise CaptureError("not open")
        if self._schedule is not None:
            return self._read_file(stop)
        t0 = time.perf_counter()
        if not self.cap.grab():
            raise CaptureError(f"{self.describe()}: no frame (unplugged or stream ended)")
        t_arrival = time.time()
        t_capture = self._driver_time(t_arrival)
        ok, img = self.cap.retrieve()
        return self._record(ok, img, t_capture, t_arrival, time.perf_counter() - t0)

    def _read_file(self, stop: threading.Event) -> CapturedImage | None:
        s = self._schedule
        assert s is not None and self.cap is not None
        if s.k >= len(s.t_rel_s):
            return None
        skip = s.wait_and_skip(stop)
        if stop.is_set():
            return None
        t0 = time.perf_counter()
        for _ in range(skip):
            self.cap.grab()
            s.k += 1
            self.skipped_late += 1
        t_capture = s.due_s()
        seq = s.counter()
        s.k += 1
        ok, img = self.cap.read()
        if not ok:
            return None  # end of the file (or it was cut short)
        return self._record(ok, img, t_capture, time.time(), time.perf_counter() - t0, seq)

    def _record(self, ok: bool, img, t_capture: float, t_arrival: float,
                read_s: float, seq: int | None = None) -> CapturedImage:
        self.seq = self.seq + 1 if seq is None else seq
        error = None
        gray = None
        if not ok or img is None or img.size == 0:
            error = "corrupt frame: decode failed"
        else:
            gray = to_gray(img)
            if self.size_px is not None and (gray.shape[1], gray.shape[0]) != tuple(self.size_px):
                error = (f"corrupt frame: size {gray.shape[1]}x{gray.shape[0]} px != "
                         f"configured {self.size_px[0]}x{self.size_px[1]}")
                gray = None
        return CapturedImage(self.name, self.seq, t_capture, t_arrival, gray, error, read_s)

    def _driver_time(self, t_arrival: float) -> float:
        if self.cfg.timestamps == "arrival":
            return t_arrival
        ms = self.cap.get(cv2.CAP_PROP_POS_MSEC) if self.cap is not None else 0.0
        t = None
        if ms and math.isfinite(ms) and ms > 0:
            if self.cfg.kind == "device":
                # V4L2 buffer timestamps are CLOCK_MONOTONIC
                t = ms / 1000.0 + (time.time() - time.monotonic())
            else:
                pts = ms / 1000.0
                delay = t_arrival - pts
                if self._offset_s is None or delay < self._offset_s or \
                        delay - self._offset_s > 1.0:
                    self._offset_s = delay  # smallest delay seen = least queued
                t = pts + self._offset_s
        if t is None or abs(t - t_arrival) > 1.0 or t <= self._last_t:
            self.timestamp_fallbacks += 1
            t = t_arrival if t_arrival > self._last_t else self._last_t + 1e-6
        self._last_t = t
        return t

    def close(self) -> None:
        if self.cap is not None:
            self.cap.release()
            self.cap = None


class RecordingSide(Source):
    """One side (``left`` or ``right``) of a docs/formats.md recording, played live.

    Both sides are scheduled from the recording's first left timestamp, so a
    pair keeps the skew it was recorded with. The directory vanishing is a
    :class:`CaptureError` (the camera is gone); an unreadable image in a
    directory that is still there is a corrupt frame.
    """

    def __init__(self, name: str, cfg: SourceConfig, clock: PlaybackClock,
                 size_px: tuple[int, int] | None = None):
        self.name = name
        self.cfg = cfg
        self.clock = clock
        self.size_px = size_px
        self.dir = Path(str(cfg.location))
        self.loops = cfg.loop
        self.finite = not cfg.loop
        self.seq = 0
        self.skipped_late = 0
        self.timestamp_fallbacks = 0
        self._rows: list[tuple[float, str]] = []
        self._schedule: Schedule | None = None

    def describe(self) -> str:
        return f"recording {self.dir} ({self.name})"

    def open(self) -> None:
        from vispos.io.sources import RecordingSource

        try:
            rec = RecordingSource(self.dir)
        except RecordingError as exc:
            raise CaptureError(str(exc)) from None
        col_t, col_p = f"t_{self.name}_s", self.name
        t0 = None
        rows = []
        for row in rec.rows:
            try:
                tl = float(row["t_left_s"])
                t0 = tl if t0 is None else min(t0, tl)
                t = float(row[col_t]) if row.get(col_t) else None
            except (TypeError, ValueError):
                continue  # a broken row: there is no frame to play
            if t is not None and math.isfinite(t) and row.get(col_p):
                rows.append((t, row[col_p]))
        if not rows or t0 is None:
            raise CaptureError(f"{self.dir} has no {self.name} images")
        rows.sort(key=lambda r: r[0])
        self._rows = rows
        self._schedule = Schedule([t - t0 for t, _ in rows], self.clock,
                                   self.cfg.loop_mode if self.cfg.loop else "restart")
        self._schedule.join()

    def read(self, stop: threading.Event) -> CapturedImage | None:
        s = self._schedule
        if s is None:
            raise CaptureError("not open")
        if s.k >= len(s.order):
            return None
        skip = s.wait_and_skip(stop)
        if stop.is_set():
            return None
        s.k += skip
        self.skipped_late += skip
        t_capture = s.due_s()
        self.seq = s.counter()
        rel = self._rows[s.order[s.k]][1]
        s.k += 1
        t0 = time.perf_counter()
        img = cv2.imread(str(self.dir / rel), cv2.IMREAD_GRAYSCALE)
        read_s = time.perf_counter() - t0
        if img is None or img.size == 0:
            if not (self.dir / "frames.csv").is_file():
                raise CaptureError(f"recording {self.dir} vanished")
            return CapturedImage(self.name, self.seq, t_capture, time.time(), None,
                                 f"corrupt frame: unreadable image {rel}", read_s)
        if self.size_px is not None and (img.shape[1], img.shape[0]) != tuple(self.size_px):
            return CapturedImage(self.name, self.seq, t_capture, time.time(), None,
                                 f"corrupt frame: size {img.shape[1]}x{img.shape[0]} px != "
                                 f"configured {self.size_px[0]}x{self.size_px[1]}", read_s)
        return CapturedImage(self.name, self.seq, t_capture, time.time(), img, None, read_s)


def make_source(name: str, cfg: SourceConfig, clock: PlaybackClock,
                size_px: tuple[int, int] | None = None) -> Source:
    """The source for ``daemon.sources.<name>``; ConfigError where this OpenCV cannot."""
    if cfg.kind == "recording":
        return RecordingSide(name, cfg, clock, size_px)
    if cfg.kind == "genicam":
        from vispos.io.genicam import GenICamSource

        return GenICamSource(name, cfg, clock, size_px)
    if cfg.kind == "gstreamer" and not _has_backend(cv2.CAP_GSTREAMER):
        raise ConfigError(f"daemon.sources.{name}.kind: gstreamer, but this OpenCV "
                          f"({cv2.__version__}) was built without GStreamer; use an OpenCV "
                          f"with GStreamer (e.g. the OS package python3-opencv) or kind device/url")
    return VideoSource(name, cfg, clock, size_px)


def _has_backend(api: int) -> bool:
    try:
        return bool(cv2.videoio_registry.hasBackend(api))
    except (AttributeError, cv2.error):
        return False


class FrameQueue:
    """Bounded FIFO of captured images: appending to a full queue drops (and
    counts) the oldest. ``cond`` is shared so one consumer can wait on several."""

    def __init__(self, maxlen: int, cond: threading.Condition):
        self._q: collections.deque[CapturedImage] = collections.deque()
        self.maxlen = maxlen
        self.cond = cond
        self.dropped = 0

    def put(self, item: CapturedImage) -> None:
        with self.cond:
            if len(self._q) >= self.maxlen:
                self._q.popleft()
                self.dropped += 1
            self._q.append(item)
            self.cond.notify_all()

    def peek(self) -> CapturedImage | None:
        return self._q[0] if self._q else None

    def pop(self) -> CapturedImage:
        return self._q.popleft()

    def __len__(self) -> int:
        return len(self._q)


class Backoff:
    """Exponential retry delay: first_s, 2 first_s, ... up to max_s."""

    def __init__(self, first_s: float, max_s: float):
        self.first_s, self.max_s = first_s, max_s
        self.next_s = first_s

    def failed(self) -> float:
        delay = self.next_s
        self.next_s = min(self.max_s, self.next_s * 2.0)
        return delay

    def reset(self) -> None:
        self.next_s = self.first_s


class CaptureThread(threading.Thread):
    """Reads one source into a FrameQueue; reopens it with backoff on failure.

    State (for the status): ``state`` is ``starting``, ``streaming``,
    ``reconnecting`` or ``ended`` (a file without loop played to its end);
    counters ``frames``, ``corrupt``, ``reconnects``; ``last_error``;
    ``last_frame_s`` (arrival, UNIX s); ``fps`` over the last few seconds.
    """

    def __init__(self, source: Source, queue: FrameQueue, stop: threading.Event,
                 backoff: Backoff, on_event: Callable[[str], None] = lambda msg: None):
        super().__init__(name=f"capture-{source.name}", daemon=True)
        self.source = source
        self.queue = queue
        self.stop = stop
        self.backoff = backoff
        self.on_event = on_event
        self.state = "starting"
        self.frames = 0
        self.frames_since_open = 0
        self.corrupt = 0
        self.reconnects = 0
        self.attempts = 0
        self.last_error: str | None = None
        self.last_frame_s: float | None = None
        self.next_retry_s: float | None = None
        self.beat_s = time.monotonic()  # last sign of life (for the watchdog)
        self.read_s: collections.deque[float] = collections.deque(maxlen=256)
        self._arrivals: collections.deque[float] = collections.deque(maxlen=64)

    @property
    def fps(self) -> float:
        a = [t for t in self._arrivals if t > time.time() - 5.0]
        if len(a) < 2:
            return 0.0
        return (len(a) - 1) / (a[-1] - a[0]) if a[-1] > a[0] else 0.0

    def run(self) -> None:
        src = self.source
        while not self.stop.is_set():
            self.beat_s = time.monotonic()
            try:
                src.open()
            except CaptureError as exc:
                self._retry(str(exc))
                continue
            except Exception as exc:  # an OpenCV surprise must not kill the thread
                self._retry(f"open failed: {type(exc).__name__}: {exc}")
                continue
            if self.state == "reconnecting":
                self.reconnects += 1
                self.on_event(f"camera {src.name}: back ({src.describe()}) after "
                              f"{self.attempts} attempt(s)")
            self.state = "streaming"
            self.attempts = 0
            self.next_retry_s = None
            ended = self._stream()
            src.close()
            if self.stop.is_set():
                break
            if not ended:
                self._retry(self.last_error or "lost")
            elif ended:
                if src.loops:
                    continue
                if src.finite:
                    self.state = "ended"
                    self.on_event(f"camera {src.name}: {src.describe()} ended")
                    return
                self._retry(f"{src.describe()}: stream ended")
        self.state = "stopped" if self.state != "ended" else "ended"

    def _stream(self) -> bool:
        """Read until the stream ends (True) or fails (False, last_error set)."""
        self.frames_since_open = 0
        while not self.stop.is_set():
            self.beat_s = time.monotonic()
            try:
                item = self.source.read(self.stop)
            except CaptureError as exc:
                self._lost(str(exc))
                return False
            except Exception as exc:
                self._lost(f"read failed: {type(exc).__name__}: {exc}")
                return False
            if item is None:
                return not self.stop.is_set()
            if self.frames_since_open == 0:
                self.backoff.reset()  # it delivers again: the next failure retries soon
            self.frames_since_open += 1
            self.frames += 1
            self.last_frame_s = item.t_arrival_s
            self._arrivals.append(item.t_arrival_s)
            self.read_s.append(item.read_s)
            if item.error is not None:
                self.corrupt += 1
                self.last_error = item.error
            self.queue.put(item)
        return False

    def _lost(self, why: str) -> None:
        self.last_error = why

    def _retry(self, why: str) -> None:
        if self.state != "reconnecting":
            self.on_event(f"camera {self.source.name}: {why}; retrying with backoff")
        self.state = "reconnecting"
        self.last_error = why
        self.attempts += 1
        delay = self.backoff.failed()
        self.next_retry_s = time.time() + delay
        end = time.monotonic() + delay
        while not self.stop.is_set() and time.monotonic() < end:
            self.beat_s = time.monotonic()
            self.stop.wait(min(0.5, max(0.0, end - time.monotonic())))
