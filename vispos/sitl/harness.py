"""The closed loop: the autopilot's true pose -> rendered stereo pair -> pipeline ->
VISION_POSITION_ESTIMATE back to the autopilot, paced on the autopilot's clock.

Each camera frame (``mission.fps`` per second of autopilot time):

1. :class:`~vispos.sitl.link.AutopilotLink` has read the latest truth (SIMSTATE by default,
   stamped on the autopilot's clock) and converted it to the dock frame via the datum;
2. :class:`~vispos.sitl.scene.PoseCamera` renders the stereo pair from that pose plus the
   scenario's waves, captured at the truth's time;
3. the :class:`~vispos.pipeline.Pipeline` runs it (fusing the autopilot's ATTITUDE, waves
   added, when ``use_autopilot_attitude``) and its MavlinkBridge sends the estimate. The
   capture clock *is* the autopilot's clock, so ``usec`` is the autopilot's boot time of
   the capture and no TIMESYNC mapping is needed (the bridge's ``timesync`` is off);
4. :class:`~vispos.sitl.progress.MissionProgress` moves through the legs and the
   link sends the GUIDED targets.

Pacing: a frame is due every 1/fps s of autopilot time; it is rendered when a truth
sample at or after that time has arrived. When rendering and the pipeline take longer
than the period (SITL at ``--speedup 1`` waits for nobody), the due time moves on to the
next period after the truth's time and the frames in between are counted as
``frames_skipped``: the frame rate is what the renderer can keep up with, never a
frame from a stale pose.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vispos.bridges.mavlink import MavlinkBridge
from vispos.config import Config, config_with_overrides
from vispos.errors import VisposError
from vispos.io.logs import JsonlWriter
from vispos.pipeline import Pipeline
from vispos.simulator.scenario import Scenario, load_scenario
from vispos.sitl.link import AutopilotLink, TruthSample
from vispos.sitl.mission import Leg, Mission
from vispos.sitl.progress import MissionProgress
from vispos.sitl.results import CSV_COLUMNS, finite_or_none, flat_row, summarise
from vispos.sitl.scene import PoseCamera

OK_BEFORE_ARM_S = 2.0  # our status ok this long (autopilot s) before GUIDED + arm are asked
ARM_RETRY_S = 2.0  # autopilot seconds between GUIDED/arm requests
ARM_TIMEOUT_S = 60.0  # autopilot seconds from the first request to giving up
TRUTH_STALL_S = 5.0  # wall seconds without a new truth sample: the autopilot stopped


def not_ready_to_arm(ekf) -> str | None:
    """Why the autopilot should not be armed yet (None: ready): its EKF must report a
    horizontal position (EKF_STATUS_REPORT flags 8 and 16) first. With ARMING_CHECK 0 (SITL)
    Rover arms at once; armed before EKF3 used our data, it failed safe to HOLD (FS_EKF_ACTION)
    and stayed there while the harness believed it in GUIDED."""
    if ekf is None:
        return "no EKF_STATUS_REPORT yet"
    if not ekf.horiz_pos_ok:
        return f"the EKF has no horizontal position yet (flags 0x{ekf.flags:x})"
    return None


class HarnessError(VisposError):
    """The closed loop cannot go on (no autopilot, no truth, arming refused); the message
    says what to check."""


def with_mission_markers(cfg: Config, mission: Mission) -> Config:
    """``cfg`` with the mission's marker map (``markers``) in place of its own, if it has one."""
    if mission.markers is None:
        return cfg
    return config_with_overrides(cfg, {"markers": [m.model_dump() for m in mission.markers]},
                                 source=f"{mission.source}: markers")


def mission_scenario(mission: Mission) -> Scenario:
    """The mission's scenario: a built-in name, or a path relative to the mission file."""
    s = mission.scenario
    if ("/" in s or s.endswith((".yaml", ".yml"))) and mission.base_dir is not None \
            and not Path(s).expanduser().is_absolute():
        return load_scenario(mission.base_dir / s)
    return load_scenario(s)


