"""Test helpers for the vessel-setup tools (calibrate, survey, check).

* :func:`render_board_pair`: a small independent ray-caster of a chessboard seen by a
  stereo rig of known intrinsics/extrinsics (2x2 supersampled, seeded noise). It does not
  use vispos.setup.calibrate: each pixel's ray comes from cv2.undistortPoints, is intersected
  with the board plane and coloured by the square it lands in.
* :func:`quay_recording`: one short simulated stereo recording (vispos.simulator) of a
  quay with four markers at known positions, written once per test session.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml

from vispos.config import builtin_config_path

_RAYS: dict = {}


def _pixel_rays(K: np.ndarray, D: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Undistorted ray (x, y, 1) through every pixel centre, h x w x 3 (cached per camera)."""
    key = (K.tobytes(), D.tobytes(), size)
    if key not in _RAYS:
        w, h = size
        gx, gy = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        pts = np.stack([gx.ravel(), gy.ravel()], 1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
        n = cv2.undistortPoints(pts, K, D, None, None, None, crit).reshape(h, w, 2)
        _RAYS[key] = np.concatenate([n, np.ones((h, w, 1))], axis=2)
    return _RAYS[key]


def _smooth_square_wave(u: np.ndarray, period: float, width: np.ndarray) -> np.ndarray:
    """+1/-1 square wave (+1 on [0, period)) averaged over a box of ``width``."""
    ph = np.mod(u, 2 * period)
    sq = np.where(ph < period, 1.0, -1.0)
    d = np.minimum(np.mod(u, period), period - np.mod(u, period))  # distance to nearest edge
    return sq * np.minimum(1.0, 2.0 * d / np.maximum(width, 1e-9))


def render_board(K, D, size, R_cam_board, t_cam_board_m, cols, rows, square_m,
                 rng: np.random.Generator) -> np.ndarray:
    """8-bit gray image of a chessboard (cols x rows inner corners, one white square margin).

    Board frame: origin at the first inner corner, x along the cols, y along the rows,
    z = 0 the board plane; x_cam = R_cam_board x_board + t. Anti-aliased by box-filtering
    the checker over each pixel's footprint on the board (separably in board axes).
    """
    w, h = size
    # only the board's bounding box is ray-cast (the rest is background)
    outline = np.array([[-2, -2, 0], [cols + 1, -2, 0], [cols + 1, rows + 1, 0], [-2, rows + 1, 0]],
                       float) * square_m
    px, _ = cv2.projectPoints(outline, cv2.Rodrigues(R_cam_board)[0], t_cam_board_m, K, D)
    px = px.reshape(-1, 2)
    x0, y0 = np.clip(np.floor(px.min(0)).astype(int) - 4, 0, [w, h])
    x1, y1 = np.clip(np.ceil(px.max(0)).astype(int) + 4, 0, [w, h])
    rays = _pixel_rays(np.asarray(K, float), np.asarray(D, float), tuple(size))[y0:y1, x0:x1]
    n = R_cam_board[:, 2]
    # ray s*d hits the plane n.(x - t) = 0 at s = n.t / n.d
    s = (n @ t_cam_board_m) / (rays @ n)
    hit = rays * s[..., None] - t_cam_board_m
    uv = hit @ R_cam_board[:, :2]            # board coordinates (m)
    du = np.hypot(*np.gradient(uv[..., 0]))  # pixel footprint along board x, y (m)
    dv = np.hypot(*np.gradient(uv[..., 1]))
    u, v = uv[..., 0], uv[..., 1]
    checker = _smooth_square_wave(u, square_m, du) * _smooth_square_wave(v, square_m, dv)
    on_board = (u >= -square_m) & (u < cols * square_m) & (v >= -square_m) & (v < rows * square_m)
    margin = (u >= -2 * square_m) & (u < (cols + 1) * square_m) & \
        (v >= -2 * square_m) & (v < (rows + 1) * square_m)
    crop = np.full(u.shape, 90.0)
    crop[margin] = 235.0
    # square (i, j) with i + j even is black: checker = +1 there
    crop = np.where(on_board, 130.0 - 105.0 * checker, crop)
    crop[s <= 0] = 90.0
    val = np.full((h, w), 90.0)
    val[y0:y1, x0:x1] = crop
    img = val + rng.normal(0.0, 1.5, val.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


def _rot(rx, ry, rz):
    R, _ = cv2.Rodrigues(np.array([rx, ry, rz], float))
    return R


def calibration_poses(cfg, cols, rows, square_m, n: int, seed: int):
    """n board poses (R, t in the left camera frame) with every corner in both images."""
    rng = np.random.default_rng(seed)
    Kl, Dl = cfg.cameras.left.K_np, cfg.cameras.left.D_np
    Kr, Dr = cfg.cameras.right.K_np, cfg.cameras.right.D_np
    R_rl = np.asarray(cfg.stereo.R, float)
    T_rl = np.asarray(cfg.stereo.T_m, float)
    w, h = cfg.cameras.left.size_px
    grid = np.zeros(((cols + 2) * (rows + 2), 3))
    grid[:, :2] = (np.mgrid[-1:cols + 1, -1:rows + 1].T.reshape(-1, 2)) * square_m
    base = -T_rl[0] / 2  # between the cameras
    out = []
    while len(out) < n:
        z = rng.uniform(1.4, 3.0)
        centre = np.array([base + rng.uniform(-1.3, 1.3) * z / 3, rng.uniform(-1.0, 1.0) * z / 3, z])
        R = _rot(np.pi + rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3))
        mid = np.array([(cols - 1) * square_m / 2, (rows - 1) * square_m / 2, 0.0])
        t = centre - R @ mid
        ok = True
        for K, D, Rc, Tc in ((Kl, Dl, np.eye(3), np.zeros(3)), (Kr, Dr, R_rl, T_rl)):
            pc = grid @ (Rc @ R).T + (Rc @ t + Tc)
            if pc[:, 2].min() < 0.5 or abs((Rc @ R)[2, 2]) < 0.5:
                ok = False
                break
            px, _ = cv2.projectPoints(pc, np.zeros(3), np.zeros(3), K, D)
            px = px.reshape(-1, 2)
            if px.min() < 10 or px[:, 0].max() > w - 10 or px[:, 1].max() > h - 10:
                ok = False
                break
        if ok:
            out.append((R, t))
    return out


def write_calibration_set(cfg, out_dir: Path, cols=9, rows=6, square_m=0.1, n=10, seed=1) -> None:
    """left/ and right/ folders of rendered board pairs through cfg's true rig."""
    rng = np.random.default_rng(seed + 1000)
    R_rl = np.asarray(cfg.stereo.R, float)
    T_rl = np.asarray(cfg.stereo.T_m, float)
    (out_dir / "left").mkdir(parents=True, exist_ok=True)
    (out_dir / "right").mkdir(parents=True, exist_ok=True)
    for k, (R, t) in enumerate(calibration_poses(cfg, cols, rows, square_m, n, seed)):
        for side, c, Rc, Tc in (("left", cfg.cameras.left, np.eye(3), np.zeros(3)),
                                ("right", cfg.cameras.right, R_rl, T_rl)):
            img = render_board(c.K_np, c.D_np, tuple(c.size_px), Rc @ R, Rc @ t + Tc,
                               cols, rows, square_m, rng)
            cv2.imwrite(str(out_dir / side / f"{side}{k:02d}.png"), img)


# ---------------------------------------------------------------- simulated quay recording

QUAY_MARKERS = [  # id, centre NED (m), facing (deg): a wall at north = 0, two of them set back
    (1, [0.0, -0.9, -1.0], 180.0),
    (2, [0.0, 0.0, -1.4], 180.0),
    (3, [0.0, 0.8, -0.9], 180.0),
    (4, [0.05, 1.5, -1.3], 180.0),
]
_CACHE: dict = {}


def quay_config_dict() -> dict:
    base = yaml.safe_load(builtin_config_path("thesis").read_text())
    base["markers"] = [{"id": i, "size_m": 0.2628, "center_ned_m": list(c), "facing_deg": f}
                       for i, c, f in QUAY_MARKERS]
    base["outputs"]["mavlink"]["enabled"] = False
    return base


def quay_recording(tmp_path_factory) -> Path:
    """A 4-frame stereo recording moving across the quay with all four markers in view."""
    if "quay" not in _CACHE:
        from vispos.simulator import scenario_from_dict, write_recording

        root = tmp_path_factory.mktemp("quay")
        (root / "quay.yaml").write_text(yaml.safe_dump(quay_config_dict(), sort_keys=False))
        scen = scenario_from_dict({
            "config": str(root / "quay.yaml"), "seed": 11, "fps": 2.0, "duration_s": 2.0,
            "trajectory": {"waypoints": [
                {"t_s": 0.0, "north_m": -4.6, "east_m": -0.4, "yaw_deg": 4.0},
                {"t_s": 2.0, "north_m": -3.6, "east_m": 0.9, "yaw_deg": -4.0}]},
            "waves": {"roll_deg": [{"amplitude": 1.0, "period_s": 4.0}],
                      "heave_m": [{"amplitude": 0.02, "period_s": 3.0}]},
        }, base_dir=root)
        write_recording(scen, root / "rec", workers=1)
        _CACHE["quay"] = root / "rec"
    return _CACHE["quay"]
