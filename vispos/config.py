"""The one typed, validated configuration (STYLE.md principle 7).

A YAML file is loaded into :class:`Config`; any wrong key, type or value
fails at load with a :class:`~vispos.errors.ConfigError` that names the key's
path and what is allowed. Every option is documented in ``config/thesis.yaml``.

A ``rig.json`` as written by ``vispos simulate`` (and as shipped with
``data/vispos_sample_quay``) is read by :func:`load_config` too; the conversions both
ways are :mod:`vispos.rig_json`.
"""

from __future__ import annotations

import json
from functools import cached_property
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from vispos.daemon.config import DaemonConfig
from vispos.errors import ConfigError
from vispos.vision.dictionaries import ARUCO_DICTIONARIES, canonical_dictionary, dictionary_size

Vec3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Mat3 = Annotated[list[Vec3], Field(min_length=3, max_length=3)]

class _Model(BaseModel):
    # allow_inf_nan: a NaN or inf in a config is a typo or a damaged file, never a setting
    # (a NaN rotation or camera matrix passed every other check and made every fix NaN)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


def _check_rotation(R: list[list[float]], name: str) -> list[list[float]]:
    m = np.asarray(R, dtype=float)
    with np.errstate(over="ignore", invalid="ignore"):  # 1e308 entries: not a rotation, no warning
        err = np.abs(m @ m.T - np.eye(3)).max()
        det = np.linalg.det(m) if np.isfinite(err) else -1.0
    if not err <= 1e-3 or det < 0:
        raise ValueError(f"{name} must be a proper rotation matrix (R R^T = I within 1e-3, det +1)")
    return R


CAMERA_MATRIX_FORM = "K must be [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0"


def camera_matrix_problem(K: np.ndarray) -> str | None:
    """Why a 3x3 array is not a pinhole camera matrix (CAMERA_MATRIX_FORM, px), or None."""
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1) > 1e-9 or np.any(K[2, :2] != 0):
        return CAMERA_MATRIX_FORM
    return None


class CameraConfig(_Model):
    """Pinhole camera with OpenCV distortion (k1, k2, p1, p2[, k3[, k4, k5, k6]])."""

    size_px: Annotated[list[int], Field(min_length=2, max_length=2)]
    K: Mat3
    D: Annotated[list[float], Field(min_length=4, max_length=8)] = [0.0, 0.0, 0.0, 0.0, 0.0]

    @field_validator("size_px")
    @classmethod
    def _size_positive(cls, v: list[int]) -> list[int]:
        if min(v) <= 0:
            raise ValueError("width and height must be > 0 px")
        return v

    @field_validator("K")
    @classmethod
    def _k_shape(cls, v: list[list[float]]) -> list[list[float]]:
        if (why := camera_matrix_problem(np.asarray(v))) is not None:
            raise ValueError(why)
        return v

    @cached_property
    def K_np(self) -> np.ndarray:
        return np.asarray(self.K, dtype=np.float64)

    @cached_property
    def D_np(self) -> np.ndarray:
        return np.asarray(self.D, dtype=np.float64)


class CamerasConfig(_Model):
    left: CameraConfig
    right: CameraConfig | None = None


class StereoConfig(_Model):
    """Right camera w.r.t. left: x_right = R x_left + T, as cv2.stereoCalibrate gives."""

    R: Mat3
    T_m: Vec3
    max_skew_s: float = Field(0.005, ge=0.0, le=1.0)

    @field_validator("R")
    @classmethod
    def _rot(cls, v: list[list[float]]) -> list[list[float]]:
        return _check_rotation(v, "R")


class MountConfig(_Model):
    """Left camera pose in the body frame (FRD)."""

    left_cam_in_body_m: Vec3
    R_body_from_left_cam: Mat3 = [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]

    @field_validator("R_body_from_left_cam")
    @classmethod
    def _rot(cls, v: list[list[float]]) -> list[list[float]]:
        return _check_rotation(v, "R_body_from_left_cam")


