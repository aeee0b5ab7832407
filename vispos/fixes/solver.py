"""The pose solver and covariance algebra behind the fixes (pure maths on arrays).

:class:`PoseProblem` and :func:`levenberg_marquardt`: the multi-marker body pose that
minimises the whitened reprojection error over every camera's corners;
:func:`multi_covariance` its 6x6 covariance (with a sigma-point check of the Jacobian's
neighbourhood), :func:`gn_covariance` a Gauss-Newton covariance, :func:`pose_cov` /
:func:`sandwich` their propagation, :func:`arc_position_cov` the position error that
an attitude error causes at a lever arm, :func:`rigid_rotation_cov` (and the
correlated-corner form) the rotation covariance of a rigid square fitted to four
triangulated corners, :func:`euler_rate_matrix` body rates -> Euler-angle rates;
where the cost is far from quadratic, a fix's covariance widened by what its own fit shows:
:func:`fit_scale` (its residual), :func:`minima_spread` (the solve's other minimum),
:func:`ippe_yaw_variance` (a mono heading over IPPE's two solutions).
"""

from __future__ import annotations

import math

import numpy as np

from vispos.geometry import (
    CameraGeometry,
    ned_from_body_rpy,
    ned_from_body_rpy_derivatives,
    project_points,
    projection_params,
    rpy_from_ned_from_body,
    wrap_angle,
)


def sandwich(cov: np.ndarray, J: np.ndarray, S: np.ndarray, w: float) -> np.ndarray:
    """Covariance of a least-squares estimate (Jacobian ``J`` of the residuals it was solved
    on) whose covariance assuming independent residuals was ``cov``, when the residuals
    divided by ``w`` (1 / their sigma; 1 for whitened ones) have the correlation ``S``:
    ``w^2 cov J^T S J cov`` (``S`` = identity gives ``cov`` back). ``S`` may also be its
    diagonal blocks (k x b x b, the residuals in k consecutive groups of b, independent
    between groups: a multi solve's markers): the sum over the blocks, in time linear in
    the residuals, not quadratic."""
    A = cov @ J.T * w
    if S.ndim == 3:
        k, b, _ = S.shape
        Ab = A.reshape(len(A), k, b).transpose(1, 0, 2)  # k x n x b
        C = (Ab @ S @ Ab.transpose(0, 2, 1)).sum(axis=0)
    else:
        C = A @ S @ A.T
    return 0.5 * (C + C.T)


def pose_cov(J: np.ndarray, S: np.ndarray | None) -> np.ndarray | None:
    """Gauss-Newton covariance of a pose solved on whitened residuals with Jacobian ``J``
    and correlation ``S`` (None: independent residuals; or its diagonal blocks, as
    :func:`sandwich` takes them)."""
    cov = gn_covariance(J, 1.0)
    if cov is not None and S is not None:
        cov = sandwich(cov, J, S, 1.0)
    return cov


def arc_position_cov(R_nb: np.ndarray, q_body_m: np.ndarray, C_rot: np.ndarray) -> np.ndarray:
    """3x3 NED covariance (m^2) of a pose's position from its rotation error to second order.

    The body sits at ``centroid - R q`` (``q_body_m``: the corners' centroid in the body
    frame, ``R_nb``: R_ned_from_body); a body rotation error w (rad, covariance ``C_rot``,
    R -> R exp([w]x)) moves it by ``-R (w x q)`` to first order, which the linear covariance
    holds, and by ``-1/2 R (w x (w x q))`` to second: a quadratic form w^T A_i w per axis,
    of mean tr(A_i C) and covariance 2 tr(A_i C A_j C) for Gaussian w, uncorrelated with the
    first-order term. Returned as that covariance plus the mean squared (the estimate, the
    cost's minimum, is not moved), as the filter reports its heading arc."""
    q = np.asarray(q_body_m, float)
    # w x (w x q) = (w . q) w - (w . w) q: component i is w^T (sym(q e_i^T) - q_i I) w
    A = [-0.5 * (0.5 * (np.outer(q, e) + np.outer(e, q)) - q[i] * _EYE3) for i, e in enumerate(_EYE3)]
    AC = [a @ C_rot for a in A]
    m = np.array([np.trace(ac) for ac in AC])
    C = np.array([[2.0 * np.trace(AC[i] @ AC[j]) for j in range(3)] for i in range(3)])
    C += np.outer(m, m)
    return R_nb @ C @ R_nb.T


