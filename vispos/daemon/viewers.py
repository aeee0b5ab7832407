"""What the daemon gives people watching: MCAP files and ROS 2 bags beside its logs, and the
live view, each fed from a thread of its own so vision never waits for a disk or a viewer.

* ``daemon.mcap``: ``<logs.dir>/vispos.mcap`` (vispos/io/mcap_out.py's channels, settings
  ``outputs.mcap``); ``daemon.ros2_bag``: ``<logs.dir>/ros2_bag/`` (vispos/io/rosbag_out.py,
  settings ``outputs.ros2_bag``). :class:`RotatingRecorder` finishes one (an MCAP's summary
  and index, a bag's metadata.yaml) and renames it ``vispos.<UTC start>.mcap`` /
  ``ros2_bag.<UTC start>`` (``20261224T061612.345Z``: sorted by name is sorted by time)
  when it passes ``max_file_mb`` or ``max_file_age_s``, and at shutdown (SIGTERM
  included): every renamed one is complete. The unrenamed name exists only
  while the daemon writes it, or after a crash: the next start sets it aside as
  ``<name>.<UTC time>-unfinished`` (``mcap recover`` repairs an MCAP) and says so.
* the live view: ``outputs.live_view`` (enabled, host, port, images, rate, backlog: one place
  for ``vispos run --live-view`` and the daemon; ``wait_for_viewer_s`` is for a run only).

:class:`ViewerThread` is what the filter thread sees (a vispos.pipeline recorder): its
``record`` puts the frame in a queue of ``daemon.viewer_queue_frames`` and returns; a full
queue drops its oldest frame, counted (status.json ``viewers``, ``vispos status``). Which
frames carry images (every ``images.every_n_frames``-th processed frame) is decided there, at
the queue, so drops do not change it and only those frames' images are held in the queue.
"""

from __future__ import annotations

import collections
import os
import shutil
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path

from vispos.errors import VisposError

MCAP_NAME = "vispos.mcap"
BAG_NAME = "ros2_bag"
RETRY_S = 5.0  # after a failed write or open, the next attempt waits this long (s)
CLOSE_EXTRA_S = 1.0  # at shutdown, a writer gets this long (s) past the stop budget to finish


def _stamp(t_s: float) -> str:
    """UTC to the millisecond (files rotated within a second keep their order by name)."""
    t = datetime.fromtimestamp(t_s, UTC)
    return t.strftime("%Y%m%dT%H%M%S") + f".{t.microsecond // 1000:03d}Z"


def disk_bytes(path: Path) -> int:
    """Bytes of a file, or of the files in a directory (a bag); 0 when it is not there."""
    try:
        if path.is_dir():
            return sum(p.stat().st_size for p in path.iterdir() if p.is_file())
        return path.stat().st_size
    except OSError:
        return 0


def _remove(path: Path) -> None:
    if path.is_dir():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


