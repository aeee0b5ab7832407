"""ROI tracking: find markers where they were, at a fraction of full-frame cost.

Full-frame ArUco detection of a 1280x1024 image costs ~12-13 ms; on a 200x200
crop it costs ~0.3 ms. :class:`RoiTracker` keeps, per camera, a track of each
mapped marker (last raw corners, centre velocity and size growth in px/s) and
per image:

1. predicts every tracked marker's corners at the image's capture time and
   detects inside an enlarged ROI *scaled about the predicted box's centre*
   (:func:`roi_about_centre`; the thesis scaled boxes about the image origin
   and lost markers beyond 4-5 m), clamped to the image;
2. predicts where the *untracked* mapped markers would be, from the pose of a
   tracked marker (IPPE PnP on its corners) and the surveyed map, and searches
   there too, so a marker entering the view is found in the frame it becomes
   decodable;
3. falls back to a full-frame search when a tracked marker is not found in its
   ROI (lost), when nothing is tracked, and every ``full_search_every_frames``
   images (the background rate that catches anything the prediction missed).

With ``background_thread`` (``tracking.background_search``: the daemon's default), the
background-rate search of step 3 runs in a thread of its own on that image, started once
the frame's own work is done (:meth:`RoiTracker.start_background`: vispos.pipeline.Pipeline.vision
calls it after the frame's fixes, the daemon once the frame's estimate is sent), so it fills
the time until the next frame instead of slowing this one (OpenCV releases the GIL, but two
searches side by side on this project's 2-core machine take 1.6x as long each; a
full-frame search is ~8-12 ms that would otherwise land on one frame's latency every
``full_search_every_frames`` images); what it finds that is not tracked (a marker
entering unpredicted, a second copy of a tracked id) is searched for in the next images'
ROIs, where found it is tracked. A lost marker, nothing tracked and
:meth:`RoiTracker.forget` still search the full frame at once. Without it (offline commands) every search is in line and a run's
result is the same on every run.

ROIs that overlap are merged and searched once. Raw corners found in a crop are
shifted back to full-image pixels and go through the same rules and the same
corner refinement on the full image as full-frame detection
(:meth:`MarkerDetector.observations`), so a tracked marker's refined corners
are those full-frame detection would give (tested).

All pixel coordinates are distorted image px, OpenCV pixel-centre convention;
times are capture-clock seconds.
"""

from __future__ import annotations

import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field

import cv2
import numpy as np

from vispos.geometry import Rig, marker_corners_local
from vispos.records import MarkerObservation
from vispos.vision.detection import MarkerDetector, gray8, min_side_px

Box = tuple[int, int, int, int]  # x0, y0, x1, y1: pixel columns x0..x1-1, rows y0..y1-1


