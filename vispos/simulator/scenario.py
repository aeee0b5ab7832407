"""The simulator's scenario: one validated YAML data file (STYLE.md principle 7).

A scenario says which rig to simulate (a built-in config name or a config
path), how the vessel moves (waypoints of the body origin plus wave motion),
how the images look (photometry, water reflections) and what the autopilot
reports (``attitude.csv``). Every key is documented with its default in
``vispos/simulator/scenarios/thesis.yaml``.

Times in the trajectory are seconds after the start of the scenario; the
recording's capture clock starts at ``t0_s``. Any wrong key, type or value
raises :class:`~vispos.errors.ScenarioError` naming the key's path and what
is allowed.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, model_validator

from vispos.config import (
    Config,
    builtin_config_path,
    load_config,
    validate_mapping,
    with_dotted_keys,
)
from vispos.errors import ConfigError, ScenarioError


class _Model(BaseModel):
    # allow_inf_nan: a NaN or inf in a config is a typo or a damaged file, never a setting
    # (a NaN rotation or camera matrix passed every other check and made every fix NaN)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class Waypoint(_Model):
    """Pose of the body origin at a time; the vessel passes through it."""

    t_s: float = Field(ge=0.0)
    north_m: float
    east_m: float
    yaw_deg: float  # heading, clockwise from north; not wrapped (give 370, not 10, to keep turning)
    # true: the vessel jumps here at t_s (a "teleport": it is somewhere else after a stall);
    # before t_s it holds still at the previous waypoint
    teleport: bool = False


class TrajectoryConfig(_Model):
    """Smooth path through the waypoints (monotone cubic Hermite per axis: no overshoot,
    continuous speed; a repeated position is a pause)."""

    waypoints: Annotated[list[Waypoint], Field(min_length=1)]
    down_m: float = Field(0.0, ge=-5.0, le=5.0)  # mean down of the body origin (0 = at the water line)
    # what waypoint yaw_deg is the heading of: "body" (the body x axis) or "left_camera" (the left
    # camera's optical axis, levelled): with left_camera one scene aims the cameras the same way on
    # any rig, whatever the mount's yaw in the body
    heading_of: Literal["body", "left_camera"] = "body"

    @model_validator(mode="after")
    def _increasing(self) -> TrajectoryConfig:
        ts = [w.t_s for w in self.waypoints]
        if any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
            raise ValueError(f"trajectory.waypoints: t_s must be strictly increasing, got {ts}")
        if self.waypoints[0].teleport:
            raise ValueError("trajectory.waypoints: the first waypoint cannot be a teleport")
        return self


class Sinusoid(_Model):
    """One wave component ``amplitude * sin(2 pi t / period_s + phase)``; the phase is
    drawn from the scenario seed. The amplitude's unit is in the parent key."""

    amplitude: float = Field(ge=0.0)
    period_s: float = Field(gt=0.0, le=1000.0)


class WavesConfig(_Model):
    roll_deg: list[Sinusoid] = []
    pitch_deg: list[Sinusoid] = []
    yaw_deg: list[Sinusoid] = []
    heave_m: list[Sinusoid] = []

    def filter_sea_state(self) -> dict[str, float]:
        """The filter's hull prior matched to these waves: ``heave_sigma_m`` the heave's RMS
        (m), ``tilt_sigma_rad`` the larger of the roll and pitch RMS (rad); the RMS of a sum
        of sinusoids is sqrt(sum amplitude^2 / 2). What a user who knew the sea state would
        configure (the defaults assume rougher water); a component with no waves keeps a
        floor of 1 mm / 0.1 deg so the prior stays proper."""
        def rms(w: list[Sinusoid]) -> float:
            return math.sqrt(sum(c.amplitude ** 2 for c in w) / 2.0)
        return {"heave_sigma_m": max(rms(self.heave_m), 1e-3),
                "tilt_sigma_rad": math.radians(max(rms(self.roll_deg), rms(self.pitch_deg), 0.1))}


