"""Scoring the fault scenes (issue 3): what the simulator knows, what the pipeline did.

Used by ``bench/faults.py`` (the fault table) and ``tests/test_faults.py``.

Ground truth for "injected bad" fixes (one rule for every scene, whatever the
mechanism: phantom, decoy, reflection, skewed pair, wrong timestamp, flip):
a raw fix is **bad** when its error against the truth at its own timestamp is
more than :data:`BAD_SIGMA` (5) standard deviations of its own covariance
(Mahalanobis distance, 3-D) *and* more than :data:`BAD_MIN_M` (10 cm):

* per-marker fixes (stereo, mono_left, mono_right): the measured marker
  position in the body frame against the true one (the mapped marker seen
  from the true body pose), with ``cov_body_m2``;
* ``multi`` fixes: the implied body position ``p_ned_m`` against the true
  body position, with ``cov_ned_m2``.

A fix that is far off but says so in its covariance is not bad (the filter
may fuse it); one that is a few centimetres off is not worth rejecting.

Other figures:

* *rejected* / *passed*: the fix's gate record (matched by time, marker id
  and method, in order) says ``accepted`` false / true; a fix with no gate
  record is *unrecorded* (the invariant "every raw fix updated the filter or
  has a gate record" says this must be 0). *Good rejected* counts good fixes
  kept out for a reason other than :data:`NOT_A_REJECTION` (redundant with a
  fused fix, or before initialisation).
* *availability*: of the delivered frames in which at least one mapped marker
  is in view of a camera (truth pose, fully inside the image, facing the
  camera, at least the detector's minimum size, not behind an occluder), the
  share whose filter output (the one the pipeline produced for that frame)
  has status ``ok``. Frames are captures (frame indices): a frame delivered
  twice counts once, available if either delivery gave an ``ok`` output.
* *filtered* outputs (status ``ok``): horizontal error against truth; those
  more than 50 cm off, and of those the ones outside their own 99.9 % ellipse
  (horizontal NEES > :data:`CHI2_2DOF_999`); mean horizontal NEES.
* *raw NEES*: mean horizontal NEES (level frame, as :mod:`vispos.offline.metrics`) of
  the fixes the filter accepted: the covariances it believed.
* *recovery* after a teleport: from the first delivered frame after the jump
  in which two or more mapped markers are in view of one camera, to the first
  frame with an ``ok`` output and a ``reset_counter`` above the one before
  the jump (seconds of capture time; inf if it never comes).
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vispos.geometry import Rig, ned_from_body_rpy, project_cam
from vispos.offline.metrics import (
    BINS_M,
    CHI2_2DOF_999,
    Truth,
    camera_range_m,
    range_bin,
    score_estimates,
)
from vispos.records import Fix, GateReason, GateRecord, NavEstimate, StereoFrame
from vispos.simulator.scenario import Scenario, load_scenario
from vispos.simulator.timing import FrameSpec, frame_schedule
from vispos.simulator.trajectory import Trajectory

BAD_SIGMA = 5.0
BAD_MIN_M = 0.10
OFF_M = 0.5
# gate reasons that do not reject a fix on its merits (not counted as "good rejected")
NOT_A_REJECTION = (GateReason.REDUNDANT, GateReason.WAITING)

# The fault scenes, in table order; each has a ``<name>_short`` variant for the tests.
FAULT_SCENES = (
    "fault_phantom", "fault_decoy", "fault_reflections", "fault_skew", "fault_skew_unstamped", "fault_stall",
    "fault_timestamps", "fault_occlusion", "fault_glare", "fault_blur", "fault_hard_turn",
    "fault_teleport", "fault_unknown_heading",
)
# scenes exempt from the availability target (the issue: "except the stall itself")
AVAILABILITY_EXEMPT = ("fault_stall",)


def available_scenes() -> list[str]:
    """The fault scenes that exist as built-in scenarios (all of FAULT_SCENES once written)."""
    from vispos.simulator.scenario import builtin_scenarios

    have = set(builtin_scenarios())
    return [n for n in FAULT_SCENES if n in have]


def select_scenes(spec: str | None) -> list[str]:
    """The fault scenes a comma-separated list names ("glare" and "fault_glare" both name
    fault_glare), all of :func:`available_scenes` for None or ""; ValueError naming the
    unknown ones and those there are."""
    names = available_scenes()
    if not spec:
        return names
    wanted = [n if n.startswith("fault_") else f"fault_{n}" for n in spec.split(",") if n.strip()]
    unknown = [n for n in wanted if n not in names]
    if unknown:
        raise ValueError(f"unknown {', '.join(unknown)} (have: {', '.join(names)})")
    return wanted


def with_rig(scenario: Scenario, config: str) -> Scenario:
    """The same scene on another rig (a built-in config name or a path). Scenes that give
    ``trajectory.heading_of: left_camera`` aim that rig's cameras the same way."""
    sc = scenario.model_copy(update={"config": config})
    sc._base_dir = scenario._base_dir
    sc._source = f"{scenario.source} on {config}"
    return sc


