"""Minimum marker size (``aruco.min_marker_px``): recall, false and overconfident fixes per size.

    python bench/min_marker_px.py [--values 8,10,12] [--bins 10,12,14] [--scenes a,b,...]
                                  [--seed N] [--workers N] [--unaided] [--no-recording]

How the default of ``aruco.min_marker_px`` (the shortest marker side, px, that
MarkerDetector and the ROI tracker keep) was chosen (docs/min_marker_px.md). Every
scene is rendered once (``--workers`` processes, default 1) and run through the whole
pipeline (ROI tracking, fixes, checks, filter; aided by the scene's attitude.csv
unless ``--unaided``) once per value, nothing else changed. Scenes (``--scenes``, a
comma list; default all):

    far_seed     seed rig (1280x1024, fx 729, two 0.2628 m markers, DICT_4X4_50): the
                 thesis scenario (its waves and photometry) driven from 25 m to 9 m and
                 back out (markers 7.7 -> 22 px side)
    far_dusk     the same on the seed rig at dusk with veiling glare (fault_glare's
                 photometry: dark, low contrast, more noise; no glare spots)
    far_rig2     the same trajectory on the second rig (config/rig2.yaml: 1024x768, fx 600,
                 0.20 and 0.35 m markers, DICT_5X5_100; cameras aimed at the wall):
                 0.20 m markers 4.9 -> 13 px, 0.35 m 8.6 -> 23 px
    thesis@rig2  the built-in thesis scenario, unchanged, on the second rig (out to 12 m:
                 its 0.20 m markers shrink to ~10 px)
    decoy@rig2   the fault_decoy scene on the second rig: decoys of unmapped ids and a
                 0.7-size copy of mapped id 2 (12-28 px), an occluder
    sample_quay  the independent recording data/vispos_sample_quay (JPEG renders of
                 another ray-caster, markers large; ``--no-recording`` leaves it out)

Any built-in scenario also works as NAME or NAME@RIG (e.g. fault_glare@rig2).
``--seed N`` renders every simulated scene with seed N instead of its own.

The truth: per camera image (the pose at the image's capture time) the mapped markers
*truly visible* (in front, facing the camera, all four corners inside the image, not
behind a scene's occluder) with their true shortest side in px (exact projection of the
surveyed corners). Size bins (``--bins`` edges, px; default < 10, 10-12, 12-14, >= 14)
are of that true side. Columns of the per-bin tables, per value and bin:

    vis       truly visible marker images (camera images x markers)
    recall    of those, the share the pipeline's marker finder returned (an observation
              of that id whose centre lies within max(3 px, half a side) of the truth)
    mono / stereo / multi
              raw fixes (mono_left/right, stereo; multi binned by its smallest marker):
              n = those that passed the consistency checks (reach the filter's gate) /
              all made; NEES = mean of (error^T C^-1 error) / 3 over the passing ones, in
              brackets over all (1 = honest; > 1 overconfident: the errors are larger than
              the fix says); >99.9 = passing fixes outside their own 99.9 % ellipsoid
              (chi-square 3 dof 16.27): false fixes (an honest covariance gives 0.1 %)
    fused>    fixes the filter fused (gate accepted) in that bin that lie outside their
              own 99.9 % ellipsoid (all methods): the false fixes that got through
    copies    observations of a mapped id where that marker is not (a wrong decode, a
              decoy or phantom copy; per value, all bins): detections the truth says are
              no mapped marker; and ``unmapped``: decodes of ids not in the map

and of the filtered output, per value: ``avail`` = frames with an ok output / delivered
frames (absolute counts too), ``small`` = the same over the frames in which markers are
visible but none reaches the largest value (where that default sees nothing), then per
range bin (left camera to the nearest mapped marker, true pose, as vispos.offline.metrics, with
the bins extended past 12 m) the ok outputs' count, median horizontal error (cm) and
mean horizontal NEES / 2 (1 = honest), and ``>50cm`` = ok outputs more than 50 cm off
(in brackets: those outside their own 99.9 % ellipse; must be 0). A last table pools the
simulated scenes per value and bin. One core per process (cv2 threads 1); the time per
scene is printed. Nothing is asserted.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

HERE = Path(__file__).resolve().parent
SAMPLE_REC = HERE.parent / "data" / "vispos_sample_quay"
CHI2_3DOF_999 = 16.26623619623813  # chi-square 99.9 % quantile, 3 dof
RANGE_BINS_M = ((0.0, 7.0), (7.0, 12.0), (12.0, 16.0), (16.0, 20.0), (20.0, 1e9))
SCENES = ("far_seed", "far_dusk", "far_rig2", "thesis@rig2", "decoy@rig2", "sample_quay")
MATCH_MIN_PX = 3.0

# Body north of the far approach: 25.5 m -> 9 m -> 25.5 m off the wall at ~1.1 m/s
FAR_WAYPOINTS = [
    {"t_s": 0.0, "north_m": -25.5, "east_m": 0.10, "yaw_deg": 0.0},
    {"t_s": 1.0, "north_m": -25.2, "east_m": 0.10, "yaw_deg": 0.0},
    {"t_s": 14.5, "north_m": -9.5, "east_m": 0.20, "yaw_deg": 1.0},
    {"t_s": 15.5, "north_m": -9.0, "east_m": 0.20, "yaw_deg": 1.0},
    {"t_s": 16.5, "north_m": -9.0, "east_m": 0.20, "yaw_deg": 1.0},
    {"t_s": 17.5, "north_m": -9.5, "east_m": 0.15, "yaw_deg": 0.5},
    {"t_s": 31.0, "north_m": -25.2, "east_m": 0.00, "yaw_deg": -1.0},
    {"t_s": 32.0, "north_m": -25.5, "east_m": 0.00, "yaw_deg": 0.0},
]
DUSK = {"white_dn": 110.0, "noise_sigma_dn": 3.0, "shot_noise_dn": 0.025, "ink_albedo": 0.22,
        "paper_albedo": 0.6}
VEILING_GLARE = [{"camera": "both", "u_frac": 0.5, "v_frac": 0.2, "radius_frac": 0.5,
                  "peak_dn": 40}]


def far_scenario(config: str, dusk: bool, seed: int | None):
    """The thesis scenario (waves, photometry) on ``config``, driven out to 25 m (FAR_WAYPOINTS),
    cameras aimed at the wall (``heading_of: left_camera``); at dusk with ``dusk``."""
    from vispos.simulator import load_scenario, scenario_from_dict

    data = load_scenario("thesis").model_dump(mode="json")
    data["config"] = config
    data["duration_s"] = 32.0
    data["trajectory"]["waypoints"] = FAR_WAYPOINTS
    data["trajectory"]["heading_of"] = "left_camera"
    if dusk:
        data["photometric"].update(DUSK)
        data["faults"]["glare"] = VEILING_GLARE
        data["seed"] = 2021
    if seed is not None:
        data["seed"] = seed
    name = f"far_{'dusk' if dusk else ('seed' if config == 'thesis' else config)}"
    return scenario_from_dict(data, source=name)


def scene_scenario(name: str, seed: int | None):
    """The Scenario a scene name stands for (not the recording)."""
    from vispos.offline.faults import with_rig
    from vispos.simulator import load_scenario

    if name == "far_seed":
        return far_scenario("thesis", False, seed)
    if name == "far_dusk":
        return far_scenario("thesis", True, seed)
    if name == "far_rig2":
        return far_scenario("rig2", False, seed)
    base, _, rig = name.partition("@")
    if base == "decoy":
        base = "fault_decoy"
    sc = load_scenario(base)
    if seed is not None:
        sc = sc.model_copy(update={"seed": seed})
    return with_rig(sc, rig) if rig else sc


# ------------------------------------------------------------------ the truth
@dataclass(frozen=True)
class View:
    """A mapped marker as one camera sees it at the true pose."""

    side_px: float       # true shortest side
    centre_px: np.ndarray
    visible: bool        # truly visible (module docstring)


def camera_views(rig, cam, p, R, occluded: set[int] | None = None) -> dict[int, View]:
    """Every mapped marker in front of ``cam`` at body pose (p, R): its true side, centre and
    whether it is truly visible (``occluded``: ids hidden by an occluder)."""
    from vispos.geometry import project_cam

    R_nc = R @ cam.R_body_from_cam
    c_ned = p + R @ cam.t_body_cam_m
    w, h = cam.size_px
    out = {}
    for mid, m in rig.markers.items():
        p_cam = (m.corners_ned_m - c_ned) @ R_nc
        if np.any(p_cam[:, 2] < 0.1):
            continue
        px = project_cam(p_cam, cam.K, cam.D)
        side = float(np.linalg.norm(np.roll(px, -1, axis=0) - px, axis=1).min())
        facing = np.dot(m.R_ned_from_marker[:, 2], c_ned - m.center_ned_m) > 0
        inside = not (np.any(px < 0) or np.any(px[:, 0] > w - 1) or np.any(px[:, 1] > h - 1))
        vis = bool(facing and inside and not (occluded and mid in occluded))
        out[mid] = View(side, px.mean(axis=0), vis)
    return out


class TruthViews:
    """Per (camera, capture time): the markers' views at the true pose (cached)."""

    def __init__(self, rig, truth, scenario=None):
        self.rig, self.truth, self.scenario = rig, truth, scenario
        self._cache: dict = {}

    def at(self, camera: str, t_s: float) -> dict[int, View] | None:
        key = (camera, round(t_s, 9))
        if key not in self._cache:
            self._cache[key] = self._views(camera, t_s)
        return self._cache[key]

    def _views(self, camera, t_s):
        from vispos.geometry import ned_from_body_rpy

        tr = self.truth.at(t_s)
        if tr is None:
            return None
        p, rpy = tr
        R = ned_from_body_rpy(*rpy)
        cam = self.rig.left if camera == "left" else self.rig.right
        occluded = None
        if self.scenario is not None and self.scenario.faults.occluders:
            from vispos.offline.faults import markers_in_view

            ci = 0 if camera == "left" else 1
            seen = markers_in_view(self.rig, self.scenario, p, R, t_s, ci, 0.0)
            occluded = set(self.rig.markers) - seen
        return camera_views(self.rig, cam, p, R, occluded)


