"""Overload: `vispos daemon` with camera frames arriving faster than vision can take them.

    python bench/overload.py [--factors 0.5,2] [--seconds 60] [--tries 3] [--vision-fps F]
                             [--vision-threads 1] [--scenario thesis] [--sample-s 5]

The rate vision can take frames at is not one number here: reading the cameras' images
shares the cores with it, more so the faster they come, and it varies from run to run.
So the largest factor (2: frames twice as fast as vision takes them) runs first, the
daemon on the looping simulated 1280x1024 stereo recording (raw PGM images, as a camera
delivers them), MAVLink out to a local sink, for ``--seconds`` after 10 s of warm-up,
with the cameras at a first guess (2 x 0.55 x the unloaded rate: 1 / the median vision
time at 5 fps); while the cameras gave more than 5 % off 2 x what vision took in the run,
it runs again (``--tries``, 3 at most) at 2 x that. What vision took in the run kept
is the vision rate, and the smaller factors run at factor x that (0.5: the same daemon
not overloaded, for comparison). ``--vision-fps F``: one run per factor at factor x F.

Every ``--sample-s`` one row: uptime, RSS, capture -> MAVLink latency median and p99 (the
daemon's, over its last 2000 messages), frames processed per second, frames dropped in the
window (vision overloaded / camera queue full / read late) and the frames waiting for
vision and for the filter. Then per factor: frames read, paired, processed and dropped by
reason (paired = processed + dropped), the latency and RSS of the first and last rows
(flat: no queue grows) and the frames re-stamped by the frame-time check (0: the drops are
not taken for clock jumps).
"""

from __future__ import annotations

import argparse
import shutil
import time

from daemon_run import DaemonRun, retimed, rss_mb, simulated_recording, workdir

UNDER_LOAD = 0.55  # first guess: vision's rate with frames coming fast / its rate unloaded
TOLERANCE = 0.05  # camera rate / rate vision took, relative to the factor asked for


def _counts(s: dict) -> dict:
    cams = list(s["cameras"].values())
    fr = s["frames"]
    return {"read": sum(c["frames"] for c in cams) / len(cams),
            "queue": sum(c["dropped"] for c in cams) / len(cams),
            "late": sum(c["skipped_late"] for c in cams) / len(cams),
            "overload": fr["dropped_overload"], "stereo": fr["stereo"],
            "processed": fr["stereo"] + fr["mono_left"] + fr["mono_right"] + fr["bad"],
            "paired": fr["paired"], "restamped": fr.get("restamped", 0)}


def _unloaded_vision_fps(work, sim, threads: int) -> float:
    """1 / the median vision time per stereo frame with the cameras at 5 fps."""
    (work / "unloaded").mkdir()
    run = DaemonRun(retimed(sim, 5.0, work), work / "unloaded", threads)
    try:
        run.wait_ready()
        run.sleep(15.0)
        return 1.0 / run.status()["stages_s"]["vision"]["median"]
    finally:
        run.stop()


