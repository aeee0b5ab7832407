"""The learned detector (vispos/vision/learned.py): the shipped ONNX model, decoding, no invented ids,
scheduling, and the pipeline with it switched on, off or without its model."""

from __future__ import annotations

import warnings

import cv2
import numpy as np
import pytest

from vispos.config import builtin_config_path, load_config
from vispos.geometry import Rig, ned_from_body_rpy
from vispos.vision.detection import MarkerDetector, make_dictionary
from vispos.vision.learned import (
    LearnedAssist,
    LearnedDetector,
    Proposal,
    builtin_model_path,
    network_input,
    proposals_from_maps,
)

THESIS = load_config(builtin_config_path("thesis"))
RIG = Rig.from_config(THESIS)
INTR = {c.name: (c.K, c.D) for c in RIG.cameras}


def _detector(ids=(1, 2)):
    return MarkerDetector("DICT_4X4_50", ids, intrinsics=INTR)


@pytest.fixture(scope="module")
def learned():
    return LearnedDetector(_detector())


def test_shipped_model_loads_with_onnxruntime_and_is_small(learned):
    path = builtin_model_path()
    assert path.is_file() and path.stat().st_size < 3 * 1024 * 1024
    img = np.full((1024, 1280), 100, np.uint8)
    out = learned.session.run(None, {learned._input: network_input(img)})[0]
    assert out.shape == (1, 2, 128, 160)  # one cell per 8 x 8 px


def test_proposals_from_maps_hand_values():
    heat = np.full((10, 12), -9.0, np.float32)
    heat[2, 3] = 2.0  # p = 0.88
    heat[2, 4] = 1.0  # a neighbour, not a local maximum
    heat[7, 9] = 0.0  # p = 0.5
    logs = np.zeros_like(heat)
    logs[7, 9] = np.log(2.0)
    props = proposals_from_maps(heat, logs, 0.4, 5)
    assert [(p.x_px, p.y_px, p.side_px) for p in props] == [(24.5, 16.5, 8.0), (72.5, 56.5, 16.0)]
    assert props[0].score == pytest.approx(1 / (1 + np.exp(-2.0)))
    assert proposals_from_maps(heat, logs, 0.4, 1) == props[:1]


def _small_marker(mid=1, cell=2.4, at=(300.3, 200.7), scale=10, seed=0):
    """A gray image with one marker of ``cell`` px cells (side 6 x cell) drawn at 10x and
    area-averaged down: exact corners known (OpenCV pixel centres)."""
    rng = np.random.default_rng(seed)
    h, w = 400, 600
    big = np.full((h * scale, w * scale), 150, np.uint8)
    d = make_dictionary("DICT_4X4_50")
    n = int(round(6 * cell * scale))
    q = int(round(cell * scale))
    mk = cv2.aruco.generateImageMarker(d, mid, n, borderBits=1)
    ox, oy = int(round((at[0] - 3 * cell) * scale)), int(round((at[1] - 3 * cell) * scale))
    big[oy - q:oy + n + q, ox - q:ox + n + q] = 235
    big[oy:oy + n, ox:ox + n] = np.where(mk > 127, 235, 20)
    img = cv2.resize(big, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), 0.6) + rng.normal(0, 1.5, (h, w))
    x0, y0 = (ox + 0.5) / scale - 0.5, (oy + 0.5) / scale - 0.5
    s = n / scale
    exp = np.array([[x0, y0], [x0 + s, y0], [x0 + s, y0 + s], [x0, y0 + s]])
    return np.clip(img, 0, 255).astype(np.uint8), exp


def test_decoding_maps_upscaled_corners_back_exactly(learned):
    """A 14 px marker, blurred (which plain detection misses):
    decoded from a rough proposal, its corners land on the exact ones."""
    img, exp = _small_marker()
    c = exp.mean(axis=0)
    o = learned.decode(img, Proposal(c[0] + 3.0, c[1] - 2.0, 13.0, 0.9), 0.5, "left")
    assert o is not None and o.marker_id == 1 and o.t_s == 0.5 and o.camera == "left"
    assert np.abs(o.corners_px - exp).max() < 0.25
    assert o.edge_noise_px is not None and o.edge_noise_px > 0
    # the border contrast for the corner noise model: quiet zone 235 minus border 20, a
    # little less on a 2.4 px cell blurred by the optics
    assert o.edge_contrast is not None and 170.0 < o.edge_contrast <= 216.0, o.edge_contrast


def test_a_proposal_without_a_marker_decodes_nothing(learned):
    """The network only says where to look: texture, an unmapped id or nothing at all
    never becomes an observation, whatever the proposals."""
    rng = np.random.default_rng(5)
    tex = cv2.GaussianBlur(rng.normal(120, 40, (400, 600)).astype(np.float32), (0, 0), 1.5)
    tex = np.clip(tex, 0, 255).astype(np.uint8)
    for x in range(40, 600, 70):
        for y in range(40, 400, 70):
            assert learned.decode(tex, Proposal(x, y, 14.0, 0.99), 0.0, "left") is None
    img, exp = _small_marker(mid=9)  # a real marker, but id 9 is not in the map
    c = exp.mean(axis=0)
    assert learned.decode(img, Proposal(c[0], c[1], 14.0, 0.99), 0.0, "left") is None
    low = LearnedDetector(_detector(), threshold=0.01, max_proposals=50)
    assert low.detect(tex, 0.0, "left") == []
    assert low.proposals > 0  # it did look