# ------------------------------------------------------------------ one pipeline run
@dataclass
class Outcome:
    """One pipeline run: what the marker finder returned per camera image, the raw fixes,
    their gate records, the estimates and the output of each delivered frame."""

    calls: list = field(default_factory=list)  # (camera, t_s, observations)
    fixes: list = field(default_factory=list)
    gates: list = field(default_factory=list)
    estimates: list = field(default_factory=list)
    per_frame: list = field(default_factory=list)
    unmapped: int = 0
    seconds: float = 0.0


def run_pipeline(frames, attitude, cfg) -> Outcome:
    from vispos.pipeline import Pipeline

    pipe = Pipeline(cfg)
    out = Outcome()
    finder = pipe.finder
    detect = finder.detect

    def recording_detect(image, t_s, camera):
        obs = detect(image, t_s, camera)
        out.calls.append((camera, float(t_s), obs))
        return obs

    finder.detect = recording_detect  # the pipeline calls finder.detect per camera image

    def feed():
        for fr in frames:
            n0 = len(pipe.result.estimates)
            yield fr
            out.per_frame.append(pipe.result.estimates[-1]
                                 if len(pipe.result.estimates) > n0 else None)

    t0 = time.perf_counter()
    res = pipe.run(feed(), attitude)
    out.seconds = time.perf_counter() - t0
    out.fixes, out.gates, out.estimates = res.fixes, res.gates, res.estimates
    out.unmapped = pipe.detector.stats.unmapped
    return out


