"""What the daemon writes to disk: rotating JSON Lines logs, the human event
log, and the optional frame recording.

* :class:`RotatingJsonl`: ``fixes.jsonl`` / ``filtered.jsonl`` in the docs/formats.md
  formats (the lines of :mod:`vispos.io.logs`), appended; when the file passes
  ``max_file_mb`` or ``max_file_age_s`` it is renamed to
  ``<stem>.<UTC start>.jsonl`` and a new one begun; at most ``keep_files``
  rotated files are kept (oldest deleted). ``reopen()`` (SIGHUP) closes and
  reopens the path, for an external logrotate.
* :func:`event_logger`: ``events.log``, one line per event, size-rotated, also
  on stderr (the journal under systemd).
* :class:`FrameRecorder`: a thread writing frames in the docs/formats.md recording
  layout (``frames.csv``, ``left/``, ``right/``, ``rig.json``) from a bounded
  queue; when the disk's free space falls below ``min_free_mb`` it stops
  recording (the daemon goes on) and says why.
"""

from __future__ import annotations

import collections
import csv
import json
import logging
import logging.handlers
import os
import shutil
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import cv2

from vispos.records import StereoFrame


def _stamp(t_s: float) -> str:
    return datetime.fromtimestamp(t_s, UTC).strftime("%Y%m%dT%H%M%SZ")


class RotatingJsonl:
    """Append-only JSON Lines file rotated by size and age (see module doc)."""

    def __init__(self, path: str | Path, max_bytes: int, max_age_s: float, keep_files: int,
                 clock=time.time):
        self.path = Path(path)
        self.max_bytes = max_bytes
        self.max_age_s = max_age_s
        self.keep_files = keep_files
        self.clock = clock
        self.lines = 0
        self.rotations = 0
        self.failed_writes = 0  # batches not written (disk full, I/O error), lines not kept
        self.close_error: str | None = None
        self._lock = threading.Lock()
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._open()

    def _open(self) -> None:
        self._fh = self.path.open("a", encoding="utf-8")
        self._size = self._fh.tell()
        try:
            st = self.path.stat()
            # an existing file keeps its age (mtime of its first write is not kept: use ctime)
            self._opened_s = min(self.clock(), st.st_ctime) if self._size else self.clock()
        except OSError:
            self._opened_s = self.clock()

    def write_many(self, objs: list[dict]) -> None:
        """Append the lines and flush them (one flush per batch, e.g. per frame).

        A write that fails (a full disk: OSError) raises, after the file is cut back to its
        last whole batch: a batch is in the log whole or not at all, so the lines written
        once there is space again follow whole lines and the log replays (at most a last
        line cut off by a pulled plug is lost, never one in the middle)."""
        if not objs:
            return
        text = "".join(json.dumps(o, separators=(",", ":"), allow_nan=False) + "\n" for o in objs)
        with self._lock:
            if self._size and (self._size + len(text) > self.max_bytes
                               or self.clock() - self._opened_s >= self.max_age_s):
                self._rotate()
            try:
                self._fh.write(text)
                self._fh.flush()
            except OSError:
                self.failed_writes += 1
                self._cut_back()
                raise
            self._size += len(text.encode("utf-8"))
            self.lines += len(objs)

    def _cut_back(self) -> None:
        """After a failed write: drop what the handle still buffers, cut the file back to
        the bytes of the whole batches written (``_size``) and reopen it for appending."""
        try:
            self._fh.close()  # flushes once more; on a full disk that fails too: the handle is closed
        except OSError:
            pass
        try:
            os.truncate(self.path, self._size)
        except OSError:
            pass  # the reader then finds one bad line where the disk ran out
        self._fh = self.path.open("a", encoding="utf-8")

    def _rotate(self) -> None:
        self._fh.close()
        base = f"{self.path.stem}.{_stamp(self._opened_s)}"
        target = self.path.with_name(base + self.path.suffix)
        n = 1
        while target.exists():
            target = self.path.with_name(f"{base}-{n}{self.path.suffix}")
            n += 1
        os.replace(self.path, target)
        self.rotations += 1
        self._prune()
        self._open()

    def rotated_files(self) -> list[Path]:
        return sorted(self.path.parent.glob(f"{self.path.stem}.*{self.path.suffix}"))

    def _prune(self) -> None:
        old = self.rotated_files()
        for p in old[:max(0, len(old) - self.keep_files)]:
            try:
                p.unlink()
            except OSError:
                pass

    def reopen(self) -> None:
        with self._lock:
            self._fh.close()
            self._open()

    def close(self) -> None:
        """Flush, fsync and close; on a full or failing disk (flush or fsync raising) the file
        is closed anyway and the error kept in ``close_error``: a shutdown never fails on it
        (what was written whole stays; write_many cut any half batch back)."""
        with self._lock:
            if self._fh.closed:
                return
            try:
                self._fh.flush()
                os.fsync(self._fh.fileno())
            except OSError as exc:
                self.close_error = f"{self.path}: {exc.strerror or exc}"
            finally:
                try:
                    self._fh.close()
                except OSError:
                    pass


class _ReopenableRotatingHandler(logging.handlers.RotatingFileHandler):
    def reopen(self) -> None:
        self.acquire()
        try:
            if self.stream is not None:
                self.stream.close()
            self.stream = self._open()
        finally:
            self.release()


