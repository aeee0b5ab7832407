"""Per-stereo-frame cost of the whole pipeline, as a ratio to bare ArUco detection.

    python bench/pipeline.py [--recording DIR] [--frames N] [--step S]

Runs on the same frames, one core, images already in memory:
  bare      cv2.aruco ArucoDetector.detectMarkers(left) + detectMarkers(right)
  pipeline  detection + corner refinement + fixes + EKF + log records (no disk, no MAVLink),
            once with the config's `tracking` (default: off) and once with
            `tracking.enabled: true` (ROI tracking, full-frame search as fallback)
and per run the share of the mean time per stage: detection (full-frame or tracked,
edge_fit refinement included), fixes (FixMaker: per-marker, multi-marker, checks),
filter (NavFilter.process_frame), other (admission, records). Also the simulator's
seconds per 1280x1024 stereo pair (rendering in this process).
Default frames: the simulated thesis docking, every frame at its 5 fps (12 m -> 2 m ->
12 m; ``--frames N --step S``: the first N of every S-th frame; with S > 1 tracking
predicts S / 5 s ahead and loses more, beyond ``max_track_age_s`` it never tracks),
and the independent sample recording (2 fps).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import cv2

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


def run_pipeline(cfg, frames) -> tuple[list[float], dict[str, float]]:
    """Seconds per frame of Pipeline.step, and the total seconds spent per stage."""
    p = Pipeline(cfg, None)
    acc = dict.fromkeys(STAGES, 0.0)
    # time the stages through the pipeline's own objects (instance attributes shadow methods)
    p.finder.detect = _timed(p.finder.detect, acc, "detect")
    p.fixmaker.frame_fixes = _timed(p.fixmaker.frame_fixes, acc, "fixes")
    p.filter.process_frame = _timed(p.filter.process_frame, acc, "filter")
    per_frame = []
    for f in frames:
        t0 = time.perf_counter()
        p.step(f)
        per_frame.append(time.perf_counter() - t0)
    return per_frame, acc


def bench(cfg, frames, label: str) -> None:
    frames = [f for f in frames if f.error is None]
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(
        getattr(cv2.aruco, cfg.aruco.dictionary)), cv2.aruco.DetectorParameters())
    bare = []
    for f in frames:
        t0 = time.perf_counter()
        det.detectMarkers(f.left)
        if f.right is not None:
            det.detectMarkers(f.right)
        bare.append(time.perf_counter() - t0)
    b = statistics.median(bare)
    variants = [("config" + (" (on)" if cfg.tracking.enabled else " (off)"), cfg)]
    other = not cfg.tracking.enabled
    variants.append(("on" if other else "off", cfg.model_copy(update={
        "tracking": cfg.tracking.model_copy(update={"enabled": other})})))
    for name, c in variants:
        per_frame, acc = run_pipeline(c, frames)
        w = statistics.median(per_frame)
        total = sum(per_frame)
        shares = [100.0 * acc[k] / total for k in STAGES]
        mean_ms = [1000.0 * acc[k] / len(frames) for k in STAGES]
        stages = "".join(f"{m:>7.1f} {s:>3.0f}%" for m, s in zip(mean_ms, shares, strict=True))
        other = 100.0 - sum(shares)
        print(f"{label:28}{name:>12}{len(frames):>7}{1000 * b:>10.1f}{1000 * w:>13.1f}{w / b:>7.2f}"
              f"{1 / w:>8.1f}{1000 * total / len(frames):>10.1f}{stages}{other:>7.0f}%")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", help="a recording (docs/formats.md; default: simulated thesis + sample)")
    ap.add_argument("--config", help="config for --recording (default: its rig.json)")
    ap.add_argument("--frames", type=int, help="simulated frames to use (default: all)")
    ap.add_argument("--step", type=int, default=1,
                    help="use every STEP-th simulated frame (default 1: all, at 5 fps)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"one core (cv2 threads 1), {os.cpu_count()} cores on this machine; per stereo frame: "
          "median ms (bare, pipeline, ratio, fps) and mean ms with each stage's share of it")
    print(f"{'frames':28}{'tracking':>12}{'count':>7}{'bare ms':>10}{'pipeline ms':>13}"
          f"{'ratio':>7}{'fps':>8}{'mean ms':>10}{'detect':>12}{'fixes':>12}{'filter':>12}"
          f"{'other':>8}")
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
