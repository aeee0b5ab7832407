"""Per-stereo-frame cost of the whole pipeline, as a ratio to bare ArUco detection.

    python bench/pipeline.py [--recording DIR] [--frames N]

Runs on the same frames, one core, images already in memory:
  bare      cv2.aruco ArucoDetector.detectMarkers(left) + detectMarkers(right)
  pipeline  detection + corner refinement + fixes + EKF + log records (no disk, no MAVLink)
and the simulator's seconds per 1280x1024 stereo pair (rendering in this process).
Default frames: the simulated thesis scenario (every 4th frame) and the sample recording.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import cv2

from vispos.config import builtin_config_path, load_config
from vispos.pipeline import Pipeline
from vispos.sources import RecordingSource

HERE = Path(__file__).resolve().parent
SAMPLE = HERE.parent.parent / "shared" / "data" / "vispos_sample_quay"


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
    p = Pipeline(cfg, None)
    full = []
    for f in frames:
        t0 = time.perf_counter()
        p.step(f)
        full.append(time.perf_counter() - t0)
    b, w = statistics.median(bare), statistics.median(full)
    print(f"{label:28}{len(frames):>7}{1000 * b:>12.1f}{1000 * w:>14.1f}{w / b:>8.2f}"
          f"{1 / w:>10.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", help="a FORMATS recording (default: simulated thesis + sample)")
    ap.add_argument("--config", help="config for --recording (default: its rig.json)")
    ap.add_argument("--frames", type=int, default=40, help="simulated frames to use (default 40)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"one core (cv2 threads 1), {os.cpu_count()} cores on this machine; medians per frame")
    print(f"{'frames':28}{'count':>7}{'bare ms':>12}{'pipeline ms':>14}{'ratio':>8}{'fps':>10}")
    if args.recording:
        rec = Path(args.recording)
        bench(load_config(args.config or rec / "rig.json"), list(RecordingSource(rec)), rec.name)
        return
    from vispos.simulator import load_scenario, render_frame
    from vispos.simulator.frames import FrameMaker

    sc = load_scenario("thesis")
    maker = FrameMaker(sc)
    step = max(1, sc.n_frames // args.frames)
    t0 = time.perf_counter()
    frames = [render_frame(sc, i, maker) for i in range(0, sc.n_frames, step)]
    sim_s = (time.perf_counter() - t0) / len(frames)
    bench(load_config(builtin_config_path("thesis")), frames, "simulated thesis")
    if SAMPLE.is_dir():
        bench(load_config(builtin_config_path("sample_quay")), list(RecordingSource(SAMPLE)),
              "sample quay (independent)")
    print(f"simulator: {sim_s:.3f} s per 1280x1024 stereo pair (one process, "
          f"{len(frames)} pairs, incl. first-use set-up)")


if __name__ == "__main__":
    main()
