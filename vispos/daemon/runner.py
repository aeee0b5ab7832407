"""``vispos daemon --config FILE``: cameras in, positions out, unattended.

The Daemon owns the threads below, their queues and their shutdown order; the parts that
are not that are their own modules: the output thread's side (outputs.py: estimates to the
bridges, the links' events), config, logs, health, sd_notify, the viewers.

Threads and what flows between them (each queue bounded; a full queue drops
its oldest item and counts it, so the newest frame is the one processed)::

    capture-left  --FrameQueue--\\
                                 pair --vision queue--> vision-0..N --(in order)--> filter --> output
    capture-right --FrameQueue--/   \\--> recorder (optional)

* capture (capture.py): one per camera, reopened with backoff when it fails;
* pair (pairing.py): stereo pairs by capture time, mono frames when a camera
  is down or a partner is missing;
* vision: ``Pipeline.vision`` (detection + fixes), ``daemon.vision_threads``
  of them on successive frames. The vision queue holds one frame per vision thread:
  frames arriving faster than vision takes them replace the waiting one (counted,
  ``frames.dropped_overload``); a vision thread takes a frame only while fewer than
  two per vision thread wait for the filter, so a filter that falls behind (a slow
  disk) drops frames there too instead of piling up images;
* filter: ``Pipeline.fuse`` in frame order; writes fixes.jsonl and
  filtered.jsonl (docs/formats.md, rotated);
* output: MAVLink / NMEA bridges; an estimate older than
  ``daemon.max_output_latency_s`` is withheld, never sent late;
* main thread: signals (SIGTERM/SIGINT stop within 2 s, SIGHUP reopens the
  logs), the status file, systemd readiness and watchdog pings, stall
  detection.

The capture clock is UNIX time (s): live timestamps are the driver's, files and
recordings are scheduled on it (capture.py). Capture -> message latency is
``time.time()`` after the bridge wrote the message minus the frame's capture time.
A frame's index is its camera's frame counter (the left one's; the right one's for a
right-only frame), gaps where frames were dropped, so the frame-time check
(``checks.stamp_tolerance_periods``) predicts from the frames the camera delivered, not
from the ones processed.
"""

from __future__ import annotations

import collections
import os
import signal
import sys
import threading
import time
from pathlib import Path

from vispos import __version__
from vispos.daemon.config import DaemonConfig, camera_processes_on
from vispos.daemon.health import DropWindow, Rolling, daemon_status, write_status
from vispos.daemon.logs import FrameRecorder, RotatingJsonl, event_logger
from vispos.daemon.outputs import DaemonOutputs
from vispos.daemon.sdnotify import Notifier
from vispos.daemon.viewers import Viewers
from vispos.errors import VisposError
from vispos.io.capture import (
    Backoff,
    CaptureThread,
    FrameQueue,
    PlaybackClock,
    make_source,
)
from vispos.io.logs import (
    attitude_to_dict,
    estimate_to_dict,
    fix_to_dict,
    frame_to_dict,
    gate_to_dict,
)
from vispos.io.pairing import Pair, pair_ready
from vispos.io.playback import recording_attitude

STOP_BUDGET_S = 1.5
SWITCH_INTERVAL_S = 0.0005  # Python's thread switch interval while the daemon runs (s)  # joins at shutdown share this (SIGTERM -> exit well within 2 s)
# the longest a vision thread waits for its frame's estimate before it starts the frame's
# background search anyway (_start_background; s): a frame's vision and fusion take ~10 ms
BACKGROUND_WAIT_S = 0.05


class _Worker(threading.Thread):
    """A thread that runs ``body`` until stop and keeps a heartbeat for the watchdog."""

    def __init__(self, name: str, body, stop: threading.Event, on_crash):
        super().__init__(name=name, daemon=True)
        self.body = body
        self.stop = stop
        self.on_crash = on_crash
        self.beat_s = time.monotonic()

    def run(self) -> None:
        try:
            self.body(self)
        except Exception as exc:  # a bug: report it; the watchdog restarts the service
            self.on_crash(f"thread {self.name} died: {type(exc).__name__}: {exc}")


