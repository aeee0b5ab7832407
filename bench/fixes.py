"""Cost of the fixes stage alone (FixMaker.frame_fixes), robust to a loaded machine.

    python bench/fixes.py [--repeats R] [--frames N] [--observations FILE]

The observations every frame of the simulated thesis docking hands the FixMaker (the
pipeline run once with ROI tracking on, as `vispos run` makes them) are replayed into a
fresh FixMaker ``--repeats`` times (default 7); per frame the fastest of the repeats
counts (another process's time slice only ever adds), and the table gives the sum over
frames divided by the frames (ms per stereo frame) and the median frame, with the same
per part: mono (FixMaker.mono_fixes; mono_fix in code before it), stereo (stereo_fixes), multi (multi_fix, of it the
Levenberg-Marquardt solves and multi_covariance), and the rest (checks, duplicates,
disambiguation, records). One core (cv2 threads 1). ``--observations FILE``: keep the
recorded observations there (pickle) and read them from there when it exists, so two
versions of the code are timed on the same input (run each, back to back).
"""

from __future__ import annotations

import argparse
import pickle
import statistics
import time
from pathlib import Path

import cv2

PARTS = ("mono_fixes", "stereo_fixes", "multi_fix", "levenberg_marquardt", "multi_covariance")


def record(n_frames: int | None) -> list[tuple]:
    """(obs_left, obs_right, t_left_s, t_right_s, frame_index) of each thesis frame."""
    from vispos.config import builtin_config_path, load_config
    from vispos.pipeline import Pipeline
    from vispos.simulator import load_scenario, render_frame
    from vispos.simulator.frames import FrameMaker

    sc = load_scenario("thesis")
    maker = FrameMaker(sc)
    cfg = load_config(builtin_config_path("thesis"))
    cfg = cfg.model_copy(update={"tracking": cfg.tracking.model_copy(update={"enabled": True})})
    p = Pipeline(cfg, None)
    calls = []
    inner = p.fixmaker.frame_fixes

    def keep(*args):
        calls.append(args)
        return inner(*args)

    p.fixmaker.frame_fixes = keep
    for i in range(sc.n_frames if n_frames is None else min(n_frames, sc.n_frames)):
        p.step(render_frame(sc, i, maker))
    return calls


def time_fixes(calls: list[tuple], repeats: int) -> dict[str, list[float]]:
    """Per part, per frame the fastest of ``repeats`` replays (s)."""
    import vispos.fixes.maker as maker_module
    from vispos.config import builtin_config_path, load_config
    from vispos.fixes.maker import FixMaker, FixSettings
    from vispos.geometry import Rig

    cfg = load_config(builtin_config_path("thesis"))
    best = {k: [float("inf")] * len(calls) for k in ("total",) + PARTS}
    for _ in range(repeats):
        fm = FixMaker(Rig.from_config(cfg), FixSettings.from_config(cfg))
        acc = dict.fromkeys(PARTS, 0.0)
        restore = []
        for name in PARTS:
            owner = fm if hasattr(fm, name) else maker_module
            attr = name
            if name == "mono_fixes" and not hasattr(fm, name):
                owner, attr = fm, "mono_fix"  # code from before the mono fixes were stacked
            fn = getattr(owner, attr)

            def timed(*a, _fn=fn, _name=name, _acc=acc, **k):
                t0 = time.perf_counter()
                try:
                    return _fn(*a, **k)
                finally:
                    _acc[_name] += time.perf_counter() - t0

            if owner is maker_module:
                restore.append((attr, fn))
            setattr(owner, attr, timed)
        try:
            for i, args in enumerate(calls):
                for k in acc:
                    acc[k] = 0.0
                t0 = time.perf_counter()
                fm.frame_fixes(*args)
                dt = time.perf_counter() - t0
                if dt < best["total"][i]:
                    best["total"][i] = dt
                    for k in PARTS:
                        best[k][i] = acc[k]
        finally:
            for name, fn in restore:
                setattr(maker_module, name, fn)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--frames", type=int, help="thesis frames to use (default: all 175)")
    ap.add_argument("--observations", help="pickle of the recorded observations (read if it exists)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    path = Path(args.observations) if args.observations else None
    if path is not None and path.exists():
        calls = pickle.loads(path.read_bytes())[:args.frames]
    else:
        calls = record(args.frames)
        if path is not None:
            path.write_bytes(pickle.dumps(calls))
    best = time_fixes(calls, args.repeats)
    n = len(calls)
    print(f"fixes stage, simulated thesis docking, {n} frames, fastest of {args.repeats} "
          "replays per frame, one core; ms per stereo frame (mean over frames / median frame)")
    rest = [t - m - s - u for t, m, s, u in zip(best["total"], best["mono_fixes"], best["stereo_fixes"],
                                                best["multi_fix"], strict=True)]
    for name, v in [(k, best[k]) for k in ("total",) + PARTS] + [("rest", rest)]:
        print(f"  {name:22}{1000 * sum(v) / n:8.3f}{1000 * statistics.median(v):8.3f}")


if __name__ == "__main__":
    main()
