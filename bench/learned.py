"""Learned detector: cost per 1280x1024 frame and detection range gain over plain ArUco.

    python bench/learned.py [--frames N] [--model FILE] [--seed S]

Renders (this process, one core) far approaches of the seed rig's camera to a quay
wall with four markers (0.15, 0.2628, 0.2628, 0.40 m), from 20 m to 4 m, under
three conditions: day (default photometry), dusk + glare (dark exposure, more
noise and blur, veiling glare) and motion blur; a seed the model was not trained
on. Per frame and marker it counts a *fix* when the marker's mono pose (IPPE on
its corners) is within 0.5 m of the truth relative to the camera, and a *false
fix* for a decoded wrong id (one not in view) or a pose more than 0.5 m off.
Plain = MarkerDetector (edge_fit) on the full frame; learned = plain plus the
learned detector run on every frame (LearnedDetector.detect). Prints, per
condition, marker size and range bin, the share of frames with a fix, and the
cost of one learned call per 1280x1024 frame: the network (input + inference),
a call as the pipeline makes it (proposals on markers plain detection found are
skipped) and a call that decodes every proposal (nothing known), each the
per-frame minimum of ``--repeats`` runs (robust to a loaded machine), median
over frames.
"""

from __future__ import annotations

import argparse
import statistics
import time

import cv2
import numpy as np

BINS_M = [(4, 6), (6, 8), (8, 10), (10, 12), (12, 13.5), (13.5, 15), (15, 17.5), (17.5, 20)]
CONDITIONS = ("day", "dusk+glare", "motion blur")


def bench_rig():
    from vispos.config import builtin_config_path, config_from_dict, load_config

    data = load_config(builtin_config_path("thesis")).model_dump()
    data["markers"] = [
        {"id": 1, "size_m": 0.2628, "center_ned_m": [0.0, -0.4, -1.0], "facing_deg": 180.0},
        {"id": 2, "size_m": 0.2628, "center_ned_m": [0.0, 0.4, -1.0], "facing_deg": 180.0},
        {"id": 3, "size_m": 0.40, "center_ned_m": [0.0, 1.5, -1.2], "facing_deg": 180.0},
        {"id": 4, "size_m": 0.15, "center_ned_m": [0.0, -1.3, -0.9], "facing_deg": 180.0},
    ]
    return config_from_dict(data)


def make_frames(cfg, n: int, seed: int, condition: str):
    """n (image, p_ned, R_ned_from_body, range_m) of an approach 20 m -> 4 m."""
    from vispos.geometry import ned_from_body_rpy
    from vispos.simulator import scenario_from_dict
    from vispos.simulator.effects import motion_blur, veiling_glare
    from vispos.simulator.render import SceneRenderer
    from vispos.simulator.scenario import PhotometricConfig

    sc = scenario_from_dict({"config": "thesis", "seed": seed, "duration_s": 1.0,
                             "trajectory": {"waypoints": [
                                 {"t_s": 0.0, "north_m": -5.0, "east_m": 0.0, "yaw_deg": 0.0}]}})
    r = SceneRenderer(sc, cfg)
    rng = np.random.default_rng([seed, CONDITIONS.index(condition)])
    if condition == "dusk+glare":
        r.ph = PhotometricConfig(white_dn=55.0, noise_sigma_dn=3.0, shot_noise_dn=0.5,
                                 blur_sigma_px=0.9)
    out = []
    for k, rng_m in enumerate(np.linspace(20.0, 4.0, n)):
        p = np.array([-rng_m - 0.2, rng.uniform(-0.5, 0.5), rng.uniform(-0.1, 0.1)])
        R = ned_from_body_rpy(rng.normal(0, 0.02), rng.normal(0, 0.02), rng.normal(0, 0.05))
        img = r.render(0, p, R, 1000.0 + k, k)
        if condition == "dusk+glare":
            img = veiling_glare(img, rng, float(rng.uniform(50, 90)))
        elif condition == "motion blur":
            img = motion_blur(img, float(rng.uniform(2.0, 4.0)), float(rng.uniform(0, np.pi)))
        out.append((img, p, R, float(rng_m)))
    return out, r


def score(obs, rig, p, R):
    """{marker id: True (fix) / False (false fix)} for one image's observations."""
    from vispos.geometry import marker_corners_local

    cam = rig.left
    res = {}
    for o in obs:
        m = rig.markers.get(o.marker_id)
        if m is None:
            res[o.marker_id] = False
            continue
        ok, rvec, tvec = cv2.solvePnP(marker_corners_local(m.size_m), o.corners_px, cam.K, cam.D,
                                      flags=cv2.SOLVEPNP_IPPE_SQUARE)
        true_cam = cam.cam_from_body((m.center_ned_m - p) @ R)
        res[o.marker_id] = bool(ok) and float(np.linalg.norm(tvec.ravel() - true_cam)) <= 0.5
    return res


