"""Fast ray-cast renderer of one camera image of the quay scene.

Scene (dock NED): a vertical concrete wall in the plane north = 0 facing
south, from the water line (down = 0) up to ``scene.wall_height_m``; sky
above and beyond it; water (down = 0) below, dark and textured, mirroring the
wall and the markers. Markers are printed sheets (black square plus a white
quiet zone) lying in their mapped planes.

How (see ``docs`` of the simulator for the why):

* Once per camera the undistorted normalised ray of every pixel centre is
  computed (``cv2.undistortPoints`` iterated to convergence), so images are
  rendered *through* the lens distortion and agree with
  ``CameraGeometry.project_body`` to ~1e-6 px.
* Per frame the rays are rotated to NED and intersected with the wall plane;
  wall radiance is a ``cv2.remap`` of a pre-generated concrete texture (a
  mip level chosen from the range), water pixels reuse the same wall hit
  mirrored in down (the mirror image), perturbed by ripple, in a coarser
  texture with the markers painted in.
* Markers are rendered exactly: inside each sheet's projected bounding box
  every pixel is supersampled with n x n sub-pixel rays in an N-rooks pattern
  (each of the n^2 rays in its own sub-row and sub-column, so edges in any
  direction get n^2 coverage levels) and area-averaged. Sub-pixel rays come
  from the per-pixel rays and their local Jacobian (the distortion is smooth:
  the linearisation error is < 1e-4 px). Pixel (u, v) covers
  [u - 0.5, u + 0.5] x [v - 0.5, v + 0.5] (OpenCV's pixel-centre convention).
* Photometry is linear (no gamma, which would shift edges): gain over time,
  vignetting, Gaussian optical blur, Gaussian sensor noise from
  ``np.random.default_rng([seed, frame_index, camera_index])``.
* Faults (``faults`` in the scenario): extra printed markers (phantoms,
  decoys) are sheets like the mapped ones; occluders are uniform panels in
  front of the wall, drawn last with the same supersampling; motion blur
  averages the radiance over the exposure; glare is added before the noise.
* ``scene.background_scale`` < 1 renders wall, sky and water on a coarser
  pixel grid (upsampled bilinearly); markers and occluders stay exact.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vispos.config import Config
from vispos.errors import ScenarioError
from vispos.geometry import CameraGeometry, MarkerGeometry, Rig, ned_from_marker, project_cam
from vispos.simulator.scenario import Scenario

_REFL_LEVEL = 2  # reflections sample the texture at 4x the finest texel (ripple blurs them anyway)
_REFL_BELOW_M = 0.3  # the mirror texture extends this far below the wall foot (ripple reaches there)


_GRID_CACHE: dict[tuple, np.ndarray] = {}
_GRID_CACHE_SIZE = 4  # cameras (~20 MB each at 1280x1024); scenes on one rig share them


def undistorted_grid(K: np.ndarray, D: np.ndarray, size_px: tuple[int, int]) -> np.ndarray:
    """H x W x 2 undistorted normalised coordinates (float64) of every pixel centre
    (read-only; cached per camera model, the slowest part of a renderer's set-up)."""
    key = (np.asarray(K, float).tobytes(), np.asarray(D, float).tobytes(), tuple(size_px))
    grid = _GRID_CACHE.get(key)
    if grid is None:
        grid = _undistorted_grid(K, D, size_px)
        grid.setflags(write=False)
        if len(_GRID_CACHE) >= _GRID_CACHE_SIZE:
            _GRID_CACHE.pop(next(iter(_GRID_CACHE)))
        _GRID_CACHE[key] = grid
    return grid


def _undistorted_grid(K: np.ndarray, D: np.ndarray, size_px: tuple[int, int]) -> np.ndarray:
    w, h = size_px
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u, v], axis=-1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
    if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4.x
        x = cv2.undistortPointsIter(pts, K, D, None, None, crit)
    else:  # OpenCV 5: undistortPoints takes the criteria itself
        x = cv2.undistortPoints(pts, K, D, None, None, None, crit)
    return x.reshape(h, w, 2)


