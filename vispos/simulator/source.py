"""The simulator as a frame source (STYLE.md principle 4): the same StereoFrame
records a recording directory would give, straight from the renderer, without
writing PNGs. Images are identical to what :func:`write_recording` writes
(PNG is lossless)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from vispos.records import AttitudeSample, StereoFrame
from vispos.simulator.autopilot import attitude_rows
from vispos.simulator.frames import FrameMaker, RenderedPair, _render_task, ordered_map
from vispos.simulator.recording import as_written
from vispos.simulator.scenario import Scenario
from vispos.simulator.timing import FrameSpec, frame_schedule
from vispos.simulator.trajectory import Trajectory, truth_rows


def _to_frame(p: RenderedPair) -> StereoFrame:
    return StereoFrame(index=p.index, t_left_s=p.t_left_s, left=p.left,
                       t_right_s=p.t_right_s, right=p.right)


class SimulatedFrames:
    """Iterable of :class:`~vispos.records.StereoFrame` for a scenario, in capture order.

    Rendering runs in ``workers`` processes (default: all cores; 1 = in this
    process) with at most ``lookahead`` frames rendered ahead of the consumer.
    Each iteration renders the scenario again (deterministically).
    """

    def __init__(self, scenario: Scenario, workers: int | None = None, lookahead: int | None = None):
        self.scenario = scenario
        self.workers = workers
        self.lookahead = lookahead
        self._schedule: list[FrameSpec] | None = None

    def __len__(self) -> int:
        return len(self.schedule())

    def schedule(self) -> list[FrameSpec]:
        """The delivered frames in delivery order (:mod:`vispos.simulator.timing`)."""
        if self._schedule is None:
            stereo = self.scenario.load_rig_config().cameras.right is not None
            self._schedule = frame_schedule(self.scenario, stereo)
        return self._schedule

    def __iter__(self) -> Iterator[StereoFrame]:
        items = list(range(len(self.schedule())))
        for pair in ordered_map(self.scenario, _render_task, items, self.workers,
                                lookahead=self.lookahead,
                                local=lambda maker, k: maker.delivered(k)):
            yield _to_frame(pair)

    def truth_rows(self) -> np.ndarray:
        """N x 7 (t_s, north_m, east_m, down_m, roll_rad, pitch_rad, yaw_rad), as truth.csv."""
        return as_written(truth_rows(self.scenario))

    def attitude_rows(self) -> np.ndarray:
        """N x 7 in attitude.csv column order (0 rows when disabled), as attitude.csv."""
        return as_written(attitude_rows(self.scenario))

    def attitude_samples(self) -> list[AttitudeSample]:
        return [AttitudeSample(*map(float, r)) for r in self.attitude_rows()]


def simulated_frames(scenario: Scenario, workers: int | None = None,
                     lookahead: int | None = None) -> SimulatedFrames:
    """The scenario's frames as a source: iterate it for StereoFrames; it also gives
    ``truth_rows()``, ``attitude_rows()`` and ``attitude_samples()`` in memory."""
    return SimulatedFrames(scenario, workers, lookahead)


def render_frame(scenario: Scenario, index: int, maker: FrameMaker | None = None) -> StereoFrame:
    """One frame, rendered in this process (for tests and tools)."""
    return _to_frame((maker or FrameMaker(scenario)).pair(index))


__all__ = ["SimulatedFrames", "simulated_frames", "render_frame", "Trajectory"]
