"""Immutable records passed between the pipeline stages.

Data flow (STYLE.md principle 2)::

    StereoFrame -> MarkerObservation -> Fix -> (filter) -> GateRecord, NavEstimate

Frames and units are in every field name. Dock frame = local NED at the datum,
body frame = FRD, camera frame = OpenCV (x right, y down, z forward). All times
are seconds on the capture clock.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np

METHODS = ("stereo", "mono_left", "mono_right", "multi")
STATUSES = ("init", "ok", "coasting", "lost")


@dataclass(frozen=True, slots=True)
class StereoFrame:
    """One capture: a left image and, for a stereo rig, a right image.

    ``left``/``right`` are 8-bit grayscale images (H x W), or None when the
    image could not be read (the reason is in ``error``).
    """

    index: int
    t_left_s: float
    left: np.ndarray | None
    t_right_s: float | None = None
    right: np.ndarray | None = None
    error: str | None = None

    @property
    def t_s(self) -> float:
        """Capture time of the frame: the left (master) camera's timestamp."""
        return self.t_left_s


@dataclass(frozen=True, slots=True)
class MarkerObservation:
    """One mapped marker found in one camera image.

    ``corners_px`` is 4x2 (TL, TR, BR, BL as OpenCV's ArUco detector returns
    them) in *distorted* pixel coordinates, OpenCV pixel-centre convention.
    ``edge_noise_px``: the edge-fit refinement's white-noise corner sigma
    estimate (px), or None for other refinements. ``edge_contrast``: the grey-level
    step from the black border to the white quiet zone (median over the four
    sides, image grey levels), or None for other refinements.
    ``corner_sigma_floor_px``: a part of the corner noise (px, 1-sigma per coordinate)
    the detector knows of beyond the edge fit's estimate, added in quadrature by the
    adaptive corner noise (the learned detector's interpolation error, 0 for plain ArUco).
    ``corner_sigma_sys_px``: the camera's systematic corner error as its mono fits'
    residuals show it, less their white part (vispos.fixes.maker.FixMaker.residual_nonwhite_px,
    px), which then stands for the ``w``-scaled part.
    """

    t_s: float
    camera: str  # "left" | "right"
    marker_id: int
    corners_px: np.ndarray
    edge_noise_px: float | None = None
    # more than one copy of this id in the image (a phantom or a decoy): the FixMaker keeps
    # the copy that fits the map with the other markers in view, or none
    duplicate: bool = False
    edge_contrast: float | None = None
    # half-length of the widest side's edge ramp (px, detection.edge_blur) and the edge
    # fit's search half-window (px) it is compared with; None for other refinements
    edge_blur_px: float | None = None
    edge_window_px: float | None = None
    corner_sigma_floor_px: float = 0.0
    # the photometric fit's own corner sigma (px, 1-sigma per coordinate) and the 8x8
    # correlation of its corners (u, v per corner, TL TR BR BL) where the corners are that
    # fit's (vispos/vision/photometric.py; small markers), else None: the noise model then
    # takes these instead of the edge fit's w
    corner_fit_sigma_px: float | None = None
    corner_fit_correlation: np.ndarray | None = None
    # the edge fit's corners (4x2 px) where the photometric fit's replaced them (None
    # otherwise): the FixMaker keeps the fit's only where the two agree
    # (FixSettings.photometric_agrees)
    edge_corners_px: np.ndarray | None = None
    # the camera's systematic corner error (px, 1-sigma per coordinate) learned from its mono
    # fits' residuals (FixMaker.learn_residual_sigma), None until learned or where off; set
    # by the FixMaker, never by a detector
    corner_sigma_sys_px: float | None = None
    # the variance scale (>= 1) this marker's own recent mono fits' residuals call for in this
    # camera (FixMaker.learn_fit_scale): set by the FixMaker, never by a detector
    corner_sigma_fit_scale: float = 1.0


@dataclass(frozen=True, slots=True)
class Pose:
    """A rigid pose ``dst_from_src``: x_dst = R @ x_src + t (metres)."""

    R: np.ndarray
    t: np.ndarray


