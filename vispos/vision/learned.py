"""Learned marker proposals (a small CNN, ONNX, CPU) decoded by ArUco: range beyond plain ArUco.

Plain ArUco stops finding the seed rig's 0.26 m markers at ~14 m in daylight
(sides below ~13 px) and earlier at dusk, in glare or with blur: its contour
stage needs clean edges of several pixels. Here a small fully convolutional
network (``tools/train_detector.py``, trained on the project's own simulator
renders) looks at the image at half resolution and outputs, on a grid of
8 x 8 full-resolution pixels, the probability that a marker's centre is in each
cell and the marker's log side length. Every proposal is then *decoded*:

1. a crop around it (2.4 x the proposed side, at least 48 px) is upscaled
   2-4x (cubic) so each marker cell spans several pixels;
2. ArUco detects and decodes the marker in the crop (one pre-built detector:
   threshold windows 13 and 23 px, contours shorter than a ``min_marker_px``
   marker's skipped); quads it finds but rejects, near the proposal and of
   0.4-2x its side, are decoded again from their cell means
   (:func:`decode_quad`, strict);
   **the id must decode and be in the marker map**, so the network can only
   say where to look, never invent a marker;
3. the corners are refined with ``edge_fit`` on the upscaled crop and mapped
   back to full-image pixels (OpenCV pixel-centre convention: a crop pixel
   ``u`` of an ``s``-times upscaled crop at ``x0`` is full-image
   ``x0 + (u + 0.5) / s - 0.5``), then, on markers within
   ``aruco.photometric_max_side_px``, by the photometric fit on the full-resolution
   image (vispos/vision/photometric.py: its own sigma, vispos/fixes/noise.py);
4. the observation's ``edge_noise_px`` is the fit's noise in full-image pixels
   times ``sigma_scale``, so the fix covariance reflects the lower resolution
   (with ``aruco.corner_noise: adaptive``), its ``edge_contrast`` the border
   contrast on the crop, so dusk and glare are weighed as for plain detections,
   and its ``corner_sigma_floor_px`` ``sigma_floor_px``: corners fitted on a cubic
   upscale of a sharp small marker err by ~0.1 px whatever the noise (in daylight
   the real corner error is 9-16x the fit's noise, at dusk 2-4x), which no scale
   of the fit's noise gives in both (``python bench/learned.py``, honesty table).

:class:`LearnedAssist` wraps the pipeline's marker finder and calls the
network only where it pays: when a marker seen recently in this camera is
missing, and every ``every_frames`` images per camera (to pick up markers
beyond plain range). A missing or unloadable model gives one warning and plain
detection. Costs: ``python bench/learned.py``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources
from pathlib import Path

import cv2
import numpy as np

from vispos.records import MarkerObservation
from vispos.vision.detection import (
    MarkerDetector,
    border_contrast,
    edge_blur,
    edge_window_px,
    gray8,
    refine_edge_fit,
)

CELL_PX = 8  # full-resolution pixels per output cell
INPUT_SCALE = 0.5  # the network sees the image at half resolution
MODEL_NAME = "marker_heatmap.onnx"
CROP_HALF_SIDES = 1.2  # crop half-width in proposed sides (at least CROP_MIN_HALF_PX)
CROP_MIN_HALF_PX = 24.0
UPSCALE_SIDE_PX = 48.0  # the crop is upscaled (2-4x) so the proposed side is about this
# ArUco's rejected quads decoded by cell means only when their side is within this range
# of the proposed side (decoded markers measured 0.54-1.27; most rejects are small noise)
QUAD_SIDE_RATIO = (0.4, 2.0)
# ArUco's minimum contour length: this times the perimeter of a min_marker_px square
# (contour points along a 45-degree side are 1/sqrt(2) per px; smaller decodes are
# dropped anyway), so the crop's small noise contours are never decoded
MIN_PERIMETER_FACTOR = 0.7


def builtin_model_path() -> Path:
    """The packaged model (vispos/models/marker_heatmap.onnx)."""
    return Path(str(resources.files("vispos.models") / MODEL_NAME))


def network_input(image: np.ndarray) -> np.ndarray:
    """1 x 1 x H/2 x W/2 float32 network input: the image at half resolution (area
    average), scaled so that its 99th percentile is 1 (exposure-independent)."""
    small = cv2.resize(image, None, fx=INPUT_SCALE, fy=INPUT_SCALE, interpolation=cv2.INTER_AREA)
    hist = cv2.calcHist([small], [0], None, [256], [0, 256]).ravel()
    cdf = np.cumsum(hist)
    p99 = float(np.searchsorted(cdf, 0.99 * cdf[-1]))
    x = small.astype(np.float32) * np.float32(1.0 / max(p99, 16.0))
    return x[None, None]


@dataclass(frozen=True)
class Proposal:
    """A network proposal: marker centre (full-image px), side (px) and score (0-1)."""

    x_px: float
    y_px: float
    side_px: float
    score: float


def proposals_from_maps(heat_logit: np.ndarray, log_side: np.ndarray, threshold: float,
                        max_proposals: int) -> list[Proposal]:
    """Local maxima (3x3) of the sigmoid heat map above ``threshold``, best first.

    The maxima are found on the logits (the sigmoid is monotonic: the same maxima)
    and the sigmoid is taken of those cells only, not of the whole map."""
    z = np.ascontiguousarray(heat_logit, dtype=np.float32)
    peak = cv2.dilate(z, np.ones((3, 3), np.uint8))
    ys, xs = np.nonzero(z >= peak)
    p = 1.0 / (1.0 + np.exp(-z[ys, xs].astype(np.float64)))
    keep = np.flatnonzero(p >= threshold)
    order = keep[np.argsort(-p[keep], kind="stable")[:max_proposals]]
    ys, xs, p = ys[order], xs[order], p[order]
    side = np.clip(np.exp(log_side[ys, xs]) * CELL_PX, 4.0, 400.0)
    # output cell j is centred on half-resolution pixel 4 j, full-resolution 8 j + 0.5
    return [Proposal(CELL_PX * int(x) + 0.5, CELL_PX * int(y) + 0.5, float(sd), float(sc))
            for x, y, sd, sc in zip(xs, ys, side, p, strict=True)]


class LearnedDetector:
    """Proposes marker boxes with the ONNX network and decodes them with ArUco.

    ``detector``: the pipeline's MarkerDetector (dictionary, mapped ids).
    ``model_path``: the ONNX file (default: the packaged model). Raises
    ``OSError``/``RuntimeError`` when it cannot be loaded (see :func:`load_learned`).
    """

    def __init__(self, detector: MarkerDetector, model_path: Path | None = None,
                 threshold: float = 0.3, max_proposals: int = 8, min_marker_px: float = 8.0,
                 sigma_scale: float = 1.5, sigma_floor_px: float = 0.09):
        import onnxruntime as ort

        path = Path(model_path) if model_path else builtin_model_path()
        if not path.is_file():
            raise OSError(f"learned detector model not found: {path}")
        so = ort.SessionOptions()
        so.intra_op_num_threads = 1
        so.inter_op_num_threads = 1
        so.log_severity_level = 3
        self.session = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        self._input = self.session.get_inputs()[0].name
        self.detector = detector
        self.threshold = float(threshold)
        self.max_proposals = int(max_proposals)
        self.min_marker_px = float(min_marker_px)
        self.sigma_scale = float(sigma_scale)
        self.sigma_floor_px = float(sigma_floor_px)
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        p.perspectiveRemovePixelPerCell = 8
        p.adaptiveThreshConstant = 3.0
        # threshold windows 13 and 23 px (the default's 3 px window adds only noise
        # contours at the crop's 6-8 px per cell; the decodes are the same without it)
        p.adaptiveThreshWinSizeMin = 13
        p.adaptiveThreshWinSizeMax = 23
        p.adaptiveThreshWinSizeStep = 10
        self._params = p
        self._aruco = cv2.aruco.ArucoDetector(detector.dictionary, p)
        self.calls = 0
        self.proposals = 0
        self.decoded = 0
        self.quad_decoded = 0  # of them, by decode_quad (ArUco had rejected the quad)

    def propose(self, image: np.ndarray) -> list[Proposal]:
        """Network proposals for a gray image (full resolution)."""
        out = self.session.run(None, {self._input: network_input(image)})[0]
        self.calls += 1
        props = proposals_from_maps(out[0, 0], out[0, 1], self.threshold, self.max_proposals)
        self.proposals += len(props)
        return props

    def decode(self, image: np.ndarray, prop: Proposal, t_s: float, camera: str,
               ) -> MarkerObservation | None:
        """The mapped marker at a proposal, decoded by ArUco on an upscaled crop, or None."""
        h, w = image.shape[:2]
        half = max(CROP_MIN_HALF_PX, CROP_HALF_SIDES * prop.side_px)
        x0 = int(max(0, np.floor(prop.x_px - half)))
        y0 = int(max(0, np.floor(prop.y_px - half)))
        x1 = int(min(w, np.ceil(prop.x_px + half) + 1))
        y1 = int(min(h, np.ceil(prop.y_px + half) + 1))
        if x1 - x0 < 8 or y1 - y0 < 8:
            return None
        s = int(np.clip(round(UPSCALE_SIDE_PX / max(prop.side_px, 1.0)), 2, 4))
        # decoded and refined on the crop taken back to linear (aruco.image_gamma)
        big = cv2.resize(self.detector.linear(image[y0:y1, x0:x1]), None, fx=s, fy=s,
                         interpolation=cv2.INTER_CUBIC)
        self._params.minMarkerPerimeterRate = max(0.1, min(
            0.9, 4.0 * self.min_marker_px * s / max(big.shape) * MIN_PERIMETER_FACTOR))
        self._aruco.setDetectorParameters(self._params)
        corners, ids, rej = self._aruco.detectMarkers(big)
        found = [] if ids is None else [(c.reshape(4, 2), int(i))
                                         for c, i in zip(corners, ids.ravel(), strict=True)]
        obs = self._accept(big, found, s, x0, y0, t_s, camera)
        if obs is not None:
            return obs
        # ArUco's rejected quads near the proposal and of about its size, decoded by cell means
        ctr = (np.array([prop.x_px - x0, prop.y_px - y0]) + 0.5) * s - 0.5
        side_big = s * prop.side_px
        tried: list[np.ndarray] = []
        for r in (r.reshape(4, 2) for r in rej):
            m = r.mean(axis=0)
            if np.abs(m - ctr).max() > 0.6 * side_big + 4 * s:
                continue
            if not QUAD_SIDE_RATIO[0] <= _side(r) / side_big <= QUAD_SIDE_RATIO[1]:
                continue
            if any(np.abs(m - t).max() < 2.0 for t in tried):
                continue
            tried.append(m)
            fit = refine_edge_fit(big, r.astype(np.float64), _side(r) / (self.detector.bits + 2))
            quad = fit[0] if fit is not None else r
            d = decode_quad(big, quad, self.detector.dictionary, self.detector.bits)
            if d is not None:
                obs = self._accept(big, [(d[1], d[0])], s, x0, y0, t_s, camera)
                if obs is not None:
                    self.quad_decoded += 1
                    return obs
        return None

    def _accept(self, big: np.ndarray, found, s: int, x0: int, y0: int, t_s: float,
                camera: str) -> MarkerObservation | None:
        """The first mapped, large enough marker among ``found`` (crop corners, id), its
        corners refined on the upscaled crop and mapped back to full-image pixels."""
        for c, mid in found:
            if mid not in self.detector.mapped_ids:
                continue
            c = c.reshape(4, 2).astype(np.float64)
            side_big = _side(c)
            if side_big / s < self.min_marker_px:
                continue
            fit = refine_edge_fit(big, c, side_big / (self.detector.bits + 2))
            noise = None
            if fit is not None and np.abs(fit[0] - c).max() < max(2.0, 0.2 * side_big):
                c, noise = fit
            full = (c + 0.5) / s - 0.5 + [x0, y0]
            self.decoded += 1
            edge = None if noise is None else self.sigma_scale * noise / s
            # the border contrast (grey levels survive the cubic upscale), so the corner
            # noise model treats dusk and glare as it does for plain detections
            cell_big = side_big / (self.detector.bits + 2)
            contrast = blur = window = None
            if noise is not None:
                contrast = border_contrast(big, c, cell_big)
                # the ramp and the fit's window measured on the crop, in full-image px
                blur = edge_blur(big, c, cell_big) / s
                window = edge_window_px(cell_big) / s
            return MarkerObservation(t_s, camera, mid, full, edge, edge_contrast=contrast,
                                     edge_blur_px=blur, edge_window_px=window,
                                     corner_sigma_floor_px=self.sigma_floor_px)
        return None

    def detect(self, image: np.ndarray, t_s: float, camera: str,
               known: list[MarkerObservation] = ()) -> list[MarkerObservation]:
        """Markers the network proposes and ArUco decodes, other than ``known`` ids."""
        image = gray8(image)
        have = {o.marker_id for o in known}
        found: dict[int, MarkerObservation] = {}
        dup: set[int] = set()
        for prop in self.propose(image):
            if any(_inside(prop, o.corners_px) for o in known):
                continue  # already found by plain detection
            o = self.decode(image, prop, t_s, camera)
            if o is None or o.marker_id in have:
                continue
            prev = found.get(o.marker_id)
            if prev is not None and np.abs(prev.corners_px - o.corners_px).max() > 3.0:
                dup.add(o.marker_id)  # two places for one id: trust neither
            found.setdefault(o.marker_id, o)
        # the photometric fit on the full-resolution image where the detector takes it in
        # (its own sigma and correlation then; the upscale's interpolation floor stays with
        # the edge-fit model, which bounds that sigma until the camera's fits confirm it:
        # FixSettings.sigma_px)
        return [self.detector.with_photometric(image, o) for mid, o in found.items() if mid not in dup]


@lru_cache(maxsize=16)
def _blur_matrix(ext: int, beta: float) -> np.ndarray:
    """ext^2 x ext^2 cell-level blur: separable [beta, 1 - 2 beta, beta], replicated edges."""
    k1 = np.zeros((ext, ext))
    for i in range(ext):
        for d, w in ((-1, beta), (0, 1.0 - 2.0 * beta), (1, beta)):
            k1[i, min(max(i + d, 0), ext - 1)] += w
    return np.kron(k1, k1)


_BETAS = (0.0, 0.08, 0.16, 0.24)


@dataclass(frozen=True)
class _CellMasks:
    """Cell layout of a marker with a one-cell ring, ``ext`` x ``ext`` cells, raveled."""

    T: np.ndarray  # template: 1 on the white ring, 0 inside
    U: np.ndarray  # indices of the unknown bit cells
    obs: np.ndarray  # cells fitted (the marker and its ring's inner half: not the corners' outside)
    ring: np.ndarray  # white ring cells
    border: np.ndarray  # black border cells


@lru_cache(maxsize=8)
def _cell_model(ext: int) -> _CellMasks:
    T = np.ones((ext, ext))
    T[1:-1, 1:-1] = 0.0
    unknown = np.zeros((ext, ext), bool)
    unknown[2:-2, 2:-2] = True
    obs = np.zeros((ext, ext), bool)
    obs[1:-1, 1:-1] = True  # the ring's own outer neighbours are unknown: not fitted
    border = np.zeros((ext, ext), bool)
    border[1:-1, 1:-1] = True
    border[2:-2, 2:-2] = False
    return _CellMasks(T.ravel(), np.flatnonzero(unknown.ravel()), obs.ravel(),
                      T.ravel() > 0.5, border.ravel())


@lru_cache(maxsize=32)
def _beta_model(ext: int, beta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For blur ``beta``: the blurred template on the fitted cells, the pseudo-inverse of
    the bits' blur columns there (the least-squares bit solve) and the blur rows there."""
    cm = _cell_model(ext)
    M = _blur_matrix(ext, beta)
    return (M @ cm.T)[cm.obs], np.linalg.pinv(M[:, cm.U][cm.obs]), M[cm.obs]


