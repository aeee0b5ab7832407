"""ArUco detection: one camera image -> MarkerObservations of mapped markers.

Markers are identified by their decoded id only; ids not in the map are
counted, never used. Corner refinement is a measured choice (BRIEF, library
facts; ``bench/corners.py``):

* ``edge_fit`` (default): each of the four sides is located to sub-pixel
  precision along its normal (centroid of the intensity gradient across the
  black-to-white edge, at many points along the side), the points are
  undistorted, a straight line is fitted to each side and the corners are the
  intersections, distorted back. Unbiased, and on the independent sample
  recording about twice as precise as ``apriltag_roi`` (median corner error
  0.17 px vs 0.37 px, ``bench/corners.py``); ~0.1 ms per marker. On small markers
  (mean side up to ``aruco.photometric_max_side_px``) the window, the blur and the next
  bits' edges overlap and the centroid leans (0.07-0.23 px rms there); their corners are
  then refined by the photometric fit of the whole pattern (vispos/vision/photometric.py,
  0.016-0.059 px), from the edge fit's.
* ``apriltag_roi``: full-frame detection without refinement (fast),
  then OpenCV's AprilTag refinement re-run on a crop around each mapped marker.
  AprilTag's corners come back shifted by +0.5 px in x and y (its pixel-centre
  convention differs from OpenCV's, AprilRobotics/apriltag issue 121); we
  subtract it. Where the crop fails (AprilTag loses a few per cent of
  detections) the marker falls back to ``subpix`` corners, so nothing is lost.
* ``subpix``: ``cv2.cornerSubPix`` with a window scaled to the marker's cell size.
* ``none``: the contour corners, biased ~0.5 px inward (ranges come out long).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from vispos.config import ArucoConfig
from vispos.records import MarkerObservation
from vispos.vision.dictionaries import make_dictionary
from vispos.vision.photometric import PhotometricFit, marker_cells, refine_photometric

APRILTAG_OFFSET_PX = 0.5
REFINEMENTS = ("edge_fit", "apriltag_roi", "subpix", "none")


def gray8(image: np.ndarray) -> np.ndarray:
    """The 8-bit single-channel image detection works on, from what a user may hand it.

    2-D uint8 comes back as it is (no copy); OpenCV's colour layouts are converted with
    its own weights (3 channels BGR, 4 channels BGRA, 1 channel squeezed); 16-bit images
    are scaled by 255 / 65535. Anything else (float, signed, other channel counts, empty)
    raises ValueError saying what it got."""
    a = np.asarray(image)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.dtype == np.uint16:
        a = cv2.convertScaleAbs(a, alpha=255.0 / 65535.0)
    if a.dtype != np.uint8 or a.size == 0 or a.ndim not in (2, 3) \
            or (a.ndim == 3 and a.shape[2] not in (3, 4)):
        raise ValueError(f"image must be 8- or 16-bit gray, BGR or BGRA, got {a.dtype} "
                         f"of shape {a.shape}")
    if a.ndim == 3:
        a = cv2.cvtColor(a, cv2.COLOR_BGR2GRAY if a.shape[2] == 3 else cv2.COLOR_BGRA2GRAY)
    return a


@dataclass
class DetectionStats:
    """Counters a detector keeps (for the run summary and health)."""

    images: int = 0
    mapped: int = 0
    unmapped: int = 0
    too_small: int = 0
    refine_fallbacks: int = 0
    photometric: int = 0  # corners from the photometric fit (small markers)
    photometric_fallbacks: int = 0  # small markers whose photometric fit failed: edge fit kept
    duplicates: int = 0  # extra copies of an id in one image
    unmapped_ids: dict[int, int] = field(default_factory=dict)


class MarkerDetector:
    """Finds mapped markers in camera images (gray, BGR or BGRA, 8 or 16 bit: :func:`gray8`).

    ``dictionary``: an OpenCV predefined dictionary in any spelling the config takes.
    ``mapped_ids``: the ids in the marker map (others are counted and dropped).
    ``refinement``: one of REFINEMENTS.
    ``min_marker_px``: markers whose shortest side is shorter (px; None: the default of the
    config's ``aruco.min_marker_px``) are counted
    (``stats.too_small``) and dropped.
    ``intrinsics``: camera name -> (K, D), used by ``edge_fit`` to fit the
    sides as straight lines in undistorted coordinates. Without it they are fitted in
    pixels; with it, a camera name it does not hold is an error (ValueError), not a
    silent fit in pixels.
    ``photometric_max_side_px``: with ``edge_fit``, markers whose mean side is at most this
    (px; None: the config's ``aruco.photometric_max_side_px`` default; 0: none) have their
    corners refined by the photometric fit of their pattern (vispos/vision/photometric.py),
    which leaves its own corner sigma and correlation on the observation; where it fails
    the edge fit's corners stand (``stats.photometric_fallbacks``).
    """

    def __init__(self, dictionary: str, mapped_ids, refinement: str = "edge_fit",
                 min_marker_px: float | None = None, params: cv2.aruco.DetectorParameters | None = None,
                 intrinsics: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
                 photometric_max_side_px: float | None = None, image_gamma: float = 1.0):
        if refinement not in REFINEMENTS:
            raise ValueError(f"corner refinement must be one of {', '.join(REFINEMENTS)}, "
                             f"got {refinement!r}")
        self.intrinsics = dict(intrinsics or {})
        self.dictionary = make_dictionary(dictionary)
        self.bits = self.dictionary.markerSize
        self.mapped_ids = frozenset(int(i) for i in mapped_ids)
        self.refinement = refinement
        self.min_marker_px = float(ArucoConfig.model_fields["min_marker_px"].default
                                   if min_marker_px is None else min_marker_px)
        self.photometric_max_side_px = float(
            ArucoConfig.model_fields["photometric_max_side_px"].default
            if photometric_max_side_px is None else photometric_max_side_px)
        self._cells: dict[int, np.ndarray] = {}
        # aruco.image_gamma: the lookup table that takes an encoded image back to linear
        self._linear_lut = None if image_gamma == 1.0 else linear_table(image_gamma)
        p = params or cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, p)
        pa = cv2.aruco.DetectorParameters()
        pa.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
        self._april = cv2.aruco.ArucoDetector(self.dictionary, pa)
        self.stats = DetectionStats()

    def detect_raw(self, image: np.ndarray) -> tuple[list[np.ndarray], list[int]]:
        """All decoded markers (any id), contour corners, as (list of 4x2, ids)."""
        return _decoded(self._detector, image)

    def raw_detector(self) -> Callable[[np.ndarray], tuple[list[np.ndarray], list[int]]]:
        """A :meth:`detect_raw` on an OpenCV detector of its own (same dictionary and
        parameters), for another thread: one ``cv2.aruco.ArucoDetector`` is not shared
        between threads."""
        det = cv2.aruco.ArucoDetector(self.dictionary, self._detector.getDetectorParameters())
        return lambda image: _decoded(det, image)

    def linear(self, image: np.ndarray) -> np.ndarray:
        """The 8-bit gray ``image`` taken back to linear intensity (``aruco.image_gamma``): the
        edge fit finds an edge where the blurred step's gradient is, and the photometric fit
        models a linear mix of black and white; on an encoded image (sRGB-like, gamma 2.2) both
        lean towards the black and a square shrinks (on our long-range scenes rendered with
        gamma 2.2 and read as linear: aided NEES 2.1, one output outside its ellipse). The
        image itself where the encoding is linear."""
        return image if self._linear_lut is None else cv2.LUT(image, self._linear_lut)

    def detect(self, image: np.ndarray, t_s: float, camera: str) -> list[MarkerObservation]:
        """Mapped markers in ``image`` with refined corners (distorted px)."""
        self.stats.images += 1
        image = gray8(image)
        corners, ids = self.detect_raw(image)
        return self.observations(image, corners, ids, t_s, camera)

    def observations(self, image: np.ndarray, corners: list[np.ndarray], ids: list[int],
                     t_s: float, camera: str) -> list[MarkerObservation]:
        """Mapped, large enough markers among raw detections (full-image px; copies of one id
        flagged ``duplicate``),
        with corners refined on ``image``. Shared by full-frame and ROI detection
        (vispos/vision/tracking.py), so both apply exactly the same rules. The corners are
        refined on the image taken back to linear (:meth:`linear`)."""
        image = self.linear(gray8(image))
        if self.refinement == "edge_fit" and self.intrinsics and camera not in self.intrinsics:
            raise ValueError(f"no intrinsics for camera {camera!r} (have: "
                             f"{', '.join(sorted(self.intrinsics))}): its edge fit would "
                             "ignore the lens distortion")
        out: list[MarkerObservation] = []
        seen: set[int] = set()
        todo: list[tuple[np.ndarray, int, float]] = []
        for c, mid in zip(corners, ids, strict=True):
            if mid not in self.mapped_ids:
                self.stats.unmapped += 1
                self.stats.unmapped_ids[mid] = self.stats.unmapped_ids.get(mid, 0) + 1
                continue
            side = min_side_px(c)
            if side < self.min_marker_px:
                self.stats.too_small += 1
                continue
            if mid in seen:
                self.stats.duplicates += 1
            seen.add(mid)
            todo.append((c, mid, side))
        fits: list = [None] * len(todo)
        if self.refinement == "edge_fit" and todo:
            # the edge fits of all markers of the image in one go
            K, D = self.intrinsics[camera] if self.intrinsics else (None, None)
            fits = refine_edge_fit_many(image, [c for c, _, _ in todo],
                                        [side / (self.bits + 2) for _, _, side in todo], K, D)
        refined = [self._refine(image, c, mid, side, fit)
                   for (c, mid, side), fit in zip(todo, fits, strict=True)]
        edged = [k for k, (_, noise) in enumerate(refined) if noise is not None]
        cells = [todo[k][2] / (self.bits + 2) for k in range(len(todo))]
        # blur and border contrast of the edge-fitted markers, in one remap
        blur, contrast = edge_measures_many(image, [refined[k][0] for k in edged],
                                            [cells[k] for k in edged])
        blurs = dict(zip(edged, blur, strict=True))
        contrasts = dict(zip(edged, contrast, strict=True))
        for k, ((_, mid, _), (corners, edge_noise)) in enumerate(zip(todo, refined, strict=True)):
            self.stats.mapped += 1
            window = None if edge_noise is None else edge_window_px(cells[k])
            out.append(self._with_photometric(image, MarkerObservation(
                t_s, camera, mid, corners, edge_noise, edge_contrast=contrasts.get(k),
                edge_blur_px=blurs.get(k), edge_window_px=window)))
        # Two copies of one id in one image (a phantom copy, a decoy): both are kept and
        # flagged; the FixMaker keeps the one that fits the map, or neither.
        counts = {mid: sum(o.marker_id == mid for o in out) for mid in seen}
        return [replace(o, duplicate=True) if counts[o.marker_id] > 1 else o for o in out]

    def with_photometric(self, image: np.ndarray, o: MarkerObservation) -> MarkerObservation:
        """``o`` (an edge-fit observation in ``image``) with its corners refined by the
        photometric fit where :meth:`photometric` takes it in: the fit's corners, sigma and
        correlation, the edge fit's corners kept beside them (``edge_corners_px``); else
        ``o`` as it is. The learned detector's markers come here too. ``image`` as the camera
        gave it (taken back to linear here, :meth:`linear`)."""
        return self._with_photometric(self.linear(gray8(image)), o)

    def _with_photometric(self, image: np.ndarray, o: MarkerObservation) -> MarkerObservation:
        """:meth:`with_photometric` on an image already linear."""
        if o.edge_noise_px is None:
            return o
        fit = self.photometric(image, o.corners_px, o.marker_id)
        if fit is None:
            return o
        return replace(o, corners_px=fit.corners_px, corner_fit_sigma_px=fit.sigma_px,
                       corner_fit_correlation=fit.correlation, edge_corners_px=o.corners_px)

    def photometric(self, image: np.ndarray, corners_px: np.ndarray, mid: int
                    ) -> PhotometricFit | None:
        """The photometric fit of marker ``mid`` from its edge-fit ``corners_px`` where its
        mean side is within ``photometric_max_side_px``, else None (counted in ``stats``
        when it was tried and failed)."""
        if not 0.0 < mean_side_px(corners_px) <= self.photometric_max_side_px:
            return None
        fit = refine_photometric(image, corners_px, self.cells_of(mid))
        if fit is None:
            self.stats.photometric_fallbacks += 1
        else:
            self.stats.photometric += 1
        return fit

    def cells_of(self, mid: int) -> np.ndarray:
        """Marker ``mid``'s cell pattern as the photometric fit models it
        (vispos.vision.photometric ``marker_cells``), made once per id."""
        cells = self._cells.get(mid)
        if cells is None:
            bits = self.dictionary.getBitsFromByteList(self.dictionary.bytesList[mid:mid + 1],
                                                       self.bits)
            cells = self._cells[mid] = marker_cells(bits)
        return cells

    def _refine(self, image: np.ndarray, c: np.ndarray, mid: int, side_px: float,
                fit: tuple[np.ndarray, float] | None) -> tuple[np.ndarray, float | None]:
        """Refined corners and, for edge_fit, the line-fit noise estimate (px).
        ``fit``: the marker's :func:`refine_edge_fit` result (edge_fit only)."""
        if self.refinement == "none":
            return c, None
        if self.refinement == "edge_fit":
            if fit is not None and np.abs(fit[0] - c).max() < max(2.0, 0.2 * side_px):
                return fit
            self.stats.refine_fallbacks += 1
        if self.refinement == "apriltag_roi":
            r = self._refine_apriltag(image, c, mid, side_px)
            if r is not None:
                return r, None
            self.stats.refine_fallbacks += 1
        return self._refine_subpix(image, c, side_px), None

    def _refine_apriltag(self, image, c, mid, side_px):
        h, w = image.shape[:2]
        # crop around the marker's centre, scaled with its size (quiet zone included)
        centre = c.mean(axis=0)
        half = 0.5 * np.ptp(c, axis=0).max() + max(8.0, 0.6 * side_px)
        x0 = int(max(0, np.floor(centre[0] - half)))
        y0 = int(max(0, np.floor(centre[1] - half)))
        x1 = int(min(w, np.ceil(centre[0] + half)))
        y1 = int(min(h, np.ceil(centre[1] + half)))
        crop = np.ascontiguousarray(image[y0:y1, x0:x1])
        corners, ids, _ = self._april.detectMarkers(crop)
        if ids is None:
            return None
        best = None
        for cc, i in zip(corners, ids.ravel(), strict=True):
            if int(i) != mid:
                continue
            cc = cc.reshape(4, 2).astype(np.float64) + [x0, y0] - APRILTAG_OFFSET_PX
            d = np.abs(cc - c).max()
            if d < max(3.0, 0.25 * side_px) and (best is None or d < best[0]):
                best = (d, cc)
        return None if best is None else best[1]

    def _refine_subpix(self, image, c, side_px):
        cell = side_px / (self.bits + 2)
        win = int(np.clip(round(cell * 0.4), 2, 10))
        pts = c.astype(np.float32).reshape(-1, 1, 2).copy()
        crit = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01)
        cv2.cornerSubPix(image, pts, (win, win), (-1, -1), crit)
        return pts.reshape(4, 2).astype(np.float64)


_NEXT = np.array([1, 2, 3, 0])
_ROT90 = np.array([-1.0, 1.0])
_ZERO3 = np.zeros(3)


_REMAP_MAX_ROWS = 32000  # cv2.remap wants maps below SHRT_MAX rows


_REMAP_ROW = 4096  # points per map row where _sample is given flat point lists


def _sample(image: np.ndarray, px: np.ndarray, py: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``image`` at float32 maps (px, py), as float64 (border replicated).
    Flat (1-D) maps of any length are sampled in rows of ``_REMAP_ROW`` points (cv2.remap
    wants maps below SHRT_MAX columns too: one row of 30 markers' edge points is longer)
    and come back flat."""
    if px.ndim == 1:
        n = len(px)
        pad = -n % _REMAP_ROW if n > _REMAP_ROW else 0
        if pad:
            px, py = np.concatenate([px, px[:pad]]), np.concatenate([py, py[:pad]])
        w = min(n, _REMAP_ROW) or 1
        return _sample(image, px.reshape(-1, w), py.reshape(-1, w)).ravel()[:n]
    parts = [cv2.remap(image, px[k:k + _REMAP_MAX_ROWS], py[k:k + _REMAP_MAX_ROWS],
                       cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
             for k in range(0, len(px), _REMAP_MAX_ROWS)]
    return (parts[0] if len(parts) == 1 else np.vstack(parts)).astype(np.float64)


def _decoded(det: cv2.aruco.ArucoDetector, image: np.ndarray) -> tuple[list[np.ndarray], list[int]]:
    """What ``det`` decodes in ``image``: contour corners (list of 4x2 float) and ids."""
    corners, ids, _ = det.detectMarkers(gray8(image))
    if ids is None:
        return [], []
    return [c.reshape(4, 2).astype(np.float64) for c in corners], [int(i) for i in ids.ravel()]


def linear_table(gamma: float) -> np.ndarray:
    """The 256-entry lookup table (``cv2.LUT``) taking an 8-bit image encoded
    ``pixel = 255 (linear / 255)^(1 / gamma)`` back to linear grey levels."""
    return np.clip(255.0 * (np.arange(256) / 255.0) ** float(gamma) + 0.5, 0, 255).astype(np.uint8)


def mean_side_px(c: np.ndarray) -> float:
    """The mean side (px) of a marker's 4x2 corners."""
    d = c[_NEXT] - c
    return float(np.add.reduce(np.sqrt(np.add.reduce(d * d, axis=1))) / 4.0)


def min_side_px(c: np.ndarray) -> float:
    """The shortest side (px) of a marker's 4x2 corners: what ``min_marker_px`` is compared with."""
    d = c[_NEXT] - c
    return float(np.minimum.reduce(np.sqrt(np.add.reduce(d * d, axis=1))))


def border_contrast(image: np.ndarray, corners_px: np.ndarray, cell_px: float) -> float:
    """Grey-level step across a marker's outer edge: quiet zone minus black border.

    Samples 8 points along each side at 0.6 cells (at most 6 px) inside and outside
    the refined edge and returns the median of the outside-minus-inside differences
    (image grey levels). Veiling glare and dusk lower it while the sensor noise stays,
    which is what the adaptive corner noise needs to know (vispos/fixes/maker.py).
    """
    c = np.asarray(corners_px, dtype=np.float64)
    d_px = float(np.clip(0.6 * cell_px, 1.0, 6.0))
    centre = c.mean(axis=0)
    s = np.linspace(0.2, 0.8, 8)[:, None]
    a = c
    b = np.roll(c, -1, axis=0)
    base = a[:, None, :] + s[None] * (b - a)[:, None, :]  # 4 x 8 x 2 points on the sides
    t = (b - a) / np.maximum(np.linalg.norm(b - a, axis=1, keepdims=True), 1e-9)
    n = np.stack([-t[:, 1], t[:, 0]], axis=1)
    n *= np.where(np.sum((centre - a) * n, axis=1) > 0, -1.0, 1.0)[:, None]  # outward
    pts = np.concatenate([base + d_px * n[:, None, :], base - d_px * n[:, None, :]]).reshape(-1, 2)
    v = cv2.remap(image, pts[:, 0].astype(np.float32).reshape(1, -1),
                  pts[:, 1].astype(np.float32).reshape(1, -1), cv2.INTER_LINEAR,
                  borderMode=cv2.BORDER_REPLICATE).astype(np.float64).reshape(2, -1)
    return float(np.median(v[0] - v[1]))


def edge_window_px(cell_px: float) -> float:
    """Half-width (px) of the edge fit's search window across a side: 0.7 cells, so it
    never reaches the neighbouring bit edges, within [1.5, 6] px."""
    return min(max(0.7 * float(cell_px), 1.5), 6.0)


def edge_blur(image: np.ndarray, corners_px: np.ndarray, cell_px: float) -> float:
    """Half-length (px) of the widest side's edge ramp: sqrt(3) x the rms width of the
    dark-to-bright gradient across the side (a box blur of length L gives L / 2).

    The profile across each side is averaged over 12 points along it (0.2 .. 0.8 of the
    side) and sampled every 0.5 px out to 1.4 search windows (at most 8 px) either side
    of the refined edge; only the ramp counts (the run of samples around the gradient's
    peak above 2 % of it: texture or bit edges further out are not the edge's blur).
    A sharp edge gives ~1 px (optics and pixel response); motion blur widens the sides
    across the motion. When the ramp outgrows the edge fit's window
    (:func:`edge_window_px`) the fitted edge is pulled towards the window's centre, an
    error the edge points' scatter does not show (vispos/fixes/maker.py). NaN when a side
    has no dark-to-bright step."""
    return edge_blur_many(image, [corners_px], [cell_px])[0]


def edge_blur_many(image: np.ndarray, corners_px: list[np.ndarray],
                   cells_px: list[float]) -> list[float]:
    """:func:`edge_blur` of several markers of one image in one ``cv2.remap``."""
    return edge_measures_many(image, corners_px, cells_px, contrast=False)[0]


def _border_points_many(C: np.ndarray, cells_px: list[float]) -> np.ndarray:
    """The sample points of :func:`border_contrast` of k markers (k x 4 corners) as a
    k x 64 x 2 array: for each marker exactly the numbers border_contrast computes (the
    same operations elementwise, so its remap reads the same points to the last bit)."""
    d_px = np.array([min(max(0.6 * float(c), 1.0), 6.0) for c in cells_px])
    centre = C.mean(axis=1)
    B = C[:, _NEXT]
    base = C[:, :, None, :] + _S8[None, None] * (B - C)[:, :, None, :]  # k x 4 x 8 x 2
    t = (B - C) / np.maximum(np.linalg.norm(B - C, axis=2, keepdims=True), 1e-9)
    n = np.stack([-t[..., 1], t[..., 0]], axis=2)
    n *= np.where(np.sum((centre[:, None, :] - C) * n, axis=2) > 0, -1.0, 1.0)[..., None]
    dn = d_px[:, None, None, None] * n[:, :, None, :]
    return np.concatenate([base + dn, base - dn], axis=1).reshape(len(C), -1, 2)


_S8 = np.linspace(0.2, 0.8, 8)[:, None]  # border_contrast's points along a side
_S12 = np.linspace(0.2, 0.8, 12)  # edge_blur's


def _median_rows(a: np.ndarray) -> list[float]:
    """``np.median(a, axis=1)`` of finite rows of even length, from one sort (np.median's
    own partition and mean cost more than the work on a few dozen values): the mean of
    the two middle values, summed and halved as np.median does."""
    if not np.isfinite(a).all() or a.shape[1] % 2:
        return [float(x) for x in np.median(a, axis=1)]
    m = a.shape[1] // 2
    srt = np.sort(a, axis=1)
    return [float(x) for x in (srt[:, m - 1] + srt[:, m]) / 2.0]


def edge_measures_many(image: np.ndarray, corners_px: list[np.ndarray], cells_px: list[float],
                       contrast: bool = True) -> tuple[list[float], list[float]]:
    """:func:`edge_blur` and (with ``contrast``) :func:`border_contrast` of several markers
    of one image, all samples in one ``cv2.remap`` (each sample reads its own bilinear
    neighbourhood, so the values equal the single calls' exactly)."""
    if not len(corners_px):
        return [], []
    C = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    k = len(C)
    halves = np.minimum(1.4 * np.array([edge_window_px(c) for c in cells_px]), 8.0)
    n_off = int(np.floor(2.0 * halves.max())) * 2 + 1  # offsets -h..h step 0.5 (widest)
    steps = (np.arange(n_off) - n_off // 2) * 0.5
    inside = np.abs(steps)[None, :] <= halves[:, None] + 1e-9
    offs = np.where(inside, steps[None, :], np.nan)
    centre = C.mean(axis=1)
    s = _S12
    B = C[:, _NEXT]
    base = C[:, :, None, :] + s[None, None, :, None] * (B - C)[:, :, None, :]  # k x 4 x 12 x 2
    t = B - C
    t /= np.maximum(np.linalg.norm(t, axis=2, keepdims=True), 1e-9)
    n = np.stack([-t[..., 1], t[..., 0]], axis=2)
    n *= np.where(np.sum((centre[:, None, :] - C) * n, axis=2) > 0, -1.0, 1.0)[..., None]
    o = np.where(inside, steps[None, :], 0.0)[:, None, None, :]  # sampled anyway; masked below
    # x and y of the points apart (the same sums as one k x 4 x 12 x n_off x 2 array)
    px = (base[:, :, :, None, 0] + o * n[:, :, None, None, 0]).ravel()
    py = (base[:, :, :, None, 1] + o * n[:, :, None, None, 1]).ravel()
    n_blur = len(px)
    if contrast:
        bp = _border_points_many(C, cells_px)
        px, py = np.concatenate([px, bp[..., 0].ravel()]), np.concatenate([py, bp[..., 1].ravel()])
    v = _sample(image, px.astype(np.float32), py.astype(np.float32))
    contrasts: list[float] = []
    if contrast:
        vb = v[n_blur:].reshape(k, 2, -1)
        contrasts = _median_rows(vb[:, 0] - vb[:, 1])
    prof = v[:n_blur].reshape(k, 4, len(s), n_off).mean(axis=2)  # k x 4 x n_off
    g = np.maximum(np.diff(prof, axis=2), 0.0)
    valid = ~np.isnan(offs[:, 1:] + offs[:, :-1])  # both samples of a step inside the window
    g = np.where(valid[:, None, :], g, 0.0)
    peak = g.max(axis=2, keepdims=True)
    below = g <= 0.02 * peak
    i0 = np.argmax(g, axis=2)[..., None]
    idx = np.arange(g.shape[2])
    lo = np.max(np.where(below & (idx < i0), idx, -1), axis=2, keepdims=True)
    hi = np.min(np.where(below & (idx > i0), idx, g.shape[2]), axis=2, keepdims=True)
    g = np.where((idx > lo) & (idx < hi), g, 0.0)
    mids = 0.5 * (steps[1:] + steps[:-1])
    total = g.sum(axis=2)
    with np.errstate(invalid="ignore", divide="ignore"):
        mu = (g * mids).sum(axis=2) / total
        rms = np.sqrt((g * (mids - mu[..., None]) ** 2).sum(axis=2) / total)
    out = np.sqrt(3.0) * rms.max(axis=1)
    out[~(peak[..., 0] > 0.0).all(axis=1)] = np.nan
    return [float(x) for x in out], contrasts


def refine_edge_fit(image: np.ndarray, corners_px: np.ndarray, cell_px: float,
                    K: np.ndarray | None = None, D: np.ndarray | None = None,
                    ) -> tuple[np.ndarray, float] | None:
    """Corners from straight lines fitted to sub-pixel edge points of the 4 sides.

    ``corners_px``: 4x2 rough corners (TL, TR, BR, BL), ``cell_px``: the
    marker's cell size in px (sets the edge search window, so the window never
    reaches the neighbouring bit edges). With ``K``/``D`` the edge points are
    undistorted before the line fit, so lens distortion does not bend the
    sides. Returns (4x2 refined corners, edge noise px), or None when an edge
    is not found. The edge noise is the white-noise corner sigma implied by the
    scatter of the edge points about their lines (sqrt of the mean over sides of
    4 r^2 / n, the variance of a fitted line's end point); real corner errors
    are a stable multiple of it (measured ~5x on two renderers, see
    ``aruco.edge_noise_scale``), so it tells a sharp image from a noisy one.
    """
    return refine_edge_fit_many(image, [corners_px], [cell_px], K, D)[0]


def refine_edge_fit_many(image: np.ndarray, corners_px: list[np.ndarray], cells_px: list[float],
                         K: np.ndarray | None = None, D: np.ndarray | None = None,
                         ) -> list[tuple[np.ndarray, float] | None]:
    """:func:`refine_edge_fit` of several markers of one image (same camera), vectorised over
    all their sides: one ``cv2.remap`` for every edge sample of every marker, one
    undistortion and one projection; per marker its result or None."""
    results: list[tuple[np.ndarray, float] | None] = [None] * len(corners_px)
    C = np.asarray(corners_px, dtype=np.float64).reshape(-1, 4, 2)
    d = C[:, _NEXT] - C  # side i of a marker runs from its corner i to corner i+1
    length = np.sqrt(np.add.reduce(d * d, axis=2))
    keep = np.flatnonzero(np.minimum.reduce(length, axis=1) >= 1e-6)
    if len(keep) == 0:
        return results
    C, d, length = C[keep], d[keep], length[keep]
    k = len(keep)
    ns = 4 * k  # sides, marker-major
    # search window along the normal: offsets -half..half step 0.25 px (per marker)
    halves = [edge_window_px(cells_px[m]) for m in keep]
    offs_m = [np.arange(-h, h + 1e-9, 0.25) for h in halves]
    L = np.array([len(o) for o in offs_m])
    width = int(L.max())
    OFFS = np.zeros((k, width))
    MIDS = np.zeros((k, width - 1))  # 0 beyond a marker's window: weightless
    for m, o in enumerate(offs_m):
        OFFS[m, :len(o)] = o
        MIDS[m, :len(o) - 1] = 0.5 * (o[:-1] + o[1:])
    t = d / length[:, :, None]
    n = t[:, :, ::-1] * _ROT90  # (-t_y, t_x)
    centre = np.add.reduce(C, axis=1) / 4.0
    n[np.add.reduce((centre[:, None, :] - C) * n, axis=2) > 0] *= -1.0  # outward: black -> white
    a, d, n, length = C.reshape(ns, 2), d.reshape(ns, 2), n.reshape(ns, 2), length.ravel()
    counts = np.minimum(np.maximum(length / 1.5, 6.0), 60.0).astype(np.intp)
    E = np.arange(ns).repeat(counts)  # the side of each sample row
    M = E >> 2  # its marker (index into keep)
    first = counts.cumsum() - counts
    j = np.arange(len(E)) - first[E]
    s = 0.12 + j * (0.76 / (counts - 1))[E]  # np.linspace(0.12, 0.88, count) per side
    base = a[E] + s[:, None] * d[E]
    nE = n[E]
    offs = OFFS[M]
    px = base[:, 0, None] + offs * nE[:, 0, None]
    py = base[:, 1, None] + offs * nE[:, 1, None]
    prof = _sample(image, px.astype(np.float32), py.astype(np.float32))
    g = prof[:, 1:] - prof[:, :-1]
    np.maximum(g, 0.0, out=g)  # dark -> bright along the normal
    if (L != width).any():
        g[np.arange(width - 1)[None, :] >= (L - 1)[M][:, None]] = 0.0  # beyond the window
    w = g - 0.25 * np.maximum.reduce(g, axis=1, keepdims=True)
    np.maximum(w, 0.0, out=w)
    ws = np.add.reduce(w, axis=1)
    ok = ws > 1e-6
    Eo = E[ok]
    cnt = np.bincount(Eo, minlength=ns).astype(np.float64)
    good = np.minimum.reduce(cnt.reshape(k, 4), axis=1) >= 3  # >= 3 edge points per side
    if not good.any():
        return results
    cnt = np.maximum(cnt, 1.0)
    off = np.add.reduce(w[ok] * MIDS[M[ok]], axis=1) / ws[ok]
    so = s[ok]
    # scatter of the edge offsets about a straight line along each side (px): residuals of
    # the least-squares line off = a s + b, per side
    ds = so - (np.bincount(Eo, so, ns) / cnt)[Eo]
    do = off - (np.bincount(Eo, off, ns) / cnt)[Eo]
    sxx = np.maximum(np.bincount(Eo, ds * ds, ns), 1e-300)
    r = do - (np.bincount(Eo, ds * do, ns) / sxx)[Eo] * ds
    end_var = 4.0 * np.bincount(Eo, r * r, ns) / np.maximum(cnt - 2.0, 1.0) / cnt
    e = base[ok] + off[:, None] * nE[ok]
    if K is not None:
        e = cv2.undistortPoints(e.reshape(-1, 1, 2), K, D).reshape(-1, 2)
    # total least squares line per side: through the centroid, along the principal axis of
    # the points' scatter (closed form in 2-D), as normal . p = dist
    mx = np.bincount(Eo, e[:, 0], ns) / cnt
    my = np.bincount(Eo, e[:, 1], ns) / cnt
    qx = e[:, 0] - mx[Eo]
    qy = e[:, 1] - my[Eo]
    theta = 0.5 * np.arctan2(2.0 * np.bincount(Eo, qx * qy, ns),
                             np.bincount(Eo, qx * qx, ns) - np.bincount(Eo, qy * qy, ns))
    nx, ny = -np.sin(theta), np.cos(theta)
    dist = nx * mx + ny * my
    # corner i of a marker is where its side i-1 meets side i
    idx = np.arange(ns)
    prev = (idx & ~3) | ((idx + 3) & 3)
    n1x, n1y, d1 = nx[prev], ny[prev], dist[prev]
    det = n1x * ny - n1y * nx
    good &= np.minimum.reduce(np.abs(det).reshape(k, 4), axis=1) >= 1e-9
    det[np.abs(det) < 1e-9] = 1.0  # (those markers fail; keep the arithmetic finite)
    out = np.empty((ns, 2))
    out[:, 0] = (d1 * ny - n1y * dist) / det
    out[:, 1] = (n1x * dist - d1 * nx) / det
    if K is not None:
        pts = np.hstack([out, np.ones((ns, 1))]).reshape(-1, 1, 3)
        out = cv2.projectPoints(pts, _ZERO3, _ZERO3, K, D)[0].reshape(-1, 2)
    out = out.reshape(k, 4, 2)
    noise = np.sqrt(np.add.reduce(end_var.reshape(k, 4), axis=1) / 4.0)
    for m in np.flatnonzero(good):
        results[keep[m]] = (out[m], float(noise[m]))
    return results