class ArucoConfig(_Model):
    dictionary: Literal[ARUCO_DICTIONARIES] = "DICT_4X4_50"  # type: ignore[valid-type]
    corner_refinement: Literal["edge_fit", "apriltag_roi", "subpix", "none"] = "edge_fit"
    corner_noise: Literal["adaptive", "fixed"] = "adaptive"
    corner_sigma_px: float = Field(0.15, gt=0.0, le=10.0)
    edge_noise_scale: float = Field(5.0, gt=0.0, le=100.0)
    corner_sigma_min_px: float = Field(0.03, gt=0.0, le=10.0)
    edge_contrast_ref: float = Field(90.0, ge=0.0, le=65535.0)
    edge_contrast_power: float = Field(1.5, ge=0.0, le=10.0)
    edge_ramp_ref_px: float = Field(1.6, ge=0.0, le=100.0)
    edge_ramp_power: float = Field(1.0, ge=0.0, le=10.0)
    blur_onset: float = Field(0.75, ge=0.0, le=10.0)
    blur_onset_min_px: float = Field(2.5, ge=0.0, le=100.0)
    blur_scale: float = Field(1.0, ge=0.0, le=100.0)
    edge_white_scale: float = Field(1.0, ge=0.0, le=100.0)
    corner_end_correlation: float = Field(-0.3, ge=-0.9, le=0.9)
    edge_noise_smoothing: float = Field(0.3, gt=0.0, le=1.0)
    residual_sigma_scale: float = Field(1.6, ge=0.0, le=10.0)
    residual_min_fixes: int = Field(20, ge=1, le=100000)
    residual_track_fits: int = Field(0, ge=0, le=100000)
    small_marker_px: float = Field(20.0, ge=0.0, le=1000.0)
    small_marker_power: float = Field(0.6, ge=0.0, le=3.0)
    pixel_locking: float = Field(0.0, ge=0.0, le=0.95)
    residual_track_max: float = Field(9.0, ge=1.0, le=100.0)
    max_reproj_px: float = Field(2.0, gt=0.0)
    # Markers whose mean side is at most this (px) have their edge-fit corners refined by the
    # photometric fit of their whole pattern (vispos/vision/photometric.py), which carries
    # its own corner sigma; 0 = off. 20 px: where the edge fit's structure is gone
    # (small_marker_px). Against exact corners at 8-24 px: 0.02-0.09 px rms against the edge
    # fit's 0.07-0.23; its cost grows with the marker's area.
    photometric_max_side_px: float = Field(20.0, ge=0.0, le=400.0)
    # the cameras' 8-bit encoding: pixel = 255 (linear / 255)^(1 / image_gamma); corners are
    # refined on the image taken back to linear (1: linear output, as machine-vision cameras)
    image_gamma: float = Field(1.0, ge=0.2, le=5.0)
    # The photometric fit's covariance holds its corners' shifts (the stereo centre and depth)
    # but not the square's scale (all four corners out together: the mono range), which its
    # blur and pixel models get wrong beyond its sigma and which nothing in a frame confirms:
    # that mode's variance times this, never beyond the edge fit's model's (1: the fit's own;
    # FixSettings.corner_correlation). 4: the largest measured against exact corners was
    # 1.9^2 (the seed rig by day at 12-20 m).
    photometric_scale_factor: float = Field(4.0, ge=1.0, le=100.0)
    # Shortest marker side (px) a decoded marker may have to be used. 8 px is about the
    # decoding floor of the 4x4 and 5x5 dictionaries (1.1-1.3 px per cell); on 1024-1280 px
    # wide images OpenCV's own perimeter limit (3 % of the longer side) already sits at
    # 7.7-9.6 px. Chosen by recall and false fixes per marker size on long-range scenes of
    # two rigs (docs/min_marker_px.md, bench/min_marker_px.py): 12 px cut availability
    # from 0.66 to 0.56 and raised the filtered outputs outside their own 99.9 % ellipse.
    min_marker_px: float = Field(8.0, ge=4.0)

    @field_validator("dictionary", mode="before")
    @classmethod
    def _dictionary_spelling(cls, v: object) -> object:
        return canonical_dictionary(v)


class ChecksConfig(_Model):
    """Consistency checks on the raw fixes of each frame, before the filter (vispos/fixes/checks.py)."""

    enabled: bool = True
    probability: float = Field(0.9999, gt=0.5, lt=1.0)
    size_min_rel_error: float = Field(0.05, ge=0.0, le=1.0)
    agree_min_error_m: float = Field(0.02, ge=0.0)
    map_min_error_m: float = Field(0.05, ge=0.0)
    max_range_sigma_m: float = Field(0.25, ge=0.0, le=1000.0)
    stamp_tolerance_periods: float = Field(0.5, ge=0.0, le=100.0)
    stamp_repair: bool = True


