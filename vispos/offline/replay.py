"""Replay a raw fixes log through the filter (``vispos replay``).

The raw fixes log (docs/formats.md, fixes.jsonl) carries every input the live filter
saw, in arrival order: fix lines, ``{"attitude": {...}}`` lines and one
``{"frame": {"t_s", "index", "fixes"}}`` line closing every processed frame
(vispos/io/logs.py ``frame_to_dict``). Replay feeds them to the same
:class:`vispos.filters.ekf.NavFilter` in the same order the pipeline did
(attitude samples as they come, the fixes of a frame together with the
frame's capture time when its ``frame`` line arrives) and writes the
filtered log with the same serialisers, so replaying a ``vispos run`` log with
the same config reproduces its ``filtered.jsonl`` byte for byte.

Logs written before ``frame`` lines existed still replay: fixes are grouped by
``frame_index`` (or time) and the frame time is their earliest ``t_s``; frames
without fixes are then unknown, so the result is close but not exact (said in
``ReplayResult.warnings``).

Bad input (a line that is not JSON, a truncated last line, missing keys, an
unknown ``method``) raises :class:`LogError` naming the file and line, or with
``skip_bad=True`` is skipped and counted.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from vispos.config import Config
from vispos.errors import VisposError
from vispos.io.logs import estimate_to_dict, fix_from_dict, gate_to_dict
from vispos.io.sources import ATTITUDE_COLUMNS
from vispos.records import METHODS, AttitudeSample, Fix, GateRecord, NavEstimate

FIX_REQUIRED = ("t_s", "marker_id", "method", "p_marker_body_m", "cov_body_m2", "p_ned_m",
                "cov_ned_m2", "yaw_rad", "yaw_var_rad2", "range_m", "reproj_px")


class LogError(VisposError):
    """A log file line cannot be used; the message names the file and the line."""


@dataclass(frozen=True, slots=True)
class FrameMark:
    """A processed frame: the filter was stepped at ``t_s`` with the fixes before it."""

    t_s: float
    index: int | None
    n_fixes: int | None


@dataclass
class FixLog:
    """A parsed raw fixes log: ``items`` in file order (Fix, AttitudeSample, FrameMark)."""

    path: Path
    items: list = field(default_factory=list)
    bad_lines: int = 0
    bad_examples: list[str] = field(default_factory=list)
    cut_off: str | None = None  # the last line, cut off mid-write and left out (iter_json_lines)

    @property
    def fixes(self) -> list[Fix]:
        return [i for i in self.items if isinstance(i, Fix)]

    @property
    def frames(self) -> list[FrameMark]:
        return [i for i in self.items if isinstance(i, FrameMark)]

    @property
    def attitude(self) -> list[AttitudeSample]:
        return [i for i in self.items if isinstance(i, AttitudeSample)]


def iter_json_lines(path: str | Path, skip_bad: bool, bad: list[str],
                    cut: list[str] | None = None) -> Iterable[tuple[int, dict]]:
    """(line number, object) for each non-blank line; bad lines raise LogError or go to ``bad``.

    With ``cut`` given, a last line that ends without a newline and is not JSON (the mark of a
    writer stopped mid-line: a pulled plug, ``kill -9``, a full disk) is left out whatever
    ``skip_bad`` says, and ``cut`` gets one line that says so: at most that line is lost."""
    p = Path(path)
    try:
        fh = p.open(encoding="utf-8", newline="")
    except OSError as exc:
        raise LogError(f"cannot read {p}: {exc.strerror}") from None
    with fh:
        for n, line in enumerate(fh, start=1):
            if not line.strip():
                continue
            try:
                obj = json.loads(line)
                if not isinstance(obj, dict):
                    raise ValueError(f"expected a JSON object, got {type(obj).__name__}")
            except ValueError as exc:
                if cut is not None and not line.endswith("\n"):
                    cut.append(f"{p}:{n}: the last line was cut off mid-write (no newline, "
                               f"{len(line)} bytes): left out")
                    continue
                what = ("truncated last line (no newline; the writer was cut off?)"
                        if not line.endswith("\n") else f"not JSON ({exc})")
                msg = f"{p}:{n}: {what}"
                if not skip_bad:
                    raise LogError(msg + "; --skip-bad-lines skips such lines") from None
                bad.append(msg)
                continue
            yield n, obj


def _finite(v, key: str) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ValueError(f"{key} must be a finite number, got {v!r}")
    return float(v)


FRAME_AHEAD_S = 1.0  # a frame line stamped more than this after the frame line after it is skipped
ATTITUDE_AHEAD_S = 1.0  # an attitude line stamped more than this after the frame it precedes is skipped
MAX_TIME_S = 1e10  # a capture-clock time beyond this (about 317 years) is not a time


def _time(v, key: str) -> float:
    t = _finite(v, key)
    if abs(t) > MAX_TIME_S:
        raise ValueError(f"{key} must be a time in seconds within +-{MAX_TIME_S:g}, got {v!r}")
    return t


def parse_fix_line(d: dict) -> Fix | AttitudeSample | FrameMark:
    """One raw fixes log object -> record; ValueError says what is wrong."""
    if "attitude" in d:
        a = d["attitude"]
        if not isinstance(a, dict):
            raise ValueError("attitude must be an object")
        missing = [c for c in ATTITUDE_COLUMNS if c not in a]
        if missing:
            raise ValueError(f"attitude: missing key(s) {', '.join(missing)}")
        _time(a["t_s"], "attitude.t_s")
        return AttitudeSample(*(_finite(a[c], f"attitude.{c}") for c in ATTITUDE_COLUMNS))
    if "frame" in d:
        fr = d["frame"]
        if not isinstance(fr, dict) or "t_s" not in fr:
            raise ValueError("frame: missing key t_s")
        idx, nf = fr.get("index"), fr.get("fixes")
        try:
            return FrameMark(_time(fr["t_s"], "frame.t_s"),
                             None if idx is None else int(idx), None if nf is None else int(nf))
        except (TypeError, OverflowError) as exc:  # int("x"), int(inf): not a count
            raise ValueError(f"frame: index and fixes must be whole numbers ({exc})") from None
    missing = [k for k in FIX_REQUIRED if k not in d]
    if missing:
        raise ValueError(f"missing key(s) {', '.join(missing)}")
    if d["method"] not in METHODS:
        raise ValueError(f"unknown method {d['method']!r} (allowed: {', '.join(METHODS)})")
    _time(d["t_s"], "t_s")
    try:
        return fix_from_dict(d)
    except (TypeError, ValueError, KeyError, OverflowError) as exc:  # OverflowError: int(inf)
        raise ValueError(f"bad fix: {exc}") from None


def read_fix_log(path: str | Path, skip_bad: bool = False) -> FixLog:
    """Parse a raw fixes log (docs/formats.md, fixes.jsonl plus the tagged lines)."""
    log = FixLog(Path(path))
    bad: list[str] = []
    cut: list[str] = []
    for n, d in iter_json_lines(path, skip_bad, bad, cut):
        try:
            log.items.append(parse_fix_line(d))
        except ValueError as exc:
            msg = f"{path}:{n}: {exc}"
            if not skip_bad:
                raise LogError(msg + "; --skip-bad-lines skips such lines") from None
            bad.append(msg)
    log.bad_lines = len(bad)
    log.bad_examples = bad[:5]
    log.cut_off = cut[0] if cut else None
    return log


@dataclass
class ReplayResult:
    """What the filter produced: per step its gate records and estimate (None: no output)."""

    steps: list[tuple[list[GateRecord], NavEstimate | None]] = field(default_factory=list)
    frames: int = 0
    warnings: list[str] = field(default_factory=list)

    @property
    def gates(self) -> list[GateRecord]:
        return [g for gates, _ in self.steps for g in gates]

    @property
    def estimates(self) -> list[NavEstimate]:
        return [e for _, e in self.steps if e is not None]

    def lines(self) -> list[str]:
        """The filtered log (docs/formats.md, filtered.jsonl) as the pipeline writes it."""
        out = []
        for gates, est in self.steps:
            out.extend(_dumps(gate_to_dict(g)) for g in gates)
            if est is not None:
                out.append(_dumps(estimate_to_dict(est)))
        return out


def _dumps(obj: dict) -> str:
    # exactly vispos.io.logs.JsonlWriter's encoding
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def _legacy_frames(items: list) -> list:
    """Insert FrameMarks into a log without any: one per run of fixes of one frame."""
    out: list = []
    group: list[Fix] = []

    def close():
        if group:
            out.extend(group)
            out.append(FrameMark(min(f.t_s for f in group), group[0].frame_index, len(group)))
            group.clear()

    for it in items:
        if isinstance(it, Fix):
            if group and (it.frame_index, it.frame_index is None and it.t_s) != \
                    (group[0].frame_index, group[0].frame_index is None and group[0].t_s):
                close()
            group.append(it)
        else:
            close()
            out.append(it)
    close()
    return out


def replay(cfg: Config, log: FixLog, markers_ned_m: dict | None = None,
           progress=None, recorders=()) -> ReplayResult:
    """Run the log's inputs through a fresh NavFilter configured by ``cfg.filter``.

    ``progress(n)`` is called once per frame stepped. ``recorders`` (as
    vispos.pipeline.Pipeline's, without images: the log has none) get each step's
    ``record(t_s, fixes, gates, est, index=)``; they are not closed here."""
    from vispos.filters.ekf import NavFilter
    from vispos.geometry import Rig

    if markers_ned_m is None:
        markers_ned_m = {i: m.center_ned_m for i, m in Rig.from_config(cfg).markers.items()}
    filt = NavFilter(markers_ned_m, cfg.filter)
    res = ReplayResult()
    items = log.items
    if not any(isinstance(i, FrameMark) for i in items) and any(isinstance(i, Fix) for i in items):
        res.warnings.append(f"{log.path}: no frame lines (log from an older vispos): fixes grouped "
                            "per frame, frames without fixes unknown; replay is approximate")
        items = _legacy_frames(items)
    # vispos writes each autopilot sample before the frame it precedes (stamp minus
    # filter.attitude_delay_s at most that frame's time); one stamped far past that frame is
    # not as written (a corrupt or edited line): fused, it would carry the filter past every
    # later frame (all too late), so it is skipped and counted
    next_frame = [math.inf] * len(items)  # per item: the time of the next frame line
    after_frame = [math.inf] * len(items)  # per frame line: the time of the frame line after it
    t_next = math.inf
    for k in range(len(items) - 1, -1, -1):
        if isinstance(items[k], FrameMark):
            after_frame[k] = t_next
            t_next = items[k].t_s
        next_frame[k] = t_next
    ahead = 0
    pending: list[Fix] = []
    for k, it in enumerate(items):
        if isinstance(it, Fix):
            pending.append(it)
        elif isinstance(it, AttitudeSample):
            if it.t_s - cfg.filter.attitude_delay_s > next_frame[k] + ATTITUDE_AHEAD_S:
                ahead += 1
                if ahead == 1:
                    res.warnings.append(f"attitude line at t {it.t_s:.3f} is more than {ATTITUDE_AHEAD_S:g} s "
                                        f"after the frame it precedes ({next_frame[k]:.3f}): skipped, as "
                                        "every such line")
                continue
            filt.process_attitude(it)
        else:
            if it.t_s > after_frame[k] + FRAME_AHEAD_S:
                # a lone frame stamped seconds after the one that follows it (a corrupt or
                # edited line; vispos writes frames in capture order, stamps repaired):
                # fused, it would carry the filter past every later frame
                res.warnings.append(f"frame {it.index} at t {it.t_s:.3f} is stamped more than "
                                    f"{FRAME_AHEAD_S:g} s after the next frame ({after_frame[k]:.3f}): "
                                    f"its {len(pending)} fixes not fused")
                why = f"check time: its frame is stamped {it.t_s - after_frame[k]:.3f} s after the next frame"
                res.steps.append(([GateRecord(f.t_s, f.marker_id, f.method, False, None, None, why)
                                   for f in pending], None))
                for rec in recorders:
                    rec.record(it.t_s, pending, *res.steps[-1], index=it.index)
                res.frames += 1
                pending = []
                continue
            if it.n_fixes is not None and it.n_fixes != len(pending):
                res.warnings.append(f"frame {it.index} at t {it.t_s:.3f}: {len(pending)} fix lines, "
                                    f"the frame line says {it.n_fixes} (lines lost?)")
            res.steps.append(filt.process_frame(it.t_s, pending))
            for rec in recorders:
                rec.record(it.t_s, pending, *res.steps[-1], index=it.index)
            res.frames += 1
            pending = []
            if progress is not None:
                progress(1)
    if ahead > 1:
        res.warnings.append(f"{ahead} attitude lines skipped in all (stamped after their frame)")
    if pending:
        res.warnings.append(f"{len(pending)} fixes after the last frame line (log cut off): "
                            "fused as one more frame")
        t_last = min(f.t_s for f in pending)
        res.steps.append(filt.process_frame(t_last, pending))
        for rec in recorders:
            rec.record(t_last, pending, *res.steps[-1])
        res.frames += 1
    return res