class ClosedLoop:
    """One closed-loop run over ``transport`` (the autopilot's MAVLink link); writes
    ``closed_loop.jsonl``, ``closed_loop.csv``, ``summary.json`` and the pipeline's
    ``fixes.jsonl`` / ``filtered.jsonl`` to ``out_dir``.

    ``cfg``: the rig config the pipeline runs with (default: the scenario's); the scene is
    rendered with the scenario's; the mission's ``markers`` replace both maps. ``max_s``:
    stop after this many autopilot seconds from the first frame (None: when the mission and
    its tail end, or the harness refuses, ``mission.refuse``).
    ``wall_clock``: monotonic seconds, only for time-outs and cost measurements.
    """

    def __init__(self, mission: Mission, transport, out_dir: Path, cfg: Config | None = None,
                 max_s: float | None = None,
                 wall_clock: Callable[[], float] = time.monotonic,
                 log: Callable[[str], None] | None = None) -> None:
        self.mission = mission
        scenario = mission_scenario(mission)
        world = with_mission_markers(scenario.load_rig_config(), mission)
        self.cfg = world if cfg is None else with_mission_markers(cfg, mission)
        self.camera = PoseCamera(scenario, mission.waves, mission.render, world)
        m = self.cfg.outputs.mavlink
        self.link = AutopilotLink(transport, self.cfg.datum, mission.link, m.target_system)
        self.bridge = MavlinkBridge(self.link.bridge_transport, self.cfg.datum.lat_deg,
                                    self.cfg.datum.lon_deg, self.cfg.datum.alt_m,
                                    system_id=m.system_id, component_id=m.component_id,
                                    target_system=m.target_system, profile=m.profile,
                                    rate_hz=m.rate_hz, timesync=False)
        self.out_dir = Path(out_dir)
        self.out_dir.mkdir(parents=True, exist_ok=True)
        att = self._attitude if mission.use_autopilot_attitude else None
        self.pipeline = Pipeline(self.cfg, self.out_dir, mavlink=self.bridge, attitude_source=att)
        self.progress = MissionProgress(mission)
        self.max_s = max_s
        self.clock = wall_clock
        self.log = log or (lambda s: None)
        self.rows: list[dict] = []
        self.events: list[str] = []
        self.frames_skipped = 0
        self._rows_out = JsonlWriter(self.out_dir / "closed_loop.jsonl")
        self._next_t: float | None = None
        self._first_t: float | None = None
        self._last_truth_t: float | None = None
        self._ok_since: float | None = None
        self._last_sent_t: float | None = None  # capture time of the last estimate sent
        self.refused: str | None = None
        self.interrupted = False
        self._arm_first: float | None = None
        self._arm_last: float | None = None
        self._target_sent: float | None = None
        self._done = False

    # -- inputs -----------------------------------------------------------------------
    def _attitude(self, up_to_s: float):
        return [self.camera.with_waves(a) for a in self.link.attitude_samples(up_to_s)]

    def _event(self, t_s: float | None, text: str) -> None:
        line = f"t={t_s:.2f} s: {text}" if t_s is not None else text
        self.events.append(line)
        self.log(line)

    # -- the loop -----------------------------------------------------------------------
    def run(self) -> dict:
        """Run until the mission ends (or ``max_s``, or a refusal); returns the summary.
        An interrupt (Ctrl-C; the command turns SIGTERM into one) ends the run with its
        summary written and ``interrupted`` in it."""
        try:
            self._loop()
        except KeyboardInterrupt:
            self.interrupted = True
            self._event(self.link.t_s, "interrupted: the run ends here")
        finally:
            summary = self._finish()
        return summary

    def _loop(self) -> None:
        period = 1.0 / self.mission.fps
        link = self.link
        wall0 = self.clock()
        next_hb = 0.0
        last_new_truth_wall = wall0
        while not self._done:
            link.pump(0.005)
            w = self.clock()
            link.request_streams(w)
            if w >= next_hb:
                link.heartbeat()
                next_hb = w + 1.0
            tr = link.truth
            if tr is None:
                if w - wall0 > self.mission.link.start_timeout_s:
                    raise HarnessError(self._no_truth_message())
                if link.t_s is not None:
                    self.bridge.tick(link.t_s)  # heartbeat and origin before the first frame
                continue
            if self._last_truth_t is not None and tr.t_s <= self._last_truth_t:
                if w - last_new_truth_wall > TRUTH_STALL_S:
                    raise HarnessError(f"no new {tr.source} truth for {TRUTH_STALL_S:g} s "
                                       f"(wall): the autopilot stopped or the link dropped")
                continue
            last_new_truth_wall = w
            if self._next_t is None:
                self._next_t = self._first_t = tr.t_s
            if tr.t_s < self._next_t:
                self._last_truth_t = tr.t_s
                continue
            self._last_truth_t = tr.t_s
            # the frame is captured on the grid t_first + k / fps: the latest grid time the
            # truth has passed, the truth interpolated to it from the sample before (a
            # camera's counter and its times agree; frames the loop was too slow for are gaps)
            # (from the samples kept: under load several arrive in one pump, and the one
            # before the latest may already be past t_k)
            k = int((tr.t_s - self._first_t) * self.mission.fps + 1e-6)
            t_k = self._first_t + k * period
            at = link.truth_at(t_k)
            if at is not None:
                tr = at
            elif tr.t_s - t_k > 1e-6:  # no sample before t_k: the truth itself, its own time
                k = round((tr.t_s - self._first_t) * self.mission.fps)
            # the frames between the one due and this one were not rendered
            self.frames_skipped += max(0, k - round((self._next_t - self._first_t) * self.mission.fps))
            self._step(tr, k)
            self._next_t = self._first_t + (k + 1) * period
            self._mission_step(link.t_s if link.t_s is not None else tr.t_s)
            if self.max_s is not None and tr.t_s - self._first_t >= self.max_s:
                self._event(tr.t_s, f"stopped after --max-s {self.max_s:g} s")
                self._done = True

    def _step(self, tr: TruthSample, k: int) -> None:
        # k: the frame counter of a camera triggered every period since the first frame; a
        # skipped frame is an index gap, as a dropped frame is (the pipeline's frame clock
        # learns the period from index and time; numbering the frames 0, 1, 2 across gaps
        # made it learn SITL's first 1 Hz truth as the period and re-stamp every frame)
        if self.rows and k <= self.rows[-1]["index"]:
            k = self.rows[-1]["index"] + 1
        w0 = self.clock()
        try:
            frame, pose = self.camera.frame(tr, k)
        except ValueError as exc:  # a camera at the wall or under water: the boat hit the quay
            self._event(tr.t_s, f"cannot render: {exc}; the run ends")
            self._done = True
            return
        w1 = self.clock()
        sent_before = self.bridge.sent
        est = self.pipeline.step(frame)
        w2 = self.clock()
        self.link.pump(0.0)  # the autopilot's time now: how late the estimate went out
        sent = self.bridge.sent > sent_before
        leg = self.progress.leg
        ap, ekf = self.link.position, self.link.ekf
        row = {
            "t_s": tr.t_s, "index": k,
            "leg": None if leg is None else leg.name,
            "phase": None if leg is None else leg.phase,
            "holding": self.progress.holding,
            "target_n_m": None if leg is None else leg.north_m,
            "target_e_m": None if leg is None else leg.east_m,
            "truth_n_m": float(pose.p_ned_m[0]), "truth_e_m": float(pose.p_ned_m[1]),
            "truth_d_m": float(pose.p_ned_m[2]), "truth_yaw_rad": float(pose.rpy_rad[2]),
            "est_status": None if est is None else est.status,
            "est_n_m": None if est is None else float(est.p_ned_m[0]),
            "est_e_m": None if est is None else float(est.p_ned_m[1]),
            "est_sigma_n_m": None if est is None else float(np.sqrt(est.cov_ned_m2[0, 0])),
            "est_sigma_e_m": None if est is None else float(np.sqrt(est.cov_ned_m2[1, 1])),
            "est_sent": sent,
            # why the bridge held it back (e.g. "prediction, no fix fused": every fix refused)
            "est_withheld": None if sent or est is None else self.bridge.last_suppressed_reason,
            "ap_n_m": None if ap is None else float(ap.p_ned_m[0]),
            "ap_e_m": None if ap is None else float(ap.p_ned_m[1]),
            "ap_yaw_rad": None if self.link.attitude is None else float(self.link.attitude.yaw_rad),
            "ekf_flags": None if ekf is None else ekf.flags,
            "ekf_pos_ratio": None if ekf is None else finite_or_none(ekf.pos_horiz_ratio),
            "ekf_vel_ratio": None if ekf is None else finite_or_none(ekf.velocity_ratio),
            "ekf_yaw_ratio": None if ekf is None else finite_or_none(ekf.compass_ratio),
            "render_ms": round(1000 * (w1 - w0), 2), "vision_ms": round(1000 * (w2 - w1), 2),
            "lag_s": (round(self.link.t_s - tr.t_s, 4)
                      if sent and self.link.t_s is not None else None),
        }
        self.rows.append(row)
        self._rows_out.write(row)
        if sent:
            self._last_sent_t = tr.t_s
        if est is not None and est.status == "ok":
            self._ok_since = tr.t_s if self._ok_since is None else self._ok_since
        else:  # no estimate at all counts as not ok
            self._ok_since = None

    # -- the mission ----------------------------------------------------------------------
    def _mission_step(self, t_s: float) -> None:
        link, prog, refuse = self.link, self.progress, self.mission.refuse
        if prog.index is None:
            if self._first_t is not None and t_s - self._first_t > refuse.wait_ok_s:
                self._refuse(t_s, f"our status was not ok for {OK_BEFORE_ARM_S:g} s within "
                                  f"{refuse.wait_ok_s:g} s of the first frame: not armed, no "
                                  f"target sent", hold=False)
                return
            self._arm_step(t_s)
            return
        if prog.finished_s is not None:
            if t_s - prog.finished_s >= self.mission.tail_s:
                self._done = True
            return
        if self.mission.link.arm and link.custom_mode is not None and not link.guided:
            # the autopilot left GUIDED on its own (a failsafe, a pilot): our targets are
            # ignored from here on, and the run would score a mission nobody flies
            texts = "; ".join(x.text for x in link.texts[-3:]) or "none"
            self._refuse(t_s, f"the autopilot left GUIDED (mode {link.custom_mode}) on leg "
                              f"{prog.leg.name}; its last STATUSTEXTs: {texts}", hold=False)
            return
        frame = self.rows[-1] if self.rows else None
        if refuse.silent_s is not None and frame is not None and self._last_sent_t is not None \
                and frame["t_s"] - self._last_sent_t >= refuse.silent_s - 1e-6:
            why = frame["est_withheld"] or f"status {frame['est_status']}"
            self._refuse(t_s, f"no estimate sent for {frame['t_s'] - self._last_sent_t:.1f} s "
                              f"(>= {refuse.silent_s:g} s; {why}) on leg {prog.leg.name}: "
                              f"HOLD (mode {refuse.hold_mode}), the run ends", hold=True)
            return
        ap = link.position
        change = prog.update(t_s, *(ap.p_ned_m[:2] if ap is not None else (None, None)))
        if change is not None:
            self._event(t_s, change.why + ("" if change.leg is None else f"; next: {change.leg.name}"))
            if change.leg is not None:
                self._start_leg(t_s, change.leg)
            return
        leg = prog.leg
        # once a hold is reached the autopilot keeps station on its own (Rover: LOITER inside
        # GUIDED, forward or astern); a target resent then restarts its waypoint controller,
        # which cannot go astern: in SITL the boat crept past the berth towards the wall
        if leg is not None and not (prog.holding and leg.hold_s > 0) \
                and t_s - self._target_sent >= self.mission.link.target_period_s:
            link.send_target(leg.north_m, leg.east_m)
            self._target_sent = t_s

    def _arm_step(self, t_s: float) -> None:
        link = self.link
        if self._ok_since is None or t_s - self._ok_since < OK_BEFORE_ARM_S:
            return
        if self.mission.link.arm and not_ready_to_arm(link.ekf) is not None:
            return
        if not self.mission.link.arm or (link.armed and link.guided):
            tr = link.truth
            change = self.progress.start(t_s, None if tr is None else tuple(tr.p_ned_m[:2]))
            self._event(t_s, change.why + f": {change.leg.name}")
            self._start_leg(t_s, change.leg)
            return
        if self._arm_first is None:
            self._arm_first = t_s
        elif t_s - self._arm_first > ARM_TIMEOUT_S:
            texts = "; ".join(x.text for x in link.texts[-5:]) or "none"
            raise HarnessError(f"the autopilot did not arm in GUIDED within {ARM_TIMEOUT_S:g} s "
                               f"(armed {link.armed}, mode {link.custom_mode}); its last "
                               f"STATUSTEXTs: {texts}")
        if self._arm_last is None or t_s - self._arm_last >= ARM_RETRY_S:
            if not link.guided:
                link.set_guided()
            if not link.armed:
                link.arm()
            self._arm_last = t_s

    def _refuse(self, t_s: float, why: str, hold: bool) -> None:
        """Stop the run honestly: the autopilot held (``hold``) rather than driven on a track
        we do not believe; the summary's ``refused`` says why."""
        if hold:
            self.link.set_mode(self.mission.refuse.hold_mode)
        self.refused = why
        self._event(t_s, f"refused: {why}")
        self._done = True

    def _start_leg(self, t_s: float, leg: Leg) -> None:
        # (ArduPilot Rover applies DO_CHANGE_SPEED to its current GUIDED submode; the docking
        # SITL run had it before the target and drove at 0.47 m/s, WP_SPEED 0.5 being the backstop)
        self.link.change_speed(leg.speed_mps)
        self.link.set_reverse(leg.reverse)
        self.link.send_target(leg.north_m, leg.east_m)
        self._target_sent = t_s

    def _no_truth_message(self) -> str:
        s = self.mission.link
        heard = "no HEARTBEAT" if self.link.heartbeats == 0 else \
            f"{self.link.heartbeats} heartbeats but no {s.truth}"
        return (f"no truth from the autopilot within {s.start_timeout_s:g} s ({heard}): check the "
                f"link URL, that SITL runs (SIMSTATE is sent by SITL builds only), or use "
                f"link.truth: local_position")

    # -- results ------------------------------------------------------------------------
    def _finish(self) -> dict:
        self.pipeline.close()
        self._rows_out.close()
        with open(self.out_dir / "closed_loop.csv", "w", newline="", encoding="utf-8") as fh:
            wr = csv.writer(fh)
            wr.writerow(CSV_COLUMNS)
            for r in self.rows:
                wr.writerow(flat_row(r))
        texts = [x.text for x in self.link.texts]
        summary = summarise(self.rows, self.progress.leg_from, texts, self.mission.link.truth,
                            {leg.name: leg.settle_s for leg in self.mission.legs})
        summary.update({
            "mission": self.mission.source, "waves": self.mission.waves,
            "use_autopilot_attitude": self.mission.use_autopilot_attitude,
            "fps": self.mission.fps, "frames_skipped": self.frames_skipped,
            "mission_finished": self.progress.finished_s is not None,
            "refused": self.refused, "interrupted": self.interrupted,
            "leg_timeouts": self.progress.timeouts,
            "leg_from": {k: list(v) for k, v in self.progress.leg_from.items()},
            "events": self.events + self.pipeline.result.events[:200],
            "autopilot_texts": texts[:200],
            "origin_confirmed": self.bridge.origin_confirmed,
        })
        with open(self.out_dir / "summary.json", "w", encoding="utf-8") as fh:
            json.dump(summary, fh, indent=1)
        return summary