def _with_map(scenario: Scenario, markers: list[dict], name: str, source: str,
              directory: str | Path) -> Scenario:
    """The same scene, rig and light with the rig's map replaced by ``markers`` (MarkerConfig
    dicts), its config written into ``directory`` as ``<name>_<rig>.yaml``; ``source`` says
    what changed."""
    import yaml

    data = scenario.load_rig_config().model_dump(mode="json", warnings=False)
    data["markers"] = markers
    path = Path(directory) / f"{name}_{Path(str(scenario.config_path())).stem}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    sc = with_rig(scenario, str(path))
    sc._source = f"{scenario.source}, {source}"
    return sc


def _map_centre(markers) -> np.ndarray:
    """The mean centre (NED, m) of a map's markers."""
    return np.mean([m.center_ned_m for m in markers], axis=0)


def with_lone_marker(scenario: Scenario, size_m: float, directory: str | Path) -> Scenario:
    """The same scene, rig and light with the rig's map replaced by one marker ``size_m`` (m)
    on a side, at the map's mean centre and facing (issue 24's lone far marker: at 15-20 m
    often only a large marker is seen). Its id is the map's first, so the detector's
    dictionary holds it. The derived rig config is written into ``directory``."""
    markers = list(scenario.load_rig_config().markers)
    lone = {"id": markers[0].id, "size_m": float(size_m),
            "center_ned_m": [float(v) for v in _map_centre(markers)],
            "facing_deg": float(markers[0].facing_deg)}
    return _with_map(scenario, [lone], f"lone_{size_m:g}m", f"one {size_m:g} m marker", directory)


def with_added_marker(scenario: Scenario, size_m: float, along_m: float,
                      directory: str | Path) -> Scenario:
    """The same scene, rig and light with one more mapped marker ``size_m`` (m) on a side,
    ``along_m`` (m) along the wall from the map's mean centre (positive: to the right of a
    viewer facing the wall), at the centre's height and facing. Issue 24's dusk scene: the
    rig's close pair of small markers and one large marker 3 m aside, which carries the
    heading at range. Its id is the smallest the map does not use. The derived rig config
    is written into ``directory``."""
    markers = list(scenario.load_rig_config().markers)
    facing = math.radians(markers[0].facing_deg)
    right = np.array([math.sin(facing), -math.cos(facing), 0.0])  # along the wall, NED
    used = {m.id for m in markers}
    added = {"id": next(i for i in range(len(used) + 1) if i not in used), "size_m": float(size_m),
             "center_ned_m": [float(v) for v in _map_centre(markers) + along_m * right],
             "facing_deg": float(markers[0].facing_deg)}
    return _with_map(scenario, [m.model_dump(mode="json") for m in markers] + [added],
                     f"added_{size_m:g}m_{along_m:g}m", f"a {size_m:g} m marker {along_m:g} m aside",
                     directory)


def nearest_marker_range_m(scenario: Scenario, rig: Rig, t_rel_s: float) -> float:
    """Distance (m) from the left camera to the nearest mapped marker's centre at the true pose
    ``t_rel_s`` seconds into the scene (the range the tables bin by)."""
    return camera_range_m(rig, *Trajectory(scenario).pose(scenario.t0_s + t_rel_s))


