"""ROI tracking (vispos/vision/tracking.py): ROIs scaled about their centres at every range and at
the image borders, recall and corners equal to full-frame detection, fallbacks."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vispos.config import builtin_config_path, config_from_dict, load_config
from vispos.errors import ConfigError
from vispos.geometry import Rig, ned_from_body_rpy
from vispos.io.sources import RecordingSource
from vispos.vision.detection import MarkerDetector, make_dictionary
from vispos.vision.tracking import RoiTracker, marker_finder, merge_boxes, roi_about_centre

THESIS = load_config(builtin_config_path("thesis"))
RIG = Rig.from_config(THESIS)
INTR = {c.name: (c.K, c.D) for c in RIG.cameras}


def _detector(cfg=THESIS, rig=RIG):
    return MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), intrinsics=INTR)


# ------------------------------------------------------------------ ROI geometry (pure)
def test_roi_is_scaled_about_the_box_centre_hand_values():
    c = np.array([[100.0, 200.0], [110.0, 200.0], [110.0, 220.0], [100.0, 220.0]])
    # centre (105, 210), half extents (5, 10) x 2 + 3 = (13, 23)
    assert roi_about_centre(c, 2.0, 3.0, (1280, 1024)) == (92, 187, 119, 234)
    # the same marker near the origin and far from it: the same box, shifted (no drift)
    far = roi_about_centre(c + [1000.0, 700.0], 2.0, 3.0, (1280, 1024))
    assert far == (1092, 887, 1119, 934)
    # clamped at the borders, never outside the image
    assert roi_about_centre(c - [98.0, 198.0], 2.0, 3.0, (1280, 1024)) == (0, 0, 21, 36)
    assert roi_about_centre(c + [1168.0, 802.0], 2.0, 3.0, (1280, 1024)) == (1260, 989, 1280, 1024)
    assert roi_about_centre(c + [5000.0, 0.0], 2.0, 3.0, (1280, 1024)) is None


def test_merge_boxes_unions_overlaps_only():
    assert merge_boxes([(0, 0, 10, 10), (5, 5, 20, 20), (30, 30, 40, 40)]) == [
        (0, 0, 20, 20), (30, 30, 40, 40)]
    assert merge_boxes([(0, 0, 10, 10), (10, 0, 20, 10)]) == [(0, 0, 10, 10), (10, 0, 20, 10)]
    # a chain: a-b overlap, b-c overlap after the first merge
    assert merge_boxes([(0, 0, 10, 10), (20, 0, 30, 10), (8, 0, 22, 10)]) == [(0, 0, 30, 10)]


@pytest.mark.parametrize("range_m", [2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 15.0, 20.0])
@pytest.mark.parametrize("bearing_deg", [-40.5, -20.0, 0.0, 20.0, 40.5])
@pytest.mark.parametrize("elev_deg", [-33.0, 0.0, 33.0])
def test_roi_holds_the_whole_marker_sheet_at_every_range_and_border(range_m, bearing_deg,
                                                                    elev_deg):
    """The thesis's bug: boxes enlarged about the wrong point lost markers past 4-5 m.
    A marker projected at 2-20 m, from the image centre to its borders: the ROI built from
    its corners holds every in-image pixel of its sheet (quiet zone included)."""
    cam = RIG.left
    size = 0.2628
    d = np.array([np.tan(np.radians(bearing_deg)), np.tan(np.radians(elev_deg)), 1.0])
    centre = range_m * d / np.linalg.norm(d)
    h = size / 2
    sheet = h * 8 / 6  # one white cell around the black square
    corners = centre + np.array([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]])
    sheet_pts = centre + np.array([[x, y, 0] for x in np.linspace(-sheet, sheet, 9)
                                   for y in np.linspace(-sheet, sheet, 9)])
    px = cv2.projectPoints(corners, np.zeros(3), np.zeros(3), cam.K, cam.D)[0].reshape(-1, 2)
    spx = cv2.projectPoints(sheet_pts, np.zeros(3), np.zeros(3), cam.K, cam.D)[0].reshape(-1, 2)
    w, hgt = cam.size_px
    box = roi_about_centre(px, 2.0, 16.0, (w, hgt))
    inside = (spx[:, 0] >= 0) & (spx[:, 0] <= w - 1) & (spx[:, 1] >= 0) & (spx[:, 1] <= hgt - 1)
    assert inside.any()  # every case is (at least partly) in view
    assert box is not None
    x0, y0, x1, y1 = box
    p = spx[inside]
    assert np.all(p[:, 0] >= x0) and np.all(p[:, 0] <= x1 - 1)
    assert np.all(p[:, 1] >= y0) and np.all(p[:, 1] <= y1 - 1)
    # where it is not clamped, the ROI is centred on the marker (not drifting with range)
    bc = 0.5 * (px.min(axis=0) + px.max(axis=0))
    if x0 > 0 and x1 < w:
        assert abs(0.5 * (x0 + x1 - 1) - bc[0]) <= 1.0
    if y0 > 0 and y1 < hgt:
        assert abs(0.5 * (y0 + y1 - 1) - bc[1]) <= 1.0


# ------------------------------------------------------------------ synthetic images
def _scene(markers, size=(640, 480), seed=0):
    """Textured gray image with markers: list of (id, centre_x, centre_y, side_px)."""
    rng = np.random.default_rng(seed)
    w, h = size
    img = cv2.GaussianBlur(rng.normal(120, 20, (h, w)).astype(np.float32), (0, 0), 2.0)
    d = make_dictionary("DICT_4X4_50")
    for mid, cx, cy, side in markers:
        cell = int(side) // 6  # integer cells, pasted at integer pixels: an exact marker
        mk = cv2.aruco.generateImageMarker(d, mid, 6 * cell, borderBits=1)
        sheet = cv2.copyMakeBorder(mk, 2 * cell, 2 * cell, 2 * cell, 2 * cell,
                                   cv2.BORDER_CONSTANT, value=230).astype(np.float32)
        n = sheet.shape[0]
        x0, y0 = int(round(cx - n / 2)), int(round(cy - n / 2))
        xa, ya, xb, yb = max(x0, 0), max(y0, 0), min(x0 + n, w), min(y0 + n, h)
        img[ya:yb, xa:xb] = sheet[ya - y0:yb - y0, xa - x0:xb - x0]
    img = cv2.GaussianBlur(img, (0, 0), 0.6)
    return np.clip(img + rng.normal(0, 2, img.shape), 0, 255).astype(np.uint8)


def _ids_corners(obs):
    return {o.marker_id: o.corners_px for o in obs}


@pytest.mark.parametrize("where", ["left", "right", "top", "bottom", "corner"])
def test_markers_at_the_image_border_are_tracked(where):
    """Markers moving along each border: ROI detection equals full-frame detection."""
    w, h = 640, 480
    full, trk = _detector(), RoiTracker(_detector(), RIG, predict_entries=False,
                                        full_search_every_frames=1000)
    side = 48.0
    edge = 0.5 * side + 12  # black square 12 px from the border, quiet zone to its edge
    n_full = 0
    for k in range(6):
        s = 8.0 * k
        cx, cy = {"left": (edge, 150 + s), "right": (w - edge, 150 + s),
                  "top": (200 + s, edge), "bottom": (200 + s, h - edge),
                  "corner": (edge + 0.5 * k, edge + 0.5 * k)}[where]
        img = _scene([(1, cx, cy, side)], seed=k)
        a = _ids_corners(full.detect(img, 0.1 * k, "left"))
        b = _ids_corners(trk.detect(img, 0.1 * k, "left"))
        assert sorted(b) == [1]
        if a:  # (full-frame ArUco itself misses a marker this near a corner now and then)
            assert np.abs(a[1] - b[1]).max() < 1e-9
            n_full += 1
        assert trk.last_full_search == (k == 0)
    assert n_full >= 4


def test_lost_marker_falls_back_to_full_frame_and_finds_the_others():
    trk = RoiTracker(_detector(), RIG, predict_entries=False, full_search_every_frames=1000)
    img = _scene([(1, 150, 200, 50), (2, 450, 260, 50)])
    assert sorted(_ids_corners(trk.detect(img, 0.0, "left"))) == [1, 2]
    assert trk.detect(img, 0.1, "left") and not trk.last_full_search
    # marker 1 jumps far away (outside its ROI): a full-frame search finds it at once
    img2 = _scene([(1, 520, 80, 50), (2, 452, 261, 50)])
    assert sorted(_ids_corners(trk.detect(img2, 0.2, "left"))) == [1, 2]
    assert trk.last_full_search and trk.stats.full_lost == 1
    # marker 2 gone: lost -> full search, marker 1 still found, track of 2 dropped
    img3 = _scene([(1, 521, 81, 50)])
    assert sorted(_ids_corners(trk.detect(img3, 0.3, "left"))) == [1]
    assert trk.last_full_search and trk.stats.full_lost == 2
    assert trk.detect(img3, 0.4, "left") and not trk.last_full_search


def test_a_new_marker_is_found_at_the_background_rate():
    trk = RoiTracker(_detector(), RIG, predict_entries=False, full_search_every_frames=4)
    one = _scene([(1, 150, 200, 50)])
    two = _scene([(1, 150, 200, 50), (2, 450, 260, 50)])
    seen = [sorted(_ids_corners(trk.detect(im, 0.1 * k, "left")))
            for k, im in enumerate([one, one, two, two, two, two])]
    assert seen[:2] == [[1], [1]]
    assert seen[-1] == [1, 2]
    assert trk.stats.full_searches == 2  # the first image and the 4th-image background search


def _held(trk):
    """The tracker's background search, held until the returned event is set (then the
    real search): a frame that returns while it is held did not wait for it."""
    import threading

    go, raw = threading.Event(), trk._bg_raw

    def held(image):
        assert go.wait(10.0)
        return raw(image)
    trk._bg_raw = held
    return go


def test_the_background_search_runs_beside_the_frames_and_its_finds_are_tracked():
    """tracking.background_search thread: the 4th image's background-rate search runs in its
    thread (held there: the frames go on without it, on their ROIs); once it is done, what it
    found that was not tracked is searched for in the next image's ROIs and tracked from
    there, without a full-frame search in line."""
    trk = RoiTracker(_detector(), RIG, predict_entries=False, full_search_every_frames=4,
                     background_thread=True)
    go = _held(trk)
    one = _scene([(1, 150, 200, 50)])
    two = _scene([(1, 150, 200, 50), (2, 450, 260, 50)])
    try:
        seen = []
        for k, im in enumerate([one, one, two, two, two]):
            seen.append(sorted(_ids_corners(trk.detect(im, 0.1 * k, "left"))))
            trk.start_background()  # the frame's work done (Pipeline.vision calls it)
        assert seen == [[1]] * 5  # the 4th image's search held: marker 2 not yet known
        assert trk.stats.background_searches == 1 and trk.stats.full_searches == 1
        go.set()
        trk._bg["left"][1].result(10.0)
        assert sorted(_ids_corners(trk.detect(two, 0.5, "left"))) == [1, 2]
        assert trk.stats.background_found == 1 and trk.stats.full_searches == 1
        assert sorted(_ids_corners(trk.detect(two, 0.6, "left"))) == [1, 2]  # now tracked
        assert not trk.last_full_search
    finally:
        go.set()
        trk.close()


def test_a_second_copy_found_in_the_background_is_returned_with_the_tracked_one():
    """A copy of a tracked id elsewhere in the image (a decoy, a phantom) found by the
    background search: the next ROIs find both, flagged duplicate, for the fix maker to keep
    the one that fits the map; a lost marker still searches the full frame at once."""
    trk = RoiTracker(_detector(), RIG, predict_entries=False, full_search_every_frames=2,
                     background_thread=True)
    one = _scene([(1, 150, 200, 50)])
    both = _scene([(1, 150, 200, 50), (1, 450, 260, 50)])
    try:
        trk.detect(one, 0.0, "left")
        trk.detect(both, 0.1, "left")  # the ROI of the tracked one: one copy
        trk.detect(both, 0.2, "left")  # due: the background search starts with the frame done
        trk.start_background()
        trk._bg["left"][1].result(10.0)
        obs = trk.detect(both, 0.3, "left")
        assert [o.marker_id for o in obs] == [1, 1] and all(o.duplicate for o in obs)
        assert trk.stats.full_searches == 1
        gone = _scene([(1, 520, 80, 50)])  # both gone from where they were: lost
        assert sorted(_ids_corners(trk.detect(gone, 0.4, "left"))) == [1]
        assert trk.last_full_search and trk.stats.full_lost == 1
    finally:
        trk.close()


def test_a_due_background_search_waits_for_the_frame_to_be_done():
    """The background-rate search due in an image starts only when start_background says
    the frame's own work is done (two searches side by side take 1.6x as long each on a
    2-core machine): detect() leaves it due, start_background() starts it, once; where the
    thread is gone meanwhile nothing starts and that camera's next image is searched whole."""
    trk = RoiTracker(_detector(), RIG, predict_entries=False, full_search_every_frames=2,
                     background_thread=True)
    one = _scene([(1, 150, 200, 50)])
    try:
        trk.detect(one, 0.0, "left")  # nothing tracked: a full search in line
        trk.detect(one, 0.1, "left")
        assert not trk.background_due
        trk.detect(one, 0.2, "left")  # due
        assert trk.background_due and "left" not in trk._bg
        assert trk.stats.background_searches == 1
        trk.start_background()
        assert not trk.background_due and "left" in trk._bg
        trk._bg["left"][1].result(10.0)
        trk.start_background()  # nothing due: nothing more started
        assert trk.stats.background_searches == 1
        trk.detect(one, 0.3, "left")
        trk.detect(one, 0.4, "left")  # due again
        assert trk.background_due
        trk._pool.shutdown(wait=True)  # the thread gone under the frame (closed elsewhere)
        trk.start_background()  # cannot start: the camera's next image is searched whole
        assert not trk.background_due
        trk.detect(one, 0.5, "left")
        assert trk.last_full_search
    finally:
        trk.close()
    assert not trk.background_due