class TrackingConfig(_Model):
    """ROI tracking (vispos/vision/tracking.py): detect in predicted regions, full frame as fallback."""

    enabled: bool = True
    roi_scale: float = Field(2.0, ge=1.2, le=10.0)
    roi_margin_px: float = Field(16.0, ge=12.0, le=400.0)
    motion_margin: float = Field(0.5, ge=0.0, le=5.0)
    full_search_every_frames: int = Field(15, ge=1, le=10000)
    predict_entries: bool = True
    max_track_age_s: float = Field(1.0, gt=0.0, le=60.0)
    background_search: Literal["auto", "inline", "thread"] = "auto"


class LearnedDetectorConfig(_Model):
    """Learned marker proposals decoded by ArUco (vispos/vision/learned.py), for range and dusk."""

    enabled: bool = False
    model: str = ""  # ONNX file; empty = the packaged vispos/models/marker_heatmap.onnx
    every_frames: int = Field(5, ge=0, le=10000)
    recent_s: float = Field(2.0, ge=0.0, le=60.0)
    threshold: float = Field(0.3, gt=0.0, lt=1.0)
    max_proposals: int = Field(8, ge=1, le=100)
    min_marker_px: float = Field(8.0, ge=4.0)
    sigma_scale: float = Field(1.5, ge=1.0, le=10.0)
    sigma_floor_px: float = Field(0.09, ge=0.0, le=5.0)


class MarkerConfig(_Model):
    id: int = Field(ge=0)
    size_m: float = Field(gt=0.0, le=10.0)
    center_ned_m: Vec3
    facing_deg: float = Field(ge=-360.0, le=360.0)


class DatumConfig(_Model):
    lat_deg: float = Field(ge=-90.0, le=90.0)
    lon_deg: float = Field(ge=-180.0, le=180.0)
    alt_m: float = 0.0


class FilterAdvancedConfig(_Model):
    """The filter's internal decision limits and adaptation rates (filters/ekf.py): tuned on
    the fault scenes, rarely changed; documented in config/thesis.yaml (filter.advanced)."""

    lockout_agree_m: float = Field(0.5, gt=0.0)
    lockout_max_speed_mps: float = Field(3.0, ge=0.0)
    init_min_fixes: int = Field(2, ge=1, le=100)
    start_prior_scale: float = Field(1.0, ge=1.0, le=1e6)
    start_prior: Literal["fix", "flat"] = "flat"
    confirm_frames: int = Field(3, ge=1, le=100)
    confirm_probability: float = Field(0.99, gt=0.5, lt=1.0)
    confirm_offset_m: float = Field(0.5, gt=0.0, le=100.0)
    arc_coverage: float = Field(0.999, gt=0.5, lt=1.0)
    resume_probability: float = Field(0.99, gt=0.5, lt=1.0)
    resume_max_jump_m: float = Field(1.0, gt=0.0)
    unsync_decide_d2: float = Field(9.0, gt=0.0)
    multi_decide_d2: float = Field(9.0, gt=0.0)
    adapt_alpha: float = Field(0.1, gt=0.0, le=1.0)
    manoeuvre_q_scale: float = Field(9.0, ge=1.0, le=1000.0)
    attitude_fresh_s: float = Field(0.5, gt=0.0, le=10.0)
    att_adapt_gain: float = Field(0.03, gt=0.0, le=1.0)
    att_adapt_step_max: float = Field(1.25, gt=1.0, le=10.0)
    att_scale_min: float = Field(0.1, gt=0.0, le=1.0)
    att_scale_max: float = Field(25.0, ge=1.0, le=1000.0)
    auto_bias_min_deg: float = Field(0.5, ge=0.0, le=10.0)
    auto_bias_min_fixes: int = Field(8, ge=1, le=10000)
    auto_bias_sigma_rad: float = Field(0.01, gt=0.0, le=0.5)
    heave_adapt_gain: float = Field(0.01, gt=0.0, le=1.0)
    heave_scale_min: float = Field(0.25, gt=0.0, le=1.0)
    heave_scale_max: float = Field(3.0, ge=1.0, le=100.0)
    heave_observed: float = Field(0.5, gt=0.0, le=1.0)
    joint_prior_inflation: float = Field(100.0, ge=1.0)
    joint_margin: float = Field(10.0, ge=1.0)
    yaw_learn_gain: float = Field(0.1, gt=0.0, le=1.0)
    yaw_learn_max_dt_s: float = Field(0.75, gt=0.0, le=10.0)


