"""Cost of the laptop-side commands, as ratios to the full pipeline.

    python bench/replay.py [--recording DIR] [--copies N]

  process   frames -> fixes (vispos process, --jobs 1), seconds per frame
  replay    fixes -> filtered log (vispos.offline.replay.replay), seconds per frame, and
            its ratio to process: what re-running the filter costs once fixes exist
  tune      seconds per trial (replay + scoring both parts)
  jobs      vispos process on N copies of the recording, --jobs 1 vs --jobs N:
            wall-clock speed-up (ideal N on N free cores)
Default recording: data/vispos_sample_quay (the repository's sample).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
SAMPLE = HERE.parent / "data" / "vispos_sample_quay"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", default=str(SAMPLE))
    ap.add_argument("--copies", type=int, default=min(os.cpu_count() or 1, 4))
    args = ap.parse_args()

    from vispos.config import load_config
    from vispos.offline.process import process_many
    from vispos.offline.replay import read_fix_log, replay
    from vispos.offline.tune import Problem

    rec = Path(args.recording)
    cfg_path = rec / "rig.json"
    cfg = load_config(cfg_path)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        rows = process_many(None, [str(rec)], tmp, jobs=1, quiet=True)
        t_proc = time.perf_counter() - t0
        frames = rows[0].frames
        fixes = Path(rows[0].out_dir) / "fixes.jsonl"
        log = read_fix_log(fixes)
        replay(cfg, log)  # warm-up (lazy imports)
        n = 5
        t0 = time.perf_counter()
        for _ in range(n):
            replay(cfg, log)
        t_rep = (time.perf_counter() - t0) / n
        truth = Path(rows[0].out_dir) / "truth.csv"
        if truth.is_file():
            prob = Problem(cfg, str(fixes), str(truth), 0.3)
            t0 = time.perf_counter()
            for _ in range(n):
                prob.evaluate({})
            t_trial = (time.perf_counter() - t0) / n
        else:
            t_trial = float("nan")
        print(f"recording {rec.name}: {frames} frames")
        print(f"process  {1000 * t_proc / frames:8.1f} ms/frame (incl. start-up)")
        print(f"replay   {1000 * t_rep / frames:8.2f} ms/frame  = {t_rep / t_proc:.4f} x process")
        print(f"tune     {t_trial:8.3f} s/trial   ({1000 * t_trial / frames:.2f} ms/frame)")
        recs = [str(rec)] * args.copies
        for jobs in (1, args.copies):
            out = Path(tmp) / f"jobs{jobs}"
            t0 = time.perf_counter()
            process_many(None, recs, out, jobs=jobs, quiet=True)
            dt = time.perf_counter() - t0
            if jobs == 1:
                t_one = dt
            print(f"process {args.copies} recordings, --jobs {jobs}: {dt:6.1f} s"
                  + (f"  speed-up {t_one / dt:.2f} x (ideal {jobs})" if jobs > 1 else ""))


if __name__ == "__main__":
    main()