def test_background_search_auto_is_a_thread_in_real_time_only(tmp_path):
    from vispos.pipeline import Pipeline

    cfg = THESIS
    assert cfg.tracking.background_search == "auto"
    offline, live = Pipeline(cfg), Pipeline(cfg, realtime=True)
    assert offline.finder._pool is None and live.finder._pool is not None
    live.close()
    assert live.finder._pool is None
    forced = cfg.model_copy(update={"tracking": cfg.tracking.model_copy(
        update={"background_search": "inline"})})
    assert Pipeline(forced, realtime=True).finder._pool is None
    with pytest.raises(ConfigError, match=r"tracking\.background_search"):
        config_from_dict({**THESIS.model_dump(mode="json", warnings=False),
                          "tracking": {"background_search": "sometimes"}}, "x")


def test_an_unmapped_or_phantom_id_is_never_returned():
    trk = RoiTracker(_detector(), RIG, predict_entries=False)
    img = _scene([(1, 150, 200, 50), (9, 450, 260, 50)])  # 9 is not in the map
    for k in range(3):
        assert sorted(_ids_corners(trk.detect(img, 0.1 * k, "left"))) == [1]


# ------------------------------------------------------------------ simulated sequences
@pytest.fixture(scope="module")
def renderer():
    """One simulator renderer of the thesis rig and quay (poses are given per image)."""
    from vispos.simulator import scenario_from_dict
    from vispos.simulator.render import SceneRenderer

    sc = scenario_from_dict({"config": "thesis", "seed": 11, "duration_s": 1.0,
                             "trajectory": {"waypoints": [
                                 {"t_s": 0.0, "north_m": -5.0, "east_m": 0.0, "yaw_deg": 0.0}]}})
    return SceneRenderer(sc)


