"""Frames -> raw fixes only, for many recordings at once (``vispos process``).

The expensive vision part, done once per recording: detection and fixes with
the live code path (``Pipeline(..., fuse=False)``), so ``fixes.jsonl`` is
byte-identical to the one ``vispos run`` writes for the same config and
recording, and ``vispos replay`` turns it into the filtered log. The
recording's ``attitude.csv`` travels in the log as tagged lines (docs/formats.md
section 2); ``truth.csv`` is copied beside it for ``vispos metrics``.

Recordings are spread over a process pool (one recording per process, OpenCV
single-threaded in each when several run at once). Outputs go to
``OUT/<recording name>/`` through a temporary directory and a rename, so a
crashed or interrupted run leaves no half-written ``fixes.jsonl``.
"""

from __future__ import annotations

import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

from vispos.errors import VisposError


@dataclass(frozen=True, slots=True)
class ProcessSummary:
    """One recording's outcome (``error`` set when it failed as a whole)."""

    name: str
    recording: str
    out_dir: str
    frames: int = 0
    bad_frames: int = 0
    fixes_by_method: dict = field(default_factory=dict)
    attitude_samples: int = 0
    seconds: float = 0.0
    error: str | None = None

    @property
    def fixes(self) -> int:
        return sum(self.fixes_by_method.values())


def output_names(recordings: list[str | Path]) -> list[str]:
    """A distinct output directory name per recording (its directory name, -2, -3 on clashes)."""
    names: list[str] = []
    for r in recordings:
        base = Path(r).resolve().name or "recording"
        name, k = base, 2
        while name in names:
            name, k = f"{base}-{k}", k + 1
        names.append(name)
    return names


def count_frames(recording: str | Path) -> int | None:
    """Rows of frames.csv (for the progress bar), or None if unreadable."""
    try:
        with (Path(recording) / "frames.csv").open() as fh:
            return max(sum(1 for line in fh if line.strip()) - 1, 0)
    except OSError:
        return None


def process_recording(config: str | None, recording: str, out_root: str, name: str,
                      progress=None, single_thread: bool = False) -> ProcessSummary:
    """Process one recording into ``out_root/name``; failures come back in ``error``."""
    t0 = time.perf_counter()
    out_dir = Path(out_root) / name
    tmp = Path(out_root) / f".{name}.tmp{os.getpid()}"
    try:
        if single_thread:
            import cv2

            cv2.setNumThreads(1)
        from vispos.config import load_config
        from vispos.io.sources import RecordingSource
        from vispos.pipeline import Pipeline

        src = RecordingSource(recording)
        rec = Path(recording)
        if config:
            cfg = load_config(config)
        elif (rec / "rig.json").is_file():
            cfg = load_config(rec / "rig.json")
        else:
            raise VisposError(f"{rec} has no rig.json: give --config FILE")
        attitude = src.attitude()
        if tmp.exists():
            shutil.rmtree(tmp)
        pipe = Pipeline(cfg, tmp, fuse=False)
        result = pipe.run(src, attitude, progress=progress)
        tp = src.truth_path()
        if tp is not None:
            shutil.copyfile(tp, tmp / "truth.csv")
        by_method: dict[str, int] = {}
        for f in result.fixes:
            by_method[f.method] = by_method.get(f.method, 0) + 1
        if out_dir.exists():
            shutil.rmtree(out_dir)
        os.replace(tmp, out_dir)
        return ProcessSummary(name, str(recording), str(out_dir), result.frames, result.bad_frames,
                              by_method, len(attitude), time.perf_counter() - t0)
    except VisposError as exc:
        return ProcessSummary(name, str(recording), str(out_dir),
                              seconds=time.perf_counter() - t0, error=str(exc))
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)


def _worker(args):
    config, recording, out_root, name, key, queue, single = args

    def progress(n, _key=key):
        queue.put((_key, n))

    return process_recording(config, recording, out_root, name, progress, single)


def process_many(config: str | None, recordings: list[str], out_root: str | Path,
                 jobs: int | None = None, quiet: bool = False) -> list[ProcessSummary]:
    """Process recordings in a pool of ``jobs`` processes (default: all cores), bar per run."""
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import ProcessPoolExecutor

    from vispos.progress import MultiProgress

    Path(out_root).mkdir(parents=True, exist_ok=True)
    names = output_names(recordings)
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(recordings)))
    with MultiProgress(quiet) as bars:
        keys = [bars.add(f"process {n}", count_frames(r)) for n, r in zip(names, recordings,
                                                                         strict=True)]
        if jobs == 1:
            return [process_recording(config, str(r), str(out_root), n,
                                      progress=lambda k, _key=key: bars.advance(_key, k))
                    for r, n, key in zip(recordings, names, keys, strict=True)]
        ctx = mp.get_context("spawn")  # no fork of a process that may hold OpenCV threads
        with ctx.Manager() as manager, ProcessPoolExecutor(jobs, mp_context=ctx) as pool:
            q = manager.Queue()
            futures = [pool.submit(_worker, (config, str(r), str(out_root), n, key, q, True))
                       for r, n, key in zip(recordings, names, keys, strict=True)]
            while True:
                try:
                    key, n = q.get(timeout=0.1)
                    bars.advance(key, n)
                    continue
                except queue_mod.Empty:
                    pass
                if all(f.done() for f in futures):
                    break
            while True:
                try:
                    key, n = q.get_nowait()
                except queue_mod.Empty:
                    break
                bars.advance(key, n)
            return [f.result() for f in futures]


def format_summary(rows: list[ProcessSummary]) -> str:
    """The summary table printed at the end of ``vispos process``."""
    head = (f"{'recording':<24}{'frames':>7}{'bad':>5}{'fixes':>7}{'stereo':>7}{'mono':>6}"
            f"{'multi':>6}{'att':>6}{'s':>7}{'fps':>6}  result")
    lines = [head, "-" * len(head)]
    for r in rows:
        m = r.fixes_by_method
        mono = m.get("mono_left", 0) + m.get("mono_right", 0)
        fps = r.frames / r.seconds if r.seconds > 0 else 0.0
        res = f"error: {r.error}" if r.error else f"{r.out_dir}/fixes.jsonl"
        lines.append(f"{r.name[:23]:<24}{r.frames:>7}{r.bad_frames:>5}{r.fixes:>7}"
                     f"{m.get('stereo', 0):>7}{mono:>6}{m.get('multi', 0):>6}"
                     f"{r.attitude_samples:>6}{r.seconds:>7.1f}{fps:>6.1f}  {res}")
    ok = [r for r in rows if not r.error]
    lines.append(f"{len(ok)} of {len(rows)} recordings processed, "
                 f"{sum(r.frames for r in ok)} frames, {sum(r.fixes for r in ok)} fixes")
    return "\n".join(lines)
