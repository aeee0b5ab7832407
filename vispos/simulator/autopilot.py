"""The autopilot's ATTITUDE stream as the simulated vessel would report it.

Errors modelled (docs/formats.md ``attitude.csv``): white noise and a constant bias
(``tilt_bias_deg``, default none: a board not levelled to the cameras) on roll/pitch; body
rates from the true motion plus white noise plus a constant gyro bias; a
compass yaw with a constant offset (steel quay) plus white noise, wrapped to
[-pi, pi) as MAVLink ATTITUDE gives it. Seeded by ``[seed, 5]``.
"""

from __future__ import annotations

import numpy as np

from vispos.geometry import wrap_angle
from vispos.simulator.scenario import Scenario
from vispos.simulator.trajectory import Trajectory


def attitude_times_s(scenario: Scenario) -> np.ndarray:
    a = scenario.attitude
    n = int(np.floor(scenario.duration_s * a.rate_hz + 1e-9)) + 1
    return scenario.t0_s + np.arange(n) / a.rate_hz


def attitude_rows(scenario: Scenario, trajectory: Trajectory | None = None) -> np.ndarray:
    """N x 7 array in :data:`ATTITUDE_COLUMNS` order; empty (0 x 7) when disabled."""
    a = scenario.attitude
    if not a.enabled:
        return np.zeros((0, 7))
    traj = trajectory or Trajectory(scenario)
    t = attitude_times_s(scenario)
    s = traj.sample(t)
    rng = np.random.default_rng([scenario.seed, 5])
    d2r = np.pi / 180.0
    n = len(t)
    tilt = (s.rpy_rad[:, :2] + np.asarray(a.tilt_bias_deg) * d2r
            + a.tilt_noise_deg * d2r * rng.standard_normal((n, 2)))
    yaw = wrap_angle(s.rpy_rad[:, 2] + a.compass_offset_deg * d2r
                     + a.compass_noise_deg * d2r * rng.standard_normal(n))
    rates = (s.pqr_radps + np.asarray(a.gyro_bias_degps) * d2r
             + a.rate_noise_degps * d2r * rng.standard_normal((n, 3)))
    return np.column_stack([t, tilt, yaw, rates])