# sigma-point turns of the multi pose smaller than this (rad) leave its Jacobian as it is
MULTI_NEIGHBOURHOOD_MIN_RAD = math.radians(0.25)


def multi_covariance(problem: PoseProblem, x: np.ndarray, J: np.ndarray,
                      S: np.ndarray | None) -> np.ndarray | None:
    """6x6 covariance of the multi pose ``x`` = (p_ned_m, rpy_rad) (m, rad): the Gauss-Newton
    covariance (``J``: d whitened residual / d x at x; ``S``: the residuals' correlation, its
    diagonal blocks as :func:`sandwich` takes them, or None) taken over the pose's rotational
    neighbourhood, plus the position's second-order rotation term (:func:`arc_position_cov`).

    At range two markers on a wall fix the pitch of the body to a degree or two (the
    planar flip's valley); the body position swings about the markers with it, and the
    Gauss-Newton covariance at the estimate follows the estimate's own pitch: where that is
    a few degrees low it put the range to the markers to 7 mm when the error was 4 cm.
    Averaged over the six points at +-sqrt(3) sigma along the rotation's principal axes
    (the unscented transform's, position held in the local frame) and with the arc term,
    a simulated 10 m pose with Gaussian corner noise had a horizontal NEES of 3.5 instead
    of 6.2 (2 is honest; the covariance at the true pose gives 2.2); the thesis docking's
    multi fixes at 7-12 m 9.7 -> 6.6, and with ``filter.fuse: multi`` its filtered NEES
    8.2 -> 3.3 (2026-12-22)."""
    cov = pose_cov(J, S)
    if cov is None:
        return None
    R, q = problem.local_from_pose(x)
    Ei = np.linalg.inv(euler_rate_matrix(x[3], x[4]))  # d rpy -> body rotation vector
    Cw = Ei @ cov[3:, 3:] @ Ei.T
    lam, V = np.linalg.eigh(0.5 * (Cw + Cw.T))
    # the sigma points along the axes whose turn is large enough to change the Jacobian,
    # all in one evaluation (the others stand for the estimate's own covariance, twice)
    axes = [k for k in range(3) if not 3.0 * lam[k] < MULTI_NEIGHBOURHOOD_MIN_RAD ** 2]
    Rs = [R @ rotation_from_vector(sgn * math.sqrt(3.0 * max(lam[k], 0.0)) * V[:, k])
          for k in axes for sgn in (1.0, -1.0)]
    covs = [cov] * 6
    if Rs:
        Cs = pose_cov_many(problem.pose_jacobians(problem.local_jacobians(Rs, q), Rs, q), S)
        if Cs is None:  # degenerate beside the estimate: keep the estimate's own
            covs = [cov]
        else:
            for i, k in enumerate(axes):
                covs[2 * k], covs[2 * k + 1] = Cs[2 * i], Cs[2 * i + 1]
    cov = np.mean(covs, axis=0)
    Cw = Ei @ cov[3:, 3:] @ Ei.T
    cov[:3, :3] += arc_position_cov(R, q, 0.5 * (Cw + Cw.T))
    return 0.5 * (cov + cov.T)


def gn_covariance(J: np.ndarray, sigma_px: float) -> np.ndarray | None:
    """sigma^2 (J^T J)^-1, or None if the geometry is degenerate."""
    JtJ = J.T @ J
    if not np.all(np.isfinite(JtJ)):
        return None
    ev = np.abs(np.linalg.eigvalsh(JtJ))  # J^T J symmetric: its 2-norm condition number
    if not ev.min() * 1e12 >= ev.max():
        return None
    C = np.linalg.inv(JtJ)
    # symmetric to the last bit: inv() of an ill-conditioned J^T J (multi pose at range) is
    # not, by more than the finite check's 1e-6 relative tolerance
    return sigma_px ** 2 * (0.5 * (C + C.T))


