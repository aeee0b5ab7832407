"""One camera's marker detection in a process of its own, beside the daemon's vision thread.

A stereo frame's vision is ``detect(left)``, ``detect(right)``, then the fixes: Python runs the
two detections one after the other in one process, whatever the cores (the corner fits are
numpy's small arrays, which hold the interpreter's lock: two threads fitting side by side were
0.5-0.8x as fast as one, docs/benchmarks.md). With ``daemon.camera_processes`` the right
camera's detection (its ROI tracker, edge and photometric corner fits, its background
full-frame search) runs in a child process while the vision thread detects the left one, so a
frame's vision costs the slower camera's detection, not both (docs/benchmarks.md, "The two
cameras in parallel").

- The image goes through shared memory (a copy of ~0.1 ms for 1280x1024; through a pipe it
  cost 3.7 ms), the observations come back pickled (a few small arrays).
- The child builds its own finder from the same config (vispos.vision.tracking
  ``make_finder``), so its observations are the ones the vision thread would have made.
- Until the child is up (its imports take ~1 s) and whenever it fails (no answer within
  :data:`ANSWER_TIMEOUT_S`, an error, an exit), the frame's right image is detected in line by
  the vision thread's own finder, as without processes: no frame is lost, and the daemon tells
  it once as an event (:attr:`ProcessFinder.on_event`). A failed child is restarted after
  :data:`RESTART_FIRST_S`, doubling to :data:`RESTART_MAX_S`.
- Frames are numbered: an answer its caller never collected (the frame's left image raised
  first) is read and dropped before the next frame goes to the child, so the shared memory is
  never rewritten while the child reads it and no frame gets another frame's observations.
- The child ignores SIGINT, SIGHUP and SIGTERM (a terminal's ^C and systemd's stop reach the
  whole process group), and exits when told to stop or when its pipe closes: the daemon
  stopping, in its own time, or dying takes it along.

Who may touch this: vispos.daemon.runner wraps each vision pipeline's finder in a
:class:`ProcessFinder`; vispos.pipeline ``Pipeline.vision`` calls ``start_detect`` where a
finder has it.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import time
from collections.abc import Callable
from multiprocessing import shared_memory

import numpy as np

from vispos.records import MarkerObservation
from vispos.vision.detection import gray8

# a child that has not answered a frame in this long is taken for hung and stopped (s); a
# frame's detection takes 5-30 ms, a full-frame search 10-45 ms on a loaded 2-core machine
ANSWER_TIMEOUT_S = 2.0
# how long the child may take to start, imports and a first detection included (s)
START_TIMEOUT_S = 30.0
# a failed child is restarted after this, doubling up to the max (s)
RESTART_FIRST_S = 1.0
RESTART_MAX_S = 60.0


def _serve(conn, cfg, camera: str) -> None:
    """The child: build the finder, answer ``("detect", shm name, shape, t_s, n)`` with
    ``("obs", n, observations, background due)`` or ``("error", n, text)`` (``n``: the
    frame's number, so an answer never read is never taken for a later frame's);
    ``("forget", id)``, ``("background",)`` and ``("stop",)`` as their names say."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGHUP, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the daemon stops it (module docstring)
    from vispos.vision.tracking import make_finder

    finder = make_finder(cfg, realtime=True)
    shm = None
    try:
        conn.send(("ready", os.getpid()))
        while True:
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                return  # the daemon is gone
            kind = msg[0]
            if kind == "stop":
                return
            if kind == "forget":
                forget = getattr(finder, "forget", None)
                if forget is not None:
                    forget(camera, int(msg[1]))
            elif kind == "background":
                if getattr(finder, "background_due", False):
                    finder.start_background()
            elif kind == "detect":
                _, name, shape, t_s, n = msg
                try:
                    if shm is None or shm.name != name:
                        if shm is not None:
                            shm.close()
                        shm = shared_memory.SharedMemory(name=name)
                    # a copy: the ROI tracker keeps the image for its background search, and
                    # the daemon writes the next frame into the same memory
                    image = np.ndarray(shape, np.uint8, buffer=shm.buf).copy()
                    obs = finder.detect(image, t_s, camera)
                    answer = ("obs", n, obs, bool(getattr(finder, "background_due", False)))
                except Exception as exc:  # noqa: BLE001 - told to the daemon, which detects in line
                    answer = ("error", n, f"{type(exc).__name__}: {exc}")
                conn.send(answer)
    finally:
        close = getattr(finder, "close", None)
        if close is not None:
            close()
        if shm is not None:
            shm.close()