# ------------------------------------------------------------------ scoring
def size_bin(side: float, edges: list[float]) -> int:
    return int(np.searchsorted(edges, side, side="right"))


def bin_labels(edges: list[float]) -> list[str]:
    lab = [f"< {edges[0]:g}"]
    lab += [f"{a:g}-{b:g}" for a, b in zip(edges[:-1], edges[1:], strict=True)]
    return lab + [f">= {edges[-1]:g}"]


def new_cell() -> dict:
    return {"vis": 0, "det": 0,
            **{f"{g}_{k}": [] for g in ("mono", "stereo", "multi") for k in ("pass", "all")},
            **{f"{g}_false": 0 for g in ("mono", "stereo", "multi")},
            "fused": 0, "fused_false": 0}


@dataclass
class Score:
    cells: list[dict]
    copies: int
    unmapped: int
    frames: int
    ok_frames: int
    small_frames: int
    small_ok: int
    by_range: list[list[tuple[float, float]]]  # per range bin: (horizontal m, NEES / 2)
    off50: int
    off50_unexplained: int
    seconds: float
    copy_lines: list[str]


def _fix_side(views: TruthViews, f) -> float | None:
    """True side (px) a raw fix's marker(s) had: the camera of a mono fix, the smaller of the
    two of a stereo fix, the smallest visible one of a multi fix; None if not visible."""
    if f.method == "multi":
        sides = []
        for mid in f.marker_id:
            for cam in ("left", "right"):
                v = (views.at(cam, f.t_s) or {}).get(int(mid))
                if v is not None and v.visible:
                    sides.append(v.side_px)
        return min(sides) if sides else None
    cams = ("left", "right") if f.method == "stereo" else (f.method.removeprefix("mono_"),)
    sides = []
    for cam in cams:
        v = (views.at(cam, f.t_s) or {}).get(int(f.marker_id))
        if v is not None:
            sides.append(v.side_px)
    return min(sides) if sides else None


