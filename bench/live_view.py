"""Frame rate of a run with the live view: no viewer, a viewer that reads, one that never reads.

    python bench/live_view.py [--recording DIR --config FILE | --scenario NAME] [--repeats N]

The recording's frames are read into memory once, then the whole pipeline (vision, filter,
the two jsonl logs, no MAVLink) runs over them in each setting in turn, interleaved over N
repeats (after one warm-up round): without the live view; with it and no viewer; with a
viewer that reads everything; with a viewer that subscribes to every channel and then
never reads (a 4 kB socket receive buffer, websockets' queue of one frame). Each viewer is
tests/foxglove_ws.py in a process of its own (its decoding does not share our GIL); the
run starts once it has subscribed (what ``outputs.live_view.wait_for_viewer_s`` does).
Both image settings are measured: the defaults (every 5th frame, longer side <= 640 px,
at most 5 Hz) and a heavy one (full size, every frame, no rate limit). Printed per
setting: the median frames per second of wall clock (first frame to last, the recorder's
close not included) and CPU ms per frame (process time, all threads), their ratios to the
run without the live view, the seconds from the last frame to the end of the close,
and from the last repeat the images the live view sent and dropped and what the reading
viewer got. Default recording: data/vispos_sample_quay with config/sample_quay.yaml;
``--scenario thesis`` (175 frames, what ``./dev.sh run`` processes) is simulated once into
a temporary recording, read from disk in every run, with the scenario's config.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from bench_inputs import HERE, SAMPLE, SAMPLE_CONFIG, recording_and_config

TOPICS = ("/tf", "/pose", "/camera/left/image")


def viewer_main(url: str, mode: str) -> None:
    """The viewer process: subscribe to everything; ``read``: read until the server closes
    and print what arrived (JSON: messages and bytes per topic); ``stall``: never read."""
    # bench/ (this script's folder, first on the path) has an mcap.py: not the mcap package
    sys.path[:] = [str(HERE.parent / "tests")] + [p for p in sys.path
                                                  if Path(p or ".").resolve() != HERE]
    from foxglove_ws import Viewer

    if mode == "read":
        got = Viewer(url, set(TOPICS)).read_until_closed()
        counts: dict[str, int] = {}
        for topic, _, _ in got.messages:
            counts[topic] = counts.get(topic, 0) + 1
        print(json.dumps(counts), flush=True)
        return
    v = Viewer(url, set(TOPICS), rcvbuf_bytes=4096, max_queue=1)
    print("{}", flush=True)
    sys.stdin.read()  # until the bench closes our stdin: never a recv()
    v.close()


def run_once(cfg, frames, attitude, out: Path, live: bool, viewer: str | None):
    """One run; returns (wall s first -> last frame, CPU s, s from the last frame to the end of
    the recorder's close, its summary line, the viewer's counts)."""
    from vispos.io.mcap_out import FoxgloveRecorder
    from vispos.pipeline import Pipeline

    rec = FoxgloveRecorder(cfg, live=True) if live else None
    proc = None
    if viewer is not None:
        proc = subprocess.Popen([sys.executable, __file__, "--viewer", viewer, "--url",
                                 rec.live.url], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                text=True)
        for _ in range(600):
            if rec.live.wait_for_viewer(0.1):
                break
            if proc.poll() is not None:
                raise SystemExit(f"the viewer process ended ({proc.returncode}) unsubscribed")
        else:
            raise SystemExit("the viewer did not subscribe within 60 s")
    pipe = Pipeline(cfg, out, recorders=[rec] if rec is not None else [])
    last = [0.0]
    t0, c0 = time.perf_counter(), time.process_time()

    def progress(_):
        last[0] = time.perf_counter()

    pipe.run(frames, attitude, progress=progress)  # closes the recorder: the server stops
    cpu = time.process_time() - c0
    closing = time.perf_counter() - last[0]
    counts = None
    if proc is not None:
        if viewer == "stall":
            proc.stdin.close()
        line = proc.stdout.readline()
        counts = json.loads(line) if line.strip() else None
        proc.wait(60)
    return last[0] - t0, cpu, closing, rec.live_summary() if rec is not None else "", counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", default=str(SAMPLE))
    ap.add_argument("--config", default=str(SAMPLE_CONFIG))
    ap.add_argument("--scenario", default=None, help="simulate this scenario instead")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--viewer", choices=("read", "stall"), help=argparse.SUPPRESS)
    ap.add_argument("--url", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.viewer:
        viewer_main(args.url, args.viewer)
        return

    from vispos.config import config_with_overrides
    from vispos.io.sources import RecordingSource

    keep = tempfile.TemporaryDirectory()
    args.recording, loaded = recording_and_config(args.recording, args.config, args.scenario,
                                                  keep.name)
    base = config_with_overrides(loaded, {"outputs.live_view.port": 0})
    heavy = config_with_overrides(base, {"outputs.live_view.images.every_n_frames": 1,
                                         "outputs.live_view.images.max_side_px": 16384,
                                         "outputs.live_view.max_image_rate_hz": 1000.0})
    source = RecordingSource(args.recording)
    # a scenario's rendered frames do not fit in memory: read from disk in every run
    frames = source if args.scenario else list(source)
    attitude = source.attitude()
    settings = {"no live view": (base, False, None)}
    for label, cfg in (("default images", base), ("full-size images, every frame", heavy)):
        for v, what in ((None, "no viewer"), ("read", "a reading viewer"),
                        ("stall", "a stalled viewer")):
            settings[f"live, {label}, {what}"] = (cfg, True, v)
    wall: dict[str, list[float]] = {k: [] for k in settings}
    cpu: dict[str, list[float]] = {k: [] for k in settings}
    close: dict[str, list[float]] = {k: [] for k in settings}
    notes: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats + 1):  # the first round warms up (lazy imports, caches)
            for i, (k, (cfg, live, viewer)) in enumerate(settings.items()):
                w, c, end, summary, counts = run_once(cfg, frames, attitude, Path(tmp) / f"{r}-{i}",
                                                 live, viewer)
                if r:
                    wall[k].append(w)
                    cpu[k].append(c)
                    close[k].append(end)
                got = "" if counts is None or viewer != "read" else (
                    "; the viewer got " + ", ".join(f"{counts.get(t, 0)} {t}" for t in TOPICS))
                notes[k] = summary.split(": ", 1)[-1] + got
    n = len(source)
    off_fps = n / statistics.median(wall["no live view"])
    off_cpu = statistics.median(cpu["no live view"]) / n
    print(f"{n} frames of {args.recording}, median of {args.repeats} runs each")
    print(f"{'setting':58s} {'frames/s':>8s} {'ratio':>6s} {'CPU ms/frame':>12s} {'ratio':>6s} "
          f"{'close s':>7s}")
    for k in settings:
        fps = n / statistics.median(wall[k])
        c = statistics.median(cpu[k]) / n
        print(f"{k:58s} {fps:8.1f} {fps / off_fps:6.3f} {c * 1e3:12.1f} {c / off_cpu:6.3f} "
              f"{statistics.median(close[k]):7.2f}")
    print()
    for k, note in notes.items():
        if note:
            print(f"{k}: {note}")
    keep.cleanup()


if __name__ == "__main__":
    main()
