"""One exception hierarchy for the package (STYLE.md principle 8)."""


class VisposError(Exception):
    """Base of every error vispos raises on purpose; the CLI prints it in one line."""


class ConfigError(VisposError):
    """The configuration (or a rig description) is invalid; the message names the key."""


class RecordingError(VisposError):
    """A recording directory cannot be read at all (missing or empty frames.csv, ...)."""


class ScenarioError(VisposError):
    """A simulator scenario file is invalid; the message names the key."""
