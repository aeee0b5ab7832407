"""The ``daemon:`` section of the config: sources, logs, recording, timeouts.

Documented key by key in ``config/thesis.yaml``. Only ``vispos daemon`` reads
it; ``vispos run`` ignores it. Checks that need the rest of the config (a
right source on a mono rig) are in :func:`check_daemon_config`.

The default paths are the service's (``/run/vispos``, ``/var/log/vispos``,
``/var/lib/vispos``: systemd creates them for the service user, systemd/vispos.service).
Run by hand, as a user who cannot create them, :func:`usable_paths` puts them under
``$XDG_RUNTIME_DIR/vispos`` (the status file) and ``$XDG_STATE_HOME/vispos``
(default ``~/.local/state/vispos``: logs, recordings) and says so; a path given in the
config or on the command line is used as it is. ``vispos status`` looks where the daemon
would write (:func:`status_file_candidates`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from vispos.errors import ConfigError

SOURCE_KINDS = ("device", "gstreamer", "url", "file", "recording", "genicam")
URL_SCHEMES = ("rtsp://", "rtsps://", "http://", "https://")


class _Model(BaseModel):
    # allow_inf_nan: a NaN or inf in a config is a typo or a damaged file, never a setting
    # (a NaN rotation or camera matrix passed every other check and made every fix NaN)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SourceConfig(_Model):
    """Where one camera's frames come from (see capture.py for each kind)."""

    kind: Literal[SOURCE_KINDS]  # type: ignore[valid-type]
    # device: index (0) or path (/dev/video0); gstreamer: pipeline ending in appsink;
    # url: rtsp/http URL; file: video file; recording: a recording directory (docs/formats.md)
    location: int | str
    loop: bool = False
    # how a looping recording plays again: bounce (forward, then backward: the vessel's path
    # stays continuous) or restart (from the start: a jump, the filter re-initialises);
    # a video file always restarts (vispos/io/playback.py)
    loop_mode: Literal["bounce", "restart"] = "bounce"
    fps: float | None = Field(None, gt=0.0, le=1000.0)
    fourcc: str | None = Field(None, pattern=r"^[A-Za-z0-9 ]{4}$")
    timestamps: Literal["driver", "arrival"] = "driver"
    queue_frames: int = Field(4, ge=1, le=64)
    # genicam only: the GenTL producer file (default $GENICAM_GENTL64_PATH), the trigger
    # (free-running, or hardware: exposure starts on a pulse at trigger_line)
    cti: str | None = None
    trigger: Literal["free", "hardware"] = "free"
    trigger_line: str = "Line0"

    @model_validator(mode="after")
    def _location_fits_kind(self) -> SourceConfig:
        loc = self.location
        if self.kind == "device":
            if isinstance(loc, int):
                if loc < 0:
                    raise ValueError("location: a device index must be >= 0")
            elif not str(loc).startswith("/dev/"):
                raise ValueError(f"location: kind device takes an index (0) or a /dev/ path, "
                                 f"got {loc!r}")
        elif isinstance(loc, int):
            raise ValueError(f"location: kind {self.kind} takes a string, got {loc!r}")
        elif not loc.strip():
            raise ValueError("location: must not be empty")
        elif self.kind == "url" and not loc.startswith(URL_SCHEMES):
            raise ValueError(f"location: kind url must start with one of {', '.join(URL_SCHEMES)}"
                             f", got {loc!r}")
        elif self.kind == "gstreamer" and "appsink" not in loc:
            raise ValueError("location: a GStreamer pipeline must end in appsink")
        if self.kind != "genicam" and (self.cti is not None or self.trigger != "free"):
            raise ValueError(f"cti, trigger: only for kind genicam, not {self.kind}")
        if self.loop and self.kind not in ("file", "recording"):
            raise ValueError(f"loop: only for kind file or recording, not {self.kind}")
        return self


class SourcesConfig(_Model):
    left: SourceConfig
    right: SourceConfig | None = None


SERVICE_STATUS_FILE = "/run/vispos/status.json"
SERVICE_LOG_DIR = "/var/log/vispos"
SERVICE_RECORD_DIR = "/var/lib/vispos/recordings"