class FilterStepsConfig(_Model):
    """The frame's named decision steps (filters/steps.py), each one switchable: all on is
    the product; off, a step's fault goes unhandled (bench/ablation.py measures what each
    one does). Documented in config/thesis.yaml (filter.steps)."""

    unsynchronised: bool = True
    stale_restart: bool = True
    manoeuvre: bool = True
    joint_consistency: bool = True
    lone_monos: bool = True
    reacquire: bool = True
    lockout: bool = True
    start_checks: bool = True
    arc_covariance: bool = True
    start_confirmation: bool = True
    heading_budget: bool = True
    view_repeats: bool = True


class FilterConfig(_Model):
    """EKF noises (1-sigma densities) and gates; see filters/ekf.py."""

    accel_noise_mps2: float = Field(0.4, gt=0.0)
    yaw_accel_noise_radps2: float = Field(0.05, gt=0.0)
    yaw_accel_noise_aided_radps2: float = Field(0.3, gt=0.0)
    down_mean_m: float = Field(0.0, ge=-10.0, le=10.0)
    heave_sigma_m: float = Field(0.03, gt=0.0)
    heave_time_s: float = Field(2.0, gt=0.0)
    adaptive_heave: bool = True
    tilt_sigma_rad: float = Field(0.05, gt=0.0)
    tilt_time_s: float = Field(1.5, gt=0.0)
    gyro_noise_radps: float = Field(0.003, gt=0.0)
    gyro_bias_noise_radps2: float = Field(1e-4, gt=0.0)
    gyro_bias_sigma_radps: float = Field(0.005, gt=0.0)
    attitude_tilt_sigma_rad: float = Field(0.006, gt=0.0)
    attitude_bias_sigma_rad: float = Field(0.0, ge=0.0, le=0.2)
    attitude_bias_time_s: float = Field(300.0, gt=0.0)
    attitude_bias_auto: bool = True
    attitude_delay_s: float = Field(0.0, ge=-0.5, le=0.5)
    adaptive_attitude_noise: bool = True
    use_attitude: bool = True
    use_compass_yaw: bool = False
    compass_sigma_rad: float = Field(0.1, gt=0.0)
    fuse: Literal["per_marker", "multi"] = "per_marker"
    fuse_marker_yaw: bool = True
    gate_probability: float = Field(0.9999, gt=0.5, lt=1.0)
    # per-method overrides of gate_probability ("mono" covers mono_left and mono_right)
    gate_probability_by_method: dict[Literal["stereo", "mono", "multi"],
                                     Annotated[float, Field(gt=0.5, lt=1.0)]] = {"mono": 0.999}
    fix_noise_scale: float = Field(1.0, gt=0.0)
    map_sigma_m: float = Field(0.0, ge=0.0, le=1.0)
    init_max_pos_sigma_m: float = Field(0.5, gt=0.0)
    init_wait_for_multi_s: float = Field(2.0, ge=0.0)
    lockout_frames: int = Field(3, ge=2, le=100)
    # an unsynchronised pair (stamped together, not of one instant) that the prediction cannot
    # decide: fuse this camera's fixes when they pass their gates ("none": neither)
    unsynchronised_prefer: Literal["left", "right", "none"] = "left"
    history_s: float = Field(1.0, ge=0.0, le=30.0)
    adaptive_noise: bool = True
    adaptive_gyro_yaw_noise: bool = True
    adaptive_yaw_accel: bool = True
    adaptive_noise_max: float = Field(30.0, ge=1.0, le=1000.0)
    coast_after_s: float = Field(0.5, gt=0.0)
    lost_after_s: float = Field(3.0, gt=0.0)
    steps: FilterStepsConfig = Field(default_factory=FilterStepsConfig)
    advanced: FilterAdvancedConfig = Field(default_factory=FilterAdvancedConfig)

    @model_validator(mode="after")
    def _timeouts(self) -> FilterConfig:
        if self.lost_after_s <= self.coast_after_s:
            raise ValueError("filter.lost_after_s must be > filter.coast_after_s")
        return self


class MavlinkOutput(_Model):
    enabled: bool = True
    url: str = "udp:127.0.0.1:14550"
    system_id: int = Field(1, ge=1, le=255)
    component_id: int = Field(197, ge=1, le=255)
    target_system: int = Field(1, ge=1, le=255)
    profile: Literal["ardupilot", "px4"] = "ardupilot"
    rate_hz: float | None = Field(None, gt=0.0, le=200.0)
    timesync: bool = True
    signing_key_file: str | None = None
    accept_unsigned: bool = True
    signing_link_id: int = Field(0, ge=0, le=255)
    signing_timestamp_file: str | None = None
    statustext_interval_s: float = Field(5.0, gt=0.0, le=3600.0)
    delay_advice_samples: int = Field(300, ge=1, le=2000)


