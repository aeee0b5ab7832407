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

from importlib import resources
from pathlib import Path
from typing import Annotated

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, model_validator

from vispos.config import Config, builtin_config_path, format_validation_error, load_config
from vispos.errors import ConfigError, ScenarioError


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Waypoint(_Model):
    """Pose of the body origin at a time; the vessel passes through it."""

    t_s: float = Field(ge=0.0)
    north_m: float
    east_m: float
    yaw_deg: float  # heading, clockwise from north; not wrapped (give 370, not 10, to keep turning)


class TrajectoryConfig(_Model):
    """Smooth path through the waypoints (monotone cubic Hermite per axis: no overshoot,
    continuous speed; a repeated position is a pause)."""

    waypoints: Annotated[list[Waypoint], Field(min_length=1)]
    down_m: float = Field(0.0, ge=-5.0, le=5.0)  # mean down of the body origin (0 = at the water line)

    @model_validator(mode="after")
    def _increasing(self) -> TrajectoryConfig:
        ts = [w.t_s for w in self.waypoints]
        if any(b <= a for a, b in zip(ts, ts[1:], strict=False)):
            raise ValueError(f"trajectory.waypoints: t_s must be strictly increasing, got {ts}")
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


class SceneConfig(_Model):
    """The quay: a vertical wall in the plane north = 0 (facing south) standing on the
    water surface down = 0, sky above; markers are printed sheets on it."""

    wall_height_m: float = Field(2.5, gt=0.0, le=50.0)  # the wall top is at down = -wall_height_m
    wall_east_m: Annotated[list[float], Field(min_length=2, max_length=2)] = [-30.0, 30.0]
    texel_m: float = Field(0.004, ge=0.001, le=0.05)  # finest wall-texture resolution
    quiet_zone_cells: float = Field(1.0, ge=1.0, le=5.0)  # white margin around each marker, in marker cells
    marker_supersample: int = Field(4, ge=2, le=8)  # n x n sub-pixel rays per marker pixel (N-rooks pattern)

    @model_validator(mode="after")
    def _extent(self) -> SceneConfig:
        lo, hi = self.wall_east_m
        if not hi > lo:
            raise ValueError("scene.wall_east_m: must be [min, max] with max > min")
        if (hi - lo) / self.texel_m > 30000:
            raise ValueError("scene.wall_east_m / scene.texel_m: at most 30000 texels across")
        return self


class PhotometricConfig(_Model):
    """Linear sensor: DN = gain(t) * vignetting * albedo * white_dn + noise."""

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


class ReflectionsConfig(_Model):
    """Mirror images of the quay in the water."""

    enabled: bool = True
    reflectance: float = Field(0.35, ge=0.0, le=1.0)  # fraction of the mirrored radiance
    ripple_rad: float = Field(0.006, ge=0.0, le=0.2)  # rms slope of the water surface
    ripple_scale_m: float = Field(0.4, gt=0.0, le=50.0)  # ripple wavelength
    ripple_speed_mps: float = Field(0.3, ge=0.0, le=10.0)  # drift of the ripple pattern


class StereoTimingConfig(_Model):
    right_time_offset_s: float = Field(0.0, ge=-1.0, le=1.0)  # t_right - t_left (stereo skew)


class AttitudeConfig(_Model):
    """The autopilot's ATTITUDE stream (``attitude.csv``), with its own errors."""

    enabled: bool = True
    rate_hz: float = Field(20.0, gt=0.0, le=1000.0)
    tilt_noise_deg: float = Field(0.2, ge=0.0, le=10.0)  # roll/pitch white noise, 1 sigma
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
    if not isinstance(data, dict):
        raise ScenarioError(f"invalid scenario {source}: expected a mapping at the top level")
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ScenarioError(format_validation_error(exc, "scenario", source)) from None
    sc._base_dir = base_dir
    sc._source = source
    return sc


def builtin_scenario_path(name: str) -> Path:
    """Path of a packaged scenario (``thesis``, ``short``)."""
    ref = resources.files("vispos.simulator.scenarios") / f"{name}.yaml"
    if not ref.is_file():
        raise ScenarioError(f"no built-in scenario named {name!r} (have: {', '.join(builtin_scenarios())})")
    return Path(str(ref))


def builtin_scenarios() -> list[str]:
    root = resources.files("vispos.simulator.scenarios")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def load_scenario(name_or_path: str | Path) -> Scenario:
    """Load a built-in scenario by name (``thesis``, ``short``) or a scenario YAML file."""
    s = str(name_or_path)
    if isinstance(name_or_path, Path) or s.endswith((".yaml", ".yml")) or "/" in s:
        p = Path(s).expanduser()
    else:
        p = builtin_scenario_path(s)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ScenarioError(f"cannot read scenario {p}: {exc.strerror}") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ScenarioError(f"invalid YAML in {p}: {exc}".replace("\n", " ")) from None
    return scenario_from_dict(data, source=str(p), base_dir=p.parent)