def _sim(renderer, range_m, frames=3, east_m=0.1, dt_s=0.2, de_m=0.01):
    """Left images of an approach: per frame 4 cm closer, ``de_m`` east, rolling and yawing."""
    out = []
    for i in range(frames):
        t = 1000.0 + i * dt_s
        p = np.array([-range_m + 0.04 * i, east_m + de_m * i, 0.0])
        R = ned_from_body_rpy(np.radians(1.0 * np.sin(i)), 0.0, np.radians(0.8 * np.cos(i)))
        out.append((t, renderer.render(0, p, R, t, i)))
    return out


def _compare(frames, trk, full, camera="left"):
    n = found = 0
    diffs = [0.0]
    for t, img in frames:
        a = _ids_corners(full.detect(img, t, camera))
        b = _ids_corners(trk.detect(img, t, camera))
        assert set(b) <= set(a) | set(b)
        n += len(a)
        found += len(set(a) & set(b))
        diffs += [float(np.abs(a[k] - b[k]).max()) for k in set(a) & set(b)]
    return n, found, max(diffs)


@pytest.mark.parametrize("range_m", [2.2, 4.0, 6.0, 9.0, 12.0])
def test_tracking_at_every_range_equals_full_frame(renderer, range_m):
    """Simulated approach frames at 2-12 m (markers of 90 px down to 16 px): after the first
    full search every marker is found in its ROI, with full-frame corners."""
    frames = _sim(renderer, range_m)
    full, trk = _detector(), RoiTracker(_detector(), RIG, full_search_every_frames=1000)
    n, found, dmax = _compare(frames, trk, full)
    assert n == 2 * len(frames) and found == n
    assert dmax < 0.25
    assert trk.stats.full_searches == 1  # only the first image


