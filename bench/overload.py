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

``--nmea-stalled``: instead, a NMEA reader that never reads. The daemon at ``--nmea-fps``
(10) with MAVLink out and NMEA on a TCP server (``tcp-server:127.0.0.1:PORT``, the chart
plotters' URL) and two clients: one that reads everything, one that connects and never
reads. Run three times, the same length (``--nmea-seconds`` after 10 s of warm-up): the
stalled client's receive buffer as the system gives it (Linux grows it while nothing is
read, up to net.ipv4.tcp_rmem's maximum, so that client's kernel takes what is sent for a
long time before the server sees a stall), set to ``--nmea-rcvbuf`` (4096: a small
device's), and no stalled client. Every
``--sample-s`` one row: time since the clients connected, RSS, capture -> MAVLink latency
median / p99, MAVLink datagrams per second and the longest gap between two (a paused
output shows as a gap), NMEA sentences per second at the reading client, the server's
clients connected / dropped (the status's ``outputs.nmea``) and the bytes waiting unread in
the stalled client's socket. Then per run: the latency, the output stage's p99 and max (both
bridges' writes per estimate), when the stalled client was dropped (the warning in
events.log) and what it had been sent by then.
"""

from __future__ import annotations

import argparse
import calendar
import fcntl
import select
import shutil
import socket
import struct
import termios
import threading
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


# -- a NMEA reader that never reads (--nmea-stalled) -------------------------------------


class _WatchedRun(DaemonRun):
    """A DaemonRun whose MAVLink sink a thread of its own reads, noting each datagram's
    arrival: a pause of the output thread shows as a gap."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.arrivals: list[float] = []
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._read, daemon=True)
        self._thread.start()

    def _read(self) -> None:
        while not self._done.is_set():
            if not select.select([self.sink], [], [], 0.1)[0]:
                continue
            while True:
                try:
                    self.sink.recv(65535)
                except BlockingIOError:
                    break
                self.arrivals.append(time.monotonic())
                self.messages += 1

    def drain(self) -> None:  # the thread reads the sink
        pass

    def stop(self) -> tuple[int, float]:
        self._done.set()
        self._thread.join(2.0)
        return super().stop()

    def longest_gap_s(self, t0: float, t1: float) -> float:
        """The longest time without a MAVLink datagram within [t0, t1]."""
        ts = [t0] + [t for t in self.arrivals if t0 < t <= t1] + [t1]
        return max(b - a for a, b in zip(ts, ts[1:], strict=False))


class _NmeaReader(threading.Thread):
    """A client of the daemon's NMEA TCP server that reads everything as it comes."""

    def __init__(self, port: int):
        super().__init__(daemon=True)
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5.0)
        self.sock.settimeout(0.2)
        self.chunks: list[tuple[float, int]] = []  # (arrival, sentences ended in the chunk)
        self.bytes = 0
        self.closed_by_server = False
        self._done = threading.Event()

    def run(self) -> None:
        while not self._done.is_set():
            try:
                chunk = self.sock.recv(65536)
            except TimeoutError:
                continue
            except OSError:
                self.closed_by_server = True
                return
            if not chunk:
                self.closed_by_server = True
                return
            self.bytes += len(chunk)
            self.chunks.append((time.monotonic(), chunk.count(b"\n")))

    def sentences(self, t0: float, t1: float) -> int:
        return sum(n for t, n in list(self.chunks) if t0 < t <= t1)

    def close(self) -> None:
        self._done.set()
        self.join(1.0)
        self.sock.close()


def _unread_bytes(sock: socket.socket) -> int:
    """Bytes in a socket's receive queue (FIONREAD): what the stalled client has not read."""
    return struct.unpack("i", fcntl.ioctl(sock.fileno(), termios.FIONREAD, b"\0" * 4))[0]


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _drop_warnings(log_dir) -> list[tuple[float, str]]:
    """(UNIX time, message) of each "dropped client" warning in events.log."""
    out = []
    path = log_dir / "events.log"
    for line in path.read_text().splitlines() if path.is_file() else []:
        if "dropped client" in line:
            stamp, _, msg = line.partition(" ")
            day, _, ms = stamp.rstrip("Z").partition(".")
            t = calendar.timegm(time.strptime(day, "%Y-%m-%dT%H:%M:%S")) + int(ms or 0) / 1000
            out.append((t, msg.split(" ", 1)[1]))
    return out


