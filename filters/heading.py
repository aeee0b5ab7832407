"""The heading budget: the track's heading no surer than the fused frames' own headings.

A step of the filter's capture-time table (vispos/filters/steps.py ``fuse`` runs it after
each fused update; switch: ``filter.steps.heading_budget``), kept apart because it is one
concept with its own reasons (docs/faults.md "No frame believed alone"): at 10-20 m two
markers close together barely constrain heading, and the joint update claimed a heading
several times surer than the frames support.

In: the NavFilter and the capture time just fused (its prediction ``ct.x0``, its fixes and
its unambiguous multi fix ``ct.yaw_multi``).
Out: nothing returned; the EKF's covariance widened along heading where needed, and the
track's budget (vispos/filters/track.py ``Track.heading_frame``) and the frames' heading
scatter (vispos/filters/adapters.py ``HeadingScatter``) updated.

Who may touch this: vispos.filters.steps (it calls :func:`heading_budget`); the rules'
bookkeeping lives in Track (the budget, the sharpest frame and the rest), the scatter's in
adapters.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from vispos.filters.measurement import batch_update
from vispos.filters.state import YAW, E, N
from vispos.filters.track import CONFIRM_MAX_YAW_SIGMA_RAD, flat_start_state
from vispos.geometry import wrap_angle

if TYPE_CHECKING:
    from vispos.filters.ekf import NavFilter
    from vispos.filters.steps import CaptureTime

# the states widened along the heading (heading_budget): position and heading; the rates
# and biases keep theirs (widening the gyro bias let it soak up heading noise: aided NEES 6.1)
HEADING_BUDGET_IDX = [N, E, YAW]
# a frame that brings most of the budget's information is confirmed by the others where its
# heading lies in their 99 % region (a 1 % false alarm per test: the budget then widens to
# what the others support, Track.heading_var_supported)
HEADING_CONFIRM_PROBABILITY = 0.99


def heading_budget(nf: NavFilter, ct: CaptureTime) -> None:
    """The track's heading variance is never smaller than what the fused frames' own
    headings support. Each fused capture time's fixes alone (a flat prior:
    track.flat_start_state) give a heading ``psi_f`` and its
    variance ``v_f``, scaled by how honest such variances have been
    (adapters.HeadingScatter); the budget (track.heading_var_budget) is their information
    sum, grown by the heading's process noise between frames (NavFilter._predict): a scalar
    filter of the frames' headings. The frame is linearised at its own pose
    (:func:`frame_linearisation`), one step. No one frame is believed alone
    (Track.heading_var_supported): the most informative one must be confirmed by the rest,
    else the budget is what the rest support. And the track's heading variance is at least
    its mean squared error under the frames' own heading (Track.heading_frames_mean):
    budget + d^2, d the track's heading less theirs; a start at 13.4 m whose joint update put
    the heading 4.9 deg off while its frames said 1.3 +- 1.9 claimed 1.9 deg (1.15 m off). Where the joint update claims a
    smaller variance, the heading knowledge came from cross-terms that are not a measurement of heading (the
    markers' heights through roll and pitch; two thin east-heading valleys intersected at a
    slightly wrong slope): at 11-14 m they carried tracks 5-10 deg off at a claimed 1-2 deg.
    The covariance is then widened along the frame's own valley, ``P += (budget - P_yy) g
    g^T``, ``g = P_f[i, yaw] / v_f`` for north, east and heading: the regression of the
    frame's position on its heading (its fixes alone, from the flat prior), how far these
    fixes put the vessel off when the heading is off; the position grows across the line of
    sight as range x heading; the estimate stays. Not along the track's own regression
    (``P[i, yaw] / P_yy``): that keeps the position's certainty given the heading that the
    joint update built with its overconfident heading, and a later frame's depths turned that
    position prior into heading (a start at 15 m, seed rig: north 8 cm off at a claimed 4.4
    after the widening; the next update moved the heading 0.2 -> 3.7 deg off at a claimed
    1.2, on a frame that said 1.1 +- 2.3; along the frame's valley north was left at 6.1 cm
    and the start stayed inside its ellipse). docs/faults.md "The widening's direction".
    (``filter.steps.heading_budget``.)"""
    tr = nf.track
    x = frame_linearisation(ct)
    x_f, P_f = flat_start_state(None, x, nf.cfg, nf.last_attitude, nf._tilt_bias())
    scale, nf.model.scatter_scale = nf.model.scatter_scale, 1.0  # the scatter of the claims as made
    x_f, P_f = batch_update(x_f, P_f, [m.fix for m in ct.batch], nf.model, max_iter=1)
    nf.model.scatter_scale = scale
    v_f = float(P_f[YAW, YAW])
    hs = nf.heading_scatter
    if v_f < CONFIRM_MAX_YAW_SIGMA_RAD ** 2:
        hs.observe(float(x_f[YAW]), v_f, continues=tr.accepted_since_init > 1)
    else:  # one mono marker: its heading is the IPPE spread, no frame heading to speak of
        hs.forget_last()
    P = nf._ekf.P
    if tr.heading_var_budget is None:  # the start's own frame
        tr.heading_frame(float(x_f[YAW]), max(float(P[YAW, YAW]), v_f * hs.scale))
    else:
        tr.heading_frame(float(x_f[YAW]), v_f * hs.scale / hs.information_factor)
    target = tr.heading_var_supported(HEADING_CONFIRM_PROBABILITY, float(nf._ekf.x[YAW]))
    pyy = float(P[YAW, YAW])
    if pyy < target:
        g = np.zeros(len(P))
        g[HEADING_BUDGET_IDX] = P_f[HEADING_BUDGET_IDX, YAW] / v_f  # g[YAW] = 1
        nf._ekf.P = P + (target - pyy) * np.outer(g, g)


def frame_linearisation(ct: CaptureTime) -> np.ndarray:
    """Where :func:`heading_budget` linearises a capture time's own heading: the prediction
    ``ct.x0`` with north, east and heading from the capture time's multi fix where it has one
    that passed its checks and is unambiguous (``ct.yaw_multi``: the maximum-likelihood pose
    of every corner of the frame, in both cameras), else the prediction itself.

    Why the frame's own pose: at range a frame's heading variance depends on the pose it is
    linearised at (the depth difference of two markers across the line of sight), and one
    step from a pose many degrees off claims a variance that holds there, not at the truth.
    A start from 12.5 m (second rig, aided, seed 2406): the prediction 10.8 deg off, the
    frame linearised there said 9.4 deg off at a claimed 1.5 (6 sigma: the budget let the
    track keep its error, 1.46 m off at NEES 15 a frame later); linearised at the frame's multi
    pose (3.6 deg off), the same fixes say 11.0 deg off at 5.2, and the budget widens. Not
    after the update either (there the frame followed the track: a wrong frame confirmed
    itself), and not iterated to the fixes' own optimum: where a gross stereo error drags the
    frame, its variance is taken there too. Frames beyond 12 m of 68 long-range runs
    (unaided): 6.4 % beyond 3 sigma iterated, 4.0 % linearised at the prediction, 2.6 % at
    the multi pose; the frames' errors themselves are alike (rms 6.4-6.8 deg). docs/faults.md "The
    frame's own linearisation"."""
    m = ct.yaw_multi
    if m is None:
        return ct.x0
    x = ct.x0.copy()
    x[N], x[E] = m.p_ned_m[0], m.p_ned_m[1]
    x[YAW] = x[YAW] + wrap_angle(m.yaw_rad - x[YAW])
    return x
