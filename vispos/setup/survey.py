"""Site survey: the marker map from stereo recordings of the quay.

Markers seen together from several positions are fitted by bundle adjustment: unknowns
are every frame's left-camera pose and every marker's centre (dock NED, m) and facing
(deg), markers being vertical like the config's map describes them; the residuals are
the detected corner pixels of both cameras against their projection through the
calibrated rig (OpenCV distortion model), with a soft-L1 loss against the odd bad corner.
The scale comes from the stereo baseline and the marker sizes.

The dock frame is fixed by one **origin marker** whose pose is taken as given (its
``center_ned_m``/``facing_deg`` from the config), and optionally re-aligned afterwards to
**surveyed points** (marker centres measured with a total station / RTK): a rotation
about the vertical and a translation, least squares.

:func:`check_map` compares a hand-measured map with what the cameras see: each marker is
compared after aligning the surveyed map to the hand map on all *other* markers
(leave-one-out), so one wrong marker cannot hide itself by dragging the alignment.

Frames: dock = NED, camera = OpenCV; x_cam = R_cam_from_dock x_dock + t.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np

from vispos.config import Config
from vispos.errors import VisposError
from vispos.geometry import marker_corners_local, ned_from_marker
from vispos.records import StereoFrame


class SurveyError(VisposError):
    """The recordings cannot give a map (origin never seen, a marker not connected, ...)."""


@dataclass(frozen=True, slots=True)
class SurveyedMarker:
    marker_id: int
    size_m: float
    center_ned_m: np.ndarray
    facing_deg: float
    views: int                 # images (left + right) the marker was seen in
    rms_px: float              # RMS corner residual of this marker after the fit
    sigma_m: float             # 1-sigma of the centre (largest axis) from the fit's covariance
    fixed: bool = False        # the origin marker (pose given)


@dataclass
class SurveyResult:
    markers: dict[int, SurveyedMarker]
    origin_id: int
    frames_used: int
    rms_px: float
    surveyed_residuals_m: dict[int, float] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class _Obs:
    frame: int          # index of the frame in its recording's list of useful frames
    cam: int            # 0 left, 1 right
    marker_id: int
    corners_px: np.ndarray


# ------------------------------------------------------------------ small maths

def _rodrigues_batch(rv: np.ndarray) -> np.ndarray:
    """N x 3 rotation vectors -> N x 3 x 3 matrices."""
    th = np.linalg.norm(rv, axis=1)
    k = rv / np.maximum(th, 1e-12)[:, None]
    K = np.zeros((len(rv), 3, 3))
    K[:, 0, 1], K[:, 0, 2] = -k[:, 2], k[:, 1]
    K[:, 1, 0], K[:, 1, 2] = k[:, 2], -k[:, 0]
    K[:, 2, 0], K[:, 2, 1] = -k[:, 1], k[:, 0]
    s, c = np.sin(th)[:, None, None], np.cos(th)[:, None, None]
    return np.eye(3)[None] + s * K + (1 - c) * (K @ K)


def project(p_cam: np.ndarray, K: np.ndarray, D: np.ndarray) -> np.ndarray:
    """N x 3 camera points -> N x 2 distorted pixels (OpenCV model, 4 to 8 coefficients)."""
    d = np.zeros(8)
    d[:len(D)] = D
    k1, k2, p1, p2, k3, k4, k5, k6 = d
    z = p_cam[:, 2]
    x, y = p_cam[:, 0] / z, p_cam[:, 1] / z
    r2 = x * x + y * y
    radial = (1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3) / (1 + k4 * r2 + k5 * r2 ** 2 + k6 * r2 ** 3)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([K[0, 0] * xd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=1)


def _facing_of(R_ned_from_marker: np.ndarray) -> float:
    z = R_ned_from_marker[:, 2]
    return float(np.degrees(np.arctan2(z[1], z[0])))


def _marker_corners_ned(center: np.ndarray, facing_deg: float, size_m: float) -> np.ndarray:
    return center + marker_corners_local(size_m) @ ned_from_marker(facing_deg).T


def align_yaw_translation(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray]:
    """Least-squares rotation about the down axis (rad) and translation taking src to dst (Nx3)."""
    src, dst = np.asarray(src, float), np.asarray(dst, float)
    cs, cd = src.mean(0), dst.mean(0)
    a, b = src[:, :2] - cs[:2], dst[:, :2] - cd[:2]
    yaw = float(np.arctan2(np.sum(a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]),
                           np.sum(a[:, 0] * b[:, 0] + a[:, 1] * b[:, 1]))) if len(src) > 1 else 0.0
    R = _rz(yaw)
    return yaw, cd - R @ cs


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# ------------------------------------------------------------------ observations

def collect(cfg: Config, sizes_m: dict[int, float], frames: Iterable[StereoFrame],
            progress: Callable[[int], None] | None = None) -> list[list[_Obs]]:
    """Detect the survey markers in every frame; one list of observations per frame
    that sees at least two of them (others cannot relate markers)."""
    from vispos.geometry import Rig
    from vispos.vision.detection import MarkerDetector

    rig = Rig.from_config(cfg)
    det = MarkerDetector(cfg.aruco.dictionary, sizes_m.keys(), cfg.aruco.corner_refinement,
                         cfg.aruco.min_marker_px, intrinsics={c.name: (c.K, c.D) for c in rig.cameras},
                         photometric_max_side_px=cfg.aruco.photometric_max_side_px,
                         image_gamma=cfg.aruco.image_gamma)
    out: list[list[_Obs]] = []
    for frame in frames:
        if progress is not None:
            progress(1)
        if frame.error is not None or frame.left is None:
            continue
        obs = [_Obs(len(out), 0, o.marker_id, o.corners_px.astype(float))
               for o in det.detect(frame.left, frame.t_left_s, "left")]
        skew_ok = cfg.stereo is not None and frame.t_right_s is not None and \
            abs(frame.t_right_s - frame.t_left_s) <= cfg.stereo.max_skew_s
        if frame.right is not None and rig.right is not None and skew_ok:
            obs += [_Obs(len(out), 1, o.marker_id, o.corners_px.astype(float))
                    for o in det.detect(frame.right, frame.t_right_s, "right")]
        if len({o.marker_id for o in obs}) >= 2:
            out.append(obs)
    return out


# ------------------------------------------------------------------ the fit

class _Rig:
    def __init__(self, cfg: Config):
        self.K = [cfg.cameras.left.K_np, cfg.cameras.right.K_np if cfg.cameras.right else None]
        self.D = [cfg.cameras.left.D_np, cfg.cameras.right.D_np if cfg.cameras.right else None]
        self.R_rl = np.asarray(cfg.stereo.R, float) if cfg.stereo else np.eye(3)
        self.T_rl = np.asarray(cfg.stereo.T_m, float) if cfg.stereo else np.zeros(3)

    def to_cam(self, cam: int, R_cd: np.ndarray, t_cd: np.ndarray):
        if cam == 0:
            return R_cd, t_cd
        return self.R_rl @ R_cd, self.R_rl @ t_cd + self.T_rl


def _pnp_in_left(rig: _Rig, obs: list[_Obs], mid: int, size_m: float):
    """Pose of marker mid in the left camera (R, t) from its observations in one frame."""
    obj = marker_corners_local(size_m)
    by_cam = {o.cam: o for o in obs if o.marker_id == mid}
    best = None
    for cam, o in by_cam.items():
        n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, o.corners_px.reshape(-1, 1, 2), rig.K[cam], rig.D[cam],
                                                 flags=cv2.SOLVEPNP_IPPE_SQUARE)
        for rv, tv in zip(rvecs[:n], tvecs[:n], strict=True):
            R_c, t_c = cv2.Rodrigues(rv)[0], tv.ravel()
            if cam == 1:  # back into the left camera
                R_c, t_c = rig.R_rl.T @ R_c, rig.R_rl.T @ (t_c - rig.T_rl)
            err = 0.0
            for c2, o2 in by_cam.items():
                Rk, tk = rig.to_cam(c2, R_c, t_c)
                err += float(np.sum((project(obj @ Rk.T + tk, rig.K[c2], rig.D[c2]) - o2.corners_px) ** 2))
            if best is None or err < best[0]:
                best = (err, R_c, t_c)
    return None if best is None else (best[1], best[2])


def fit_map(cfg: Config, frames_obs: list[list[_Obs]], sizes_m: dict[int, float], origin_id: int,
            origin_center_ned_m, origin_facing_deg: float) -> SurveyResult:
    """Bundle adjustment of the marker map with the origin marker's pose held fixed."""
    from scipy.optimize import least_squares
    from scipy.sparse import lil_matrix

    rig = _Rig(cfg)
    if not frames_obs:
        raise SurveyError("no frame shows two or more of the survey markers together")
    seen_ids = {o.marker_id for fo in frames_obs for o in fo}
    if origin_id not in seen_ids:
        raise SurveyError(f"origin marker {origin_id} is never seen together with another marker")
    # --- initial values: walk the co-visibility graph from the origin
    centers = {origin_id: np.asarray(origin_center_ned_m, float)}
    facings = {origin_id: float(origin_facing_deg)}
    frame_pose: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    pnp: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    for f, fo in enumerate(frames_obs):
        for mid in {o.marker_id for o in fo}:
            pose = _pnp_in_left(rig, fo, mid, sizes_m[mid])
            if pose is not None:
                pnp[(f, mid)] = pose
    progress = True
    while progress:
        progress = False
        for f, fo in enumerate(frames_obs):
            ids = {o.marker_id for o in fo if (f, o.marker_id) in pnp}
            if f not in frame_pose:
                known = [m for m in ids if m in centers]
                if not known:
                    continue
                m = known[0]
                R_cm, t_cm = pnp[(f, m)]
                R_cd = R_cm @ ned_from_marker(facings[m]).T
                frame_pose[f] = (R_cd, t_cm - R_cd @ centers[m])
                progress = True
            R_cd, t_cd = frame_pose[f]
            for m in ids:
                if m in centers:
                    continue
                R_cm, t_cm = pnp[(f, m)]
                centers[m] = R_cd.T @ (t_cm - t_cd)
                facings[m] = _facing_of(R_cd.T @ R_cm)
                progress = True
    lonely = sorted(seen_ids - set(centers))
    if lonely:
        raise SurveyError(f"markers {', '.join(map(str, lonely))} are never seen together with markers "
                          f"linked to the origin marker {origin_id}")
    used = sorted(frame_pose)
    fidx = {f: i for i, f in enumerate(used)}
    free = sorted(m for m in centers if m != origin_id)
    midx = {m: i for i, m in enumerate(free)}
    # (frame, observation): a frame's position in frames_obs, not _Obs.frame, which restarts
    # at 0 for every recording
    pairs = [(f, o) for f in used for o in frames_obs[f]]
    obs = [o for _, o in pairs]
    nF, nM = len(used), len(free)
    x0 = np.zeros(6 * nF + 4 * nM)
    for f in used:
        R_cd, t_cd = frame_pose[f]
        x0[6 * fidx[f]:6 * fidx[f] + 3] = cv2.Rodrigues(R_cd)[0].ravel()
        x0[6 * fidx[f] + 3:6 * fidx[f] + 6] = t_cd
    for m in free:
        x0[6 * nF + 4 * midx[m]:6 * nF + 4 * midx[m] + 3] = centers[m]
        x0[6 * nF + 4 * midx[m] + 3] = np.radians(facings[m])
    obs_f = np.array([fidx[f] for f, _ in pairs])
    obs_c = np.array([o.cam for o in obs])
    obs_px = np.stack([o.corners_px for o in obs])          # N x 4 x 2
    obs_m = [o.marker_id for o in obs]
    sizes = np.array([sizes_m[m] for m in obs_m])
    origin_corners = _marker_corners_ned(centers[origin_id], facings[origin_id], sizes_m[origin_id])

    def corners_of(x):
        out = np.empty((len(obs), 4, 3))
        cache = {}
        for i, m in enumerate(obs_m):
            if m not in cache:
                if m == origin_id:
                    cache[m] = origin_corners
                else:
                    k = 6 * nF + 4 * midx[m]
                    cache[m] = _marker_corners_ned(x[k:k + 3], np.degrees(x[k + 3]), sizes_m[m])
            out[i] = cache[m]
        return out

    def residuals(x):
        R = _rodrigues_batch(x[:6 * nF].reshape(nF, 6)[:, :3])
        t = x[:6 * nF].reshape(nF, 6)[:, 3:]
        X = corners_of(x)                                    # N x 4 x 3
        Xl = np.einsum("nij,nkj->nki", R[obs_f], X) + t[obs_f][:, None, :]
        res = np.empty((len(obs), 4, 2))
        for cam in (0, 1):
            sel = obs_c == cam
            if not sel.any():
                continue
            Xc = Xl[sel] if cam == 0 else Xl[sel] @ rig.R_rl.T + rig.T_rl
            res[sel] = project(Xc.reshape(-1, 3), rig.K[cam], rig.D[cam]).reshape(-1, 4, 2) - obs_px[sel]
        return res.ravel()

    sparsity = lil_matrix((8 * len(obs), len(x0)), dtype=int)  # which params move which residuals
    for i, (fr, o) in enumerate(pairs):
        rows = slice(8 * i, 8 * i + 8)
        f = fidx[fr]
        sparsity[rows, 6 * f:6 * f + 6] = 1
        if o.marker_id != origin_id:
            k = 6 * nF + 4 * midx[o.marker_id]
            sparsity[rows, k:k + 4] = 1
    # small problems: dense finite differences and exact trust-region steps are faster
    sparse = len(x0) > 300
    sol = least_squares(residuals, x0, jac_sparsity=sparsity if sparse else None, loss="soft_l1",
                        f_scale=1.0, x_scale="jac", method="trf", xtol=1e-9, ftol=1e-9, max_nfev=200)
    r = sol.fun.reshape(-1, 4, 2)
    dof = max(1, sol.fun.size - len(x0))
    s2 = float(np.sum(sol.fun ** 2) / dof)
    J = sol.jac.toarray() if hasattr(sol.jac, "toarray") else sol.jac
    try:
        cov = np.linalg.inv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        cov = np.full((len(x0), len(x0)), np.nan)
    result: dict[int, SurveyedMarker] = {}
    for m in sorted(centers):
        sel = np.array([om == m for om in obs_m])
        rms = float(np.sqrt(np.mean(r[sel] ** 2))) if sel.any() else float("nan")
        views = int(sel.sum())
        if m == origin_id:
            result[m] = SurveyedMarker(m, sizes_m[m], centers[m].copy(), facings[m], views, rms, 0.0, True)
            continue
        k = 6 * nF + 4 * midx[m]
        c = sol.x[k:k + 3]
        sig = float(np.sqrt(np.max(np.linalg.eigvalsh(cov[k:k + 3, k:k + 3]))))
        facing = float((np.degrees(sol.x[k + 3]) + 180.0) % 360.0 - 180.0)
        result[m] = SurveyedMarker(m, sizes_m[m], c.copy(), facing, views, rms, sig)
    del sizes
    return SurveyResult(result, origin_id, nF, float(np.sqrt(np.mean(r ** 2))))


