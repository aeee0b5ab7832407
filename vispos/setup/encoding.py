"""How a camera encodes its pixels, read off the markers: linear, or gamma-encoded (sRGB-like).

The corner fits take a linear image (an edge where a linear mix of black and white puts it);
on an image encoded ``pixel = 255 (linear / 255)^(1 / gamma)`` and read as linear, every square
changes size by tenths of a pixel and the headings lean (docs/faults.md "An sRGB camera read
as linear"). ``aruco.image_gamma`` takes such an image back to linear; this module says which
value the camera's own markers support, for ``vispos check``'s ``encoding`` line.

For each candidate gamma (:data:`CANDIDATE_GAMMAS`) a marker's image is taken back to linear
with it and the photometric fit (vispos/vision/photometric.py) models it; the fit's residuals
are carried back into the camera's grey levels by the encoding's slope at each pixel's value,
so that every candidate is scored in the same units on the same pixels: the sum of squares is
the camera image's misfit under that encoding. Summed over the markers seen, the candidate with
the smallest misfit is the camera's encoding (refined by a parabola through its neighbours).
Measured (markers of 8-60 px, misfit over the smallest): the independent sample and our
docking, both linear, fit 1.0 best (the sample's misfit 1.2x at 1.2 and 1.9x at 1.4, the
docking's 2.7x at 1.4); the same images written with gamma 2.2 (after their own 8-bit
rounding, and for the sample its JPEG) fit 1.8-1.9 best, 1.6-1.9x the misfit at 1 (why they
fall short of 2.2 is not known: the synthetic markers of tests/test_encoding.py, also rounded
before they are encoded, come within 0.02 of 1.8 and 2.2). Enough for the check's advice:
the misfit at 2.2 is within 6 % of the best there. Our long-range scenes rendered with gamma
2.2 (encoded before the rounding, as a camera does): by day 1.86 (1.62x the misfit at 1, a
WARN); at dusk 1.18 (1.03x, no WARN: a missed encoding). At dusk the markers span a narrow
range of grey levels (white ~65 DN), over which the curve is nearly a straight line: check
the encoding in daylight. No false WARN on ten linear scenes (the docking; long-range day and
dusk on both rigs, with twice the blur or a 12 ms exposure): 1.0 each.

In: 8-bit gray images as the camera gave them, with observed markers (vispos/vision/detection.py).
Out: :class:`EncodingSurvey` (``add`` per marker, ``best_gamma``, ``misfit_ratio``) and the
check line (:func:`encoding_lines`). Who may touch this: vispos/setup/check.py (it imports this
module inside its functions: this one imports its CheckLine).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from vispos.records import MarkerObservation
from vispos.setup.check import OK, WARN, CheckLine
from vispos.vision.detection import linear_table, mean_side_px
from vispos.vision.photometric import refine_photometric

# the encodings tried (gamma; 1 = linear, 2.2 ~ sRGB)
CANDIDATE_GAMMAS = (1.0, 1.2, 1.4, 1.6, 1.8, 2.0, 2.2, 2.4, 2.6, 2.8)
# markers whose mean side is within this are fitted (larger ones cost more and add little)
MAX_SIDE_PX = 60.0
# at most this many markers are fitted (each once per candidate)
MAX_MARKERS = 40
# fewer than this many markers fitted under every candidate: no verdict
MIN_MARKERS = 5
# the configured aruco.image_gamma is questioned where its misfit exceeds the best
# candidate's by this factor and the best is more than a grid step from it: with ~300 pixels
# a marker and tens of markers a ratio of 1.2 is far beyond the residuals' chance (a few per
# cent); a gamma read as linear measured 1.6-6.6x
ENCODING_WARN_RATIO = 1.2


_TABLES = {g: linear_table(g) for g in CANDIDATE_GAMMAS}


def marker_misfits(image: np.ndarray, corners_px: np.ndarray, cells: np.ndarray
                   ) -> np.ndarray | None:
    """Per candidate gamma, the camera image's sum of squared misfits (grey levels^2) of one
    marker (``corners_px``, 4x2 px; its pattern ``cells``, vispos.vision.photometric
    ``marker_cells``) when ``image`` is taken to encode the linear image with that gamma; None
    where the fit fails under any candidate."""
    # the marker's surroundings only, taken back to linear per candidate (not the whole
    # image ten times): a margin of its own extent, beyond the fit's quarter cell and cell
    c = np.asarray(corners_px, dtype=np.float64)
    lo, hi = np.floor(c.min(axis=0)).astype(int), np.ceil(c.max(axis=0)).astype(int)
    pad = int((hi - lo).max()) + 2
    x0, y0 = np.maximum(lo - pad, 0)
    crop, c = image[y0:hi[1] + pad + 1, x0:hi[0] + pad + 1], c - (x0, y0)
    out = np.empty(len(CANDIDATE_GAMMAS))
    for k, g in enumerate(CANDIDATE_GAMMAS):
        fit = refine_photometric(cv2.LUT(crop, _TABLES[g]), c, cells)
        if fit is None:
            return None
        # d (encoded) / d (linear) at each pixel's linear value, never beyond its value at 1
        # grey level (the encoding's slope is unbounded at black)
        lin = np.maximum(fit.values, 1.0) / 255.0
        slope = lin ** (1.0 / g - 1.0) / g
        out[k] = float(np.sum((slope * fit.residuals) ** 2))
    return out


@dataclass
class EncodingSurvey:
    """The misfits of the markers seen, summed per candidate gamma."""

    misfit: np.ndarray = field(default_factory=lambda: np.zeros(len(CANDIDATE_GAMMAS)))
    markers: int = 0

    def add(self, image: np.ndarray, o: MarkerObservation, cells: np.ndarray) -> None:
        """One observed marker of ``image`` (as the camera gave it), while fewer than
        MAX_MARKERS are in and its mean side is within MAX_SIDE_PX."""
        if self.markers >= MAX_MARKERS:
            return
        c = o.corners_px if o.edge_corners_px is None else o.edge_corners_px
        if not mean_side_px(c) <= MAX_SIDE_PX:
            return
        m = marker_misfits(image, c, cells)
        if m is not None:
            self.misfit += m
            self.markers += 1

    def best_gamma(self) -> float:
        """The candidate of the smallest misfit, refined by the parabola through it and its
        neighbours (on the grid's ends: the end)."""
        k = int(np.argmin(self.misfit))
        if 0 < k < len(CANDIDATE_GAMMAS) - 1:
            a, b, c = self.misfit[k - 1:k + 2]
            den = a - 2.0 * b + c
            if den > 0.0:
                step = CANDIDATE_GAMMAS[k + 1] - CANDIDATE_GAMMAS[k]
                return float(CANDIDATE_GAMMAS[k] + 0.5 * step * (a - c) / den)
        return float(CANDIDATE_GAMMAS[k])

    def misfit_ratio(self, gamma: float) -> float:
        """The misfit at ``gamma`` (interpolated on the grid) over the smallest."""
        return float(np.interp(gamma, CANDIDATE_GAMMAS, self.misfit) / self.misfit.min())


def encoding_lines(survey: EncodingSurvey, configured_gamma: float) -> list[CheckLine]:
    """The check's ``encoding`` line: OK where the configured ``aruco.image_gamma`` fits the
    markers within ENCODING_WARN_RATIO of the best candidate, else WARN with the value to
    set; nothing where fewer than MIN_MARKERS markers were fitted."""
    if survey.markers < MIN_MARKERS:
        return []
    best = survey.best_gamma()
    ratio = survey.misfit_ratio(configured_gamma)
    msg = (f"the markers' images ({survey.markers}) fit an encoding of gamma {best:.1f} best "
           f"(1 = linear); the configured aruco.image_gamma {configured_gamma:g}: misfit "
           f"{ratio:.2f}x the best's")
    if ratio > ENCODING_WARN_RATIO and not math.isclose(best, configured_gamma, abs_tol=0.2):
        return [CheckLine(WARN, "encoding", msg + f": set aruco.image_gamma: {best:.1f} (an sRGB "
                                                  "camera is ~2.2), or the corners lean")]
    return [CheckLine(OK, "encoding", msg)]