def describe_false(o, rig, fixmaker, p, R, rng_m: float) -> str:
    """One line on a false fix: its id and range, how far off its mono pose is and its own
    predicted range 1-sigma (the FixMaker mono fix's covariance along the line of sight)."""
    m = rig.markers.get(o.marker_id)
    if m is None:
        return f"id {o.marker_id} decoded, not mapped ({rng_m:.1f} m frame)"
    f = fixmaker.mono_fix(rig.left, o, None)
    if f is None:
        return f"marker {o.marker_id}: no mono fix"
    err = float(np.linalg.norm(f.p_marker_body_m - (m.center_ned_m - p) @ R))
    u = f.p_marker_body_m / np.linalg.norm(f.p_marker_body_m)
    sigma = float(np.sqrt(u @ f.cov_body_m2 @ u))
    return (f"marker {o.marker_id} ({m.size_m:g} m), {rng_m:.1f} m frame (measured range "
            f"{f.range_m:.1f} m): {err:.2f} m off, "
            f"own range 1-sigma {sigma:.2f} m ({err / sigma:.1f} sigma)")


def visible(rig, p, R):
    cam = rig.left
    w, h = cam.size_px
    out = set()
    for mid, m in rig.markers.items():
        px = cam.project_body((m.corners_ned_m - p) @ R)
        if px[:, 0].min() >= 0 and px[:, 1].min() >= 0 and px[:, 0].max() <= w - 1 and px[:, 1].max() <= h - 1:
            out.add(mid)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48, help="frames per condition (default 48)")
    ap.add_argument("--model", help="ONNX model (default: the packaged one)")
    ap.add_argument("--seed", type=int, default=424242, help="render seed (default 424242)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed runs per frame, the fastest kept (default 3)")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from vispos.detection import MarkerDetector
    from vispos.fixes import FixMaker, FixSettings
    from vispos.geometry import Rig
    from vispos.learned import LearnedDetector, network_input

    cfg = bench_rig()
    rig = Rig.from_config(cfg)
    det = MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(),
                         intrinsics={c.name: (c.K, c.D) for c in rig.cameras})
    learned = LearnedDetector(det, args.model)
    fixmaker = FixMaker(rig, FixSettings.from_config(cfg))
    sizes = {mid: m.size_m for mid, m in rig.markers.items()}
    t_net, t_call, t_all, t_plain, n_props = [], [], [], [], []
    print("one core (cv2 and onnxruntime threads 1); share of frames with a fix "
          "(plain ArUco -> with the learned detector)")
    for cond in CONDITIONS:
        frames, _ = make_frames(cfg, args.frames, args.seed, cond)
        table: dict = {}
        false = {"plain": 0, "learned": 0}
        false_lines = []
        for img, p, R, rng_m in frames:
            t0 = time.perf_counter()
            plain = det.detect(img, 0.0, "left")
            t_plain.append(time.perf_counter() - t0)
            before = learned.proposals
            extra = learned.detect(img, 0.0, "left", plain)
            n_props.append(learned.proposals - before)
            t_net.append(_fastest(args.repeats, lambda img=img: learned.session.run(
                None, {learned._input: network_input(img)})))
            t_call.append(_fastest(args.repeats, lambda img=img, plain=plain: learned.detect(
                img, 0.0, "left", plain)))
            t_all.append(_fastest(args.repeats, lambda img=img: learned.detect(img, 0.0, "left")))
            vis = visible(rig, p, R)
            sp, sl = score(plain, rig, p, R), score(plain + extra, rig, p, R)
            false["plain"] += sum(not v or k not in vis for k, v in sp.items())
            false["learned"] += sum(not v or k not in vis for k, v in sl.items())
            for o in plain + extra:
                if not sl.get(o.marker_id, True) or o.marker_id not in vis:
                    src = "plain" if any(o is q for q in plain) else "learned"
                    false_lines.append(f"  false fix ({src}): "
                                       + describe_false(o, rig, fixmaker, p, R, rng_m))
            b = next((i for i, (lo, hi) in enumerate(BINS_M) if lo <= rng_m < hi + 1e-9), None)
            if b is None:
                continue
            for mid in vis:
                cell = table.setdefault((sizes[mid], b), [0, 0, 0])
                cell[0] += 1
                cell[1] += bool(sp.get(mid))
                cell[2] += bool(sl.get(mid))
        print(f"\n{cond}: {len(frames)} frames; false fixes plain {false['plain']}, "
              f"with learned {false['learned']}")
        for line in false_lines:
            print(line)
        print(f"  {'marker m':>9}" + "".join(f"{f'{lo:g}-{hi:g} m':>14}" for lo, hi in BINS_M))
        for size in sorted(set(sizes.values())):
            row = f"  {size:>9.4g}"
            for b in range(len(BINS_M)):
                n, a, c = table.get((size, b), [0, 0, 0])
                row += f"{'':>14}" if n == 0 else f"{f'{100 * a / n:.0f}->{100 * c / n:.0f}%':>14}"
            print(row)
    med = {k: 1000 * statistics.median(v) for k, v in
           (("plain", t_plain), ("net", t_net), ("call", t_call), ("all", t_all))}
    print(f"\ncost per 1280x1024 frame, one core (medians over frames): plain detection "
          f"{med['plain']:.1f} ms; learned network (input + inference) {med['net']:.1f} ms; "
          f"learned call (network + decoding, {np.mean(n_props):.1f} proposals, those on "
          f"plain detections skipped) {med['call']:.1f} ms (decoding {med['call'] - med['net']:.1f}"
          f" ms); decoding every proposal {med['all']:.1f} ms (decoding "
          f"{med['all'] - med['net']:.1f} ms)")


def _fastest(repeats: int, fn) -> float:
    """The fastest of ``repeats`` timed runs of ``fn()`` (s)."""
    best = float("inf")
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best

if __name__ == "__main__":
    main()