class DaemonLogsConfig(_Model):
    dir: str = SERVICE_LOG_DIR
    max_file_mb: float = Field(64.0, gt=0.0)
    max_file_age_s: float = Field(86400.0, gt=0.0)
    keep_files: int = Field(30, ge=1, le=100000)


class RecordConfig(_Model):
    enabled: bool = False
    dir: str = SERVICE_RECORD_DIR
    every_n_frames: int = Field(1, ge=1)
    min_free_mb: float = Field(1024.0, ge=0.0)
    queue_frames: int = Field(8, ge=1, le=256)


class RotatedViewConfig(_Model):
    """A file for viewers the daemon writes beside its logs (``daemon.mcap``: an MCAP for
    Foxglove / Lichtblick; ``daemon.ros2_bag``: a rosbag2 directory), rotated like the logs:
    finished (complete, indexed) and renamed ``<name>.<UTC start>`` when it passes
    ``max_file_mb`` (MB, as written to disk: up to one chunk, about 1 MB, later) or
    ``max_file_age_s`` (s, wall clock), at most ``keep_files`` finished ones kept (oldest
    deleted). What goes in it is ``outputs.mcap`` / ``outputs.ros2_bag``
    (vispos/daemon/viewers.py)."""

    enabled: bool = False
    max_file_mb: float = Field(256.0, gt=0.0, le=1e6)
    max_file_age_s: float = Field(3600.0, gt=0.0, le=30 * 86400.0)
    keep_files: int = Field(16, ge=1, le=100000)


class DaemonConfig(_Model):
    sources: SourcesConfig
    vision_threads: int = Field(1, ge=1, le=16)
    # the right camera's detection in a process of its own beside the vision thread
    # (vispos/daemon/camera_process.py): auto = where the rig is stereo and the daemon may use
    # 2 or more cores
    camera_processes: Literal["auto", "on", "off"] = "auto"
    pair_wait_s: float = Field(0.1, gt=0.0, le=5.0)
    stall_timeout_s: float = Field(1.0, gt=0.0, le=60.0)
    max_output_latency_s: float = Field(0.5, gt=0.0, le=10.0)
    reconnect_first_s: float = Field(0.5, gt=0.0, le=60.0)
    reconnect_max_s: float = Field(8.0, gt=0.0, le=600.0)
    status_file: str = SERVICE_STATUS_FILE
    status_period_s: float = Field(1.0, gt=0.0, le=60.0)
    hung_thread_s: float = Field(10.0, gt=0.0, le=600.0)
    logs: DaemonLogsConfig = DaemonLogsConfig()
    record: RecordConfig = RecordConfig()
    # for people watching (vispos/daemon/viewers.py): files beside the logs, the live view
    # (outputs.live_view), each fed from its own thread through a queue of this many frames
    mcap: RotatedViewConfig = RotatedViewConfig()
    ros2_bag: RotatedViewConfig = RotatedViewConfig()
    viewer_queue_frames: int = Field(8, ge=1, le=256)

    @model_validator(mode="after")
    def _backoff(self) -> DaemonConfig:
        if self.reconnect_max_s < self.reconnect_first_s:
            raise ValueError("reconnect_max_s must be >= reconnect_first_s")
        return self


def camera_processes_on(d: DaemonConfig, stereo: bool) -> bool:
    """Whether ``d.camera_processes`` puts the right camera's detection in a process of its
    own: ``on``, or ``auto`` with 2 or more cores for this process; never on a mono rig."""
    if not stereo or d.camera_processes == "off":
        return False
    if d.camera_processes == "on":
        return True
    try:
        cores = len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        cores = os.cpu_count() or 1
    return cores >= 2


def check_daemon_config(cfg, source: str = "config") -> DaemonConfig:
    """The config's daemon section, checked against the rig; raises ConfigError."""
    d = cfg.daemon
    if d is None:
        raise ConfigError(f"{source} has no daemon section: add daemon.sources.left "
                          f"(and .right for a stereo rig); see config/thesis.yaml")
    if d.sources.right is not None and cfg.cameras.right is None:
        raise ConfigError(f"invalid config {source}: daemon.sources.right: given, but the rig "
                          f"is mono (no cameras.right)")
    return d


