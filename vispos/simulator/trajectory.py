"""Truth motion of the body origin: deterministic from the scenario.

Horizontal path and heading: monotone piecewise-cubic Hermite interpolation
(Fritsch-Carlson, as scipy's PCHIP, with zero end slopes) through the
waypoints, per axis. It never overshoots, so a repeated waypoint is a clean
pause, and the speed is continuous. The vessel starts from rest at the first
waypoint, stops at the last, and holds still outside them. A waypoint marked
``teleport`` starts a new path segment: the vessel holds still at the previous
waypoint until the teleport's time and is then at the new waypoint (a jump).

With ``trajectory.heading_of: left_camera`` waypoint yaws are headings of the
left camera's levelled optical axis: the body yaw is the waypoint yaw minus
the camera's yaw in the body (the same scene aims any rig's cameras alike).

Waves add sums of sinusoids to roll, pitch, yaw and heave (down); their
phases are drawn from ``np.random.default_rng([seed, 1])``.

Angles are Z-Y-X Euler angles of the body in NED (``R_ned_from_body =
Rz(yaw) Ry(pitch) Rx(roll)``, vispos.geometry); yaw is unwrapped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vispos.geometry import ned_from_body_rpy
from vispos.simulator.scenario import Scenario, Sinusoid


def _pchip_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Fritsch-Carlson slopes at the knots (shape-preserving)."""
    n = len(x)
    if n == 1:
        return np.zeros(1)
    h = np.diff(x)
    delta = np.diff(y) / h
    if n == 2:
        return np.zeros(2)
    m = np.zeros(n)
    for k in range(1, n - 1):
        if delta[k - 1] * delta[k] > 0:
            w1 = 2 * h[k] + h[k - 1]
            w2 = h[k] + 2 * h[k - 1]
            m[k] = (w1 + w2) / (w1 / delta[k - 1] + w2 / delta[k])
    # the vessel holds still outside the waypoints: zero slope at both ends keeps the
    # speed continuous there too
    return m


@dataclass(frozen=True)
class Pchip:
    """Monotone cubic Hermite interpolant; constant outside the knots."""

    x: np.ndarray
    y: np.ndarray
    m: np.ndarray

    @classmethod
    def fit(cls, x, y) -> Pchip:
        x = np.asarray(x, float)
        y = np.asarray(y, float)
        return cls(x, y, _pchip_slopes(x, y))

    def __call__(self, t, derivative: int = 0) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        if len(self.x) == 1:
            return np.full_like(t, self.y[0] if derivative == 0 else 0.0)
        tc = np.clip(t, self.x[0], self.x[-1])
        k = np.clip(np.searchsorted(self.x, tc, side="right") - 1, 0, len(self.x) - 2)
        h = self.x[k + 1] - self.x[k]
        s = (tc - self.x[k]) / h
        y0, y1, m0, m1 = self.y[k], self.y[k + 1], self.m[k] * h, self.m[k + 1] * h
        if derivative == 0:
            h00 = 2 * s**3 - 3 * s**2 + 1
            h10 = s**3 - 2 * s**2 + s
            h01 = -2 * s**3 + 3 * s**2
            h11 = s**3 - s**2
            return h00 * y0 + h10 * m0 + h01 * y1 + h11 * m1
        d00 = 6 * s**2 - 6 * s
        d10 = 3 * s**2 - 4 * s + 1
        d01 = -6 * s**2 + 6 * s
        d11 = 3 * s**2 - 2 * s
        out = (d00 * y0 + d10 * m0 + d01 * y1 + d11 * m1) / h
        return np.where((t < self.x[0]) | (t > self.x[-1]), 0.0, out)


@dataclass(frozen=True)
class _Waves:
    amp: np.ndarray  # unit of the axis (rad or m)
    omega: np.ndarray  # rad/s
    phase: np.ndarray

    @classmethod
    def make(cls, comps: list[Sinusoid], scale: float, rng: np.random.Generator) -> _Waves:
        amp = np.array([c.amplitude * scale for c in comps], float)
        omega = np.array([2 * np.pi / c.period_s for c in comps], float)
        phase = rng.uniform(0.0, 2 * np.pi, size=len(comps))
        return cls(amp, omega, phase)

    def value(self, t: np.ndarray) -> np.ndarray:
        return np.sin(np.multiply.outer(t, self.omega) + self.phase) @ self.amp

    def rate(self, t: np.ndarray) -> np.ndarray:
        return np.cos(np.multiply.outer(t, self.omega) + self.phase) @ (self.amp * self.omega)


@dataclass(frozen=True)
class TruthSamples:
    """Truth at times ``t_s`` (capture clock): arrays of equal length.

    Positions of the body origin in dock NED (m); roll/pitch/yaw Z-Y-X Euler
    angles (rad, yaw unwrapped); p, q, r body angular rates (rad/s).
    """

    t_s: np.ndarray
    p_ned_m: np.ndarray  # N x 3
    rpy_rad: np.ndarray  # N x 3
    pqr_radps: np.ndarray  # N x 3


def camera_yaw_in_body_rad(R_body_from_cam: np.ndarray) -> float:
    """Azimuth of a camera's optical axis (its z) in the body's x-y plane (rad, clockwise
    seen from above: FRD's y is to the right)."""
    z = np.asarray(R_body_from_cam, float)[:, 2]
    return float(np.arctan2(z[1], z[0]))


