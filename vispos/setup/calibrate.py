"""Stereo calibration from image pairs of a chessboard or ChArUco board.

Pure functions on images and arrays; the ``vispos calibrate`` shell is in
:mod:`vispos.cli.calibrate`. The steps:

1. :func:`parse_board` reads a board spec (``chessboard:COLSxROWS:SQUARE_M`` with
   inner-corner counts, or ``charuco:SQUARESXSQUARES:SQUARE_M:MARKER_M:DICT``).
2. :func:`detect_board` finds the board corners in one gray image (sub-pixel), giving
   pixel coordinates and the matching board-frame points (metres, z = 0).
3. :func:`pair_images` matches left and right files by name (``left07.png`` <->
   ``right07.png``: the name with the words left/right/l/r/cam0/cam1 removed).
4. :func:`calibrate_stereo`: mono calibration of each camera (``cv2.calibrateCamera``,
   5 distortion coefficients), then the extrinsics with the intrinsics fixed
   (``cv2.stereoCalibrate``), with per-image and per-pair RMS reprojection errors. Pairs
   whose error is far above the others are rejected (with the reason) and the calibration
   is repeated without them.
5. Rectification error: the RMS vertical disparity of the board corners after
   ``cv2.stereoRectify`` (0 px for a perfect calibration), and the baseline ``|T|``.

Frames: camera = OpenCV (x right, y down, z forward); the extrinsics are those of
``cv2.stereoCalibrate``: x_right = R x_left + T, T in metres (the unit of the board's
square size).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vispos.errors import VisposError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm")
MIN_SQUARE_M, MAX_SQUARE_M = 1e-4, 10.0  # board square / marker sides parse_board accepts
MAX_BOARD_COUNT = 100  # inner corners (chessboard) or squares (ChArUco) per side
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)


class CalibrationError(VisposError):
    """Calibration input cannot give a calibration (no pairs, sizes differ, bad spec...)."""


@dataclass(frozen=True, slots=True)
class BoardSpec:
    """A calibration target.

    ``chessboard``: ``cols`` x ``rows`` inner corners, ``square_m`` side of a square.
    ``charuco``: ``cols`` x ``rows`` squares, ``square_m`` and ``marker_m`` sides,
    ArUco ``dictionary`` name.
    """

    kind: str
    cols: int
    rows: int
    square_m: float
    marker_m: float | None = None
    dictionary: str | None = None

    def describe(self) -> str:
        if self.kind == "chessboard":
            return f"chessboard {self.cols}x{self.rows} inner corners, {self.square_m * 1000:g} mm squares"
        return (f"ChArUco {self.cols}x{self.rows} squares, {self.square_m * 1000:g} mm squares, "
                f"{self.marker_m * 1000:g} mm {self.dictionary} markers")

    @property
    def n_corners(self) -> int:
        if self.kind == "chessboard":
            return self.cols * self.rows
        return (self.cols - 1) * (self.rows - 1)

    def object_points_m(self) -> np.ndarray:
        """All board corners (n_corners x 3) in the board frame, metres, z = 0."""
        if self.kind == "chessboard":
            c, r = self.cols, self.rows
        else:
            c, r = self.cols - 1, self.rows - 1
        g = np.zeros((c * r, 3), np.float64)
        g[:, :2] = np.mgrid[0:c, 0:r].T.reshape(-1, 2) * self.square_m
        return g


def parse_board(spec: str) -> BoardSpec:
    """``chessboard:9x6:0.025`` or ``charuco:5x7:0.04:0.03:DICT_4X4_50`` -> BoardSpec."""
    parts = spec.split(":")
    usage = ("board must be chessboard:COLSxROWS:SQUARE_M (inner corners) or "
             "charuco:COLSxROWS:SQUARE_M:MARKER_M:DICT (squares)")
    if not parts or parts[0] not in ("chessboard", "charuco"):
        raise CalibrationError(f"{usage}, got {spec!r}")
    kind = parts[0]
    if (kind == "chessboard" and len(parts) != 3) or (kind == "charuco" and len(parts) != 5):
        raise CalibrationError(f"{usage}, got {spec!r}")
    m = re.fullmatch(r"(\d+)x(\d+)", parts[1])
    if not m:
        raise CalibrationError(f"board size must be COLSxROWS like 9x6, got {parts[1]!r}")
    cols, rows = int(m.group(1)), int(m.group(2))
    try:
        square = float(parts[2])
        marker = float(parts[3]) if kind == "charuco" else None
    except ValueError:
        raise CalibrationError(f"board square/marker size must be a number in metres, got {spec!r}") from None
    # in metres: 0.1 mm to 10 m (inf, NaN or 1e308 made the board's points inf; a marker
    # of 1e-100 m made OpenCV's CharucoBoard raise SystemError)
    lo, hi = MIN_SQUARE_M, MAX_SQUARE_M
    if not lo <= square <= hi or (marker is not None and not lo <= marker < square):
        raise CalibrationError(f"board sizes must be in metres, {lo:g} <= marker_m < square_m "
                               f"<= {hi:g}, got {spec!r}")
    if max(cols, rows) > MAX_BOARD_COUNT:
        raise CalibrationError(f"board size {parts[1]}: at most {MAX_BOARD_COUNT} per side")
    if kind == "chessboard":
        # OpenCV's findChessboardCorners needs more than 2 inner corners each way
        if cols < 3 or rows < 3 or cols == rows:
            raise CalibrationError("chessboard needs at least 3x3 inner corners and cols != rows "
                                   f"(else its orientation is ambiguous), got {parts[1]}")
        return BoardSpec(kind, cols, rows, square)
    if cols < 3 or rows < 3:
        raise CalibrationError(f"ChArUco board needs at least 3x3 squares, got {parts[1]}")
    if not hasattr(cv2.aruco, parts[4]) or not parts[4].startswith("DICT_"):
        raise CalibrationError(f"unknown ArUco dictionary {parts[4]!r} (e.g. DICT_4X4_50)")
    return BoardSpec(kind, cols, rows, square, marker, parts[4])


def charuco_board(spec: BoardSpec):
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec.dictionary))
    return cv2.aruco.CharucoBoard((spec.cols, spec.rows), spec.square_m, spec.marker_m, dictionary)


@dataclass(frozen=True, slots=True)
class BoardView:
    """The board corners found in one image: ids index ``BoardSpec.object_points_m``."""

    ids: np.ndarray        # (N,) int corner indices
    corners_px: np.ndarray  # (N, 2) float pixel coordinates (distorted, as imaged)


class BoardDetector:
    """Finds a board in gray images. ``detect`` returns (BoardView, None) or (None, reason)."""

    def __init__(self, spec: BoardSpec):
        self.spec = spec
        if spec.kind == "charuco":
            self._board = charuco_board(spec)
            self._det = cv2.aruco.CharucoDetector(self._board)

    def detect(self, gray: np.ndarray) -> tuple[BoardView | None, str | None]:
        try:
            return self._detect(gray)
        except cv2.error as exc:
            # an image OpenCV cannot search (a chessboard in one under ~15 px raised from
            # adaptiveThreshold): the pair is rejected with the reason, never a traceback
            h, w = gray.shape[:2]
            return None, f"board search failed on this {w}x{h} px image: {exc.err}"

    def _detect(self, gray: np.ndarray) -> tuple[BoardView | None, str | None]:
        s = self.spec
        if s.kind == "chessboard":
            flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
            found, corners = cv2.findChessboardCorners(gray, (s.cols, s.rows), flags=flags)
            if not found:
                return None, f"chessboard {s.cols}x{s.rows} not found"
            corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), SUBPIX_CRITERIA)
            return BoardView(np.arange(s.n_corners), corners.reshape(-1, 2).astype(np.float64)), None
        ch_corners, ch_ids, _, _ = self._det.detectBoard(gray)
        if ch_ids is None or len(ch_ids) < 6:
            n = 0 if ch_ids is None else len(ch_ids)
            return None, f"ChArUco board: {n} corners found (need 6)"
        ids = ch_ids.reshape(-1).astype(int)
        pts = ch_corners.reshape(-1, 2).astype(np.float64)
        obj = s.object_points_m()[ids]
        # all corners on one line cannot constrain a homography
        if np.linalg.matrix_rank(obj[:, :2] - obj[:, :2].mean(0), tol=1e-9) < 2:
            return None, "ChArUco corners found are collinear"
        return BoardView(ids, pts), None


def read_gray(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationError(f"cannot read image {path}")
    return img


_SIDE_TOKENS = ("left", "right", "l", "r", "cam0", "cam1")
_SIDE_AFFIX = re.compile(r"^(left|right|l(?=\d)|r(?=\d))|(left|right)$", re.IGNORECASE)


def pair_key(path: Path) -> str:
    """The part of a file name that a left image shares with its right partner.

    ``left07.png``/``right07.png`` -> ``07``; ``img_3_left.png``/``img_3_right.png`` ->
    ``img_3``; ``L07``/``R07`` -> ``07``.
    """
    tokens = [t for t in re.split(r"[_\-. ]+", path.stem) if t and t.lower() not in _SIDE_TOKENS]
    return "_".join(_SIDE_AFFIX.sub("", t) for t in tokens)


def list_images(where: str) -> list[Path]:
    """Images in a directory, or matching a glob pattern (``DIR/left*.jpg``)."""
    p = Path(where)
    if p.is_dir():
        files = [f for f in sorted(p.iterdir()) if f.suffix.lower() in IMAGE_SUFFIXES]
    elif any(ch in where for ch in "*?["):
        parent = Path(where).parent
        files = sorted(f for f in parent.glob(Path(where).name) if f.suffix.lower() in IMAGE_SUFFIXES)
    else:
        raise CalibrationError(f"{where}: not a directory (give a directory or a glob like DIR/left*.png)")
    if not files:
        raise CalibrationError(f"{where}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def pair_images(left: list[Path], right: list[Path]) -> list[tuple[str, Path, Path]]:
    """Match left and right files by :func:`pair_key`; any file without a partner is an error.

    When no key matches at all (``frameL001`` / ``frameR001``), the last number in the
    names is the key instead.
    """
    lk = {pair_key(f): f for f in left}
    rk = {pair_key(f): f for f in right}
    if not set(lk) & set(rk):
        def number(f: Path) -> str:
            digits = re.findall(r"\d+", f.stem)
            return digits[-1].lstrip("0") or "0" if digits else f.stem

        ln, rn = {number(f): f for f in left}, {number(f): f for f in right}
        if len(ln) == len(left) and len(rn) == len(right) and set(ln) & set(rn):
            lk, rk = ln, rn
    if len(lk) != len(left) or len(rk) != len(right):
        raise CalibrationError("two images of one side have the same pair key "
                               "(pairs are matched by file name without left/right)")
    lonely = [f"{lk[k].name} (no right partner)" for k in lk if k not in rk]
    lonely += [f"{rk[k].name} (no left partner)" for k in rk if k not in lk]
    if lonely:
        raise CalibrationError("unpaired images: " + ", ".join(sorted(lonely)) +
                               "; pairs are matched by the file name without left/right, "
                               "e.g. left07.png <-> right07.png")
    return [(k, lk[k], rk[k]) for k in sorted(lk)]


@dataclass
class PairRecord:
    """One image pair through the calibration: detections, errors, verdict."""

    key: str
    left: Path
    right: Path
    view_left: BoardView | None = None
    view_right: BoardView | None = None
    rejected: str | None = None
    rms_left_px: float | None = None    # mono calibration, this image
    rms_right_px: float | None = None
    rms_stereo_px: float | None = None  # stereo calibration, this pair (both images)


@dataclass(frozen=True, slots=True)
class CameraCalibration:
    size_px: tuple[int, int]
    K: np.ndarray
    D: np.ndarray
    rms_px: float
    n_images: int


@dataclass
class StereoCalibration:
    board: BoardSpec
    left: CameraCalibration
    right: CameraCalibration
    R: np.ndarray                 # x_right = R x_left + T
    T_m: np.ndarray
    rms_stereo_px: float
    rectification_rms_px: float   # RMS vertical disparity of rectified corners
    epipolar_rms_px: float        # RMS distance of corners from their epipolar lines
    pairs: list[PairRecord] = field(default_factory=list)

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.T_m))

    @property
    def used(self) -> list[PairRecord]:
        return [p for p in self.pairs if p.rejected is None]


def _mono(views: list[BoardView], spec: BoardSpec, size: tuple[int, int]):
    obj = [spec.object_points_m()[v.ids].astype(np.float32) for v in views]
    img = [v.corners_px.astype(np.float32).reshape(-1, 1, 2) for v in views]
    rms, K, D, rvecs, tvecs, _, _, per_view = cv2.calibrateCameraExtended(
        obj, img, size, None, None, flags=0)
    return float(rms), K, D.reshape(-1), per_view.reshape(-1)


def _common(vl: BoardView, vr: BoardView) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    ids, il, ir = np.intersect1d(vl.ids, vr.ids, return_indices=True)
    return ids, vl.corners_px[il], vr.corners_px[ir]


def _stereo(pairs: list[PairRecord], spec: BoardSpec, size, Kl, Dl, Kr, Dr):
    obj, pl, pr = [], [], []
    for p in pairs:
        ids, a, b = _common(p.view_left, p.view_right)
        obj.append(spec.object_points_m()[ids].astype(np.float32))
        pl.append(a.astype(np.float32).reshape(-1, 1, 2))
        pr.append(b.astype(np.float32).reshape(-1, 1, 2))
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-6)
    out = cv2.stereoCalibrateExtended(obj, pl, pr, Kl.copy(), Dl.copy(), Kr.copy(), Dr.copy(), size,
                                      None, None, flags=cv2.CALIB_FIX_INTRINSIC, criteria=crit)
    rms, R, T, F, per_view = out[0], out[5], out[6], out[8], out[11]
    return float(rms), R, T.reshape(3), F, per_view.reshape(len(pairs), 2)


def _rectification_errors(pairs, size, Kl, Dl, Kr, Dr, R, T, F) -> tuple[float, float]:
    R1, R2, P1, P2, *_ = cv2.stereoRectify(Kl, Dl, Kr, Dr, size, R, T.reshape(3, 1), alpha=0)
    dy, epi = [], []
    for p in pairs:
        _, a, b = _common(p.view_left, p.view_right)
        ra = cv2.undistortPoints(a.reshape(-1, 1, 2), Kl, Dl, R=R1, P=P1).reshape(-1, 2)
        rb = cv2.undistortPoints(b.reshape(-1, 1, 2), Kr, Dr, R=R2, P=P2).reshape(-1, 2)
        dy.append(ra[:, 1] - rb[:, 1])
        # epipolar distance on undistorted pixels (F relates undistorted pixel coordinates)
        ua = cv2.undistortPoints(a.reshape(-1, 1, 2), Kl, Dl, P=Kl).reshape(-1, 2)
        ub = cv2.undistortPoints(b.reshape(-1, 1, 2), Kr, Dr, P=Kr).reshape(-1, 2)
        lines = cv2.computeCorrespondEpilines(ua.reshape(-1, 1, 2), 1, F).reshape(-1, 3)
        epi.append(np.abs(np.sum(lines[:, :2] * ub, axis=1) + lines[:, 2]))
    dy = np.concatenate(dy)
    epi = np.concatenate(epi)
    return float(np.sqrt(np.mean(dy**2))), float(np.sqrt(np.mean(epi**2)))


def detect_pairs(pairs: list[tuple[str, Path, Path]], spec: BoardSpec,
                 progress=None) -> tuple[list[PairRecord], tuple[int, int]]:
    """Detect the board in every image; returns the records and the common image size.

    Images of different sizes are an error (a calibration holds for one resolution).
    """
    det = BoardDetector(spec)
    records: list[PairRecord] = []
    size: tuple[int, int] | None = None
    size_of: Path | None = None
    for key, lf, rf in pairs:
        rec = PairRecord(key, lf, rf)
        for side, f in (("left", lf), ("right", rf)):
            g = read_gray(f)
            s = (g.shape[1], g.shape[0])
            if size is None:
                size, size_of = s, f
            elif s != size:
                raise CalibrationError(f"images of different sizes: {f} is {s[0]}x{s[1]}, "
                                       f"{size_of} is {size[0]}x{size[1]} "
                                       "(calibrate one resolution at a time)")
            view, reason = det.detect(g)
            setattr(rec, f"view_{side}", view)
            if view is None and rec.rejected is None:
                rec.rejected = f"{side}: {reason}"
        if rec.rejected is None:
            ids, _, _ = _common(rec.view_left, rec.view_right)
            if len(ids) < 6:
                rec.rejected = f"only {len(ids)} board corners seen in both images (need 6)"
        records.append(rec)
        if progress is not None:
            progress()
    assert size is not None
    return records, size


def calibrate_stereo(records: list[PairRecord], spec: BoardSpec, size: tuple[int, int],
                     reject_factor: float = 3.0, reject_floor_px: float = 1.0,
                     min_pairs: int = 3) -> StereoCalibration:
    """Mono + stereo calibration of the detected pairs, rejecting outlier pairs.

    A pair is rejected when its stereo RMS reprojection error exceeds
    ``max(reject_factor x median, reject_floor_px)``; the calibration is then
    repeated without it (up to three rounds).
    """
    for _round in range(4):
        good = [r for r in records if r.rejected is None]
        if len(good) < min_pairs:
            reasons = "; ".join(f"{r.key or r.left.name}: {r.rejected}" for r in records if r.rejected)
            raise CalibrationError(f"only {len(good)} usable image pairs (need {min_pairs}); "
                                   f"rejected: {reasons or 'none'}")
        rms_l, Kl, Dl, pv_l = _mono([r.view_left for r in good], spec, size)
        rms_r, Kr, Dr, pv_r = _mono([r.view_right for r in good], spec, size)
        rms_s, R, T, F, pv_s = _stereo(good, spec, size, Kl, Dl, Kr, Dr)
        for r, el, er, es in zip(good, pv_l, pv_r, pv_s, strict=True):
            r.rms_left_px, r.rms_right_px = float(el), float(er)
            r.rms_stereo_px = float(np.sqrt((es[0] ** 2 + es[1] ** 2) / 2))
        errs = np.array([r.rms_stereo_px for r in good])
        limit = max(reject_factor * float(np.median(errs)), reject_floor_px)
        bad = [r for r in good if r.rms_stereo_px > limit]
        if not bad or _round == 3 or len(good) - len(bad) < min_pairs:
            break
        for r in bad:
            r.rejected = (f"stereo reprojection error {r.rms_stereo_px:.2f} px > {limit:.2f} px "
                          f"({reject_factor:g} x median)")
    rect, epi = _rectification_errors(good, size, Kl, Dl, Kr, Dr, R, T, F)
    return StereoCalibration(
        board=spec,
        left=CameraCalibration(size, Kl, Dl, rms_l, len(good)),
        right=CameraCalibration(size, Kr, Dr, rms_r, len(good)),
        R=R, T_m=T, rms_stereo_px=rms_s, rectification_rms_px=rect, epipolar_rms_px=epi,
        pairs=records)


def calibrate_mono(views: list[BoardView], spec: BoardSpec, size: tuple[int, int]) -> CameraCalibration:
    """Mono calibration (``cv2.calibrateCamera``, flags 0) of one camera's views."""
    rms, K, D, _ = _mono(views, spec, size)
    return CameraCalibration(size, K, D, rms, len(views))


