"""What the MAVLink bridge sends, as data, and when an estimate is withheld.

In: a profile name (``outputs.mavlink.profile``), an estimate's ``status``, a
:class:`~vispos.records.NavEstimate`. Out: the messages sent per healthy estimate
(:data:`PROFILES`), the default and least send rates (:data:`PROFILE_RATE_HZ`,
:data:`PROFILE_MIN_RATE_HZ`), the autopilot's delay parameter (:data:`DELAY_PARAMETER`),
the STATUSTEXT and HEARTBEAT ``system_status`` per status (:data:`STATUS_TEXT`,
:data:`SYSTEM_STATUS_FOR`), and the reasons an estimate is withheld (``_suppress_reason``,
:data:`NOT_NEWER`, :data:`PREDICTION`), which the bridge counts and the daemon reports.

What a newcomer may touch: a new profile is a row in each table here (its messages are
encoded in :meth:`vispos.bridges.mavlink.MavlinkBridge.send_estimate`); texts stay within
MAVLink's 50 characters. The configured values (``rate_hz``, ``profile``) are the config's
(``outputs.mavlink``); these are the protocol's facts and the per-profile defaults.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from vispos.records import NavEstimate

# An estimate stamped more than this after the clock's now is "in the future" (s).
FUTURE_TOLERANCE_S = 0.001
NOT_NEWER = "not newer than the last sent"
# An estimate no fix was fused into (the filter's prediction): the autopilot's EKF predicts
# as well, and fusing ours as a measurement would count the earlier fixes twice.
PREDICTION = "prediction, no fix fused"

# What each autopilot's external-navigation input takes, sent per healthy estimate.
PROFILES = {
    "ardupilot": ("VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"),
    "px4": ("ODOMETRY",),
}
# Per profile: default maximum send rate (Hz) and the least rate the autopilot
# needs to fuse it. ArduPilot's EKF3 wants external navigation at >= 4 Hz;
# PX4's EKF2 is tuned for about 30 Hz vision input.
PROFILE_RATE_HZ = {"ardupilot": 20.0, "px4": 30.0}
PROFILE_MIN_RATE_HZ = {"ardupilot": 4.0, "px4": 15.0}
# The autopilot parameter that compensates the capture -> arrival delay.
DELAY_PARAMETER = {"ardupilot": "VISO_DELAY_MS", "px4": "EKF2_EV_DELAY"}


# Our status -> (MAV_SEVERITY, STATUSTEXT) when it changes; at most 50 characters.
STATUS_TEXT = {
    "init": (mavlink2.MAV_SEVERITY_NOTICE, "vispos: initialising, output withheld"),
    "ok": (mavlink2.MAV_SEVERITY_INFO, "vispos: tracking, sending vision position"),
    "coasting": (mavlink2.MAV_SEVERITY_WARNING, "vispos: coasting, no marker fix, withheld"),
    "lost": (mavlink2.MAV_SEVERITY_CRITICAL, "vispos: lost, output stopped"),
}

# Our status -> MAV_STATE in HEARTBEAT.system_status.
SYSTEM_STATUS_FOR = {
    None: mavlink2.MAV_STATE_BOOT,  # no estimate seen yet
    "init": mavlink2.MAV_STATE_STANDBY,
    "ok": mavlink2.MAV_STATE_ACTIVE,
    "coasting": mavlink2.MAV_STATE_CRITICAL,  # degraded, output stopped
    "lost": mavlink2.MAV_STATE_CRITICAL,
}


def _suppress_reason(est: NavEstimate) -> str | None:
    """Why ``est`` must not be sent, or None."""
    if est.status != "ok":
        return f"status {est.status}"
    if not est.fused:
        return PREDICTION
    if not math.isfinite(est.t_s) or est.t_s < 0.0:
        return "time not finite or negative"
    with np.errstate(over="ignore", invalid="ignore"):  # 1e39 -> inf is what we test for
        values = np.concatenate(
            [
                np.asarray(est.p_ned_m, dtype=np.float32).ravel(),
                np.asarray([est.roll_rad, est.pitch_rad, est.yaw_rad], dtype=np.float32),
                np.asarray(est.cov_pose, dtype=np.float32).ravel(),
            ]
        )
    if not np.all(np.isfinite(values)):
        return "non-finite value"
    return None