def score(out: Outcome, rig, truth, views: TruthViews, edges: list[float], small_px: float,
          frames) -> Score:
    from vispos.offline.faults import fix_error, match_gates
    from vispos.offline.metrics import CHI2_2DOF_999, score_estimates

    cells = [new_cell() for _ in range(len(edges) + 1)]
    copies = 0
    copy_lines: list[str] = []
    for camera, t, obs in out.calls:
        vw = views.at(camera, t)
        if vw is None:
            continue
        found = set()
        for o in obs:
            v = vw.get(o.marker_id)
            d = None if v is None else float(np.linalg.norm(o.corners_px.mean(axis=0) - v.centre_px))
            if v is not None and v.visible and d <= max(MATCH_MIN_PX, 0.5 * v.side_px):
                found.add(o.marker_id)
            else:
                copies += 1
                if len(copy_lines) < 4:
                    where = "not in view" if v is None or not v.visible else f"{d:.0f} px off"
                    copy_lines.append(f"id {o.marker_id} in {camera} at t {t:.1f} s ({where})")
        for mid, v in vw.items():
            if v.visible:
                c = cells[size_bin(v.side_px, edges)]
                c["vis"] += 1
                c["det"] += mid in found
    for f, g in zip(out.fixes, match_gates(out.fixes, out.gates), strict=True):
        side = _fix_side(views, f)
        err = fix_error(rig, truth, f)
        if side is None or err is None:
            continue
        c = cells[size_bin(side, edges)]
        group = "multi" if f.method == "multi" else "stereo" if f.method == "stereo" else "mono"
        nees = err[1] ** 2 / 3.0 if math.isfinite(err[1]) else float("inf")
        outside = err[1] ** 2 > CHI2_3DOF_999
        c[f"{group}_all"].append(nees)
        if not (f.extra.get("check_failed") or f.extra.get("ambiguous")):
            c[f"{group}_pass"].append(nees)
            c[f"{group}_false"] += outside
        if g is not None and g.accepted:
            c["fused"] += 1
            c["fused_false"] += outside
    # the filtered output
    ok_frames = small_frames = small_ok = 0
    for fr, est in zip(frames, out.per_frame, strict=False):
        ok = est is not None and est.status == "ok"
        ok_frames += ok
        sides = [v.side_px for cam, t in (("left", fr.t_left_s), ("right", fr.t_right_s))
                 if t is not None for v in (views.at(cam, t) or {}).values() if v.visible]
        if sides and max(sides) < small_px:
            small_frames += 1
            small_ok += ok
    by_range: list[list[tuple[float, float]]] = [[] for _ in RANGE_BINS_M]
    off50 = unexplained = 0
    for se in score_estimates(rig, truth, out.estimates):
        for k, (lo, hi) in enumerate(RANGE_BINS_M):
            if lo <= se.range_m < hi:
                by_range[k].append((se.horizontal_m, se.nees_horizontal / 2.0))
        if se.horizontal_m > 0.5:
            off50 += 1
            unexplained += se.nees_horizontal > CHI2_2DOF_999
    return Score(cells, copies, out.unmapped, len(frames), ok_frames, small_frames, small_ok,
                 by_range, off50, unexplained, out.seconds, copy_lines)


# ------------------------------------------------------------------ printing
def _nees(v: list[float]) -> str:
    v = [x for x in v if not math.isnan(x)]
    if not v:
        return "-"
    m = float(np.mean(v))
    return f"{m:.2f}" if m < 100 else f"{m:.0f}"