NmeaSentence = Literal["GGA", "RMC", "VTG", "HDT", "GST", "ZDA"]


class NmeaOutput(_Model):
    """NMEA 0183 as a GPS would send it; see bridges/nmea.py for the conventions."""

    enabled: bool = False
    url: str = "udp:127.0.0.1:10110"
    talker: str = Field("GP", pattern=r"^[A-Z0-9]{2}$")
    sentences: Annotated[list[NmeaSentence], Field(min_length=1)] = [
        "GGA", "RMC", "VTG", "HDT", "GST"]
    max_rate_hz: float = Field(10.0, gt=0.0, le=100.0)
    lost_policy: Literal["silent", "invalid"] = "silent"
    utc_offset_s: float = 0.0


class ImageStreamConfig(_Model):
    """Camera images in a file for people (``--mcap``, ``--ros2-bag``): JPEG, every n-th
    processed frame, the longer side capped (pixel annotations scaled alike)."""

    enabled: bool = True
    every_n_frames: int = Field(5, ge=1, le=100000)
    max_side_px: int = Field(640, ge=32, le=16384)
    jpeg_quality: int = Field(75, ge=1, le=100)


class McapOutput(_Model):
    """What ``--mcap FILE`` (vispos run, vispos replay) writes: docs/foxglove.md."""

    images: ImageStreamConfig = ImageStreamConfig()
    compression: Literal["zstd", "lz4", "none"] = "zstd"


class Ros2BagOutput(_Model):
    """What ``--ros2-bag DIR`` (vispos run, vispos replay) writes: docs/foxglove.md."""

    images: ImageStreamConfig = ImageStreamConfig()
    map_frame: str = Field("map", pattern=r"^[A-Za-z_][A-Za-z0-9_/]*$")
    base_frame: str = Field("base_link", pattern=r"^[A-Za-z_][A-Za-z0-9_/]*$")


class LiveViewOutput(_Model):
    """The Foxglove WebSocket server of ``vispos run --live-view`` (the MCAP's channels, live):
    docs/foxglove.md. Images: every ``images.every_n_frames``-th frame, at most
    ``max_image_rate_hz`` per second (wall clock), encoded off the vision thread; one
    that finds the encoder busy replaces the waiting one (counted as dropped)."""

    enabled: bool = False
    host: str = "127.0.0.1"  # 0.0.0.0: every interface
    port: int = Field(8765, ge=0, le=65535)  # 0: any free port (printed at start)
    images: ImageStreamConfig = ImageStreamConfig()
    max_image_rate_hz: float = Field(5.0, gt=0.0, le=1000.0)
    backlog_messages: int = Field(256, ge=16, le=100000)  # per viewer; oldest dropped beyond
    wait_for_viewer_s: float = Field(0.0, ge=0.0, le=3600.0)  # hold the first frame (s)

    @field_validator("host")
    @classmethod
    def _host(cls, v: str) -> str:
        import ipaddress
        import re

        try:
            ipaddress.ip_address(v)
            return v
        except ValueError:
            pass
        label = r"[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?"
        if not re.fullmatch(rf"{label}(\.{label})*", v):
            raise ValueError(f"must be an IP address (127.0.0.1: this machine only, 0.0.0.0: every "
                             f"interface, ::1) or a host name, got {v!r}")
        return v


class OutputsConfig(_Model):
    mavlink: MavlinkOutput = MavlinkOutput()
    nmea: NmeaOutput = NmeaOutput()
    mcap: McapOutput = McapOutput()
    ros2_bag: Ros2BagOutput = Ros2BagOutput()
    live_view: LiveViewOutput = LiveViewOutput()


class Config(_Model):
    cameras: CamerasConfig
    stereo: StereoConfig | None = None
    mount: MountConfig
    aruco: ArucoConfig = ArucoConfig()
    checks: ChecksConfig = ChecksConfig()
    tracking: TrackingConfig = TrackingConfig()
    learned_detector: LearnedDetectorConfig = LearnedDetectorConfig()
    markers: Annotated[list[MarkerConfig], Field(min_length=1)]
    datum: DatumConfig
    filter: FilterConfig = FilterConfig()
    outputs: OutputsConfig = OutputsConfig()
    daemon: DaemonConfig | None = None  # only `vispos daemon` reads it (daemon_config.py)

    @model_validator(mode="after")
    def _consistency(self) -> Config:
        ids = [m.id for m in self.markers]
        if len(set(ids)) != len(ids):
            raise ValueError(f"markers: ids must be unique, got {ids}")
        n_dict = dictionary_size(self.aruco.dictionary)
        outside = [i for i in ids if not 0 <= i < n_dict]
        if outside:
            raise ValueError(f"markers: ids {outside} are outside aruco.dictionary "
                             f"{self.aruco.dictionary} (allowed 0..{n_dict - 1})")
        if self.cameras.right is not None and self.stereo is None:
            raise ValueError("stereo: required when cameras.right is given")
        return self

    @property
    def is_stereo(self) -> bool:
        return self.cameras.right is not None


