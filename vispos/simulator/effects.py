"""Image effects the ray-caster does not model, applied to rendered 8-bit images:
veiling glare (sun on the lens or the water), motion blur, and dusk. Used to train
the learned detector and to measure it (``tools/train_detector.py``,
``bench/learned.py``). Deterministic for a given ``rng``."""

from __future__ import annotations

import cv2
import numpy as np


def veiling_glare(img: np.ndarray, rng: np.random.Generator, strength_dn: float) -> np.ndarray:
    """Add a broad bright blob (1/4 to 1 image width, peak ``strength_dn`` DN) at a
    random place plus a uniform veil of a quarter of it: contrast drops, whites clip."""
    h, w = img.shape[:2]
    cx, cy = rng.uniform(0, w), rng.uniform(0, h)
    sigma = rng.uniform(0.25, 1.0) * w
    y, x = np.ogrid[:h, :w]
    blob = np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * sigma**2)).astype(np.float32)
    out = img.astype(np.float32) + strength_dn * (blob + 0.25)
    return np.clip(out, 0, 255).astype(np.uint8)


def motion_blur(img: np.ndarray, length_px: float, angle_rad: float) -> np.ndarray:
    """Linear motion blur of ``length_px`` along ``angle_rad`` (image x axis = 0)."""
    if length_px < 1.0:
        return img
    n = int(np.ceil(length_px)) | 1
    k = np.zeros((n, n), np.float32)
    c = (n - 1) / 2
    for t in np.linspace(-length_px / 2, length_px / 2, 4 * n):
        k[int(round(c + t * np.sin(angle_rad))), int(round(c + t * np.cos(angle_rad)))] += 1
    k /= k.sum()
    return cv2.filter2D(img, -1, k, borderType=cv2.BORDER_REPLICATE)
