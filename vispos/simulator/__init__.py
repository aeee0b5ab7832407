"""Simulator: stereo images of ArUco markers on a quay wall, seen from a moving,
rolling vessel, with exact ground truth and an autopilot attitude stream.

Data flow: scenario (YAML) -> trajectory (truth pose at any time) -> render
(one camera image) -> frames (in order, process pool) -> recording directory
(docs/formats.md, recording) or an in-memory frame source.
"""

from vispos.simulator.recording import write_recording
from vispos.simulator.scenario import Scenario, builtin_scenarios, load_scenario, scenario_from_dict
from vispos.simulator.source import SimulatedFrames, render_frame, simulated_frames
from vispos.simulator.trajectory import Trajectory, truth_rows

__all__ = [
    "Scenario", "SimulatedFrames", "Trajectory", "builtin_scenarios", "load_scenario",
    "render_frame", "scenario_from_dict", "simulated_frames", "truth_rows", "write_recording",
]