def _nmea_run(rec, work, stalled: bool, args, rcvbuf: int | None = None) -> dict:
    work.mkdir()
    port = _free_tcp_port()
    run = _WatchedRun(rec, work, args.vision_threads, nmea_url=f"tcp-server:127.0.0.1:{port}")
    good = stuck = None
    try:
        run.wait_ready()
        good = _NmeaReader(port)
        good.start()
        if stalled:  # connects, never reads; its receive buffer the system's or rcvbuf
            stuck = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            if rcvbuf:
                stuck.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            stuck.settimeout(5.0)
            stuck.connect(("127.0.0.1", port))
        t_conn, wall_conn = time.monotonic(), time.time()
        run.sleep(10.0)
        t0 = tp = time.monotonic()
        sent0 = run.status()["outputs"]
        print(f"  {'t s':>5} {'RSS MB':>7} {'lat med':>7} {'p99 ms':>6} {'MAV/s':>6} "
              f"{'gap ms':>6} {'NMEA/s':>6} {'clients':>7} {'dropped':>7} {'unread kB':>9}")
        rows = []
        while time.monotonic() < t0 + args.nmea_seconds:
            run.sleep(min(args.sample_s, max(t0 + args.nmea_seconds - time.monotonic(), 0.0)))
            if run.proc.poll() is not None:
                raise SystemExit(f"daemon died: {(work / 'daemon.out').read_text()[-2000:]}")
            s, now = run.status(), time.monotonic()
            lat, o = s["latency_s"]["capture_to_message"], s["outputs"]["nmea"]
            row = {"t": now - t_conn, "rss": rss_mb(run.proc.pid),
                   "med": 1000 * (lat["median"] or 0), "p99": 1000 * (lat["p99"] or 0),
                   "mav": sum(tp < t <= now for t in run.arrivals) / (now - tp),
                   "gap": 1000 * run.longest_gap_s(tp, now),
                   "nmea": good.sentences(tp, now) / (now - tp), "clients": o["clients"],
                   "dropped": o["clients_dropped"],
                   "unread": _unread_bytes(stuck) / 1000 if stuck else 0.0}
            rows.append(row)
            print(f"  {row['t']:5.0f} {row['rss']:7.1f} {row['med']:7.0f} {row['p99']:6.0f} "
                  f"{row['mav']:6.1f} {row['gap']:6.0f} {row['nmea']:6.1f} {row['clients']:7d} "
                  f"{row['dropped']:7d} {row['unread']:9.1f}", flush=True)
            tp = now
        s1, t1 = run.status(), time.monotonic()
        unread = _unread_bytes(stuck) if stuck else 0
        good_closed = good.closed_by_server  # before the stop closes the server
    finally:
        rc, _ = run.stop()
        for c in (good, stuck):
            if c is not None:
                c.close()
    span = t1 - t0
    o1, lat1, out_stage = s1["outputs"], s1["latency_s"]["capture_to_message"], s1["stages_s"]["output"]
    drops = [(t - wall_conn, m) for t, m in _drop_warnings(work / "logs")]
    res = {"p99": 1000 * lat1["p99"], "med": 1000 * lat1["median"], "n": lat1["n"],
           "rss0": rows[0]["rss"], "rss1": rows[-1]["rss"], "gap": 1000 * run.longest_gap_s(t0, t1),
           "mav_rate": sum(t0 < t <= t1 for t in run.arrivals) / span,
           "nmea_rate": good.sentences(t0, t1) / span, "good_closed": good_closed,
           "good_bytes": good.bytes, "clients": o1["nmea"]["clients"],
           "accepted": o1["nmea"]["clients_accepted"], "dropped": o1["nmea"]["clients_dropped"],
           "last": o1["nmea"]["last_client_dropped"], "drops": drops, "unread": unread,
           "out_p99": 1000 * out_stage["p99"], "out_max": 1000 * out_stage["max"],
           "mav_sent": o1["mavlink"]["sent"] - sent0["mavlink"]["sent"],
           "nmea_sent": o1["nmea"]["sent"] - sent0["nmea"]["sent"], "span": span, "rc": rc}
    print(f"  over {span:.0f} s: capture -> MAVLink latency median {res['med']:.0f} ms, p99 "
          f"{res['p99']:.0f} ms ({res['n']} messages); the output stage (both bridges' writes "
          f"per estimate) p99 {res['out_p99']:.2f} ms, max {res['out_max']:.2f} ms; "
          f"{res['mav_sent']} estimates sent as MAVLink, {res['mav_rate']:.1f} datagrams/s, the "
          f"longest gap {res['gap']:.0f} ms; RSS {res['rss0']:.1f} -> {res['rss1']:.1f} MB")
    print(f"  NMEA: {res['nmea_sent']} estimates sent, the reading client got "
          f"{res['nmea_rate']:.1f} sentences/s ({res['good_bytes'] / 1000:.0f} kB in all since "
          f"it connected), {'dropped' if res['good_closed'] else 'connected throughout'}; "
          f"server: {res['accepted']} clients accepted, {res['dropped']} dropped, "
          f"{res['clients']} connected at the end")
    for t, m in drops:
        print(f"  dropped {t:.1f} s after connecting: {m}")
    if stalled:
        print(f"  the stalled client's socket holds {unread / 1000:.1f} kB it never read"
              + ("" if drops else f"; not dropped within {span + 10:.0f} s"))
    return res