def test_a_marker_entering_the_view_is_found_by_map_prediction(renderer):
    """The vessel ~2 m west of the markers, moving east: marker 2 is beyond the right border
    at first; it is found from marker 1's pose + the map as soon as it is in view, before
    any background full search."""
    got_full, got_trk = [], []
    full, trk = _detector(), RoiTracker(_detector(), RIG, full_search_every_frames=1000)
    for t, img in _sim(renderer, 3.0, frames=8, east_m=-1.95, dt_s=0.1, de_m=0.1):
        got_full.append(sorted(_ids_corners(full.detect(img, t, "left"))))
        got_trk.append(sorted(_ids_corners(trk.detect(img, t, "left"))))
    assert got_full[0] == [1] and got_full[-1] == [1, 2]  # the scene does what we want
    assert got_trk == got_full
    assert trk.stats.entered >= 1 and trk.stats.full_searches == 1


def test_sample_quay_recall_and_corners(sample_quay):
    """The independent renderer's recording (2 fps, 3 markers, both cameras)."""
    cfg = load_config(sample_quay / "rig.json")
    rig = Rig.from_config(cfg)
    intr = {c.name: (c.K, c.D) for c in rig.cameras}
    full = MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), intrinsics=intr)
    trk = RoiTracker(MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), intrinsics=intr),
                     rig, full_search_every_frames=15)
    n = found = 0
    dmax = 0.0
    for f in RecordingSource(sample_quay):
        for cam, img, t in (("left", f.left, f.t_left_s), ("right", f.right, f.t_right_s)):
            a = _ids_corners(full.detect(img, t, cam))
            b = _ids_corners(trk.detect(img, t, cam))
            n += len(a)
            found += len(set(a) & set(b))
            dmax = max([dmax] + [float(np.abs(a[k] - b[k]).max()) for k in set(a) & set(b)])
    assert n >= 100 and found / n >= 0.995
    assert dmax < 0.25
    assert trk.stats.full_searches <= 0.15 * trk.stats.images


