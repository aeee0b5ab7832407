"""Learned detector: cost per 1280x1024 frame and detection range gain over plain ArUco.

    python bench/learned.py [--frames N] [--model FILE] [--seed S] [--repeats R]
        [--max-range-sigma M] [--sigma-scale K] [--sigma-floor PX] [--corner-end-correlation C]
        [--sweep [M,M,...]]

Renders (this process, one core) far approaches of the seed rig's camera to a quay
wall with four markers (0.15, 0.2628, 0.2628, 0.40 m), from 20 m to 4 m, under
three conditions: day (default photometry), dusk + glare (dark exposure, more
noise and blur, veiling glare) and motion blur; a seed the model was not trained
on. Per frame and marker it counts a *fix* when the marker's mono pose (the
FixMaker's IPPE fix on its corners) is within 0.5 m of the truth relative to the
camera, and a *false fix* for a decoded wrong id (one not in view) or a pose more
than 0.5 m off; both only where the precision check passes the fix (its own range
1-sigma at most ``checks.max_range_sigma_m``, or ``--max-range-sigma``; 0 = off):
the pipeline keeps the others out. Plain = MarkerDetector (edge_fit) on the full
frame; learned = plain plus the learned detector run on every frame
(LearnedDetector.detect, with the config's learned_detector settings or
``--sigma-scale`` / ``--sigma-floor``). Prints, per condition, marker size and
range bin, the share of frames with a fix and every false fix with its own range
1-sigma; the *honesty* of the predicted range sigmas, per condition, detector and
range bin: rms(range error along the line of sight / the fix's own 1-sigma there),
no precision check, the learned detector decoding every proposal (1 = honest);
with ``--sweep``, false fixes and the issue's goal cells against the precision
limit; and the cost of one learned call per 1280x1024 frame: the network (input +
inference), a call as the pipeline makes it (proposals on markers plain detection
found are skipped) and a call that decodes every proposal (nothing known), each
the per-frame minimum of ``--repeats`` runs (robust to a loaded machine), median
over frames.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass

import cv2
import numpy as np

BINS_M = [(4, 6), (6, 8), (8, 10), (10, 12), (12, 13.5), (13.5, 15), (15, 17.5), (17.5, 20)]
CONDITIONS = ("day", "dusk+glare", "motion blur")
MAX_ERR_M = 0.5  # a mono pose further off than this (camera-relative) is a false fix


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


@dataclass(frozen=True)
class Sighting:
    """One decoded marker of one image, judged against the truth: its FixMaker mono fix's
    error (m), that error along the fix's line of sight (m) and the fix's own 1-sigma there
    (m, ``consistency.range_sigma_m``: what the precision check limits)."""

    marker_id: int
    source: str  # "plain" | "learned"
    in_view: bool
    err_m: float | None  # None: no mono fix (id not mapped, degenerate solve)
    e_los_m: float | None
    sigma_los_m: float | None
    line: str  # the description of a false fix

    @property
    def false(self) -> bool:
        """A wrong id (not in view, not mapped) or a pose more than 0.5 m off."""
        return not self.in_view or self.err_m is None or self.err_m > MAX_ERR_M

    def passes(self, limit_m: float) -> bool:
        """Whether the precision check (``checks.max_range_sigma_m``, 0 = off) keeps it."""
        return limit_m <= 0 or self.sigma_los_m is None or self.sigma_los_m <= limit_m


def judge(obs, source: str, rig, fixmaker, p, R, vis: set, rng_m: float) -> list[Sighting]:
    """The sightings of one image's observations (camera-relative errors, mono poses)."""
    from vispos.fixes.checks import range_sigma_m

    out = []
    for o in obs:
        m = rig.markers.get(o.marker_id)
        f = None if m is None else fixmaker.mono_fix(rig.left, o, None)
        if f is None:
            why = "not mapped" if m is None else "no mono fix"
            out.append(Sighting(o.marker_id, source, False, None, None, None,
                                f"id {o.marker_id} decoded, {why} ({rng_m:.1f} m frame)"))
            continue
        d = f.p_marker_body_m - (m.center_ned_m - p) @ R
        u = f.p_marker_body_m / np.linalg.norm(f.p_marker_body_m)
        err, sigma = float(np.linalg.norm(d)), range_sigma_m(f)
        line = (f"marker {o.marker_id} ({m.size_m:g} m), {rng_m:.1f} m frame (measured range "
                f"{f.range_m:.1f} m): {err:.2f} m off, own range 1-sigma {sigma:.2f} m "
                f"({err / sigma:.1f} sigma)")
        out.append(Sighting(o.marker_id, source, o.marker_id in vis, err, float(u @ d), sigma,
                            line))
    return out