def resolve_paths(d: DaemonConfig, base: Path) -> DaemonConfig:
    """Relative file paths of the daemon section, relative to the config file's directory."""
    def rel(p: str) -> str:
        return p if os.path.isabs(p) else str(base / p)

    def src(s):
        if s is None or s.kind not in ("file", "recording"):
            return s
        return s.model_copy(update={"location": rel(str(s.location))})

    return d.model_copy(update={
        "sources": d.sources.model_copy(update={"left": src(d.sources.left),
                                                "right": src(d.sources.right)}),
        "logs": d.logs.model_copy(update={"dir": rel(d.logs.dir)}),
        "record": d.record.model_copy(update={"dir": rel(d.record.dir)}),
        "status_file": rel(d.status_file),
    })


def recording_sources(rec_dir: Path, stereo: bool, loop: bool,
                      loop_mode: str = "bounce") -> SourcesConfig:
    """``daemon.sources`` playing the recording ``rec_dir`` (docs/formats.md) in real time:
    its left column, and its right one on a stereo rig (``stereo``) when it has right
    images; ``loop`` plays it again at the end, as a new stretch of time, ``loop_mode``
    ``bounce`` (backward, then forward again: a continuous path) or ``restart`` (from the
    start: frame k of pass n at ``start + n * duration + t_k``; vispos/io/playback.py).
    ConfigError when it is not a recording."""
    from vispos.errors import RecordingError
    from vispos.io.sources import RecordingSource

    try:
        rows = RecordingSource(rec_dir).rows
    except RecordingError as exc:
        raise ConfigError(f"--recording: {exc}") from None
    left = SourceConfig(kind="recording", location=str(rec_dir), loop=loop, loop_mode=loop_mode)
    has_right = any(row.get("right") for row in rows)
    right = left.model_copy() if stereo and has_right else None
    return SourcesConfig(left=left, right=right)


def user_state_dir() -> Path:
    """Where a user's vispos keeps logs and recordings: ``$XDG_STATE_HOME/vispos``
    (default ``~/.local/state/vispos``)."""
    base = os.environ.get("XDG_STATE_HOME") or str(Path.home() / ".local" / "state")
    return Path(base) / "vispos"


def user_status_file() -> Path:
    """A user's status file: ``$XDG_RUNTIME_DIR/vispos/status.json`` (the per-login tmpfs
    systemd makes), else under :func:`user_state_dir`."""
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime and can_create(Path(runtime) / "vispos"):
        return Path(runtime) / "vispos" / "status.json"
    return user_state_dir() / "status.json"


def can_create(directory: Path) -> bool:
    """Whether this process may create (or write in) ``directory``: the nearest existing
    ancestor is a writable directory."""
    p = Path(directory)
    while not p.exists():
        if p.parent == p:
            return False
        p = p.parent
    return p.is_dir() and os.access(p, os.W_OK | os.X_OK)


def usable_paths(d: DaemonConfig) -> tuple[DaemonConfig, list[str]]:
    """``d`` with each service default path (status file, logs, recordings) this process
    cannot create replaced by the user's (module docstring); and one note per replacement,
    for the event log."""
    upd: dict = {}
    notes: list[str] = []

    def moved(key: str, old: str, new: Path) -> None:
        notes.append(f"daemon.{key}: {old} is not writable here (it is the service's, "
                     f"made by systemd; not root?): using {new}")

    if d.status_file == SERVICE_STATUS_FILE and not can_create(Path(d.status_file).parent):
        upd["status_file"] = str(user_status_file())
        moved("status_file", d.status_file, upd["status_file"])
    if d.logs.dir == SERVICE_LOG_DIR and not can_create(Path(d.logs.dir)):
        new = user_state_dir() / "log"
        upd["logs"] = d.logs.model_copy(update={"dir": str(new)})
        moved("logs.dir", d.logs.dir, new)
    if d.record.dir == SERVICE_RECORD_DIR and not can_create(Path(d.record.dir)):
        new = user_state_dir() / "recordings"
        upd["record"] = d.record.model_copy(update={"dir": str(new)})
        if d.record.enabled:
            moved("record.dir", d.record.dir, new)
    return (d.model_copy(update=upd) if upd else d), notes


def status_file_candidates() -> list[Path]:
    """Where a daemon run with the default ``status_file`` writes it: the service's path,
    then this user's (:func:`usable_paths`)."""
    return [Path(SERVICE_STATUS_FILE), user_status_file()]

