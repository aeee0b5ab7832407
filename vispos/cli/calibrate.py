"""``vispos calibrate``: stereo calibration -> the cameras/stereo/mount sections of a config.

    vispos calibrate --left DIR|GLOB --right DIR|GLOB --board SPEC [--out FILE.yaml]
                     [--config BASE.yaml] [--mount-xyz-m X,Y,Z] [--mount-rpy-deg R,P,Y]

Writes (only when the calibration succeeded, each file complete or not at all):
``--out`` (YAML: the config sections, RMS errors as comments beside them, or the whole
``--config`` with those sections replaced), ``<out>_coverage.png`` (where the board
corners fell) and ``<out>_report.json`` (every pair's errors and verdict).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING

from vispos.errors import VisposError
from vispos.files import write_atomic

if TYPE_CHECKING:
    from vispos.setup.calibrate import StereoCalibration

# numpy, cv2, yaml and vispos.setup.calibrate are imported where used: this module is loaded
# for every `vispos` command line (the parser), and must stay cheap to import.


def add_parser(sub) -> None:
    p = sub.add_parser(
        "calibrate", help="stereo calibration from chessboard/ChArUco image pairs -> config sections",
        description=(
            "Calibrate a stereo rig from image pairs of a calibration board (OpenCV). Prints per-image "
            "and per-pair reprojection errors, rejects bad pairs with the reason, and writes the "
            "cameras + stereo (+ mount) sections of the vispos config with the RMS errors beside them, "
            "a coverage PNG and a JSON report."))
    p.add_argument("--left", required=True, metavar="DIR|GLOB", help="left images (directory or glob)")
    p.add_argument("--right", required=True, metavar="DIR|GLOB",
                   help="right images; paired with the left ones by file name without left/right")
    p.add_argument("--board", required=True, metavar="SPEC",
                   help="chessboard:COLSxROWS:SQUARE_M (inner corners, e.g. chessboard:9x6:0.025) or "
                        "charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT (squares, e.g. "
                        "charuco:5x7:0.04:0.03:DICT_4X4_50)")
    p.add_argument("--out", default="calibration.yaml", metavar="FILE.yaml",
                   help="output YAML (default calibration.yaml)")
    p.add_argument("--config", metavar="BASE.yaml",
                   help="write a complete config: this one with cameras/stereo (and mount) replaced")
    p.add_argument("--mount-xyz-m", metavar="X,Y,Z",
                   help="left camera centre in the body frame FRD (m), measured on the vessel")
    p.add_argument("--mount-rpy-deg", metavar="R,P,Y", default=None,
                   help="camera mount angles (deg) relative to looking straight ahead, level: roll about "
                        "the optical axis, pitch up +, yaw to starboard + (default 0,0,0)")
    p.add_argument("--reject-factor", type=float, default=3.0,
                   help="reject pairs whose stereo RMS error exceeds this x the median (default 3)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=run)


def _triple(text: str, what: str) -> list[float]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 3:
        raise VisposError(f"{what} must be three comma-separated numbers, got {text!r}")
    return v


def _mount(args) -> dict | None:
    import numpy as np

    from vispos.setup.calibrate import mount_rotation

    if args.mount_xyz_m is None and args.mount_rpy_deg is None:
        return None
    if args.mount_xyz_m is None:
        raise VisposError("--mount-rpy-deg needs --mount-xyz-m (the camera position in the body frame)")
    xyz = _triple(args.mount_xyz_m, "--mount-xyz-m")
    rpy = _triple(args.mount_rpy_deg or "0,0,0", "--mount-rpy-deg")
    R = mount_rotation(*rpy)
    R[np.abs(R) < 1e-15] = 0.0
    return {"left_cam_in_body_m": xyz, "R_body_from_left_cam": [[float(v) for v in r] for r in R]}


def _fmt(v: float) -> str:
    return f"{v:.10g}"


def _row(r) -> str:
    return "[" + ", ".join(_fmt(x) for x in r) + "]"


def format_sections(cal: StereoCalibration, mount: dict | None,
                    stereo_extra: dict | None = None) -> str:
    """The sections as commented YAML (the RMS errors beside the values they describe)."""
    from vispos.setup.calibrate import coverage_fraction

    used = len(cal.used)
    lines = [
        f"# vispos calibrate: {cal.board.describe()}, {used} of {len(cal.pairs)} pairs used",
        f"# stereo RMS reprojection error {cal.rms_stereo_px:.3f} px; rectified vertical disparity "
        f"RMS {cal.rectification_rms_px:.3f} px; baseline {cal.baseline_m:.4f} m",
        "cameras:",
    ]
    for side in ("left", "right"):
        c = getattr(cal, side)
        lines += [
            f"  {side}:                  # mono RMS reprojection error {c.rms_px:.4f} px over "
            f"{c.n_images} images; coverage {coverage_fraction(cal, side):.0%} of an 8x8 grid",
            f"    size_px: [{c.size_px[0]}, {c.size_px[1]}]",
            f"    K: [{_row(c.K[0])},",
            f"        {_row(c.K[1])},",
            f"        {_row(c.K[2])}]",
            f"    D: {_row(c.D)}",
        ]
    lines += [
        f"stereo:                   # stereo RMS reprojection error {cal.rms_stereo_px:.4f} px "
        "(intrinsics fixed)",
        f"  R: [{_row(cal.R[0])},",
        f"      {_row(cal.R[1])},",
        f"      {_row(cal.R[2])}]",
        f"  T_m: {_row(cal.T_m)}   # |T| = baseline {cal.baseline_m:.4f} m",
    ]
    for key, value in (stereo_extra or {}).items():  # other stereo settings of a base config
        lines.append(f"  {key}: {json.dumps(value)}")
    if mount is not None:
        Rb = mount["R_body_from_left_cam"]
        lines += [
            "mount:                    # measured on the vessel (vispos calibrate --mount-*)",
            f"  left_cam_in_body_m: {_row(mount['left_cam_in_body_m'])}",
            f"  R_body_from_left_cam: [{_row(Rb[0])},",
            f"                         {_row(Rb[1])},",
            f"                         {_row(Rb[2])}]",
        ]
    return "\n".join(lines) + "\n"


def merged_config_text(base_path: str, cal: StereoCalibration, mount: dict | None) -> str:
    """The base config with the calibrated sections replaced, validated before writing."""
    import yaml

    from vispos.config import config_from_dict
    from vispos.setup.calibrate import config_sections

    try:
        base = yaml.safe_load(Path(base_path).read_text())
    except OSError as exc:
        raise VisposError(f"cannot read --config {base_path}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise VisposError(f"invalid YAML in {base_path}: {exc}".replace("\n", " ")) from None
    if not isinstance(base, dict):
        raise VisposError(f"--config {base_path}: expected a mapping at the top level")
    sections = config_sections(cal, mount)
    merged = dict(base)
    merged["cameras"] = sections["cameras"]
    base_stereo = base.get("stereo") if isinstance(base.get("stereo"), dict) else {}
    stereo_extra = {k: v for k, v in base_stereo.items() if k not in ("R", "T_m")}
    merged["stereo"] = {**sections["stereo"], **stereo_extra}
    if "mount" in sections:
        merged["mount"] = sections["mount"]
    config_from_dict(merged, source=f"{base_path} + calibration")
    rest = {k: v for k, v in merged.items() if k not in ("cameras", "stereo", "mount")}
    text = format_sections(cal, mount, stereo_extra)
    if "mount" not in sections and "mount" in base:
        text += yaml.safe_dump({"mount": base["mount"]}, sort_keys=False, default_flow_style=None)
    text += f"# everything below from {base_path}\n"
    text += yaml.safe_dump(rest, sort_keys=False, default_flow_style=None)
    return text



def report_dict(cal: StereoCalibration) -> dict:
    from vispos.setup.calibrate import coverage_fraction

    def cam(c):
        return {"rms_px": c.rms_px, "n_images": c.n_images, "K": c.K.tolist(), "D": c.D.tolist()}

    return {
        "board": cal.board.describe(),
        "left": cam(cal.left), "right": cam(cal.right),
        "rms_stereo_px": cal.rms_stereo_px, "baseline_m": cal.baseline_m,
        "rectification_rms_px": cal.rectification_rms_px, "epipolar_rms_px": cal.epipolar_rms_px,
        "R": cal.R.tolist(), "T_m": cal.T_m.tolist(),
        "coverage_left": coverage_fraction(cal, "left"),
        "coverage_right": coverage_fraction(cal, "right"),
        "pairs": [{"key": p.key, "left": str(p.left), "right": str(p.right),
                   "rms_left_px": p.rms_left_px, "rms_right_px": p.rms_right_px,
                   "rms_stereo_px": p.rms_stereo_px, "rejected": p.rejected} for p in cal.pairs],
    }


def run(args) -> int:
    import cv2
    import numpy as np
    import yaml

    from vispos.progress import Progress
    from vispos.setup.calibrate import (
        CalibrationError,
        calibrate_stereo,
        coverage_fraction,
        coverage_image,
        detect_pairs,
        list_images,
        pair_images,
        parse_board,
    )

    spec = parse_board(args.board)
    mount = _mount(args)
    pairs = pair_images(list_images(args.left), list_images(args.right))
    with Progress("vispos calibrate: finding the board", len(pairs), args.quiet) as prog:
        records, size = detect_pairs(pairs, spec, progress=prog.advance)
    cal = calibrate_stereo(records, spec, size, reject_factor=args.reject_factor)
    if args.config:
        text = merged_config_text(args.config, cal, mount)
    else:
        text = format_sections(cal, mount)
    # the output must read back as the same numbers (and, with --config, as a valid config)
    back = yaml.safe_load(text)
    if not np.allclose(np.asarray(back["cameras"]["left"]["K"]), cal.left.K, rtol=1e-8):
        raise CalibrationError("internal error: YAML round trip changed K")
    if args.config:
        from vispos.config import config_from_dict

        config_from_dict(back, source=f"{args.out} (as written)")

    out = Path(args.out)
    stem = out.with_suffix("")
    cov_path = Path(f"{stem}_coverage.png")
    rep_path = Path(f"{stem}_report.json")
    ok, png = cv2.imencode(".png", coverage_image(cal))
    if not ok:
        raise CalibrationError("cannot encode the coverage image")
    write_atomic(out, text.encode())
    write_atomic(cov_path, png.tobytes())
    write_atomic(rep_path, (json.dumps(report_dict(cal), indent=1) + "\n").encode())

    print(f"vispos calibrate: {spec.describe()}, image size {size[0]}x{size[1]}")
    print(f"{'pair':>10} {'left px':>8} {'right px':>9} {'stereo px':>10}  verdict")
    for p in records:
        def f(v):
            return f"{v:.3f}" if v is not None else "-"
        print(f"{p.key or p.left.stem:>10} {f(p.rms_left_px):>8} {f(p.rms_right_px):>9} "
              f"{f(p.rms_stereo_px):>10}  {'used' if p.rejected is None else 'REJECTED: ' + p.rejected}")
    print(f"left  RMS {cal.left.rms_px:.4f} px, fx {cal.left.K[0, 0]:.2f} fy {cal.left.K[1, 1]:.2f} "
          f"cx {cal.left.K[0, 2]:.2f} cy {cal.left.K[1, 2]:.2f}, coverage {coverage_fraction(cal, 'left'):.0%}")
    print(f"right RMS {cal.right.rms_px:.4f} px, fx {cal.right.K[0, 0]:.2f} fy {cal.right.K[1, 1]:.2f} "
          f"cx {cal.right.K[0, 2]:.2f} cy {cal.right.K[1, 2]:.2f}, coverage {coverage_fraction(cal, 'right'):.0%}")
    print(f"stereo RMS {cal.rms_stereo_px:.4f} px, baseline {cal.baseline_m:.4f} m, "
          f"rectified vertical disparity RMS {cal.rectification_rms_px:.3f} px, "
          f"epipolar RMS {cal.epipolar_rms_px:.3f} px; {len(cal.used)} of {len(records)} pairs used")
    print(f"wrote {out}, {cov_path}, {rep_path}")
    return 0