def _overloaded(rec, work, fps: float, args) -> dict:
    work.mkdir()
    run = DaemonRun(rec, work, args.vision_threads)
    run.wait_ready()
    run.sleep(10.0)
    s0 = run.status()
    c0, t0 = _counts(s0), time.time()
    rows = []
    print(f"  {'up s':>6} {'RSS MB':>7} {'lat med':>7} {'p99 ms':>7} {'proc/s':>6} "
          f"{'overload':>8} {'queue':>5} {'late':>5} {'in vis':>6} {'in filt':>7}")
    prev, tp = c0, t0
    while time.time() < t0 + args.seconds:
        run.sleep(min(args.sample_s, max(t0 + args.seconds - time.time(), 0.0)))
        if run.proc.poll() is not None:
            raise SystemExit(f"daemon died: {(work / 'daemon.out').read_text()[-2000:]}")
        s, now = run.status(), time.time()
        c = _counts(s)
        lat = s["latency_s"]["capture_to_message"]
        row = {"t": now - t0, "rss": rss_mb(run.proc.pid), "med": 1000 * (lat["median"] or 0),
               "p99": 1000 * (lat["p99"] or 0),
               "fps": (c["processed"] - prev["processed"]) / (now - tp),
               **{k: c[k] - prev[k] for k in ("overload", "queue", "late")},
               "in_vision": s["frames"]["in_vision"], "in_filter": s["frames"].get("in_filter", 0)}
        rows.append(row)
        print(f"  {row['t']:6.0f} {row['rss']:7.1f} {row['med']:7.0f} {row['p99']:7.0f} "
              f"{row['fps']:6.1f} {row['overload']:8.0f} {row['queue']:5.0f} {row['late']:5.0f} "
              f"{row['in_vision']:6d} {row['in_filter']:7d}", flush=True)
        prev, tp = c, now
    s1 = run.status()
    c1, span = _counts(s1), time.time() - t0
    rc, _ = run.stop()
    d = {k: c1[k] - c0[k] for k in c0}
    offered = span * fps
    print(f"  over {span:.0f} s at {fps:.1f} fps: {offered:.0f} stereo captures offered, "
          f"{d['read']:.0f} read per camera ({d['late']:.0f} skipped late: the reader behind), "
          f"{d['queue']:.0f} dropped from a camera queue, {d['paired']} paired: "
          f"{d['processed']} processed ({d['processed'] / span:.1f}/s: the cameras at "
          f"{fps * span / max(d['processed'], 1):.2f} x the rate vision took; {d['stereo']} as "
          f"stereo pairs), {d['overload']} dropped (vision overloaded; counted in the status); "
          f"{d['restamped']} re-stamped; SIGTERM rc {rc}")
    first, last = rows[0], rows[-1]
    print(f"  latency p99 {first['p99']:.0f} -> {last['p99']:.0f} ms (median {first['med']:.0f} "
          f"-> {last['med']:.0f}), RSS {first['rss']:.1f} -> {last['rss']:.1f} MB "
          f"({100 * (last['rss'] - first['rss']) / first['rss']:+.1f} %), waiting for vision at "
          f"most {max(r['in_vision'] for r in rows)}, for the filter at most "
          f"{max(r['in_filter'] for r in rows)}")
    return {"fps": fps, "rows": rows, "d": d, "span": span, "taken": d["processed"] / span}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--factors", default="0.5,2", help="camera rate / vision rate, comma-separated")
    ap.add_argument("--seconds", type=float, default=60.0, help="per factor, after 10 s warm-up")
    ap.add_argument("--vision-fps", type=float, default=None, help="skip measuring it")
    ap.add_argument("--vision-threads", type=int, default=1)
    ap.add_argument("--scenario", default="thesis",
                    help="simulated scenario (default thesis: 175 frames, a loop long enough "
                         "for the tracking to hold; short's 15 jump back every few frames)")
    ap.add_argument("--sample-s", type=float, default=5.0)
    ap.add_argument("--tries", type=int, default=3,
                    help="runs of the largest factor to reach it within 5 %% (default 3)")
    ap.add_argument("--keep", action="store_true", help="keep the work directory")
    args = ap.parse_args()

    work = workdir()
    sim = simulated_recording(work, args.scenario)
    print(f"overload: {args.scenario} re-timed, looping, stereo 1280x1024 raw; vision threads "
          f"{args.vision_threads}; work dir {work}")
    vfps = args.vision_fps
    if vfps is None:
        unloaded = _unloaded_vision_fps(work, sim, args.vision_threads)
        print(f"vision: {unloaded:.1f} stereo fps unloaded (1 / median vision time at 5 fps)")
    n = 0
    for f in sorted((float(x) for x in args.factors.split(",")), reverse=True):
        # reading the images takes about half the cores from vision at these rates: a guess
        fps = f * (vfps if vfps is not None else UNDER_LOAD * unloaded)
        for k in range(args.tries if f > 1 and vfps is None else 1):
            print(f"cameras at {fps:.1f} fps ({f:g} x the vision rate"
                  f"{'' if vfps is not None else ', a guess' if k == 0 else ', again'})")
            n += 1
            res = _overloaded(retimed(sim, round(fps, 1), work), work / f"run{n}", fps, args)
            ratio = fps / res["taken"]
            if f <= 1 or abs(ratio - f) <= TOLERANCE * f:
                break
            print(f"  {ratio:.2f} x, not {f:g} x: vision took {res['taken']:.1f}/s in this run")
            fps = f * res["taken"]
        if vfps is None:  # what vision took with frames coming faster: the vision rate
            vfps = res["taken"]
            print(f"vision rate {vfps:.1f} stereo fps (taken in this run)")
    if not args.keep:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