def roi_about_centre(corners_px: np.ndarray, scale: float, margin_px: float,
                     image_size_px: tuple[int, int]) -> Box | None:
    """Box around ``corners_px`` (N x 2) enlarged by ``scale`` about its centre, plus
    ``margin_px`` on every side, clamped to the image (width, height).

    The box's centre stays the centre of the corners' bounding box at any size
    and position, so a far (small) marker's ROI still holds the marker; at an
    image border the clamped box keeps every part of the marker that is in the
    image. None when nothing of the box is inside the image.
    """
    c = np.asarray(corners_px, dtype=np.float64).reshape(-1, 2)
    lo, hi = np.minimum.reduce(c, axis=0), np.maximum.reduce(c, axis=0)
    centre = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo) * float(scale) + float(margin_px)
    w, h = image_size_px
    x0 = max(0, math.floor(centre[0] - half[0]))
    y0 = max(0, math.floor(centre[1] - half[1]))
    x1 = min(w, math.ceil(centre[0] + half[0]) + 1)
    y1 = min(h, math.ceil(centre[1] + half[1]) + 1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    return x0, y0, x1, y1


def merge_boxes(boxes: list[Box]) -> list[Box]:
    """Union of overlapping boxes, repeated until no two overlap (order-independent result)."""
    out = list(boxes)
    merged = True
    while merged:
        merged = False
        for i in range(len(out)):
            for j in range(i + 1, len(out)):
                a, b = out[i], out[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    out[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    del out[j]
                    merged = True
                    break
            if merged:
                break
    return sorted(out)


@dataclass
class TrackingStats:
    """Counters of one tracker (all cameras)."""

    images: int = 0
    full_searches: int = 0
    full_lost: int = 0  # full searches because a tracked marker was not in its ROI
    full_scheduled: int = 0  # background-rate and nothing-tracked full searches
    background_searches: int = 0  # background-rate full searches run in the background thread
    background_found: int = 0  # markers a background search found and the next ROIs then tracked
    background_errors: int = 0  # background searches that raised (the frames went on)
    roi_searches: int = 0  # crops searched
    roi_px: int = 0  # pixels searched in crops
    entered: int = 0  # markers found through a map prediction (not tracked before)
    forgotten: int = 0  # tracks dropped because their copy failed the size or map check


@dataclass
class _Track:
    corners_px: np.ndarray  # 4x2 raw contour corners of the last detection
    t_s: float
    velocity_pxps: np.ndarray = field(default_factory=lambda: np.zeros(2))
    growth_per_s: float = 0.0  # d ln(size) / dt
    centre_px: np.ndarray = field(init=False)  # mean of corners_px
    size_px: float = field(init=False)  # _size_px(corners_px)

    def __post_init__(self) -> None:
        self.centre_px = _centre_px(self.corners_px)
        self.size_px = _size_px(self.corners_px)

    def predict(self, t_s: float) -> np.ndarray:
        dt = t_s - self.t_s
        c = self.centre_px
        k = float(np.exp(min(max(self.growth_per_s * dt, -0.7), 0.7)))
        return c + self.velocity_pxps * dt + (self.corners_px - c) * k

    def update(self, corners_px: np.ndarray, t_s: float) -> None:
        dt = t_s - self.t_s
        centre, size = _centre_px(corners_px), _size_px(corners_px)
        if dt > 1e-6:
            v = (centre - self.centre_px) / dt
            g = np.log(size / max(self.size_px, 1e-6)) / dt
            # light smoothing: one frame of noise does not throw the next ROI off
            self.velocity_pxps = 0.7 * v + 0.3 * self.velocity_pxps
            self.growth_per_s = 0.7 * g + 0.3 * self.growth_per_s
        self.corners_px = corners_px
        self.centre_px, self.size_px = centre, size
        self.t_s = t_s


_NEXT = np.array([1, 2, 3, 0])


def _centre_px(c: np.ndarray) -> np.ndarray:
    """Mean of the 4 corners (as ``c.mean(axis=0)``)."""
    return np.add.reduce(c, axis=0) / 4.0


def _size_px(c: np.ndarray) -> float:
    """Mean side length of a 4-corner box (px)."""
    d = c[_NEXT] - c
    return float(np.add.reduce(np.sqrt(np.add.reduce(d * d, axis=1))) / 4.0)


class RoiTracker:
    """Marker finder with the :meth:`MarkerDetector.detect` interface, tracking in ROIs.

    ``detector``: the full-frame detector (its rules and refinement are reused);
    ``rig``: camera intrinsics/sizes and the marker map (for entry predictions);
    ``roi_scale``: ROI size / predicted marker box size; ``roi_margin_px``: added on
    every side (>= half ArUco's largest adaptive-threshold window, 11 px, so the
    crop thresholds like the full image); ``motion_margin``: extra margin as a
    fraction of the predicted motion since the last detection;
    ``full_search_every_frames``: background full-frame search rate per camera;
    ``predict_entries``: search where untracked mapped markers should appear;
    ``background_thread``: run the background-rate full search in a thread of its own
    (see the module docstring; :meth:`close` ends it).
    """

    def __init__(self, detector: MarkerDetector, rig: Rig, roi_scale: float = 2.0,
                 roi_margin_px: float = 16.0, motion_margin: float = 0.5,
                 full_search_every_frames: int = 15, predict_entries: bool = True,
                 max_track_age_s: float = 1.0, background_thread: bool = False):
        self.detector = detector
        self.rig = rig
        self.roi_scale = float(roi_scale)
        self.roi_margin_px = float(roi_margin_px)
        self.motion_margin = float(motion_margin)
        self.full_every = int(full_search_every_frames)
        self.predict_entries = bool(predict_entries)
        self.max_track_age_s = float(max_track_age_s)
        self._cams = {c.name: c for c in rig.cameras}
        self._tracks: dict[str, dict[int, _Track]] = {c: {} for c in self._cams}
        self._since_full: dict[str, int] = {c: 10**9 for c in self._cams}
        self.stats = TrackingStats()
        self.last_full_search = False  # whether the last detect() searched the full frame
        # the background search: its thread, its own OpenCV detector, per camera the search
        # in flight (capture time, future of raw corners and ids), and the markers found
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="vispos-roi-search") \
            if background_thread else None
        self._bg_raw = detector.raw_detector() if background_thread else None
        self._bg: dict[str, tuple[float, Future]] = {}
        # per camera the search due but not started yet (capture time, image): start_background
        self._bg_due: dict[str, tuple[float, np.ndarray]] = {}
        self._bg_found: dict[str, list[tuple[np.ndarray, int, float]]] = {}  # corners, id, t_s
        self._force_full: set[str] = set()  # cameras whose next image is searched whole at once
        p = cv2.aruco.DetectorParameters()
        p.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE
        self._crop_params = p
        self._full_min_perimeter_rate = cv2.aruco.DetectorParameters().minMarkerPerimeterRate
        self._crop = cv2.aruco.ArucoDetector(detector.dictionary, p)

    # ------------------------------------------------------------ interface
    def detect(self, image: np.ndarray, t_s: float, camera: str) -> list[MarkerObservation]:
        """Mapped markers in ``image`` (same records as MarkerDetector.detect)."""
        image = gray8(image)
        st = self.stats
        st.images += 1
        self.detector.stats.images += 1
        tracks = self._tracks.setdefault(camera, {})
        for mid in [m for m, tr in tracks.items() if abs(t_s - tr.t_s) > self.max_track_age_s]:
            del tracks[mid]
        h, w = image.shape[:2]
        self._since_full[camera] = self._since_full.get(camera, 10**9) + 1
        due = self._since_full[camera] >= self.full_every
        if not tracks or camera in self._force_full or (due and self._pool is None):
            st.full_scheduled += 1
            return self._full(image, t_s, camera)
        self._collect_background(camera, tracks)
        if due and camera not in self._bg:
            if self._pool is None:  # closed under a frame: search in line
                st.full_scheduled += 1
                return self._full(image, t_s, camera)
            self._since_full[camera] = 0
            st.background_searches += 1
            self._bg_due[camera] = (t_s, image)  # started by start_background
        boxes: list[Box] = []
        expected: set[int] = set()
        for mid, tr in list(tracks.items()):
            pred = tr.predict(t_s)
            ctr = _centre_px(pred)
            if not (0 <= ctr[0] < w and 0 <= ctr[1] < h):
                del tracks[mid]  # predicted out of the image: it left the view
                continue
            v = tr.velocity_pxps
            motion = math.sqrt(v.dot(v)) * abs(t_s - tr.t_s)
            box = roi_about_centre(pred, self.roi_scale,
                                   self.roi_margin_px + self.motion_margin * motion, (w, h))
            if box is not None:
                boxes.append(box)
                expected.add(mid)
        if self.predict_entries and tracks:
            boxes.extend(self._entry_boxes(camera, (w, h), t_s))
        boxes.extend(self._background_boxes(camera, tracks, t_s, (w, h)))
        corners, ids = self._detect_boxes(image, boxes)
        if not expected.issubset(ids):
            st.full_lost += 1
            return self._full(image, t_s, camera)
        obs = self.detector.observations(image, corners, ids, t_s, camera)
        found = {o.marker_id for o in obs}
        if not expected.issubset(found):  # e.g. now a duplicate or too small: let full frame judge
            st.full_lost += 1
            return self._full(image, t_s, camera)
        new = found - set(tracks)
        st.entered += len(new)
        if self._bg_found.get(camera):
            from_bg = {mid for _, mid, _ in self._bg_found[camera]}
            st.background_found += len(new & from_bg) + len(
                {o.marker_id for o in obs if o.duplicate} & from_bg)
            self._bg_found[camera] = []  # searched for once: what was not found is gone
        self._update_tracks(camera, corners, ids, found, t_s)
        self.last_full_search = False
        return obs

    def forget(self, camera: str, marker_id: int) -> None:
        """Drop the track of ``marker_id`` in ``camera``: the copy it followed is not the
        mapped marker (its fixes failed the size or map check: a decoy or phantom copy of
        the id). While the real marker was hidden, its ROI found only the copy, and without
        this the real one came back only at the next full-frame search (2.3 s on the
        decoy scene at 5 fps). The camera's next image gets a full-frame search (which
        finds every copy; the fix maker keeps the one that fits the map)."""
        tracks = self._tracks.get(camera)
        if tracks is not None and tracks.pop(marker_id, None) is not None:
            self.stats.forgotten += 1
            self._force_full.add(camera)

    @property
    def background_due(self) -> bool:
        """Whether a background search is due and not started (:meth:`start_background`)."""
        return bool(self._bg_due)

    def start_background(self) -> None:
        """Start the background searches :meth:`detect` found due in this frame's images, in
        the search thread: called once the frame's own work is done (its fixes; in the daemon
        its estimate sent), so that a search does not share the cores with the frame it was
        due in. Without the thread (searches in line) there is nothing to start."""
        due, self._bg_due = self._bg_due, {}
        for camera, (t_s, image) in due.items():
            try:
                self._bg[camera] = (t_s, self._pool.submit(self._bg_raw, image))
            except (RuntimeError, AttributeError):  # closed meanwhile: the next image searches whole
                self._force_full.add(camera)

    def close(self) -> None:
        """End the background search thread (if any), waiting for a search in flight."""
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._bg.clear()
        self._bg_due.clear()

    # ------------------------------------------------------------ internals
    def _full(self, image, t_s, camera) -> list[MarkerObservation]:
        self.stats.full_searches += 1
        self._since_full[camera] = 0
        self._force_full.discard(camera)
        self._bg_found.pop(camera, None)  # this search finds all of it anew
        corners, ids = self.detector.detect_raw(image)
        obs = self.detector.observations(image, corners, ids, t_s, camera)
        found = {o.marker_id for o in obs}
        tracks = self._tracks[camera]
        for mid in [m for m in tracks if m not in found]:
            del tracks[mid]
        self._update_tracks(camera, corners, ids, found, t_s)
        self.last_full_search = True
        return obs

    def _collect_background(self, camera: str, tracks: dict[int, _Track]) -> None:
        """Take the camera's finished background search, if any: the mapped markers it found
        that are not tracked, and second copies of tracked ids (farther from their track's
        prediction than the track's own size), are searched for in this image's ROIs."""
        entry = self._bg.get(camera)
        if entry is None or not entry[1].done():
            return
        del self._bg[camera]
        t_bg, fut = entry
        try:
            corners, ids = fut.result()
        except Exception:  # noqa: BLE001 - a failed search must not stop the frame
            self.stats.background_errors += 1
            return
        found = []
        for c, mid in zip(corners, ids, strict=True):
            if mid not in self.detector.mapped_ids or min_side_px(c) < self.detector.min_marker_px:
                continue
            tr = tracks.get(mid)
            if tr is not None and np.linalg.norm(_centre_px(c) - _centre_px(tr.predict(t_bg))) \
                    <= max(tr.size_px, 1.0):
                continue  # the tracked marker itself
            found.append((c, mid, t_bg))
        self._bg_found[camera] = found

    def _background_boxes(self, camera: str, tracks: dict[int, _Track], t_s: float,
                          size: tuple[int, int]) -> list[Box]:
        """ROIs about what the camera's last background search found, moved on to ``t_s``
        with the tracked markers' common image motion (the vessel's), widened by it."""
        found = self._bg_found.get(camera)
        if not found:
            return []
        v = _median_velocity([tr.velocity_pxps for tr in tracks.values()])
        boxes = []
        for c, _, t_bg in found:
            dt = t_s - t_bg
            motion = math.sqrt(v.dot(v)) * abs(dt)
            box = roi_about_centre(c + v * dt, self.roi_scale,
                                   self.roi_margin_px + max(self.motion_margin, 1.0) * motion, size)
            if box is not None:
                boxes.append(box)
        return boxes

    def _update_tracks(self, camera, corners, ids, found, t_s) -> None:
        tracks = self._tracks[camera]
        # image motion is mostly the vessel's own: a new track starts with that of the others
        common = _median_velocity([tr.velocity_pxps for tr in tracks.values()])
        for c, mid in zip(corners, ids, strict=True):
            if mid not in found:
                continue
            if mid in tracks:
                tracks[mid].update(c, t_s)
            else:
                tracks[mid] = _Track(c.copy(), t_s, common.copy())

    def _detect_boxes(self, image, boxes: list[Box]) -> tuple[list[np.ndarray], list[int]]:
        corners: list[np.ndarray] = []
        ids: list[int] = []
        full_dim = max(image.shape[:2])
        for x0, y0, x1, y1 in merge_boxes(boxes):
            crop = np.ascontiguousarray(image[y0:y1, x0:x1])
            # the same minimum perimeter in px as a full-frame search
            self._crop_params.minMarkerPerimeterRate = min(
                4.0, self._full_min_perimeter_rate * full_dim / max(crop.shape))
            self._crop.setDetectorParameters(self._crop_params)
            cc, ii, _ = self._crop.detectMarkers(crop)
            self.stats.roi_searches += 1
            self.stats.roi_px += crop.size
            if ii is None:
                continue
            for c, i in zip(cc, ii.ravel(), strict=True):
                corners.append(c.reshape(4, 2).astype(np.float64) + [x0, y0])
                ids.append(int(i))
        return corners, ids

    def _entry_boxes(self, camera: str, size: tuple[int, int], t_s: float) -> list[Box]:
        """ROIs where untracked mapped markers project at ``t_s``, from the pose of the
        largest tracked marker (IPPE on its predicted corners) and the marker map."""
        tracks = self._tracks[camera]
        untracked = [m for m in self.detector.mapped_ids if m not in tracks and m in self.rig.markers]
        if not untracked:
            return []
        cam = self._cams[camera]
        src_id = max(tracks, key=lambda m: _size_px(tracks[m].corners_px))
        src = self.rig.markers.get(src_id)
        if src is None:
            return []
        tr = tracks[src_id]
        pred = tr.predict(t_s)
        ok, rvec, tvec = cv2.solvePnP(marker_corners_local(src.size_m), pred, cam.K, cam.D,
                                      flags=cv2.SOLVEPNP_IPPE_SQUARE)
        if not ok:
            return []
        R_cam_from_src = cv2.Rodrigues(rvec)[0]
        src_px = pred.mean(axis=0)
        boxes = []
        for mid in untracked:
            m = self.rig.markers[mid]
            p_src = (m.corners_ned_m - src.center_ned_m) @ src.R_ned_from_marker  # in src frame
            p_cam = p_src @ R_cam_from_src.T + tvec.ravel()
            if np.any(p_cam[:, 2] < 0.1):
                continue
            px = cv2.projectPoints(p_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3),
                                   cam.K, cam.D)[0].reshape(4, 2)
            if _size_px(px) < self.detector.min_marker_px:
                continue
            ctr = px.mean(axis=0)
            w, h = size
            # only when its predicted centre is in the image (one partly outside cannot
            # decode, but the prediction is uncertain: search the clamped ROI)
            if not (0 <= ctr[0] < w and 0 <= ctr[1] < h):
                continue
            # a single marker's PnP rotation is off by up to ~20 deg at range: widen by
            # a third of the distance to the source marker
            margin = self.roi_margin_px + 0.35 * float(np.linalg.norm(ctr - src_px))
            box = roi_about_centre(px, self.roi_scale, margin, size)
            if box is not None:
                boxes.append(box)
        return boxes


def _median_velocity(v: list[np.ndarray]) -> np.ndarray:
    """Per-axis median of velocities (px/s; zero for none), as np.median(v, axis=0)."""
    if not v:
        return np.zeros(2)
    if len(v) == 1:
        return v[0].copy()
    if len(v) == 2:
        return (v[0] + v[1]) / 2.0
    return np.median(v, axis=0)


def marker_detector(cfg, rig: Rig) -> MarkerDetector:
    """The config's ArUco detector for ``rig``'s mapped markers and cameras."""
    return MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), cfg.aruco.corner_refinement,
                          cfg.aruco.min_marker_px,
                          intrinsics={c.name: (c.K, c.D) for c in rig.cameras},
                          photometric_max_side_px=cfg.aruco.photometric_max_side_px,
                          image_gamma=cfg.aruco.image_gamma)


