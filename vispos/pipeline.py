"""The whole path for one run: frames -> detections -> fixes -> EKF -> logs and outputs.

A thin shell (STYLE.md principle 3): the stages are pure and live in their
own modules; this class wires them, counts what it skips and writes the logs.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from vispos.config import Config
from vispos.fixes.checks import CheckSettings, FrameClock
from vispos.fixes.maker import FixMaker, FixSettings
from vispos.geometry import Rig
from vispos.io.logs import (
    JsonlWriter,
    attitude_to_dict,
    estimate_to_dict,
    fix_to_dict,
    frame_to_dict,
    gate_to_dict,
)
from vispos.records import AttitudeSample, Fix, GateRecord, NavEstimate, StereoFrame
from vispos.vision.tracking import marker_detector, marker_finder


@dataclass
class RunResult:
    """Everything a run produced, in memory (for metrics and tests)."""

    fixes: list[Fix] = field(default_factory=list)
    gates: list[GateRecord] = field(default_factory=list)
    estimates: list[NavEstimate] = field(default_factory=list)
    frames: int = 0
    bad_frames: int = 0
    bad_frame_reasons: dict[str, int] = field(default_factory=dict)
    # per output name ("mavlink", "nmea"): estimates sent / withheld
    sent_by_output: dict[str, int] = field(default_factory=dict)
    withheld_by_output: dict[str, int] = field(default_factory=dict)
    events: list[str] = field(default_factory=list)
    restamped: int = 0  # frames whose clock jump was repaired from the frame counter

    @property
    def mavlink_sent(self) -> int:
        return self.sent_by_output.get("mavlink", 0)

    @property
    def mavlink_suppressed(self) -> int:
        return self.withheld_by_output.get("mavlink", 0)


class Pipeline:
    """Runs frames through the vision pipeline and the filter.

    ``out_dir``: where ``fixes.jsonl`` and ``filtered.jsonl`` go (None: no logs).
    ``outputs``: bridges (MavlinkBridge, NmeaBridge, ...), each with
    ``tick(now_s)``, called every frame, and ``send_estimate(est) -> bool``,
    called for every estimate; results are counted under the output's
    ``name`` attribute (default: its class name). ``mavlink`` is one more
    output, counted as ``"mavlink"``.
    ``attitude_source(up_to_s)``: called each frame for live autopilot attitude
    (e.g. ``MavlinkBridge.attitude_samples``), fused before the frame's fixes.
    ``fuse=False``: vision only (``vispos process``): no filter, no
    ``filtered.jsonl``; ``fixes.jsonl`` is byte-identical to a fused run's.
    ``recorders``: views for people (vispos.io.mcap_out.FoxgloveRecorder: an MCAP file
    and/or the live view; vispos.io.rosbag_out.Ros2BagRecorder), each with ``record(t_s, fixes, gates, est,
    frame=, index=)`` called once per processed frame and ``close()``, called by
    :meth:`close`.
    """

    def __init__(self, cfg: Config, out_dir: Path | None = None, mavlink=None,
                 outputs: Iterable = (),
                 attitude_source: Callable[[float], Iterable[AttitudeSample]] | None = None,
                 fuse: bool = True, recorders: Iterable = (), realtime: bool = False):
        # the filter's import is slow (scipy.linalg): keep it off the CLI's start-up path
        from vispos.filters.ekf import NavFilter

        self.cfg = cfg
        self.rig = Rig.from_config(cfg)
        self.detector = marker_detector(cfg, self.rig)
        # the detector itself, or ROI tracking around it (config `tracking`; ``realtime``, the
        # daemon: its background search in a thread by default, tracking.background_search)
        self.finder = marker_finder(self.detector, self.rig, cfg, realtime)
        # vision() starts the ROI tracker's background searches due in a frame's images once
        # its fixes are made; the daemon sets False and starts them once the frame's estimate
        # is out (vispos.daemon.runner Daemon._start_background)
        self.start_background_after_vision = True
        self.fixmaker = FixMaker(self.rig, FixSettings.from_config(cfg),
                                 CheckSettings.from_config(cfg))
        self.filter = NavFilter({i: m.center_ned_m for i, m in self.rig.markers.items()},
                                cfg.filter) if fuse else None
        self.mavlink = mavlink
        self.attitude_source = attitude_source
        self.outputs = [(o, "mavlink" if o is mavlink else getattr(o, "name", type(o).__name__))
                        for o in (mavlink, *outputs) if o is not None]
        self.out_dir = out_dir
        self.recorders = list(recorders)
        self._fix_log = self._nav_log = None
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            self._fix_log = JsonlWriter(out_dir / "fixes.jsonl")
            if fuse:
                self._nav_log = JsonlWriter(out_dir / "filtered.jsonl")
        self.result = RunResult()
        self._last_status: str | None = None
        self._skewed = False  # in a run of skewed pairs (one event per run, not per frame)
        self._sigma_learned: set[str] = set()  # cameras whose learned corner sigma was logged
        self._recent_t: deque[float] = deque(maxlen=64)  # capture times of recent frames
        self._admit_lock = threading.Lock()
        self._clock = FrameClock(cfg.checks.stamp_tolerance_periods if cfg.checks.enabled else 0.0)

    def run(self, frames: Iterable[StereoFrame], attitude: list[AttitudeSample] | None = None,
            progress: Callable[[int], None] | None = None) -> RunResult:
        att = list(attitude or [])
        k = 0
        try:
            for frame in frames:
                t = frame.t_s
                # a late autopilot (filter.attitude_delay_s) describes earlier instants: its
                # samples up to the frame time plus the delay go first (nothing is rewound)
                delay = self.filter.attitude_delay_s if self.filter is not None else 0.0
                # autopilot samples up to this frame's capture time go first
                # (a broken row has a NaN time: it consumes none)
                while k < len(att) and att[k].t_s - delay <= t:
                    self._attitude(att[k])
                    k += 1
                self.step(frame)
                if progress is not None:
                    progress(1)
        finally:
            self.close()
        return self.result

    def _attitude(self, a: AttitudeSample) -> None:
        if self._fix_log is not None:
            self._fix_log.write(attitude_to_dict(a))
        if self.filter is not None:
            self.filter.process_attitude(a)

    def step(self, frame: StereoFrame) -> NavEstimate | None:
        """Process one frame; returns the estimate written for it (or None)."""
        admitted = self.admit(frame)
        if admitted is None:
            return None
        return self.fuse(admitted, self.vision(admitted))

    def admit(self, frame: StereoFrame) -> StereoFrame | None:
        """Frame-level checks, in capture order: the frame to process (re-stamped from the
        frame counter after a clock glitch), or None for a bad frame (counted, with an
        event): a read error, no image, a wrong image size or type, a non-finite or
        duplicated timestamp. Thread-safe (a daemon calls it from its vision threads)."""
        r = self.result
        with self._admit_lock:
            r.frames += 1
            error = frame.error or self._frame_problem(frame)
            if error is None:
                jump = self._clock.check(frame.index, frame.t_left_s)
                t_fix = self._clock.expected_s(frame.index) if jump is not None else None
                if jump is not None and self.cfg.checks.stamp_repair and t_fix is not None:
                    # a clock glitch: the frame counter says when it was captured
                    dt = t_fix - frame.t_left_s
                    frame = replace(frame, t_left_s=t_fix,
                                    t_right_s=None if frame.t_right_s is None else frame.t_right_s + dt)
                    r.restamped += 1
                    r.events.append(f"frame {frame.index}: {jump}: re-stamped {t_fix:.3f} s "
                                    f"from the frame counter")
                elif jump is not None:
                    error = jump
            if error is None and frame.t_left_s in self._recent_t:
                # the same capture twice (a driver or recorder duplicating a frame): fusing
                # it again would count the same measurement twice
                error = f"duplicate timestamp: t {frame.t_left_s:.6f} s already processed"
            if error is not None:
                r.bad_frames += 1
                reason = error.split(":")[0]
                r.bad_frame_reasons[reason] = r.bad_frame_reasons.get(reason, 0) + 1
                r.events.append(f"frame {frame.index} skipped: {error}")
                return None
            self._recent_t.append(frame.t_left_s)
        return frame

    def vision(self, frame: StereoFrame) -> list[Fix]:
        """Detection and fixes of one admitted frame (no filter state: a daemon runs it in
        threads of its own). A frame with only a right image (left camera down) gives
        mono_right fixes. Then the ROI tracker's background searches due in these images
        start (vispos.vision.tracking ``RoiTracker.start_background``), unless
        ``start_background_after_vision`` leaves that to the caller."""
        r = self.result
        # a finder with start_detect detects the images side by side (the daemon's camera
        # processes, vispos/daemon/camera_process.py); otherwise left, then right, in line
        start = getattr(self.finder, "start_detect", None)

        def begin(image, t_s: float, camera: str):
            if start is not None:
                return start(image, t_s, camera)
            return lambda: self.finder.detect(image, t_s, camera)

        t_right = None
        right = left = None  # each image's observations, when called
        if frame.right is not None and self.rig.right is not None and frame.t_right_s is not None:
            t_right = frame.t_right_s
            right = begin(frame.right, t_right, "right")
        if frame.left is not None:
            left = begin(frame.left, frame.t_left_s, "left")
        try:
            obs_l = [] if left is None else left()
        finally:
            # the right image's answer is taken even where the left one failed: a camera
            # process's next frame must not wait behind it (vispos/daemon/camera_process.py)
            obs_r = [] if right is None else right()
        fixes = self.fixmaker.frame_fixes(obs_l, obs_r, frame.t_left_s, t_right, frame.index)
        self._forget_wrong_copies(fixes)
        if self.start_background_after_vision and getattr(self.finder, "background_due", False):
            self.finder.start_background()  # the ROI tracker's searches due in these images
        unpaired = next((f.extra["unpaired"] for f in fixes if "unpaired" in f.extra), None)
        if unpaired is not None and not self._skewed:
            r.events.append(f"frame {frame.index}: {unpaired} (mono fixes only)")
        self._skewed = unpaired is not None
        for cam in ("left", "right"):
            if cam in self._sigma_learned:
                continue
            learned = self.fixmaker.residual_sigma_px(cam)
            if learned is not None:
                self._sigma_learned.add(cam)
                r.events.append(f"frame {frame.index}: {cam} camera's corner sigma learned from its "
                                f"mono residuals: {learned:.3f} px (aruco.residual_sigma_scale)")
        return fixes

    def _forget_wrong_copies(self, fixes: list[Fix]) -> None:
        """A marker whose fix failed the size or map check was a copy of its id (a decoy
        printed at another size, a phantom elsewhere): the ROI tracker stops following it
        in that camera (:meth:`vispos.vision.tracking.RoiTracker.forget`)."""
        forget = getattr(self.finder, "forget", None)
        if forget is None:
            return
        for f in fixes:
            why = f.extra.get("check_failed") or ""
            if f.method == "multi" or not why.startswith(("size", "map")):
                continue
            cams = ("left", "right") if f.method == "stereo" else (f.method.removeprefix("mono_"),)
            for cam in cams:
                forget(cam, int(f.marker_id))

    def fuse(self, frame: StereoFrame, fixes: list[Fix]) -> NavEstimate | None:
        """Filter, logs and outputs for the fixes :meth:`vision` made of ``frame``."""
        r = self.result
        if self.attitude_source is not None:
            for a in self.attitude_source(frame.t_s):
                self._attitude(a)
        gates, est = [], None
        if self.filter is not None:
            gates, est = self.filter.process_frame(frame.t_s, fixes)
            r.events.extend(self.filter.events)
            self.filter.events.clear()
        r.fixes.extend(fixes)
        r.gates.extend(gates)
        if self._fix_log is not None:
            for f in fixes:
                self._fix_log.write(fix_to_dict(f))
            # the filter's input: one frame time, with or without fixes (replay needs it)
            self._fix_log.write(frame_to_dict(frame.t_s, frame.index, len(fixes)))
        if self._nav_log is not None:
            for g in gates:
                self._nav_log.write(gate_to_dict(g))
            if est is not None:
                self._nav_log.write(estimate_to_dict(est))
        for rec in self.recorders:
            rec.record(frame.t_s, fixes, gates, est, frame=frame, index=frame.index)
        if est is not None:
            r.estimates.append(est)
            if est.status != self._last_status:
                r.events.append(f"t={est.t_s:.2f} s: status {est.status} "
                                f"(reset_counter {est.reset_counter})")
                self._last_status = est.status
        for output, name in self.outputs:
            output.tick(frame.t_s)
            if est is not None:
                counts = r.sent_by_output if output.send_estimate(est) else r.withheld_by_output
                counts[name] = counts.get(name, 0) + 1
        return est

    def _frame_problem(self, frame: StereoFrame) -> str | None:
        """Why a frame's images cannot be used (wrong size, type or layout), or None."""
        if not np.isfinite(frame.t_left_s):
            return "bad timestamp: non-finite left capture time"
        if frame.left is None and frame.right is None:
            return "no image"
        for name, img, cam in (("left", frame.left, self.rig.left), ("right", frame.right, self.rig.right)):
            if img is None:
                continue
            if cam is None:
                continue
            if not isinstance(img, np.ndarray) or img.dtype != np.uint8 or img.ndim != 2:
                what = (f"{img.dtype} {img.ndim}-D" if isinstance(img, np.ndarray) else type(img).__name__)
                return f"bad image type: {name} is {what}, expected 8-bit grayscale (H x W uint8)"
            w, h = cam.size_px
            if img.shape != (h, w):
                return (f"bad image size: {name} is {img.shape[1]}x{img.shape[0]}, "
                        f"calibrated {w}x{h}")
        if frame.t_right_s is not None and not np.isfinite(frame.t_right_s):
            return "bad timestamp: non-finite right capture time"
        return None

    def close(self) -> None:
        close = getattr(self.finder, "close", None)
        if close is not None:
            close()  # the ROI tracker's background search thread, if any
        for log in (self._fix_log, self._nav_log):
            if log is not None:
                log.close()
        self._fix_log = self._nav_log = None
        for rec in self.recorders:
            rec.close()
        self.recorders = []