def _line_fit(x: np.ndarray, y: np.ndarray) -> tuple[float, float]:
    """Least-squares a, b of y = a + b x."""
    xm, ym = float(x.mean()), float(y.mean())
    dx = x - xm
    sxx = float(dx @ dx)
    b = float(dx @ (y - ym)) / sxx if sxx > 1e-12 else 0.0
    return ym - b * xm, b


def cell_fit(image: np.ndarray, quad_px: np.ndarray, bits: int,
             ) -> tuple[float, float, np.ndarray, float]:
    """The cell-mean model of :func:`decode_quad` fitted to the marker at ``quad_px``
    (4x2, clockwise): (rms residual DN, contrast b DN, the bits t (row-major,
    unclipped), the best cell-level blur beta 0-0.24)."""
    ext = bits + 4
    k = 8  # canonical px per cell
    q = np.asarray(quad_px, np.float32).reshape(4, 2)
    dst = np.array([[k, k], [(ext - 1) * k, k], [(ext - 1) * k, (ext - 1) * k],
                    [k, (ext - 1) * k]], np.float32)
    H = cv2.getPerspectiveTransform(q, dst)
    canon = cv2.warpPerspective(image, H, (ext * k, ext * k), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REPLICATE).astype(np.float64)
    v = canon.reshape(ext, k, ext, k).mean(axis=(1, 3)).ravel()
    cm = _cell_model(ext)
    vo = v[cm.obs]
    a0 = float(np.median(v[cm.border]))
    b0 = float(np.median(v[cm.ring])) - a0
    best = None
    for beta in _BETAS:
        base_o, A_pinv, M_o = _beta_model(ext, beta)
        a, b = a0, b0
        t = np.full(len(cm.U), 0.5)
        for _ in range(3):
            if b < 1e-6:
                break
            t = A_pinv @ ((vo - a) / b - base_o)
            Tf = cm.T.copy()
            Tf[cm.U] = np.clip(t, 0.0, 1.0)
            a, b = _line_fit(M_o @ Tf, vo)
        Tf = cm.T.copy()
        Tf[cm.U] = t
        rms = float(np.sqrt(np.mean((vo - (a + b * (M_o @ Tf))) ** 2)))
        if best is None or rms < best[0]:
            best = (rms, float(b), t, beta)
    return best