@pytest.fixture(scope="module")
def far_frame():
    """The thesis rig 19 m from its markers (~10 px sides, at OpenCV's own 9.6 px floor: its
    detector decodes nothing there; at 16.5 m plain detection now keeps both, since
    aruco.min_marker_px is 8), a render seed the model was not trained on."""
    from vispos.simulator import scenario_from_dict
    from vispos.simulator.render import SceneRenderer

    sc = scenario_from_dict({"config": "thesis", "seed": 99001, "duration_s": 1.0,
                             "trajectory": {"waypoints": [
                                 {"t_s": 0.0, "north_m": -5.0, "east_m": 0.0, "yaw_deg": 0.0}]}})
    r = SceneRenderer(sc)
    p = np.array([-19.0, 0.15, 0.0])
    R = ned_from_body_rpy(0.01, -0.01, 0.03)
    return r.render(0, p, R, 1000.0, 0), p, R


def test_shipped_model_finds_a_far_marker_plain_detection_misses(learned, far_frame):
    img, p, R = far_frame
    plain = _detector().detect(img, 0.0, "left")
    assert plain == []
    found = learned.detect(img, 0.0, "left")
    assert {o.marker_id for o in found} & {1, 2}
    for o in found:
        exact = RIG.left.project_body((RIG.markers[o.marker_id].corners_ned_m - p) @ R)
        assert np.abs(o.corners_px - exact).max() < 1.0


class _FakeLearned:
    def __init__(self):
        self.calls = []

    def detect(self, image, t_s, camera, known):
        self.calls.append((t_s, camera))
        return []


class _FakeBase:
    def __init__(self, seq):
        self.seq = list(seq)

    def detect(self, image, t_s, camera):
        from vispos.records import MarkerObservation

        return [MarkerObservation(t_s, camera, m, np.zeros((4, 2))) for m in self.seq.pop(0)]


_IMG = np.zeros((8, 8), np.uint8)  # the fakes never look at it


def test_learned_runs_on_schedule_and_when_a_marker_goes_missing():
    fake = _FakeLearned()
    a = LearnedAssist(_FakeBase([[1], [1], [1], [], [1], [1], [1]]), fake, every_frames=3,
                      recent_s=1.0)
    for k in range(7):
        a.detect(_IMG, float(k) * 0.1, "left")
    # scheduled: images 0, 3, 6; missing marker 1: image 3 (already scheduled)
    assert [t for t, _ in fake.calls] == [0.0, pytest.approx(0.3), pytest.approx(0.6)]
    fake2 = _FakeLearned()
    b = LearnedAssist(_FakeBase([[1], [], [], [1]]), fake2, every_frames=0, recent_s=0.15)
    for k in range(4):
        b.detect(_IMG, float(k) * 0.1, "left")
    # only on the loss: image 1 (seen 0.1 s ago) and image 2 (0.2 s > recent_s: no)
    assert [t for t, _ in fake2.calls] == [pytest.approx(0.1)]


def test_pipeline_with_learned_on_off_and_without_its_model(sample_quay, tmp_path):
    from vispos.io.sources import RecordingSource
    from vispos.pipeline import Pipeline

    base = load_config(builtin_config_path("sample_quay"))

    def with_learned(**kw):
        return base.model_copy(update={"learned_detector": base.learned_detector.model_copy(
            update={"enabled": True, **kw})})

    frames = list(RecordingSource(sample_quay))[:3]
    p = Pipeline(with_learned())
    assert isinstance(p.finder, LearnedAssist)
    r_on = p.run(frames)
    r_off = Pipeline(base).run(frames)
    assert len(r_on.fixes) >= len(r_off.fixes) > 0
    with pytest.warns(RuntimeWarning, match="learned detector disabled.*not found"):
        p2 = Pipeline(with_learned(model=str(tmp_path / "missing.onnx")))
    assert not isinstance(p2.finder, LearnedAssist)  # plain detection (ROI tracking by default)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r_missing = p2.run(frames)
    assert [f.marker_id for f in r_missing.fixes] == [f.marker_id for f in r_off.fixes]


def test_decode_quad_orders_corners_like_aruco_and_rejects_texture():
    """The cell-model decoder: any start corner gives the marker's top-left first; random
    quads on texture (no black border, no white ring, no exact code) decode nothing."""
    from vispos.vision.learned import decode_quad

    d = make_dictionary("DICT_4X4_50")
    for mid in (1, 2, 7):
        img, exp = _small_marker(mid=mid, cell=4.0)
        for k in range(4):
            got = decode_quad(img, np.roll(exp, k, axis=0), d, 4)
            assert got is not None and got[0] == mid
            assert np.abs(got[1] - exp).max() < 1e-9
    rng = np.random.default_rng(3)
    tex = cv2.GaussianBlur(rng.normal(120, 40, (400, 600)).astype(np.float32), (0, 0), 1.5)
    tex = np.clip(tex, 0, 255).astype(np.uint8)
    for _ in range(300):
        cx, cy, sd = rng.uniform(40, 560), rng.uniform(40, 360), rng.uniform(6, 30)
        q = np.array([[cx - sd, cy - sd], [cx + sd, cy - sd], [cx + sd, cy + sd],
                      [cx - sd, cy + sd]]) + rng.normal(0, 1.5, (4, 2))
        assert decode_quad(tex, q, d, 4) is None


def test_the_learned_assist_hands_the_trackers_background_search_on():
    """The daemon starts the ROI tracker's background search through its finder; wrapped in
    the learned assist, the search was never started (the assist hid it)."""
    class _Tracker(_FakeBase):
        background_due = True
        started = 0

        def start_background(self):
            self.started += 1
            self.background_due = False

    base = _Tracker([[1]])
    a = LearnedAssist(base, _FakeLearned(), every_frames=0)
    assert a.background_due is True
    a.start_background()
    assert base.started == 1 and a.background_due is False
    assert LearnedAssist(_FakeBase([]), _FakeLearned()).background_due is False