class SceneConfig(_Model):
    """The quay: a vertical wall in the plane north = 0 (facing south) standing on the
    water surface down = 0, sky above; markers are printed sheets on it."""

    wall_height_m: float = Field(2.5, gt=0.0, le=50.0)  # the wall top is at down = -wall_height_m
    wall_east_m: Annotated[list[float], Field(min_length=2, max_length=2)] = [-30.0, 30.0]
    texel_m: float = Field(0.004, ge=0.001, le=0.05)  # finest wall-texture resolution
    quiet_zone_cells: float = Field(1.0, ge=1.0, le=5.0)  # white margin around each marker, in marker cells
    marker_supersample: int = Field(4, ge=2, le=8)  # n x n sub-pixel rays per marker pixel (N-rooks pattern)
    # wall, sky and water are rendered at this fraction of the image resolution and upsampled
    # (markers, occluders: always at full resolution); 0.5 renders ~3x faster (short test scenes)
    background_scale: float = Field(1.0, ge=0.25, le=1.0)

    @model_validator(mode="after")
    def _extent(self) -> SceneConfig:
        lo, hi = self.wall_east_m
        if not hi > lo:
            raise ValueError("scene.wall_east_m: must be [min, max] with max > min")
        if (hi - lo) / self.texel_m > 30000:
            raise ValueError("scene.wall_east_m / scene.texel_m: at most 30000 texels across")
        return self


class PhotometricConfig(_Model):
    """Linear sensor: DN = gain(t) * vignetting * albedo * white_dn + noise (then ``gamma``'s
    encoding, linear by default)."""

    white_dn: float = Field(215.0, gt=0.0, le=255.0)  # DN of an albedo-1 surface at gain 1
    gain_variation: list[Sinusoid] = []  # relative gain changes over time (amplitude 0.1 = +-10 %)
    right_gain: float = Field(0.96, gt=0.0, le=2.0)  # right camera exposure relative to left
    noise_sigma_dn: float = Field(2.0, ge=0.0, le=50.0)  # Gaussian read noise, 1 sigma
    # photon shot noise: variance (DN^2) per DN of signal = 1 / (electrons per DN)
    shot_noise_dn: float = Field(0.0, ge=0.0, le=5.0)
    vignetting: float = Field(0.25, ge=0.0, le=0.9)  # relative fall-off at the image corner
    blur_sigma_px: float = Field(0.5, ge=0.0, le=3.0)  # optical blur (Gaussian)
    sky_albedo: float = Field(1.05, ge=0.0, le=2.0)
    wall_albedo: float = Field(0.42, ge=0.0, le=1.0)  # mean of the concrete texture
    water_albedo: float = Field(0.10, ge=0.0, le=1.0)
    paper_albedo: float = Field(0.85, ge=0.0, le=1.0)  # marker white and quiet zone
    ink_albedo: float = Field(0.05, ge=0.0, le=1.0)  # marker black
    # motion blur: each image integrates the scene over this exposure, centred on its capture time,
    # sampled at exposure_samples instants (0 = an instantaneous shutter)
    exposure_s: float = Field(0.0, ge=0.0, le=0.2)
    exposure_samples: int = Field(5, ge=2, le=16)
    # the encoding of the 8-bit image after the noise: DN = 255 (linear DN / 255)^(1 / gamma);
    # 1 = linear (our default), 2.2 ~ sRGB, as most renderers and many cameras write it
    gamma: float = Field(1.0, ge=0.2, le=5.0)


class Window(_Model):
    """A time window [t_s, until_s) in seconds after the start of the scenario."""

    t_s: float = Field(0.0, ge=0.0)
    until_s: float = Field(1.0e9, gt=0.0)

    @model_validator(mode="after")
    def _ordered(self):
        if not self.until_s > self.t_s:
            raise ValueError(f"until_s ({self.until_s}) must be greater than t_s ({self.t_s})")
        return self

    def active(self, t_rel_s: float) -> bool:
        return self.t_s <= t_rel_s < self.until_s