def starting_at(scenario: Scenario, range_m: float, duration_s: float = 8.0,
                closing: float = 0.2) -> Scenario:
    """The scene's light, waves and rig, but a start ``range_m`` from the nearest marker (left
    camera to its centre, true pose): the vessel approaches straight along its first waypoint's
    heading for ``duration_s``, closing a ``closing`` fraction of the range (0.2: 25 -> 20 m,
    5 -> 4 m; it stays in its range band). For the cost of a start at each range (issue 24:
    time to the first ``ok`` output, and whether that output is honest)."""
    speed_mps = closing * range_m / duration_s
    rig = Rig.from_config(scenario.load_rig_config())
    w0 = scenario.trajectory.waypoints[0]
    yaw = np.radians(w0.yaw_deg)
    ahead = np.array([np.cos(yaw), np.sin(yaw)])
    # the markers' mean position minus the range along the heading, then corrected for the
    # camera's offset and the markers' spread (range is nearly linear in the along-track offset)
    centre = np.mean([m.center_ned_m[:2] for m in rig.markers.values()], axis=0)
    back = range_m
    for _ in range(6):
        start = centre - back * ahead + np.array([0.0, w0.east_m - centre[1]])
        wps = [w0.model_copy(update={"t_s": 0.0, "north_m": float(start[0]), "east_m": float(start[1])}),
               w0.model_copy(update={"t_s": duration_s, "north_m": float(start[0] + speed_mps * duration_s
                                                                         * ahead[0]),
                                     "east_m": float(start[1] + speed_mps * duration_s * ahead[1])})]
        traj = scenario.trajectory.model_copy(update={"waypoints": wps})
        sc = scenario.model_copy(update={"trajectory": traj, "duration_s": duration_s})
        sc._base_dir = scenario._base_dir
        err = nearest_marker_range_m(sc, rig, 0.0) - range_m
        if abs(err) < 0.01:
            break
        back -= err
    sc._source = f"{scenario.source} from {range_m:g} m"
    return sc


# ----------------------------------------------------------------- visibility
def markers_in_view(rig: Rig, scenario: Scenario, p_ned_m: np.ndarray, R_ned_from_body: np.ndarray,
                    t_s: float, camera_index: int, min_px: float) -> set[int]:
    """Mapped marker ids fully in view of one camera at the given true pose and time."""
    cam = rig.cameras[camera_index]
    R_nc = R_ned_from_body @ cam.R_body_from_cam
    c_ned = p_ned_m + R_ned_from_body @ cam.t_body_cam_m
    w, h = cam.size_px
    t_rel = t_s - scenario.t0_s
    occ = [o for o in scenario.faults.occluders if o.active(t_rel)]
    out = set()
    for mid, m in rig.markers.items():
        if np.dot(m.R_ned_from_marker[:, 2], c_ned - m.center_ned_m) <= 0:
            continue
        p_cam = (m.corners_ned_m - c_ned) @ R_nc
        if np.any(p_cam[:, 2] < 0.1):
            continue
        px = project_cam(p_cam, cam.K, cam.D)
        if np.any(px < 0) or np.any(px[:, 0] > w - 1) or np.any(px[:, 1] > h - 1):
            continue
        side = np.linalg.norm(np.roll(px, -1, axis=0) - px, axis=1).min()
        if side < min_px:
            continue
        hidden = False
        for o in occ:  # the ray to the marker centre crosses the occluder's plane north = n_o
            d = m.center_ned_m - c_ned
            if d[0] <= 0:
                continue
            s = (o.center_ned_m[0] - c_ned[0]) / d[0]
            if 0 < s < 1:
                q = c_ned + s * d
                if (abs(q[1] - o.center_ned_m[1]) <= 0.5 * o.width_m
                        and abs(q[2] - o.center_ned_m[2]) <= 0.5 * o.height_m):
                    hidden = True
        if not hidden:
            out.add(mid)
    return out


@dataclass(frozen=True)
class FrameTruth:
    """What the simulator knows about one delivered frame."""

    spec: FrameSpec
    in_view: tuple[set[int], ...]  # per camera: mapped ids fully in view

    @property
    def any_marker(self) -> bool:
        return any(self.in_view)

    @property
    def two_markers(self) -> bool:
        return any(len(v) >= 2 for v in self.in_view)


def frame_truths(scenario: Scenario, rig: Rig, min_px: float) -> list[FrameTruth]:
    traj = Trajectory(scenario)
    out = []
    for s in frame_schedule(scenario, rig.right is not None):
        views = []
        for ci, t in enumerate((s.t_left_true_s, s.t_right_true_s)):
            if ci >= len(rig.cameras) or t is None:
                continue
            p, R = traj.pose(t)
            views.append(markers_in_view(rig, scenario, p, R, t, ci, min_px))
        out.append(FrameTruth(s, tuple(views)))
    return out


# ------------------------------------------------------------------- fix errors
def _mahalanobis(e: np.ndarray, C: np.ndarray) -> float:
    try:
        return float(np.sqrt(max(e @ np.linalg.solve(C, e), 0.0)))
    except np.linalg.LinAlgError:
        return float("inf")


