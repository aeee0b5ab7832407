"""ROI tracking vs full-frame detection: cost ratio, full-search share and recall.

    python bench/tracking.py [--recording DIR] [--fps F] [--seconds S] [--full-every N]

On the same frames, one core (cv2 threads 1), images already in memory, means per
stereo frame (tracking's cost comes in spikes, every full search, so the mean is the
throughput figure; medians are printed too):
  bare      cv2.aruco ArucoDetector.detectMarkers(left) + detectMarkers(right)
  full      MarkerDetector.detect (full frame + edge_fit refinement), left + right
  tracked   RoiTracker.detect (ROIs + edge_fit, full frame as fallback), left + right
  pipeline  the whole Pipeline.step with `tracking.enabled: true` (detection, fixes, EKF)
and, tracked against full on the same images: recall (markers full-frame detection found
that tracking also found), extra markers, the share of refined corners that are
identical and the largest corner difference (px), and the share of images and of
stereo frames that needed a full-frame search.
Default frames: the simulated thesis docking (12 m -> 2 m -> 12 m, every frame at its
5 fps, the hardest case for prediction) and the independent sample recording (2 fps).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
from bench_inputs import bare_aruco

from vispos.config import builtin_config_path, load_config
from vispos.geometry import Rig
from vispos.io.sources import RecordingSource
from vispos.pipeline import Pipeline
from vispos.vision.detection import MarkerDetector
from vispos.vision.tracking import RoiTracker

HERE = Path(__file__).resolve().parent
SAMPLE = HERE.parent / "data" / "vispos_sample_quay"


def _pairs(frames):
    for f in frames:
        yield f, [("left", f.left, f.t_left_s)] + (
            [("right", f.right, f.t_right_s)] if f.right is not None else [])


def compare(cfg, frames, full_every: int) -> dict:
    """Timings (s per stereo frame lists) and recall figures of tracked vs full-frame."""
    frames = [f for f in frames if f.error is None]
    rig = Rig.from_config(cfg)
    intr = {c.name: (c.K, c.D) for c in rig.cameras}

    def detector():
        return MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), cfg.aruco.corner_refinement,
                              cfg.aruco.min_marker_px, intrinsics=intr)

    bare_det = bare_aruco(cfg)
    full, trk = detector(), RoiTracker(detector(), rig, full_search_every_frames=full_every)
    t = {"bare": [], "full": [], "tracked": [], "pipeline": []}
    res_full, res_trk, full_frames = [], [], 0
    for _f, imgs in _pairs(frames):
        t0 = time.perf_counter()
        for _, img, _ in imgs:
            bare_det.detectMarkers(img)
        t["bare"].append(time.perf_counter() - t0)
    for _f, imgs in _pairs(frames):
        t0 = time.perf_counter()
        res_full.append([full.detect(img, ts, cam) for cam, img, ts in imgs])
        t["full"].append(time.perf_counter() - t0)
    for _f, imgs in _pairs(frames):
        t0 = time.perf_counter()
        got, any_full = [], False
        for cam, img, ts in imgs:
            got.append(trk.detect(img, ts, cam))
            any_full |= trk.last_full_search
        t["tracked"].append(time.perf_counter() - t0)
        res_trk.append(got)
        full_frames += any_full
    pcfg = cfg.model_copy(update={"tracking": cfg.tracking.model_copy(
        update={"enabled": True, "full_search_every_frames": full_every})})
    p = Pipeline(pcfg, None)
    for f in frames:
        t0 = time.perf_counter()
        p.step(f)
        t["pipeline"].append(time.perf_counter() - t0)
    n = found = extra = same = 0
    max_diff = 0.0
    for a_cams, b_cams in zip(res_full, res_trk, strict=True):
        for a, b in zip(a_cams, b_cams, strict=True):
            A = {o.marker_id: o.corners_px for o in a}
            B = {o.marker_id: o.corners_px for o in b}
            n += len(A)
            found += len(A.keys() & B.keys())
            extra += len(B.keys() - A.keys())
            for k in A.keys() & B.keys():
                d = float(np.abs(A[k] - B[k]).max())
                same += d < 1e-9
                max_diff = max(max_diff, d)
    st = trk.stats
    return {"t": t, "frames": len(frames), "markers": n, "recall": found / max(n, 1),
            "extra": extra, "same": same / max(found, 1), "max_diff": max_diff,
            "full_img_share": st.full_searches / max(st.images, 1),
            "full_frame_share": full_frames / max(len(frames), 1), "stats": st}


def report(label: str, r: dict) -> None:
    t = r["t"]
    mean = {k: statistics.fmean(v) for k, v in t.items()}
    med = {k: statistics.median(v) for k, v in t.items()}
    b = mean["bare"]
    print(f"\n{label}: {r['frames']} stereo frames, {r['markers']} marker sightings "
          "(full-frame), means per stereo frame (median)")
    print(f"  {'':10}{'ms':>8}{'(median)':>10}{'x bare':>8}{'stereo fps':>12}")
    for k in ("bare", "full", "tracked", "pipeline"):
        print(f"  {k:10}{1000 * mean[k]:>8.2f}{1000 * med[k]:>10.2f}{mean[k] / b:>8.3f}"
              f"{1 / mean[k]:>12.1f}")
    st = r["stats"]
    print(f"  recall tracked vs full-frame {100 * r['recall']:.2f} % "
          f"({r['extra']} extra); identical corners {100 * r['same']:.1f} %, "
          f"largest difference {r['max_diff']:.3f} px")
    print(f"  full-frame searches: {100 * r['full_img_share']:.1f} % of images "
          f"({st.full_scheduled} scheduled, {st.full_lost} after a lost marker), "
          f"{100 * r['full_frame_share']:.1f} % of stereo frames; "
          f"{st.roi_searches} ROI crops, mean {st.roi_px / max(st.roi_searches, 1):.0f} px; "
          f"{st.entered} markers found by map prediction")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", help="a recording (docs/formats.md; default: simulated thesis + sample)")
    ap.add_argument("--config", help="config for --recording (default: its rig.json)")
    ap.add_argument("--fps", type=float, help="simulate the thesis docking at this frame rate")
    ap.add_argument("--seconds", type=float, help="simulate only this much of it (s)")
    ap.add_argument("--full-every", type=int, default=15,
                    help="tracking.full_search_every_frames (default 15)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    print(f"one core (cv2 threads 1), {os.cpu_count()} cores on this machine")
    if args.recording:
        rec = Path(args.recording)
        report(rec.name, compare(load_config(args.config or rec / "rig.json"),
                                 list(RecordingSource(rec)), args.full_every))
        return
    from vispos.simulator import load_scenario, render_frame, scenario_from_dict
    from vispos.simulator.frames import FrameMaker

    sc = load_scenario("thesis")
    if args.fps or args.seconds:
        data = sc.model_dump()
        data["fps"] = args.fps or sc.fps
        data["duration_s"] = args.seconds or sc.duration_s
        sc = scenario_from_dict(data, "thesis (modified)")
    maker = FrameMaker(sc)
    frames = [render_frame(sc, i, maker) for i in range(sc.n_frames)]
    report(f"simulated thesis at {sc.fps:g} fps", compare(
        load_config(builtin_config_path("thesis")), frames, args.full_every))
    if SAMPLE.is_dir():
        report("sample quay (independent, 2 fps)", compare(
            load_config(builtin_config_path("sample_quay")), list(RecordingSource(SAMPLE)),
            args.full_every))


if __name__ == "__main__":
    main()