class GlareConfig(Window):
    """Veiling glare (sun in the lens, glint off the water): an additive bright blob of
    ``peak_dn`` at image position (u_frac, v_frac) x (width, height), Gaussian of 1-sigma radius
    ``radius_frac`` x width, drifting by ``drift_frac_per_s`` (u, v) per second; saturates at 255."""

    camera: Literal["both", "left", "right"] = "both"
    u_frac: float = Field(0.5, ge=-1.0, le=2.0)
    v_frac: float = Field(0.5, ge=-1.0, le=2.0)
    radius_frac: float = Field(0.15, gt=0.0, le=2.0)
    peak_dn: float = Field(150.0, ge=0.0, le=1000.0)
    drift_frac_per_s: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.0, 0.0]


class ReflectionsConfig(_Model):
    """Mirror images of the quay in the water."""

    enabled: bool = True
    reflectance: float = Field(0.35, ge=0.0, le=1.0)  # fraction of the mirrored radiance
    ripple_rad: float = Field(0.006, ge=0.0, le=0.2)  # rms slope of the water surface
    ripple_scale_m: float = Field(0.4, gt=0.0, le=50.0)  # ripple wavelength
    ripple_speed_mps: float = Field(0.3, ge=0.0, le=10.0)  # drift of the ripple pattern


class StereoTimingConfig(_Model):
    right_time_offset_s: float = Field(0.0, ge=-1.0, le=1.0)  # t_right - t_left (stereo skew)


class ExtraMarker(_Model):
    """A printed marker on the quay that is not the surveyed one: a *phantom* (a second
    physical copy of a mapped id, same size, somewhere else) or a *decoy* (an id the map does
    not have, or a mapped id printed at the wrong size)."""

    id: int = Field(ge=0)  # ArUco id in the rig's dictionary
    center_ned_m: Annotated[list[float], Field(min_length=3, max_length=3)]
    facing_deg: float = 180.0  # azimuth of its outward normal, clockwise from north
    size_m: float | None = Field(None, gt=0.0, le=5.0)  # default: the mapped size of this id
    size_scale: float = Field(1.0, gt=0.0, le=10.0)  # multiplies the size (a decoy of the wrong size)


class Occluder(Window):
    """A flat panel parallel to the wall, in front of it (a fender, a person, a moored boat's
    hull), hiding what is behind it during its time window. ``center_ned_m`` north must be < 0."""

    center_ned_m: Annotated[list[float], Field(min_length=3, max_length=3)]
    width_m: float = Field(gt=0.0, le=50.0)
    height_m: float = Field(gt=0.0, le=50.0)
    albedo: float = Field(0.2, ge=0.0, le=1.0)

    @model_validator(mode="after")
    def _in_front(self):
        if not self.center_ned_m[0] < 0.0:
            raise ValueError("center_ned_m: north must be < 0 (in front of the wall)")
        return self


TIMING_KINDS = ("drop", "drop_right", "skew", "skew_unstamped", "duplicate", "swap", "stamp_jump")


class TimingEvent(Window):
    """A fault of the capture/delivery timing, applied to the frames whose nominal capture time
    lies in [t_s, until_s) (every ``every``-th of them, counting from the first):

    * ``drop``: the frames never arrive (index gaps in frames.csv); a long drop is a stall.
    * ``drop_right``: the right image is missing (a mono frame).
    * ``skew``: the right image is captured ``offset_s`` after the left (a free-running or
      dropped trigger); its timestamp says so (frames.csv holds true capture times).
    * ``skew_unstamped``: the same skew, but the right image is stamped with the left's time (a
      driver that stamps the pair once): only the images show it.
    * ``duplicate``: the frame is delivered twice (same images, same timestamps).
    * ``swap``: the frame is delivered after the next one (non-monotonic timestamps).
    * ``stamp_jump``: both timestamps are off by ``offset_s`` (a clock glitch); the images are
      of the true capture time.
    """

    kind: Literal["drop", "drop_right", "skew", "skew_unstamped", "duplicate", "swap", "stamp_jump"]
    every: int = Field(1, ge=1, le=1000)
    offset_s: float = Field(0.0, ge=-100.0, le=100.0)

    @model_validator(mode="after")
    def _offset(self):
        if self.kind in ("skew", "skew_unstamped", "stamp_jump") and self.offset_s == 0.0:
            raise ValueError(f"offset_s: a {self.kind} needs a non-zero offset_s")
        if self.kind in ("skew", "skew_unstamped") and abs(self.offset_s) > 1.0:
            raise ValueError("offset_s: a skew must be within +-1 s")
        return self


