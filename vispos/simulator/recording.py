"""Write a scenario as a stereo recording (docs/formats.md).

Layout::

    frames.csv      index,t_left_s,t_right_s,left,right (times with 6 decimals)
    left/000000.png right/000000.png   (8-bit gray, fast PNG compression)
    truth.csv       t_s,north_m,east_m,down_m,roll_rad,pitch_rad,yaw_rad
                    (every frame time and a 50 Hz grid, yaw unwrapped)
    attitude.csv    docs/formats.md columns (when the scenario's attitude is enabled)
    rig.json        the rig (vispos.rig_json.rig_json_from_config, sample-quay layout)
    scenario.yaml   the scenario (config made absolute where it is a path)
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
import yaml

from vispos.config import Config
from vispos.geometry import rpy_from_ned_from_body
from vispos.io.sources import ATTITUDE_COLUMNS, TRUTH_COLUMNS
from vispos.rig_json import rig_json_from_config
from vispos.simulator.autopilot import attitude_rows
from vispos.simulator.frames import FrameMaker, _write_task, frame_names, ordered_map, write_pair
from vispos.simulator.scenario import Scenario
from vispos.simulator.timing import frame_schedule
from vispos.simulator.trajectory import Trajectory, truth_rows

# camera x right, y down, z forward -> body FRD, for a camera looking straight ahead
_R_BODY_FROM_FORWARD_CAM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])


CSV_DECIMALS = 9


def write_csv_table(path: Path, columns, rows: np.ndarray, decimals: int = CSV_DECIMALS) -> None:
    """A docs/formats.md CSV (truth.csv, attitude.csv) with fixed decimals."""
    fmt = f"{{:.{decimals}f}}"
    with Path(path).open("w") as fh:
        fh.write(",".join(columns) + "\n")
        for r in rows:
            fh.write(",".join(fmt.format(v) for v in r) + "\n")


def as_written(rows: np.ndarray, decimals: int = CSV_DECIMALS) -> np.ndarray:
    """Rows exactly as reading back :func:`write_csv_table`'s file gives them, so the
    in-memory source and its recording feed the filter bit-identical numbers."""
    fmt = f"{{:.{decimals}f}}"
    return np.array([[float(fmt.format(v)) for v in r] for r in rows], dtype=float).reshape(
        np.shape(rows))


def rig_json(cfg: Config) -> dict:
    """``rig.json`` in the sample-quay layout: :func:`vispos.rig_json.rig_json_from_config` plus
    ``left_cam_rpy_in_body_deg`` (the mount's extra roll/pitch/yaw relative to a camera
    looking straight forward, Z-Y-X), which the sample recording also carries."""
    rig = rig_json_from_config(cfg)
    if "left_cam_rpy_in_body_deg" not in rig:
        R_bc = np.asarray(cfg.mount.R_body_from_left_cam, float)
        rpy = np.rad2deg(rpy_from_ned_from_body(R_bc @ _R_BODY_FROM_FORWARD_CAM.T))
        rig["left_cam_rpy_in_body_deg"] = [round(float(a), 9) + 0.0 for a in rpy]
    return rig


def _local_write(out_dir: Path) -> Callable[[FrameMaker, int], int]:
    def run(maker: FrameMaker, index: int) -> int:
        write_pair(maker.pair(index), out_dir)
        return index
    return run


def write_recording(scenario: Scenario, out_dir: str | Path,
                    progress: Callable[[int, int], None] | None = None,
                    workers: int | None = None) -> Path:
    """Render ``scenario`` into the recording directory ``out_dir`` (created; stale
    frame images there are removed). Frames are rendered and encoded by ``workers``
    processes (default: all cores; 1 = this process), written in order.
    ``progress(done, total)`` is called after each frame pair. Returns ``out_dir``."""
    out = Path(out_dir)
    cfg = scenario.load_rig_config()
    stereo = cfg.cameras.right is not None
    for sub in ("left", "right") if stereo else ("left",):
        (out / sub).mkdir(parents=True, exist_ok=True)
        for old in (out / sub).glob("*.png"):
            old.unlink()

    traj = Trajectory(scenario)
    (out / "rig.json").write_text(json.dumps(rig_json(cfg), indent=1) + "\n")
    (out / "scenario.yaml").write_text(yaml.safe_dump(scenario.portable_dump(), sort_keys=False))
    write_csv_table(out / "truth.csv", TRUTH_COLUMNS, truth_rows(scenario, traj))
    if scenario.attitude.enabled:
        write_csv_table(out / "attitude.csv", ATTITUDE_COLUMNS, attitude_rows(scenario, traj))
    else:
        (out / "attitude.csv").unlink(missing_ok=True)

    schedule = frame_schedule(scenario, stereo)
    # each image once (a duplicated frame is one file, two rows), rows in delivery order
    indices = sorted({s.index for s in schedule})
    n = len(indices)
    tmp = out / "frames.csv.part"
    items = [(i, str(out)) for i in indices]
    done = 0
    for _ in ordered_map(scenario, _write_task, items, workers,
                         local=lambda maker, it: _local_write(out)(maker, it[0])):
        done += 1
        if progress is not None:
            progress(done, n)
    with tmp.open("w") as fh:
        fh.write("index,t_left_s,t_right_s,left,right\n")
        for s in schedule:
            ln, rn = frame_names(s.index)
            if s.t_right_s is not None:
                fh.write(f"{s.index},{s.t_left_s:.6f},{s.t_right_s:.6f},{ln},{rn}\n")
            else:
                fh.write(f"{s.index},{s.t_left_s:.6f},,{ln},\n")
    tmp.replace(out / "frames.csv")
    return out
