"""A closed-loop docking mission as data: one validated YAML file (STYLE.md principle 7).

A mission says which scene the cameras see (a simulator scenario: rig, quay, markers,
waves, lighting; its trajectory is not used, the autopilot moves the boat), where the
boat starts, the GUIDED position targets the harness sends one leg after another, and
how the loop renders and paces. Every key is documented with its default in
``vispos/sitl/missions/dock_15m.yaml``.

Frames: positions are the body origin in the dock frame (NED metres from the config's
datum). The harness gives the autopilot SET_GPS_GLOBAL_ORIGIN at the datum, so the
autopilot's local NED is the dock frame and a target's ``north_m, east_m`` go out
unchanged in SET_POSITION_TARGET_LOCAL_NED. Headings are degrees clockwise from north.

Any wrong key, type or value raises :class:`MissionError` naming the key's path.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, PrivateAttr, model_validator

from vispos.config import MarkerConfig, validate_mapping
from vispos.errors import VisposError


class MissionError(VisposError):
    """A mission file is invalid (the message names the key) or cannot be read."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class StartPose(_Model):
    """Where the boat is when the mission starts (SITL: ``--home``, see
    :func:`vispos.sitl.geo.home_argument`; the fake autopilot: its initial state)."""

    north_m: float = Field(le=-0.5)  # in front of (south of) the quay wall at north = 0
    east_m: float = 0.0
    yaw_deg: float = 0.0  # 0: facing the wall (north)


class Leg(_Model):
    """One GUIDED position target. The leg is reached when the autopilot's own position
    (LOCAL_POSITION_NED: what a user's mission logic can see, not the truth) is within
    ``arrive_radius_m`` of the target; then it is held ``hold_s`` seconds. ``timeout_s``
    after its start the harness moves on regardless (the result says so). A hold leg's
    berth error is scored from ``settle_s`` after the hold opens: until then the boat is
    still closing on the target from ``arrive_radius_m`` (the hold's first frame is that
    far off by construction), reported apart as the berth entry."""

    name: str = Field(min_length=1, max_length=40)
    # approach: cross-track error is scored along the line from where the leg started;
    # hold: berth error is scored (truth against the target) while holding; leave: scored
    # for gaps only (the markers may leave the view)
    phase: Literal["approach", "hold", "leave"]
    north_m: float = Field(le=-0.3)
    east_m: float
    speed_mps: float = Field(0.5, gt=0.0, le=5.0)  # MAV_CMD_DO_CHANGE_SPEED at the leg's start
    reverse: bool = False  # MAV_CMD_DO_SET_REVERSE: back out, cameras still on the quay
    arrive_radius_m: float = Field(0.15, gt=0.0, le=10.0)
    hold_s: float = Field(0.0, ge=0.0, le=3600.0)
    settle_s: float = Field(0.0, ge=0.0, le=600.0)
    timeout_s: float = Field(120.0, gt=0.0, le=3600.0)

    @model_validator(mode="after")
    def _settles_within_the_hold(self) -> Leg:
        if self.settle_s > 0.0 and (self.phase != "hold" or self.settle_s >= self.hold_s):
            raise ValueError(f"settle_s {self.settle_s:g}: only on a hold leg, and shorter than "
                             f"its hold_s ({self.hold_s:g})")
        return self


class RenderSettings(_Model):
    """The loop's render cost (docs/closed_loop.md, "Frame rate"): overrides of the
    scenario's ``scene`` keys; None keeps the scenario's."""

    marker_supersample: int | None = Field(None, ge=2, le=8)
    background_scale: float | None = Field(None, ge=0.25, le=1.0)


class LinkSettings(_Model):
    """What the harness asks of the autopilot link."""

    # where the true pose comes from: "simstate" (ArduPilot SITL's SIMSTATE, lat/lng in
    # degE7), "sim_state" (SIM_STATE; its lat_int/lon_int when present, else the float32
    # degrees, ~0.4 m steps at 63 deg N), or "local_position" (LOCAL_POSITION_NED + ATTITUDE:
    # the autopilot's own estimate, NOT truth: closing the loop through it only checks
    # self-consistency; every result is then marked "truth: autopilot estimate")
    truth: Literal["simstate", "sim_state", "local_position"] = "simstate"
    stream_rate_hz: float = Field(25.0, ge=5.0, le=200.0)  # MAV_CMD_SET_MESSAGE_INTERVAL rate
    target_period_s: float = Field(1.0, gt=0.0, le=10.0)  # the current target is resent this often
    gcs_system_id: int = Field(255, ge=1, le=255)  # the harness's mission commands come from this
    start_timeout_s: float = Field(30.0, gt=0.0, le=600.0)  # wall seconds to hear the autopilot
    arm: bool = True  # send GUIDED mode + arm at the start
    guided_mode: int = Field(15, ge=0, le=255)  # HEARTBEAT custom_mode of GUIDED (ArduPilot Rover: 15)