def fix_error(rig: Rig, truth: Truth, f: Fix) -> tuple[float, float, float] | None:
    """(error m, Mahalanobis distance, horizontal NEES) of a raw fix against the truth at its
    timestamp; None if it cannot be scored (no truth then, unmapped id, no covariance)."""
    tr = truth.at(f.t_s)
    if tr is None:
        return None
    p, rpy = tr
    R_nb = ned_from_body_rpy(*rpy)
    if f.method == "multi" or f.p_marker_body_m is None:
        if f.p_ned_m is None or f.cov_ned_m2 is None:
            return None
        e = np.asarray(f.p_ned_m, float) - p
        C = np.asarray(f.cov_ned_m2, float)
        e_lvl, C_lvl = e, C
    else:
        m = rig.markers.get(int(f.marker_id))
        if m is None or f.cov_body_m2 is None:
            return None
        e = np.asarray(f.p_marker_body_m, float) - R_nb.T @ (m.center_ned_m - p)
        C = np.asarray(f.cov_body_m2, float)
        e_lvl, C_lvl = R_nb @ e, R_nb @ C @ R_nb.T
    if not (np.all(np.isfinite(e)) and np.all(np.isfinite(C))):
        return float("inf"), float("inf"), float("inf")
    try:
        nees_h = float(e_lvl[:2] @ np.linalg.solve(C_lvl[:2, :2], e_lvl[:2]))
    except np.linalg.LinAlgError:
        nees_h = float("inf")
    return float(np.linalg.norm(e)), _mahalanobis(e, C), nees_h


def is_bad(err: tuple[float, float, float] | None) -> bool:
    """The "injected bad" rule (module docstring)."""
    return err is not None and err[1] > BAD_SIGMA and err[0] > BAD_MIN_M


def _key(t_s: float, marker_id, method: str) -> tuple:
    mid = tuple(marker_id) if isinstance(marker_id, (list, tuple)) else int(marker_id)
    return round(float(t_s), 9), mid, method


def match_gates(fixes: list[Fix], gates: list[GateRecord]) -> list[GateRecord | None]:
    """The gate record of each fix (same time, id and method, taken in order), or None."""
    pool: dict[tuple, list[GateRecord]] = defaultdict(list)
    for g in gates:
        pool[_key(g.t_s, g.marker_id, g.method)].append(g)
    used: dict[tuple, int] = defaultdict(int)
    out: list[GateRecord | None] = []
    for f in fixes:
        k = _key(f.t_s, f.marker_id, f.method)
        i = used[k]
        lst = pool.get(k, [])
        out.append(lst[i] if i < len(lst) else None)
        used[k] = i + 1
    return out


# ------------------------------------------------------------------- a scene run
@dataclass
class SceneRun:
    """A scene's delivered frames (rendered once) with what the simulator knows."""

    name: str
    scenario: Scenario
    frames: list[StereoFrame]
    truth_rows: np.ndarray
    attitude: list
    frame_truth: list[FrameTruth]
    teleport_times_s: list[float]
    cfg: object = None  # the rig Config the scene was rendered with (loaded once)


@dataclass
class PipelineOutcome:
    """One pipeline run over a SceneRun."""

    fixes: list[Fix]
    gates: list[GateRecord]
    estimates: list[NavEstimate]
    per_frame: list[NavEstimate | None]  # the output the pipeline made for each delivered frame
    events: list[str] = field(default_factory=list)


@dataclass(frozen=True)
class SceneScore:
    fixes: int
    bad: int
    bad_rejected: int
    bad_passed: int
    good_rejected: int
    unrecorded: int                # raw fixes with no gate record (must be 0)
    ok_outputs: int
    off_50cm: int
    off_50cm_outside_ellipse: int  # must be 0
    max_err_m: float
    availability: float           # nan if no frame had a marker in view
    frames_in_view: int
    recovery_s: float | None      # None: no teleport in the scene
    nees_filtered: float
    nees_raw: float
    resets: int
    # median horizontal error (m) of the ok outputs per range bin (vispos.offline.metrics.BINS_M: left
    # camera to the nearest mapped marker, true pose); nan where a bin has no output
    median_by_range_m: dict[str, float] = field(default_factory=dict)


def render_scene(name_or_scenario: str | Scenario, workers: int | None = None,
                 config: str | None = None) -> SceneRun:
    """Render a scene's delivered frames once (optionally on another rig)."""
    from vispos.simulator.source import simulated_frames

    sc = load_scenario(name_or_scenario) if isinstance(name_or_scenario, str) else name_or_scenario
    if config is not None:
        sc = with_rig(sc, config)
    name = name_or_scenario if isinstance(name_or_scenario, str) else sc.source
    cfg = sc.load_rig_config()
    rig = Rig.from_config(cfg)
    sim = simulated_frames(sc, workers=workers)
    frames = list(sim)
    return SceneRun(name, sc, frames, sim.truth_rows(), sim.attitude_samples(),
                    frame_truths(sc, rig, cfg.aruco.min_marker_px), Trajectory(sc).teleport_times_s,
                    cfg)


