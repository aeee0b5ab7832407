"""Corner refinement methods against exact projections (how the default was chosen).

    python bench/corners.py [--recording DIR] [--config FILE] [--photometric-max-side-px PX]

For every mapped marker in every image of a recording with truth.csv, the
exact corners are projected from the true pose through the rig and compared
with what each refinement method returns (``edge_fit`` alone, and ``edge_fit+photometric``:
its corners refined by the photometric fit on markers up to ``--photometric-max-side-px``,
default the config's ``aruco.photometric_max_side_px``; 90 takes in all of the sample's
markers). Prints, per method: count, median
and 90th percentile of the corner error (px), the mean radial bias (px,
negative = inward, the marker looks smaller and ranges come out long), the
detection loss and the time per image.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from vispos.config import load_config
from vispos.geometry import Rig, ned_from_body_rpy
from vispos.io.sources import RecordingSource, read_truth
from vispos.offline.metrics import Truth
from vispos.vision.detection import REFINEMENTS, MarkerDetector

HERE = Path(__file__).resolve().parent
DEFAULT_REC = HERE.parent / "data" / "vispos_sample_quay"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", default=str(DEFAULT_REC))
    ap.add_argument("--config", default=None, help="default: the recording's rig.json")
    ap.add_argument("--photometric-max-side-px", type=float, default=None,
                    help="the photometric row's side limit (px; default: the config's)")
    args = ap.parse_args()
    rec = Path(args.recording)
    cfg = load_config(args.config or rec / "rig.json")
    rig = Rig.from_config(cfg)
    truth = Truth(read_truth(rec / "truth.csv"))
    frames = [f for f in RecordingSource(rec) if f.error is None]
    intr = {c.name: (c.K, c.D) for c in rig.cameras}
    print(f"{rec.name}: {len(frames)} frames, {len(rig.markers)} mapped markers")
    print(f"{'method':22}{'corners':>8}{'median px':>11}{'p90 px':>9}{'radial px':>11}"
          f"{'lost':>6}{'ms/img':>8}")
    limit = (cfg.aruco.photometric_max_side_px if args.photometric_max_side_px is None
             else args.photometric_max_side_px)
    rows = [(m, m, 0.0) for m in REFINEMENTS] + [("edge_fit+photometric", "edge_fit", limit)]
    for method, refinement, side in rows:
        det = MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), refinement, intrinsics=intr,
                             photometric_max_side_px=side)
        errs, radial, n_exp, n_got, dt = [], [], 0, 0, 0.0
        for fr in frames:
            pos, rpy = truth.at(fr.t_s)
            R = ned_from_body_rpy(*rpy)
            for cam, img in ((rig.left, fr.left), (rig.right, fr.right)):
                if img is None or cam is None:
                    continue
                t0 = time.perf_counter()
                obs = det.detect(img, fr.t_s, cam.name)
                dt += time.perf_counter() - t0
                h, w = img.shape
                for m in rig.markers.values():
                    px = cam.project_body((m.corners_ned_m - pos) @ R)
                    if np.all((px > 5) & (px < [w - 5, h - 5])):
                        n_exp += 1
                for o in obs:
                    exact = cam.project_body((rig.markers[o.marker_id].corners_ned_m - pos) @ R)
                    e = o.corners_px - exact
                    c = exact.mean(axis=0)
                    u = (exact - c) / np.linalg.norm(exact - c, axis=1)[:, None]
                    errs.append(np.linalg.norm(e, axis=1))
                    radial.append(np.sum(e * u, axis=1))
                    n_got += 1
        e = np.concatenate(errs)
        r = np.concatenate(radial)
        n_img = sum(2 if f.right is not None else 1 for f in frames)
        print(f"{method:22}{len(e):>8}{np.median(e):>11.3f}{np.percentile(e, 90):>9.3f}"
              f"{r.mean():>+11.3f}{n_exp - n_got:>6}{1000 * dt / n_img:>8.1f}")


if __name__ == "__main__":
    main()
