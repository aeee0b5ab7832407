"""Navigation EKF in the dock frame, on filterpy, with gating before every update.

State (dock NED, body FRD)::

    0 north_m   1 east_m   2 down_m
    3 vn_mps    4 ve_mps   5 vd_mps
    6 yaw_rad   7 yaw_rate_radps
    8 roll_rad  9 pitch_rad
    10 gyro_bias_radps   (bias of the autopilot's Euler yaw rate)

Motion model: constant velocity in north/east/down (white acceleration
noise), constant yaw rate (white yaw acceleration), roll and pitch random walks
(wave motion), a random-walk gyro bias.

Measurements:

* per-marker fixes (``stereo``, ``mono_*``): the marker centre in the body
  frame, ``h(x) = R_body<-ned(roll, pitch, yaw) (c_marker - p)``. Because the
  full 3-D attitude enters, roll and pitch from waves level each observation:
  they are states, fed by the autopilot's attitude when it is available and
  otherwise observed through the markers (several markers in view, or one
  marker over time).
* ``multi`` fixes: the full body pose (north, east, down, roll, pitch, yaw).
* autopilot attitude (``attitude.csv`` / MAVLink ATTITUDE): roll and pitch
  directly; the body rates converted to an Euler yaw rate, measuring
  ``yaw_rate + gyro_bias``. The compass yaw is off by degrees near steel
  quays and is only fused when ``use_compass_yaw`` is set.

Per frame, fixes that share corner measurements are not fused twice: a
``multi`` fix covers every per-marker fix from the same camera images, a
``stereo`` fix covers both monos of its marker. The covered fixes get a gate
record with ``reason = "redundant: ..."``.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import ExtendedKalmanFilter

from vispos.config import FilterConfig
from vispos.filters.gating import chi2_threshold, gate, nis
from vispos.geometry import ned_from_body_rpy, wrap_angle
from vispos.records import AttitudeSample, Fix, GateRecord, NavEstimate

N, E, D, VN, VE, VD, YAW, YAWRATE, ROLL, PITCH, BIAS = range(11)
DIM = 11
POSE_IDX = [N, E, D, ROLL, PITCH, YAW]
ANGLE_IDX = (YAW, ROLL, PITCH)
INIT_MIN_FIXES = 3
TIME_EPS_S = 1e-9  # times closer than this are the same instant (float rounding of sums)


def _coverage(f: Fix) -> set[tuple[str, int]]:
    if f.method == "multi":
        return {(c, i) for c in f.extra.get("cameras", ("left", "right")) for i in f.marker_id}
    if f.method == "stereo":
        return {("left", f.marker_id), ("right", f.marker_id)}
    return {(f.method.removeprefix("mono_"), f.marker_id)}


_PRIORITY = {"multi": 0, "stereo": 1, "mono_left": 2, "mono_right": 2}


class NavFilter:
    """The dock-frame EKF: feed frames of fixes and attitude samples in time order.

    ``markers_ned_m`` maps marker id -> marker centre in the dock frame (m).
    """

    def __init__(self, markers_ned_m: dict[int, np.ndarray], settings: FilterConfig):
        self.markers = {int(k): np.asarray(v, float) for k, v in markers_ned_m.items()}
        self.cfg = settings
        self._ekf = ExtendedKalmanFilter(dim_x=DIM, dim_z=3)
        self.initialised = False
        self.t_s: float | None = None
        self.n_inits = 0
        self.t_last_accept: float | None = None
        self.accepted_since_init = 0
        self.t_first_fix: float | None = None
        self.last_attitude: AttitudeSample | None = None
        self.attitude_rejected = 0

    # -- public -----------------------------------------------------------------
    @property
    def reset_counter(self) -> int:
        return max(self.n_inits - 1, 0)

    def process_attitude(self, a: AttitudeSample) -> None:
        """Fuse one autopilot attitude sample (roll/pitch, yaw rate, optional compass)."""
        if not self.cfg.use_attitude:
            return
        self.last_attitude = a
        if not self.initialised or (self.t_s is not None and a.t_s < self.t_s - TIME_EPS_S):
            return
        self._predict(a.t_s)
        thr = self.cfg.gate_probability
        s2 = self.cfg.attitude_tilt_sigma_rad ** 2
        self._update_linear(np.array([a.roll_rad, a.pitch_rad]), [ROLL, PITCH],
                            np.diag([s2, s2]), thr)
        cphi, sphi = np.cos(a.roll_rad), np.sin(a.roll_rad)
        ctheta = max(np.cos(a.pitch_rad), 1e-3)
        psi_dot = (a.pitchspeed_radps * sphi + a.yawspeed_radps * cphi) / ctheta
        H = np.zeros((1, DIM))
        H[0, YAWRATE] = 1.0
        H[0, BIAS] = 1.0
        self._update(np.array([psi_dot]), H, lambda x: H @ x,
                     np.array([[self.cfg.gyro_noise_radps ** 2]]), thr, count_attitude=True)
        if self.cfg.use_compass_yaw:
            self._update_linear(np.array([a.yaw_rad]), [YAW],
                                np.array([[self.cfg.compass_sigma_rad ** 2]]), thr)

    def process_frame(self, t_s: float, fixes: list[Fix]) -> tuple[list[GateRecord], NavEstimate | None]:
        """Fuse the fixes of one frame captured at ``t_s``; return gate records and the estimate.

        The estimate is None while the filter is not initialised (and after
        the one ``lost`` record that ends a track).
        """
        gates: list[GateRecord] = []
        order = sorted(range(len(fixes)), key=lambda i: (_PRIORITY.get(fixes[i].method, 3), i))
        if self.t_s is not None and t_s < self.t_s - TIME_EPS_S:
            for f in fixes:
                gates.append(self._record(f, False, None, None,
                                          f"out_of_order: t {f.t_s:.3f} < filter time {self.t_s:.3f}"))
            return gates, None
        if fixes and self.t_first_fix is None:
            self.t_first_fix = t_s

        if self.initialised:
            self._predict(t_s)
            est = self._status_check(t_s)
            if est is not None and est.status == "lost":
                for f in fixes:
                    gates.append(self._record(f, False, None, None, "lost: filter reset"))
                self._reset()
                return gates, est

        if not self.initialised:
            init_idx = self._choose_init(t_s, [fixes[i] for i in order])
            if init_idx is None:
                for f in fixes:
                    gates.append(self._record(f, False, None, None, "waiting for initialisation"))
                return gates, None
            init_fix = [fixes[i] for i in order][init_idx]
            self._initialise(t_s, init_fix)

        prior_x = self._ekf.x.copy()
        prior_P = self._ekf.P.copy()
        used: set[tuple[str, int]] = set()
        for i in order:
            f = fixes[i]
            if f.t_s < self.t_s - TIME_EPS_S:
                gates.append(self._record(f, False, None, None,
                                          f"out_of_order: t {f.t_s:.3f} < filter time {self.t_s:.3f}"))
                continue
            cov = _coverage(f)
            if cov & used:
                d2, thr = self._nis_at(f, prior_x, prior_P)
                gates.append(self._record(f, False, d2, thr,
                                          "redundant: its corners are in a fused fix of this frame"))
                continue
            if f.method not in _PRIORITY:
                gates.append(self._record(f, False, None, None, f"unknown method {f.method!r}"))
                continue
            self._predict(f.t_s)
            g = self._update_fix(f)
            gates.append(self._record(f, g.accepted, g.nis, g.threshold, g.reason))
            if g.accepted:
                used |= cov
                self.t_last_accept = f.t_s
                self.accepted_since_init += 1
        self._predict(t_s)
        return gates, self._estimate(t_s, self._status(t_s))

    # -- initialisation -----------------------------------------------------------
    def _choose_init(self, t_s: float, fixes: list[Fix]) -> int | None:
        limit2 = self.cfg.init_max_pos_sigma_m ** 2
        for k, f in enumerate(fixes):
            if f.method == "multi" and np.linalg.eigvalsh(f.cov_ned_m2[:2, :2]).max() < limit2:
                return k
        if self.t_first_fix is None or t_s - self.t_first_fix < self.cfg.init_wait_for_multi_s:
            return None
        for k, f in enumerate(fixes):
            if (f.method != "multi" and f.p_ned_m is not None and f.yaw_rad is not None
                    and np.linalg.eigvalsh(f.cov_ned_m2[:2, :2]).max() < limit2):
                return k
        return None

    def _initialise(self, t_s: float, f: Fix) -> None:
        x = np.zeros(DIM)
        P = np.zeros((DIM, DIM))
        if f.method == "multi":
            x[[N, E, D]] = f.p_ned_m
            x[[ROLL, PITCH, YAW]] = f.rpy_rad
            idx = [N, E, D, ROLL, PITCH, YAW]
            P[np.ix_(idx, idx)] = f.cov_pose * self.cfg.fix_noise_scale
        else:
            x[[N, E, D]] = f.p_ned_m
            x[YAW] = f.yaw_rad
            P[np.ix_([N, E, D], [N, E, D])] = f.cov_ned_m2
            P[YAW, YAW] = f.yaw_var_rad2
            P[ROLL, ROLL] = P[PITCH, PITCH] = np.deg2rad(3.0) ** 2
            a = self.last_attitude
            if a is not None and self.cfg.use_attitude:
                x[ROLL], x[PITCH] = a.roll_rad, a.pitch_rad
                P[ROLL, ROLL] = P[PITCH, PITCH] = self.cfg.attitude_tilt_sigma_rad ** 2
        P[VN, VN] = P[VE, VE] = 1.0 ** 2
        P[VD, VD] = 0.3 ** 2
        P[YAWRATE, YAWRATE] = np.deg2rad(10.0) ** 2
        P[BIAS, BIAS] = np.deg2rad(1.0) ** 2
        x[YAW] = wrap_angle(x[YAW])
        self._ekf.x = x
        self._ekf.P = P
        self.t_s = t_s
        self.initialised = True
        self.n_inits += 1
        self.accepted_since_init = 0
        self.t_last_accept = t_s

    def _reset(self) -> None:
        self.initialised = False
        self.t_first_fix = None

    # -- prediction ---------------------------------------------------------------
    def _predict(self, t_s: float) -> None:
        dt = t_s - self.t_s
        if dt <= 0.0:
            return
        F = np.eye(DIM)
        F[N, VN] = F[E, VE] = F[D, VD] = dt
        F[YAW, YAWRATE] = dt
        Q = np.zeros((DIM, DIM))
        for p, v, q in ((N, VN, self.cfg.accel_noise_mps2), (E, VE, self.cfg.accel_noise_mps2),
                        (D, VD, self.cfg.vert_accel_noise_mps2),
                        (YAW, YAWRATE, self.cfg.yaw_accel_noise_radps2)):
            q2 = q * q
            Q[p, p] = q2 * dt ** 3 / 3.0
            Q[p, v] = Q[v, p] = q2 * dt ** 2 / 2.0
            Q[v, v] = q2 * dt
        Q[ROLL, ROLL] = Q[PITCH, PITCH] = self.cfg.tilt_rate_noise_radps ** 2 * dt
        Q[BIAS, BIAS] = self.cfg.gyro_bias_noise_radps2 ** 2 * dt
        self._ekf.F = F
        self._ekf.Q = Q
        self._ekf.predict()
        self._ekf.x[YAW] = wrap_angle(self._ekf.x[YAW])
        self.t_s = t_s

    # -- updates --------------------------------------------------------------------
    def _fix_model(self, f: Fix):
        """(z, H, hx, R) of a fix, linearised at the current state."""
        scale = self.cfg.fix_noise_scale
        if f.method == "multi":
            z = np.concatenate([f.p_ned_m, f.rpy_rad])
            H = np.zeros((6, DIM))
            for r, c in enumerate(POSE_IDX):
                H[r, c] = 1.0
            return z, H, (lambda x: x[POSE_IDX]), f.cov_pose * scale
        c = self.markers[f.marker_id]
        hx = _marker_body_fn(c)
        H = _marker_body_jacobian(self._ekf.x, c)
        return f.p_marker_body_m, H, hx, f.cov_body_m2 * scale

    def _nis_at(self, f: Fix, x: np.ndarray, P: np.ndarray) -> tuple[float, float]:
        keep_x, keep_P = self._ekf.x, self._ekf.P
        self._ekf.x, self._ekf.P = x, P
        try:
            z, H, hx, R = self._fix_model(f)
            y = _residual(z, hx(x), f.method)
            d2 = nis(y, H @ P @ H.T + R)
        finally:
            self._ekf.x, self._ekf.P = keep_x, keep_P
        return d2, chi2_threshold(len(z), self.cfg.gate_probability)

    def _update_fix(self, f: Fix):
        if f.method != "multi" and f.marker_id not in self.markers:
            return gate(np.zeros(1), np.eye(1), 0.5).__class__(False, float("nan"), float("nan"),
                                                               "marker not in map")
        z, H, hx, R = self._fix_model(f)
        return self._update(z, H, hx, R, self.cfg.gate_probability,
                            method=f.method)

    def _update(self, z, H, hx, R, probability, method: str = "", count_attitude=False):
        x = self._ekf.x
        y = _residual(z, hx(x), method)
        S = H @ self._ekf.P @ H.T + R
        g = gate(y, S, probability)
        if not g.accepted:
            if count_attitude:
                self.attitude_rejected += 1
            return g
        self._ekf.update(z, HJacobian=lambda _x: H, Hx=hx, R=R,
                         residual=lambda a, b: _residual(a, b, method))
        self._ekf.x[YAW] = wrap_angle(self._ekf.x[YAW])
        self._ekf.P = 0.5 * (self._ekf.P + self._ekf.P.T)
        return g

    def _update_linear(self, z, idx, R, probability):
        H = np.zeros((len(idx), DIM))
        for r, c in enumerate(idx):
            H[r, c] = 1.0
        return self._update(z, H, lambda x: H @ x, R, probability, method="angles",
                            count_attitude=True)

    # -- outputs --------------------------------------------------------------------
    def _status(self, t_s: float) -> str:
        since = t_s - self.t_last_accept
        if since > self.cfg.lost_after_s:
            return "lost"
        if since > self.cfg.coast_after_s:
            return "coasting"
        if self.accepted_since_init < INIT_MIN_FIXES:
            return "init"
        return "ok"

    def _status_check(self, t_s: float) -> NavEstimate | None:
        st = self._status(t_s)
        return self._estimate(t_s, st) if st == "lost" else None

    def _estimate(self, t_s: float, status: str) -> NavEstimate:
        x, P = self._ekf.x, self._ekf.P
        cov_pose = P[np.ix_(POSE_IDX, POSE_IDX)].copy()
        return NavEstimate(t_s=t_s, p_ned_m=x[[N, E, D]].copy(), v_ned_mps=x[[VN, VE, VD]].copy(),
                           roll_rad=float(x[ROLL]), pitch_rad=float(x[PITCH]), yaw_rad=float(x[YAW]),
                           cov_ned_m2=P[:3, :3].copy(), yaw_var_rad2=float(P[YAW, YAW]),
                           cov_pose=cov_pose, status=status, reset_counter=self.reset_counter)

    @staticmethod
    def _record(f: Fix, accepted: bool, d2, thr, reason: str) -> GateRecord:
        return GateRecord(f.t_s, f.marker_id, f.method, accepted,
                          None if d2 is None else float(d2), None if thr is None else float(thr), reason)


def _residual(z: np.ndarray, hz: np.ndarray, method: str) -> np.ndarray:
    y = np.asarray(z, float) - np.asarray(hz, float)
    if method == "multi":
        y[3:] = wrap_angle(y[3:])
    elif method == "angles":
        y = wrap_angle(y)
    return y


def _marker_body_fn(c: np.ndarray):
    def hx(x: np.ndarray) -> np.ndarray:
        R_nb = ned_from_body_rpy(x[ROLL], x[PITCH], x[YAW])
        return R_nb.T @ (c - x[[N, E, D]])
    return hx


def _marker_body_jacobian(x: np.ndarray, c: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """d h / d x for the marker-in-body measurement (analytic in p, numeric in angles)."""
    H = np.zeros((3, DIM))
    R_nb = ned_from_body_rpy(x[ROLL], x[PITCH], x[YAW])
    H[:, [N, E, D]] = -R_nb.T
    hx = _marker_body_fn(c)
    for k in ANGLE_IDX:
        xp = x.copy()
        xm = x.copy()
        xp[k] += eps
        xm[k] -= eps
        H[:, k] = (hx(xp) - hx(xm)) / (2 * eps)
    return H
