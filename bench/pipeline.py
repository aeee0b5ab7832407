"""Per-stereo-frame cost of the whole pipeline, as a ratio to bare ArUco detection.

    python bench/pipeline.py [--recording DIR] [--frames N] [--step S]
    python bench/pipeline.py --markers 1,3,10,30 [--frames N]

Runs on the same frames, one core, images already in memory:
  bare      cv2.aruco ArucoDetector.detectMarkers(left) + detectMarkers(right)
  pipeline  detection + corner refinement + fixes + EKF + log records (no disk, no MAVLink),
            once with the config's `tracking` (default: off) and once with
            `tracking.enabled: true` (ROI tracking, full-frame search as fallback)
Each frame goes through the pipeline and then, on the same frame, through bare detection, so
both see the same load on a shared machine (bare runs second, on images already in cache: the
ratio errs against the pipeline); the ratio is the median of the per-frame ratios,
and per run the share of the mean time per stage: detection (full-frame or tracked,
edge_fit refinement included), fixes (FixMaker: per-marker, multi-marker, checks),
filter (NavFilter.process_frame), other (admission, records). Also the simulator's
seconds per 1280x1024 stereo pair (rendering in this process).
Default frames: the simulated thesis docking, every frame at its 5 fps (12 m -> 2 m ->
12 m; ``--frames N --step S``: the first N of every S-th frame; with S > 1 tracking
predicts S / 5 s ahead and loses more, beyond ``max_track_age_s`` it never tracks),
and the independent sample recording (2 fps).

``--markers 1,3,10,30``: the cost against the markers in view instead. Per count N, a scene
of N mapped markers on the thesis quay wall (a grid 0.6 m apart about the cameras' axis,
:func:`wall_scene`), the vessel 5.5 -> 4.5 m off the wall with the thesis waves, every
marker in both images; the same table (ROI tracking on) with the markers seen per image
and the pipeline's ms per marker seen.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import cv2
import yaml
from bench_inputs import bare_stereo_detect

from vispos.config import builtin_config_path, load_config
from vispos.io.sources import RecordingSource
from vispos.pipeline import Pipeline

HERE = Path(__file__).resolve().parent
SAMPLE = HERE.parent / "data" / "vispos_sample_quay"
STAGES = ("detect", "fixes", "filter")


def _timed(fn, acc: dict, key: str):
    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            acc[key] += time.perf_counter() - t0
    return wrapper


def run_pipeline(cfg, frames, bare_detect) -> tuple[list[float], list[float], dict[str, float]]:
    """Seconds per frame of Pipeline.step and of ``bare_detect`` (called on the same frame
    right after the step: one load for both), and the total seconds spent per stage."""
    p = Pipeline(cfg, None)
    acc = dict.fromkeys(STAGES, 0.0)
    # time the stages through the pipeline's own objects (instance attributes shadow methods)
    p.finder.detect = _timed(p.finder.detect, acc, "detect")
    p.fixmaker.frame_fixes = _timed(p.fixmaker.frame_fixes, acc, "fixes")
    p.filter.process_frame = _timed(p.filter.process_frame, acc, "filter")
    per_frame, bare = [], []
    for f in frames:
        t0 = time.perf_counter()
        p.step(f)
        t1 = time.perf_counter()
        bare_detect(f)
        bare.append(time.perf_counter() - t1)
        per_frame.append(t1 - t0)
    return per_frame, bare, acc


def bench(cfg, frames, label: str, variants: tuple[str, ...] = ("config", "other")
          ) -> tuple[float, float, float]:
    """Print a row per variant (the config's tracking, and the other); returns, for the first
    variant, the median seconds per frame of bare detection and of the pipeline, and the
    median of the per-frame ratios."""
    frames = [f for f in frames if f.error is None]
    result = None
    bare_detect = bare_stereo_detect(cfg)

    runs = [("config" + (" (on)" if cfg.tracking.enabled else " (off)"), cfg)]
    other = not cfg.tracking.enabled
    runs.append(("on" if other else "off", cfg.model_copy(update={
        "tracking": cfg.tracking.model_copy(update={"enabled": other})})))
    for name, c in [r for r, v in zip(runs, ("config", "other"), strict=True) if v in variants]:
        per_frame, bare, acc = run_pipeline(c, frames, bare_detect)
        b = statistics.median(bare)
        w = statistics.median(per_frame)
        ratio = statistics.median(t / u for t, u in zip(per_frame, bare, strict=True))
        total = sum(per_frame)
        shares = [100.0 * acc[k] / total for k in STAGES]
        mean_ms = [1000.0 * acc[k] / len(frames) for k in STAGES]
        stages = "".join(f"{m:>7.1f} {s:>3.0f}%" for m, s in zip(mean_ms, shares, strict=True))
        other = 100.0 - sum(shares)
        print(f"{label:28}{name:>12}{len(frames):>7}{1000 * b:>10.1f}{1000 * w:>13.1f}{ratio:>7.2f}"
              f"{1 / w:>8.1f}{1000 * total / len(frames):>10.1f}{stages}{other:>7.0f}%")
        result = result or (b, w, ratio)
    return result


# the markers of the --markers scenes: a grid on the quay wall (north = 0, facing south),
# columns this far apart (m) east, rows at these downs (m); the nearest to the cameras' axis first
GRID_STEP_M = 0.6
GRID_DOWNS_M = (-1.0, -1.6, -0.4)
GRID_COLUMNS = 10


def wall_markers(n: int, size_m: float) -> list[dict]:
    """``n`` (<= 30) marker map entries (the config's ``markers``) on the wall: the grid
    points nearest (east 0, down -1.0 m) first, ids 1..n (DICT_4X4_50)."""
    if not 1 <= n <= GRID_COLUMNS * len(GRID_DOWNS_M):
        raise ValueError(f"1 <= markers <= {GRID_COLUMNS * len(GRID_DOWNS_M)}, got {n}")
    cols = [GRID_STEP_M * (k - (GRID_COLUMNS - 1) / 2) for k in range(GRID_COLUMNS)]
    pts = sorted(((e, d) for d in GRID_DOWNS_M for e in cols),
                 key=lambda p: (abs(p[0]) + abs(p[1] - GRID_DOWNS_M[0]), p[1], p[0]))
    return [{"id": i + 1, "size_m": size_m, "center_ned_m": [0.0, round(e, 3), d], "facing_deg": 180.0}
            for i, (e, d) in enumerate(pts[:n])]


def wall_scene(n: int, tmp: Path):
    """(scenario, config) of the thesis rig and scene with ``n`` markers on the wall
    (:func:`wall_markers`, centred between the cameras), the vessel from 5.5 to 4.5 m off
    the wall in 4 s, bow to the wall; the config is written to ``tmp``."""
    from vispos.simulator import load_scenario
    from vispos.simulator.scenario import TrajectoryConfig

    base = load_scenario("thesis")
    data = yaml.safe_load(base.config_path().read_text())
    size = data["markers"][0]["size_m"]
    # body east of the midpoint between the cameras (left camera + half the baseline)
    east0 = data["mount"]["left_cam_in_body_m"][1] - data["stereo"]["T_m"][0] / 2.0
    data["markers"] = wall_markers(n, size)
    path = tmp / f"wall_{n}.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    traj = TrajectoryConfig(waypoints=[{"t_s": 0.0, "north_m": -5.5, "east_m": -east0, "yaw_deg": 0.0},
                                       {"t_s": 4.0, "north_m": -4.5, "east_m": -east0, "yaw_deg": 0.0}])
    sc = base.model_copy(update={"config": str(path), "trajectory": traj, "duration_s": 4.0})
    return sc, load_config(path)


def bench_markers(counts: list[int], n_frames: int | None) -> None:
    """The table of :func:`bench` (ROI tracking on) per scene of ``counts`` markers on the
    wall, then the pipeline's median ms per marker seen (growth against the markers)."""
    from vispos.simulator.frames import FrameMaker
    from vispos.simulator.source import render_frame

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for n in counts:
            sc, cfg = wall_scene(n, Path(tmp))
            maker = FrameMaker(sc)
            frames = [render_frame(sc, i, maker) for i in range(sc.n_frames)][:n_frames]
            cfg = cfg.model_copy(update={"tracking": cfg.tracking.model_copy(update={"enabled": True})})
            seen = _markers_seen(cfg, frames)
            rows.append((n, seen, bench(cfg, frames, f"{n} markers ({seen:.1f} seen)", ("config",))))
    print(f"{'markers':>8}{'seen':>7}{'pipeline ms':>13}{'ms / marker':>13}{'ratio':>7}")
    for n, seen, (_, w, ratio) in rows:
        print(f"{n:>8}{seen:>7.1f}{1000 * w:>13.2f}{1000 * w / max(seen, 1e-9):>13.2f}{ratio:>7.2f}")


def _markers_seen(cfg, frames) -> float:
    """Mean markers detected per image (left and right) of the frames."""
    from vispos.geometry import Rig
    from vispos.vision.detection import MarkerDetector

    rig = Rig.from_config(cfg)
    det = MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), cfg.aruco.corner_refinement,
                         cfg.aruco.min_marker_px, intrinsics={c.name: (c.K, c.D) for c in rig.cameras})
    n = [len(det.detect(img, f.t_left_s, cam)) for f in frames
         for img, cam in ((f.left, "left"), (f.right, "right"))]
    return statistics.mean(n)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", help="a recording (docs/formats.md; default: simulated thesis + sample)")
    ap.add_argument("--config", help="config for --recording (default: its rig.json)")
    ap.add_argument("--frames", type=int, help="simulated frames to use (default: all)")
    ap.add_argument("--step", type=int, default=1,
                    help="use every STEP-th simulated frame (default 1: all, at 5 fps)")
    ap.add_argument("--markers", help="comma-separated marker counts (1..30): cost against markers "
                                       "in view on scenes of that many markers on the wall")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"one core (cv2 threads 1), {os.cpu_count()} cores on this machine; per stereo frame: "
          "median ms (bare, pipeline), median of the per-frame ratios, fps, and mean ms with "
          "each stage's share of it")
    print(f"{'frames':28}{'tracking':>12}{'count':>7}{'bare ms':>10}{'pipeline ms':>13}"
          f"{'ratio':>7}{'fps':>8}{'mean ms':>10}{'detect':>12}{'fixes':>12}{'filter':>12}"
          f"{'other':>8}")
    if args.markers:
        bench_markers([int(v) for v in args.markers.split(",")], args.frames)
        return
    if args.recording:
        rec = Path(args.recording)
        bench(load_config(args.config or rec / "rig.json"), list(RecordingSource(rec)), rec.name)
        return
    from vispos.simulator import load_scenario, render_frame
    from vispos.simulator.frames import FrameMaker

    sc = load_scenario("thesis")
    maker = FrameMaker(sc)
    step = max(1, args.step)
    t0 = time.perf_counter()
    frames = [render_frame(sc, i, maker) for i in range(0, sc.n_frames, step)][:args.frames]
    sim_s = (time.perf_counter() - t0) / len(frames)
    bench(load_config(builtin_config_path("thesis")), frames,
          f"simulated thesis ({sc.fps / step:g} fps)")
    if SAMPLE.is_dir():
        bench(load_config(builtin_config_path("sample_quay")), list(RecordingSource(SAMPLE)),
              "sample quay (independent)")
    print(f"simulator: {sim_s:.3f} s per 1280x1024 stereo pair (one process, "
          f"{len(frames)} pairs, incl. first-use set-up)")


if __name__ == "__main__":
    main()