class CameraProcess:
    """The daemon's handle on one camera's child process (module docstring): started on
    demand, never waited for; :meth:`submit` a frame's image, :meth:`collect` its
    observations (None: detect it in line)."""

    def __init__(self, cfg, camera: str, on_event: Callable[[str, str], None]):
        self.cfg = cfg
        self.camera = camera
        self.on_event = on_event
        self.state = "stopped"  # stopped, starting, running, failed
        self.pid: int | None = None
        self.failures = 0  # children that failed (each restarted after its backoff)
        self.frames = 0  # frames the child detected
        self.last_error: str | None = None
        self._proc = None
        self._conn = None
        self._shm: shared_memory.SharedMemory | None = None
        self._started_s = 0.0
        self._retry_s = 0.0
        self._backoff_s = RESTART_FIRST_S
        self._waiting = False
        self._n = 0  # the number of the frame last submitted
        self.background_due = False

    def _start(self, now_s: float) -> None:
        ctx = multiprocessing.get_context("spawn")  # never fork a process with threads
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_serve, args=(child, self.cfg, self.camera),
                           name=f"vispos-camera-{self.camera}", daemon=True)
        try:
            proc.start()
        except OSError as exc:
            self._fail(f"could not start: {exc}", now_s)
            return
        child.close()
        self._proc, self._conn = proc, parent
        self._started_s = now_s
        self.state = "starting"

    def ready(self, now_s: float | None = None) -> bool:
        """Whether the child takes frames now (never waits): starts it where none runs and
        its restart is due, else takes its ready message where it has come."""
        if now_s is None:
            now_s = time.monotonic()
        if self.state == "running":
            if self._proc.is_alive():
                return True
            self._fail(f"exited (code {self._proc.exitcode})", now_s)
            return False
        if self.state in ("stopped", "failed"):
            if now_s >= self._retry_s:
                self._start(now_s)
            return False
        # starting
        try:
            if self._conn.poll():
                kind, pid = self._conn.recv()
                if kind == "ready":
                    self.state, self.pid = "running", int(pid)
                    self.on_event(f"camera process {self.camera}: running (pid {pid}); its "
                                  f"images are detected beside the vision thread", "info")
                    return True
            elif not self._proc.is_alive():
                self._fail(f"exited at start (code {self._proc.exitcode})", now_s)
            elif now_s - self._started_s > START_TIMEOUT_S:
                self._fail(f"not up after {START_TIMEOUT_S:g} s", now_s)
        except (EOFError, OSError, ValueError) as exc:
            self._fail(f"exited at start ({type(exc).__name__})", now_s)
        return False

    def submit(self, image: np.ndarray, t_s: float) -> bool:
        """Send ``image`` (capture time ``t_s``) to the child; False where it is not running
        (the caller detects in line)."""
        if self._waiting:
            # the last frame's answer was never collected (its caller failed before): take
            # it first, so that the child has read its image out of the shared memory
            self.collect()
        now = time.monotonic()
        if not self.ready(now):
            return False
        image = np.ascontiguousarray(gray8(image))
        try:
            if self._shm is None or self._shm.size < image.nbytes:
                self._close_shm()
                self._shm = shared_memory.SharedMemory(create=True, size=image.nbytes)
            np.copyto(np.ndarray(image.shape, np.uint8, buffer=self._shm.buf), image)
            self._n += 1
            self._conn.send(("detect", self._shm.name, image.shape, float(t_s), self._n))
        except (OSError, ValueError) as exc:
            self._fail(f"could not take a frame: {type(exc).__name__}: {exc}", now)
            return False
        self._waiting = True
        return True

    def collect(self) -> list[MarkerObservation] | None:
        """The observations of the submitted image, or None (the child failed or hung on it:
        stopped, to be restarted; the caller detects the image in line)."""
        if not self._waiting:
            return None
        self._waiting = False
        now = time.monotonic()
        end_s = now + ANSWER_TIMEOUT_S
        try:
            while True:
                if not self._conn.poll(max(0.0, end_s - time.monotonic())):
                    self._fail(f"no answer in {ANSWER_TIMEOUT_S:g} s", now)
                    return None
                answer = self._conn.recv()
                if answer[1] == self._n:
                    break  # (an older frame's answer, not read in its time, is dropped)
        except (EOFError, OSError) as exc:
            code = self._proc.exitcode if self._proc is not None else None
            self._fail(f"exited ({type(exc).__name__}, code {code})", now)
            return None
        if answer[0] == "error":
            # the same frame in line shows the vision thread's own error for it
            self.last_error = answer[2]
            return None
        self.frames += 1
        self._backoff_s = RESTART_FIRST_S
        self.background_due = answer[3]
        return answer[2]

    def send(self, *msg) -> None:
        """A ``forget`` or ``background`` message for a running child (dropped otherwise)."""
        if self.state != "running":
            return
        try:
            self._conn.send(msg)
        except (OSError, ValueError) as exc:
            self._fail(f"could not take a message: {type(exc).__name__}", time.monotonic())

    def _fail(self, why: str, now_s: float) -> None:
        self.failures += 1
        self.last_error = why
        self._stop_child(0.0)
        self.state = "failed"
        self._retry_s = now_s + self._backoff_s
        self.on_event(f"camera process {self.camera}: {why}; its images are detected in line, "
                      f"restart in {self._backoff_s:g} s", "warning")
        self._backoff_s = min(2.0 * self._backoff_s, RESTART_MAX_S)

    def _stop_child(self, wait_s: float) -> None:
        """Tell the child to stop, give it ``wait_s`` (none while it starts: it reads its
        pipe only once up), then kill it."""
        if self.state == "starting":
            wait_s = 0.0
        proc, conn = self._proc, self._conn
        self._proc = self._conn = None
        self._waiting = False
        self.background_due = False
        self.pid = None
        if conn is not None:
            try:
                conn.send(("stop",))
            except (OSError, ValueError):
                pass
        if proc is not None:
            proc.join(wait_s)
            if proc.is_alive():
                proc.kill()
                proc.join(1.0)
        if conn is not None:
            conn.close()

    def _close_shm(self) -> None:
        if self._shm is not None:
            self._shm.close()
            try:
                self._shm.unlink()
            except FileNotFoundError:
                pass
            self._shm = None

    def close(self, wait_s: float = 0.5) -> None:
        """Stop the child (``wait_s`` for it to end, then killed) and free the memory."""
        self._stop_child(wait_s)
        self.state = "stopped"
        self._retry_s = float("inf")
        self._close_shm()

    def describe(self) -> dict:
        """The status file's entry (README, "vispos status")."""
        return {"state": self.state, "pid": self.pid, "frames": self.frames,
                "failures": self.failures, "last_error": self.last_error}


