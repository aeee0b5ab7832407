"""Which fixes of a frame belong together and which to believe: the choices between
alternatives that the filter's prediction decides.

* an unsynchronised pair (the cameras disagree on every marker): which camera's fixes
  to keep (:func:`one_camera_of_unsynchronised`);
* an ambiguous multi fix (two pose minima, the planar flip): which minimum
  (:func:`resolve_by_prediction`, :func:`alternative`);
* fixes of one capture time that each passed their gate but disagree together
  (:func:`joint_inconsistent`, :func:`lone_monos_off_the_rest`).

Who may touch this: pure functions of the fixes, the prior (x, P) and the settings;
vispos.filters.steps calls them and writes the gate records.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import numpy as np

from vispos.config import FilterConfig
from vispos.filters.gating import chi2_threshold, gate, nis
from vispos.filters.measurement import FixModel, Linearisation, Measurement
from vispos.filters.state import block_diag, residual
from vispos.geometry import wrap_angle
from vispos.records import Fix


def alternative(f: Fix) -> Fix:
    """The other pose minimum of an ambiguous multi fix (same covariance), as a Fix."""
    p = np.asarray(f.extra["alt_p_ned_m"], float)
    rpy = np.asarray(f.extra["alt_rpy_rad"], float)
    extra = {k: v for k, v in f.extra.items() if k not in ("alt_p_ned_m", "alt_rpy_rad")}
    extra.update(alt_p_ned_m=f.p_ned_m.tolist(), alt_rpy_rad=f.rpy_rad.tolist(), flipped=True)
    return Fix(f.t_s, f.marker_id, f.method, None, None, p, f.cov_ned_m2, float(rpy[2]),
               f.yaw_var_rad2, f.range_m, f.reproj_px, f.frame_index, rpy, f.cov_pose, f.skew_s, extra)


def resolve_by_prediction(f: Fix, x: np.ndarray, P: np.ndarray, model: FixModel,
                          lin: Linearisation | None = None) -> Fix:
    """An ambiguous multi fix: the pose minimum that fits the prediction ``x``, ``P``
    (``lin``: the linearisation at ``x`` when the caller has it); any other fix as it is."""
    if not f.extra.get("ambiguous"):
        return f
    alt = alternative(f)

    def d2(g: Fix) -> float:
        z, H, h, R = model.model(g, lin)
        return nis(residual(z, h, g.method), H @ P @ H.T + R)

    if lin is None:
        lin = Linearisation(x)
    return f if d2(f) <= d2(alt) else alt


def camera_of(f: Fix) -> str:
    """The camera(s) a fix comes from: ``left``, ``right``, or ``left+right``."""
    return (f.method.removeprefix("mono_") if f.method.startswith("mono")
            else "+".join(f.extra.get("cameras", ["?"])))


def one_camera_of_unsynchronised(fixes: list[Fix], x0: np.ndarray, P0: np.ndarray, model: FixModel,
                                 cfg: FilterConfig, priority: dict[str, int],
                                 gate_probability: Callable[[str], float]
                                 ) -> tuple[list[Fix], list[tuple[Fix, str]]]:
    """Of an unsynchronised pair's fixes (``extra["unsynchronised"]``: the cameras disagree
    on every marker, vispos.fixes.maker) keep one camera's: (the fixes kept, [(fix, why)]
    of those not).

    The camera kept is the one whose fixes all pass their gate against the prediction
    while the other camera's do not, or, when both pass, the one whose NIS (less its dof,
    summed over its fixes) is lower by filter.advanced.unsync_decide_d2 (a marker whose
    fixes fail in both cameras, a phantom copy, does not count either way); when both pass
    and neither is clearly better (a prediction coasted over a dropped frame is too loose
    to tell), the ``unsynchronised_prefer`` camera's (default the left: the pair's
    reference, whose stamp the frame carries; a dropped or free-running trigger gives right
    images from another instant), its fixes widened by the other camera's
    (:func:`widened_by_the_other_camera`). Otherwise (neither fits, or no preference) none."""
    uns = [f for f in fixes if f.extra.get("unsynchronised")]
    if not uns:
        return fixes, []
    lin0 = Linearisation(x0)
    results: list[tuple[str, object, bool, float]] = []  # (camera, marker key, passes, NIS - dof)
    for f in uns:
        if f.method not in priority or (f.method != "multi" and f.marker_id not in model.markers):
            continue
        g = f if f.method != "multi" else resolve_by_prediction(f, x0, P0, model, lin0)
        z, H, h, R = model.model(g, lin0)
        r = gate(residual(z, h, g.method), H @ P0 @ H.T + R, gate_probability(g.method))
        key = ("multi", tuple(f.marker_id)) if f.method == "multi" else f.marker_id
        results.append((camera_of(f), key, r.accepted, r.nis - len(z)))
    # a marker whose fixes fail in every camera (a phantom copy kept, a decoy) tells the
    # cameras nothing: it would be gated away from either, so it does not decide
    told = {key for _, key, ok, _ in results if ok}
    fits: dict[str, bool] = {}
    excess: dict[str, float] = {}  # per camera: sum of (NIS - dof) over its telling fixes
    for c, key, ok, ex in results:
        if key not in told:
            continue
        fits[c] = fits.get(c, True) and ok
        excess[c] = excess.get(c, 0.0) + ex
    fit = sorted(c for c, ok in fits.items() if ok)
    keep = None
    by_preference = False
    if len(fits) >= 2 and len(fit) == 1:
        keep = fit[0]
    elif len(fit) >= 2:
        # both fit their gates: the better by a clear likelihood margin, else the preferred
        # camera (the pair's reference, whose stamp the frame carries), else neither
        best, second = sorted(fit, key=lambda c: excess[c])[:2]
        if excess[second] - excess[best] >= cfg.advanced.unsync_decide_d2:
            keep = best
        elif cfg.unsynchronised_prefer in fit:
            keep, by_preference = cfg.unsynchronised_prefer, True
    refused = []
    for f in uns:
        if keep is not None and camera_of(f) == keep:
            continue
        if keep is None:
            why = "unsynchronised pair: the prediction does not tell which camera is right"
        elif by_preference:
            why = (f"unsynchronised pair: the prediction does not tell which camera is right; "
                   f"the {keep} camera's fixes are fused (filter.unsynchronised_prefer)")
        else:
            why = (f"unsynchronised pair: the {camera_of(f)} camera's fixes do not fit the "
                   f"prediction (the {keep} camera's do)")
        refused.append((f, why))
    kept = [f for f in fixes if not f.extra.get("unsynchronised") or camera_of(f) == keep]
    if by_preference:
        kept = [widened_by_the_other_camera(f, uns, keep) if f.extra.get("unsynchronised")
                else f for f in kept]
    return kept, refused


def widened_by_the_other_camera(f: Fix, uns: list[Fix], keep: str) -> Fix:
    """A fix of the camera an undecided unsynchronised pair is fused by preference
    (``filter.unsynchronised_prefer``), its covariance widened by how far the other
    camera's fix of the same marker (a multi fix: the other camera's pose) lies from it:
    cov + d d^T. Were the other camera the one of the pair's instant, the fused position
    would be off by about d; widened, it is honest either way (the sample with its stale
    right images, preferring the right camera: NEES 351, outputs 27 cm off at a
    centimetre sigma, without the widening). A marker the other camera does not see takes
    the largest of the others' d d^T."""
    others = [g for g in uns if camera_of(g) != keep]
    if f.method == "multi":
        alt = [g for g in others if g.method == "multi" and g.cov_pose is not None]
        if not alt:
            return f
        d = np.concatenate([f.p_ned_m - alt[0].p_ned_m, wrap_angle(f.rpy_rad - alt[0].rpy_rad)])
        return dataclasses.replace(f, cov_pose=f.cov_pose + np.outer(d, d),
                                   cov_ned_m2=f.cov_ned_m2 + np.outer(d[:3], d[:3]))
    if f.p_marker_body_m is None or f.cov_body_m2 is None:
        return f
    diffs = {g.marker_id: f.p_marker_body_m - g.p_marker_body_m if g.marker_id == f.marker_id
             else None for g in others if g.method != "multi" and g.p_marker_body_m is not None}
    d = diffs.get(f.marker_id)
    if d is None:
        same = [g for g in others if g.method != "multi" and g.p_marker_body_m is not None]
        mine = {g.marker_id: g for g in uns if camera_of(g) == keep and g.method != "multi"
                and g.p_marker_body_m is not None}
        cands = [mine[g.marker_id].p_marker_body_m - g.p_marker_body_m for g in same if g.marker_id in mine]
        if not cands:
            return f
        d = max(cands, key=lambda v: float(v @ v))
    return dataclasses.replace(f, cov_body_m2=f.cov_body_m2 + np.outer(d, d),
                               cov_ned_m2=None if f.cov_ned_m2 is None else f.cov_ned_m2 + np.outer(d, d))


