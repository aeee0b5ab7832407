"""What a viewer is shown of one frame, whatever file it goes into (pure, no writer here).

The MCAP writer (vispos/io/mcap_out.py) and the rosbag2 writer (vispos/io/rosbag_out.py)
take from here: which frames carry images and how they are shrunk and JPEG-encoded
(:class:`ImageThrottle`), each marker's outline in an image with the filter's verdict on its
fixes (:func:`marker_views`), the horizontal confidence ellipse of a position covariance
(:func:`ellipse_ne_m`) and the geodetic position through the datum (:func:`geodetic`).

Pixel convention of what leaves here: *image-corner* coordinates of the (possibly shrunk)
JPEG, origin at the top-left corner of the top-left pixel, x right, y down (Foxglove's
ImageAnnotations). Our logs use OpenCV's pixel-centre convention (docs/formats.md), so
``u_view = (u_opencv + 0.5) * scale``.
"""

from __future__ import annotations

import enum
from collections import defaultdict
from dataclasses import dataclass

import numpy as np

from vispos.records import Fix, GateReason, GateRecord

# chi-square quantile, 2 degrees of freedom, 95 %: -2 ln(0.05)
CHI2_2DOF_95 = 5.991464547107979


class ImageThrottle:
    """Every ``every_n_frames``-th recorded frame carries its images (the first one does),
    the longer side capped at ``max_side_px`` (shrunk with area averaging), JPEG at
    ``jpeg_quality``. ``settings``: a vispos.config.ImageStreamConfig."""

    def __init__(self, settings):
        self.enabled = settings.enabled
        self.every_n = settings.every_n_frames
        self.max_side_px = settings.max_side_px
        self.quality = settings.jpeg_quality
        self._count = 0

    def due(self) -> bool:
        """Whether the next recorded frame carries images (call once per recorded frame)."""
        k = self._count
        self._count += 1
        return self.enabled and k % self.every_n == 0

    def scale(self, shape: tuple[int, ...]) -> float:
        """The factor (<= 1) an image of this shape is shrunk by."""
        side = max(shape[0], shape[1])
        return min(1.0, self.max_side_px / side)

    def encode(self, img: np.ndarray) -> tuple[bytes, float]:
        """JPEG bytes of the (shrunk) image and the scale applied to it."""
        import cv2

        s = self.scale(img.shape)
        if s < 1.0:
            h, w = img.shape[:2]
            img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))),
                             interpolation=cv2.INTER_AREA)
            s = img.shape[1] / w  # the rounded size's true factor
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise ValueError("JPEG encoding failed")
        return buf.tobytes(), s


class Verdict(enum.Enum):
    """What became of a marker's fixes in one camera: fused (a fix updated the filter),
    rejected (kept out by a check or a gate), seen (redundant or waiting: nothing wrong)."""

    FUSED = "fused"
    REJECTED = "rejected"
    SEEN = "seen"


@dataclass(frozen=True, slots=True)
class MarkerView:
    """One marker in one camera's image: ``corners_px`` 4x2 (TL TR BR BL) in OpenCV
    pixel-centre coordinates of the full-size image, the ``label`` shown beside it."""

    marker_id: int
    corners_px: np.ndarray
    verdict: Verdict
    label: str


NEUTRAL = (GateReason.REDUNDANT, GateReason.WAITING)


def gate_index(gates: list[GateRecord]) -> dict[tuple, list[GateRecord]]:
    """Gate records by (t_s, marker_id, method): the key a fix shares with its record."""
    out: dict[tuple, list[GateRecord]] = defaultdict(list)
    for g in gates:
        out[(g.t_s, g.marker_id, g.method)].append(g)
    return out


def gate_of(f: Fix, index: dict[tuple, list[GateRecord]]) -> GateRecord | None:
    """The gate record of a fix (the first one of its key), or None (vision only)."""
    found = index.get((f.t_s, f.marker_id, f.method))
    return found[0] if found else None


def short_reason(g: GateRecord | None, f: Fix) -> str:
    """A few words on why a fix was kept out: the check's name, or the gate's reason."""
    if g is None:
        why = f.extra.get("check_failed")
        return f"check {str(why).split(':')[0]}" if why else "not fused"
    if g.kind is GateReason.CHECK:
        return f"check {g.check_name}"
    return g.reason if len(g.reason) <= 40 else g.reason[:39] + "\u2026"


def _corners(f: Fix, camera: str) -> np.ndarray | None:
    if f.method == "stereo":
        c = f.extra.get(f"corners_{camera}_px")
    elif f.method == f"mono_{camera}":
        c = f.extra.get("corners_px")
    else:
        return None
    return None if c is None else np.asarray(c, dtype=float).reshape(4, 2)


def marker_views(fixes: list[Fix], gates: list[GateRecord], camera: str) -> list[MarkerView]:
    """Each marker the fixes saw in ``camera`` ("left"/"right"), by id, with its verdict: fused
    if one of its fixes with this camera was (label: id and the fused methods), else rejected
    if one was kept out for a reason other than redundancy (label: id, method, the check's
    name or the gate's reason), else seen. Multi fixes carry no corners and are not drawn."""
    index = gate_index(gates)
    by_id: dict[int, list[tuple[Fix, np.ndarray, GateRecord | None]]] = defaultdict(list)
    for f in fixes:
        c = _corners(f, camera)
        if c is not None:
            by_id[int(f.marker_id)].append((f, c, gate_of(f, index)))
    out = []
    for mid in sorted(by_id):
        seen = by_id[mid]
        fused = [(f, c) for f, c, g in seen if g is not None and g.accepted]
        if fused:
            out.append(MarkerView(mid, fused[0][1], Verdict.FUSED,
                                  f"{mid} {' '.join(f.method for f, _ in fused)}"))
            continue
        bad = [(f, c, g) for f, c, g in seen
               if (g is None and f.extra.get("check_failed"))
               or (g is not None and not g.accepted and g.kind not in NEUTRAL)]
        if bad:
            f, c, g = bad[0]
            out.append(MarkerView(mid, c, Verdict.REJECTED, f"{mid} {f.method}: {short_reason(g, f)}"))
        else:
            f, c, _ = seen[0]
            out.append(MarkerView(mid, c, Verdict.SEEN, f"{mid} {f.method}"))
    return out


def ellipse_ne_m(cov_ne_m2, n_points: int = 36, chi2: float = CHI2_2DOF_95) -> np.ndarray:
    """Points (n_points x 2, [north, east] offsets in m) on the ellipse x^T C^-1 x = chi2 of a
    2x2 horizontal covariance (m^2): the 95 % region by default."""
    C = np.asarray(cov_ne_m2, dtype=float)[:2, :2]
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    a = np.linspace(0.0, 2.0 * np.pi, n_points, endpoint=False)
    unit = np.stack([np.cos(a), np.sin(a)])
    return (V @ (np.sqrt(np.clip(w, 0.0, None) * chi2)[:, None] * unit)).T


def geodetic(p_ned_m, datum) -> tuple[float, float, float]:
    """(lat_deg, lon_deg, alt_m) of a dock NED position (m) through the datum
    (vispos.config.DatumConfig), ellipsoidal (pymap3d)."""
    import pymap3d

    n, e, d = (float(v) for v in p_ned_m)
    lat, lon, alt = pymap3d.ned2geodetic(n, e, d, datum.lat_deg, datum.lon_deg, datum.alt_m)
    return float(lat), float(lon), float(alt)