def test_pipeline_with_tracking_gives_the_full_frame_fixes(sample_quay):
    from vispos.pipeline import Pipeline

    cfg = load_config(builtin_config_path("sample_quay"))
    assert cfg.tracking.enabled  # the default
    base = cfg.model_copy(update={"tracking": cfg.tracking.model_copy(update={"enabled": False})})
    on = base.model_copy(update={"tracking": base.tracking.model_copy(update={"enabled": True})})
    frames = list(RecordingSource(sample_quay))[:5]
    r_off, r_on = Pipeline(base).run(frames), Pipeline(on).run(frames)
    key = sorted((f.t_s, f.method, str(f.marker_id)) for f in r_off.fixes)
    assert key and key == sorted((f.t_s, f.method, str(f.marker_id)) for f in r_on.fixes)
    p = Pipeline(on)
    assert isinstance(p.finder, RoiTracker)
    assert marker_finder(p.detector, p.rig, base) is p.detector


def test_tracking_config_is_validated():
    data = THESIS.model_dump()
    data["tracking"] = {"enabled": True, "roi_scale": 0.5}
    with pytest.raises(ConfigError, match=r"tracking\.roi_scale"):
        config_from_dict(data)
    data["tracking"] = {"enabled": True, "full_every": 3}
    with pytest.raises(ConfigError, match=r"tracking\.full_every: unknown key"):
        config_from_dict(data)