def run_pipeline(run: SceneRun, aided: bool, cfg=None) -> PipelineOutcome:
    """The pipeline over the scene's frames, with the autopilot's attitude (aided) or without."""
    from vispos.pipeline import Pipeline

    cfg = cfg if cfg is not None else run.cfg or run.scenario.load_rig_config()
    pipe = Pipeline(cfg)
    per_frame: list[NavEstimate | None] = []

    def feed() -> Iterator[StereoFrame]:
        for fr in run.frames:
            n0 = len(pipe.result.estimates)
            yield fr
            # run() has stepped this frame when it asks for the next one (also after the last)
            per_frame.append(pipe.result.estimates[-1] if len(pipe.result.estimates) > n0 else None)

    res = pipe.run(feed(), run.attitude if aided else None)
    return PipelineOutcome(res.fixes, res.gates, res.estimates, per_frame, list(res.events))


def score(run: SceneRun, out: PipelineOutcome, cfg=None) -> SceneScore:
    cfg = cfg if cfg is not None else run.cfg or run.scenario.load_rig_config()
    rig = Rig.from_config(cfg)
    truth = Truth(run.truth_rows)
    gates = match_gates(out.fixes, out.gates)
    bad = bad_rej = bad_pass = good_rej = unrec = 0
    raw_nees = []
    for f, g in zip(out.fixes, gates, strict=True):
        err = fix_error(rig, truth, f)
        b = is_bad(err)
        bad += b
        if g is None:
            unrec += 1
            continue
        if g.accepted:
            bad_pass += b
            if err is not None and np.isfinite(err[2]):
                raw_nees.append(err[2])
        else:
            bad_rej += b
            good_rej += (not b) and g.kind not in NOT_A_REJECTION
    ok = off = unexplained = 0
    max_err = 0.0
    nees_f = []
    for est in out.estimates:
        if est.status != "ok":
            continue
        tr = truth.at(est.t_s)
        if tr is None:
            continue
        ok += 1
        e = est.p_ned_m - tr[0]
        err = float(np.linalg.norm(e[:2]))
        max_err = max(max_err, err)
        try:
            nees = float(e[:2] @ np.linalg.solve(est.cov_ned_m2[:2, :2], e[:2]))
        except np.linalg.LinAlgError:
            nees = float("inf")
        nees_f.append(nees)
        if err > OFF_M:
            off += 1
            unexplained += nees > CHI2_2DOF_999
    # per capture (frame index): a duplicated delivery is the same frame, not one more
    view: dict[int, bool] = {}
    ok_frame: dict[int, bool] = {}
    for ft, est in zip(run.frame_truth, out.per_frame, strict=False):
        i = ft.spec.index
        view[i] = view.get(i, False) or ft.any_marker
        ok_frame[i] = ok_frame.get(i, False) or (est is not None and est.status == "ok")
    n_view = sum(view.values())
    n_ok = sum(ok_frame[i] for i, v in view.items() if v)
    recovery = None
    if run.teleport_times_s:
        recovery = recovery_time_s(run, out, run.teleport_times_s[0])
    resets = max((e.reset_counter for e in out.estimates), default=0)
    by_bin: dict[str, list[float]] = {label: [] for _, _, label in BINS_M}
    for se in score_estimates(rig, truth, out.estimates):
        label = range_bin(se.range_m)
        if label is not None:
            by_bin[label].append(se.horizontal_m)
    medians = {k: float(np.median(v)) if v else float("nan") for k, v in by_bin.items()}
    return SceneScore(len(out.fixes), bad, bad_rej, bad_pass, good_rej, unrec, ok, off, unexplained,
                      max_err, n_ok / n_view if n_view else float("nan"), n_view, recovery,
                      float(np.mean(nees_f)) if nees_f else float("nan"),
                      float(np.mean(raw_nees)) if raw_nees else float("nan"), resets, medians)


def recovery_time_s(run: SceneRun, out: PipelineOutcome, t_jump_s: float) -> float:
    """Teleport recovery (module docstring); inf if never."""
    rc_before = 0
    t_first = None
    for ft, est in zip(run.frame_truth, out.per_frame, strict=False):
        t = ft.spec.t_left_true_s
        if t < t_jump_s:
            if est is not None:
                rc_before = est.reset_counter
            continue
        if t_first is None and ft.two_markers:
            t_first = t
        if (t_first is not None and est is not None and est.status == "ok"
                and est.reset_counter > rc_before):
            return t - t_first
    return float("inf")