def visible(rig, p, R):
    cam = rig.left
    w, h = cam.size_px
    out = set()
    for mid, m in rig.markers.items():
        px = cam.project_body((m.corners_ned_m - p) @ R)
        if px[:, 0].min() >= 0 and px[:, 1].min() >= 0 and px[:, 0].max() <= w - 1 and px[:, 1].max() <= h - 1:
            out.add(mid)
    return out


@dataclass
class Frame:
    """What one rendered frame gave: its range, the markers in view, the sightings of
    plain ArUco, of the learned detector's additions to it and of the learned detector
    decoding every proposal (the honesty table)."""

    rng_m: float
    bin: int | None
    visible: set
    plain: list[Sighting]
    extra: list[Sighting]
    learned_all: list[Sighting]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=48, help="frames per condition (default 48)")
    ap.add_argument("--model", help="ONNX model (default: the packaged one)")
    ap.add_argument("--seed", type=int, default=424242, help="render seed (default 424242)")
    ap.add_argument("--repeats", type=int, default=3,
                    help="timed runs per frame, the fastest kept (default 3)")
    ap.add_argument("--max-range-sigma", type=float, default=None, metavar="M",
                    help="precision check limit (m; 0 = off; default: the config's "
                         "checks.max_range_sigma_m)")
    ap.add_argument("--sigma-scale", type=float, default=None,
                    help="learned_detector.sigma_scale (default: the config's)")
    ap.add_argument("--sigma-floor", type=float, default=None, metavar="PX",
                    help="learned_detector.sigma_floor_px (default: the config's)")
    ap.add_argument("--corner-end-correlation", type=float, default=None, metavar="C",
                    help="aruco.corner_end_correlation (default: the seed rig config's)")
    ap.add_argument("--sweep", nargs="?", const=",".join(f"{v:g}" for v in SWEEP_M),
                    metavar="M,M,...",
                    help="also print false fixes and the goal cells against the precision "
                         "limit, for these limits (m; default "
                         + ",".join(f"{v:g}" for v in SWEEP_M) + ")")
    args = ap.parse_args()
    cv2.setNumThreads(1)
    from vispos.fixes.maker import FixMaker, FixSettings
    from vispos.geometry import Rig
    from vispos.vision.detection import MarkerDetector
    from vispos.vision.learned import LearnedDetector, network_input

    cfg = bench_rig()
    if args.corner_end_correlation is not None:
        cfg = cfg.model_copy(update={"aruco": cfg.aruco.model_copy(
            update={"corner_end_correlation": args.corner_end_correlation})})
    rig = Rig.from_config(cfg)
    det = MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(),
                         intrinsics={c.name: (c.K, c.D) for c in rig.cameras})
    lc = cfg.learned_detector
    learned = LearnedDetector(
        det, args.model, threshold=lc.threshold, max_proposals=lc.max_proposals,
        min_marker_px=lc.min_marker_px,
        sigma_scale=lc.sigma_scale if args.sigma_scale is None else args.sigma_scale,
        sigma_floor_px=lc.sigma_floor_px if args.sigma_floor is None else args.sigma_floor)
    limit = cfg.checks.max_range_sigma_m if args.max_range_sigma is None else args.max_range_sigma
    fixmaker = FixMaker(rig, FixSettings.from_config(cfg))
    sizes = {mid: m.size_m for mid, m in rig.markers.items()}
    t_net, t_call, t_all, t_plain, n_props = [], [], [], [], []
    print(f"one core (cv2 and onnxruntime threads 1); learned sigma_scale "
          f"{learned.sigma_scale:g}, sigma_floor_px {learned.sigma_floor_px:g}; a fix counts "
          f"only if the precision check passes it (range 1-sigma <= "
          f"{f'{limit:g} m' if limit > 0 else 'any: off'}); share of frames with a fix "
          "(plain ArUco -> with the learned detector)")
    runs: dict[str, list[Frame]] = {}
    for cond in CONDITIONS:
        frames, _ = make_frames(cfg, args.frames, args.seed, cond)
        runs[cond] = []
        for img, p, R, rng_m in frames:
            t0 = time.perf_counter()
            plain = det.detect(img, 0.0, "left")
            t_plain.append(time.perf_counter() - t0)
            before = learned.proposals
            extra = learned.detect(img, 0.0, "left", plain)
            n_props.append(learned.proposals - before)
            every = learned.detect(img, 0.0, "left")
            t_net.append(_fastest(args.repeats, lambda img=img: learned.session.run(
                None, {learned._input: network_input(img)})))
            t_call.append(_fastest(args.repeats, lambda img=img, plain=plain: learned.detect(
                img, 0.0, "left", plain)))
            t_all.append(_fastest(args.repeats, lambda img=img: learned.detect(img, 0.0, "left")))
            vis = visible(rig, p, R)
            b = next((i for i, (lo, hi) in enumerate(BINS_M) if lo <= rng_m < hi + 1e-9), None)
            runs[cond].append(Frame(rng_m, b, vis, *(
                judge(o, src, rig, fixmaker, p, R, vis, rng_m)
                for o, src in ((plain, "plain"), (extra, "learned"), (every, "learned")))))
        table, false, false_lines = tally(runs[cond], sizes, limit)
        print(f"\n{cond}: {len(runs[cond])} frames; false fixes plain {false['plain']}, "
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
    print_honesty(runs)
    if args.sweep:
        print_sweep(runs, sizes, [float(v) for v in args.sweep.split(",")])
    med = {k: 1000 * statistics.median(v) for k, v in
           (("plain", t_plain), ("net", t_net), ("call", t_call), ("all", t_all))}
    print(f"\ncost per 1280x1024 frame, one core (medians over frames): plain detection "
          f"{med['plain']:.1f} ms; learned network (input + inference) {med['net']:.1f} ms; "
          f"learned call (network + decoding, {np.mean(n_props):.1f} proposals, those on "
          f"plain detections skipped) {med['call']:.1f} ms (decoding {med['call'] - med['net']:.1f}"
          f" ms); decoding every proposal {med['all']:.1f} ms (decoding "
          f"{med['all'] - med['net']:.1f} ms)")


def tally(frames: list[Frame], sizes: dict, limit_m: float):
    """Per (marker size, range bin) [frames in view, with a plain fix, with a fix with the
    learned detector]; false fixes per detector; one line per false fix (those the
    precision check keeps out listed, not counted). Fixes and false fixes count only
    where the precision check at ``limit_m`` passes them."""
    table: dict = {}
    false = {"plain": 0, "learned": 0}
    lines = []
    for fr in frames:
        for name, sights in (("plain", fr.plain), ("learned", fr.plain + fr.extra)):
            bad = {s.marker_id for s in sights if s.false and s.passes(limit_m)}
            false[name] += len(bad)
        for s in fr.plain + fr.extra:
            if s.false:
                kept = "" if s.passes(limit_m) else " [kept out by the precision check]"
                lines.append(f"  false fix ({s.source}): {s.line}{kept}")
        if fr.bin is None:
            continue
        for mid in fr.visible:
            cell = table.setdefault((sizes[mid], fr.bin), [0, 0, 0])
            cell[0] += 1
            for k, sights in ((1, fr.plain), (2, fr.plain + fr.extra)):
                cell[k] += any(s.marker_id == mid and not s.false and s.passes(limit_m)
                               for s in sights)
    return table, false, lines


def print_honesty(runs: dict[str, list[Frame]]) -> None:
    """rms(range error / own range 1-sigma) per condition, detector and range bin."""
    print("\nhonesty of each fix's own range 1-sigma: rms(error along the line of sight / "
          "predicted 1-sigma there) of the mono fixes of every marker in view, no precision "
          "check (1 = honest, > 1 overconfident, < 1 overstated; n in brackets); plain = "
          "plain ArUco, learned = the learned detector decoding every proposal")
    print(f"  {'':<22}" + "".join(f"{f'{lo:g}-{hi:g} m':>12}" for lo, hi in BINS_M)
          + f"{'all':>12}")
    for cond, frames in runs.items():
        for name in ("plain", "learned"):
            z: dict = {}
            for fr in frames:
                for s in (fr.plain if name == "plain" else fr.learned_all):
                    if s.in_view and s.sigma_los_m and fr.bin is not None:
                        z.setdefault(fr.bin, []).append(s.e_los_m / s.sigma_los_m)
            row = f"  {f'{cond}, {name}':<22}"
            for b in range(len(BINS_M)):
                row += f"{_rms_cell(z.get(b, [])):>12}"
            print(row + f"{_rms_cell([v for vs in z.values() for v in vs]):>12}")


def _rms_cell(z: list[float]) -> str:
    return "" if not z else f"{float(np.sqrt(np.mean(np.square(z)))):.2f} ({len(z)})"


# The goal cells (0.2628 m markers, with the learned detector): condition, range bins,
# required share
GOALS = [("day", (0, 1, 2, 3, 4, 5), 0.9), ("dusk+glare", (0, 1, 2, 3), 0.9),
         ("dusk+glare", (4,), 0.5), ("dusk+glare", (5,), 0.5)]
SWEEP_M = (0.0, 1.0, 0.8, 0.6, 0.5, 0.45, 0.4, 0.35, 0.3, 0.25, 0.2, 0.15)


def print_sweep(runs: dict[str, list[Frame]], sizes: dict, limits_m) -> None:
    """False fixes and the goal cells against the precision check's limit."""
    print("\nprecision check limit (checks.max_range_sigma_m) vs false fixes (plain/with "
          "learned) and the 0.2628 m recall with the learned detector (goal cells: lowest "
          "bin to 15 m by day, to 12 m at dusk; dusk 12-13.5, 13.5-15 m; motion blur "
          "12-13.5, 13.5-15 m, no goal); * = a goal missed")
    head = (f"  {'limit m':>8}{'false day':>11}{'dusk':>7}{'blur':>7}{'day<=15':>9}"
            f"{'dusk<=12':>10}{'dusk12-13.5':>13}{'dusk13.5-15':>13}{'blur12-13.5':>13}"
            f"{'blur13.5-15':>13}")
    print(head)
    for limit in limits_m:
        cells = {c: tally(runs[c], sizes, limit) for c in CONDITIONS}
        row = f"  {'off' if limit <= 0 else f'{limit:g}':>8}"
        for c, w in zip(CONDITIONS, (11, 7, 7), strict=True):
            f = cells[c][1]
            row += f"{str(f['plain']) + '/' + str(f['learned']):>{w}}"
        for (cond, bins, need), w in zip(GOALS, (9, 10, 13, 13), strict=True):
            v = _share(cells[cond][0], bins)
            row += f"{f'{100 * v:.0f}%' + ('*' if not v >= need else ' '):>{w}}"
        for bins in ((4,), (5,)):
            row += f"{f'{100 * _share(cells[CONDITIONS[2]][0], bins):.0f}%':>13}"
        print(row)


def _share(table: dict, bins, size_m: float = 0.2628) -> float:
    """The lowest share of frames with a fix (learned detector) over ``bins``."""
    return min((table[(size_m, b)][2] / table[(size_m, b)][0] for b in bins
                if table.get((size_m, b), [0])[0]), default=float("nan"))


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
