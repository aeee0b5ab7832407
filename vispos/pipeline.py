"""The whole path for one run: frames -> detections -> fixes -> EKF -> logs and outputs.

A thin shell (STYLE.md principle 3): the stages are pure and live in their
own modules; this class wires them, counts what it skips and writes the logs.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from vispos.config import Config
from vispos.detection import MarkerDetector
from vispos.fixes import FixMaker, FixSettings
from vispos.geometry import Rig
from vispos.logs import JsonlWriter, attitude_to_dict, estimate_to_dict, fix_to_dict, gate_to_dict
from vispos.records import AttitudeSample, Fix, GateRecord, NavEstimate, StereoFrame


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
    """

    def __init__(self, cfg: Config, out_dir: Path | None = None, mavlink=None,
                 outputs: Iterable = ()):
        # filterpy's import is slow (scipy.stats): keep it off the CLI's start-up path
        from vispos.filters.ekf import NavFilter

        self.cfg = cfg
        self.rig = Rig.from_config(cfg)
        self.detector = MarkerDetector(cfg.aruco.dictionary, self.rig.markers.keys(),
                                       cfg.aruco.corner_refinement, cfg.aruco.min_marker_px,
                                       intrinsics={c.name: (c.K, c.D) for c in self.rig.cameras})
        self.fixmaker = FixMaker(self.rig, FixSettings(
            corner_sigma_px=cfg.aruco.corner_sigma_px, max_reproj_px=cfg.aruco.max_reproj_px,
            corner_noise=cfg.aruco.corner_noise, edge_noise_scale=cfg.aruco.edge_noise_scale,
            corner_sigma_min_px=cfg.aruco.corner_sigma_min_px,
            max_skew_s=cfg.stereo.max_skew_s if cfg.stereo else 0.0))
        self.filter = NavFilter({i: m.center_ned_m for i, m in self.rig.markers.items()}, cfg.filter)
        self.mavlink = mavlink
        self.outputs = [(o, "mavlink" if o is mavlink else getattr(o, "name", type(o).__name__))
                        for o in (mavlink, *outputs) if o is not None]
        self.out_dir = out_dir
        self._fix_log = self._nav_log = None
        if out_dir is not None:
            out_dir.mkdir(parents=True, exist_ok=True)
            self._fix_log = JsonlWriter(out_dir / "fixes.jsonl")
            self._nav_log = JsonlWriter(out_dir / "filtered.jsonl")
        self.result = RunResult()
        self._last_status: str | None = None

    def run(self, frames: Iterable[StereoFrame], attitude: list[AttitudeSample] | None = None,
            progress: Callable[[int], None] | None = None) -> RunResult:
        att = list(attitude or [])
        k = 0
        try:
            for frame in frames:
                t = frame.t_s
                # autopilot samples up to this frame's capture time go first
                # (a broken row has a NaN time: it consumes none)
                while k < len(att) and att[k].t_s <= t:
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
        self.filter.process_attitude(a)

    def step(self, frame: StereoFrame) -> NavEstimate | None:
        """Process one frame; returns the estimate written for it (or None)."""
        fixes = self.vision(frame)
        return None if fixes is None else self.fuse(frame, fixes)

    def vision(self, frame: StereoFrame) -> list[Fix] | None:
        """Detection and fixes of one frame (no filter state: a daemon runs it in
        threads of its own); None for a bad frame (counted). A frame with only a
        right image (left camera down) gives mono_right fixes."""
        r = self.result
        r.frames += 1
        if frame.error is not None or (frame.left is None and frame.right is None):
            r.bad_frames += 1
            reason = (frame.error or "no left image").split(":")[0]
            r.bad_frame_reasons[reason] = r.bad_frame_reasons.get(reason, 0) + 1
            r.events.append(f"frame {frame.index} skipped: {frame.error or 'no left image'}")
            return None
        obs_l = [] if frame.left is None else self.detector.detect(frame.left, frame.t_left_s,
                                                                   "left")
        obs_r = []
        t_right = None
        if frame.right is not None and self.rig.right is not None and frame.t_right_s is not None:
            t_right = frame.t_right_s
            obs_r = self.detector.detect(frame.right, t_right, "right")
        return self.fixmaker.frame_fixes(obs_l, obs_r, frame.t_left_s, t_right, frame.index)

    def fuse(self, frame: StereoFrame, fixes: list[Fix]) -> NavEstimate | None:
        """Filter, logs and outputs for the fixes :meth:`vision` made of ``frame``."""
        r = self.result
        gates, est = self.filter.process_frame(frame.t_s, fixes)
        r.events.extend(self.filter.events)
        self.filter.events.clear()
        r.fixes.extend(fixes)
        r.gates.extend(gates)
        if self._fix_log is not None:
            for f in fixes:
                self._fix_log.write(fix_to_dict(f))
        if self._nav_log is not None:
            for g in gates:
                self._nav_log.write(gate_to_dict(g))
            if est is not None:
                self._nav_log.write(estimate_to_dict(est))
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

    def close(self) -> None:
        for log in (self._fix_log, self._nav_log):
            if log is not None:
                log.close()
        self._fix_log = self._nav_log = None
