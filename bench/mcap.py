"""Cost of ``--mcap`` / ``--ros2-bag`` per frame, as ratios to the same run without them.

    python bench/mcap.py [--recording DIR --config FILE | --scenario NAME] [--repeats N]

The recording's frames are read into memory once, then the whole pipeline (vision, filter,
the two jsonl logs, no MAVLink) runs over them with each recorder setting in turn,
interleaved over N repeats; each setting's median CPU seconds of the process per frame
(process time: all its threads, less sensitive than wall time to other work on the machine)
is printed with its
ratio to the run without a recorder. Settings: off; MCAP with the default images (every
5th frame, longer side <= 640 px); MCAP with no images; MCAP with full-size images on every
frame; the rosbag2 with its default images. Default recording: data/vispos_sample_quay
(1280 x 1024 stereo) with config/sample_quay.yaml. ``--scenario thesis`` is what
``./dev.sh run`` processes: simulated once into a temporary recording (read from disk in
every run, as ``vispos run --recording`` does), with the scenario's config.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from bench_inputs import SAMPLE, SAMPLE_CONFIG, recording_and_config


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", default=str(SAMPLE))
    ap.add_argument("--config", default=str(SAMPLE_CONFIG))
    ap.add_argument("--scenario", default=None, help="simulate this scenario instead")
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()

    from vispos.config import config_with_overrides
    from vispos.io.mcap_out import McapRecorder
    from vispos.io.rosbag_out import Ros2BagRecorder
    from vispos.io.sources import RecordingSource
    from vispos.pipeline import Pipeline

    keep = tempfile.TemporaryDirectory()
    args.recording, base = recording_and_config(args.recording, args.config, args.scenario, keep.name)
    source = RecordingSource(args.recording)
    # a scenario's rendered frames do not fit in memory: read from disk in every run
    frames = source if args.scenario else list(source)
    n_frames = len(source)
    attitude = source.attitude()
    settings = {
        "off": (base, None),
        "mcap, images every 5th <= 640 px (default)": (base, McapRecorder),
        "mcap, no images": (config_with_overrides(base, {"outputs.mcap.images.enabled": False}),
                            McapRecorder),
        "mcap, full-size images every frame": (config_with_overrides(base, {
            "outputs.mcap.images.every_n_frames": 1,
            "outputs.mcap.images.max_side_px": 16384}), McapRecorder),
        "ros2 bag, images every 5th <= 640 px (default)": (base, Ros2BagRecorder),
    }
    per_frame: dict[str, list[float]] = {k: [] for k in settings}
    sizes: dict[str, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats + 1):  # the first round warms up (lazy imports, caches)
            for k, (cfg, rec_cls) in settings.items():
                out = Path(tmp) / f"{r}-{len(sizes)}-{abs(hash(k))}"
                recs = [rec_cls(out / "view", cfg)] if rec_cls is not None else []
                pipe = Pipeline(cfg, out, recorders=recs)
                t0 = time.process_time()
                pipe.run(frames, attitude)  # closes the recorders: the file is complete
                dt = (time.process_time() - t0) / n_frames
                if r:
                    per_frame[k].append(dt)
                view = out / "view"
                sizes[k] = (view.stat().st_size if view.is_file() else
                            sum(p.stat().st_size for p in view.rglob("*") if p.is_file())
                            if view.exists() else 0)
    off = statistics.median(per_frame["off"])
    print(f"{n_frames} frames of {args.recording}, median of {args.repeats} runs each")
    print(f"{'setting':48s} {'ms/frame':>9s} {'ratio':>6s} {'+ms/frame':>9s} {'kB/frame':>9s}")
    for k, v in per_frame.items():
        med = statistics.median(v)
        print(f"{k:48s} {med * 1e3:9.2f} {med / off:6.3f} {(med - off) * 1e3:9.2f} "
              f"{sizes[k] / n_frames / 1024:9.1f}")
    keep.cleanup()


if __name__ == "__main__":
    main()