class RefuseSettings(_Model):
    """When the harness stops instead of letting the autopilot drive on a track we do not
    believe (the honest end of a run from too far out, or after vision is lost)."""

    # autopilot seconds from the first frame for our status to be ok for 2 s (then GUIDED +
    # arm); past it the run ends "refused", never armed
    wait_ok_s: float = Field(60.0, gt=0.0, le=3600.0)
    # once under way, no estimate sent to the autopilot this long (autopilot s of capture
    # time: our status not ok, or ok but every fix of the frames refused, a prediction the
    # bridge withholds): the autopilot is put in ``hold_mode`` and the run ends "refused"
    # (EKF3 would otherwise dead-reckon on and the autopilot drive on a frozen position, in
    # SITL up to 2.5 m/s within 2 s); null: drive on
    silent_s: float | None = Field(1.0, gt=0.0, le=600.0)
    hold_mode: int = Field(4, ge=0, le=255)  # HEARTBEAT custom_mode of HOLD (ArduPilot Rover: 4)


class Mission(_Model):
    """A complete closed-loop run."""

    scenario: str = "thesis"  # built-in scenario name or a path relative to this file
    waves: bool = True  # false: calm water (the scenario's waves are dropped)
    # true: the filter fuses the autopilot's ATTITUDE (with the scenario's waves added: SITL's
    # physics has none); false: vision only
    use_autopilot_attitude: bool = True
    fps: float = Field(5.0, ge=1.0, le=30.0)  # camera frames per second of autopilot time
    start: StartPose
    legs: Annotated[list[Leg], Field(min_length=1)]
    # the berth's surveyed marker map (config ``markers`` keys): replaces the scenario's rig
    # config's map, in the scene rendered and in the pipeline's config alike; null: the rig's
    markers: list[MarkerConfig] | None = Field(None, min_length=1)
    render: RenderSettings = RenderSettings()
    link: LinkSettings = LinkSettings()
    refuse: RefuseSettings = RefuseSettings()
    # after the last leg ends, the run goes on this long (s), then stops
    tail_s: float = Field(2.0, ge=0.0, le=600.0)

    _base_dir: Path | None = PrivateAttr(default=None)
    _source: str = PrivateAttr(default="<dict>")

    @model_validator(mode="after")
    def _names(self) -> Mission:
        names = [leg.name for leg in self.legs]
        if len(set(names)) != len(names):
            raise ValueError(f"legs: names must be unique, got {names}")
        return self

    @property
    def source(self) -> str:
        return self._source

    @property
    def base_dir(self) -> Path | None:
        return self._base_dir

    def berth(self) -> Leg | None:
        """The first hold leg: its target is the berth."""
        return next((leg for leg in self.legs if leg.phase == "hold"), None)

    def nominal_duration_s(self) -> float:
        """A rough length of the run (s): every leg at its speed plus its hold (for docs)."""
        n, e, total = self.start.north_m, self.start.east_m, 0.0
        for leg in self.legs:
            total += math.hypot(leg.north_m - n, leg.east_m - e) / leg.speed_mps + leg.hold_s
            n, e = leg.north_m, leg.east_m
        return total + self.tail_s


def mission_from_dict(data: object, source: str = "<dict>", base_dir: Path | None = None) -> Mission:
    """Validate a plain mapping into a Mission, raising MissionError naming the key."""
    m = validate_mapping(Mission, data, "mission", source, MissionError)
    m._base_dir = base_dir
    m._source = source
    return m


def builtin_missions() -> list[str]:
    root = resources.files("vispos.sitl.missions")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".yaml"))


def mission_path(name_or_path: str | Path) -> Path:
    """A packaged mission's path (``dock_15m``, ``dock_25m``) or the given file."""
    s = str(name_or_path)
    if isinstance(name_or_path, Path) or s.endswith((".yaml", ".yml")) or "/" in s:
        return Path(s).expanduser()
    ref = resources.files("vispos.sitl.missions") / f"{s}.yaml"
    if not ref.is_file():
        raise MissionError(f"no built-in mission named {s!r} (have: {', '.join(builtin_missions())})")
    return Path(str(ref))


def load_mission(name_or_path: str | Path, overrides: dict | None = None) -> Mission:
    """Load a mission by name or path; ``overrides`` are top-level keys laid over the file
    (the CLI's ``--calm`` is ``{"waves": False}``)."""
    p = mission_path(name_or_path)
    try:
        data = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise MissionError(f"cannot read mission {p}: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise MissionError(f"invalid YAML in {p}: {exc}".replace("\n", " ")) from None
    if isinstance(data, dict) and overrides:
        data = {**data, **overrides}
    return mission_from_dict(data, source=str(p), base_dir=p.parent)