def _group(c: dict, g: str) -> str:
    n_pass, n_all = len(c[f"{g}_pass"]), len(c[f"{g}_all"])
    if not n_all:
        return f"{'-':>26}"
    s = f"{n_pass}/{n_all} {_nees(c[g + '_pass'])} ({_nees(c[g + '_all'])}) {c[g + '_false']}"
    return f"{s:>26}"


GROUPS = ("mono", "stereo", "multi")


def print_cells(values, scores: dict, edges: list[float]) -> None:
    labels = bin_labels(edges)
    print(f"  {'':>6} {'':>8} {'':>6} {'':>14}" + "".join(f" {g:^26}" for g in GROUPS)
          + f"{'fused':>9}")
    print(f"  {'min_px':>6} {'side px':>8} {'vis':>6} {'recall':>14}"
          + "".join(f" {'n pass/all NEES (all) >99.9':>26}" for _ in GROUPS) + f"{'>99.9/n':>9}")
    for v in values:
        s = scores[v]
        for b, lab in enumerate(labels):
            c = s.cells[b]
            if not c["vis"] and not any(c[f"{g}_all"] for g in GROUPS):
                continue
            rec = "-" if not c["vis"] else f"{100 * c['det'] / c['vis']:.0f}% ({c['det']})"
            print(f"  {v:>6g} {lab:>8} {c['vis']:>6} {rec:>14}"
                  + "".join(" " + _group(c, g) for g in GROUPS)
                  + f"{str(c['fused_false']) + '/' + str(c['fused']):>9}")


def print_filtered(values, scores: dict, small_px: float) -> None:
    rb = [f"{lo:g}-{hi:g} m" if hi < 1e8 else f">= {lo:g} m" for lo, hi in RANGE_BINS_M]
    print(f"  {'min_px':>6} {'avail':>16} {f'small (< {small_px:g} px)':>18} "
          + "".join(f"{r + ': n cm NEES':>22}" for r in rb) + f"{'>50cm':>8} {'copies':>7}"
          f" {'unmapped':>8} {'s':>5}")
    for v in values:
        s = scores[v]
        av = f"{s.ok_frames / s.frames:.2f} ({s.ok_frames}/{s.frames})" if s.frames else "-"
        sm = (f"{s.small_ok / s.small_frames:.2f} ({s.small_ok}/{s.small_frames})"
              if s.small_frames else "-")
        row = f"  {v:>6g} {av:>16} {sm:>18} "
        for k in range(len(RANGE_BINS_M)):
            e = s.by_range[k]
            if not e:
                row += f"{'-':>22}"
                continue
            a = np.array(e)
            cell = f"{len(a)} {100 * np.median(a[:, 0]):.1f} {np.mean(a[:, 1]):.2f}"
            row += f"{cell:>22}"
        print(row + f"{f'{s.off50}({s.off50_unexplained})':>8} {s.copies:>7} {s.unmapped:>8}"
                    f" {s.seconds:>5.0f}")


def pooled(scores_by_scene: list[dict], values) -> dict:
    out = {}
    for v in values:
        cells = None
        for sc in scores_by_scene:
            s = sc[v]
            if cells is None:
                cells = [new_cell() for _ in s.cells]
            for acc, c in zip(cells, s.cells, strict=True):
                for k, val in c.items():
                    acc[k] = acc[k] + val
        fr = sum(sc[v].frames for sc in scores_by_scene)
        ok = sum(sc[v].ok_frames for sc in scores_by_scene)
        sf = sum(sc[v].small_frames for sc in scores_by_scene)
        so = sum(sc[v].small_ok for sc in scores_by_scene)
        by_range = [sum((sc[v].by_range[k] for sc in scores_by_scene), [])
                    for k in range(len(RANGE_BINS_M))]
        out[v] = Score(cells or [], sum(sc[v].copies for sc in scores_by_scene),
                       sum(sc[v].unmapped for sc in scores_by_scene), fr, ok, sf, so, by_range,
                       sum(sc[v].off50 for sc in scores_by_scene),
                       sum(sc[v].off50_unexplained for sc in scores_by_scene),
                       sum(sc[v].seconds for sc in scores_by_scene), [])
    return out