class FaultsConfig(_Model):
    """Faults injected into the scene and the frame stream (issue 3). Default: none."""

    extra_markers: list[ExtraMarker] = []
    occluders: list[Occluder] = []
    glare: list[GlareConfig] = []
    timing: list[TimingEvent] = []


class AttitudeConfig(_Model):
    """The autopilot's ATTITUDE stream (``attitude.csv``), with its own errors."""

    enabled: bool = True
    rate_hz: float = Field(20.0, gt=0.0, le=1000.0)
    tilt_noise_deg: float = Field(0.2, ge=0.0, le=10.0)  # roll/pitch white noise, 1 sigma
    # constant roll, pitch error (an autopilot board not levelled to the cameras)
    tilt_bias_deg: Annotated[list[float], Field(min_length=2, max_length=2)] = [0.0, 0.0]
    rate_noise_degps: float = Field(0.05, ge=0.0, le=10.0)  # gyro white noise, 1 sigma
    gyro_bias_degps: Annotated[list[float], Field(min_length=3, max_length=3)] = [0.03, -0.02, 0.05]
    compass_offset_deg: float = Field(3.0, ge=-180.0, le=180.0)  # constant compass error (steel quay)
    compass_noise_deg: float = Field(0.3, ge=0.0, le=20.0)


class Scenario(_Model):
    """A complete simulation: rig, motion, scene, sensors."""

    config: str = "thesis"  # built-in config name, or a config path relative to the scenario file
    seed: int = Field(0, ge=0)
    fps: float = Field(5.0, gt=0.0, le=200.0)
    t0_s: float = Field(1000.0, ge=0.0)  # capture-clock time of the first frame
    duration_s: float = Field(gt=0.0, le=3600.0)
    trajectory: TrajectoryConfig
    waves: WavesConfig = WavesConfig()
    scene: SceneConfig = SceneConfig()
    photometric: PhotometricConfig = PhotometricConfig()
    reflections: ReflectionsConfig = ReflectionsConfig()
    stereo: StereoTimingConfig = StereoTimingConfig()
    attitude: AttitudeConfig = AttitudeConfig()
    faults: FaultsConfig = FaultsConfig()

    _base_dir: Path | None = PrivateAttr(default=None)
    _source: str = PrivateAttr(default="<dict>")

    @property
    def n_frames(self) -> int:
        """Frames at ``t0_s + i / fps`` for ``0 <= i / fps < duration_s``."""
        return max(1, int(self.duration_s * self.fps - 1e-9) + 1)

    @property
    def source(self) -> str:
        return self._source

    def frame_time_s(self, index: int) -> float:
        return self.t0_s + index / self.fps

    def config_path(self) -> Path:
        """Where the rig config comes from (built-in name or path)."""
        if _is_builtin_name(self.config):
            return builtin_config_path(self.config)
        p = Path(self.config).expanduser()
        if not p.is_absolute() and self._base_dir is not None:
            p = self._base_dir / p
        return p

    def load_rig_config(self) -> Config:
        """The rig :class:`~vispos.config.Config` this scenario simulates."""
        try:
            return load_config(self.config_path())
        except ConfigError as exc:
            raise ScenarioError(f"invalid scenario {self._source}: config: {exc}") from None

    def portable_dump(self) -> dict:
        """Plain mapping of this scenario with ``config`` made absolute where it is a path,
        so a copy stored elsewhere (in a recording) still loads."""
        data = self.model_dump(mode="json")
        if not _is_builtin_name(self.config):
            data["config"] = str(self.config_path().resolve())
        return data