def format_validation_error(err: ValidationError, what: str, source: str) -> str:
    """One line naming each bad key's path and what is allowed (configs, scenarios)."""
    lines = []
    for e in err.errors():
        path = ".".join(str(p) for p in e["loc"]) or "(top level)"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = "unknown key"
        elif e["type"] == "missing":
            msg = "required key missing"
        elif e["type"] == "literal_error":
            msg = f"{msg} (got {e.get('input')!r})"
        lines.append(f"{path}: {msg}")
    return f"invalid {what} {source}: " + "; ".join(lines)


def validate_mapping(model: type[BaseModel], data: object, what: str, source: str,
                     error: type[Exception]):
    """``model`` validated from a plain mapping (a loaded YAML or JSON document), raising
    ``error`` with one line naming the source and, for a bad value, the key's path and what is
    allowed (:func:`format_validation_error`). For the config, scenarios and missions."""
    if not isinstance(data, dict):
        raise error(f"invalid {what} {source}: expected a mapping at the top level")
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise error(format_validation_error(exc, what, source)) from None


def config_from_dict(data: object, source: str = "<dict>") -> Config:
    """Validate a plain mapping into a Config, raising ConfigError."""
    return validate_mapping(Config, data, "config", source, ConfigError)


def parse_overrides(items: list[str]) -> dict[str, object]:
    """``["filter.heave_sigma_m=0.02", ...]`` -> ``{"filter.heave_sigma_m": 0.02}`` (values read
    as YAML: numbers, true/false, lists); ConfigError for an item without ``KEY=``."""
    out: dict[str, object] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE, e.g. filter.heave_sigma_m=0.02")
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise ConfigError(f"--set {item!r}: the value is not YAML ({exc})") from None
    return out


def config_with_overrides(cfg: Config, overrides: dict[str, object], source: str = "overrides") -> Config:
    """A copy of ``cfg`` with dotted keys replaced (``{"filter.heave_sigma_m": 0.02}``),
    validated like a config file: an unknown key or a bad value raises ConfigError naming
    the key and what is allowed."""
    return config_from_dict(with_dotted_keys(cfg.model_dump(), overrides, source, ConfigError), source)


def with_dotted_keys(data: dict, overrides: dict[str, object], source: str,
                     error: type[Exception]) -> dict:
    """``data`` (a model's dump, changed in place and returned) with the dotted keys of
    ``overrides`` replaced; ``error`` naming the key and the keys there are for one that
    does not exist. The caller validates the result."""
    for key, value in overrides.items():
        node = data
        parts = key.split(".")
        for i, p in enumerate(parts):
            if not isinstance(node, dict) or p not in node:
                have = ", ".join(sorted(node)) if isinstance(node, dict) else "(not a section)"
                raise error(f"invalid {source}: {'.'.join(parts[:i + 1])}: unknown key "
                            f"(have: {have})")
            if i == len(parts) - 1:
                node[p] = value
            else:
                node = node[p]
    return data


def load_config(path: str | Path) -> Config:
    """Load a YAML config, or a ``rig.json`` recording description."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config {p}: {exc.strerror}") from None
    if p.suffix == ".json":
        # here, not at the top: vispos.rig_json builds on this module's models
        from vispos.rig_json import config_from_rig_json

        try:
            return config_from_rig_json(json.loads(text), source=str(p))
        except json.JSONDecodeError as exc:
            raise ConfigError(f"invalid JSON in {p}: {exc}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError(f"invalid YAML in {p}: {exc}".replace("\n", " ")) from None
    return config_from_dict(data, source=str(p))


def builtin_config_path(name: str) -> Path:
    """Path of a packaged example config (``thesis``, ``sample_quay``)."""
    ref = resources.files("vispos.config_examples") / f"{name}.yaml"
    if not ref.is_file():
        raise ConfigError(f"no built-in config named {name!r}")
    return Path(str(ref))