def opencv_floor_px(cfg) -> float:
    """The shortest square side (px) OpenCV's own default contour filter keeps on this rig's
    full frame (minMarkerPerimeterRate x the larger image dimension / 4; the ROI tracker
    keeps the same perimeter in px)."""
    import cv2

    rate = cv2.aruco.DetectorParameters().minMarkerPerimeterRate
    return rate * max(cfg.cameras.left.size_px) / 4.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--values", default="8,10,12", help="aruco.min_marker_px values (px)")
    ap.add_argument("--bins", default="10,12,14", help="edges of the true marker side bins (px)")
    ap.add_argument("--scenes", default=",".join(SCENES),
                    help=f"comma list (default {','.join(SCENES)}; any built-in scenario as "
                         "NAME or NAME@RIG)")
    ap.add_argument("--seed", type=int, default=None,
                    help="render every simulated scene with this seed instead of its own")
    ap.add_argument("--workers", type=int, default=1, help="render processes (default 1)")
    ap.add_argument("--unaided", action="store_true", help="no attitude.csv for the filter")
    ap.add_argument("--no-recording", action="store_true", help="leave out sample_quay")
    args = ap.parse_args(argv)
    try:
        values = [float(v) for v in args.values.split(",") if v.strip()]
        edges = sorted(float(v) for v in args.bins.split(",") if v.strip())
    except ValueError:
        ap.error("--values / --bins: comma lists of numbers")
    if not values or not edges:
        ap.error("--values / --bins: at least one number each")
    names = [n.strip() for n in args.scenes.split(",") if n.strip()]
    if args.no_recording:
        names = [n for n in names if n != "sample_quay"]

    import cv2

    cv2.setNumThreads(1)
    from vispos.config import config_with_overrides, load_config
    from vispos.geometry import Rig
    from vispos.offline.metrics import Truth

    small_px = max(values)
    print(f"aruco.min_marker_px {', '.join(f'{v:g}' for v in values)}; "
          f"{'unaided' if args.unaided else 'aided (attitude.csv)'}; everything else the "
          "rig's config; NEES normalised by dof (1 = honest)")
    t_all = time.perf_counter()
    sim_scores = []
    for name in names:
        t0 = time.perf_counter()
        scenario = None
        if name == "sample_quay":
            from vispos.io.sources import RecordingSource, read_truth

            src = RecordingSource(SAMPLE_REC)
            cfg = load_config(SAMPLE_REC / "rig.json")
            frames = [f for f in src]
            attitude = src.attitude()
            truth_rows = read_truth(SAMPLE_REC / "truth.csv")
        else:
            from vispos.simulator import simulated_frames

            try:
                scenario = scene_scenario(name, args.seed)
            except Exception as exc:  # an unknown scene name
                ap.error(f"--scenes {name}: {exc}")
            cfg = scenario.load_rig_config()
            sim = simulated_frames(scenario, workers=args.workers)
            frames = list(sim)
            attitude = sim.attitude_samples()
            truth_rows = sim.truth_rows()
        t_render = time.perf_counter() - t0
        rig = Rig.from_config(cfg)
        truth = Truth(truth_rows)
        views = TruthViews(rig, truth, scenario)
        scores = {}
        for v in values:
            cfg_v = config_with_overrides(cfg, {"aruco.min_marker_px": v}, "--values")
            out = run_pipeline(frames, None if args.unaided else attitude, cfg_v)
            scores[v] = score(out, rig, truth, views, edges, small_px, frames)
        sizes = sorted({m.size_m for m in rig.markers.values()})
        w, h = cfg.cameras.left.size_px
        print(f"\n== {name}: {len(frames)} frames, {w}x{h} fx {cfg.cameras.left.K[0][0]:g}, "
              f"{cfg.aruco.dictionary}, markers {', '.join(f'{s:g}' for s in sizes)} m; "
              f"OpenCV's own floor {opencv_floor_px(cfg):.1f} px side; rendered in "
              f"{t_render:.0f} s, {time.perf_counter() - t0:.0f} s in all")
        print_cells(values, scores, edges)
        print_filtered(values, scores, small_px)
        for v in values:
            if scores[v].copy_lines:
                print(f"  min_px {v:g}: copies e.g. " + "; ".join(scores[v].copy_lines))
        if name != "sample_quay":
            sim_scores.append(scores)
        del frames
    if sim_scores:
        print("\n== pooled over the simulated scenes")
        tot = pooled(sim_scores, values)
        print_cells(values, tot, edges)
        print_filtered(values, tot, small_px)
    print(f"\n{len(names)} scenes in {time.perf_counter() - t_all:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