def gn_covariance_many(J: np.ndarray, sigma_px: float | np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray]:
    """:func:`gn_covariance` of m Jacobians at once (m x n x p): (m x p x p covariances,
    m bools: not degenerate; a degenerate one's covariance is left zero). ``sigma_px``: one
    corner sigma (px) for all, or one each. One stacked eigvalsh and inverse: the same
    per-matrix LAPACK calls as one at a time."""
    JtJ = J.transpose(0, 2, 1) @ J
    ok = np.isfinite(JtJ).all(axis=(1, 2))
    C = np.zeros_like(JtJ)
    if ok.any():
        ev = np.abs(np.linalg.eigvalsh(JtJ[ok]))
        ok[ok] = ev.min(axis=1) * 1e12 >= ev.max(axis=1)
    if ok.any():
        Ci = np.linalg.inv(JtJ[ok])
        s2 = np.broadcast_to(np.asarray(sigma_px, float) ** 2, ok.shape)[ok]
        C[ok] = s2[:, None, None] * (0.5 * (Ci + Ci.transpose(0, 2, 1)))
    return C, ok


def sandwich_each(cov: np.ndarray, J: np.ndarray, S: np.ndarray, w: np.ndarray) -> np.ndarray:
    """:func:`sandwich` of m estimates at once, each with its own covariance, Jacobian,
    correlation and ``w`` (m x p x p, m x n x p, m x n x n, m)."""
    A = cov @ J.transpose(0, 2, 1) * np.asarray(w, float)[:, None, None]
    C = A @ S @ A.transpose(0, 2, 1)
    return 0.5 * (C + C.transpose(0, 2, 1))


def sandwich_many(cov: np.ndarray, J: np.ndarray, S: np.ndarray) -> np.ndarray:
    """:func:`sandwich` (``w`` = 1) of m covariances and Jacobians at once (m x p x p,
    m x n x p); ``S`` one correlation for all (n x n) or its k diagonal blocks (k x b x b)."""
    A = cov @ J.transpose(0, 2, 1)  # m x p x n
    if S.ndim == 3:
        k, b, _ = S.shape
        Ab = A.reshape(A.shape[0], A.shape[1], k, b).transpose(0, 2, 1, 3)  # m x k x p x b
        C = (Ab @ S @ Ab.transpose(0, 1, 3, 2)).sum(axis=1)
    else:
        C = A @ S @ A.transpose(0, 2, 1)
    return 0.5 * (C + C.transpose(0, 2, 1))


def pose_cov_many(J: np.ndarray, S: np.ndarray | None) -> np.ndarray | None:
    """:func:`pose_cov` of m Jacobians at once (m x n x 6 -> m x 6 x 6), or None if any is
    degenerate."""
    cov, ok = gn_covariance_many(J, 1.0)
    if not ok.all():
        return None
    return cov if S is None else sandwich_many(cov, J, S)