def coverage_image(cal: StereoCalibration, scale: float = 0.5) -> np.ndarray:
    """BGR picture of where the board corners fell: left | right, one colour per pair.

    Rejected pairs are drawn as grey crosses; a 4x4 grid shows the image quarters.
    """
    w, h = cal.left.size_px
    sw, sh = max(1, int(w * scale)), max(1, int(h * scale))
    canvas = np.full((sh + 30, 2 * sw + 10, 3), 255, np.uint8)
    for side, x0 in (("left", 0), ("right", sw + 10)):
        cv2.rectangle(canvas, (x0, 0), (x0 + sw - 1, sh - 1), (0, 0, 0), 1)
        for k in range(1, 4):
            cv2.line(canvas, (x0 + k * sw // 4, 0), (x0 + k * sw // 4, sh - 1), (220, 220, 220), 1)
            cv2.line(canvas, (x0, k * sh // 4), (x0 + sw - 1, k * sh // 4), (220, 220, 220), 1)
        cv2.putText(canvas, f"{side} camera: {coverage_fraction(cal, side):.0%} of a 8x8 grid covered",
                    (x0 + 4, sh + 20), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
        for i, rec in enumerate(cal.pairs):
            view = getattr(rec, f"view_{side}")
            if view is None:
                continue
            hue = int(180 * i / max(1, len(cal.pairs)))
            col = cv2.cvtColor(np.uint8([[[hue, 255, 200]]]), cv2.COLOR_HSV2BGR)[0, 0].tolist()
            for x, y in view.corners_px * scale:
                p = (int(round(x)) + x0, int(round(y)))
                if rec.rejected:
                    cv2.drawMarker(canvas, p, (160, 160, 160), cv2.MARKER_TILTED_CROSS, 5, 1)
                else:
                    cv2.circle(canvas, p, 2, col, -1, cv2.LINE_AA)
    return canvas


def coverage_fraction(cal: StereoCalibration, side: str, cells: int = 8) -> float:
    """Fraction of an cells x cells grid over the image holding a used board corner."""
    w, h = cal.left.size_px
    hit = np.zeros((cells, cells), bool)
    for rec in cal.used:
        v = getattr(rec, f"view_{side}")
        ix = np.clip((v.corners_px[:, 0] / w * cells).astype(int), 0, cells - 1)
        iy = np.clip((v.corners_px[:, 1] / h * cells).astype(int), 0, cells - 1)
        hit[iy, ix] = True
    return float(hit.mean())


def mount_rotation(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """R_body_from_left_cam for a camera turned from looking straight ahead, level.

    Mount angles in the body frame (FRD): ``yaw_deg`` turns the camera to starboard
    (positive = looks right of the bow), ``pitch_deg`` tilts it up (positive = looks up),
    ``roll_deg`` rotates it about its optical axis (positive = image turns clockwise as
    seen from behind, i.e. the camera's top leans to starboard). Zero angles give the
    default [[0,0,1],[1,0,0],[0,1,0]].
    """
    from vispos.geometry import rot_x, rot_y, rot_z

    R0 = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    r, p, y = np.radians([roll_deg, pitch_deg, yaw_deg])
    return rot_z(y) @ rot_y(p) @ rot_x(r) @ R0


def config_sections(cal: StereoCalibration, mount: dict | None = None) -> dict:
    """The ``cameras`` and ``stereo`` (and ``mount``) sections of a vispos config."""
    def cam(c: CameraCalibration) -> dict:
        return {"size_px": [int(c.size_px[0]), int(c.size_px[1])],
                "K": [[float(v) for v in row] for row in c.K],
                "D": [float(v) for v in c.D]}

    out = {"cameras": {"left": cam(cal.left), "right": cam(cal.right)},
           "stereo": {"R": [[float(v) for v in row] for row in cal.R],
                      "T_m": [float(v) for v in cal.T_m]}}
    if mount is not None:
        out["mount"] = mount
    return out