def make_finder(cfg, realtime: bool = False):
    """:func:`marker_finder` around :func:`marker_detector`, from the config alone (a
    camera's child process, vispos/daemon/camera_process.py)."""
    rig = Rig.from_config(cfg)
    return marker_finder(marker_detector(cfg, rig), rig, cfg, realtime)


def marker_finder(detector: MarkerDetector, rig: Rig, cfg, realtime: bool = False):
    """What the pipeline calls ``detect(image, t_s, camera)`` on: ``detector`` itself, a
    :class:`RoiTracker` around it when ``cfg.tracking.enabled`` (its background search in a
    thread where ``cfg.tracking.background_search`` says so: ``auto`` where ``realtime``,
    the daemon), and that wrapped in a
    :class:`~vispos.vision.learned.LearnedAssist` when ``cfg.learned_detector.enabled`` (and its
    model loads; otherwise a warning and no learned detection)."""
    t = cfg.tracking
    finder = detector
    background_thread = t.background_search == "thread" or (t.background_search == "auto" and realtime)
    if t.enabled:
        finder = RoiTracker(detector, rig, roi_scale=t.roi_scale, roi_margin_px=t.roi_margin_px,
                            motion_margin=t.motion_margin,
                            full_search_every_frames=t.full_search_every_frames,
                            predict_entries=t.predict_entries, max_track_age_s=t.max_track_age_s,
                            background_thread=background_thread)
    if cfg.learned_detector.enabled:
        from vispos.vision.learned import LearnedAssist, load_learned

        learned = load_learned(detector, cfg)
        if learned is not None:
            finder = LearnedAssist(finder, learned, cfg.learned_detector.every_frames,
                                   cfg.learned_detector.recent_s)
    return finder