def _nmea_stalled(work, sim, args) -> None:
    rec = retimed(sim, args.nmea_fps, work)
    print(f"NMEA on a TCP server, cameras at {args.nmea_fps:g} fps, NMEA at most "
          f"10 sets/s (outputs.nmea.max_rate_hz), MAVLink to a UDP sink")
    cases = [("system", "one client reading, one connected and never reading (its receive "
                        "buffer the system's)", True, None),
             ("small", f"the same, the stalled client's SO_RCVBUF {args.nmea_rcvbuf} (a small "
                       f"device's)", True, args.nmea_rcvbuf),
             ("none", "one client reading, no stalled client", False, None)]
    order = args.nmea_cases.split(",")
    cases = sorted((c for c in cases if c[0] in order), key=lambda c: order.index(c[0]))
    res = {}
    for n, (key, what, stalled, rcvbuf) in enumerate(cases):
        print(what)
        res[key] = _nmea_run(rec, work / f"nmea{n}", stalled, args, rcvbuf)
    print("stalled client's buffer: " + " / ".join(res))
    for name, k, fmt in (("capture -> MAVLink p99 ms", "p99", ".0f"),
                         ("capture -> MAVLink median ms", "med", ".0f"),
                         ("longest MAVLink gap ms", "gap", ".0f"),
                         ("output stage max ms", "out_max", ".2f"),
                         ("reading client sentences/s", "nmea_rate", ".1f"),
                         ("RSS at the end MB", "rss1", ".1f"),
                         ("clients dropped", "dropped", "d")):
        print(f"  {name:30} " + " / ".join(format(res[c][k], fmt) for c in res))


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
    ap.add_argument("--nmea-stalled", action="store_true",
                    help="instead: NMEA on a TCP server with a client that never reads")
    ap.add_argument("--nmea-fps", type=float, default=10.0, help="camera rate for --nmea-stalled")
    ap.add_argument("--nmea-cases", default="system,small,none",
                    help="--nmea-stalled runs, in this order: system (the stalled client's "
                         "receive buffer the system's), small (--nmea-rcvbuf), none")
    ap.add_argument("--nmea-rcvbuf", type=int, default=4096,
                    help="the second stalled client's SO_RCVBUF (default 4096)")
    ap.add_argument("--nmea-seconds", type=float, default=120.0,
                    help="per --nmea-stalled run, after 10 s warm-up (default 120)")
    args = ap.parse_args()

    work = workdir()
    sim = simulated_recording(work, args.scenario)
    if args.nmea_stalled:
        _nmea_stalled(work, sim, args)
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
        return 0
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