def decode_quad(image: np.ndarray, quad_px: np.ndarray, dictionary, bits: int,
                min_contrast_dn: float = 10.0, min_margin: float = 0.15,
                max_resid: float = 0.15) -> tuple[int, np.ndarray] | None:
    """Strict decoding of a marker candidate whose ArUco decoding failed: at 2-3 px per
    cell, blur and noise flip ArUco's per-pixel bits; a model of the cell means does not.

    ``quad_px``: 4x2 candidate corners (clockwise in the image, any start). The quad's
    homography gives the mean of every cell of the marker and of a one-cell ring
    around it. Model: mean = a + b * (K_beta * T), T = 1 on the white ring, 0 on the
    black border, unknown t in [0, 1] on the bits; K_beta a cell-level blur (beta from
    0 to 0.24, the best fit kept); a, b and t by alternating least squares. Accepted
    only when the contrast b >= ``min_contrast_dn``, the rms residual <= ``max_resid``
    x b, every bit is at least ``min_margin`` from 0.5 and the bits equal a dictionary
    code exactly (no error correction). On the dusk bench renders it decoded no wrong
    id in 480 perturbed-corner trials and no random texture quad. Returns (id, corners
    rotated so that the first is the marker's top-left, as ArUco orders them) or None.
    """
    rms, b, t, _ = cell_fit(image, quad_px, bits)
    if b < min_contrast_dn or rms > max_resid * b or np.any(np.abs(t - 0.5) < min_margin):
        return None
    ok, idx, rot = dictionary.identify((t > 0.5).astype(np.uint8).reshape(bits, bits), 0.0)
    if not ok:
        return None
    c = np.asarray(quad_px, np.float64).reshape(4, 2)
    return int(idx), np.roll(c, int(rot), axis=0)