@dataclass(frozen=True)
class _Segment:
    t_start_s: float  # scenario time this segment starts (-inf for the first)
    north: Pchip
    east: Pchip
    yaw: Pchip


class Trajectory:
    """The truth pose of the body origin at any capture time."""

    def __init__(self, scenario: Scenario):
        self.t0_s = scenario.t0_s
        wps = scenario.trajectory.waypoints
        yaw_off = 0.0
        if scenario.trajectory.heading_of == "left_camera":
            cfg = scenario.load_rig_config()
            yaw_off = camera_yaw_in_body_rad(np.asarray(cfg.mount.R_body_from_left_cam, float))
        groups: list[list] = []
        for w in wps:
            if w.teleport or not groups:
                groups.append([])
            groups[-1].append(w)
        self._segments = []
        for k, g in enumerate(groups):
            tk = [w.t_s for w in g]
            self._segments.append(_Segment(
                -np.inf if k == 0 else g[0].t_s,
                Pchip.fit(tk, [w.north_m for w in g]), Pchip.fit(tk, [w.east_m for w in g]),
                Pchip.fit(tk, np.deg2rad([w.yaw_deg for w in g]) - yaw_off)))
        self.teleport_times_s = [scenario.t0_s + s.t_start_s for s in self._segments[1:]]
        self._down_m = scenario.trajectory.down_m
        rng = np.random.default_rng([scenario.seed, 1])
        d2r = np.pi / 180.0
        w = scenario.waves
        self._roll = _Waves.make(w.roll_deg, d2r, rng)
        self._pitch = _Waves.make(w.pitch_deg, d2r, rng)
        self._yaw_w = _Waves.make(w.yaw_deg, d2r, rng)
        self._heave = _Waves.make(w.heave_m, 1.0, rng)

    def sample(self, t_s) -> TruthSamples:
        """Truth at capture times ``t_s`` (scalar or array, seconds)."""
        t_abs = np.atleast_1d(np.asarray(t_s, float))
        t = t_abs - self.t0_s
        north = np.empty_like(t)
        east = np.empty_like(t)
        yaw_path = np.empty_like(t)
        dyaw_path = np.empty_like(t)
        ends = [s.t_start_s for s in self._segments[1:]] + [np.inf]
        for seg, t_end in zip(self._segments, ends, strict=True):
            m = (t >= seg.t_start_s) & (t < t_end)
            if m.any():
                north[m] = seg.north(t[m])
                east[m] = seg.east(t[m])
                yaw_path[m] = seg.yaw(t[m])
                dyaw_path[m] = seg.yaw(t[m], derivative=1)
        p = np.column_stack([north, east, self._down_m + self._heave.value(t)])
        roll = self._roll.value(t)
        pitch = self._pitch.value(t)
        yaw = yaw_path + self._yaw_w.value(t)
        droll = self._roll.rate(t)
        dpitch = self._pitch.rate(t)
        dyaw = dyaw_path + self._yaw_w.rate(t)
        # Euler-angle rates -> body rates (Z-Y-X)
        sr, cr = np.sin(roll), np.cos(roll)
        sp, cp = np.sin(pitch), np.cos(pitch)
        pr = droll - dyaw * sp
        qr = dpitch * cr + dyaw * cp * sr
        rr = -dpitch * sr + dyaw * cp * cr
        return TruthSamples(t_abs, p, np.column_stack([roll, pitch, yaw]),
                            np.column_stack([pr, qr, rr]))

    def pose(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """(p_ned_m (3,), R_ned_from_body (3x3)) of the body at capture time ``t_s``."""
        s = self.sample(t_s)
        return s.p_ned_m[0], ned_from_body_rpy(*s.rpy_rad[0])




def truth_times_s(scenario: Scenario, rate_hz: float = 50.0) -> np.ndarray:
    """Every true capture time of a delivered image (left and right), a ``rate_hz`` grid, and
    both sides of every teleport (1 us apart: linear interpolation keeps the jump sharp);
    sorted, unique."""
    from vispos.simulator.timing import true_capture_times_s

    n = scenario.n_frames
    t_frames = scenario.t0_s + np.arange(n) / scenario.fps
    ts = [t_frames, t_frames + scenario.stereo.right_time_offset_s,
          np.asarray(true_capture_times_s(scenario), float)]
    t_end = t_frames[-1] if n else scenario.t0_s
    ts.append(scenario.t0_s + np.arange(int(np.floor((t_end - scenario.t0_s) * rate_hz + 1e-9)) + 1) / rate_hz)
    for w in scenario.trajectory.waypoints:
        if w.teleport:
            ts.append(np.array([scenario.t0_s + w.t_s - 1e-6, scenario.t0_s + w.t_s]))
    t = np.concatenate(ts)
    t = np.unique(np.round(t, 9))
    return t


def truth_rows(scenario: Scenario, trajectory: Trajectory | None = None) -> np.ndarray:
    """N x 7 truth table in :data:`TRUTH_COLUMNS` order (yaw unwrapped)."""
    traj = trajectory or Trajectory(scenario)
    t = truth_times_s(scenario)
    s = traj.sample(t)
    return np.column_stack([t, s.p_ned_m, s.rpy_rad])