class Daemon(DaemonOutputs):
    """The running service; :meth:`run` returns the exit status."""

    def __init__(self, cfg, d: DaemonConfig, outputs: list[tuple[object, str, str]],
                 log=None, stderr_log: bool = True, config_path: str = ""):
        from vispos.pipeline import Pipeline

        self.cfg = cfg
        self.d = d
        self.config_path = config_path
        self.stop_event = threading.Event()
        self.started_s = time.time()
        self.log_dir = Path(d.logs.dir)
        try:
            self.log_dir.mkdir(parents=True, exist_ok=True)
            Path(d.status_file).parent.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise VisposError(f"daemon.logs.dir / daemon.status_file: cannot create "
                              f"{exc.filename}: {exc.strerror}") from None
        max_bytes = int(d.logs.max_file_mb * 1e6)
        self.log, self._log_handlers = event_logger(self.log_dir, max_bytes, d.logs.keep_files,
                                                    stderr=stderr_log)
        self.fix_log = RotatingJsonl(self.log_dir / "fixes.jsonl", max_bytes,
                                     d.logs.max_file_age_s, d.logs.keep_files)
        self.nav_log = RotatingJsonl(self.log_dir / "filtered.jsonl", max_bytes,
                                     d.logs.max_file_age_s, d.logs.keep_files)
        self.events: collections.deque[str] = collections.deque(maxlen=20)
        self.last_error: str | None = None

        # MCAP / ROS 2 bag beside the logs and the live view, each on a thread of its own
        # (the live view's port is taken here: in use, the daemon stops before it starts)
        self.viewers = Viewers(cfg, d, self.log_dir, on_event=self.event)
        # the filter's pipeline, and one per vision thread (detectors are not shared)
        self.pipeline = Pipeline(cfg, None, recorders=self.viewers.recorders)
        # (real time: the ROI tracker's background search off the frames' path, tracking.background_search)
        self.vision_pipelines = [Pipeline(cfg, None, realtime=True) for _ in range(d.vision_threads)]
        for p in self.vision_pipelines:  # started once the frame's estimate is out: _start_background
            p.start_background_after_vision = False
        if camera_processes_on(d, cfg.cameras.right is not None):
            from vispos.daemon.camera_process import ProcessFinder

            # the right image detected in a child process beside the left (camera_process.py;
            # both cameras in children was slower: three processes on 2 cores, vision p99
            # 62-83 ms against 38-51 ms at 30 fps, docs/benchmarks.md)
            for p in self.vision_pipelines:
                p.finder = ProcessFinder(p.finder, cfg, ("right",), on_event=self.event)
        self.outputs = outputs  # (bridge, name, url)

        clock = self.clock = PlaybackClock()
        self.cond = threading.Condition()
        self.queues: dict[str, FrameQueue] = {}
        self.cameras: dict[str, CaptureThread] = {}
        sizes = {"left": cfg.cameras.left.size_px,
                 "right": cfg.cameras.right.size_px if cfg.cameras.right else None}
        for name in ("left", "right"):
            scfg = getattr(d.sources, name)
            if scfg is None:
                continue
            src = make_source(name, scfg, clock, tuple(sizes[name]) if sizes[name] else None)
            q = FrameQueue(scfg.queue_frames, self.cond)
            self.queues[name] = q
            self.cameras[name] = CaptureThread(
                src, q, self.stop_event, Backoff(d.reconnect_first_s, d.reconnect_max_s),
                on_event=self.event)
        self.max_skew_s = cfg.stereo.max_skew_s if cfg.stereo else 0.0
        # a recording's attitude.csv is played with its frames (live: the autopilot's)
        self.attitude = (recording_attitude(d.sources.left, clock)
                         if d.sources.left.kind == "recording" else None)
        self.attitude_samples = 0
        self.attitude_source = "recording attitude.csv" if self.attitude is not None else None

        # pair -> vision
        self.vcond = threading.Condition()
        self.vqueue: collections.deque = collections.deque()
        self.next_seq = 0
        self.dropped_overload = 0
        self.drops = DropWindow()  # paired and dropped frames of the last seconds
        self.overloaded = False
        # frames a vision thread may hold or have waiting for the filter (taken before a
        # frame, given back when the filter takes its result): bounds self.results
        self.filter_slots = 2 * d.vision_threads
        self._slots = threading.Semaphore(self.filter_slots)
        # frames the filter processed, by kind; "paired" counts what the pairing emitted
        self.frame_counts = {"stereo": 0, "mono_left": 0, "mono_right": 0, "bad": 0}
        self.paired = 0
        self.markers_in_view: dict[str, list[int]] = {"left": [], "right": []}
        self.last_frame_s: float | None = None
        self._pair_times: collections.deque[float] = collections.deque(maxlen=64)
        # vision -> filter (reordered by seq)
        self.fcond = threading.Condition()
        self.results: dict[int, tuple] = {}
        self.filter_seq = 0
        # the newest seq whose estimate the outputs have sent (or that had none): a vision
        # thread starts its frame's background search after it (_start_background); the
        # newest seq whose estimate is queued for the outputs
        self.fused_seq = -1
        self.queued_seq = -1
        # filter -> output
        self.ocond = threading.Condition()
        self.oqueue: collections.deque = collections.deque(maxlen=64)
        self.output_dropped = 0

        self.sent = {name: 0 for _, name, _ in outputs}
        self.withheld = {name: 0 for _, name, _ in outputs}
        self.withheld_reasons: dict[str, dict[str, int]] = {name: {} for _, name, _ in outputs}
        self.estimates = 0
        self.log_frames_lost = 0  # frames whose log lines could not be written (disk full)
        self._logs_failing = False
        self.last_estimate = None
        self.last_accepted_fix_s: float | None = None
        # in the data's order; the two waits are queueing (a frame ready, its stage busy with
        # an earlier one): where the latency's tail comes from once vision is slower than
        # the cameras
        self.stages = {k: Rolling(1000) for k in ("capture", "pair_wait", "vision_wait", "vision",
                                                  "filter_wait", "filter", "output")}
        self.latency = Rolling(2000)
        self.stalled = False
        self.recorder: FrameRecorder | None = None
        if d.record.enabled:
            from vispos.rig_json import rig_json_from_config

            self.recorder = FrameRecorder(Path(d.record.dir), rig_json_from_config(cfg),
                                          d.record.min_free_mb, d.record.every_n_frames,
                                          d.record.queue_frames, on_event=self.event)
        self.notifier = Notifier()
        self._link_seen: dict[str, dict] = {}
        self._reopen = False
        self._stale = False
        self._workers: list[_Worker] = []
        self.run_started_s = time.time()

    # -- events -------------------------------------------------------------------------

    def event(self, msg: str, level: str = "info") -> None:
        self.events.append(f"{time.time():.3f} {msg}")
        getattr(self.log, level)(msg)
        if level in ("warning", "error"):
            self.last_error = msg

    def _crash(self, msg: str) -> None:
        self.event(msg, "error")

    # -- threads --------------------------------------------------------------------------

    def _pair_loop(self, w: _Worker) -> None:
        left = self.queues["left"]
        right = self.queues.get("right")
        cams = self.cameras
        while not self.stop_event.is_set():
            w.beat_s = time.monotonic()
            with self.cond:
                pairs = []
                for attempt in range(2):  # what is ready now, else after a wake-up
                    pairs = pair_ready(
                        left, right, time.time(), self.max_skew_s, self.d.pair_wait_s,
                        left_live=cams["left"].state == "streaming",
                        right_live="right" in cams and cams["right"].state == "streaming")
                    if pairs or attempt:
                        break
                    self.cond.wait(0.02)  # a put or 20 ms (a partner's wait running out)
            for p in pairs:
                self._dispatch(p)

    def _dispatch(self, p: Pair) -> None:
        now = time.time()
        self.paired += 1
        self.last_frame_s = now
        self._pair_times.append(now)
        # the frame's wait for its partner, from the later image's arrival
        self.stages["pair_wait"].add(now - max(i.t_arrival_s for i in (p.left, p.right) if i))
        for img in (p.left, p.right):
            if img is not None:
                self.stages["capture"].add(img.read_s)
        with self.vcond:
            dropped = len(self.vqueue) >= self.d.vision_threads
            if dropped:
                self.vqueue.popleft()
                self.dropped_overload += 1
            self.drops.add(now, dropped)
            self.vqueue.append((p, time.perf_counter()))
            self.vcond.notify()
        with self.fcond:  # a vision thread waiting to start a background search: a frame is in
            self.fcond.notify_all()

    def _vision_loop(self, w: _Worker, k: int) -> None:
        pipe = self.vision_pipelines[k]
        while not self.stop_event.is_set():
            w.beat_s = time.monotonic()
            if not self._slots.acquire(timeout=0.2):
                continue  # the filter is behind: the waiting frame is replaced by newer ones
            with self.vcond:
                if not self.vqueue:
                    self.vcond.wait(0.2)
                    self._slots.release()
                    continue
                p, t_queued = self.vqueue.popleft()
                seq = self.next_seq
                self.next_seq += 1
            # the camera's frame counter, not seq: frames dropped before vision leave gaps
            frame = p.frame((p.left or p.right).seq)
            t0 = time.perf_counter()
            self.stages["vision_wait"].add(t0 - t_queued)
            try:
                admitted = pipe.admit(frame)
                fixes = None if admitted is None else pipe.vision(admitted)
                frame = admitted or frame
            except Exception as exc:  # never lose the sequence number: the filter waits for it
                self.event(f"vision failed on frame {seq}: {type(exc).__name__}: {exc}", "warning")
                fixes = None
            pipe.result.events.clear()
            self.stages["vision"].add(time.perf_counter() - t0)
            if fixes is not None:
                seen = {"mono_left": set(), "mono_right": set()}
                for f in fixes:
                    if f.method in seen:
                        seen[f.method].add(int(f.marker_id))
                if p.left is not None:
                    self.markers_in_view["left"] = sorted(seen["mono_left"])
                if p.right is not None:
                    self.markers_in_view["right"] = sorted(seen["mono_right"])
            if self.recorder is not None:
                self.recorder.put(frame)
            with self.fcond:
                self.results[seq] = (frame, fixes, time.perf_counter())
                self.fcond.notify_all()
            self._start_background(pipe, seq)

    def _start_background(self, pipe, seq: int) -> None:
        """Start the ROI tracker's background search due in frame ``seq``'s images once the
        outputs have sent that frame's estimate (or the filter found it had none), or a next
        frame waits for vision, or :data:`BACKGROUND_WAIT_S` has passed: a full-frame search
        beside the frame's own vision, fusion or send slowed them (two searches side by side
        take 1.6x as long each on a 2-core machine), and the time until the next frame is
        idle."""
        finder = pipe.finder
        if not getattr(finder, "background_due", False):
            return
        with self.fcond:
            self.fcond.wait_for(lambda: self.fused_seq >= seq or bool(self.vqueue)
                                or self.stop_event.is_set(), BACKGROUND_WAIT_S)
        finder.start_background()

    def _fused(self, seq: int) -> None:
        """Frame ``seq``'s estimate is sent, or it had none (_start_background)."""
        with self.fcond:
            self.fused_seq = max(self.fused_seq, seq)
            self.fcond.notify_all()

    def _filter_loop(self, w: _Worker) -> None:
        pipe = self.pipeline
        r = pipe.result
        while not self.stop_event.is_set():
            w.beat_s = time.monotonic()
            with self.fcond:
                item = self.results.pop(self.filter_seq, None)
                if item is None:
                    self.fcond.wait(0.2)
                    continue
                seq = self.filter_seq
                self.filter_seq += 1
            self._slots.release()
            frame, fixes, t_done = item
            t0 = time.perf_counter()
            self.stages["filter_wait"].add(t0 - t_done)
            if fixes is None:
                self.frame_counts["bad"] += 1
                self._fused(seq)
                continue
            kind = ("stereo" if frame.left is not None and frame.right is not None
                    else "mono_left" if frame.left is not None else "mono_right")
            self.frame_counts[kind] += 1
            att_lines = []
            if self.attitude is not None:
                samples = list(self.attitude.until(frame.t_s, self.cfg.filter.history_s / 2))
            else:
                # live: the autopilot's ATTITUDE from the MAVLink link, already on the capture
                # clock (the bridge maps its boot time through TIMESYNC / SYSTEM_TIME)
                samples = [a for bridge, _, _ in self.outputs
                           if self.cfg.filter.use_attitude and hasattr(bridge, "attitude_samples")
                           for a in bridge.attitude_samples(frame.t_s)]
                if samples:
                    self.attitude_source = "mavlink ATTITUDE"
            for a in samples:
                pipe.filter.process_attitude(a)
                att_lines.append(attitude_to_dict(a))
            self.attitude_samples += len(att_lines)
            est = pipe.fuse(frame, fixes)
            if est is not None:
                # out first: the logs' serialisation and writes (~1-2 ms a frame at 30 fps)
                # need not stand between the estimate and the autopilot
                self.estimates += 1
                self.last_estimate = est
                with self.ocond:
                    if len(self.oqueue) == self.oqueue.maxlen:
                        self.output_dropped += 1
                    self.oqueue.append(est)
                    self.queued_seq = seq
                    self.ocond.notify()
            else:
                self._fused(seq)
            # as vispos run writes it: attitude, the frame's fixes, then its frame line, so
            # `vispos replay` reproduces the daemon's filtered log
            fix_lines = att_lines + [fix_to_dict(f) for f in r.fixes] + [
                frame_to_dict(frame.t_s, frame.index, len(r.fixes))]
            nav_lines = [gate_to_dict(g) for g in r.gates]
            if any(g.accepted for g in r.gates):
                self.last_accepted_fix_s = max(g.t_s for g in r.gates if g.accepted)
            if est is not None:
                nav_lines.append(estimate_to_dict(est))
            events = list(r.events)
            # a daemon runs for weeks: keep nothing per frame in memory
            r.fixes.clear()
            r.gates.clear()
            r.estimates.clear()
            r.events.clear()
            try:
                self.fix_log.write_many(fix_lines)
                self.nav_log.write_many(nav_lines)
            except OSError as exc:
                # the outputs go on; the frame's log lines are lost (counted), said once
                self.log_frames_lost += 1
                if not self._logs_failing:
                    self.event(f"log write failed: {exc.strerror or exc}; positions are still sent, "
                               "log lines are lost (counted) until writing works again", "warning")
                self._logs_failing = True
            else:
                if self._logs_failing:
                    self.event(f"logs written again after {self.log_frames_lost} frame(s) lost")
                self._logs_failing = False
            for ev in events:
                self.event(f"filter: {ev}")
            self.stages["filter"].add(time.perf_counter() - t0)

    # -- status ------------------------------------------------------------------------

    def status(self, state: str = "running") -> dict:
        """What the status file says now (:func:`vispos.daemon.health.daemon_status`)."""
        return daemon_status(self, state)

    # -- main ---------------------------------------------------------------------------

    def _threads_healthy(self) -> bool:
        now = time.monotonic()
        threads = list(self.cameras.values()) + self._workers
        if self.recorder is not None:
            threads.append(self.recorder)
        for t in threads:
            if isinstance(t, CaptureThread) and t.state == "ended":
                continue
            if not t.is_alive() or now - t.beat_s > self.d.hung_thread_s:
                return False
        return True

    def _all_ended(self) -> bool:
        if not all(c.state == "ended" for c in self.cameras.values()):
            return False
        with self.cond:
            queued = sum(len(q) for q in self.queues.values())
        return (queued == 0 and not self.vqueue and not self.results
                and self.filter_seq == self.next_seq and not self.oqueue)

    def run(self) -> int:
        self._install_signals()
        # a thread holding the GIL (the filter's numpy) keeps a woken one waiting up to the
        # switch interval (5 ms by default): the link's reader must answer TIMESYNC within
        # a millisecond of arrival
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        # files and recordings start playing now, not when the (slow) set-up began
        self.clock.epoch_s = time.time() + 0.1
        self.run_started_s = time.time()
        workers = [_Worker("pair", self._pair_loop, self.stop_event, self._crash)]
        for k in range(self.d.vision_threads):
            workers.append(_Worker(f"vision-{k}", lambda w, k=k: self._vision_loop(w, k),
                                   self.stop_event, self._crash))
        workers.append(_Worker("filter", self._filter_loop, self.stop_event, self._crash))
        workers.append(_Worker("output", self._output_loop, self.stop_event, self._crash))
        for bridge, name, _ in self.outputs:  # the link's input, read as it arrives
            if hasattr(bridge, "receive") and getattr(bridge, "clock", None) is not None:
                workers.append(_Worker(f"{name}-receive", lambda w, b=bridge, n=name:
                                       self._receive_loop(w, b, n), self.stop_event, self._crash))
        self._workers = workers
        for t in workers:
            t.start()
        if self.recorder is not None:
            self.recorder.start()
        self.viewers.start()
        for c in self.cameras.values():
            c.start()
        cams = ", ".join(f"{n}: {c.source.describe()}" for n, c in self.cameras.items())
        outs = ", ".join(f"{n} {u}" for _, n, u in self.outputs) or "none"
        self.event(f"started vispos {__version__} pid {os.getpid()}: {cams}; outputs {outs}; "
                   f"logs in {self.log_dir}; status in {self.d.status_file}")
        self.notifier.notify("READY=1\nSTATUS=starting")
        next_status = 0.0
        next_ping = 0.0
        ping_period = (self.notifier.watchdog_s or 0.0) / 3.0
        rc = 0
        while not self.stop_event.is_set():
            self.stop_event.wait(0.05)
            now = time.time()
            if self._reopen:
                self._reopen = False
                self._reopen_logs()
            self._check_stall(now)
            self._check_overload(now)
            if self._all_ended():
                self.event("all sources ended: stopping")
                break
            if now >= next_status:
                next_status = now + self.d.status_period_s
                self._link_events()
                s = self.status()
                try:
                    write_status(self.d.status_file, s)
                except OSError as exc:
                    self.last_error = f"cannot write status file: {exc.strerror}"
                self.notifier.notify(f"STATUS={self._status_line(s)}")
            if ping_period and time.monotonic() >= next_ping:
                if self._threads_healthy():
                    self.notifier.notify("WATCHDOG=1")
                    next_ping = time.monotonic() + ping_period
        self._shutdown()
        return rc

    def _status_line(self, s: dict) -> str:
        lat = s["latency_s"]["capture_to_message"]["median"]
        lat_txt = "-" if lat is None else f"{1000 * lat:.0f} ms"
        return (f"{s['health']}: {s['frames']['fps']:.1f} fps, filter {s['filter']['status']}, "
                f"latency {lat_txt}")

    def _check_stall(self, now: float) -> None:
        last = self.last_frame_s or self.run_started_s
        if not self.stalled and now - last > self.d.stall_timeout_s:
            self.stalled = True
            self.event(f"stalled: no frame for {now - last:.2f} s > {self.d.stall_timeout_s} s "
                       f"(daemon.stall_timeout_s): no output until frames return", "warning")
        elif self.stalled and now - last <= self.d.stall_timeout_s:
            self.stalled = False
            self.event("frames again: stall over")

    def _check_overload(self, now: float) -> None:
        """A warning in the event log when vision becomes overloaded
        (:class:`~vispos.daemon.health.DropWindow`), a line when it keeps up again."""
        over = self.drops.overloaded(now, self.overloaded)
        if over == self.overloaded:
            return
        self.overloaded = over
        n, d = self.drops.counts(now)
        w = self.drops.window_s
        if over:
            vis = self.stages["vision"].summary()["median"]
            self.event(f"vision overloaded: {d} of the {n} frames paired in the last {w:g} s "
                       f"dropped (vision median {1000 * (vis or 0):.0f} ms a frame): the cameras "
                       "are faster than this machine's vision, and frames wait for it "
                       "(stages_s.vision_wait); lower the camera rate", "warning")
        else:
            self.event(f"vision keeps up again: no frame dropped in {w:g} s")
        for bridge, name, _ in self.outputs:  # the operator's ground station too
            if hasattr(bridge, "tell"):
                try:
                    bridge.tell("vision", over, "vispos: vision overloaded, lower fps" if over
                                else "vispos: vision keeps up again", now)
                except OSError as exc:
                    self.event(f"output {name}: STATUSTEXT failed: {exc}", "warning")

    def _install_signals(self) -> None:
        def stop(signum, frame):
            self.stop_event.set()

        def hup(signum, frame):
            self._reopen = True

        signal.signal(signal.SIGTERM, stop)
        signal.signal(signal.SIGINT, stop)
        signal.signal(signal.SIGHUP, hup)

    def _reopen_logs(self) -> None:
        self.notifier.notify("RELOADING=1")
        self.fix_log.reopen()
        self.nav_log.reopen()
        for h in self._log_handlers:
            if hasattr(h, "reopen"):
                h.reopen()
        self.event("SIGHUP: logs reopened")
        self.notifier.notify("READY=1")

    def _shutdown(self) -> None:
        t_stop = time.monotonic()
        self.notifier.notify("STOPPING=1")
        self.stop_event.set()
        with self.cond:
            self.cond.notify_all()
        deadline = t_stop + STOP_BUDGET_S
        for t in [*self.cameras.values(), *self._workers]:
            t.join(max(0.0, deadline - time.monotonic()))
        if self.recorder is not None:
            self.recorder.stop()
            self.recorder.join(max(0.05, deadline - time.monotonic()))
        for problem in self.viewers.stop(max(deadline, time.monotonic() + 0.5)):
            self.event(problem, "warning")
        for c in self.cameras.values():
            if not c.is_alive():
                c.source.close()
        for p in self.vision_pipelines:
            p.close()  # the ROI trackers' background search threads
        for bridge, _, _ in self.outputs:
            try:
                bridge.transport.close()
            except (OSError, AttributeError):
                pass
        s = self.status("stopped")
        try:
            write_status(self.d.status_file, s)
        except OSError:
            pass
        self.event(f"stopped in {time.monotonic() - t_stop:.2f} s: "
                   f"{sum(self.frame_counts.values())} frames, {self.estimates} estimates, "
                   f"{sum(self.sent.values())} messages sent")
        self.fix_log.close()
        self.nav_log.close()
        for h in self._log_handlers:
            h.flush()
            h.close()
        self.notifier.close()