def event_logger(log_dir: Path, max_bytes: int, keep_files: int,
                 stderr: bool = True) -> tuple[logging.Logger, list]:
    """The ``vispos.daemon.runner`` logger writing ``events.log`` (and stderr); returns
    it and its handlers (to reopen on SIGHUP and close at exit)."""
    log = logging.getLogger("vispos.daemon.runner")
    log.setLevel(logging.INFO)
    log.propagate = False
    for h in list(log.handlers):
        log.removeHandler(h)
        h.close()
    fmt = logging.Formatter("%(asctime)s.%(msecs)03dZ %(levelname)s %(message)s",
                            datefmt="%Y-%m-%dT%H:%M:%S")
    fmt.converter = time.gmtime
    handlers: list = []
    fh = _ReopenableRotatingHandler(log_dir / "events.log", maxBytes=max_bytes,
                                    backupCount=keep_files, encoding="utf-8")
    fh.setFormatter(fmt)
    handlers.append(fh)
    if stderr:
        sh = logging.StreamHandler()
        sh.setFormatter(logging.Formatter("%(levelname)s %(message)s"))
        handlers.append(sh)
    for h in handlers:
        log.addHandler(h)
    # the bridges' own warnings (undecodable MAVLink input, a TCP client dropped, ...) go
    # to the same places, and only there: an earlier daemon's handlers in this process
    # (tests) are taken off, as they are off the daemon's own logger above
    for name in ("vispos.bridges",):
        other = logging.getLogger(name)
        other.setLevel(logging.INFO)
        for h in list(other.handlers):
            if getattr(h, "vispos_daemon", False):
                other.removeHandler(h)
                h.close()
        for h in handlers:
            h.vispos_daemon = True
            other.addHandler(h)
    return log, handlers


class FrameRecorder(threading.Thread):
    """Records frames in the docs/formats.md layout under ``dir/<UTC start>/``.

    ``put`` never blocks: a full queue drops the oldest frame (counted in
    ``dropped``). Free disk space is checked before every frame; below
    ``min_free_mb`` the recorder stops for good (``state`` "stopped",
    ``stopped_reason`` says why) and the daemon goes on.
    """

    COLUMNS = ("index", "t_left_s", "t_right_s", "left", "right")

    def __init__(self, base_dir: Path, rig_json: dict, min_free_mb: float, every_n: int,
                 queue_frames: int, on_event=lambda msg: None, free_bytes=None):
        super().__init__(name="recorder", daemon=True)
        self.dir = Path(base_dir) / _stamp(time.time())
        self.rig_json = rig_json
        self.min_free_mb = min_free_mb
        self.every_n = every_n
        self.on_event = on_event
        self.free_bytes = free_bytes or (lambda p: shutil.disk_usage(p).free)
        self.state = "recording"
        self.stopped_reason: str | None = None
        self.frames = 0
        self.dropped = 0
        self.offered = 0
        self.beat_s = time.monotonic()
        self._q: collections.deque[StereoFrame] = collections.deque()
        self._maxlen = queue_frames
        self._cond = threading.Condition()
        self._stopping = False
        self._csv = None
        self._writer = None

    def put(self, frame: StereoFrame) -> None:
        self.offered += 1
        if self.state != "recording" or (self.offered - 1) % self.every_n:
            return
        with self._cond:
            if len(self._q) >= self._maxlen:
                self._q.popleft()
                self.dropped += 1
            self._q.append(frame)
            self._cond.notify()

    def stop(self) -> None:
        with self._cond:
            self._stopping = True
            self._cond.notify()

    def _halt(self, why: str) -> None:
        self.state = "stopped"
        self.stopped_reason = why
        self.on_event(f"recording stopped: {why}; the daemon goes on")
        with self._cond:
            self._q.clear()

    def run(self) -> None:
        try:
            self.dir.mkdir(parents=True, exist_ok=True)
            (self.dir / "rig.json").write_text(json.dumps(self.rig_json, indent=1))
            self._csv = (self.dir / "frames.csv").open("w", newline="", encoding="utf-8")
            self._writer = csv.writer(self._csv)
            self._writer.writerow(self.COLUMNS)
            self._csv.flush()
        except OSError as exc:
            self._halt(f"cannot write {self.dir}: {exc.strerror}")
        while True:
            with self._cond:
                while not self._q and not self._stopping:
                    self.beat_s = time.monotonic()
                    self._cond.wait(0.5)
                if self._stopping:
                    break
                frame = self._q.popleft()
            self.beat_s = time.monotonic()
            if self.state == "recording":
                self._record(frame)
        if self._csv is not None:
            self._csv.close()

    def _record(self, f: StereoFrame) -> None:
        try:
            free_mb = self.free_bytes(self.dir) / 1e6
        except OSError as exc:
            self._halt(f"cannot check free space on {self.dir}: {exc.strerror}")
            return
        if free_mb < self.min_free_mb:
            self._halt(f"{free_mb:.0f} MB free on {self.dir} < {self.min_free_mb:.0f} MB "
                       f"(daemon.record.min_free_mb)")
            return
        n = self.frames
        row = [f.index, "", "", "", ""]
        try:
            if f.left is not None:
                rel = f"left/{n:06d}.png"
                (self.dir / "left").mkdir(exist_ok=True)
                if not cv2.imwrite(str(self.dir / rel), f.left):
                    raise OSError(0, f"cannot write {rel}")
                row[1], row[3] = f"{f.t_left_s:.6f}", rel
            if f.right is not None and f.t_right_s is not None:
                rel = f"right/{n:06d}.png"
                (self.dir / "right").mkdir(exist_ok=True)
                if not cv2.imwrite(str(self.dir / rel), f.right):
                    raise OSError(0, f"cannot write {rel}")
                row[2], row[4] = f"{f.t_right_s:.6f}", rel
                if f.left is None:
                    row[1] = row[2]  # t_left_s is required: a right-only frame keeps its time
            self._writer.writerow(row)
            self._csv.flush()
        except OSError as exc:
            self._halt(f"write failed in {self.dir}: {exc.strerror or exc}")
            return
        self.frames += 1