class RotatingRecorder:
    """A recorder (MCAP file or bag directory) at ``path``, opened with ``open_recorder(path)``
    on the first frame, rotated by size and age (``settings``: a
    vispos.daemon.config.RotatedViewConfig; ``clock``: wall time, s). Not thread-safe: one
    thread (its :class:`ViewerThread`) calls :meth:`record` and :meth:`close`."""

    def __init__(self, path: Path, open_recorder: Callable[[Path], object], settings,
                 key: str, on_event=lambda msg, level="info": None, clock=time.time):
        self.path = Path(path)
        self.open_recorder = open_recorder
        self.max_bytes = int(settings.max_file_mb * 1e6)
        self.max_age_s = settings.max_file_age_s
        self.keep_files = settings.keep_files
        self.key = key  # "daemon.mcap": what events and errors name
        self.on_event = on_event
        self.clock = clock
        self.rotations = 0
        self.finished: list[Path] = []  # completed files of this run, in order
        self._rec = None
        self._opened_s = 0.0
        self._retry_at_s = 0.0
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._set_aside_leftover()

    def _target(self, t_s: float, extra: str = "") -> Path:
        base = f"{self.path.stem}.{_stamp(t_s)}{extra}"
        target = self.path.with_name(base + self.path.suffix)
        n = 1
        while target.exists():
            # "_" sorts after "." and ".mcap": a second file of the same millisecond after it
            target = self.path.with_name(f"{base}_{n}{self.path.suffix}")
            n += 1
        return target

    def _set_aside_leftover(self) -> None:
        if not self.path.exists():
            return
        try:
            mtime = self.path.stat().st_mtime
        except OSError:
            mtime = self.clock()
        target = self._target(mtime, "-unfinished")
        os.replace(self.path, target)
        self.on_event(f"{self.key}: {self.path.name} was left by a daemon that did not stop "
                      f"cleanly (no index): set aside as {target.name}"
                      + (" (mcap recover repairs it)" if self.path.suffix == ".mcap" else ""),
                      "warning")

    def rotated_files(self) -> list[Path]:
        """The finished (and set-aside) files beside ``path``, oldest first (by name: the
        UTC start time)."""
        return sorted(self.path.parent.glob(f"{self.path.stem}.*{self.path.suffix}"))

    @property
    def bytes(self) -> int:
        """Bytes of the file being written, as on disk now."""
        return disk_bytes(self.path) if self._rec is not None else 0

    @property
    def writing(self) -> bool:
        return self._rec is not None

    def record(self, *args, **kwargs) -> None:
        """One frame (vispos.pipeline recorder arguments): rotate first when due; raises
        (OSError, VisposError, the SDK's errors) when it cannot be written."""
        now = self.clock()
        if self._rec is not None and (now - self._opened_s >= self.max_age_s
                                      or disk_bytes(self.path) >= self.max_bytes):
            self._finish()
        if self._rec is None:
            if now < self._retry_at_s:
                raise VisposError(f"{self.key}: not writing (retry in "
                                  f"{self._retry_at_s - now:.1f} s)")
            try:
                self._rec = self.open_recorder(self.path)
            except Exception:
                self._retry_at_s = now + RETRY_S
                raise
            self._opened_s = now
        try:
            self._rec.record(*args, **kwargs)
        except Exception:
            self._retry_at_s = now + RETRY_S
            self._finish()
            raise

    def _finish(self) -> None:
        """Close the recorder (its file complete) and rename it to its start time; a close
        that fails (a full disk as the summary is written) renames it ``-unfinished``."""
        rec, self._rec = self._rec, None
        if rec is None:
            return
        complete = False
        try:
            rec.close()
            complete = True
        finally:
            if self.path.exists():
                target = self._target(self._opened_s, "" if complete else "-unfinished")
                os.replace(self.path, target)
                if complete:
                    self.finished.append(target)
                    self.rotations += 1
                self._prune()

    def _prune(self) -> None:
        old = self.rotated_files()
        for p in old[:max(0, len(old) - self.keep_files)]:
            _remove(p)

    def close(self) -> None:
        self._finish()


