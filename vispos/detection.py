"""ArUco detection: one camera image -> MarkerObservations of mapped markers.

Markers are identified by their decoded id only; ids not in the map are
counted, never used. Corner refinement is a measured choice (BRIEF, library
facts; ``bench/corners.py``):

* ``apriltag_roi`` (default): full-frame detection without refinement (fast),
  then OpenCV's AprilTag refinement re-run on a crop around each mapped marker.
  AprilTag's corners come back shifted by +0.5 px in x and y (its pixel-centre
  convention differs from OpenCV's, AprilRobotics/apriltag issue 121); we
  subtract it. Where the crop fails (AprilTag loses a few per cent of
  detections) the marker falls back to ``subpix`` corners, so nothing is lost.
* ``subpix``: ``cv2.cornerSubPix`` with a window scaled to the marker's cell size.
* ``none``: the contour corners, biased ~0.5 px inward (ranges come out long).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from vispos.records import MarkerObservation

APRILTAG_OFFSET_PX = 0.5


def make_dictionary(name: str):
    """OpenCV predefined dictionary by name, e.g. ``DICT_4X4_50``."""
    try:
        code = getattr(cv2.aruco, name)
    except AttributeError:
        raise ValueError(f"unknown ArUco dictionary {name!r}") from None
    return cv2.aruco.getPredefinedDictionary(code)


@dataclass
class DetectionStats:
    """Counters a detector keeps (for the run summary and health)."""

    images: int = 0
    mapped: int = 0
    unmapped: int = 0
    too_small: int = 0
    refine_fallbacks: int = 0
    unmapped_ids: dict[int, int] = field(default_factory=dict)


class MarkerDetector:
    """Finds mapped markers in 8-bit gray images.

    ``mapped_ids``: the ids in the marker map (others are counted and dropped).
    ``refinement``: ``apriltag_roi`` | ``subpix`` | ``none``.
    """

    def __init__(self, dictionary: str, mapped_ids, refinement: str = "apriltag_roi",
                 min_marker_px: float = 12.0, params: cv2.aruco.DetectorParameters | None = None):
        if refinement not in ("apriltag_roi", "subpix", "none"):
            raise ValueError(f"corner refinement must be apriltag_roi, subpix or none, got {refinement!r}")
        self.dictionary = make_dictionary(dictionary)
        self.bits = self.dictionary.markerSize
        self.mapped_ids = frozenset(int(i) for i in mapped_ids)
        self.refinement = refinement
        self.min_marker_px = float(min_marker_px)
        p = params or cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        self._detector = cv2.aruco.ArucoDetector(self.dictionary, p)
        pa = cv2.aruco.DetectorParameters()
        pa.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_APRILTAG
        self._april = cv2.aruco.ArucoDetector(self.dictionary, pa)
        self.stats = DetectionStats()

    def detect_raw(self, image: np.ndarray) -> tuple[list[np.ndarray], list[int]]:
        """All decoded markers (any id), contour corners, as (list of 4x2, ids)."""
        corners, ids, _ = self._detector.detectMarkers(image)
        if ids is None:
            return [], []
        return [c.reshape(4, 2).astype(np.float64) for c in corners], [int(i) for i in ids.ravel()]

    def detect(self, image: np.ndarray, t_s: float, camera: str) -> list[MarkerObservation]:
        """Mapped markers in ``image`` with refined corners (distorted px)."""
        self.stats.images += 1
        corners, ids = self.detect_raw(image)
        out: list[MarkerObservation] = []
        seen: set[int] = set()
        for c, mid in zip(corners, ids, strict=True):
            if mid not in self.mapped_ids:
                self.stats.unmapped += 1
                self.stats.unmapped_ids[mid] = self.stats.unmapped_ids.get(mid, 0) + 1
                continue
            side = _min_side_px(c)
            if side < self.min_marker_px:
                self.stats.too_small += 1
                continue
            if mid in seen:
                # Two copies of one id in one image: we cannot tell which is real.
                # Keep neither (issue: phantom defences go further).
                out = [o for o in out if o.marker_id != mid]
                continue
            seen.add(mid)
            refined = self._refine(image, c, mid, side)
            self.stats.mapped += 1
            out.append(MarkerObservation(t_s, camera, mid, refined))
        return out

    def _refine(self, image: np.ndarray, c: np.ndarray, mid: int, side_px: float) -> np.ndarray:
        if self.refinement == "none":
            return c
        if self.refinement == "apriltag_roi":
            r = self._refine_apriltag(image, c, mid, side_px)
            if r is not None:
                return r
            self.stats.refine_fallbacks += 1
        return self._refine_subpix(image, c, side_px)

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


def _min_side_px(c: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