def _is_builtin_name(s: str) -> bool:
    return not any(c in s for c in "/\\.")


def scenario_from_dict(data: object, source: str = "<dict>", base_dir: Path | None = None) -> Scenario:
    """Validate a plain mapping into a Scenario, raising ScenarioError."""
    sc = validate_mapping(Scenario, data, "scenario", source, ScenarioError)
    sc._base_dir = base_dir
    sc._source = source
    return sc


def scenario_with_overrides(sc: Scenario, overrides: dict[str, object],
                            source: str = "overrides") -> Scenario:
    """A copy of ``sc`` with dotted keys replaced (``{"photometric.blur_sigma_px": 1.0}``),
    validated like a scenario file: an unknown key or a bad value raises ScenarioError
    naming the key and what is allowed."""
    data = with_dotted_keys(sc.model_dump(), overrides, source, ScenarioError)
    return scenario_from_dict(data, source=f"{sc._source} with {source}", base_dir=sc._base_dir)


def builtin_scenario_path(name: str) -> Path:
    """Path of a packaged scenario (``thesis``, ``short``, the ``fault_*`` scenes)."""
    ref = resources.files("vispos.simulator.scenarios") / f"{name}.yaml"
    if not ref.is_file():
        raise ScenarioError(f"no built-in scenario named {name!r} (have: {', '.join(builtin_scenarios())})")
    return Path(str(ref))


def builtin_scenarios() -> list[str]:
    root = resources.files("vispos.simulator.scenarios")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def _scenario_path(name_or_path: str | Path, base_dir: Path | None = None) -> Path:
    s = str(name_or_path)
    if isinstance(name_or_path, Path) or s.endswith((".yaml", ".yml")) or "/" in s:
        p = Path(s).expanduser()
        if not p.is_absolute() and base_dir is not None:
            p = base_dir / p
        return p
    return builtin_scenario_path(s)


def deep_merge(base: dict, over: dict) -> dict:
    """``over`` laid onto ``base``: mappings merge key by key, anything else (lists too) replaces."""
    out = dict(base)
    for k, v in over.items():
        out[k] = deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _raw_scenario(p: Path, depth: int = 0) -> dict:
    """The mapping of a scenario file with its ``extends`` chain resolved. A scenario may say
    ``extends: NAME|FILE`` (a built-in name or a path relative to it): it is that scenario with
    this file's keys laid over it (mappings merged, lists replaced). ``config`` paths stay
    relative to the file that gives them."""
    try:
        text = p.read_text()
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {p}: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ScenarioError(f"invalid YAML in {p}: {exc}".replace("\n", " ")) from None
    if not isinstance(data, dict):
        raise ScenarioError(f"invalid scenario {p}: expected a mapping at the top level")
    if "config" in data and isinstance(data["config"], str) and not _is_builtin_name(data["config"]):
        cp = Path(data["config"]).expanduser()
        data["config"] = str(cp if cp.is_absolute() else (p.parent / cp).resolve())
    if "extends" not in data:
        return data
    base = data.pop("extends")
    if not isinstance(base, str):
        raise ScenarioError(f"invalid scenario {p}: extends: expected a scenario name or path")
    if depth >= 8:
        raise ScenarioError(f"invalid scenario {p}: extends: chain longer than 8 (a loop?)")
    return deep_merge(_raw_scenario(_scenario_path(base, p.parent), depth + 1), data)


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name (``thesis``, ``short``, ``fault_phantom``, ...) or a
    scenario YAML file (which may ``extends:`` another)."""
    p = _scenario_path(name_or_path)
    return scenario_from_dict(_raw_scenario(p), source=str(p), base_dir=p.parent)