class ViewerThread(threading.Thread):
    """A pipeline recorder for the daemon's filter thread: :meth:`record` queues the frame
    (at most ``queue_frames``; a full queue drops the oldest, counted in ``dropped``) and
    returns; this thread hands each to ``sink.record`` (a :class:`RotatingRecorder` or the
    live view's FoxgloveRecorder). ``images``: the sink's ImageStreamConfig: frames not due
    for images are queued without them (the sink itself must take every frame's images it
    is given: its every_n_frames set to 1). Counts: ``offered``, ``written``, ``dropped``,
    ``failed`` (the sink raised; ``last_error``)."""

    def __init__(self, name: str, sink, images, queue_frames: int,
                 on_event=lambda msg, level="info": None):
        super().__init__(name=f"viewer-{name}", daemon=True)
        self.key = name
        self.sink = sink
        self.images_every_n = images.every_n_frames if images.enabled else 0
        self.queue_frames = queue_frames
        self.on_event = on_event
        self.offered = self.written = self.dropped = self.failed = 0
        self.last_error: str | None = None
        self.close_error: str | None = None
        self._q: collections.deque[tuple] = collections.deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._deadline = 0.0  # monotonic s: past it, what is still queued is dropped
        self._dropping = self._failing = False

    # --- the filter thread's side ------------------------------------------------------------

    def record(self, t_s: float, fixes, gates, est, frame=None, index=None) -> None:
        """Queue one processed frame (never waits for the sink)."""
        with self._cond:
            if self._stopping:
                return
            k = self.offered
            self.offered += 1
            if frame is not None and not (self.images_every_n and k % self.images_every_n == 0):
                frame = None  # no images due: do not hold them in the queue
            if len(self._q) >= self.queue_frames:
                self._q.popleft()
                self.dropped += 1
                if not self._dropping:
                    self._dropping = True
                    self.on_event(f"{self.key}: the writer is behind, frames dropped (counted in "
                                  f"the status) until it catches up; vision goes on", "warning")
            self._q.append((t_s, fixes, gates, est, frame, index))
            self._cond.notify()

    # --- this thread ----------------------------------------------------------------------

    def run(self) -> None:
        while True:
            with self._cond:
                while not self._q and not self._stopping:
                    self._cond.wait(0.5)
                if not self._q or (self._stopping and time.monotonic() > self._deadline):
                    self.dropped += len(self._q)
                    self._q.clear()
                    break
                t_s, fixes, gates, est, frame, index = self._q.popleft()
                caught_up = self._dropping and not self._q
            if caught_up:
                self._dropping = False
                self.on_event(f"{self.key}: the writer caught up ({self.dropped} frames "
                              f"dropped so far)")
            try:
                self.sink.record(t_s, fixes, gates, est, frame=frame, index=index)
            except Exception as exc:  # a viewer's file lost costs frames, never the daemon
                self.failed += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
                if not self._failing:
                    self._failing = True
                    self.on_event(f"{self.key}: write failed ({self.last_error}); frames are "
                                  f"not written (counted) until it works again", "warning")
            else:
                self.written += 1
                if self._failing:
                    self._failing = False
                    self.on_event(f"{self.key}: written again after {self.failed} frame(s) "
                                  "failed")
        try:
            self.sink.close()
        except Exception as exc:
            self.close_error = f"{type(exc).__name__}: {exc}"

    def stop(self, deadline_mono_s: float) -> None:
        """Take no more frames; write what is queued until ``deadline_mono_s`` (monotonic
        s), drop the rest (counted), then close the sink (its file complete)."""
        with self._cond:
            self._stopping = True
            self._deadline = deadline_mono_s
            self._cond.notify()
        if self.ident is None:  # never started (the daemon failed before): close it here
            self.dropped += len(self._q)
            self._q.clear()
            self.sink.close()

    def close(self) -> None:
        """Pipeline recorder protocol: stop now and wait for the sink to close."""
        self.stop(time.monotonic() + CLOSE_EXTRA_S)
        if self.is_alive():
            self.join(CLOSE_EXTRA_S + 10.0)

    @property
    def queued(self) -> int:
        return len(self._q)

    def counts(self) -> dict:
        return {"frames_offered": self.offered, "frames_written": self.written,
                "frames_dropped": self.dropped, "frames_failed": self.failed,
                "queued": self.queued, "last_error": self.last_error}


def _images_every_frame(cfg, key: str):
    """``cfg`` with ``outputs.<key>.images.every_n_frames`` = 1: the ViewerThread picks the
    frames (at its queue) and hands only those their images."""
    out = getattr(cfg.outputs, key)
    images = out.images.model_copy(update={"every_n_frames": 1})
    return cfg.model_copy(update={"outputs": cfg.outputs.model_copy(
        update={key: out.model_copy(update={"images": images})})})


