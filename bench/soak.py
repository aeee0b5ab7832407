"""Soak: `vispos daemon` for N minutes on a looping simulated 1280x1024 stereo source.

    python bench/soak.py [--minutes 10] [--fps 8] [--scenario short] [--vision-threads 1]
                         [--sample-s 10] [--rotate-s 180] [--png FILE]

The daemon runs with the recording's attitude, MAVLink and NMEA out (to local sinks) and its
logs rotating every ``--rotate-s``. Every ``--sample-s`` one row: uptime, RSS, open files,
threads, capture -> MAVLink latency p99, processed fps (and a PNG of them with ``--png``).
Prints, at the start (after --warmup-s) and the end: camera and processed fps, frames
dropped (queue, late, vision overload), capture -> MAVLink latency median/p99, RSS; then
RSS growth after the first 5 minutes (goal < 5 %), open files and threads first -> last
(goal: flat) and the SIGTERM stop time (goal < 2 s).
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from daemon_run import DaemonRun, counts, retimed, rss_mb, simulated_recording, workdir


def _proc_counts(pid: int) -> tuple[int, int]:
    """(open files, threads) of a process (Linux /proc)."""
    fds = len(list(Path(f"/proc/{pid}/fd").iterdir()))
    threads = next(int(line.split()[1]) for line in Path(f"/proc/{pid}/status").read_text().splitlines()
                   if line.startswith("Threads:"))
    return fds, threads


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--fps", type=float, default=8.0,
                    help="camera rate the recording is re-timed to (default 8: the seed rig acquires 8-9)")
    ap.add_argument("--scenario", default="short", help="simulated scenario (default short)")
    ap.add_argument("--vision-threads", type=int, default=1)
    ap.add_argument("--warmup-s", type=float, default=20.0)
    ap.add_argument("--keep", action="store_true", help="keep the work directory (logs, status)")
    ap.add_argument("--sample-s", type=float, default=10.0, help="seconds between the sampled rows")
    ap.add_argument("--rotate-s", type=float, default=180.0, help="log rotation age (daemon.logs.max_file_age_s)")
    ap.add_argument("--png", default=None, help="write the sampled series as a PNG")
    args = ap.parse_args()

    work = workdir()
    rec = retimed(simulated_recording(work, args.scenario), args.fps, work)
    run = DaemonRun(rec, work, args.vision_threads, nmea=True,
                    daemon_extra={"logs": {"max_file_age_s": args.rotate_s, "keep_files": 5}})
    run.wait_ready()
    run.sleep(args.warmup_s)
    s0 = run.status()
    c0, rss0, t0 = counts(s0), rss_mb(run.proc.pid), time.time()
    print(f"soak: {args.minutes:g} min at {args.fps:g} fps stereo 1280x1024 ({args.scenario}, "
          f"looping), vision threads {args.vision_threads}; work dir {work}")
    _row("start", s0, rss0)
    end = t0 + args.minutes * 60.0
    samples = []
    print(f"  {'up s':>7} {'RSS MB':>7} {'files':>6} {'threads':>7} {'p99 ms':>7} {'fps':>5}")
    while time.time() < end:
        run.sleep(min(args.sample_s, max(end - time.time(), 0.0)))
        if run.proc.poll() is not None:
            print("daemon died:", (work / "daemon.out").read_text()[-2000:])
            return 1
        st = run.status() or {}
        fds, threads = _proc_counts(run.proc.pid)
        p99 = (st.get("latency_s", {}).get("capture_to_message", {}) or {}).get("p99") or float("nan")
        row = (time.time() - t0, rss_mb(run.proc.pid), fds, threads, 1000 * p99,
               st.get("frames", {}).get("fps", float("nan")))
        samples.append(row)
        print(f"  {row[0]:7.0f} {row[1]:7.1f} {row[2]:6d} {row[3]:7d} {row[4]:7.0f} {row[5]:5.1f}", flush=True)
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
    after5 = [r for r in samples if r[0] >= 300.0]
    if len(after5) >= 2:
        print(f"after the first 5 minutes: RSS {after5[0][1]:.1f} -> {after5[-1][1]:.1f} MB "
              f"({100.0 * (after5[-1][1] - after5[0][1]) / after5[0][1]:+.2f} %, goal < 5 %), "
              f"open files {after5[0][2]} -> {after5[-1][2]}, threads {after5[0][3]} -> {after5[-1][3]}, "
              f"latency p99 {after5[0][4]:.0f} -> {after5[-1][4]:.0f} ms")
    logs = s1.get("logs", {})
    print(f"logs: {logs.get('rotations')} rotations; NMEA datagrams received "
          f"{getattr(run, 'nmea_datagrams', 0)}; attitude samples to the filter "
          f"{s1.get('attitude', {}).get('samples')}")
    if args.png and samples:
        _plot(samples, args.png)
    rc, stop_s = run.stop()
    print(f"SIGTERM: rc {rc}, stopped in {stop_s:.2f} s (goal < 2 s)")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0 if rc == 0 else 1


def _plot(samples, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = [r[0] / 60.0 for r in samples]
    fig, axes = plt.subplots(4, 1, figsize=(8, 8), sharex=True)
    for ax, k, label in zip(axes, (1, 2, 3, 4), ("RSS (MB)", "open files", "threads",
                                                 "latency p99 (ms)"), strict=True):
        ax.plot(t, [r[k] for r in samples], ".-")
        ax.set_ylabel(label)
    axes[-1].set_xlabel("minutes")
    fig.suptitle("vispos daemon soak")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    print(f"plot: {path}")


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