def apply_surveyed_points(res: SurveyResult, points: dict[int, np.ndarray]) -> SurveyResult:
    """Re-align the map (rotation about down + translation) onto surveyed marker centres."""
    missing = sorted(set(points) - set(res.markers))
    if missing:
        raise SurveyError(f"surveyed points for markers {', '.join(map(str, missing))} that the "
                          "recordings never show")
    ids = sorted(points)
    src = np.array([res.markers[i].center_ned_m for i in ids])
    dst = np.array([points[i] for i in ids])
    yaw, t = align_yaw_translation(src, dst)
    R = _rz(yaw)
    new = {}
    for i, m in res.markers.items():
        c = R @ m.center_ned_m + t
        f = float((m.facing_deg + np.degrees(yaw) + 180.0) % 360.0 - 180.0)
        new[i] = SurveyedMarker(i, m.size_m, c, f, m.views, m.rms_px, m.sigma_m, m.fixed)
    resid = {i: float(np.linalg.norm(new[i].center_ned_m - points[i])) for i in ids}
    return SurveyResult(new, res.origin_id, res.frames_used, res.rms_px, resid)


@dataclass(frozen=True, slots=True)
class MapDisagreement:
    marker_id: int
    map_center_ned_m: np.ndarray
    seen_center_ned_m: np.ndarray   # surveyed, aligned on the other markers
    distance_m: float
    facing_diff_deg: float


