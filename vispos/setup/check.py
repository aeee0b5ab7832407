"""Pre-departure check: does the whole chain agree, before the first docking?

Each check gives :class:`CheckLine` records, ``OK``, ``WARN`` (worth a look, not a
reason to stay in port) or ``PROBLEM`` (fix it first), each with a message an operator
can act on, e.g. ``stereo skew 61.0 ms > 5.0 ms (stereo.max_skew_s) in 15 of 15 pairs``.

The checks on frames (:func:`frame_checks`) take any iterable of
:class:`~vispos.records.StereoFrame` (a recording or live cameras) and run the product's
own detector and fix maker on them; the link checks (:func:`mavlink_check`,
:func:`nmea_check`) open the configured transports. ``vispos check`` is the shell
(:mod:`vispos.cli.check`).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from vispos.config import Config
from vispos.records import Fix, StereoFrame

if TYPE_CHECKING:  # vispos.setup.encoding imports this module's CheckLine
    from vispos.setup.encoding import EncodingSurvey

OK, WARN, PROBLEM = "OK", "WARN", "PROBLEM"


@dataclass(frozen=True, slots=True)
class CheckLine:
    status: str   # OK | WARN | PROBLEM
    item: str     # what was checked: config, images, rate, skew, markers, ...
    message: str

    def format(self) -> str:
        return f"{self.status:<8} {self.item:<13} {self.message}"


@dataclass(frozen=True, slots=True)
class Limits:
    """Thresholds of the checks (the CLI's options)."""

    expected_fps: float | None = None      # None: only gaps are checked
    fps_tolerance: float = 0.10            # relative
    max_disagree_frac: float = 0.03        # stereo vs mono marker position, fraction of range
    max_reproj_px: float = 1.0             # median RMS reprojection error of per-marker fixes
    max_bad_frame_frac: float = 0.05
    max_skewed_frac: float = 0.05
    min_marker_frame_frac: float = 0.5     # frames with at least one mapped marker
    max_corner_sigma_px: float = 0.5       # a camera's learned corner sigma (mono residuals)


@dataclass
class FrameStats:
    """What the frames showed (gathered by :func:`gather`)."""

    frames: int = 0
    bad: list[str] = field(default_factory=list)
    sizes: dict[str, set] = field(default_factory=lambda: {"left": set(), "right": set()})
    t_left_s: list[float] = field(default_factory=list)
    skews_s: list[float] = field(default_factory=list)
    right_missing: int = 0
    seen: dict[str, dict[int, int]] = field(default_factory=lambda: {"left": {}, "right": {}})
    frames_with_marker: int = 0
    unmapped_ids: dict[int, int] = field(default_factory=dict)
    fixes: list[Fix] = field(default_factory=list)
    dropped_reproj: int = 0
    # per camera: (corner sigma learned from its mono residuals or None, sharp mono fits seen)
    corner_sigma: dict[str, tuple[float | None, int]] = field(default_factory=dict)
    # the markers' misfits per candidate encoding (vispos/setup/encoding.py), None: not asked
    encoding: EncodingSurvey | None = None


def gather(cfg: Config, frames: Iterable[StereoFrame], max_frames: int | None = None,
           progress: Callable[[int], None] | None = None, encoding: bool = True) -> FrameStats:
    """Run detection and the fix maker (no filter) over the frames, collecting statistics;
    with ``encoding`` also how the markers say the camera encodes its pixels
    (vispos/setup/encoding.py: ~10 photometric fits a marker, on at most its MAX_MARKERS)."""
    from vispos.fixes.checks import CheckSettings
    from vispos.fixes.maker import FixMaker, FixSettings
    from vispos.geometry import Rig
    from vispos.setup.encoding import EncodingSurvey
    from vispos.vision.detection import MarkerDetector, gray8

    rig = Rig.from_config(cfg)
    det = MarkerDetector(cfg.aruco.dictionary, rig.markers.keys(), cfg.aruco.corner_refinement,
                         cfg.aruco.min_marker_px, intrinsics={c.name: (c.K, c.D) for c in rig.cameras},
                         photometric_max_side_px=cfg.aruco.photometric_max_side_px,
                         image_gamma=cfg.aruco.image_gamma)
    fm = FixMaker(rig, FixSettings.from_config(cfg), CheckSettings.from_config(cfg))
    st = FrameStats(encoding=EncodingSurvey() if encoding else None)
    for frame in frames:
        if max_frames is not None and st.frames >= max_frames:
            break
        st.frames += 1
        if progress is not None:
            progress(1)
        if np.isfinite(frame.t_left_s):  # an unreadable image still has its capture time
            st.t_left_s.append(frame.t_left_s)
        if frame.error is not None or frame.left is None:
            st.bad.append(f"frame {frame.index}: {frame.error or 'no left image'}")
            continue
        st.sizes["left"].add((frame.left.shape[1], frame.left.shape[0]))
        obs_l = det.detect(frame.left, frame.t_left_s, "left")
        obs_r = []
        t_right = None
        if frame.right is not None and frame.t_right_s is not None:
            st.sizes["right"].add((frame.right.shape[1], frame.right.shape[0]))
            st.skews_s.append(frame.t_right_s - frame.t_left_s)
            if rig.right is not None:
                t_right = frame.t_right_s
                obs_r = det.detect(frame.right, t_right, "right")
        elif rig.right is not None:
            st.right_missing += 1
        for side, obs, img in (("left", obs_l, frame.left), ("right", obs_r, frame.right)):
            gray = gray8(img) if st.encoding is not None and obs else None
            for o in obs:
                st.seen[side][o.marker_id] = st.seen[side].get(o.marker_id, 0) + 1
                if gray is not None and not o.duplicate:
                    st.encoding.add(gray, o, det.cells_of(o.marker_id))
        if obs_l or obs_r:
            st.frames_with_marker += 1
        st.fixes.extend(fm.frame_fixes(obs_l, obs_r, frame.t_left_s, t_right, frame.index))
    st.unmapped_ids = dict(det.stats.unmapped_ids)
    st.dropped_reproj = fm.stats.dropped_reproj
    st.corner_sigma = {c.name: (fm.residual_sigma_px(c.name), fm.residual_fits(c.name))
                       for c in rig.cameras}
    return st


def _corner_sigma_lines(cfg: Config, st: FrameStats, limits: Limits) -> list[CheckLine]:
    """One line per camera: the corner sigma the fix maker learned from its mono residuals
    (``aruco.residual_sigma_scale``; vispos.fixes.maker.FixMaker.learn_residual_sigma). A large one
    means corners that do not fit a square under any pose: the focus, motion blur during
    the check, or the intrinsics. Nothing where the sigma is not learned by configuration."""
    a = cfg.aruco
    if a.corner_noise != "adaptive" or a.residual_sigma_scale <= 0.0:
        return []
    out = []
    for cam, (sigma, n) in st.corner_sigma.items():
        if sigma is None:
            out.append(CheckLine(OK, "corners", f"{cam} corner sigma not learned ({n} sharp mono fits of "
                                                f"aruco.residual_min_fixes {a.residual_min_fixes}): "
                                                "the edge-scatter sigma is used"))
        elif sigma > limits.max_corner_sigma_px:
            out.append(CheckLine(WARN, "corners", f"{cam} corner sigma {sigma:.3f} px > "
                                                  f"{limits.max_corner_sigma_px:g} px (from {n} mono fits): "
                                                  f"focus, motion blur or the intrinsics (cameras.{cam}.K, D)?"))
        else:
            out.append(CheckLine(OK, "corners", f"{cam} corner sigma {sigma:.3f} px learned from {n} "
                                                "mono fits"))
    return out


def _ms(s: float) -> str:
    return f"{s * 1000:.1f} ms"


def frame_checks(cfg: Config, st: FrameStats, limits: Limits, has_attitude: bool | None) -> list[CheckLine]:
    """Every check that needs only the config and the gathered frame statistics."""
    out: list[CheckLine] = []
    good = st.frames - len(st.bad)
    # -- frames read
    if good == 0:
        first = st.bad[0] if st.bad else "no frames"
        return [CheckLine(PROBLEM, "frames", f"no readable frame in {st.frames} ({first})")]
    if st.bad:
        status = PROBLEM if len(st.bad) > limits.max_bad_frame_frac * st.frames else WARN
        out.append(CheckLine(status, "frames", f"{len(st.bad)} of {st.frames} frames unreadable "
                                               f"(first: {st.bad[0]})"))
    else:
        out.append(CheckLine(OK, "frames", f"{st.frames} frames read"))
    # -- image sizes
    for side in ("left", "right"):
        cam = getattr(cfg.cameras, side)
        sizes = st.sizes[side]
        if cam is None:
            if sizes and side == "right":
                out.append(CheckLine(WARN, "images", "right images present but the config is mono "
                                                     "(no cameras.right): they are ignored"))
            continue
        want = tuple(cam.size_px)
        if not sizes:
            out.append(CheckLine(PROBLEM, "images", f"no {side} images (config has cameras.{side})"))
        elif sizes != {want}:
            got = ", ".join(f"{w}x{h}" for w, h in sorted(sizes))
            out.append(CheckLine(PROBLEM, "images", f"{side} images are {got}, cameras.{side}.size_px "
                                                    f"is {want[0]}x{want[1]}"))
        else:
            out.append(CheckLine(OK, "images", f"{side} images {want[0]}x{want[1]} as configured"))
    if cfg.cameras.right is not None and st.right_missing:
        status = PROBLEM if st.right_missing > limits.max_bad_frame_frac * good else WARN
        out.append(CheckLine(status, "images", f"{st.right_missing} of {good} frames have no right image"))
    # -- rate and timestamps
    t = np.asarray(st.t_left_s)
    if len(t) >= 3:
        dt = np.diff(t)
        if np.any(dt <= 0):
            k = int(np.argmax(dt <= 0))
            out.append(CheckLine(PROBLEM, "rate", f"timestamps do not increase (t_left_s {t[k + 1]:.3f} s "
                                                  f"after {t[k]:.3f} s)"))
        else:
            period = float(np.median(dt))
            fps = 1.0 / period
            gaps = dt > 1.5 * period
            msg = f"{fps:.2f} frames/s"
            status = OK
            if limits.expected_fps is not None and abs(fps / limits.expected_fps - 1) > limits.fps_tolerance:
                status = PROBLEM
                msg = f"frame rate {fps:.2f} Hz, expected {limits.expected_fps:g} Hz " \
                      f"(+-{limits.fps_tolerance:.0%})"
            elif limits.expected_fps is not None:
                msg += f" (expected {limits.expected_fps:g} Hz)"
            if gaps.any():
                lost = int(np.sum(np.round(dt[gaps] / period) - 1))
                gstatus = PROBLEM if lost > limits.max_bad_frame_frac * len(t) else WARN
                status = PROBLEM if PROBLEM in (status, gstatus) else gstatus
                msg += f"; {int(gaps.sum())} gaps (about {lost} frames dropped), longest {dt.max():.2f} s"
            out.append(CheckLine(status, "rate", msg))
    # -- stereo timing skew
    if cfg.stereo is not None and st.skews_s:
        sk = np.abs(np.asarray(st.skews_s))
        lim = cfg.stereo.max_skew_s
        over = int(np.sum(sk > lim))
        if over > limits.max_skewed_frac * len(sk):
            out.append(CheckLine(PROBLEM, "skew", f"stereo skew {_ms(float(np.median(sk[sk > lim])))} > "
                                                  f"{_ms(lim)} (stereo.max_skew_s) in {over} of {len(sk)} "
                                                  "pairs: those give mono fixes only (check the trigger)"))
        else:
            status = WARN if over else OK
            out.append(CheckLine(status, "skew", f"stereo skew max {_ms(float(sk.max()))}"
                                                 f"{' > ' if over else ' <= '}{_ms(lim)}"
                                                 f"{f' in {over} pairs' if over else ''}"))
    # -- pairs whose images are not of one instant, whatever their stamps say
    if cfg.stereo is not None and st.skews_s:
        unsync = sorted({f.frame_index for f in st.fixes if f.extra.get("unsynchronised")})
        n_pairs = len(st.skews_s)
        if unsync:
            status = PROBLEM if len(unsync) > limits.max_skewed_frac * n_pairs else WARN
            out.append(CheckLine(status, "sync", f"{len(unsync)} of {n_pairs} pairs stamped together but "
                                                 "not of one instant (the cameras disagree on every "
                                                 f"marker; first: frame {unsync[0]}): their stereo is "
                                                 "dropped (check the trigger and the camera stamps)"))
        elif any(f.method == "stereo" for f in st.fixes):
            out.append(CheckLine(OK, "sync", "the cameras agree on the markers of every pair"))
    # -- markers visible
    mapped = sorted(m.id for m in cfg.markers)
    if st.frames_with_marker == 0:
        hint = ""
        if st.unmapped_ids:
            hint = (f"; unmapped ids seen: {', '.join(map(str, sorted(st.unmapped_ids)))} "
                    f"(wrong markers map or aruco.dictionary {cfg.aruco.dictionary}?)")
        out.append(CheckLine(PROBLEM, "markers", f"no mapped marker (ids {', '.join(map(str, mapped))}) "
                                                 f"seen in {good} frames{hint}"))
    else:
        frac = st.frames_with_marker / good
        parts = []
        for mid in mapped:
            counts = "/".join(str(st.seen[s].get(mid, 0)) for s in ("left", "right")
                              if getattr(cfg.cameras, s) is not None)
            parts.append(f"id {mid}: {counts}")
        never = [m for m in mapped if not any(st.seen[s].get(m) for s in ("left", "right"))]
        status = PROBLEM if frac < limits.min_marker_frame_frac else (WARN if never else OK)
        msg = f"mapped markers in {st.frames_with_marker} of {good} frames (frames per camera: {', '.join(parts)})"
        if never:
            msg += f"; never seen: {', '.join(map(str, never))}"
        out.append(CheckLine(status, "markers", msg))
        if st.unmapped_ids:
            out.append(CheckLine(WARN, "markers", "ids seen that are not in the map: "
                                                  f"{', '.join(map(str, sorted(st.unmapped_ids)))}"))
    # -- reprojection
    per_marker = [f for f in st.fixes if f.method != "multi"]
    if per_marker or st.dropped_reproj:
        n = len(per_marker) + st.dropped_reproj
        med = float(np.median([f.reproj_px for f in per_marker])) if per_marker else float("inf")
        if med > limits.max_reproj_px or st.dropped_reproj > 0.1 * n:
            out.append(CheckLine(PROBLEM, "reprojection",
                                 f"median {med:.2f} px > {limits.max_reproj_px:g} px or "
                                 f"{st.dropped_reproj} of {n} fixes over aruco.max_reproj_px: "
                                 "intrinsics (cameras.*.K, D) or image size wrong?"))
        else:
            out.append(CheckLine(OK, "reprojection", f"median {med:.2f} px over {len(per_marker)} fixes "
                                                     f"({st.dropped_reproj} dropped)"))
    # -- each camera's corner noise, as its mono fits' residuals show it
    out.extend(_corner_sigma_lines(cfg, st, limits))
    # -- how the cameras encode their pixels, as the markers' images show it
    if st.encoding is not None:
        from vispos.setup.encoding import encoding_lines

        out.extend(encoding_lines(st.encoding, cfg.aruco.image_gamma))
    # -- stereo vs mono
    if cfg.stereo is not None and st.frames_with_marker:
        stereo = {(f.frame_index, f.marker_id): f for f in st.fixes if f.method == "stereo"}
        mono = {(f.frame_index, f.marker_id): f for f in st.fixes if f.method == "mono_left"}
        both = [k for k in stereo if k in mono]
        if not stereo:
            out.append(CheckLine(PROBLEM, "stereo/mono", "no stereo fix (markers never in both images "
                                                         "of a pair within stereo.max_skew_s)"))
        elif both:
            rel = np.array([np.linalg.norm(stereo[k].p_marker_body_m - mono[k].p_marker_body_m)
                            / max(mono[k].range_m, 1e-6) for k in both])
            med = float(np.median(rel))
            rng = float(np.median([mono[k].range_m for k in both]))
            if med > limits.max_disagree_frac:
                out.append(CheckLine(PROBLEM, "stereo/mono",
                                     f"stereo and mono fixes disagree by {100 * med:.1f} % of range "
                                     f"(median of {len(both)}, at ~{rng:.1f} m) > "
                                     f"{100 * limits.max_disagree_frac:g} %: check stereo.R/T_m "
                                     "(calibration) and markers[].size_m"))
            else:
                out.append(CheckLine(OK, "stereo/mono", f"agree within {100 * med:.2f} % of range "
                                                        f"(median of {len(both)}, at ~{rng:.1f} m)"))
    # -- autopilot attitude stream
    if has_attitude is False and cfg.filter.use_attitude:
        out.append(CheckLine(WARN, "attitude", "no autopilot attitude (attitude.csv / ATTITUDE): the "
                                               "filter runs without roll/pitch/yaw rate"))
    elif has_attitude:
        out.append(CheckLine(OK, "attitude", "autopilot attitude present"))
    return out


# the autopilot's roll/pitch read off the cameras' by more than this (and 3 standard errors):
# its board is not levelled to the cameras, which the filter's white tilt noise cannot absorb
LEVEL_WARN_DEG = 0.5


def attitude_level_check(cfg: Config, fixes: list[Fix], attitude: list) -> list[CheckLine]:
    """Does the autopilot's roll/pitch agree with the cameras'?

    Each multi-marker fix's roll and pitch (the body pose from the markers, through the
    camera mounting of the config) is compared with the autopilot's attitude interpolated
    to its capture time; the differences are averaged with weights 1 / (fix variance +
    ``filter.attitude_tilt_sigma_rad`` ^ 2). Pitch is what markers in a row resolve worst
    (against height), so its mean is looser; both come with their standard error. An offset
    above ``LEVEL_WARN_DEG`` (and 3 standard errors) is a WARN: a constant tilt error moves the
    position along the line of sight by the markers' height above the body origin times the
    error, and the filter averages the autopilot's tilt as white noise unless
    ``filter.attitude_bias_sigma_rad`` makes it a state."""
    if not attitude:
        return []
    t = np.array([a.t_s for a in attitude])
    roll = np.array([a.roll_rad for a in attitude])
    pitch = np.array([a.pitch_rad for a in attitude])
    s2 = cfg.filter.attitude_tilt_sigma_rad ** 2
    d = {0: [], 1: []}
    for f in fixes:
        if f.method != "multi" or f.rpy_rad is None or f.cov_pose is None or not t[0] <= f.t_s <= t[-1]:
            continue
        if f.extra.get("check_failed") or f.extra.get("ambiguous"):
            continue
        ap = (np.interp(f.t_s, t, roll), np.interp(f.t_s, t, pitch))
        for k in (0, 1):
            diff = float(np.angle(np.exp(1j * (ap[k] - f.rpy_rad[k]))))
            d[k].append((diff, 1.0 / (float(f.cov_pose[3 + k, 3 + k]) + s2)))
    if len(d[0]) < 3:
        return [CheckLine(WARN, "level", f"only {len(d[0])} multi-marker fixes inside the attitude "
                                         "stream: the autopilot's level against the cameras is unchecked")]
    parts, off = [], []
    for k, name in ((0, "roll"), (1, "pitch")):
        a = np.array(d[k])
        w = a[:, 1]
        mean = float(np.sum(w * a[:, 0]) / np.sum(w))
        # standard error from the scatter (waves, timing) or from the weights, the larger
        se = float(max(np.sqrt(np.sum(w * (a[:, 0] - mean) ** 2) / np.sum(w) / (len(a) - 1)),
                       1.0 / np.sqrt(np.sum(w))))
        mean_deg, se_deg = np.rad2deg(mean), np.rad2deg(se)
        parts.append(f"{name} {mean_deg:+.2f} deg (+-{se_deg:.2f})")
        if abs(mean_deg) > LEVEL_WARN_DEG and abs(mean) > 3.0 * se:
            off.append(name)
    msg = f"autopilot minus cameras over {len(d[0])} multi-marker fixes: " + ", ".join(parts)
    out = [CheckLine(WARN, "level", msg + f"; {' and '.join(off)} off by more than "
                     f"{LEVEL_WARN_DEG:g} deg: level the autopilot board to the cameras "
                     "(ArduPilot AHRS_TRIM_X/Y, PX4 SENS_BOARD_X/Y_OFF) or set "
                     "filter.attitude_bias_sigma_rad (e.g. 0.01) so the filter learns it")
           if off else CheckLine(OK, "level", msg)]
    return out


# a marker's stereo yaw off the heading its neighbours' positions give by more than this (and
# 3 standard errors): its mapped facing_deg is off, and the filter fuses that yaw
FACING_WARN_DEG = 1.0


def marker_facing_check(cfg: Config, fixes: list[Fix]) -> list[CheckLine]:
    """Does each marker face the way the map says?

    The filter fuses a stereo fix's yaw (``filter.fuse_marker_yaw``), the marker's
    orientation read through its mapped ``facing_deg``: a marker mounted, or surveyed, a
    degree off turns the heading by a degree while it is the only one in view (17 cm at
    10 m). The reference is independent of any facing: in a frame with stereo fixes of two
    or more markers, the direction between two markers' centres in the body (levelled with
    the frame's multi fix when there is one) against the same direction in the map gives the
    heading. Each marker's stereo yaw minus that heading (map facing minus the marker's
    true facing) is averaged with weights 1 / (its yaw variance + the reference's), with a
    standard error from the scatter or the weights, the larger; above ``FACING_WARN_DEG``
    (and 3 standard errors) a WARN names the marker."""
    from vispos.geometry import Rig, ned_from_body_rpy

    if cfg.stereo is None:
        return []
    rig = Rig.from_config(cfg)
    frames: dict[float, list[Fix]] = {}
    multi: dict[float, Fix] = {}
    for f in fixes:
        if f.extra.get("check_failed"):
            continue
        if f.method == "multi" and f.rpy_rad is not None and not f.extra.get("ambiguous"):
            multi[f.t_s] = f
        elif (f.method == "stereo" and f.marker_id in rig.markers and f.yaw_rad is not None
              and f.yaw_var_rad2 is not None and np.isfinite(f.yaw_var_rad2)):
            frames.setdefault(f.t_s, []).append(f)
    d: dict[int, list[tuple[float, float]]] = {}
    for t, fs in frames.items():
        if len({f.marker_id for f in fs}) < 2:
            continue
        m = multi.get(t)
        R_level = ned_from_body_rpy(m.rpy_rad[0], m.rpy_rad[1], 0.0) if m is not None else np.eye(3)
        for f in fs:
            refs = []
            for g in fs:
                if g.marker_id == f.marker_id:
                    continue
                # the heading from the two centres: map direction minus body direction
                b = R_level @ (g.p_marker_body_m - f.p_marker_body_m)
                c = rig.markers[g.marker_id].center_ned_m - rig.markers[f.marker_id].center_ned_m
                L2 = float(b[0] ** 2 + b[1] ** 2)
                if L2 < 0.04:  # centres closer than 20 cm across: no heading
                    continue
                perp = np.array([-b[1], b[0], 0.0]) / np.sqrt(L2)
                C = R_level @ (f.cov_body_m2 + g.cov_body_m2) @ R_level.T
                refs.append((np.arctan2(c[1], c[0]) - np.arctan2(b[1], b[0]), float(perp @ C @ perp) / L2))
            if not refs:
                continue
            w = np.array([1.0 / v for _, v in refs])
            ang = np.array([a for a, _ in refs])
            ref = float(np.angle(np.sum(w * np.exp(1j * ang)) / np.sum(w)))
            diff = float(np.angle(np.exp(1j * (f.yaw_rad - ref))))
            d.setdefault(f.marker_id, []).append((diff, 1.0 / (f.yaw_var_rad2 + 1.0 / np.sum(w))))
    if not d:
        return []
    parts, off = [], []
    for mid in sorted(d):
        a = np.array(d[mid])
        if len(a) < 3:
            continue
        w = a[:, 1]
        mean = float(np.sum(w * a[:, 0]) / np.sum(w))
        se = float(max(np.sqrt(np.sum(w * (a[:, 0] - mean) ** 2) / np.sum(w) / (len(a) - 1)),
                       1.0 / np.sqrt(np.sum(w))))
        mean_deg, se_deg = np.rad2deg(mean), np.rad2deg(se)
        parts.append(f"id {mid} {mean_deg:+.2f} deg (+-{se_deg:.2f}, {len(a)} fixes)")
        if abs(mean_deg) > FACING_WARN_DEG and abs(mean) > 3.0 * se:
            off.append((mid, mean_deg))
    if not parts:
        return []
    msg = "map facing minus the markers' (stereo yaw against their positions): " + ", ".join(parts)
    if off:
        fix = "; ".join(f"id {mid}: facing_deg {mean:+.1f} deg off" for mid, mean in off)
        return [CheckLine(WARN, "facing", msg + f"; {fix}: correct markers[].facing_deg (subtract "
                          "it) or re-survey (vispos survey); while such a marker is alone in view "
                          "the heading follows it (filter.fuse_marker_yaw)")]
    return [CheckLine(OK, "facing", msg)]


def mavlink_check(cfg: Config, url: str | None = None, timeout_s: float = 3.0,
                  clock: Callable[[], float] = time.monotonic) -> list[CheckLine]:
    """Open the MAVLink link and wait for the autopilot's HEARTBEAT (and ATTITUDE).

    Sends our HEARTBEAT once a second meanwhile (so a UDP autopilot learns where we
    are); never sends an origin or a position.
    """
    from vispos.bridges.mavlink import MavlinkBridge
    from vispos.bridges.transports import open_transport

    m = cfg.outputs.mavlink
    url = url or m.url
    try:
        transport = open_transport(url)
    except (ValueError, OSError) as exc:
        return [CheckLine(PROBLEM, "mavlink", f"cannot open outputs.mavlink.url {url}: {exc}")]
    try:
        bridge = MavlinkBridge(transport, cfg.datum.lat_deg, cfg.datum.lon_deg, cfg.datum.alt_m,
                               system_id=m.system_id, component_id=m.component_id,
                               target_system=m.target_system, origin_send_count=0, profile=m.profile)
        t0 = clock()
        while clock() - t0 < timeout_s:
            bridge.tick(clock() - t0)
            if bridge.autopilot_heartbeat_s is not None and bridge.attitude is not None:
                break
            time.sleep(0.05)
        waited = clock() - t0
        if bridge.autopilot_heartbeat_s is None:
            why = f" (link error: {transport.last_error})" if transport.last_error else ""
            return [CheckLine(PROBLEM, "mavlink", f"no autopilot HEARTBEAT from system {m.target_system} "
                                                  f"on {url} within {timeout_s:g} s{why}")]
        lines = [CheckLine(OK, "mavlink", f"autopilot HEARTBEAT from system {m.target_system} on {url} "
                                          f"after {bridge.autopilot_heartbeat_s:.1f} s")]
        if bridge.attitude is None:
            lines.append(CheckLine(WARN, "mavlink", f"no ATTITUDE within {waited:.1f} s (request the "
                                                    "stream: SRx_EXTRA1 / MAV_x_RATE)"))
        return lines
    finally:
        transport.close()


def nmea_check(cfg: Config, url: str | None = None, timeout_s: float = 3.0,
               clock: Callable[[], float] = time.monotonic) -> list[CheckLine]:
    """Open the NMEA output and see that it can deliver (a harmless $--TXT sentence)."""
    from vispos.bridges.nmea import frame_sentence
    from vispos.bridges.transports import TcpServerTransport, open_transport, parse_url

    n = cfg.outputs.nmea
    url = url or n.url
    try:
        scheme = parse_url(url)[0]
        transport = open_transport(url)
    except (ValueError, OSError) as exc:
        return [CheckLine(PROBLEM, "nmea", f"cannot open outputs.nmea.url {url}: {exc}")]
    try:
        txt = frame_sentence(f"{n.talker}TXT,01,01,02,vispos check").encode("ascii")
        t0 = clock()
        sent = 0
        while clock() - t0 < timeout_s:
            transport.write(txt)
            sent += 1
            if isinstance(transport, TcpServerTransport) and transport.client_count:
                break
            if scheme in ("udp", "udp-broadcast", "serial") and sent >= 3:
                break
            if scheme == "tcp" and getattr(transport, "connected", False):
                break
            time.sleep(0.1)
        if transport.errors:
            return [CheckLine(PROBLEM, "nmea", f"cannot send to {url}: {transport.last_error}")]
        if isinstance(transport, TcpServerTransport) and not transport.client_count:
            return [CheckLine(WARN, "nmea", f"no client connected to {url} within {timeout_s:g} s")]
        if scheme == "tcp" and not getattr(transport, "connected", False):
            return [CheckLine(PROBLEM, "nmea", f"cannot connect to {url} within {timeout_s:g} s")]
        if scheme == "serial" and not getattr(transport, "is_open", True):
            return [CheckLine(PROBLEM, "nmea", f"serial device of {url} cannot be opened")]
        return [CheckLine(OK, "nmea", f"{url} open, sentences delivered")]
    finally:
        transport.close()


def worst(lines: list[CheckLine]) -> str:
    if any(line.status == PROBLEM for line in lines):
        return PROBLEM
    return WARN if any(line.status == WARN for line in lines) else OK
