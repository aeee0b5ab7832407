"""Frame sources: anything that yields StereoFrame records.

The pipeline does not care whether frames come from a recording directory
(docs/formats.md, recording), the simulator or (later) a live camera. Bad frames
are not fatal: an unreadable or missing image becomes a StereoFrame with
``error`` set, which the pipeline counts and skips.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

from vispos.errors import RecordingError
from vispos.records import AttitudeSample, StereoFrame

FRAMES_COLUMNS = ("index", "t_left_s", "t_right_s", "left", "right")
TRUTH_COLUMNS = ("t_s", "north_m", "east_m", "down_m", "roll_rad", "pitch_rad", "yaw_rad")
ATTITUDE_COLUMNS = ("t_s", "roll_rad", "pitch_rad", "yaw_rad", "rollspeed_radps",
                    "pitchspeed_radps", "yawspeed_radps")


def _float_or_none(s: str | None) -> float | None:
    if s is None or s.strip() == "":
        return None
    v = float(s)
    if not math.isfinite(v):
        raise ValueError(f"non-finite time {s!r}")
    return v


def _read_csv(path: Path, columns: tuple[str, ...]) -> list[dict[str, str]]:
    try:
        with path.open(newline="") as fh:
            reader = csv.DictReader(fh)
            header = reader.fieldnames or []
            missing = [c for c in columns if c not in header]
            if missing:
                raise RecordingError(f"{path}: missing column(s) {', '.join(missing)} "
                                     f"(expected header {','.join(columns)})")
            return list(reader)
    except OSError as exc:
        raise RecordingError(f"cannot read {path}: {exc.strerror}") from None
    except csv.Error as exc:
        raise RecordingError(f"{path}: malformed CSV: {exc}") from None


class RecordingSource:
    """Reads a recording directory (docs/formats.md).

    Raises RecordingError at construction when the directory or ``frames.csv``
    is unusable (missing, empty, wrong header). Rows with bad fields are
    counted in ``bad_rows`` and yielded as error frames.
    """

    def __init__(self, directory: str | Path):
        self.dir = Path(directory)
        if not self.dir.is_dir():
            raise RecordingError(f"recording directory {self.dir} does not exist")
        frames_csv = self.dir / "frames.csv"
        if not frames_csv.is_file():
            raise RecordingError(f"{self.dir} is not a recording: no frames.csv")
        self.rows = _read_csv(frames_csv, FRAMES_COLUMNS)
        if not self.rows:
            raise RecordingError(f"{frames_csv} has no frames (only a header or empty)")
        self.bad_rows = 0

    def __len__(self) -> int:
        return len(self.rows)

    def __iter__(self) -> Iterator[StereoFrame]:
        for n, row in enumerate(self.rows):
            try:
                index = int(row["index"])
                t_left = _float_or_none(row["t_left_s"])
                t_right = _float_or_none(row["t_right_s"])
                if t_left is None:
                    raise ValueError("empty t_left_s")
            except (TypeError, ValueError) as exc:
                self.bad_rows += 1
                yield StereoFrame(n, float("nan"), None, error=f"frames.csv row {n + 2}: {exc}")
                continue
            left, err_l = self._load(row.get("left"))
            right, err_r = (None, None)
            if row.get("right"):
                right, err_r = self._load(row.get("right"))
            error = err_l or (err_r if t_right is not None else None)
            yield StereoFrame(index, t_left, left, t_right, right, error=error)

    def _load(self, rel: str | None) -> tuple[np.ndarray | None, str | None]:
        if not rel:
            return None, "no image path"
        path = self.dir / rel
        if not path.is_file():
            return None, f"missing image {rel}"
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if img is None or img.size == 0:
            return None, f"unreadable image {rel}"
        return img, None

    def attitude(self) -> list[AttitudeSample]:
        """The optional ``attitude.csv`` stream, sorted by time ([] if absent). Rows that
        cannot be read are skipped; ``attitude_problems`` then says how many and which."""
        self.attitude_problems: list[str] = []
        return read_attitude(self.dir / "attitude.csv", self.attitude_problems)

    def truth_path(self) -> Path | None:
        p = self.dir / "truth.csv"
        return p if p.is_file() else None


def read_attitude(path: Path, problems: list[str] | None = None) -> list[AttitudeSample]:
    """``attitude.csv`` (docs/formats.md) as samples sorted by time. A row with a value that is
    not a finite number is skipped (one bad row of an autopilot log does not stop a run);
    with ``problems`` given, one line there says how many and the first."""
    if not path.is_file():
        return []
    out = []
    bad: list[int] = []
    for n, row in enumerate(_read_csv(path, ATTITUDE_COLUMNS)):
        try:
            vals = [float(row[c]) for c in ATTITUDE_COLUMNS]
        except (TypeError, ValueError):
            vals = [math.nan]
        if all(math.isfinite(v) for v in vals):
            out.append(AttitudeSample(*vals))
        else:
            bad.append(n + 2)
    if bad and problems is not None:
        problems.append(f"{path}: {len(bad)} row(s) without finite numbers skipped (first: row {bad[0]})")
    out.sort(key=lambda a: a.t_s)
    return out


def read_truth(path: Path) -> np.ndarray:
    """truth.csv as an Nx7 array (t, n, e, d, roll, pitch, yaw), sorted, yaw unwrapped."""
    rows = _read_csv(path, TRUTH_COLUMNS)
    try:
        a = np.array([[float(r[c]) for c in TRUTH_COLUMNS] for r in rows], dtype=float)
    except (TypeError, ValueError):
        raise RecordingError(f"{path}: bad number") from None
    if len(a) == 0:
        raise RecordingError(f"{path} has no rows")
    a = a[np.argsort(a[:, 0], kind="stable")]
    a[:, 6] = np.unwrap(a[:, 6])
    return a
