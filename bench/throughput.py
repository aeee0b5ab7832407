"""Highest sustained 1280x1024 stereo rate of `vispos daemon` on this machine.

    python bench/throughput.py [--rates 5,8,10,12,15,20] [--seconds 20] [--vision-threads 1]
                               [--background-search auto|inline|thread] [--all-rates]

For each camera rate (ascending) the simulated recording is re-timed to it and played
live, looping; a rate is *sustained* when at most 2 % of the stereo captures are lost
(not processed as stereo pairs: skipped late, queue or vision overload, unpaired)
and at most 2 % of the estimates are withheld as stale
(older than daemon.max_output_latency_s). Stops at the first rate that is not (``--all-rates``:
goes on). Prints per rate: processed fps, losses, latency median/p99, vision's median and p99,
the p99 of the waits of a frame for a busy vision thread and then for the filter (the status
file's ``stages_s.vision_wait`` / ``filter_wait``: where the latency's tail is queueing, the
cameras are faster than vision on this machine), and the highest sustained rate.

Beside each row, ``bare ms``: bare ``detectMarkers(left) + detectMarkers(right)`` on up to 100
of the recording's frames (median ms a stereo frame, one core, in this process), just before
that row's daemon starts and just after it stops: the machine's speed then. The latency's p99
is a threshold, not a slope (the slowest frames' vision under the time between frames or
not), so rows from different hours compare only with their bare figure beside them.

The default ``--scenario short`` is 15 frames: looped, it jumps back to its start twice a
second at 30 fps, and each jump is searched whole (the ROI tracker's markers are not where
they were), so 7 % of its frames carry a full-frame search and its p99 is theirs.
``--scenario thesis`` (the 175-frame docking) jumps once in 6 s at 30 fps: the fairer
latency figure.
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import time
from collections.abc import Callable
from typing import get_args

import cv2
from bench_inputs import bare_stereo_detect
from daemon_run import DaemonRun, counts, retimed, simulated_recording, workdir

from vispos.daemon.config import DaemonConfig

BARE_FRAMES = 100


def bare_detection(rec) -> Callable[[], float]:
    """A call giving bare ArUco detection's median ms per stereo frame on ``BARE_FRAMES`` of
    ``rec``'s frames (images decoded once, here), one core."""
    from vispos.config import load_config
    from vispos.io.sources import RecordingSource

    frames = [f for f in RecordingSource(rec) if f.error is None]
    frames = frames[::max(1, len(frames) // BARE_FRAMES)][:BARE_FRAMES]
    detect = bare_stereo_detect(load_config(rec / "rig.json"))

    def measure() -> float:
        prev = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            times = []
            for f in frames:
                t0 = time.perf_counter()
                detect(f)
                times.append(time.perf_counter() - t0)
        finally:
            cv2.setNumThreads(prev)
        return 1000.0 * statistics.median(times)
    return measure


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rates", default="5,8,10,12,15,20", help="camera rates to try (fps)")
    ap.add_argument("--seconds", type=float, default=20.0, help="measured seconds per rate")
    ap.add_argument("--warmup-s", type=float, default=5.0)
    ap.add_argument("--vision-threads", type=int, default=1)
    ap.add_argument("--background-search", choices=("auto", "inline", "thread"), default="auto",
                    help="tracking.background_search (auto: thread, the daemon's default)")
    ap.add_argument("--camera-processes", default="auto",
                    help="daemon.camera_processes, or several comma-separated (off,on): each "
                         "rate is measured with each, one after the other")
    ap.add_argument("--scenario", default="short")
    ap.add_argument("--keep", action="store_true", help="keep the work directory (logs, status)")
    ap.add_argument("--all-rates", action="store_true",
                    help="measure every rate, not only up to the first that is not sustained")
    args = ap.parse_args()
    work = workdir()
    rec = simulated_recording(work, args.scenario)
    bare_ms = bare_detection(rec)
    print(f"throughput: 1280x1024 stereo, {os.cpu_count()} cores (load average "
          f"{os.getloadavg()[0]:.1f}), vision threads {args.vision_threads}, background search "
          f"{args.background_search}, "
          f"{args.seconds:g} s per rate")
    modes = args.camera_processes.split(",")
    choices = get_args(DaemonConfig.model_fields["camera_processes"].annotation)
    bad = [m for m in modes if m not in choices]
    if bad:
        ap.error(f"--camera-processes: {bad[0]!r} is not one of {', '.join(choices)}")
    print(f"{'camera fps':>10}{'processes':>10}{'processed':>11}{'lost %':>8}{'stale':>7}"
          f"{'lat med ms':>11}{'lat p99 ms':>11}{'vision ms':>10}{'p99':>6}"
          f"{'waits p99 ms':>13}{'bare ms':>9}  sustained")
    best = None
    failed = False
    runs = [(float(r), m) for r in args.rates.split(",") for m in modes]
    for k, (rate, mode) in enumerate(runs):
        wd = work / f"r{rate:g}_{mode}_{k}"
        wd.mkdir()
        bare_before = bare_ms()
        run = DaemonRun(retimed(rec, rate, work), wd, args.vision_threads,
                        daemon_extra={"camera_processes": mode},
                        config_extra={"tracking": {"background_search": args.background_search}})
        run.wait_ready()
        run.sleep(args.warmup_s)
        s0 = run.status()
        run.sleep(args.seconds)
        s1 = run.status()
        run.stop()
        bare = f"{bare_before:.0f}/{bare_ms():.0f}"
        c0, c1 = counts(s0), counts(s1)
        d = {k: c1[k] - c0[k] for k in c0}
        span = s1["updated_unix_s"] - s0["updated_unix_s"]
        offered = span * rate
        lost_pct = max(0.0, 100.0 * (1.0 - d["stereo"] / offered))
        lat = s1["latency_s"]["capture_to_message"]
        stale_pct = 100.0 * d["stale"] / max(1, d["estimates"])
        ok = lost_pct <= 2.0 and stale_pct <= 2.0
        st = s1["stages_s"]
        waits = "/".join(f"{1000 * (st[k]['p99'] or 0):.0f}" for k in ("vision_wait", "filter_wait"))
        print(f"{rate:>10g}{mode:>10}{d['stereo'] / span:>11.2f}{lost_pct:>8.2f}{d['stale']:>7}"
              f"{1000 * (lat['median'] or 0):>11.0f}{1000 * (lat['p99'] or 0):>11.0f}"
              f"{1000 * (st['vision']['median'] or 0):>10.0f}{1000 * (st['vision']['p99'] or 0):>6.0f}"
              f"{waits:>13}{bare:>9}  {'yes' if ok else 'no'}", flush=True)
        if not ok and not args.all_rates:
            break
        failed = failed or not ok
        if not failed:
            best = rate
    print(f"highest sustained stereo rate: {best if best is not None else 'none'} fps "
          f"(seed camera acquires 8-9 fps)")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
