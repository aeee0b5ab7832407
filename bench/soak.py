"""Soak: `vispos daemon` for N minutes on a looping simulated 1280x1024 stereo source.

    python bench/soak.py [--minutes 10] [--fps 8] [--scenario short] [--vision-threads 1]

Prints, at the start (after --warmup-s) and the end: camera and processed fps, frames
dropped (queue, late, vision overload), capture -> MAVLink latency median/p99, RSS; then
RSS growth (goal < 5 %) and the SIGTERM stop time (goal < 2 s).
"""

from __future__ import annotations

import argparse
import shutil
import time

from daemon_run import DaemonRun, counts, retimed, rss_mb, simulated_recording, workdir


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=8.0,
                    help="camera rate the recording is re-timed to (default 8: the seed rig acquires 8-9)")
    ap.add_argument("--scenario", default="short", help="simulated scenario (default short)")
    ap.add_argument("--vision-threads", type=int, default=1)
    ap.add_argument("--warmup-s", type=float, default=20.0)
    ap.add_argument("--keep", action="store_true", help="keep the work directory (logs, status)")
    args = ap.parse_args()

    work = workdir()
    rec = retimed(simulated_recording(work, args.scenario), args.fps, work)
    run = DaemonRun(rec, work, args.vision_threads)
    run.wait_ready()
    run.sleep(args.warmup_s)
    s0 = run.status()
    c0, rss0, t0 = counts(s0), rss_mb(run.proc.pid), time.time()
    print(f"soak: {args.minutes:g} min at {args.fps:g} fps stereo 1280x1024 ({args.scenario}, "
          f"looping), vision threads {args.vision_threads}; work dir {work}")
    _row("start", s0, rss0)
    end = t0 + args.minutes * 60.0
    while time.time() < end:
        run.sleep(min(30.0, end - time.time()))
        if run.proc.poll() is not None:
            print("daemon died:", (work / "daemon.out").read_text()[-2000:])
            return 1
    s1 = run.status()
    c1, rss1, t1 = counts(s1), rss_mb(run.proc.pid), time.time()
    _row("end", s1, rss1)
    d = {k: c1[k] - c0[k] for k in c0}
    span = t1 - t0
    offered = span * args.fps
    print(f"over {span:.0f} s at {args.fps:g} fps: {offered:.0f} stereo captures offered; per camera "
          f"{d['camera_frames']:.0f} read, {d['late_skipped']:.0f} skipped late (reader behind), "
          f"{d['queue_dropped']:.0f} dropped (queue full); {d['stereo']} stereo + {d['mono']} mono "
          f"frames processed ({d['stereo'] / span:.2f} stereo fps), {d['overload_dropped']} "
          f"dropped (vision overloaded); {d['estimates']} estimates, {d['sent']} sent, "
          f"{d['stale']} withheld as stale; {run.messages} MAVLink datagrams received")
    print(f"lost: {100.0 * (1.0 - d['stereo'] / offered):.1f} % of the stereo captures were not "
          f"processed as stereo pairs")
    print(f"RSS {rss0:.1f} MB -> {rss1:.1f} MB: {100.0 * (rss1 - rss0) / rss0:+.2f} % "
          f"(goal < 5 %)")
    rc, stop_s = run.stop()
    print(f"SIGTERM: rc {rc}, stopped in {stop_s:.2f} s (goal < 2 s)")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if rc == 0 else 1


def _row(label: str, s: dict, rss: float) -> None:
    lat = s["latency_s"]["capture_to_message"]
    st = s["stages_s"]
    cams = ", ".join(f"{n} {c['fps']:.1f} fps" for n, c in s["cameras"].items())
    print(f"  {label:5}: up {s['uptime_s']:.0f} s, cameras {cams}, processed "
          f"{s['frames']['fps']:.1f} fps, latency median {1000 * (lat['median'] or 0):.0f} ms "
          f"p99 {1000 * (lat['p99'] or 0):.0f} ms, vision median "
          f"{1000 * (st['vision']['median'] or 0):.0f} ms, filter {s['filter']['status']}, "
          f"RSS {rss:.1f} MB")


if __name__ == "__main__":
    raise SystemExit(main())