def joint_inconsistent(batch: list[Measurement], P0: np.ndarray, cfg: FilterConfig) -> dict[int, str]:
    """The fixes of one capture time that passed their gates one by one, checked together:
    {index in ``batch``: reason} of those to keep out (their marker centres, a multi fix's
    pose: :attr:`Measurement.centre`, at the prior ``P0``).

    Each fix is gated against the prior alone; under a wide prior (a track just
    restarted, its velocity unknown) fixes that disagree with one another can each pass,
    and fused together they pull the state to a compromise none of them supports, with
    the small covariance of all of them (the held-out rehearsal, its right images refused
    as late: a phantom copy among three mono fixes put outputs 2 m off at a 1.5 cm sigma,
    unaided the iterated update ran 134 m off, reported ok). Their marker centres'
    innovations, stacked, against ``H (filter.advanced.joint_prior_inflation P0) H^T + R``
    (the prior widened, so that fixes agreeing with one another but not with a lagging
    prior, as in a hard turn, are not the question), have a chi-square NIS when they
    agree. While it is over ``filter.advanced.joint_margin`` times its ``gate_probability``
    quantile, the fix whose removal lowers it most (relative to its limit) is kept out,
    until the rest agree or one is left. Only a gross disagreement: the fixes' errors are
    heavy-tailed (a marker yaw's median NEES is a fifth of its mean) and correlated
    between markers in a blurred frame, so at the quantile itself good fixes went (unaided
    hard turn: 34 kept out, NEES 2.5 -> 65); the phantom's joint NIS was 2.4 million on 9
    dof."""
    ys, Hs, Rs = (list(c) for c in zip(*(m.centre for m in batch), strict=True))
    p = cfg.gate_probability
    P_wide = P0 * cfg.advanced.joint_prior_inflation

    def joint(ix: list[int]) -> tuple[float, int]:
        H = np.vstack([Hs[i] for i in ix])
        y = np.concatenate([ys[i] for i in ix])
        return nis(y, H @ P_wide @ H.T + block_diag([Rs[i] for i in ix])), len(y)

    def limit(m: int) -> float:
        return cfg.advanced.joint_margin * chi2_threshold(m, p)

    keep = list(range(len(batch)))
    d2, m = joint(keep)
    out: dict[int, str] = {}
    while len(keep) > 1 and d2 > limit(m):
        trials = [(joint([j for j in keep if j != i]), i) for i in keep]
        (d2_new, m_new), worst = min(trials, key=lambda t: t[0][0] / limit(t[0][1]))
        out[worst] = (f"inconsistent: the frame's fixes disagree together (joint NIS {d2:.1f} > "
                      f"{limit(m):.1f} on {m} dof), {d2_new:.1f} without this one")
        keep.remove(worst)
        d2, m = d2_new, m_new
    return out


