"""``vispos detect``: what the pipeline sees in a few images, before anything else is set up.

    vispos detect IMAGE... [--config FILE | --dict NAME] [--size-m S] [--calibration FILE]
                  [--camera left|right] [--out DIR | --no-overlay] [--json]

The first thing to run with a new camera and a printed marker sheet: for each image the
decoded ids, their corners, side lengths, the corner sigma the fixes would use and, with
intrinsics and a marker size, range and bearing with their 1-sigma; an overlay PNG per
image. See :mod:`vispos.setup.detect` for what each number is.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from vispos.errors import VisposError


def add_parser(sub) -> None:
    p = sub.add_parser(
        "detect", help="decode markers in images: ids, corners, corner sigma, range and bearing",
        description=(
            "Run the pipeline's marker detection on single images (any format OpenCV reads, "
            "colour or gray) and report each decoded marker: id, corners (px), side length, "
            "the corner sigma the fixes would use, whether the pipeline uses it (in the map, "
            "large enough) and, with intrinsics and a marker size, range and bearing with "
            "their 1-sigma. Writes an overlay PNG per image."))
    p.add_argument("images", nargs="+", metavar="IMAGE", help="image files")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--config", metavar="FILE",
                     help="vispos config (YAML or rig.json): dictionary, marker map and sizes, "
                          "corner refinement and noise model, intrinsics of --camera")
    src.add_argument("--dict", dest="dictionary", metavar="NAME",
                     help="ArUco dictionary without a config, in any spelling a config takes "
                          "(DICT_4X4_50, 4x4_50, apriltag_36h11; default DICT_4X4_50)")
    p.add_argument("--size-m", type=float, metavar="S",
                   help="black square side (m) of markers the config's map does not give "
                        "(all of them without --config): needed for range and bearing")
    p.add_argument("--calibration", metavar="FILE",
                   help="intrinsics: a `vispos calibrate` YAML or an OpenCV FileStorage camera "
                        "file (camera_matrix, distortion_coefficients); overrides the config's")
    p.add_argument("--camera", choices=("left", "right"), default="left",
                   help="which camera of the config (or calibration) took the images (default left)")
    p.add_argument("--out", default="vispos_out/detect", metavar="DIR",
                   help="where the overlays go, IMAGE_STEM_detect.png (default vispos_out/detect)")
    p.add_argument("--no-overlay", action="store_true", help="write no overlay images")
    p.add_argument("--json", action="store_true",
                   help="print one JSON document (every number) instead of the text report")
    p.set_defaults(handler=run)


def _inspector(args):
    from vispos.config import ArucoConfig, format_validation_error, load_config
    from vispos.setup.detect import ImageInspector, read_intrinsics
    from vispos.vision.dictionaries import make_dictionary

    if args.size_m is not None and not 0.0 < args.size_m <= 10.0:
        raise VisposError(f"--size-m must be in (0, 10] m, got {args.size_m:g}")
    intrinsics = read_intrinsics(args.calibration, args.camera) if args.calibration else None
    if args.config:
        cfg = load_config(args.config)
        aruco = cfg.aruco
        sizes = {m.id: m.size_m for m in cfg.markers}
        if intrinsics is None:
            from vispos.setup.detect import Intrinsics

            cam = getattr(cfg.cameras, args.camera)
            if cam is None:
                raise VisposError(f"--camera {args.camera}: {args.config} has no "
                                  f"cameras.{args.camera} (a mono rig: use --camera left)")
            intrinsics = Intrinsics(cam.K_np, cam.D_np, tuple(cam.size_px),
                                    f"{args.config} cameras.{args.camera}")
        return ImageInspector(aruco, sizes, args.size_m, intrinsics, args.camera)
    name = args.dictionary or ArucoConfig().dictionary
    try:
        make_dictionary(name)
    except ValueError as exc:
        raise VisposError(f"--dict: {exc}") from None
    from pydantic import ValidationError

    try:
        aruco = ArucoConfig(dictionary=name)
    except ValidationError as exc:
        raise VisposError(format_validation_error(exc, "--dict", name)) from None
    return ImageInspector(aruco, None, args.size_m, intrinsics, args.camera)


def _fmt_pt(p) -> str:
    return f"({p[0]:.1f}, {p[1]:.1f})"


def format_report(rep, aruco, min_marker_px: float) -> list[str]:
    """The text report of one ImageReport: a header line, then a few lines per marker."""
    from vispos.setup.detect import TOO_SMALL, UNMAPPED, USED

    n = {s: sum(m.status == s for m in rep.markers) for s in (USED, UNMAPPED, TOO_SMALL)}
    lines = [f"{rep.path}: {rep.size_px[0]}x{rep.size_px[1]} px, {aruco.dictionary}, "
             f"{len(rep.markers)} marker(s) decoded: {n[USED]} used, {n[UNMAPPED]} not in the "
             f"map, {n[TOO_SMALL]} too small"]
    for m in rep.markers:
        head = f"  id {m.marker_id}"
        if m.duplicate:
            head += " (one of several copies in this image)"
        if m.status == UNMAPPED:
            head += ": not in the marker map, not used"
        elif m.status == TOO_SMALL:
            head += (f": too small, shortest side {m.min_side_px:.1f} px < aruco.min_marker_px "
                     f"{min_marker_px:g}, not used")
        parts = [f"side {m.side_px:.1f} px (shortest {m.min_side_px:.1f})"]
        if m.corner_sigma_px is not None:
            parts.append(f"corner sigma {m.corner_sigma_px:.3f} px")
        if m.range_m is not None:
            parts.append(f"range {m.range_m:.3f} +- {m.range_sigma_m:.3f} m")
            parts.append(f"bearing {m.bearing_deg:+.3f} +- {m.bearing_sigma_deg:.3f} deg")
            parts.append(f"elevation {m.elevation_deg:+.3f} +- {m.elevation_sigma_deg:.3f} deg")
            parts.append(f"reprojection {m.reproj_px:.2f} px")
        lines.append(head + ": " + ", ".join(parts))
        lines.append("      corners (OpenCV, TL TR BR BL): "
                     + " ".join(_fmt_pt(p) for p in m.corners_px))
        if m.refined_corners_px is not None:
            lines.append(f"      refined ({aruco.corner_refinement}):           "
                         + " ".join(_fmt_pt(p) for p in m.refined_corners_px))
    for note in rep.notes:
        lines.append(f"  note: {note}")
    if rep.overlay:
        lines.append(f"  overlay: {rep.overlay}")
    return lines


def _overlay_path(out_dir: Path, image: Path, used: set[Path]) -> Path:
    p = out_dir / f"{image.stem}_detect.png"
    k = 2
    while p in used:  # two images of one stem from different folders
        p = out_dir / f"{image.stem}_{k}_detect.png"
        k += 1
    used.add(p)
    return p


def run(args) -> int:
    import cv2

    from vispos.setup.detect import draw_overlay, read_image
    from vispos.setup.encoding import MIN_MARKERS, encoding_lines

    insp = _inspector(args)
    out_dir = Path(args.out)
    used_paths: set[Path] = set()
    reports, failed = [], 0
    for name in args.images:
        try:
            img = read_image(name)
        except VisposError as exc:
            print(f"vispos: error: {exc}", file=sys.stderr)
            reports.append({"image": name, "error": str(exc)})
            failed += 1
            continue
        rep = insp.inspect(img, name)
        if not args.no_overlay:
            path = _overlay_path(out_dir, Path(name), used_paths)
            try:
                out_dir.mkdir(parents=True, exist_ok=True)
                if not cv2.imwrite(str(path), draw_overlay(img, rep, insp.intrinsics)):
                    raise OSError("OpenCV could not write it")
            except OSError as exc:
                raise VisposError(f"--out {out_dir}: cannot write {path.name} ({exc})") from None
            rep.overlay = str(path)
        if args.json:
            reports.append(rep.to_dict())
        else:
            for line in format_report(rep, insp.aruco, insp.detector.min_marker_px):
                print(line)
    enc = insp.encoding
    if not args.json:
        for line in encoding_lines(enc, insp.aruco.image_gamma):
            print(f"{line.status}: {line.item}: {line.message}")
    if args.json:
        doc = {"dictionary": insp.aruco.dictionary,
               "corner_refinement": insp.aruco.corner_refinement,
               "min_marker_px": insp.detector.min_marker_px,
               "camera": insp.camera,
               "intrinsics": None if insp.intrinsics is None else {
                   "K": insp.intrinsics.K.tolist(), "D": insp.intrinsics.D.tolist(),
                   "size_px": insp.intrinsics.size_px, "source": insp.intrinsics.source},
               "images": reports,
               # how the markers' images say the camera encodes its pixels (None: too few)
               "encoding": None if enc.markers < MIN_MARKERS else {
                   "markers": enc.markers, "best_gamma": round(enc.best_gamma(), 2),
                   "image_gamma": insp.aruco.image_gamma,
                   "misfit_ratio": round(enc.misfit_ratio(insp.aruco.image_gamma), 3)}}
        print(json.dumps(doc, indent=1))
    return 2 if failed else 0
