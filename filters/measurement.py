"""What a fix measures of the state: z, h(x), H and R, and the iterated update that fuses
a capture time's fixes together.

* per-marker fixes (``stereo``, ``mono_*``): the marker centre in the body frame,
  ``h(x) = R_body<-ned(roll, pitch, yaw) (c_marker - p)`` (m, body FRD), and for a stereo
  fix (``filter.fuse_marker_yaw``) also the body yaw its marker's orientation gives,
  ``h(x) = yaw`` (see :meth:`FixModel.fuses_yaw`);
* ``multi`` fixes: the full body pose (north, east, down, roll, pitch, yaw; m, rad).

A fix's R is its own covariance (vispos/fixes: the corner-noise model propagated through
the solve) times ``filter.fix_noise_scale``, and for a per-marker fix plus the map's own
uncertainty, ``filter.map_sigma_m`` squared on each axis of the marker centre
(:meth:`FixModel.centre_noise`).

Who may touch this: vispos.filters.ekf (and the association and track helpers) build
:class:`Measurement` records with it; it knows the map, not the track.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vispos.config import FilterConfig
from vispos.filters.gating import GateResult, nis
from vispos.filters.state import (
    DIM,
    PITCH,
    POSE_H,
    POSE_IDX,
    ROLL,
    YAW,
    YAW_H,
    D,
    E,
    N,
    block_diag,
    residual,
)
from vispos.geometry import rot_x, rot_y, rot_z, wrap_angle
from vispos.records import Fix

JACOBIAN_STEP_RAD = 1e-6  # central-difference step of the attitude columns of H

# Which fix of a frame is fused when several share corners (lower first), per filter.fuse.
PRIORITY = {
    "per_marker": {"stereo": 0, "mono_left": 1, "mono_right": 1, "multi": 2},
    "multi": {"multi": 0, "stereo": 1, "mono_left": 2, "mono_right": 2},
}


def coverage(f: Fix) -> set[tuple[str, int]]:
    """The (camera, marker id) corner sets a fix is made of: two fixes that share one
    are not fused in the same capture time (their errors are the same corners')."""
    if f.method == "multi":
        return {(c, i) for c in f.extra.get("cameras", ("left", "right")) for i in f.marker_id}
    if f.method == "stereo":
        return {("left", f.marker_id), ("right", f.marker_id)}
    return {(f.method.removeprefix("mono_"), f.marker_id)}


# the state columns of the stepped angles, in Linearisation._rows' order
_STEPPED = [YAW, ROLL, PITCH]


class Linearisation:
    """The attitude terms of the marker-in-body model at one state ``x``, shared by every
    fix linearised there: ``R_ned<-body`` and the rotations at the angles stepped by
    +-``JACOBIAN_STEP_RAD`` (central differences for the attitude columns of H, the
    position columns are analytic). Computed once per state instead of once per fix;
    the numbers are those of the per-fix computation."""

    __slots__ = ("x", "p_ned_m", "R_nb", "minus_R_bn", "_rows")

    def __init__(self, x: np.ndarray):
        self.x = x
        self.p_ned_m = x[[N, E, D]]
        # R = (Rz(yaw) Ry(pitch)) Rx(roll), as ned_from_body_rpy multiplies; the factors
        # an angle step leaves unchanged are shared (same operations, same numbers)
        roll, pitch, yaw = x[ROLL], x[PITCH], x[YAW]
        eps = JACOBIAN_STEP_RAD
        Rz, Ry, Rx = rot_z(yaw), rot_y(pitch), rot_x(roll)
        Rzy = Rz @ Ry
        self.R_nb = Rzy @ Rx
        self.minus_R_bn = -self.R_nb.T
        # R_body<-ned, then R_body<-ned at yaw, roll, pitch + eps, then at - eps, stacked
        # (21 x 3): one matrix-vector product per fix instead of seven 3x3 ones. Column-major
        # like the transposed 3x3s it replaces, so BLAS takes the same path and each row's
        # dot product is the one the 3x3 gave (a row-major stack differs in the last bit
        # in most states): the same numbers, checked against the 3x3s on 20000 states
        self._rows = rows = np.empty((21, 3), order="F")
        rows[0:3] = self.R_nb.T
        for i, sgn in ((3, 1.0), (12, -1.0)):
            rows[i:i + 3] = (rot_z(yaw + sgn * eps) @ Ry @ Rx).T
            rows[i + 3:i + 6] = (Rzy @ rot_x(roll + sgn * eps)).T
            rows[i + 6:i + 9] = (Rz @ rot_y(pitch + sgn * eps) @ Rx).T

    def marker_body(self, c_ned_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(h, H) of the marker centre ``c_ned_m`` (dock NED, m) seen from the body:
        ``h = R_body<-ned (c - p)`` (m, body FRD) and d h / d x (3 x DIM)."""
        v = c_ned_m - self.p_ned_m
        w = self._rows @ v
        H = np.zeros((3, DIM))
        H[:, N:D + 1] = self.minus_R_bn
        H[:, _STEPPED] = ((w[3:12] - w[12:21]) / (2 * JACOBIAN_STEP_RAD)).reshape(3, 3).T
        return w[:3], H


class FixModel:
    """The measurement model of fixes against the map (``markers``: id -> centre, dock
    NED, m) with the filter's settings (``fix_noise_scale``, ``fuse_marker_yaw``)."""

    def __init__(self, markers: dict[int, np.ndarray], cfg: FilterConfig):
        self.markers = markers
        self.cfg = cfg
        # the factor the frames' heading scatter puts on every fix's noise, set per capture
        # time by the filter (heading.heading_budget, adapters.HeadingScatter; 1: off)
        self.scatter_scale = 1.0
        # per-fix factors on the noise for one capture time (id(fix) -> factor): the view
        # repeats of steps.view_repeats (adapters.ViewRepeats); empty: none
        self.fix_scale: dict[int, float] = {}

    def model(self, f: Fix, lin: Linearisation, with_yaw: bool = True):
        """(z, H, h, R) of a fix: measurement, Jacobian and predicted measurement h(x) at
        the state ``lin.x``, and the measurement noise. A stereo fix measures the marker
        centre in the body and, with ``fuse_marker_yaw`` (and ``with_yaw``), the body yaw
        from the marker's orientation (:meth:`fuses_yaw`)."""
        scale = self.cfg.fix_noise_scale * self.scatter_scale * self.fix_scale.get(id(f), 1.0)
        if f.method == "multi":
            z = np.concatenate([f.p_ned_m, f.rpy_rad])
            return z, POSE_H, lin.x[POSE_IDX], f.cov_pose * scale
        h, H = lin.marker_body(self.markers[f.marker_id])
        if with_yaw and self.fuses_yaw(f):
            return (np.append(f.p_marker_body_m, f.yaw_rad), np.vstack([H, YAW_H]),
                    np.append(h, lin.x[YAW]), self.noise(f))
        return f.p_marker_body_m, H, h, self.centre_noise(f)

    def centre_noise(self, f: Fix) -> np.ndarray:
        """R of a per-marker fix's marker centre (body FRD, m^2): its own covariance times
        ``fix_noise_scale``, plus ``map_sigma_m`` squared on each axis: the map is a survey,
        not the truth (a marker centre known to a millimetre or a few, its print and mount
        not perfectly flat). The map error is the same in every frame; added per frame it does
        not stop the filter averaging it over many frames, but it bounds what one frame's
        millimetre bearings can say. That matters at range, where the markers' centres across
        the line of sight are known to a millimetre and, through a hull tilted by the waves,
        tell the heading (docs/faults.md "Long range"): 0.001 m took the long-range scenes'
        outputs outside their own 99.9 % ellipse from 16 / 15 to 12 / 7 (aided / unaided,
        12 runs) and their 12-20 m NEES from 5.4 / 3.1 to 3.8 / 2.0, and made the short fault
        scenes at 4-7 m, whose simulated map is exact, underconfident (NEES 0.6-0.98): off (0)
        by default; set it to the survey's precision at sea."""
        R = f.cov_body_m2 * self.cfg.fix_noise_scale * self.scatter_scale * self.fix_scale.get(id(f), 1.0)
        s = self.cfg.map_sigma_m
        return R + (s * s) * np.eye(3) if s > 0.0 else R

    def noise(self, f: Fix) -> np.ndarray:
        """The measurement noise R of :meth:`model` (it does not depend on the state)."""
        scale = self.cfg.fix_noise_scale * self.scatter_scale * self.fix_scale.get(id(f), 1.0)
        if f.method == "multi":
            return f.cov_pose * scale
        if self.fuses_yaw(f):
            R = np.zeros((4, 4))
            R[:3, :3] = self.centre_noise(f)
            R[3, 3] = f.yaw_var_rad2 * scale
            return R
        return self.centre_noise(f)

    def fuses_yaw(self, f: Fix) -> bool:
        """Whether the fix's yaw is fused beside its marker centre (``fuse_marker_yaw``).

        Only stereo fixes: their orientation is the rigid square fitted to the triangulated
        corners, unique, with the fit's variance (vispos/fixes/solver.py rigid_rotation_cov); the
        centre is the corners' mean and the rotation their differences, uncorrelated to
        first order. A mono fix's orientation has the IPPE two-fold ambiguity (the thesis's
        heading flips) and stays out. With one marker in view and no gyro the heading is
        otherwise held only by the yaw-acceleration noise and the position swings about the
        marker with it (unaided short occlusion scene: NEES 0.19, median 4.2 cm at 4-7 m
        without; 0.44 and 1.3 cm with)."""
        return (self.cfg.fuse_marker_yaw and f.method == "stereo" and f.yaw_rad is not None
                and f.yaw_var_rad2 is not None and math.isfinite(f.yaw_rad)
                and math.isfinite(f.yaw_var_rad2) and f.yaw_var_rad2 > 0.0)

    def measure(self, f: Fix, lin: Linearisation, P: np.ndarray, p_gate: float) -> Measurement:
        """The :class:`Measurement` of fix ``f`` against the prior (``lin.x``, ``P``)."""
        z, H, h, R = self.model(f, lin)
        y = residual(z, h, f.method)
        return Measurement(f, z, H, h, R, y, H @ P @ H.T + R, p_gate, coverage(f))


@dataclasses.dataclass(slots=True)
class Measurement:
    """One fix as the filter sees it in one capture time: its model at the prior and
    what became of it.

    ``z``, ``H``, ``h``, ``R``: measurement, Jacobian, predicted measurement and noise at
    the prior (:meth:`FixModel.model`); ``y`` the innovation (angles wrapped), ``S =
    H P H^T + R``; ``p_gate`` the gate probability of its method; ``cover`` its corner
    sets (:func:`coverage`); ``gate`` the result of its gate once gated; ``verdict`` None
    while it is still to be fused, else why it is not (the gate record's reason)."""

    fix: Fix
    z: np.ndarray
    H: np.ndarray
    h: np.ndarray
    R: np.ndarray
    y: np.ndarray
    S: np.ndarray
    p_gate: float
    cover: set
    gate: GateResult | None = None
    verdict: str | None = None

    @property
    def centre(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(y, H, R) of its marker centre (a multi fix: its pose): a stereo fix without
        its marker yaw."""
        if len(self.z) == 4:
            return self.y[:3], self.H[:3], self.R[:3, :3]
        return self.y, self.H, self.R

    @property
    def nis_centre(self) -> float:
        """NIS per degree of freedom of :attr:`centre` (the adaptive noise's evidence)."""
        if len(self.z) == 4:
            return nis(self.y[:3], self.S[:3, :3]) / 3.0
        return self.gate.nis / len(self.z)


# measurement rows of one capture time above which batch_update takes its gain through the
# information form (solves of the state's size: time linear in the rows) rather than the
# innovation covariance (an m x m solve: cubic; 30 markers in view are ~300 rows). The same
# gain to rounding; a frame of two or three markers (< 30 rows) keeps the innovation form
LARGE_BATCH_ROWS = 4 * DIM


def batch_update(x0: np.ndarray, P0: np.ndarray, fixes: list[Fix], model: FixModel,
                 lin0: Linearisation | None = None, max_iter: int = 5) -> tuple[np.ndarray, np.ndarray]:
    """One iterated-EKF update with all accepted fixes of a capture time: (x, P) after it.

    Relinearising around the updated state matters at range, where the prior's heading
    uncertainty times the range is much larger than the measurement noise (a single
    linearisation would be biased). The covariance in Joseph form. ``lin0``: the
    linearisation at ``x0`` when the caller has it (gating). Over ``LARGE_BATCH_ROWS``
    rows the gain is ``(I + P H^T R^-1 H)^-1 P H^T R^-1`` (R block-diagonal, one block per
    fix), which is ``P H^T (H P H^T + R)^-1``."""
    xi = x0
    lin = lin0 if lin0 is not None and np.array_equal(lin0.x, x0) else Linearisation(x0)
    noises = [model.noise(f) for f in fixes]
    rows = [0]
    for Rf in noises:
        rows.append(rows[-1] + len(Rf))
    blocks = [slice(a, b) for a, b in zip(rows, rows[1:], strict=False)]
    large = rows[-1] > LARGE_BATCH_ROWS
    R_inv = [np.linalg.inv(Rf) for Rf in noises] if large else None
    R = None if large else block_diag(noises)
    for _ in range(max_iter):
        Hs, ys = [], []
        dx = x0 - xi
        for f in fixes:
            z, H, h, _ = model.model(f, lin)
            ys.append(residual(z, h, f.method) - H @ dx)
            Hs.append(H)
        H = np.vstack(Hs)
        y = np.concatenate(ys)
        if large:
            Hr = np.empty_like(H)  # R^-1 H, block by block
            for sl, Ri in zip(blocks, R_inv, strict=True):
                Hr[sl] = Ri @ H[sl]
            K = np.linalg.solve(np.eye(DIM) + P0 @ (H.T @ Hr), P0 @ Hr.T)
        else:
            HP = H @ P0
            S = HP @ H.T + R
            K = np.linalg.solve(S, HP).T
        x_new = x0 + K @ y
        x_new[YAW] = wrap_angle(x_new[YAW])
        done = np.abs(x_new - xi).max() < 1e-10
        xi = x_new
        if done:
            break
        lin = Linearisation(xi)
    I_KH = np.eye(DIM) - K @ H
    if large:
        KR = np.empty_like(K)
        for sl, Rf in zip(blocks, noises, strict=True):
            KR[:, sl] = K[:, sl] @ Rf
        P = I_KH @ P0 @ I_KH.T + KR @ K.T
    else:
        P = I_KH @ P0 @ I_KH.T + K @ R @ K.T
    return xi, 0.5 * (P + P.T)
