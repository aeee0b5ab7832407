"""Stereo pairs of a scenario's scene rendered from any vessel pose (the closed loop's camera).

The simulator's :class:`~vispos.simulator.render.SceneRenderer` already renders from a
given pose; what a scenario's trajectory normally supplies is replaced here by the
autopilot's true pose plus the scenario's waves. SITL's boat has no waves: its roll, pitch
and yaw get the scenario's wave angles added (small angles, Z-Y-X Euler), its down is the
scenario's ``trajectory.down_m`` plus the heave. The waves are the scenario's own
(:class:`~vispos.simulator.trajectory.Trajectory` of the same seed and wave list) on the
autopilot's clock, so a run is repeatable for the same truth stream.

Render cost (the loop's frame rate, docs/closed_loop.md): the mission's ``render`` keys
override ``scene.marker_supersample`` and ``scene.background_scale``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vispos.config import Config
from vispos.geometry import ned_from_body_rpy
from vispos.records import AttitudeSample, StereoFrame
from vispos.simulator.render import SceneRenderer
from vispos.simulator.scenario import Scenario, deep_merge, scenario_from_dict
from vispos.simulator.trajectory import Trajectory
from vispos.sitl.link import TruthSample
from vispos.sitl.mission import RenderSettings


@dataclass(frozen=True, slots=True)
class RenderedPose:
    """The pose a frame was rendered from: body origin in dock NED (m) and Z-Y-X Euler
    angles of body FRD in NED (rad): the autopilot's truth with the waves added."""

    t_s: float
    p_ned_m: np.ndarray
    rpy_rad: np.ndarray


def loop_scenario(scenario: Scenario, waves: bool, render: RenderSettings) -> Scenario:
    """The scenario the loop renders: its scene with the mission's render overrides, its
    waves or calm water, its clock starting at 0 (the autopilot's boot)."""
    data = scenario.portable_dump()
    scene = {k: v for k, v in (("marker_supersample", render.marker_supersample),
                               ("background_scale", render.background_scale)) if v is not None}
    data = deep_merge(data, {"scene": scene, "t0_s": 0.0, "duration_s": 3600.0})
    if not waves:
        data["waves"] = {}
    # the waves alone: one still waypoint at the origin, heading of the body
    data["trajectory"] = {"waypoints": [{"t_s": 0.0, "north_m": 0.0, "east_m": 0.0, "yaw_deg": 0.0}],
                          "down_m": scenario.trajectory.down_m, "heading_of": "body"}
    return scenario_from_dict(data, source=f"{scenario.source} (closed loop)")


class PoseCamera:
    """Renders the stereo pair a vessel at a true pose sees; also the wave motion for the
    autopilot's attitude."""

    def __init__(self, scenario: Scenario, waves: bool = True,
                 render: RenderSettings | None = None, world: Config | None = None) -> None:
        """``world``: the rig and marker map the scene is rendered with (default: the
        scenario's config)."""
        self.scenario = loop_scenario(scenario, waves, render or RenderSettings())
        self.renderer = SceneRenderer(self.scenario, world)
        self._waves = Trajectory(self.scenario)
        self.stereo = len(self.renderer.cameras) > 1

    def pose(self, truth: TruthSample) -> RenderedPose:
        """The autopilot's pose with the waves added (see the module docstring)."""
        w = self._waves.sample(truth.t_s)
        p = np.asarray(truth.p_ned_m, float) + np.array([0.0, 0.0, w.p_ned_m[0, 2]])
        rpy = np.array([truth.roll_rad, truth.pitch_rad, truth.yaw_rad]) + w.rpy_rad[0]
        return RenderedPose(truth.t_s, p, rpy)

    def frame(self, truth: TruthSample, index: int) -> tuple[StereoFrame, RenderedPose]:
        """Frame ``index`` captured at ``truth.t_s`` (autopilot clock), both images at once.
        ValueError when a camera is at or behind the wall plane or under water."""
        pose = self.pose(truth)
        R = ned_from_body_rpy(*pose.rpy_rad)
        left = self.renderer.render(0, pose.p_ned_m, R, truth.t_s, index)
        right = self.renderer.render(1, pose.p_ned_m, R, truth.t_s, index) if self.stereo else None
        return (StereoFrame(index=index, t_left_s=truth.t_s, left=left,
                            t_right_s=truth.t_s if self.stereo else None, right=right), pose)

    def with_waves(self, a: AttitudeSample) -> AttitudeSample:
        """The autopilot's ATTITUDE as a boat in these waves would report it: its angles and
        rates plus the waves' (rad, rad/s; the rates are the waves' body rates added)."""
        w = self._waves.sample(a.t_s)
        r, p, y = w.rpy_rad[0]
        pr, qr, rr = w.pqr_radps[0]
        return AttitudeSample(a.t_s, a.roll_rad + r, a.pitch_rad + p, a.yaw_rad + y,
                              a.rollspeed_radps + pr, a.pitchspeed_radps + qr, a.yawspeed_radps + rr)
