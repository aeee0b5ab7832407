"""What the pipeline makes of one image: every decoded marker, why it is used or not, its
corners, the corner sigma the fixes would use, and (with intrinsics and a size) its range
and bearing with their 1-sigma. Behind ``vispos detect`` (vispos/cli/detect.py).

Frames: pixel coordinates are OpenCV's (x right, y down, origin at the centre of the
top-left pixel); range and bearing are in the camera frame (OpenCV: x right, y down, z
forward), bearing positive to the right of the optical axis, elevation positive up.

The numbers come from the same code the pipeline runs: :class:`MarkerDetector` for the
corners (the config's ``aruco.corner_refinement``, ``aruco.min_marker_px``), and a
:class:`FixMaker`'s mono fix (IPPE, Gauss-Newton covariance from the corner sigma) for
range and bearing. One image is the first frame the FixMaker sees: the corner sigma is
the edge-fit model's (``aruco.edge_noise_scale`` x the edge noise, contrast and blur
terms) before any learned per-camera value (``aruco.residual_sigma_scale``, learned
over the first ``aruco.residual_min_fixes`` sharp mono fixes of a run).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from vispos.config import CAMERA_MATRIX_FORM, camera_matrix_problem
from vispos.errors import VisposError
from vispos.fixes.maker import FixMaker, FixSettings
from vispos.geometry import CameraGeometry, MarkerGeometry, Rig, ned_from_marker
from vispos.vision.detection import MarkerDetector, gray8, min_side_px

# what a decoded marker is to the pipeline
USED, UNMAPPED, TOO_SMALL = "used", "unmapped", "too_small"


@dataclass
class Intrinsics:
    """A camera's K (3x3, px) and OpenCV distortion D, and the image size (w, h px) they
    are for, when the file says so."""

    K: np.ndarray
    D: np.ndarray
    size_px: tuple[int, int] | None
    source: str


@dataclass
class MarkerReport:
    """One decoded marker of one image (lengths in px unless the name says otherwise)."""

    marker_id: int
    status: str  # USED | UNMAPPED | TOO_SMALL
    corners_px: np.ndarray  # OpenCV's detectMarkers corners, unrefined (TL TR BR BL)
    side_px: float  # mean side length
    min_side_px: float  # shortest side (what aruco.min_marker_px is compared with)
    refined_corners_px: np.ndarray | None = None  # the pipeline's refined corners (not too_small)
    duplicate: bool = False  # another copy of this id in the same image
    corner_sigma_px: float | None = None
    edge_noise_px: float | None = None
    edge_blur_px: float | None = None
    edge_contrast: float | None = None
    size_m: float | None = None
    range_m: float | None = None
    range_sigma_m: float | None = None
    bearing_deg: float | None = None
    bearing_sigma_deg: float | None = None
    elevation_deg: float | None = None
    elevation_sigma_deg: float | None = None
    reproj_px: float | None = None
    rvec: np.ndarray | None = None  # marker pose in the camera frame, for the overlay axes
    tvec_m: np.ndarray | None = None

    def to_dict(self) -> dict:
        d = {"id": self.marker_id, "status": self.status, "duplicate": self.duplicate,
             "corners_px": _round(self.corners_px, 3),
             "refined_corners_px": _round(self.refined_corners_px, 3),
             "side_px": _round(self.side_px, 3), "min_side_px": _round(self.min_side_px, 3)}
        for k in ("corner_sigma_px", "edge_noise_px", "edge_blur_px", "edge_contrast",
                  "size_m", "range_m", "range_sigma_m", "bearing_deg", "bearing_sigma_deg",
                  "elevation_deg", "elevation_sigma_deg", "reproj_px"):
            v = getattr(self, k)
            d[k] = None if v is None or not math.isfinite(v) else round(float(v), 6)
        return d


@dataclass
class ImageReport:
    """All decoded markers of one image."""

    path: str
    size_px: tuple[int, int]
    markers: list[MarkerReport] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)  # why no range / bearing, ...
    overlay: str | None = None

    def to_dict(self) -> dict:
        return {"image": self.path, "size_px": list(self.size_px),
                "markers": [m.to_dict() for m in self.markers], "notes": self.notes,
                "overlay": self.overlay}


def _round(a, nd):
    if a is None:
        return None
    if isinstance(a, float):
        return round(a, nd)
    return np.round(np.asarray(a, dtype=float), nd).tolist()


def read_image(path: str | Path) -> np.ndarray:
    """Any image file OpenCV decodes, as stored (gray, BGR or BGRA; 8 or 16 bit); a
    VisposError naming the file when it is missing or not an image."""
    p = Path(path)
    if not p.exists():
        raise VisposError(f"{p}: no such file")
    if p.is_dir():
        raise VisposError(f"{p}: is a directory, not an image")
    try:
        buf = np.fromfile(p, dtype=np.uint8)
    except OSError as exc:
        raise VisposError(f"{p}: cannot read ({exc.strerror or exc})") from None
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if img is None or img.size == 0:
        raise VisposError(f"{p}: not an image OpenCV can read")
    try:
        gray8(img)
    except ValueError as exc:
        raise VisposError(f"{p}: {exc}") from None
    return img


def read_intrinsics(path: str | Path, camera: str = "left") -> Intrinsics:
    """K and D from a calibration file: the YAML ``vispos calibrate`` writes (or any vispos
    config: its ``cameras.<camera>``), or an OpenCV FileStorage file (YAML, XML or JSON with
    ``camera_matrix`` / ``cameraMatrix`` and ``distortion_coefficients`` /
    ``dist_coeffs`` / ``distCoeffs``, and ``image_width`` / ``image_height`` when present,
    as OpenCV's calibration samples write them)."""
    p = Path(path)
    if not p.is_file():
        raise VisposError(f"--calibration {p}: no such file")
    text = p.read_text(errors="replace")
    if not text.lstrip().startswith("%YAML") and p.suffix.lower() in (".yaml", ".yml"):
        import yaml

        try:
            data = yaml.safe_load(text)
        except yaml.YAMLError:
            data = None
        cams = data.get("cameras") if isinstance(data, dict) else None
        if isinstance(cams, dict):
            c = cams.get(camera)
            if not isinstance(c, dict):
                raise VisposError(f"--calibration {p}: no cameras.{camera} "
                                  f"(have: {', '.join(map(str, cams))})")
            try:
                K = np.asarray(c["K"], dtype=float).reshape(3, 3)
                D = np.asarray(c.get("D", [0.0] * 5), dtype=float).ravel()
                size = c.get("size_px")
                size = (int(size[0]), int(size[1])) if size is not None else None
            except (KeyError, TypeError, ValueError, IndexError) as exc:
                raise VisposError(f"--calibration {p}: cameras.{camera} needs K (3x3), "
                                  f"D and size_px ({exc})") from None
            return _checked(Intrinsics(K, D, size, f"{p} cameras.{camera}"), p)
    return _checked(_read_filestorage(p), p)


def _read_filestorage(p: Path) -> Intrinsics:
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except Exception:  # cv2.error, or SystemError around it for a file it cannot parse
        fs = None
    if fs is None or not fs.isOpened():
        raise VisposError(f"--calibration {p}: neither a vispos calibration (cameras.left.K) "
                          "nor an OpenCV FileStorage file")
    try:
        def mat(*names):
            for n in names:
                node = fs.getNode(n)
                if not node.empty():
                    m = node.mat()
                    if m is not None:
                        return np.asarray(m, dtype=float)
            return None

        K = mat("camera_matrix", "cameraMatrix", "K")
        D = mat("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")
        w, h = fs.getNode("image_width"), fs.getNode("image_height")
        size = (int(w.real()), int(h.real())) if not w.empty() and not h.empty() else None
    finally:
        fs.release()
    if K is None or K.size != 9:
        raise VisposError(f"--calibration {p}: no camera_matrix (3x3) in it")
    return Intrinsics(K.reshape(3, 3), np.zeros(5) if D is None else D.ravel(), size, str(p))


def _checked(intr: Intrinsics, p: Path) -> Intrinsics:
    K, D = intr.K, intr.D
    why = camera_matrix_problem(K) if np.isfinite(K).all() else CAMERA_MATRIX_FORM
    if why is not None:
        raise VisposError(f"--calibration {p}: {why}")
    if D.size not in (4, 5, 8, 12, 14) or not np.isfinite(D).all():
        raise VisposError(f"--calibration {p}: distortion must have 4, 5, 8, 12 or 14 "
                          f"finite coefficients, got {D.size}")
    return intr


class ImageInspector:
    """Runs the pipeline's detection and mono fix on single images.

    ``aruco``: a validated ArucoConfig (dictionary, refinement, min_marker_px, the corner
    noise model). ``map_sizes_m``: id -> black square side (m) of the marker map, or None
    when there is no map (then every decoded id is reported as used). ``default_size_m``:
    the side of markers the map does not hold (``--size-m``), or None. ``intrinsics``:
    the camera's, or None (no range or bearing then). ``camera``: its name in the config.
    """

    def __init__(self, aruco, map_sizes_m: dict[int, float] | None,
                 default_size_m: float | None, intrinsics: Intrinsics | None,
                 camera: str = "left"):
        from vispos.vision.dictionaries import dictionary_size

        self.aruco = aruco
        self.map_sizes_m = map_sizes_m
        self.default_size_m = default_size_m
        self.intrinsics = intrinsics
        self.camera = camera
        intr = {camera: (intrinsics.K, intrinsics.D)} if intrinsics is not None else None
        # every id of the dictionary is refined and measured; the map decides what is used
        self.detector = MarkerDetector(aruco.dictionary, range(dictionary_size(aruco.dictionary)),
                                       aruco.corner_refinement, aruco.min_marker_px,
                                       intrinsics=intr,
                                       photometric_max_side_px=aruco.photometric_max_side_px,
                                       image_gamma=aruco.image_gamma)
        self.settings = FixSettings.from_aruco(aruco)
        # how the markers say the camera encodes its pixels, over every image inspected
        # (vispos/setup/encoding.py: the used markers, up to its MAX_MARKERS)
        from vispos.setup.encoding import EncodingSurvey

        self.encoding = EncodingSurvey()

    def size_m(self, marker_id: int) -> float | None:
        if self.map_sizes_m is not None and marker_id in self.map_sizes_m:
            return self.map_sizes_m[marker_id]
        return self.default_size_m

    def inspect(self, image: np.ndarray, path: str = "") -> ImageReport:
        gray = gray8(image)
        h, w = gray.shape[:2]
        rep = ImageReport(path, (w, h))
        corners, ids = self.detector.detect_raw(gray)
        reports: list[MarkerReport] = []
        for c, mid in zip(corners, ids, strict=True):
            shortest = min_side_px(c)  # what the detector compares with min_marker_px
            if shortest < self.detector.min_marker_px:
                status = TOO_SMALL
            elif self.map_sizes_m is not None and mid not in self.map_sizes_m:
                status = UNMAPPED
            else:
                status = USED
            mean_side = float(np.linalg.norm(np.roll(c, -1, axis=0) - c, axis=1).mean())
            reports.append(MarkerReport(mid, status, c, mean_side, shortest))
        counts = Counter(r.marker_id for r in reports)
        for r in reports:
            r.duplicate = counts[r.marker_id] > 1
        measured = [r for r in reports if r.status != TOO_SMALL]
        obs = self.detector.observations(gray, [r.corners_px for r in measured],
                                         [r.marker_id for r in measured], 0.0, self.camera)
        # observations() keeps its input's order and drops none of these (large enough,
        # and every id is "mapped" for this detector)
        if len(obs) != len(measured):
            raise AssertionError("the detector dropped a marker it was given")
        fm, cam = self._fix_maker(rep, measured)
        if fm is not None:
            obs = fm.with_residual_sigma(fm.smooth_edge_noise(obs))
        for r, o in zip(measured, obs, strict=True):
            if r.status == USED and not r.duplicate:
                self.encoding.add(gray, o, self.detector.cells_of(r.marker_id))
            r.refined_corners_px = o.corners_px
            r.corner_sigma_px = self.settings.sigma_px(o)
            r.edge_noise_px, r.edge_blur_px = o.edge_noise_px, o.edge_blur_px
            r.edge_contrast = o.edge_contrast
            r.size_m = self.size_m(r.marker_id)
            if fm is not None and r.size_m is not None:
                self._range_bearing(fm, cam, o, r)
        order = {USED: 0, UNMAPPED: 1, TOO_SMALL: 2}
        rep.markers = sorted(reports, key=lambda r: (order[r.status], r.marker_id))
        return rep

    def _fix_maker(self, rep: ImageReport, measured: list[MarkerReport]
                   ) -> tuple[FixMaker | None, CameraGeometry | None]:
        intr = self.intrinsics
        if intr is None:
            rep.notes.append("no intrinsics (give --config or --calibration): no range or bearing")
            return None, None
        if intr.size_px is not None and tuple(intr.size_px) != rep.size_px:
            rep.notes.append(f"the image is {rep.size_px[0]}x{rep.size_px[1]} px but the "
                             f"intrinsics ({intr.source}) are for {intr.size_px[0]}x"
                             f"{intr.size_px[1]} px: no range or bearing")
            return None, None
        sizes = {r.marker_id: self.size_m(r.marker_id) for r in measured}
        if any(s is None for s in sizes.values()):
            rep.notes.append("no marker size (give --size-m, or --config with the id in its "
                             "map): no range or bearing for "
                             + ", ".join(str(i) for i, s in sorted(sizes.items()) if s is None))
        markers = {i: MarkerGeometry(i, s, np.zeros(3), ned_from_marker(0.0))
                   for i, s in sizes.items() if s is not None}
        # the camera alone: body frame = camera frame, so the fix's body vector is in camera axes
        cam = CameraGeometry(self.camera, rep.size_px, intr.K, intr.D, np.eye(3), np.zeros(3))
        rig = Rig(cam, None, markers, None, None)
        return FixMaker(rig, self.settings), cam

    @staticmethod
    def _range_bearing(fm: FixMaker, cam: CameraGeometry, o, r: MarkerReport) -> None:
        if o.marker_id not in fm.rig.markers:
            return
        f = fm.mono_fix(cam, o, None)
        if f is None:
            return
        t = np.asarray(f.p_marker_body_m, dtype=float)  # camera frame (body = camera here)
        C = np.asarray(f.cov_body_m2, dtype=float)
        rng = float(np.linalg.norm(t))
        u = t / rng
        x, y, z = t
        hxz = math.hypot(x, z)
        # d atan2(x, z); d atan2(-y, hypot(x, z))
        jb = np.array([z, 0.0, -x]) / (hxz * hxz)
        je = np.array([x * y / hxz, -hxz, z * y / hxz]) / (rng * rng)
        r.range_m, r.range_sigma_m = rng, math.sqrt(max(u @ C @ u, 0.0))
        r.bearing_deg = math.degrees(math.atan2(x, z))
        r.bearing_sigma_deg = math.degrees(math.sqrt(max(jb @ C @ jb, 0.0)))
        r.elevation_deg = math.degrees(math.atan2(-y, hxz))
        r.elevation_sigma_deg = math.degrees(math.sqrt(max(je @ C @ je, 0.0)))
        r.reproj_px = f.reproj_px
        pose = fm.marker_pose_in_camera(cam, o)
        if pose is not None:
            r.rvec, r.tvec_m = pose


# overlay colours (BGR)
_COLOURS = {USED: (60, 200, 60), UNMAPPED: (0, 165, 255), TOO_SMALL: (60, 60, 230)}


def draw_overlay(image: np.ndarray, rep: ImageReport, intrinsics: Intrinsics | None) -> np.ndarray:
    """A BGR copy of ``image`` with each decoded marker's outline (green: used, orange: not
    in the map, red: too small), its first corner (TL) as a dot, its id, and where its pose
    is known the marker's axes (x red, y green, z blue, half a side long)."""
    g = gray8(image)
    src = np.asarray(image)
    out = src.copy() if src.ndim == 3 and src.shape[2] == 3 and src.dtype == np.uint8 \
        else cv2.cvtColor(g, cv2.COLOR_GRAY2BGR)
    scale = max(1.0, max(rep.size_px) / 1000.0)
    thick = max(1, int(round(scale)))
    for m in rep.markers:
        col = _COLOURS[m.status]
        c = m.refined_corners_px if m.refined_corners_px is not None else m.corners_px
        pts = np.round(np.asarray(c) * 16).astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(out, [pts], True, col, thick, cv2.LINE_AA, shift=4)
        c0 = tuple(int(v) for v in np.round(np.asarray(c[0]) * 16))
        cv2.circle(out, c0, int(3 * scale * 16), col, -1, cv2.LINE_AA, shift=4)
        if m.rvec is not None and intrinsics is not None and m.size_m is not None:
            cv2.drawFrameAxes(out, intrinsics.K, intrinsics.D, m.rvec, m.tvec_m,
                              0.5 * m.size_m, thick)
        label = str(m.marker_id) + {USED: "", UNMAPPED: " unmapped", TOO_SMALL: " small"}[m.status]
        lo = np.asarray(c).min(axis=0)  # the label above the marker, clear of its axes
        org = (int(lo[0]), int(max(lo[1] - 6 * scale, 12 * scale)))
        cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, (0, 0, 0),
                    thick + 2, cv2.LINE_AA)
        cv2.putText(out, label, org, cv2.FONT_HERSHEY_SIMPLEX, 0.5 * scale, col, thick,
                    cv2.LINE_AA)
    return out
