"""The filter's state vector: its indices, the fixed measurement matrices over it, and
the rewindable parts' common base.

State (dock NED, body FRD)::

    0 north_m   1 east_m   2 down_m
    3 vn_mps    4 ve_mps   5 vd_mps
    6 yaw_rad   7 yaw_rate_radps
    8 roll_rad  9 pitch_rad
    10 gyro_bias_radps   (bias of the autopilot's Euler yaw rate)
    11 att_roll_bias_rad  12 att_pitch_bias_rad   (the autopilot's roll/pitch minus the
       vision body's: a mounting misalignment, a slowly varying AHRS error)

The vertical velocity state is kept for the log format and is always 0.

Who may touch this: every part of vispos.filters reads it; nothing here knows fixes,
frames or configuration.
"""

from __future__ import annotations

import numpy as np

from vispos.geometry import wrap_angle

N, E, D, VN, VE, VD, YAW, YAWRATE, ROLL, PITCH, BIAS, ROLL_BIAS, PITCH_BIAS = range(13)
DIM = 13
TILT_BIAS = [ROLL_BIAS, PITCH_BIAS]
POSE_IDX = [N, E, D, ROLL, PITCH, YAW]
TIME_EPS_S = 1e-9  # times closer than this are the same instant (float rounding of sums)

POSE_H = np.zeros((6, DIM))  # a multi fix: the body pose (north, east, down, roll, pitch, yaw)
for _r, _c in enumerate(POSE_IDX):
    POSE_H[_r, _c] = 1.0
YAW_H = np.zeros((1, DIM))  # a stereo fix's marker yaw: the body yaw
YAW_H[0, YAW] = 1.0
TILT_H = np.zeros((2, DIM))  # the autopilot's roll and pitch: the body's plus its bias
TILT_H[0, ROLL] = TILT_H[0, ROLL_BIAS] = TILT_H[1, PITCH] = TILT_H[1, PITCH_BIAS] = 1.0


def block_diag(blocks: list[np.ndarray]) -> np.ndarray:
    """The block-diagonal matrix of square ``blocks``, in order."""
    n = sum(len(b) for b in blocks)
    out = np.zeros((n, n))
    k = 0
    for b in blocks:
        out[k:k + len(b), k:k + len(b)] = b
        k += len(b)
    return out


def residual(z: np.ndarray, hz: np.ndarray, method: str) -> np.ndarray:
    """``z - h(x)`` with the angle components wrapped to (-pi, pi]: a multi pose's
    roll/pitch/yaw, a stereo fix's marker yaw (its 4th component), and every component
    of ``method == "angles"`` (the autopilot's roll, pitch or compass yaw)."""
    y = np.asarray(z, float) - np.asarray(hz, float)
    if method == "multi":
        y[3:] = wrap_angle(y[3:])
    elif len(y) > 3:
        y[3:] = wrap_angle(y[3:])
    elif method == "angles":
        y = wrap_angle(y)
    return y


def copy_value(v):
    """A copy of one state value that later changes to the original cannot reach."""
    if isinstance(v, list):
        return list(v)  # lists of immutable items (floats, tuples, Fix records)
    if isinstance(v, np.ndarray):
        return v.copy()
    return v


class Rewindable:
    """A part of the filter whose attributes later inputs change, all of them rewound.

    ``state()`` copies every attribute except those named in ``CONFIG`` (what the part
    was built with), ``restore()`` puts such a copy back: a rewind (late input) restores
    each part from the state it had before that input. A new attribute is rewound
    without anyone remembering to list it; one that must not be, goes in ``CONFIG``
    with its reason (a forgotten adaptive term broke the bit-identical replay of late
    inputs, the bug the old positional snapshot invited)."""

    CONFIG: dict[str, str] = {}

    def state(self) -> dict:
        return {k: copy_value(v) for k, v in vars(self).items() if k not in self.CONFIG}

    def restore(self, state: dict) -> None:
        for k, v in state.items():
            setattr(self, k, copy_value(v))
