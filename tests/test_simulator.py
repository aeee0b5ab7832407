"""Simulator: exact marker rendering, determinism, recording format, scenario errors,
mirror images. Expected values come from vispos.geometry's projection (checked
against an independent renderer's recording) or from first principles, never
from the renderer itself."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from vispos.config import load_config
from vispos.errors import ScenarioError
from vispos.geometry import ned_from_body_rpy, rpy_from_ned_from_body
from vispos.simulator import (
    load_scenario,
    render_frame,
    scenario_from_dict,
    simulated_frames,
    write_recording,
)
from vispos.simulator.frames import FrameMaker
from vispos.simulator.render import SceneRenderer, nrooks_offsets, undistorted_grid
from vispos.simulator.scenario import scenario_with_overrides
from vispos.simulator.trajectory import Trajectory


def _tiny(**over) -> dict:
    """A 2-frame scenario mapping on the thesis rig."""
    d = {"config": "thesis", "seed": 3, "fps": 5.0, "duration_s": 0.4,
         "trajectory": {"waypoints": [{"t_s": 0.0, "north_m": -5.2, "east_m": 0.1, "yaw_deg": 0.0},
                                      {"t_s": 0.4, "north_m": -5.0, "east_m": 0.1, "yaw_deg": 0.5}]},
         "waves": {"roll_deg": [{"amplitude": 1.5, "period_s": 4.0}], "heave_m": [{"amplitude": 0.03, "period_s": 3.0}]}}
    d.update(over)
    return d


@pytest.fixture(scope="module")
def renderer() -> SceneRenderer:
    return SceneRenderer(load_scenario("short"))


def _pose(dist_m: float):
    """Body pose with the left camera ``dist_m`` from the wall, turned by waves."""
    p = np.array([-dist_m - 0.2, 0.1, 0.02])
    return p, ned_from_body_rpy(np.deg2rad(1.5), np.deg2rad(-1.2), np.deg2rad(2.0))


# --------------------------------------------------------------------- (a) exactness
@pytest.mark.parametrize("dist_m", [3.0, 6.0, 10.0])
def test_detected_corners_match_exact_projection(renderer, dist_m):
    p, R = _pose(dist_m)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50), params)
    errs = []
    for ci, cam in enumerate(renderer.rig.cameras):
        img = renderer.render(ci, p, R, 1000.0, 0)
        assert img.shape == (cam.size_px[1], cam.size_px[0]) and img.dtype == np.uint8
        corners, ids, _ = det.detectMarkers(img)
        assert ids is not None and sorted(ids.ravel().tolist()) == [1, 2], f"{cam.name} at {dist_m} m"
        for c, mid in zip(corners, ids.ravel(), strict=True):
            m = renderer.rig.markers[int(mid)]
            expected = cam.project_body((m.corners_ned_m - p) @ R)
            errs.append(np.abs(c.reshape(4, 2) - expected))
    assert np.median(np.concatenate(errs)) < 0.3


@pytest.mark.parametrize("dist_m", [2.5, 10.0])
def test_marker_edges_are_exact(renderer, dist_m):
    """Area-averaged edges: summing the coverage across an edge gives its position
    (first principles), which must match the exact projection of the 3-D edge."""
    p, R = _pose(dist_m)
    L = renderer.radiance(0, p, R, 1000.0)
    cam, m = renderer.rig.left, renderer.rig.markers[1]
    paper, ink = renderer.ph.paper_albedo, renderer.ph.ink_albedo
    tl, _, _, bl = m.corners_ned_m
    s = np.linspace(0.15, 0.85, 300)[:, None]
    px = cam.project_body((bl + s * (tl - bl) - p) @ R)  # left edge of the black square
    order = np.argsort(px[:, 1])
    half = 0.55 * (m.size_m / 6) * cam.K[0, 0] / dist_m  # less than one cell: quiet zone | border
    errs = []
    for v in range(int(np.ceil(px[:, 1].min())), int(np.floor(px[:, 1].max())) + 1):
        ue = np.interp(v, px[order, 1], px[order, 0])
        ua, ub = int(np.floor(ue - half)), int(np.ceil(ue + half))
        frac_paper = (L[v, ua:ub + 1] - ink) / (paper - ink)
        errs.append(ua - 0.5 + frac_paper.sum() - ue)
    errs = np.array(errs)
    assert len(errs) > 10
    assert abs(errs.mean()) < 0.01 and np.abs(errs).max() < 0.06


def test_supersampling_pattern_is_unbiased_nrooks():
    o = nrooks_offsets(4)
    assert o.shape == (16, 2)
    assert np.allclose(o.mean(axis=0), 0.0)
    assert len(np.unique(o[:, 0])) == 16 and len(np.unique(o[:, 1])) == 16
    assert np.all(np.abs(o) < 0.5)


def test_ray_grid_inverts_the_lens_model(renderer):
    cam = renderer.rig.left
    grid = undistorted_grid(cam.K, cam.D, cam.size_px)
    v, u = np.mgrid[0:cam.size_px[1]:97, 0:cam.size_px[0]:101]
    rays = np.column_stack([grid[v, u].reshape(-1, 2), np.ones(u.size)])
    px = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.D)[0].reshape(-1, 2)
    assert np.abs(px - np.column_stack([u.ravel(), v.ravel()])).max() < 1e-6


# -------------------------------------------------------------------- (b) determinism
def test_same_scenario_renders_bit_identical_images():
    sc = scenario_from_dict(_tiny())
    a = render_frame(sc, 1)
    b = render_frame(sc, 1, FrameMaker(scenario_from_dict(_tiny())))
    assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
    c = render_frame(scenario_from_dict(_tiny(seed=4)), 1)
    assert not np.array_equal(a.left, c.left)


def test_pool_gives_the_same_frames_in_order():
    sc = scenario_from_dict(_tiny())
    single = list(simulated_frames(sc, workers=1))
    pooled = list(simulated_frames(sc, workers=2))
    assert [f.index for f in pooled] == [0, 1]
    for a, b in zip(single, pooled, strict=True):
        assert a.t_left_s == b.t_left_s and np.array_equal(a.left, b.left)
        assert np.array_equal(a.right, b.right)


# ------------------------------------------------------------------ (c) recording
def _read(path: Path) -> tuple[list[str], list[list[str]]]:
    with path.open() as fh:
        rows = list(csv.reader(fh))
    return rows[0], rows[1:]


def test_recording_files_follow_formats(tmp_path, sample_quay):
    sc = scenario_from_dict(_tiny(stereo={"right_time_offset_s": 0.002}))
    out = write_recording(sc, tmp_path / "rec", workers=1)

    head, rows = _read(out / "frames.csv")
    assert head == ["index", "t_left_s", "t_right_s", "left", "right"]
    assert [r[0] for r in rows] == ["0", "1"]
    t_l = np.array([float(r[1]) for r in rows])
    assert np.allclose(t_l, [1000.0, 1000.2]) and all(len(r[1].split(".")[1]) == 6 for r in rows)
    assert np.allclose([float(r[2]) for r in rows], t_l + 0.002)
    for r in rows:
        img = cv2.imread(str(out / r[3]), cv2.IMREAD_UNCHANGED)
        assert img.shape == (1024, 1280) and img.dtype == np.uint8
        assert (out / r[4]).is_file()
    # the written PNGs are the images the in-memory source gives
    assert np.array_equal(cv2.imread(str(out / rows[1][3]), cv2.IMREAD_UNCHANGED), render_frame(sc, 1).left)

    head, rows = _read(out / "truth.csv")
    assert head == ["t_s", "north_m", "east_m", "down_m", "roll_rad", "pitch_rad", "yaw_rad"]
    truth = np.array(rows, float)
    assert np.all(np.diff(truth[:, 0]) > 0)
    for t in list(t_l) + list(t_l + 0.002):
        assert np.min(np.abs(truth[:, 0] - t)) < 1e-9
    assert np.median(np.diff(truth[:, 0])) == pytest.approx(0.02, abs=1e-6)
    assert np.all(np.abs(np.diff(truth[:, 6])) < 0.1)  # unwrapped, smooth

    head, rows = _read(out / "attitude.csv")
    assert head == ["t_s", "roll_rad", "pitch_rad", "yaw_rad", "rollspeed_radps",
                    "pitchspeed_radps", "yawspeed_radps"]
    att = np.array(rows, float)
    assert np.all(np.diff(att[:, 0]) > 0) and np.allclose(np.diff(att[:, 0]), 0.05)
    assert att[0, 0] == pytest.approx(1000.0)

    cfg_rec = load_config(out / "rig.json")
    cfg = sc.load_rig_config()
    for key in ("cameras", "mount", "markers", "datum"):
        assert getattr(cfg_rec, key) == getattr(cfg, key), key
    assert cfg_rec.stereo.R == cfg.stereo.R and cfg_rec.stereo.T_m == cfg.stereo.T_m
    assert cfg_rec.aruco.dictionary == cfg.aruco.dictionary
    rig = json.loads((out / "rig.json").read_text())
    sample = json.loads((sample_quay / "rig.json").read_text())
    assert set(sample) <= set(rig)  # the same layout as the independent sample recording
    assert load_scenario(out / "scenario.yaml").model_dump() == sc.model_dump()


def test_truth_and_attitude_are_consistent():
    sc = load_scenario("thesis")
    traj = Trajectory(sc)
    t = sc.t0_s + np.linspace(0.5, sc.duration_s - 0.5, 40)
    s = traj.sample(t)
    dt = 1e-4
    for k, tk in enumerate(t):
        R0 = ned_from_body_rpy(*traj.sample(tk - dt).rpy_rad[0])
        R1 = ned_from_body_rpy(*traj.sample(tk + dt).rpy_rad[0])
        W = (R0.T @ R1 - R1.T @ R0) / (4 * dt)  # skew(omega_body)
        assert np.allclose([W[2, 1], W[0, 2], W[1, 0]], s.pqr_radps[k], atol=1e-6)
    # the thesis run: left camera from ~12 m to ~2 m and back, bow to the wall, < 180 pairs
    cam_x = 0.2
    n = traj.sample(sc.t0_s + np.arange(sc.n_frames) / sc.fps).p_ned_m[:, 0] + cam_x
    assert 11.5 < -n[0] < 12.5 and 1.7 < -n.max() < 2.3 and 11.5 < -n[-1] < 12.5
    assert sc.n_frames <= 180
    rpy = np.array([rpy_from_ned_from_body(ned_from_body_rpy(*r)) for r in s.rpy_rad])
    assert np.abs(np.rad2deg(rpy)).max() < 4.0
    v = np.diff(traj.sample(sc.t0_s + np.arange(0, sc.duration_s, 0.01)).p_ned_m[:, 0]) / 0.01
    assert 0.6 < v.max() < 0.9 and np.abs(np.diff(v)).max() < 0.02  # continuous speed (no jumps)
    att = simulated_frames(sc).attitude_rows()
    yaw_err = np.angle(np.exp(1j * (att[:, 3] - traj.sample(att[:, 0]).rpy_rad[:, 2])))
    assert np.rad2deg(np.mean(yaw_err)) == pytest.approx(sc.attitude.compass_offset_deg, abs=0.2)
    # roll/pitch: white noise about the truth, plus a constant offset when configured
    tilt_err = np.rad2deg(att[:, 1:3] - traj.sample(att[:, 0]).rpy_rad[:, :2])
    assert np.abs(tilt_err.mean(axis=0)).max() < 0.05
    assert tilt_err.std(axis=0) == pytest.approx([sc.attitude.tilt_noise_deg] * 2, rel=0.15)
    sc_b = sc.model_copy(update={"attitude": sc.attitude.model_copy(update={"tilt_bias_deg": [1.0, -0.7]})})
    att_b = simulated_frames(sc_b).attitude_rows()
    np.testing.assert_allclose(np.rad2deg(att_b[:, 1:3] - att[:, 1:3]), np.tile([1.0, -0.7], (len(att), 1)),
                               atol=1e-9)


# ------------------------------------------------------------- (d) scenario errors
def test_bad_scenario_key_names_the_key(tmp_path):
    with pytest.raises(ScenarioError, match=r"photometric\.noise_sigma: unknown key"):
        scenario_from_dict(_tiny(photometric={"noise_sigma": 2.0}))
    with pytest.raises(ScenarioError, match=r"fps: .*greater than 0"):
        scenario_from_dict(_tiny(fps=-1))
    with pytest.raises(ScenarioError, match=r"trajectory\.waypoints\.1\.north_m"):
        scenario_from_dict(_tiny(trajectory={"waypoints": [{"t_s": 0, "north_m": -5, "east_m": 0, "yaw_deg": 0},
                                                           {"t_s": 1, "north_m": "far", "east_m": 0, "yaw_deg": 0}]}))
    p = tmp_path / "s.yaml"
    p.write_text("duration_s: 1\ntrajectory: {waypoints: [{t_s: 0, north_m: -5, east_m: 0, yaw_deg: 0}]}\n"
                 "config: nope/missing.yaml\n")
    with pytest.raises(ScenarioError, match="config"):
        load_scenario(p).load_rig_config()
    with pytest.raises(ScenarioError, match="no built-in scenario"):
        load_scenario("no_such_scenario")



def test_scenario_overrides_replace_dotted_keys_and_name_a_bad_one():
    """bench/long_range.py --render: a scene rendered unlike ours, by dotted keys, validated
    like a scenario file; the rest of the scene (its rig config, seed) stays."""
    sc = load_scenario("long_range")
    out = scenario_with_overrides(sc, {"photometric.blur_sigma_px": 1.0, "seed": 7})
    assert out.photometric.blur_sigma_px == 1.0 and out.seed == 7
    assert sc.photometric.blur_sigma_px == 0.5  # the original untouched
    assert out.photometric.noise_sigma_dn == sc.photometric.noise_sigma_dn
    assert out.config_path() == sc.config_path()
    with pytest.raises(ScenarioError, match=r"photometric\.blurr: unknown key \(have: .*blur_sigma_px"):
        scenario_with_overrides(sc, {"photometric.blurr": 1.0})
    with pytest.raises(ScenarioError, match=r"photometric\.blur_sigma_px: .*less than or equal to 3"):
        scenario_with_overrides(sc, {"photometric.blur_sigma_px": 9.0})


def test_gamma_encodes_the_linear_image_after_its_noise():
    """photometric.gamma: the same linear image (same seeded noise), encoded as
    255 (DN / 255)^(1 / gamma) before the 8-bit rounding; 1 leaves the render as it was."""
    base = scenario_from_dict(_tiny())
    enc = scenario_with_overrides(base, {"photometric.gamma": 2.2})
    lin = render_frame(base, 0).left.astype(np.float64)
    out = render_frame(enc, 0).left.astype(np.float64)
    # the linear DN lies within half a level of its rounded value; so the encoding's
    expected_lo = 255.0 * (np.clip(lin - 0.5, 0, 255) / 255.0) ** (1 / 2.2)
    expected_hi = 255.0 * (np.clip(lin + 0.5, 0, 255) / 255.0) ** (1 / 2.2)
    assert np.all(out >= np.floor(expected_lo + 0.5) - 1) and np.all(out <= np.floor(expected_hi + 0.5) + 1)
    assert out.mean() > lin.mean() + 20  # dark and mid greys lifted
    same = scenario_with_overrides(base, {"photometric.gamma": 1.0})
    assert np.array_equal(render_frame(same, 0).left, lin.astype(np.uint8))

# ---------------------------------------------------------------- (e) mirror images
def test_markers_are_mirrored_in_the_water():
    sc_on = scenario_from_dict(_tiny())
    sc_off = scenario_from_dict(_tiny(reflections={"enabled": False}))
    r_on, r_off = SceneRenderer(sc_on), SceneRenderer(sc_off)
    p, R = _pose(5.0)
    cam = r_on.rig.left
    on = r_on.radiance(0, p, R, 1000.0)
    off = r_off.radiance(0, p, R, 1000.0)
    # where the mirror image of marker 1 must be: its corners reflected in the plane down = 0
    m = r_on.rig.markers[1]
    mirror = m.corners_ned_m * np.array([1.0, 1.0, -1.0])
    q = cam.project_body((mirror - p) @ R)
    u0, v0 = np.floor(q.min(axis=0)).astype(int)
    u1, v1 = np.ceil(q.max(axis=0)).astype(int)
    assert 0 <= u0 and u1 < cam.size_px[0] and 0 <= v0 and v1 < cam.size_px[1]
    box_on, box_off = on[v0:v1, u0:u1], off[v0:v1, u0:u1]
    # plain water has no marker in it; the mirror shows ink and paper: much more contrast
    assert box_on.std() > 3 * box_off.std()
    assert np.abs(box_on - box_off).mean() > 0.05
    # above the water line the images agree exactly (reflections change only water pixels)
    v_marker = int(cam.project_body((m.corners_ned_m - p) @ R)[:, 1].max()) + 2
    assert np.array_equal(on[:v_marker], off[:v_marker])


# ------------------------------------------------------------ (f) fault-scene features
def test_coarse_background_keeps_markers_exact():
    """background_scale 0.5 (the short fault scenes): wall and water on a coarser grid, the
    markers still where vispos.geometry projects them."""
    sc = scenario_from_dict(_tiny(scene={"background_scale": 0.5, "wall_east_m": [-8.0, 8.0]}))
    r = SceneRenderer(sc)
    p, R = _pose(5.0)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    img = r.render(0, p, R, 1000.0, 0)
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None and sorted(ids.ravel().tolist()) == [1, 2]
    errs = [np.abs(c.reshape(4, 2) - r.rig.left.project_body((r.rig.markers[int(i)].corners_ned_m - p) @ R))
            for c, i in zip(corners, ids.ravel(), strict=True)]
    assert np.median(np.concatenate(errs)) < 0.8  # contour corners, unrefined (~0.5 px inward)


def test_occluder_hides_what_is_behind_it_only_in_its_window():
    occ = {"center_ned_m": [-0.2, 0.4, -1.0], "width_m": 0.6, "height_m": 0.6, "albedo": 0.3,
           "t_s": 0.1, "until_s": 0.3}
    r = SceneRenderer(scenario_from_dict(_tiny(faults={"occluders": [occ]})))
    p, R = _pose(5.0)
    cam = r.rig.left
    c = cam.project_body((r.rig.markers[2].corners_ned_m - p) @ R)
    u0, v0 = np.floor(c.min(axis=0)).astype(int)
    u1, v1 = np.ceil(c.max(axis=0)).astype(int)
    during = r.radiance(0, p, R, 1000.2)[v0:v1, u0:u1]
    before = r.radiance(0, p, R, 1000.0)[v0:v1, u0:u1]
    assert np.allclose(during, 0.3)  # the panel's albedo everywhere over the marker
    assert before.std() > 0.2         # the marker's ink and paper


def test_extra_marker_is_rendered_where_the_scene_puts_it():
    r = SceneRenderer(scenario_from_dict(_tiny(faults={"extra_markers": [
        {"id": 7, "size_m": 0.3, "center_ned_m": [0.0, -1.5, -1.2]}]})))
    p, R = _pose(5.0)
    img = r.render(0, p, R, 1000.0, 0)
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50))
    corners, ids, _ = det.detectMarkers(img)
    found = {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel(), strict=True)}
    assert set(found) == {1, 2, 7}
    from vispos.geometry import marker_corners_local, ned_from_marker

    want = np.array([0.0, -1.5, -1.2]) + marker_corners_local(0.3) @ ned_from_marker(180.0).T
    assert np.abs(found[7] - r.rig.left.project_body((want - p) @ R)).max() < 1.5


def test_filter_sea_state_is_the_waves_rms():
    """RMS of a sum of sinusoids: sqrt(sum A^2 / 2); tilt takes the larger of roll and pitch."""
    from vispos.simulator.scenario import WavesConfig
    w = WavesConfig.model_validate({"heave_m": [{"amplitude": 0.03, "period_s": 3.9},
                                                {"amplitude": 0.04, "period_s": 7.0}],
                                    "roll_deg": [{"amplitude": 2.0, "period_s": 4.0}],
                                    "pitch_deg": [{"amplitude": 1.0, "period_s": 3.0}]})
    s = w.filter_sea_state()
    assert s["heave_sigma_m"] == pytest.approx(0.05 / np.sqrt(2.0))
    assert s["tilt_sigma_rad"] == pytest.approx(np.deg2rad(2.0) / np.sqrt(2.0))
    calm = WavesConfig().filter_sea_state()
    assert calm["heave_sigma_m"] == pytest.approx(1e-3) and calm["tilt_sigma_rad"] == pytest.approx(np.deg2rad(0.1))
