"""JSON Lines logs (docs/formats.md: fixes.jsonl and filtered.jsonl): records <-> dicts <-> lines.

Floats are written with Python's shortest round-trip repr, so a record read
back is bit-identical to the one written (replay depends on it).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import IO

import numpy as np

from vispos.records import AttitudeSample, Fix, GateRecord, NavEstimate


def _l(a) -> list | None:
    return None if a is None else np.asarray(a, dtype=float).tolist()


def _f(v) -> float | None:
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def fix_to_dict(f: Fix) -> dict:
    mid = list(f.marker_id) if isinstance(f.marker_id, tuple) else int(f.marker_id)
    d = {
        "t_s": float(f.t_s),
        "marker_id": mid,
        "method": f.method,
        "p_marker_body_m": _l(f.p_marker_body_m),
        "cov_body_m2": _l(f.cov_body_m2),
        "p_ned_m": _l(f.p_ned_m),
        "cov_ned_m2": _l(f.cov_ned_m2),
        "yaw_rad": _f(f.yaw_rad),
        "yaw_var_rad2": _f(f.yaw_var_rad2),
        "range_m": float(f.range_m),
        "reproj_px": float(f.reproj_px),
    }
    if f.frame_index is not None:
        d["frame_index"] = int(f.frame_index)
    if f.skew_s is not None:
        d["skew_s"] = float(f.skew_s)
    if f.rpy_rad is not None:
        d["rpy_rad"] = _l(f.rpy_rad)
    if f.cov_pose is not None:
        d["cov_pose"] = _l(f.cov_pose)
    for k, v in f.extra.items():
        d.setdefault(k, v)
    return d


_FIX_KEYS = {"t_s", "marker_id", "method", "p_marker_body_m", "cov_body_m2", "p_ned_m",
             "cov_ned_m2", "yaw_rad", "yaw_var_rad2", "range_m", "reproj_px", "frame_index",
             "skew_s", "rpy_rad", "cov_pose"}


def fix_from_dict(d: dict) -> Fix:
    def arr(k):
        v = d.get(k)
        return None if v is None else np.asarray(v, dtype=float)

    mid = d["marker_id"]
    mid = tuple(int(i) for i in mid) if isinstance(mid, list) else int(mid)
    return Fix(t_s=float(d["t_s"]), marker_id=mid, method=str(d["method"]),
               p_marker_body_m=arr("p_marker_body_m"), cov_body_m2=arr("cov_body_m2"),
               p_ned_m=arr("p_ned_m"), cov_ned_m2=arr("cov_ned_m2"),
               yaw_rad=d.get("yaw_rad"), yaw_var_rad2=d.get("yaw_var_rad2"),
               range_m=float(d["range_m"]), reproj_px=float(d["reproj_px"]),
               frame_index=d.get("frame_index"), rpy_rad=arr("rpy_rad"), cov_pose=arr("cov_pose"),
               skew_s=d.get("skew_s"), extra={k: v for k, v in d.items() if k not in _FIX_KEYS})


def attitude_to_dict(a: AttitudeSample) -> dict:
    return {"attitude": {"t_s": a.t_s, "roll_rad": a.roll_rad, "pitch_rad": a.pitch_rad,
                         "yaw_rad": a.yaw_rad, "rollspeed_radps": a.rollspeed_radps,
                         "pitchspeed_radps": a.pitchspeed_radps,
                         "yawspeed_radps": a.yawspeed_radps}}


def frame_to_dict(t_s: float, index: int, n_fixes: int) -> dict:
    """The tagged line that closes one processed frame in the raw fixes log.

    The filter is stepped once per good frame, also when it gave no fix (that
    step predicts and may turn the status to ``coasting``/``lost``), so the
    frame's capture time travels in the log: ``t_s`` (s, capture clock),
    ``index`` (frames.csv index), ``fixes`` (how many fix lines precede it
    for this frame). Bad (skipped) frames do not step the filter and get none.
    """
    return {"frame": {"t_s": float(t_s), "index": int(index), "fixes": int(n_fixes)}}


# Tagged (non-fix) lines of the raw fixes log; readers of fixes skip them.
TAGGED_KEYS = ("attitude", "frame")


def gate_to_dict(g: GateRecord) -> dict:
    mid = list(g.marker_id) if isinstance(g.marker_id, tuple) else int(g.marker_id)
    return {"gate": {"t_s": float(g.t_s), "marker_id": mid, "method": g.method,
                     "accepted": bool(g.accepted), "nis": _f(g.nis), "threshold": _f(g.threshold),
                     "reason": g.reason}}


def estimate_to_dict(e: NavEstimate) -> dict:
    return {
        "t_s": float(e.t_s),
        "p_ned_m": _l(e.p_ned_m),
        "v_ned_mps": _l(e.v_ned_mps),
        "yaw_rad": float(e.yaw_rad),
        "cov_ned_m2": _l(e.cov_ned_m2),
        "yaw_var_rad2": float(e.yaw_var_rad2),
        "status": e.status,
        "reset_counter": int(e.reset_counter),
        "roll_rad": float(e.roll_rad),
        "pitch_rad": float(e.pitch_rad),
        "cov_pose": _l(e.cov_pose),
    }


class JsonlWriter:
    """Appends one JSON object per line; flushes every line so a crash loses nothing."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: IO[str] = self.path.open("w", encoding="utf-8")

    def write(self, obj: dict) -> None:
        self._fh.write(json.dumps(obj, separators=(",", ":"), allow_nan=False) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_jsonl(path: str | Path) -> list[dict]:
    with Path(path).open(encoding="utf-8") as fh:
        return [json.loads(line) for line in fh if line.strip()]