def nrooks_offsets(n: int) -> np.ndarray:
    """n^2 x 2 sub-pixel offsets in (-0.5, 0.5): every sample in its own of n^2 columns
    and rows, one per n x n cell (unbiased: the offsets average to zero)."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    ox = (i * n + j + 0.5) / (n * n) - 0.5
    oy = (j * n + i + 0.5) / (n * n) - 0.5
    return np.column_stack([ox.ravel(), oy.ravel()])


def _value_noise(rng: np.random.Generator, shape: tuple[int, int], cell_px: float,
                 interp=cv2.INTER_CUBIC) -> np.ndarray:
    """Smooth zero-mean, unit-ish noise with features of about ``cell_px`` texels."""
    h, w = shape
    gh = max(2, int(np.ceil(h / cell_px)) + 2)
    gw = max(2, int(np.ceil(w / cell_px)) + 2)
    g = rng.standard_normal((gh, gw)).astype(np.float32)
    big = cv2.resize(g, (int(gw * cell_px), int(gh * cell_px)), interpolation=interp)
    return big[:h, :w]


def _periodic_noise(rng: np.random.Generator, n: int, wavelength_px: float, channels: int) -> np.ndarray:
    """n x n x channels tileable band-limited noise, unit std per channel (for BORDER_WRAP)."""
    f = np.fft.fftfreq(n)
    fr = np.hypot(*np.meshgrid(f, f, indexing="ij"))
    f0 = 1.0 / wavelength_px
    amp = np.exp(-0.5 * (np.log(np.maximum(fr, 1e-9) / f0) / 0.5) ** 2)
    amp[0, 0] = 0.0
    out = np.empty((n, n, channels), np.float32)
    for c in range(channels):
        spec = np.fft.fft2(rng.standard_normal((n, n))) * amp
        x = np.real(np.fft.ifft2(spec))
        out[..., c] = (x / (x.std() + 1e-12)).astype(np.float32)
    return out


@dataclass(frozen=True)
class _Sheet:
    """A marker sheet: its geometry and bit pattern (albedo per cell)."""

    marker: MarkerGeometry
    cells: np.ndarray  # (bits+2) x (bits+2) albedo, row 0 at the marker's top
    cell_m: float
    half_sheet_m: float

    @property
    def half_extent_m(self) -> tuple[float, float]:
        return self.half_sheet_m, self.half_sheet_m

    def albedo(self, xl: np.ndarray, yl: np.ndarray, paper: float) -> tuple[np.ndarray, np.ndarray]:
        """(on_sheet mask, albedo) at marker-frame points (x right, y up, metres)."""
        hs = self.half_sheet_m
        on = (np.abs(xl) <= hs) & (np.abs(yl) <= hs)
        half = 0.5 * self.marker.size_m
        col = np.floor((xl + half) / self.cell_m).astype(np.int32)
        row = np.floor((half - yl) / self.cell_m).astype(np.int32)
        nc = self.cells.shape[0]
        inside = on & (col >= 0) & (col < nc) & (row >= 0) & (row < nc)
        alb = np.full(xl.shape, paper, np.float64)
        alb[inside] = self.cells[row[inside], col[inside]]
        return on, alb


@dataclass(frozen=True)
class _Panel:
    """An occluder: a uniform rectangle (the marker-frame conventions of _Sheet) that is
    there only during its window (scenario seconds)."""

    marker: MarkerGeometry  # centre and orientation (size unused)
    half_w_m: float
    half_h_m: float
    value: float
    t_s: float
    until_s: float

    @property
    def half_extent_m(self) -> tuple[float, float]:
        return self.half_w_m, self.half_h_m

    def albedo(self, xl: np.ndarray, yl: np.ndarray, paper: float) -> tuple[np.ndarray, np.ndarray]:
        on = (np.abs(xl) <= self.half_w_m) & (np.abs(yl) <= self.half_h_m)
        return on, np.full(xl.shape, self.value)


@dataclass
class _CameraData:
    geom: CameraGeometry
    xn: np.ndarray  # H x W float32 normalised undistorted x
    yn: np.ndarray
    grid64: np.ndarray  # H x W x 2 float64
    vignette: np.ndarray  # H x W float32
    gain: float
    xn_bg: np.ndarray | None = None  # coarse grid for the background (background_scale < 1)
    yn_bg: np.ndarray | None = None
    bg_scale: float = 1.0  # coarse pixels per image pixel (x)


class SceneRenderer:
    """Renders camera images of one scenario's scene; build once, call per frame.

    Deterministic: the same (pose, time, frame_index, camera_index) always gives
    the same image, in any process.
    """

    def __init__(self, scenario: Scenario, cfg: Config | None = None):
        self.scenario = scenario
        self.cfg = cfg if cfg is not None else scenario.load_rig_config()
        self.rig = Rig.from_config(self.cfg)
        self.sc = scenario.scene
        self.ph = scenario.photometric
        self.rf = scenario.reflections
        self._offsets = nrooks_offsets(self.sc.marker_supersample)
        self._build_sheets()
        self._build_textures()
        self.cameras = [self._camera_data(i, g) for i, g in enumerate(self.rig.cameras)]

    # ---------------------------------------------------------------- set-up
    def _build_sheets(self) -> None:
        name = self.cfg.aruco.dictionary
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
        nb = dictionary.markerSize
        n_ids = int(dictionary.bytesList.shape[0])
        self._sheets: list[_Sheet] = []
        placed = [self.rig.markers[mid] for mid in sorted(self.rig.markers)]
        src = self.scenario.source
        for k, x in enumerate(self.scenario.faults.extra_markers):
            where = f"faults.extra_markers.{k}"
            if x.id >= n_ids:
                raise ScenarioError(f"invalid scenario {src}: {where}.id: {x.id} is not in {name} "
                                    f"(ids 0..{n_ids - 1})")
            size = x.size_m
            if size is None:
                if x.id not in self.rig.markers:
                    raise ScenarioError(f"invalid scenario {src}: {where}.size_m: required for id "
                                        f"{x.id}, which the map does not have")
                size = self.rig.markers[x.id].size_m
            placed.append(MarkerGeometry(x.id, size * x.size_scale, np.asarray(x.center_ned_m, float),
                                         ned_from_marker(x.facing_deg)))
        for m in placed:
            img = cv2.aruco.generateImageMarker(dictionary, m.marker_id, nb + 2, borderBits=1)
            cells = np.where(img > 127, self.ph.paper_albedo, self.ph.ink_albedo).astype(np.float64)
            cell_m = m.size_m / (nb + 2)
            self._sheets.append(_Sheet(m, cells, cell_m, 0.5 * m.size_m + self.sc.quiet_zone_cells * cell_m))
        self._panels = [
            _Panel(MarkerGeometry(-1, 0.0, np.asarray(o.center_ned_m, float), ned_from_marker(180.0)),
                   0.5 * o.width_m, 0.5 * o.height_m, o.albedo, o.t_s, o.until_s)
            for o in self.scenario.faults.occluders]

    def _build_textures(self) -> None:
        rng = np.random.default_rng([self.scenario.seed, 3])
        tx = self.sc.texel_m
        e0, e1 = self.sc.wall_east_m
        H = int(np.ceil(self.sc.wall_height_m / tx))
        W = int(np.ceil((e1 - e0) / tx))
        self._e0 = e0
        self._dtop = -H * tx
        a = np.zeros((H, W), np.float32)
        # concrete: multi-scale value noise, elongated run-off stains, formwork seams,
        # a darker wet band above the water line, fine grain
        for cell_m, amp in ((0.015, 0.035), (0.06, 0.05), (0.25, 0.06), (1.0, 0.07)):
            a += amp * _value_noise(rng, (H, W), cell_m / tx)
        streak = _value_noise(rng, (H, int(np.ceil(W / 25.0)) + 1), 0.8 / tx / 1.0)
        streak = cv2.resize(streak, (W, H), interpolation=cv2.INTER_LINEAR)
        a += 0.05 * streak
        a += 0.02 * rng.standard_normal((H, W)).astype(np.float32)
        seam_w = max(1, int(round(0.012 / tx)))
        for e in np.arange(np.ceil(e0 / 2.4) * 2.4, e1, 2.4):
            c = int((e - e0) / tx)
            a[:, max(0, c - seam_w // 2): c + seam_w // 2 + 1] -= 0.08
        for d in np.arange(-1.2, self._dtop, -1.2):
            r = int((d - self._dtop) / tx)
            if 0 <= r < H:
                a[max(0, r - seam_w // 2): r + seam_w // 2 + 1, :] -= 0.06
        depth = (np.arange(H, dtype=np.float32) + 0.5) * tx + self._dtop  # down of each row
        wet = np.clip((depth + 0.45) / 0.45, 0.0, 1.0)  # 0 above 0.45 m, 1 at the water line
        albedo = self.ph.wall_albedo * (1.0 + a) * (1.0 - 0.45 * wet[:, None])
        albedo = np.clip(albedo, 0.02, 1.0).astype(np.float32)
        # continue the wall a little below the water line so the wall foot is not blended with
        # the (sky) border; water pixels overwrite it anyway
        albedo = np.vstack([albedo, np.repeat(albedo[-1:], 2**6, axis=0)])
        levels = [albedo]
        while len(levels) < 6 and min(levels[-1].shape) >= 16:
            lv = levels[-1]
            levels.append(cv2.resize(lv, (lv.shape[1] // 2, lv.shape[0] // 2), interpolation=cv2.INTER_AREA))
        self._levels = levels
        # the mirror texture: a coarse level with the (wall-plane) markers painted in,
        # extended below the wall foot by repeating its last row
        k = min(_REFL_LEVEL, len(levels) - 1)
        refl = levels[k].copy()
        txr = tx * 2**k
        self._refl_texel = txr
        extra = int(np.ceil(_REFL_BELOW_M / txr))
        refl = np.vstack([refl, np.repeat(refl[-1:], extra, axis=0)])
        self._paint_sheets(refl, txr)
        self._refl = refl

    def _paint_sheets(self, tex: np.ndarray, texel: float) -> None:
        """Area-averaged sheets in a wall texture (markers in the plane north = 0 only)."""
        n = 4
        offs = nrooks_offsets(n)
        for s in self._sheets:
            m = s.marker
            if abs(m.center_ned_m[0]) > 1e-3 or abs(m.R_ned_from_marker[0, 2] + 1.0) > 1e-6:
                continue  # not flat on the wall: no mirror image of it
            hs = s.half_sheet_m
            # texel (j, i) centre: east = e0 + (i + 0.5 * 2^k ... ) -> use the level's own centres
            c_lo = int(np.floor((m.center_ned_m[1] - hs - self._e0) / texel)) - 1
            c_hi = int(np.ceil((m.center_ned_m[1] + hs - self._e0) / texel)) + 1
            r_lo = int(np.floor((m.center_ned_m[2] - hs - self._dtop) / texel)) - 1
            r_hi = int(np.ceil((m.center_ned_m[2] + hs - self._dtop) / texel)) + 1
            c_lo, r_lo = max(c_lo, 0), max(r_lo, 0)
            c_hi, r_hi = min(c_hi, tex.shape[1] - 1), min(r_hi, tex.shape[0] - 1)
            if c_hi < c_lo or r_hi < r_lo:
                continue
            cc, rr = np.meshgrid(np.arange(c_lo, c_hi + 1), np.arange(r_lo, r_hi + 1))
            acc = np.zeros(cc.shape)
            cnt = np.zeros(cc.shape)
            for ox, oy in offs:
                east = self._e0 + (cc + 0.5 + ox) * texel
                down = self._dtop + (rr + 0.5 + oy) * texel
                p = np.stack([np.zeros_like(east), east, down], axis=-1) - m.center_ned_m
                xl = p @ m.R_ned_from_marker[:, 0]
                yl = p @ m.R_ned_from_marker[:, 1]
                on, alb = s.albedo(xl, yl, self.ph.paper_albedo)
                acc += np.where(on, alb, 0.0)
                cnt += on
            base = tex[r_lo:r_hi + 1, c_lo:c_hi + 1].astype(np.float64)
            tex[r_lo:r_hi + 1, c_lo:c_hi + 1] = ((acc + (len(offs) - cnt) * base) / len(offs)).astype(np.float32)

    def _camera_data(self, index: int, g: CameraGeometry) -> _CameraData:
        grid = undistorted_grid(g.K, g.D, g.size_px)
        w, h = g.size_px
        u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
        cx, cy = g.K[0, 2], g.K[1, 2]
        r2 = (u - cx) ** 2 + (v - cy) ** 2
        r2c = max((cx) ** 2, (w - 1 - cx) ** 2) + max(cy ** 2, (h - 1 - cy) ** 2)
        vig = (1.0 - self.ph.vignetting * r2 / r2c).astype(np.float32)
        gain = 1.0 if index == 0 else self.ph.right_gain
        cam = _CameraData(g, np.ascontiguousarray(grid[..., 0], np.float32),
                          np.ascontiguousarray(grid[..., 1], np.float32), grid, vig, gain)
        sc = self.sc.background_scale
        if sc < 1.0:
            wl, hl = max(2, int(round(w * sc))), max(2, int(round(h * sc)))
            # centres of the coarse pixels in image pixels (cv2.resize's half-pixel convention)
            uu = (np.arange(wl, dtype=np.float32) + 0.5) * np.float32(w / wl) - 0.5
            vv = (np.arange(hl, dtype=np.float32) + 0.5) * np.float32(h / hl) - 0.5
            mu, mv = np.meshgrid(uu, vv)
            cam.xn_bg = cv2.remap(cam.xn, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            cam.yn_bg = cv2.remap(cam.yn, mu, mv, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            cam.bg_scale = wl / w
        return cam

    # ------------------------------------------------------------- rendering
    def global_gain(self, t_s: float) -> float:
        rng = np.random.default_rng([self.scenario.seed, 2])
        g = 1.0
        for c in self.ph.gain_variation:
            g += c.amplitude * np.sin(2 * np.pi * (t_s - self.scenario.t0_s) / c.period_s
                                      + rng.uniform(0, 2 * np.pi))
        return g

    def radiance(self, camera_index: int, p_ned_m: np.ndarray, R_ned_from_body: np.ndarray,
                 t_s: float) -> np.ndarray:
        """Noise-free scene radiance (albedo units, H x W float32) seen by one camera."""
        L = self.background(camera_index, p_ned_m, R_ned_from_body, t_s)
        self.foreground(L, camera_index, p_ned_m, R_ned_from_body, t_s)
        return L

    def _camera_pose(self, cam: _CameraData, p_ned_m, R_ned_from_body) -> tuple[np.ndarray, np.ndarray]:
        g = cam.geom
        R = R_ned_from_body @ g.R_body_from_cam  # ned_from_cam
        c = np.asarray(p_ned_m, float) + R_ned_from_body @ g.t_body_cam_m
        return R, c

    def foreground(self, L: np.ndarray, camera_index: int, p_ned_m: np.ndarray,
                   R_ned_from_body: np.ndarray, t_s: float) -> None:
        """Draw the marker sheets and the occluders (exact, supersampled) into ``L``."""
        cam = self.cameras[camera_index]
        R, c = self._camera_pose(cam, p_ned_m, R_ned_from_body)
        for s in self._sheets:
            self._render_sheet(L, cam, s, R, c)
        t_rel = t_s - self.scenario.t0_s
        for pnl in self._panels:
            if pnl.t_s <= t_rel < pnl.until_s:
                self._render_sheet(L, cam, pnl, R, c)

    def background(self, camera_index: int, p_ned_m: np.ndarray, R_ned_from_body: np.ndarray,
                   t_s: float) -> np.ndarray:
        """Wall, sky and water (with the mirror images) seen by one camera, full size."""
        cam = self.cameras[camera_index]
        g = cam.geom
        R, c = self._camera_pose(cam, p_ned_m, R_ned_from_body)
        if c[0] >= 0.0:
            raise ValueError(f"camera at north {c[0]:.3f} m >= 0: must be in front of (south of) the wall")
        if c[2] >= 0.0:
            raise ValueError(f"camera at down {c[2]:.3f} m >= 0: must be above the water")
        x, y = (cam.xn, cam.yn) if cam.xn_bg is None else (cam.xn_bg, cam.yn_bg)
        R32 = R.astype(np.float32)
        dn = R32[0, 0] * x + R32[0, 1] * y + R32[0, 2]
        de = R32[1, 0] * x + R32[1, 1] * y + R32[1, 2]
        dd = R32[2, 0] * x + R32[2, 1] * y + R32[2, 2]
        # wall plane north = 0 (rays not towards it get a huge t and fall off the texture: sky)
        tw = np.float32(-c[0]) / np.maximum(dn, np.float32(1e-6))
        ew = np.float32(c[1]) + tw * de
        dw = np.float32(c[2]) + tw * dd  # down where the ray meets the wall plane; > 0: water first

        h0, w0 = x.shape
        # mip level from the footprint of a pixel on the wall at the image centre
        centre = (h0 // 2, w0 // 2)
        rng_centre = float(tw[centre]) * float(np.sqrt(dn[centre] ** 2 + de[centre] ** 2 + dd[centre] ** 2))
        foot = rng_centre / (g.K[0, 0] * cam.bg_scale)
        lvl = int(np.clip(np.floor(np.log2(max(foot, 1e-9) / self.sc.texel_m)), 0, len(self._levels) - 1))
        tex = self._levels[lvl]
        inv = np.float32(1.0 / (self.sc.texel_m * 2**lvl))
        mx = (ew - np.float32(self._e0)) * inv - np.float32(0.5)
        my = (dw - np.float32(self._dtop)) * inv - np.float32(0.5)
        lim = np.float32(3.0e4)
        np.clip(mx, -2, lim, out=mx)
        np.clip(my, -2, lim, out=my)
        L = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=float(self.ph.sky_albedo))

        water = dw > 0
        rows = np.flatnonzero(water.any(axis=1))
        if rows.size:
            r0, r1 = rows[0], rows[-1] + 1
            self._water(L[r0:r1], water[r0:r1], dn[r0:r1], de[r0:r1], dd[r0:r1], tw[r0:r1],
                        ew[r0:r1], dw[r0:r1], c, t_s)
        if cam.xn_bg is not None:
            w, h = g.size_px
            L = cv2.resize(L, (w, h), interpolation=cv2.INTER_LINEAR)
        return L

    def _water(self, L, water, dn, de, dd, tw, ew, dw, c, t_s) -> None:
        ph, rf = self.ph, self.rf
        tww = np.float32(-c[2]) / np.maximum(dd, np.float32(1e-6))  # ray parameter at the water
        nw = np.float32(c[0]) + tww * dn
        eww = np.float32(c[1]) + tww * de
        norm = np.sqrt(dn * dn + de * de + dd * dd)
        dist_w = tww * norm  # camera to water point (m)
        noise = self._ripple_noise()
        scale = np.float32(noise.shape[0] / (8.0 * rf.ripple_scale_m))  # the tile spans 8 wavelengths
        drift = np.float32(rf.ripple_speed_mps * (t_s - self.scenario.t0_s))
        nmx = (eww + drift) * scale
        nmy = (nw + np.float32(0.7) * drift) * scale
        lim = np.float32(1.0e6)
        np.clip(nmx, -lim, lim, out=nmx)
        np.clip(nmy, -lim, lim, out=nmy)
        smp = cv2.remap(noise, nmx, nmy, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
        contrast = np.float32(0.35) / (np.float32(1.0) + dist_w / np.float32(15.0))
        base = np.float32(ph.water_albedo) * (np.float32(1.0) + contrast * smp[..., 2])
        if rf.enabled and rf.reflectance > 0:
            dist_r = (tw - tww) * norm  # water point to the mirrored wall point (m)
            k = np.float32(2.0 * rf.ripple_rad) * dist_r
            inv = np.float32(1.0 / self._refl_texel)
            mx = (ew + k * smp[..., 0] - np.float32(self._e0)) * inv - np.float32(0.5)
            my = (-dw + k * smp[..., 1] - np.float32(self._dtop)) * inv - np.float32(0.5)
            np.clip(mx, -2, 3.0e4, out=mx)
            np.clip(my, -2, 3.0e4, out=my)
            mirror = cv2.remap(self._refl, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=float(ph.sky_albedo))
            Rw = np.float32(rf.reflectance)
            val = (np.float32(1.0) - Rw) * base + Rw * mirror
        else:
            val = base
        np.copyto(L, val, where=water)

    def _ripple_noise(self) -> np.ndarray:
        if not hasattr(self, "_noise_tex"):
            rng = np.random.default_rng([self.scenario.seed, 4])
            self._noise_tex = _periodic_noise(rng, 256, 32.0, 3)
        return self._noise_tex

    def sheet_bbox(self, cam: CameraGeometry, s: _Sheet, R_ned_from_cam: np.ndarray,
                   c_ned: np.ndarray, margin_px: int = 3) -> tuple[int, int, int, int] | None:
        """Pixel box (u0, v0, u1, v1), inclusive, holding the whole projected sheet, or None."""
        m = s.marker
        hx, hy = s.half_extent_m
        tx = np.linspace(-hx, hx, 9)
        ty = np.linspace(-hy, hy, 9)
        edge = np.concatenate([np.column_stack([tx, np.full(9, hy)]), np.column_stack([tx, np.full(9, -hy)]),
                               np.column_stack([np.full(9, hx), ty]), np.column_stack([np.full(9, -hx), ty])])
        p_ned = m.center_ned_m + edge[:, :1] * m.R_ned_from_marker[:, 0] + edge[:, 1:] * m.R_ned_from_marker[:, 1]
        p_cam = (p_ned - c_ned) @ R_ned_from_cam
        if np.any(p_cam[:, 2] < 0.05):
            return None
        # outward normal must face the camera
        if np.dot(m.R_ned_from_marker[:, 2], c_ned - m.center_ned_m) <= 0:
            return None
        px = project_cam(p_cam, cam.K, cam.D)
        w, h = cam.size_px
        u0 = int(np.floor(px[:, 0].min())) - margin_px
        v0 = int(np.floor(px[:, 1].min())) - margin_px
        u1 = int(np.ceil(px[:, 0].max())) + margin_px
        v1 = int(np.ceil(px[:, 1].max())) + margin_px
        u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, w - 1), min(v1, h - 1)
        if u1 < u0 or v1 < v0:
            return None
        return u0, v0, u1, v1

    def _render_sheet(self, L: np.ndarray, cam: _CameraData, s: _Sheet, R: np.ndarray,
                      c: np.ndarray) -> None:
        box = self.sheet_bbox(cam.geom, s, R, c)
        if box is None:
            return
        u0, v0, u1, v1 = box
        h, w = cam.grid64.shape[:2]
        # one-pixel pad for the Jacobian (central differences)
        pu0, pv0, pu1, pv1 = max(u0 - 1, 0), max(v0 - 1, 0), min(u1 + 1, w - 1), min(v1 + 1, h - 1)
        gpad = cam.grid64[pv0:pv1 + 1, pu0:pu1 + 1]
        dgu = np.gradient(gpad, axis=1)
        dgv = np.gradient(gpad, axis=0)
        sl = (slice(v0 - pv0, v1 - pv0 + 1), slice(u0 - pu0, u1 - pu0 + 1))
        g0, Ju, Jv = gpad[sl], dgu[sl], dgv[sl]
        m = s.marker
        Rm = m.R_ned_from_marker
        M = Rm.T @ R  # marker_from_cam
        cl = Rm.T @ (c - m.center_ned_m)  # camera centre in the marker frame; cl[2] > 0 in front
        acc = np.zeros(g0.shape[:2])
        cnt = np.zeros(g0.shape[:2])
        for ox, oy in self._offsets:
            xs = g0[..., 0] + ox * Ju[..., 0] + oy * Jv[..., 0]
            ys = g0[..., 1] + ox * Ju[..., 1] + oy * Jv[..., 1]
            dz = M[2, 0] * xs + M[2, 1] * ys + M[2, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(dz < 0, -cl[2] / dz, np.inf)
            xl = cl[0] + t * (M[0, 0] * xs + M[0, 1] * ys + M[0, 2])
            yl = cl[1] + t * (M[1, 0] * xs + M[1, 1] * ys + M[1, 2])
            xl = np.where(np.isfinite(xl), xl, 1e9)
            yl = np.where(np.isfinite(yl), yl, 1e9)
            on, alb = s.albedo(xl, yl, self.ph.paper_albedo)
            acc += np.where(on, alb, 0.0)
            cnt += on
        n = len(self._offsets)
        patch = L[v0:v1 + 1, u0:u1 + 1]
        L[v0:v1 + 1, u0:u1 + 1] = ((acc + (n - cnt) * patch) / n).astype(np.float32)

    def glare_dn(self, camera_index: int, t_s: float) -> np.ndarray | None:
        """The additive glare (DN, H x W float32) of one camera at capture time t_s, or None."""
        cam = self.cameras[camera_index]
        w, h = cam.geom.size_px
        t_rel = t_s - self.scenario.t0_s
        name = "left" if camera_index == 0 else "right"
        out = None
        for gl in self.scenario.faults.glare:
            if gl.camera not in ("both", name) or not gl.active(t_rel):
                continue
            dt = t_rel - gl.t_s
            u0 = (gl.u_frac + gl.drift_frac_per_s[0] * dt) * w
            v0 = (gl.v_frac + gl.drift_frac_per_s[1] * dt) * h
            r = gl.radius_frac * w
            gu = np.exp(-0.5 * ((np.arange(w, dtype=np.float32) - u0) / r) ** 2)
            gv = np.exp(-0.5 * ((np.arange(h, dtype=np.float32) - v0) / r) ** 2)
            blob = np.float32(gl.peak_dn) * np.outer(gv, gu).astype(np.float32)
            out = blob if out is None else out + blob
        return out

    def render(self, camera_index: int, p_ned_m: np.ndarray, R_ned_from_body: np.ndarray,
               t_s: float, frame_index: int,
               exposure_poses: list[tuple[np.ndarray, np.ndarray, float]] | None = None) -> np.ndarray:
        """One 8-bit gray image (H x W, exactly the configured size) with photometry and noise.

        ``exposure_poses``: (p_ned_m, R_ned_from_body, t_s) at instants across the exposure; the
        markers and occluders are integrated over them (motion blur), the background (smooth,
        out of focus of the fault) is the one at the given pose. None: the one pose given."""
        cam = self.cameras[camera_index]
        if exposure_poses:
            bg = self.background(camera_index, p_ned_m, R_ned_from_body, t_s)
            L = np.zeros_like(bg)
            for pose in exposure_poses:
                Lj = bg.copy()
                self.foreground(Lj, camera_index, *pose)
                L += Lj
            L *= np.float32(1.0 / len(exposure_poses))
        else:
            L = self.radiance(camera_index, p_ned_m, R_ned_from_body, t_s)
        k = np.float32(self.ph.white_dn * self.global_gain(t_s) * cam.gain)
        img = L * cam.vignette
        img *= k
        if self.ph.blur_sigma_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.ph.blur_sigma_px, borderType=cv2.BORDER_REPLICATE)
        glare = self.glare_dn(camera_index, t_s)
        if glare is not None:
            img += glare
        if self.ph.noise_sigma_dn > 0 or self.ph.shot_noise_dn > 0:
            rng = np.random.default_rng([self.scenario.seed, frame_index, camera_index])
            # read noise plus photon shot noise: variance grows with the signal
            var = np.float32(self.ph.shot_noise_dn) * np.maximum(img, 0.0)
            var += np.float32(self.ph.noise_sigma_dn ** 2)
            img += np.sqrt(var) * rng.standard_normal(img.shape, dtype=np.float32)
        if self.ph.gamma != 1.0:
            # a non-linear encoding (sRGB-like) of the linear signal, as another renderer writes
            np.clip(img, 0.0, 255.0, out=img)
            img = np.float32(255.0) * (img * np.float32(1.0 / 255.0)) ** np.float32(1.0 / self.ph.gamma)
        img += np.float32(0.5)
        np.clip(img, 0.0, 255.0, out=img)
        return img.astype(np.uint8)


def render_camera(renderer: SceneRenderer, camera_index: int, p_ned_m: np.ndarray,
                  R_ned_from_body: np.ndarray, t_s: float, frame_index: int) -> np.ndarray:
    """Functional alias of :meth:`SceneRenderer.render`."""
    return renderer.render(camera_index, p_ned_m, R_ned_from_body, t_s, frame_index)
