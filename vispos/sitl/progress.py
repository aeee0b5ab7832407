"""Where a mission is: which leg, reached or not, holding since when (pure, no I/O).

Times are the autopilot's clock (s); positions the autopilot's own (LOCAL_POSITION_NED,
dock NED metres): a leg is judged as the user's mission logic would judge it, never by the
simulator's truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from vispos.sitl.mission import Leg, Mission


@dataclass(frozen=True, slots=True)
class LegChange:
    """The mission moved to ``leg`` (None: the mission is over) at ``t_s``; ``why`` for people."""

    t_s: float
    leg: Leg | None
    why: str


class MissionProgress:
    """Steps through the legs: :meth:`start` once armed, then :meth:`update` every frame."""

    def __init__(self, mission: Mission) -> None:
        self.mission = mission
        self.index: int | None = None  # None: not started
        self.leg_start_s: float | None = None
        self.arrived_s: float | None = None
        self.finished_s: float | None = None
        self.timeouts: list[str] = []
        self.from_ne_m = (mission.start.north_m, mission.start.east_m)  # where this leg began
        self.leg_from: dict[str, tuple[float, float]] = {}

    @property
    def leg(self) -> Leg | None:
        if self.index is None or self.index >= len(self.mission.legs):
            return None
        return self.mission.legs[self.index]

    @property
    def holding(self) -> bool:
        """Arrived at the current leg's target and counting its hold time."""
        return self.arrived_s is not None

    def start(self, t_s: float, from_ne_m: tuple[float, float] | None = None) -> LegChange:
        """The first leg begins; ``from_ne_m``: where the boat truly is then (its approach
        line starts there: SITL's boat drifts while it waits disarmed), else the mission's start."""
        if from_ne_m is not None:
            self.from_ne_m = (float(from_ne_m[0]), float(from_ne_m[1]))
        self.index = 0
        self.leg_start_s = t_s
        self.leg_from[self.mission.legs[0].name] = self.from_ne_m
        return LegChange(t_s, self.leg, "armed in GUIDED: first leg")

    def update(self, t_s: float, north_m: float | None, east_m: float | None) -> LegChange | None:
        """The leg change due at ``t_s`` given the autopilot's position (None: unknown)."""
        leg = self.leg
        if leg is None:
            return None
        if self.arrived_s is None and north_m is not None:
            if math.hypot(north_m - leg.north_m, east_m - leg.east_m) <= leg.arrive_radius_m:
                self.arrived_s = t_s
        if self.arrived_s is not None and t_s - self.arrived_s >= leg.hold_s:
            return self._next(t_s, f"{leg.name}: reached, held {leg.hold_s:g} s")
        if t_s - self.leg_start_s >= leg.timeout_s:
            why = (f"{leg.name}: not reached within {leg.timeout_s:g} s" if self.arrived_s is None
                   else f"{leg.name}: hold cut at its {leg.timeout_s:g} s timeout")
            self.timeouts.append(why)
            return self._next(t_s, why)
        return None

    def _next(self, t_s: float, why: str) -> LegChange:
        done = self.leg
        self.from_ne_m = (done.north_m, done.east_m)
        self.index += 1
        self.leg_start_s = t_s
        self.arrived_s = None
        if self.leg is None:
            self.finished_s = t_s
        else:
            self.leg_from[self.leg.name] = self.from_ne_m
        return LegChange(t_s, self.leg, why)