def lone_monos_off_the_rest(batch: list[Measurement], P0: np.ndarray,
                            gate_probability: Callable[[str], float]) -> dict[int, str]:
    """Mono fixes of a capture time whose marker no other fused fix covers, checked
    against the state the frame's other fused fixes give (a linear update of the prior
    with their marker centres): {index in ``batch``: reason} of those whose NIS there
    exceeds their gate. Gated against the prior alone, such a fix can pass with the
    prior's width; the other markers' stereo fixes pin the pose much tighter (second rig,
    seed 101: a mono fix of the small marker 16 cm off, 6.8 of its own sigma, passed at
    NIS 14.7 < 16.3 beside two stereo fixes; the map check's marker-to-marker distances
    hardly see a range error of a marker beside the others). Only where at least one fused
    fix that is not a mono remains: monos alone are each other's only reference."""
    out: dict[int, str] = {}
    if len(batch) < 2 or not any(not m.fix.method.startswith("mono") for m in batch):
        return out
    covered: dict[int, int] = {}
    for m in batch:
        f = m.fix
        for mid in (f.marker_id if isinstance(f.marker_id, tuple) else (f.marker_id,)):
            covered[mid] = covered.get(mid, 0) + 1
    centres = [m.centre for m in batch]
    for k, m in enumerate(batch):
        f = m.fix
        if not f.method.startswith("mono") or covered.get(f.marker_id, 0) > 1:
            continue
        rest = [j for j in range(len(batch)) if j != k and j not in out]
        if not any(not batch[j].fix.method.startswith("mono") for j in rest):
            continue
        H = np.vstack([centres[j][1] for j in rest])
        y = np.concatenate([centres[j][0] for j in rest])
        R = block_diag([centres[j][2] for j in rest])
        K = np.linalg.solve(H @ P0 @ H.T + R, H @ P0).T
        dx = K @ y
        P1 = P0 - K @ H @ P0
        yk, Hk, Rk = centres[k]
        r = yk - Hk @ dx
        d2 = nis(r, Hk @ P1 @ Hk.T + Rk)
        thr = chi2_threshold(len(r), gate_probability(f.method))
        if d2 > thr:
            out[k] = (f"inconsistent: off the state the frame's other fixes give (NIS {d2:.1f} > "
                      f"{thr:.1f}; against the prior {m.gate.nis:.1f})")
    return out
