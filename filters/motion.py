"""The motion model: how the state and its covariance move over ``dt`` seconds.

Constant velocity in north/east (white acceleration noise ``accel_noise_mps2``),
constant yaw rate (white yaw acceleration, ``q_yaw``), heave, roll and pitch
mean-reverting (Ornstein-Uhlenbeck) around the waterline (``down_mean_m``) and level
trim with the configured amplitudes and time constants (a floating hull does not drift
in height or tilt; without this, two markers at one height leave height and pitch
degenerate), a random-walk gyro bias, and the autopilot's roll/pitch bias as a slow
Gauss-Markov process (``attitude_bias_sigma_rad``, ``attitude_bias_time_s``).

Who may touch this: pure functions of the settings and the adaptive terms handed in
(the adapters own those); vispos.filters.ekf applies the result to its filterpy EKF.
"""

from __future__ import annotations

import numpy as np

from vispos.config import FilterConfig
from vispos.filters.state import (
    BIAS,
    DIM,
    PITCH,
    PITCH_BIAS,
    ROLL,
    ROLL_BIAS,
    VD,
    VE,
    VN,
    YAW,
    YAWRATE,
    D,
    E,
    N,
)


def motion_q(dt: float, cfg: FilterConfig, q_yaw: float) -> np.ndarray:
    """The horizontal motion's process noise over ``dt`` (s): white acceleration on north
    and east (``accel_noise_mps2``) and white yaw acceleration of density ``q_yaw``
    (rad/s^2), each on its position and rate (before the adaptive ``q_scale``)."""
    Q = np.zeros((DIM, DIM))
    for p, v, q in ((N, VN, cfg.accel_noise_mps2), (E, VE, cfg.accel_noise_mps2),
                    (YAW, YAWRATE, q_yaw)):
        q2 = q * q
        Q[p, p] = q2 * dt ** 3 / 3.0
        Q[p, v] = Q[v, p] = q2 * dt ** 2 / 2.0
        Q[v, v] = q2 * dt
    return Q


def transition(dt: float, cfg: FilterConfig, q_yaw: float, q_scale: float, heave_var_m2: float,
               bias_sigma_rad: float) -> tuple[np.ndarray, np.ndarray, float]:
    """(F, Q, a_d) over ``dt`` (s): the state transition, the process noise and the heave's
    decay factor (the caller adds ``(1 - a_d) down_mean_m`` to the predicted height).

    ``q_yaw``: the yaw-acceleration density (rad/s^2) the adapters chose; ``q_scale``: the
    adaptive process-noise scale (not applied to the tilt bias, which drifts at its own
    pace whatever the sea state); ``heave_var_m2``: the heave's learned variance;
    ``bias_sigma_rad``: the autopilot's tilt-bias prior."""
    F = np.eye(DIM)
    F[N, VN] = F[E, VE] = dt
    F[YAW, YAWRATE] = dt
    Q = motion_q(dt, cfg, q_yaw)
    a_d = np.exp(-dt / cfg.heave_time_s)
    a_t = np.exp(-dt / cfg.tilt_time_s)
    F[D, D] = a_d
    F[VD, VD] = 0.0  # vertical velocity is not modelled (reported as 0)
    F[ROLL, ROLL] = F[PITCH, PITCH] = a_t
    Q[D, D] = heave_var_m2 * (1.0 - a_d * a_d)
    Q[ROLL, ROLL] = Q[PITCH, PITCH] = cfg.tilt_sigma_rad ** 2 * (1.0 - a_t * a_t)
    Q[BIAS, BIAS] = cfg.gyro_bias_noise_radps2 ** 2 * dt
    a_b = np.exp(-dt / cfg.attitude_bias_time_s)
    F[ROLL_BIAS, ROLL_BIAS] = F[PITCH_BIAS, PITCH_BIAS] = a_b
    Q *= q_scale
    Q[ROLL_BIAS, ROLL_BIAS] = Q[PITCH_BIAS, PITCH_BIAS] = bias_sigma_rad ** 2 * (1.0 - a_b * a_b)
    return F, Q, a_d
