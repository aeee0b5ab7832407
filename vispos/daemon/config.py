"""The ``daemon:`` section of the config: sources, logs, recording, timeouts.

Documented key by key in ``config/thesis.yaml``. Only ``vispos daemon`` reads
it; ``vispos run`` ignores it. Checks that need the rest of the config (a
right source on a mono rig) are in :func:`check_daemon_config`.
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


class DaemonLogsConfig(_Model):
    dir: str = "/var/log/vispos"
    max_file_mb: float = Field(64.0, gt=0.0)
    max_file_age_s: float = Field(86400.0, gt=0.0)
    keep_files: int = Field(30, ge=1, le=100000)


class RecordConfig(_Model):
    enabled: bool = False
    dir: str = "/var/lib/vispos/recordings"
    every_n_frames: int = Field(1, ge=1)
    min_free_mb: float = Field(1024.0, ge=0.0)
    queue_frames: int = Field(8, ge=1, le=256)


class DaemonConfig(_Model):
    sources: SourcesConfig
    vision_threads: int = Field(1, ge=1, le=16)
    pair_wait_s: float = Field(0.1, gt=0.0, le=5.0)
    stall_timeout_s: float = Field(1.0, gt=0.0, le=60.0)
    max_output_latency_s: float = Field(0.5, gt=0.0, le=10.0)
    reconnect_first_s: float = Field(0.5, gt=0.0, le=60.0)
    reconnect_max_s: float = Field(8.0, gt=0.0, le=600.0)
    status_file: str = "/run/vispos/status.json"
    status_period_s: float = Field(1.0, gt=0.0, le=60.0)
    hung_thread_s: float = Field(10.0, gt=0.0, le=600.0)
    logs: DaemonLogsConfig = DaemonLogsConfig()
    record: RecordConfig = RecordConfig()

    @model_validator(mode="after")
    def _backoff(self) -> DaemonConfig:
        if self.reconnect_max_s < self.reconnect_first_s:
            raise ValueError("reconnect_max_s must be >= reconnect_first_s")
        return self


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