class PoseProblem:
    """Whitened reprojection residuals of one body pose over mapped corners seen by one or
    more cameras, with analytic Jacobians (one numpy pass per camera, no OpenCV calls).

    ``parts``: (camera, Nx3 corners in NED (m), Nx2 observed pixels, N corner sigmas (px)).
    The solve runs on a local parametrisation that is well conditioned at range: the body
    rotation ``R_ned_from_body`` updated by a body-frame rotation vector, and ``q_body_m``,
    the centroid of all the corners in the body frame (rotating about the markers moves q
    not at all, so the long valley of (position, Euler angles) at range is a straight one).
    """

    def __init__(self, parts: list[tuple[CameraGeometry, np.ndarray, np.ndarray, np.ndarray]]):
        self.Xn = np.concatenate([p[1] for p in parts]).astype(float)
        self.obs_px = np.concatenate([p[2] for p in parts]).astype(float)
        self.w = 1.0 / np.concatenate([np.asarray(p[3], float) for p in parts])
        self.w_col, self.w_col3 = self.w[:, None], self.w[:, None, None]  # broadcast views
        self.centroid_ned_m = self.Xn.mean(axis=0)
        self.rel = self.Xn - self.centroid_ned_m
        # per camera: its rows, R_body_from_cam, camera centre in body; per point: the camera's
        # projection parameters (one projection pass for all cameras)
        self.cams = []
        i = 0
        for cam, Xn, _, _ in parts:
            self.cams.append((slice(i, i + len(Xn)), cam.R_body_from_cam, cam.t_body_cam_m))
            i += len(Xn)
        params = [projection_params(cam.K, cam.D) for cam, *_ in parts]
        if len(parts) == 1:
            self.params = params[0]
        else:
            # one value per point only where the cameras differ (the distortion terms all
            # cameras leave at zero stay scalars: project_points skips them)
            counts = [len(p[1]) for p in parts]
            self.params = tuple(
                params[0][k] if all(pr[k] == params[0][k] for pr in params)
                else np.repeat([pr[k] for pr in params], counts) for k in range(12))
        self.pc = np.empty_like(self.Xn)
        self.R_bc_t = np.empty((len(self.Xn), 3, 3))  # R_cam_from_body per point
        for sl, R_bc, _ in self.cams:
            self.R_bc_t[sl] = R_bc.T

    def local_from_pose(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(R_ned_from_body, q_body_m) of x = (p_ned_m, rpy_rad)."""
        R = ned_from_body_rpy(x[3], x[4], x[5])
        return R, (self.centroid_ned_m - x[:3]) @ R

    def pose_from_local(self, R: np.ndarray, q: np.ndarray) -> np.ndarray:
        return np.concatenate([self.centroid_ned_m - R @ q, rpy_from_ned_from_body(R)])

    def evaluate(self, R: np.ndarray, q: np.ndarray, jacobian: bool = True):
        """Whitened residuals r (2N: u, v per corner) at the local pose and, with
        ``jacobian``, J = d r / d (body rotation vector, q_body_m) (2N x 6) and the
        rotation part of the second-order term sum(r_k d2 r_k) of the cost's Hessian (3x3).

        That term is what makes the cost at range far from its Gauss-Newton model (the
        markers swing about their centroid; the projection's own curvature is negligible
        there): with it the solve is a Newton one and converges in a few steps."""
        a = self.rel @ R  # corners relative to the centroid, body axes
        pb = a + q
        n = len(pb)
        pc = self.pc
        for sl, R_bc, t_bc in self.cams:
            np.matmul(pb[sl] - t_bc, R_bc, out=pc[sl])
        px, Jc = project_points(pc, self.params, jacobian)
        r = px
        r -= self.obs_px
        r *= self.w_col
        if not jacobian:
            return r.ravel(), None, None
        Jc *= self.w_col3
        Jb = Jc @ self.R_bc_t  # d r / d body point
        # pb(omega) = expm(-[omega]x) a + q = a + a x omega + 1/2 omega x (omega x a) + ...
        # so d r / d omega (row v of Jb) = v x a
        J = np.empty((n, 2, 6))
        J[:, :, 3:] = Jb
        v0, v1, v2 = Jb[:, :, 0], Jb[:, :, 1], Jb[:, :, 2]
        a0, a1, a2 = a[:, 0:1], a[:, 1:2], a[:, 2:3]
        J[:, :, 0] = v1 * a2 - v2 * a1
        J[:, :, 1] = v2 * a0 - v0 * a2
        J[:, :, 2] = v0 * a1 - v1 * a0
        g = np.einsum("nk,nkj->nj", r, Jb)  # sum_k r_k d r_k / d pb, per corner
        G = g.T @ a
        S = 0.5 * (G + G.T) - G.trace() * _EYE3
        return r.ravel(), J.reshape(2 * n, 6), S

    def pose_jacobian(self, J_local: np.ndarray, R: np.ndarray, q: np.ndarray) -> np.ndarray:
        """d residual / d (p_ned_m, rpy_rad) from the local Jacobian (chain rule, exact)."""
        return J_local @ self._pose_from_local_T(R, q)

    def local_jacobians(self, Rs: list[np.ndarray], q: np.ndarray) -> np.ndarray:
        """The Jacobian of :meth:`evaluate` (d r / d (body rotation vector, q_body_m)) at m
        rotations ``Rs`` and one ``q``, in one pass over all m x N points (m x 2N x 6)."""
        m, n = len(Rs), len(self.rel)
        a = np.matmul(self.rel, np.stack(Rs))  # m x N x 3
        pb = a + q
        pc = np.empty_like(pb)
        for sl, R_bc, t_bc in self.cams:
            np.matmul(pb[:, sl] - t_bc, R_bc, out=pc[:, sl])
        params = tuple(v if np.ndim(v) == 0 else np.tile(v, m) for v in self.params)
        _, Jc = project_points(pc.reshape(-1, 3), params, True)
        Jc = Jc.reshape(m, n, 2, 3)
        Jc *= self.w_col3
        Jb = Jc @ self.R_bc_t
        J = np.empty((m, n, 2, 6))
        J[..., 3:] = Jb
        v0, v1, v2 = Jb[..., 0], Jb[..., 1], Jb[..., 2]
        a0, a1, a2 = a[..., 0:1], a[..., 1:2], a[..., 2:3]
        J[..., 0] = v1 * a2 - v2 * a1
        J[..., 1] = v2 * a0 - v0 * a2
        J[..., 2] = v0 * a1 - v1 * a0
        return J.reshape(m, 2 * n, 6)

    def pose_jacobians(self, J_local: np.ndarray, Rs: list[np.ndarray], q: np.ndarray) -> np.ndarray:
        """:meth:`pose_jacobian` of m local Jacobians (m x 2N x 6) at rotations ``Rs``."""
        return J_local @ np.stack([self._pose_from_local_T(R, q) for R in Rs])

    def _pose_from_local_T(self, R: np.ndarray, q: np.ndarray) -> np.ndarray:
        """d local / d (p_ned_m, rpy_rad) at (R, q): :meth:`pose_jacobian`'s J_local factor."""
        x = self.pose_from_local(R, q)
        _, dR = ned_from_body_rpy_derivatives(x[3], x[4], x[5])
        T = np.zeros((6, 6))
        d = self.centroid_ned_m - x[:3]
        for k in range(3):
            W = R.T @ dR[k]  # skew: the body rotation vector of d rpy_k
            T[:3, 3 + k] = (W[2, 1], W[0, 2], W[1, 0])
            T[3:, 3 + k] = d @ dR[k]
        T[3:, :3] = -R.T
        return T


# constants of the multi solve's inner loop (built once, not per evaluation)
_EYE3 = np.eye(3)
_EYE3.flags.writeable = False
_DIAG6 = np.diag_indices(6)


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues' formula), radians."""
    th = math.sqrt(float(w @ w))
    w0, w1, w2 = w.tolist()  # Python floats: the 3x3 is built without numpy scalars
    K = np.array([[0.0, -w2, w1], [w2, 0.0, -w0], [-w1, w0, 0.0]])
    if th < 1e-12:
        return _EYE3 + K
    return _EYE3 + (math.sin(th) / th) * K + ((1.0 - math.cos(th)) / (th * th)) * (K @ K)


# a solve whose iterate comes within this many standard deviations of a minimum already
# found (and within MINIMUM_SAME_RAD of it in every angle, as close as two minima the multi
# fix counts as one) goes on to that minimum: levenberg_marquardt stops there
MINIMUM_JOIN_SIGMA = 0.5
MINIMUM_SAME_RAD = math.radians(2.0)


def joins_minimum(x: np.ndarray, cost: float,
                  minima: list[tuple[np.ndarray, np.ndarray, float]]) -> bool:
    """Whether pose ``x`` = (p_ned_m, rpy_rad) of whitened cost ``cost`` lies in the quadratic
    bowl of one of ``minima`` (pose, d residual / d pose there, its cost): within
    ``MINIMUM_JOIN_SIGMA`` standard deviations (the Mahalanobis length of the difference in
    J^T J, angles wrapped) and ``MINIMUM_SAME_RAD`` in each angle, and no more than
    ``MINIMUM_JOIN_SIGMA^2 + 1`` above its cost (the bowl's own prediction is <=
    ``MINIMUM_JOIN_SIGMA^2``: a cost far above it is not that bowl). A descent from there
    ends at that minimum, to within the solve's tolerance."""
    for x_m, J_m, cost_m in minima:
        d = x - x_m
        d[3:] = wrap_angle(d[3:])
        if (np.abs(d[3:]).max() < MINIMUM_SAME_RAD and cost <= cost_m + MINIMUM_JOIN_SIGMA ** 2 + 1.0):
            Jd = J_m @ d
            if Jd @ Jd < MINIMUM_JOIN_SIGMA ** 2:
                return True
    return False


def levenberg_marquardt(problem: PoseProblem, x0: np.ndarray, iters: int = 50,
                         step_tol_sigma: float = 1e-6,
                         minima: list[tuple[np.ndarray, np.ndarray, float]] = ()):
    """Damped Newton (Levenberg-Marquardt) on the pose's whitened reprojection residuals.

    Starts at x0 = (p_ned_m, rpy_rad); steps on the problem's local parametrisation with
    the analytic Jacobian and the Hessian J^T J + S (S: the rotation's second-order term,
    see ``PoseProblem.evaluate``; plain Gauss-Newton where that is not positive definite,
    between the two flip minima). Converged when the next (nearly undamped) step
    is below ``step_tol_sigma`` standard deviations of the solution (its Mahalanobis length
    in J^T J), or when no smaller cost is found (damping above 1e6). Returns (x, J, r) with
    J = d r / d x at the solution, or (None, None, None) for a singular or non-finite solve,
    and for one that joins one of ``minima`` (minima already found from other starts, as
    (pose, J, cost): :func:`joins_minimum`): the rest of its descent would find that minimum
    again (the multi fix solves from both planar PnP poses; most frames have one minimum)."""
    R, q = problem.local_from_pose(np.asarray(x0, dtype=float))
    r, J, S = problem.evaluate(R, q)
    cost = r @ r
    lam = 1e-3
    tol2 = step_tol_sigma ** 2
    for _ in range(iters):
        A = J.T @ J
        g = J.T @ r
        d = A.diagonal()
        if not (np.isfinite(A).all() and np.isfinite(S).all()) or d.min() <= 0.0:
            return None, None, None
        H = A.copy()
        H[:3, :3] += S
        H[_DIAG6] += lam * d
        try:
            dx = -solve_pd(H, g)
        except np.linalg.LinAlgError:
            try:
                dx = -solve_pd(A + lam * np.diag(d), g)
            except np.linalg.LinAlgError:
                return None, None, None
        if lam <= 1e-3 and dx @ A @ dx < tol2:
            break  # the (nearly undamped) Newton step is negligible: at the minimum
        Rn = R @ rotation_from_vector(dx[:3])
        qn = q + dx[3:]
        rn, Jn, Sn = problem.evaluate(Rn, qn)
        cn = rn @ rn
        if cn < cost:
            R, q, r, J, S, cost = Rn, qn, rn, Jn, Sn, cn
            lam = max(lam / 10, 1e-9)
            if minima and joins_minimum(problem.pose_from_local(R, q), cost, minima):
                return None, None, None
        else:
            lam *= 10
            if lam > 1e6:
                break
    x = problem.pose_from_local(R, q)
    if not np.all(np.isfinite(x)) or not np.all(np.isfinite(J)):
        return None, None, None
    return x, problem.pose_jacobian(J, R, q), r


def solve_pd(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """A^-1 b for a symmetric positive definite A (Cholesky; LinAlgError if it is not)."""
    np.linalg.cholesky(A)
    return np.linalg.solve(A, b)


def rigid_rotation_cov(X4: np.ndarray, cov4: np.ndarray) -> np.ndarray:
    """Covariance (K x 3 x 3, rad^2) of K rigid square fits' rotation error, from the
    corners' triangulation covariances.

    ``X4`` (K x 4 x 3, m): the fitted corners in the left-camera frame; ``cov4`` (K x 4 x 3
    x 3, m^2): each corner's covariance (independent corners). A rotation error w (camera
    frame, R -> exp([w]x) R) moves corner i by w x r_i = A_i w, A_i = -[r_i]x (r_i: the
    corner about the centre); the least-squares fit recovers w = M^-1 sum A_i^T dX_i with
    M = sum A_i^T A_i (sum A_i = 0: the centre drops out, and with equal C_i the rotation
    is uncorrelated with the centre), so cov w = M^-1 (sum A_i^T C_i A_i) M^-1. For a
    square of side s whose corners have depth noise sz, the rotations about the square's
    in-plane axes have variance about sz^2 / s^2 (the rough 2 tr(C) / s^2 used before was
    twice that)."""
    A, At, Mi = rotation_fit_terms(X4)
    cw = Mi @ (At @ cov4 @ A).sum(axis=1) @ Mi
    return 0.5 * (cw + np.swapaxes(cw, -1, -2))


def rotation_fit_terms(X4: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, A^T, M^-1) of :func:`rigid_rotation_cov` for K x 4 x 3 fitted corners: A_i =
    -[r_i]x per corner (K x 4 x 3 x 3), M = sum A_i^T A_i."""
    r = X4 - X4.mean(axis=1, keepdims=True)
    A = np.zeros(r.shape[:2] + (3, 3))
    A[..., 0, 1], A[..., 0, 2] = r[..., 2], -r[..., 1]
    A[..., 1, 0], A[..., 1, 2] = -r[..., 2], r[..., 0]
    A[..., 2, 0], A[..., 2, 1] = r[..., 1], -r[..., 0]
    At = np.swapaxes(A, -1, -2)
    return A, At, np.linalg.inv((At @ A).sum(axis=1))


def rigid_rotation_cov_correlated(X4: np.ndarray, Jq: np.ndarray, SL: np.ndarray,
                                   SR: np.ndarray, C_lr: np.ndarray | None = None) -> np.ndarray:
    """:func:`rigid_rotation_cov` with each image's corners correlated: the rotation error
    w = M^-1 sum A_i^T dX_i with dX_i = J_i (du_L, dv_L, du_R, dv_R)_i, so w = G_L e_L +
    G_R e_R over the 8 pixel coordinates of each image, and cov w = G_L S_L G_L^T + G_R S_R
    G_R^T. ``Jq`` (K x 4 x 3 x 4): each corner's triangulation Jacobian already scaled by
    its image's corner sigma; ``SL``, ``SR`` (K x 8 x 8): the corner correlations
    (:meth:`FixSettings.corner_correlation`); ``C_lr`` (K x 8, or None): the correlation of
    each left pixel coordinate with the same coordinate of the same corner in the right image
    (:meth:`FixSettings.phase_correlation`), adding ``G_L C G_R^T + G_R C G_L^T``."""
    _, At, Mi = rotation_fit_terms(X4)
    AJ = At @ Jq  # K x 4 x 3 x 4: d (A_i^T dX_i) / d pixels of corner i
    GL = Mi @ AJ[..., :2].transpose(0, 2, 1, 3).reshape(-1, 3, 8)
    GR = Mi @ AJ[..., 2:].transpose(0, 2, 1, 3).reshape(-1, 3, 8)
    cw = GL @ SL @ GL.transpose(0, 2, 1) + GR @ SR @ GR.transpose(0, 2, 1)
    if C_lr is not None:
        x = (GL * C_lr[:, None, :]) @ GR.transpose(0, 2, 1)
        cw += x + x.transpose(0, 2, 1)
    return 0.5 * (cw + np.swapaxes(cw, -1, -2))


def euler_rate_matrix(roll_rad: float, pitch_rad: float) -> np.ndarray:
    """E with d(roll, pitch, yaw) = E w for a small body-frame rotation w (R_ned<-body ->
    R exp([w]x)), Z-Y-X Euler angles."""
    sr, cr = math.sin(roll_rad), math.cos(roll_rad)
    cp = max(math.cos(pitch_rad), 1e-6)
    tp = math.sin(pitch_rad) / cp
    return np.array([[1.0, sr * tp, cr * tp], [0.0, cr, -sr], [0.0, sr / cp, cr / cp]])


def other_minimum_weight(delta_chi2: float) -> float:
    """The weight of a fit's other minimum whose chi-square is ``delta_chi2`` above the
    chosen one's, the two taken as equally likely beforehand: ``1 / (1 + exp(delta / 2))``
    (1/2 for an equal fit, 0 for a far worse one; overflow-safe)."""
    half = 0.5 * delta_chi2
    return 1.0 / (1.0 + math.exp(min(half, 700.0))) if half > -700.0 else 1.0


def ippe_yaw_variance(yaw_var: float, d_yaw_rad: float, reproj_px: float, alt_reproj_px: float,
                      sigma_px: float) -> float:
    """The heading variance (rad^2) of a mono fix: its own solution's curvature
    ``yaw_var`` widened by the other IPPE solution ``d_yaw_rad`` away, in proportion to how
    well that one fits too: ``yaw_var + w d^2`` with ``w = 1 / (1 + exp(chi2_alt / 2 -
    chi2 / 2))``, each solution's chi-square ``8 reproj^2 / sigma^2`` (OpenCV's reprojection
    error is the rms over the 8 corner coordinates; ``sigma_px`` the corner noise).

    A marker far away (tens of pixels) sees its two planar poses nearly equally well and
    the cost between them is a flat valley, not a parabola: measured on the long-range
    scenes (12 runs, 2 rigs), mono headings at 8-20 m were off by 2.4-2.9 times their own
    sigma (15-25 % beyond 3 sigma), also where the other camera or a multi fix had picked
    the solution; with the spread of the two solutions, 0.5-0.9 (under 1.1 % beyond 3).
    The mean stays the chosen solution. Near, the other solution fits far worse (w -> 0)
    and nothing changes."""
    if not (math.isfinite(d_yaw_rad) and math.isfinite(alt_reproj_px) and sigma_px > 0.0):
        return yaw_var
    # chi-square 8 reproj^2 / sigma^2 per solution
    w = other_minimum_weight(8.0 * (alt_reproj_px ** 2 - reproj_px ** 2) / sigma_px ** 2)
    return yaw_var + w * d_yaw_rad * d_yaw_rad


def fit_scale(chi2: float, dof: int, z: float = 2.0) -> float:
    """How much a fit's covariance is widened for a residual larger than its corner noise
    explains: the reduced chi-square ``chi2 / dof`` less ``z`` of its standard errors
    (``sqrt(2 / dof)``), at least 1. An honest fit (reduced chi-square about 1) keeps its
    covariance in all but 2.3 % of fits; one whose corners are worse than their sigma
    (a marker seen by one camera at dusk, its corners pulled by glare) is widened by what
    its own residual shows (the Birge ratio, one-sided)."""
    if dof <= 0 or not math.isfinite(chi2):
        return 1.0
    return max(1.0, chi2 / dof - z * math.sqrt(2.0 / dof))


def minima_spread(cov: np.ndarray, x: np.ndarray, x_alt: np.ndarray,
                  delta_chi2: float) -> tuple[np.ndarray, float]:
    """(covariance, w): a multi pose's 6x6 covariance (north, east, down, roll, pitch, yaw) widened by the
    solve's other minimum ``x_alt`` in proportion to how well it fits: ``cov + w d d^T``, ``d``
    the difference (angles wrapped), ``w = 1 / (1 + exp(delta_chi2 / 2))`` with
    ``delta_chi2`` its cost above the chosen one's (whitened residuals). The same reasoning
    as :func:`ippe_yaw_variance`: at range the markers' planar poses leave two minima with a
    flat valley between, and the curvature at one claims too much (multi headings at
    12-16 m were 2.5x their own sigma over the long-range scenes, one 11 deg off at a claimed
    0.84). A minimum that fits far worse (``delta_chi2`` of tens) adds nothing."""
    if not (math.isfinite(delta_chi2) and np.all(np.isfinite(x_alt))):
        return cov, 0.0
    w = other_minimum_weight(delta_chi2)
    if w < 1e-12:
        return cov, 0.0
    d = np.asarray(x_alt, float) - np.asarray(x, float)
    d[3:] = wrap_angle(d[3:])
    return cov + w * np.outer(d, d), w