def test_track_helpers_equal_the_numpy_reductions_bit_for_bit():
    """The tracker's small-array helpers give exactly (==) the numbers of the numpy calls they
    stand for, so ROI boxes (floor/ceil of them) are those of the plain formulas."""
    from vispos.vision.tracking import _centre_px, _median_velocity, _size_px

    rng = np.random.default_rng(8)
    for _ in range(200):
        c = rng.uniform(0, 1280, (4, 2)) * rng.uniform(0.001, 1.0)
        assert np.array_equal(_centre_px(c), c.mean(axis=0))
        assert _size_px(c) == float(np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
    for n in range(6):
        v = [rng.normal(0, 300, 2) for _ in range(n)]
        ref = np.median(v, axis=0) if v else np.zeros(2)
        assert np.array_equal(_median_velocity(v), ref)


def test_a_forgotten_copy_is_not_followed_and_the_next_image_is_searched_whole():
    """The tracker followed a copy of id 2 (the real marker hidden); when the pipeline says
    that copy failed the size or map check, the track is dropped and the next image gets a
    full-frame search, which finds the real marker where the ROI never looked."""
    trk = RoiTracker(_detector(), RIG, predict_entries=False, full_search_every_frames=1000)
    copy_only = _scene([(1, 150, 200, 50), (2, 450, 260, 50)])
    both = _scene([(1, 150, 200, 50), (2, 450, 260, 50), (2, 560, 400, 50)])
    trk.detect(copy_only, 0.0, "left")
    found = trk.detect(both, 0.1, "left")  # ROI search: only the copy it follows
    assert not trk.last_full_search and [o.corners_px.mean(axis=0)[0] < 500 for o in found
                                         if o.marker_id == 2] == [True]
    trk.forget("left", 2)
    trk.forget("right", 2)  # no track there: nothing happens
    assert trk.stats.forgotten == 1
    found = trk.detect(both, 0.2, "left")
    assert trk.last_full_search
    assert any(o.marker_id == 2 and o.corners_px.mean(axis=0)[0] > 500 for o in found)


def test_pipeline_forgets_copies_that_fail_the_size_or_map_check():
    from vispos.pipeline import Pipeline
    from vispos.records import Fix

    pipe = Pipeline(load_config(builtin_config_path("thesis")), None)
    told = []
    pipe.finder = type("F", (), {"forget": lambda self, cam, mid: told.append((cam, mid))})()

    def fix(method, mid, why):
        return Fix(0.0, mid, method, np.zeros(3), np.eye(3), None, None, None, None, 5.0, 0.1,
                   extra={"check_failed": why} if why else {})

    pipe._forget_wrong_copies([fix("stereo", 2, "size: side 0.18 m"), fix("mono_left", 1, "map: 3 m"),
                               fix("mono_right", 1, "agree: differs"), fix("mono_left", 4, None),
                               fix("stereo", 5, "duplicate: a copy")])
    assert told == [("left", 2), ("right", 2), ("left", 1)]