@dataclass(frozen=True, slots=True)
class Fix:
    """One raw fix (docs/formats.md, fixes.jsonl).

    For per-marker methods the measurement the filter fuses is
    ``p_marker_body_m`` (marker centre in body FRD, metres) with
    ``cov_body_m2``. For ``multi`` fixes the measurement is the full body pose
    in the dock frame: ``p_ned_m``, ``rpy_rad`` (roll, pitch, yaw, Z-Y-X Euler of
    body in NED) with the 6x6 ``cov_pose`` (order north, east, down, roll,
    pitch, yaw).
    """

    t_s: float
    marker_id: int | tuple[int, ...]
    method: str
    p_marker_body_m: np.ndarray | None
    cov_body_m2: np.ndarray | None
    p_ned_m: np.ndarray | None
    cov_ned_m2: np.ndarray | None
    yaw_rad: float | None
    yaw_var_rad2: float | None
    range_m: float
    reproj_px: float
    frame_index: int | None = None
    rpy_rad: np.ndarray | None = None
    cov_pose: np.ndarray | None = None
    skew_s: float | None = None
    extra: dict = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class AttitudeSample:
    """Autopilot ATTITUDE on the capture clock (docs/formats.md ``attitude.csv``)."""

    t_s: float
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    rollspeed_radps: float
    pitchspeed_radps: float
    yawspeed_radps: float


class GateReason(enum.Enum):
    """The kind of a gate record's verdict: what code decides on, where people read the
    ``reason`` text (docs/formats.md, filtered.jsonl, every reason listed). The value is the
    text's leading words; :meth:`of` classifies a reason text, also one read from a log."""

    FUSED = "fused"
    REINITIALISED = "re-initialised"  # the fix a lock-out restarted from (accepted)
    NIS = "NIS"  # rejected by its gate
    SINGULAR = "innovation covariance singular"
    REDUNDANT = "redundant"
    CHECK = "check"  # a consistency check: the fix's check_failed, or the filter's own
    WAITING = "waiting for initialisation"
    TOO_LATE = "too_late"
    OUT_OF_ORDER = "out_of_order"
    INCONSISTENT = "inconsistent"
    UNSYNCHRONISED = "unsynchronised pair"
    LOST = "lost"
    UNKNOWN_MARKER = "marker not in map"
    UNKNOWN_METHOD = "unknown method"
    OTHER = ""  # a reason this version does not know (a log from a newer one)

    @classmethod
    def of(cls, reason: str) -> GateReason:
        """The kind of a reason text: the member whose value the text starts with (the
        longest such), OTHER if none."""
        best = cls.OTHER
        for k in cls:
            if k.value and reason.startswith(k.value) and len(k.value) > len(best.value):
                best = k
        return best


@dataclass(frozen=True, slots=True)
class GateRecord:
    """The filter's verdict on one fix (docs/formats.md, filtered.jsonl). ``reason`` is for
    people (and the log); decide on :attr:`kind`."""

    t_s: float
    marker_id: int | tuple[int, ...]
    method: str
    accepted: bool
    nis: float | None
    threshold: float | None
    reason: str

    @property
    def kind(self) -> GateReason:
        """What kind of verdict this is (:class:`GateReason`), from the reason's leading words."""
        return GateReason.of(self.reason)

    @property
    def check_name(self) -> str | None:
        """For a CHECK verdict the check's name (``size``, ``time``, ...), else None."""
        if self.kind is not GateReason.CHECK:
            return None
        return self.reason.split()[1].rstrip(":") if len(self.reason.split()) > 1 else None


@dataclass(frozen=True, slots=True)
class NavEstimate:
    """One filter output (docs/formats.md, filtered.jsonl).

    ``cov_pose`` is the 6x6 covariance of (north, east, down, roll, pitch, yaw)
    in m^2, m*rad, rad^2: what VISION_POSITION_ESTIMATE's 21-value upper
    triangle carries.
    """

    t_s: float
    p_ned_m: np.ndarray
    v_ned_mps: np.ndarray
    roll_rad: float
    pitch_rad: float
    yaw_rad: float
    cov_ned_m2: np.ndarray
    yaw_var_rad2: float
    cov_pose: np.ndarray
    status: str
    reset_counter: int
    # 3x3 covariance of v_ned_mps ((m/s)^2), None where the producer has none
    cov_v_ned_m2ps2: np.ndarray | None = None
    # a fix was fused at t_s; False: the filter's prediction from earlier fixes only (a
    # frame whose fixes were all rejected, or that had none), which an autopilot must not be
    # sent as a new measurement: it would count the same information twice
    fused: bool = True