def check_map(cfg: Config, res: SurveyResult, tolerance_m: float = 0.03) -> list[MapDisagreement]:
    """Each mapped marker's hand-measured centre vs the survey aligned on the other markers.

    The alignment (rotation about down + translation) uses the other markers that agree:
    the marker with the largest leave-one-out disagreement above ``tolerance_m`` is dropped
    from the alignment set and everything is compared again, until the rest agree.
    """
    hand = {m.id: (np.asarray(m.center_ned_m, float), m.facing_deg) for m in cfg.markers}
    ids = sorted(set(hand) & set(res.markers))
    if len(ids) < 2:
        raise SurveyError("need at least two mapped markers seen together to check the map")

    def compare(i: int, basis: list[int]) -> MapDisagreement:
        others = [j for j in basis if j != i]
        src = np.array([res.markers[j].center_ned_m for j in others])
        dst = np.array([hand[j][0] for j in others])
        if len(others) >= 2:
            yaw, t = align_yaw_translation(src, dst)
        else:  # one other marker: its facing gives the rotation
            j = others[0]
            yaw = np.radians(hand[j][1] - res.markers[j].facing_deg)
            t = dst[0] - _rz(yaw) @ src[0]
        seen = _rz(yaw) @ res.markers[i].center_ned_m + t
        dfacing = float((res.markers[i].facing_deg + np.degrees(yaw) - hand[i][1] + 180.0) % 360.0 - 180.0)
        return MapDisagreement(i, hand[i][0], seen, float(np.linalg.norm(seen - hand[i][0])), dfacing)

    basis = list(ids)
    while True:
        rows = [compare(i, basis) for i in ids]
        inliers = [r for r in rows if r.marker_id in basis]
        worst_row = max(inliers, key=lambda r: r.distance_m)
        if worst_row.distance_m <= tolerance_m or len(basis) <= 2:
            return rows
        basis.remove(worst_row.marker_id)
