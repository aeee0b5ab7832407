"""Train the learned marker detector and export it to ONNX (development only: needs torch).

    pip install -e ".[train]"        # torch==2.13.0 (CPU), onnx, onnxscript
    nice -n 10 python tools/train_detector.py            # -> vispos/models/marker_heatmap.onnx

Seeded and reproducible (same seed, same torch build -> same model): everything it
draws comes from ``--seed``. Data: the project's own simulator (vispos.simulator)
renders left-camera images of a quay wall with random marker maps (1-4 markers of
the configured dictionary, random ids, 0.12-0.40 m, anywhere on the wall), seen from
3-24 m at random bearings, yaw, roll and pitch, under random photometry (exposure
from dusk to bright day, read and shot noise, optical blur) and the effects of
vispos.simulator.effects (veiling glare, motion blur). Targets, on the network's
8 x 8 px output grid: a Gaussian at each marker's exact projected centre and the
log of its side length.

Network (``MarkerHeatNet``): input the image at half resolution scaled by its 99th
percentile (vispos.vision.learned.network_input), conv3x3/2 (8) - conv3x3/2 (16) -
conv3x3 (16) - conv3x3 dilated 2 (16) - conv1x1 (2: centre logit, log side / 8 px);
about 6 k weights. Trained on 128 x 128 crops of the half-resolution images.

To retrain for your own markers: pass ``--config`` (your rig YAML: its dictionary,
camera and marker sizes set what is rendered) and ``--out``, then point
``learned_detector.model`` at the file.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_OUT = ROOT / "vispos" / "models" / "marker_heatmap.onnx"


# ------------------------------------------------------------------ data
def make_renderer(base_cfg_path: Path, rng: np.random.Generator, scene_seed: int):
    """A SceneRenderer of the base rig with a random marker map on the quay wall."""
    from vispos.config import config_from_dict, load_config
    from vispos.simulator import scenario_from_dict
    from vispos.simulator.render import SceneRenderer

    base = load_config(base_cfg_path).model_dump()
    n = int(rng.integers(1, 5))
    ids = rng.choice(50, size=n, replace=False)
    markers, east = [], rng.uniform(-3.0, -1.5)
    for i in ids:
        size = float(rng.choice([0.2628, 0.2628, rng.uniform(0.12, 0.40)]))
        markers.append({"id": int(i), "size_m": size,
                        "center_ned_m": [0.0, float(east), float(rng.uniform(-2.1, -0.4))],
                        "facing_deg": 180.0})
        east += size * 1.4 + rng.uniform(0.1, 1.5)
    base["markers"] = markers
    cfg = config_from_dict(base)
    sc = scenario_from_dict({"config": str(base_cfg_path), "seed": scene_seed, "duration_s": 1.0,
                             "trajectory": {"waypoints": [
                                 {"t_s": 0.0, "north_m": -5.0, "east_m": 0.0, "yaw_deg": 0.0}]}})
    return SceneRenderer(sc, cfg)


def _sample(r, rng: np.random.Generator, index: int):
    from vispos.geometry import ned_from_body_rpy
    from vispos.simulator.effects import motion_blur, veiling_glare
    from vispos.simulator.scenario import PhotometricConfig

    markers = list(r.rig.markers.values())
    tgt = markers[int(rng.integers(len(markers)))]
    rng_m = float(np.exp(rng.uniform(np.log(3.0), np.log(24.0))))
    bearing = rng.uniform(-0.6, 0.6)  # rad, where the target marker is seen
    yaw = rng.uniform(-0.35, 0.35)
    c = tgt.center_ned_m
    heading = yaw + bearing
    p = np.array([c[0] - rng_m * np.cos(heading), c[1] - rng_m * np.sin(heading),
                  rng.uniform(-0.3, 0.3)])
    R = ned_from_body_rpy(rng.normal(0, 0.03), rng.normal(0, 0.03), yaw)
    dusk = rng.random() < 0.4
    r.ph = PhotometricConfig(
        white_dn=float(rng.uniform(35, 90) if dusk else rng.uniform(110, 240)),
        noise_sigma_dn=float(rng.uniform(1.0, 4.0)),
        shot_noise_dn=float(rng.uniform(0.0, 0.8)),
        blur_sigma_px=float(rng.uniform(0.3, 1.4)),
        vignetting=float(rng.uniform(0.1, 0.4)))
    img = r.render(0, p, R, 1000.0 + index, index)
    if rng.random() < 0.35:
        img = veiling_glare(img, rng, float(rng.uniform(30, 140)))
    if rng.random() < 0.35:
        img = motion_blur(img, float(rng.uniform(1.0, 4.0)), float(rng.uniform(0, np.pi)))
    cam = r.cameras[0].geom
    w, h = cam.size_px
    boxes = []
    for m in markers:
        if np.dot(m.R_ned_from_marker[:, 2], p - m.center_ned_m) <= 0:
            continue
        pc = (m.corners_ned_m - p) @ R
        cam_pts = cam.cam_from_body(pc)
        if np.any(cam_pts[:, 2] < 0.5):
            continue
        px = cam.project_body(pc)
        if px[:, 0].min() < 2 or px[:, 1].min() < 2 or px[:, 0].max() > w - 3 or px[:, 1].max() > h - 3:
            continue
        side = float(np.mean(np.linalg.norm(px - np.roll(px, -1, axis=0), axis=1)))
        boxes.append((*px.mean(axis=0), side))
    return img, boxes


def targets(boxes, out_hw, cell=8):
    """(heat 0-1, log side / cell, size mask) maps on the output grid."""
    H, W = out_hw
    heat = np.zeros((H, W), np.float32)
    logs = np.zeros((H, W), np.float32)
    mask = np.zeros((H, W), np.float32)
    yy, xx = np.mgrid[:H, :W]
    for cx, cy, side in boxes:
        gx, gy = (cx - 0.5) / cell, (cy - 0.5) / cell
        g = np.exp(-((xx - gx) ** 2 + (yy - gy) ** 2) / (2 * 0.6**2)).astype(np.float32)
        heat = np.maximum(heat, g)
        near = g > 0.3
        logs[near] = np.log(side / cell)
        mask[near] = 1.0
    return heat, logs, mask


def build_dataset(cfg_path: Path, seed: int, n_scenes: int, per_scene: int, log=print):
    from vispos.vision.learned import network_input

    rng = np.random.default_rng(seed)
    X, T, B = [], [], []
    for s in range(n_scenes):
        r = make_renderer(cfg_path, rng, scene_seed=int(seed * 1000 + s))
        for k in range(per_scene):
            img, boxes = _sample(r, rng, s * per_scene + k)
            x = network_input(img)[0, 0]
            H, W = x.shape[0] // 4, x.shape[1] // 4
            T.append(np.stack(targets(boxes, (H, W))))
            X.append(x.astype(np.float16))
            B.append(boxes)
        log(f"  scene {s + 1}/{n_scenes}: {len(X)} images")
    return np.stack(X), np.stack(T), B


# ------------------------------------------------------------------ model
def make_model():
    import torch.nn as nn

    class MarkerHeatNet(nn.Module):
        def __init__(self):
            super().__init__()
            self.body = nn.Sequential(
                nn.Conv2d(1, 8, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(8, 16, 3, stride=2, padding=1), nn.ReLU(),
                nn.Conv2d(16, 16, 3, padding=1), nn.ReLU(),
                nn.Conv2d(16, 16, 3, padding=2, dilation=2), nn.ReLU(),
                nn.Conv2d(16, 2, 1))

        def forward(self, x):
            return self.body(x)

    return MarkerHeatNet()


def crops(X, T, rng, n, size=128):
    """n random training crops (input size x size, targets size/4), 60 % on a marker."""
    import torch

    xs, ts = [], []
    q = size // 4
    for _ in range(n):
        i = int(rng.integers(len(X)))
        heat = T[i, 0]
        H, W = heat.shape
        if rng.random() < 0.6 and heat.max() > 0.5:
            ys, xs_ = np.nonzero(heat > 0.5)
            j = int(rng.integers(len(ys)))
            oy = int(np.clip(ys[j] - rng.integers(2, q - 2), 0, H - q))
            ox = int(np.clip(xs_[j] - rng.integers(2, q - 2), 0, W - q))
        else:
            oy, ox = int(rng.integers(0, H - q + 1)), int(rng.integers(0, W - q + 1))
        x = X[i, 4 * oy:4 * oy + size, 4 * ox:4 * ox + size].astype(np.float32)
        t = T[i, :, oy:oy + q, ox:ox + q]
        if rng.random() < 0.5:  # markers are not mirror-symmetric, but their look is
            x, t = x[:, ::-1], t[:, :, ::-1]
        x = x * rng.uniform(0.7, 1.3)  # exposure the percentile scaling did not remove
        xs.append(np.ascontiguousarray(x)[None])
        ts.append(np.ascontiguousarray(t))
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ts))


def train(X, T, seed: int, steps: int, log=print):
    import torch
    import torch.nn.functional as F

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed + 1)
    model = make_model()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, steps)
    t0 = time.time()
    for step in range(steps):
        x, t = crops(X, T, rng, 24)
        out = model(x)
        heat, logs, mask = t[:, 0], t[:, 1], t[:, 2]
        w = 1.0 + 30.0 * heat
        l_heat = (F.binary_cross_entropy_with_logits(out[:, 0], heat, reduction="none") * w).mean()
        l_size = (F.smooth_l1_loss(out[:, 1], logs, reduction="none") * mask).sum() / mask.sum().clamp(min=1)
        loss = l_heat + 0.5 * l_size
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % 200 == 0 or step == steps - 1:
            log(f"  step {step:5d}  loss {loss.item():.4f} (heat {l_heat.item():.4f}, "
                f"size {l_size.item():.4f})  {time.time() - t0:.0f} s")
    return model


def export(model, out: Path) -> None:
    import torch

    model.eval()
    dummy = torch.zeros(1, 1, 512, 640)
    out.parent.mkdir(parents=True, exist_ok=True)
    torch.onnx.export(model, (dummy,), str(out), input_names=["image"], output_names=["maps"],
                      dynamic_axes={"image": {2: "h", 3: "w"}, "maps": {2: "gh", 3: "gw"}},
                      opset_version=17, dynamo=False)


def evaluate(model_path: Path, cfg_path: Path, seed: int, n: int, log=print) -> None:
    """Proposal recall on fresh renders (another seed): a marker counts as proposed when
    a proposal lies within 8 px of its centre."""
    from vispos.config import load_config
    from vispos.vision.detection import MarkerDetector
    from vispos.vision.learned import LearnedDetector

    rng = np.random.default_rng(seed)
    cfg = load_config(cfg_path)
    r = make_renderer(cfg_path, rng, scene_seed=seed)
    det = LearnedDetector(MarkerDetector(cfg.aruco.dictionary, r.rig.markers.keys()), model_path)
    hit = tot = props = 0
    for k in range(n):
        img, boxes = _sample(r, rng, k)
        ps = det.propose(img)
        props += len(ps)
        for cx, cy, _ in boxes:
            tot += 1
            hit += any(np.hypot(p.x_px - cx, p.y_px - cy) < 8 for p in ps)
    log(f"held-out (seed {seed}): {hit}/{tot} markers proposed, {props / n:.1f} proposals/image")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default=str(ROOT / "config" / "thesis.yaml"),
                    help="rig config whose cameras and dictionary are rendered (default: thesis)")
    ap.add_argument("--seed", type=int, default=7, help="the one seed of everything (default 7)")
    ap.add_argument("--scenes", type=int, default=6, help="random marker maps (default 6)")
    ap.add_argument("--per-scene", type=int, default=24, help="images per map (default 24)")
    ap.add_argument("--steps", type=int, default=1500, help="training steps (default 1500)")
    ap.add_argument("--out", default=str(DEFAULT_OUT), help=f"ONNX file (default {DEFAULT_OUT})")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    t0 = time.time()
    print(f"rendering {args.scenes} x {args.per_scene} images (seed {args.seed}) ...")
    X, T, _ = build_dataset(Path(args.config), args.seed, args.scenes, args.per_scene)
    print(f"  {len(X)} images in {time.time() - t0:.0f} s; training {args.steps} steps ...")
    model = train(X, T, args.seed, args.steps)
    out = Path(args.out)
    export(model, out)
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KiB) after {time.time() - t0:.0f} s")
    evaluate(out, Path(args.config), args.seed + 1000, 20)


if __name__ == "__main__":
    main()