class ProcessFinder:
    """A finder (``detect(image, t_s, camera)``) whose ``cameras`` are detected in child
    processes (:class:`CameraProcess`) and the rest, and any camera whose child is not
    running, by ``local`` (the vision thread's own finder)."""

    def __init__(self, local, cfg, cameras: tuple[str, ...],
                 on_event: Callable[[str, str], None]):
        self.local = local
        self.processes = {c: CameraProcess(cfg, c, on_event) for c in cameras}

    def detect(self, image: np.ndarray, t_s: float, camera: str) -> list[MarkerObservation]:
        """In line, by the local finder."""
        return self.local.detect(image, t_s, camera)

    def start_detect(self, image: np.ndarray, t_s: float, camera: str
                     ) -> Callable[[], list[MarkerObservation]]:
        """Start detecting ``image``; the returned call gives its observations (from the
        camera's child where it takes the image, else in line, then or on failure)."""
        proc = self.processes.get(camera)
        if proc is None or not proc.submit(image, t_s):
            return lambda: self.local.detect(image, t_s, camera)

        def result() -> list[MarkerObservation]:
            obs = proc.collect()
            return self.local.detect(image, t_s, camera) if obs is None else obs
        return result

    def forget(self, camera: str, marker_id: int) -> None:
        """Pass on to the finder that follows ``camera`` (see ``RoiTracker.forget``); both,
        since a child that fails hands the camera back to the local one."""
        forget = getattr(self.local, "forget", None)
        if forget is not None:
            forget(camera, marker_id)
        if camera in self.processes:
            self.processes[camera].send("forget", int(marker_id))

    @property
    def background_due(self) -> bool:
        """Whether a background search is due here or in a child (``start_background``)."""
        return (bool(getattr(self.local, "background_due", False))
                or any(p.background_due for p in self.processes.values()))

    def start_background(self) -> None:
        """Start the background searches due, here and in the children."""
        if getattr(self.local, "background_due", False):
            self.local.start_background()
        for p in self.processes.values():
            if p.background_due:
                p.background_due = False
                p.send("background")

    def close(self) -> None:
        """Stop the children and the local finder's threads."""
        for p in self.processes.values():
            p.close()
        close = getattr(self.local, "close", None)
        if close is not None:
            close()

    def describe(self) -> dict:
        """Per camera in a child process, its :meth:`CameraProcess.describe`."""
        return {c: p.describe() for c, p in self.processes.items()}
