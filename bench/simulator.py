"""Simulator render speed on the thesis rig (1280x1024 stereo): seconds per stereo pair,
in this process (one core, OpenCV single-threaded) and through the process pool.

    python bench/simulator.py [--scenario thesis] [--frames 20] [--workers N]
"""

from __future__ import annotations

import argparse
import os
import time

import cv2


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="thesis")
    ap.add_argument("--frames", type=int, default=20, help="frame pairs to time (spread over the scenario)")
    ap.add_argument("--workers", type=int, default=None, help="pool size (default: all cores)")
    args = ap.parse_args()

    from vispos.simulator import load_scenario
    from vispos.simulator.frames import FrameMaker, _render_task, ordered_map

    sc = load_scenario(args.scenario)
    n = min(args.frames, sc.n_frames)
    idx = [round(i * (sc.n_frames - 1) / max(n - 1, 1)) for i in range(n)]

    cv2.setNumThreads(1)
    t0 = time.perf_counter()
    maker = FrameMaker(sc)
    t_setup = time.perf_counter() - t0
    maker.pair(idx[0])  # warm-up
    t0 = time.perf_counter()
    for i in idx:
        maker.pair(i)
    single = (time.perf_counter() - t0) / n

    workers = args.workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    t_first = None
    for _ in ordered_map(sc, _render_task, idx, workers, local=lambda m, i: m.pair(i)):
        t_first = t_first or time.perf_counter()
    t_end = time.perf_counter()
    pool_total = t_end - t0
    steady = (t_end - t_first) / max(n - 1, 1)

    w, h = maker.renderer.rig.left.size_px
    print(f"scenario {args.scenario}: {w}x{h} stereo, {n} frame pairs")
    print(f"  renderer set-up (textures, ray grids): {t_setup:.2f} s")
    print(f"  single process, 1 thread: {single:.3f} s/pair")
    print(f"  pool of {workers}: {steady:.3f} s/pair after the first frame; "
          f"{pool_total / n:.3f} s/pair including pool start ({pool_total:.2f} s total)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