class Viewers:
    """The daemon's viewer outputs of ``cfg`` (outputs.mcap, .ros2_bag, .live_view) and ``d``
    (its daemon section: mcap, ros2_bag, viewer_queue_frames, logs.dir). The live view's
    server starts here (a port in use raises VisposError before anything runs);
    :attr:`recorders` go to the filter's Pipeline; :meth:`start` after the daemon's threads,
    :meth:`stop` at shutdown."""

    def __init__(self, cfg, d, log_dir: Path, on_event=lambda msg, level="info": None,
                 clock=time.time):
        self.threads: dict[str, ViewerThread] = {}
        self.live = None
        q = d.viewer_queue_frames
        lv = cfg.outputs.live_view
        if lv.enabled:
            from vispos.io.mcap_out import FoxgloveRecorder

            self.live = FoxgloveRecorder(_images_every_frame(cfg, "live_view"), live=True)
            self.threads["live_view"] = ViewerThread("live_view", self.live, lv.images, q,
                                                     on_event)
            on_event(f"live view: {self.live.live.url} (Foxglove / Lichtblick: Open connection "
                     "-> Foxglove WebSocket; outputs.live_view)")
            if lv.host not in ("127.0.0.1", "localhost", "::1"):
                on_event(f"outputs.live_view.host {lv.host}: anyone who can reach this machine "
                         "can watch (no authentication; docs/foxglove.md)", "warning")
            if lv.wait_for_viewer_s > 0:
                on_event("outputs.live_view.wait_for_viewer_s: for vispos run only, the daemon "
                         "does not hold its cameras for a viewer (ignored)", "warning")
        if d.mcap.enabled:
            from vispos.io.mcap_out import FoxgloveRecorder

            mcfg = _images_every_frame(cfg, "mcap")
            sink = RotatingRecorder(Path(log_dir) / MCAP_NAME,
                                    lambda p: FoxgloveRecorder(mcfg, mcap=p), d.mcap,
                                    "daemon.mcap", on_event, clock)
            self.threads["mcap"] = ViewerThread("mcap", sink, cfg.outputs.mcap.images, q,
                                                on_event)
        if d.ros2_bag.enabled:
            from vispos.io.rosbag_out import Ros2BagRecorder

            bcfg = _images_every_frame(cfg, "ros2_bag")
            sink = RotatingRecorder(Path(log_dir) / BAG_NAME,
                                    lambda p: Ros2BagRecorder(p, bcfg), d.ros2_bag,
                                    "daemon.ros2_bag", on_event, clock)
            self.threads["ros2_bag"] = ViewerThread("ros2_bag", sink,
                                                    cfg.outputs.ros2_bag.images, q, on_event)

    @property
    def recorders(self) -> list[ViewerThread]:
        return list(self.threads.values())

    def start(self) -> None:
        for t in self.threads.values():
            t.start()

    def stop(self, deadline_mono_s: float) -> list[str]:
        """Write what is queued until ``deadline_mono_s`` (monotonic s), then finish every
        file and stop the live view; returns problems for the event log (a writer that did
        not finish in time leaves its file without an index)."""
        for t in self.threads.values():
            t.stop(deadline_mono_s)
        problems = []
        for name, t in self.threads.items():
            if not t.is_alive():
                continue
            t.join(max(0.05, deadline_mono_s - time.monotonic()) + CLOSE_EXTRA_S)
            if t.is_alive():
                problems.append(f"{name}: the writer had not finished at exit: its current "
                                "file may be left without an index")
            elif t.close_error:
                problems.append(f"{name}: closing failed: {t.close_error}")
        return problems

    def status(self) -> dict:
        """The ``viewers`` object of status.json (keys: docs/foxglove.md, the daemon)."""
        out: dict = {}
        for name, t in self.threads.items():
            s = t.counts()
            if isinstance(t.sink, RotatingRecorder):
                r = t.sink
                s.update({"path": str(r.path), "writing": r.writing, "bytes": r.bytes,
                          "rotations": r.rotations,
                          "last_file": None if not r.finished else str(r.finished[-1])})
            else:
                rec = t.sink
                h = rec._handoff
                s.update({"url": rec.live.url, "viewers": rec.live.viewers,
                          "images_sent": h.done, "images_dropped": h.dropped,
                          "images_rate_limited": rec.live_rate_skipped})
            out[name] = s
        return out


def status_lines(viewers: dict) -> list[str]:
    """``vispos status`` lines of status.json's ``viewers`` object."""
    lines = []
    for name, s in viewers.items():
        counts = (f"{s.get('frames_written', 0)} frames, {s.get('frames_dropped', 0)} dropped "
                  f"(writer behind), {s.get('frames_failed', 0)} failed")
        if "url" in s:
            lines.append(f"  live view    {s['url']}: {s.get('viewers', 0)} viewer(s), {counts}; "
                         f"images {s.get('images_sent', 0)} sent, {s.get('images_dropped', 0)} "
                         f"dropped (encoder busy), {s.get('images_rate_limited', 0)} held back "
                         "by outputs.live_view.max_image_rate_hz")
        else:
            state = "writing" if s.get("writing") else "idle"
            lines.append(f"  {name:12} {state} {s.get('path')}: {counts}, "
                         f"{s.get('rotations', 0)} files finished")
        if s.get("last_error"):
            lines.append(f"    last error: {s['last_error']}")
    return lines
