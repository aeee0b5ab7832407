"""How a marker's four corner errors move together (what aruco.corner_end_correlation models).

    python bench/corner_modes.py [--recording DIR] [--scene NAME [--rig rig2|FILE]] [--frames N]

Against the exact projections of every mapped marker (from truth.csv, or a simulator
scene), each observation's 8 corner errors are split into the marker's modes: common
shift x and y, scale, rotation and the 4 others (orthonormal, from the square's
geometry), each divided by the observation's own corner sigma (the adaptive model, with
the running edge noise of :meth:`vispos.fixes.maker.FixMaker.smooth_edge_noise`). Printed per
marker side length (px): the rms of each mode's coefficient (1 = as independent corners
of that sigma predict) and the end correlation c that the shift, scale and rotation modes
imply, c = (t - r) / (t + r) with t their mean square shift-and-scale and r rotation
(the line-fit model gives 1 + c and 1 - c; independent of the overall level).
Default: the independent sample recording. Nothing is asserted here.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

HERE = Path(__file__).resolve().parent
DEFAULT_REC = HERE.parent / "data" / "vispos_sample_quay"
SIDE_BINS_PX = [(0, 20), (20, 40), (40, 80), (80, 1e9)]
MODES = ("shift x", "shift y", "scale", "rotation", "others")


def mode_coefficients(err_px: np.ndarray, corners_px: np.ndarray) -> np.ndarray:
    """Coefficients (px) of one observation's 4x2 corner errors on the orthonormal modes:
    shift x, shift y, scale (radial), rotation (tangential), and the rms of the other four."""
    from vispos.fixes.noise import scale_mode

    u = scale_mode(corners_px)  # the radial unit directions, halved: the scale mode
    r = u.reshape(4, 2)
    basis = [np.tile([1.0, 0.0], 4) / 2.0, np.tile([0.0, 1.0], 4) / 2.0,
             u, np.stack([-r[:, 1], r[:, 0]], axis=1).ravel()]
    Q, _ = np.linalg.qr(np.stack(basis, axis=1))  # orthonormal (the radial set is near it)
    e = err_px.ravel()
    coef = Q.T @ e
    rest = e - Q @ coef
    return np.concatenate([coef, [np.sqrt(rest @ rest / 4.0)]])


def observations(args):
    """(cfg, list of (corners_px, exact_px, observation)) of the chosen source."""
    from vispos.config import Config, load_config
    from vispos.geometry import Rig, ned_from_body_rpy
    from vispos.offline.metrics import Truth
    from vispos.vision.detection import MarkerDetector

    if args.scene:
        from vispos.offline.faults import render_scene

        run = render_scene(args.scene, config=args.rig)
        cfg = Config.model_validate(run.cfg.model_dump())
        truth = Truth(run.truth_rows)
        frames = [(f.t_left_s, f.t_right_s, f.left, f.right) for f in run.frames]
    else:
        from vispos.io.sources import RecordingSource, read_truth

        rec = Path(args.recording)
        cfg = load_config(rec / "rig.json")
        truth = Truth(read_truth(rec / "truth.csv"))
        frames = [(f.t_left_s, f.t_right_s, f.left, f.right) for f in RecordingSource(rec)
                  if f.error is None]
    rig = Rig.from_config(cfg)
    det = MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), cfg.aruco.corner_refinement,
                         intrinsics={c.name: (c.K, c.D) for c in rig.cameras})
    out = []
    for tl, tr, left, right in frames[: args.frames or None]:
        for cam, img, t in ((rig.left, left, tl), (rig.right, right, tr)):
            if img is None or cam is None or t is None:
                continue
            got = truth.at(t)
            if got is None:
                continue
            p, rpy = got
            R = ned_from_body_rpy(*rpy)
            for o in det.detect(img, t, cam.name):
                m = rig.markers.get(o.marker_id)
                if m is None or o.duplicate:
                    continue
                exact = cam.project_body((m.corners_ned_m - p) @ R)
                out.append((o, exact))
    return cfg, rig, out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--recording", default=str(DEFAULT_REC), help="a recording with truth.csv")
    ap.add_argument("--scene", default=None, help="a simulator scene instead (e.g. fault_glare)")
    ap.add_argument("--rig", default=None, help="with --scene: run it on this rig (e.g. rig2)")
    ap.add_argument("--frames", type=int, default=0, help="at most this many frames (0: all)")
    args = ap.parse_args(argv)
    if args.rig is not None:
        from vispos.config import builtin_config_path

        args.rig = str(builtin_config_path(args.rig)) if not Path(args.rig).exists() else args.rig
    from vispos.fixes.maker import FixMaker, FixSettings

    cfg, rig, obs = observations(args)
    fs = FixSettings.from_config(cfg)
    fm = FixMaker(rig, fs)
    rows = []
    for o, exact in obs:
        o = fm.smooth_edge_noise([o])[0]
        err = o.corners_px - exact
        if np.abs(err).max() > 3.0:  # a wrong decode or a copy: not corner noise
            continue
        side = float(np.mean(np.linalg.norm(np.roll(exact, -1, axis=0) - exact, axis=1)))
        rows.append((side, *(mode_coefficients(err, exact) / fs.sigma_px(o))))
    a = np.array(rows)
    src = f"scene {args.scene}" + (f" on {args.rig}" if args.rig else "") if args.scene else args.recording
    print(f"{src}: {len(a)} observations; rms(mode coefficient / own corner sigma), "
          f"1 = independent corners; config corner_end_correlation {fs.corner_end_correlation:+.2f}")
    head = f"{'side px':>10} {'n':>5} " + " ".join(f"{m:>9}" for m in MODES) + f" {'c implied':>10}"
    print(head)
    print("-" * len(head))
    for lo, hi in SIDE_BINS_PX + [(0, 1e9)]:
        k = (a[:, 0] >= lo) & (a[:, 0] < hi)
        if k.sum() < 5:
            continue
        rms = np.sqrt(np.mean(a[k, 1:] ** 2, axis=0))
        t = float(np.mean(rms[:3] ** 2))
        r = float(rms[3] ** 2)
        label = "all" if hi >= 1e9 and lo == 0 else (f"{lo:.0f}-{hi:.0f}" if hi < 1e9 else f">= {lo:.0f}")
        print(f"{label:>10} {int(k.sum()):5d} " + " ".join(f"{v:9.2f}" for v in rms)
              + f" {(t - r) / (t + r):10.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