def _side(c: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))


def _inside(prop: Proposal, corners_px: np.ndarray) -> bool:
    lo, hi = corners_px.min(axis=0), corners_px.max(axis=0)
    return bool(lo[0] - 4 <= prop.x_px <= hi[0] + 4 and lo[1] - 4 <= prop.y_px <= hi[1] + 4)


class LearnedAssist:
    """Marker finder (``detect(image, t_s, camera)``) that adds the learned detector's
    markers to a base finder's (MarkerDetector or RoiTracker), where it pays: when a
    marker seen in this camera within ``recent_s`` is missing, and every
    ``every_frames`` images per camera (0: never on a schedule)."""

    def __init__(self, base, learned: LearnedDetector, every_frames: int = 5,
                 recent_s: float = 2.0):
        self.base = base
        self.learned = learned
        self.every = int(every_frames)
        self.recent_s = float(recent_s)
        self._count: dict[str, int] = {}
        self._last_seen: dict[str, dict[int, float]] = {}
        self.runs = 0
        self.added = 0

    def detect(self, image: np.ndarray, t_s: float, camera: str) -> list[MarkerObservation]:
        image = gray8(image)
        obs = self.base.detect(image, t_s, camera)
        seen = self._last_seen.setdefault(camera, {})
        k = self._count[camera] = self._count.get(camera, -1) + 1
        have = {o.marker_id for o in obs}
        missing = any(m not in have and abs(t_s - ts) <= self.recent_s for m, ts in seen.items())
        if missing or (self.every > 0 and k % self.every == 0):
            self.runs += 1
            extra = self.learned.detect(image, t_s, camera, obs)
            self.added += len(extra)
            obs = obs + extra
        for o in obs:
            seen[o.marker_id] = t_s
        return obs

    def forget(self, camera: str, marker_id: int) -> None:
        """Pass on to the base finder (see :meth:`RoiTracker.forget`)."""
        forget = getattr(self.base, "forget", None)
        if forget is not None:
            forget(camera, marker_id)

    @property
    def background_due(self) -> bool:
        """The base finder's (see :meth:`RoiTracker.background_due`): without it the daemon
        never started the ROI tracker's background search under the learned detector."""
        return bool(getattr(self.base, "background_due", False))

    def start_background(self) -> None:
        """Pass on to the base finder (see :meth:`RoiTracker.start_background`)."""
        start = getattr(self.base, "start_background", None)
        if start is not None:
            start()

    def close(self) -> None:
        """Pass on to the base finder (see :meth:`RoiTracker.close`)."""
        close = getattr(self.base, "close", None)
        if close is not None:
            close()


def load_learned(detector: MarkerDetector, cfg) -> LearnedDetector | None:
    """The configured LearnedDetector, or None (with a warning) when its model cannot be
    loaded: the pipeline then runs with plain detection."""
    c = cfg.learned_detector
    try:
        return LearnedDetector(detector, Path(c.model) if c.model else None,
                               threshold=c.threshold, max_proposals=c.max_proposals,
                               min_marker_px=c.min_marker_px, sigma_scale=c.sigma_scale,
                               sigma_floor_px=c.sigma_floor_px)
    except Exception as exc:  # noqa: BLE001 - any load failure: warn, plain detection
        warnings.warn(f"vispos: learned detector disabled, plain detection only: {exc}",
                      RuntimeWarning, stacklevel=2)
        return None
