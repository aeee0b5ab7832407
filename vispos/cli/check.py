"""``vispos check``: the pre-departure check.

    vispos check --config FILE [--recording DIR | --live] [--fps HZ] [--no-link]

Prints one line per check, ``OK``, ``WARN`` or ``PROBLEM`` with what to fix, and exits
0 when nothing is a PROBLEM, 1 otherwise (2 for a usage error, as every command).
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

from vispos.errors import VisposError

if TYPE_CHECKING:
    from vispos.records import StereoFrame
    from vispos.setup.check import CheckLine
# the checks (numpy, cv2, pydantic) are imported when the command runs, not with the parser


def add_parser(sub) -> None:
    p = sub.add_parser(
        "check", help="pre-departure check of config, cameras/recording, markers, stereo, links",
        description=("Check before going to sea that the whole chain agrees: the config is valid, "
                     "the cameras (or a recording) give images of the configured size at the "
                     "expected rate, mapped markers are visible, stereo and mono fixes agree, "
                     "reprojection errors and stereo timing skew are small, and the MAVLink/NMEA "
                     "links are reachable. One line per check: OK, WARN or PROBLEM. Exit status 1 "
                     "when any line is a PROBLEM."))
    p.add_argument("--config", required=True, metavar="FILE", help="the YAML config (or a rig.json)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--recording", metavar="DIR", help="check a docs/formats.md recording")
    src.add_argument("--live", action="store_true", help="grab frames from the cameras")
    p.add_argument("--left-camera", default="0", metavar="DEV",
                   help="--live: left camera (OpenCV VideoCapture index, device path or URL; default 0)")
    p.add_argument("--right-camera", default="1", metavar="DEV",
                   help="--live: right camera (default 1; ignored for a mono config)")
    p.add_argument("--frames", type=int, default=None, metavar="N",
                   help="frames to check (default: all of a recording, 30 live)")
    p.add_argument("--fps", type=float, default=None, metavar="HZ",
                   help="expected frame rate (checked within 10 %%); without it only gaps are checked")
    p.add_argument("--max-disagree-pct", type=float, default=3.0, metavar="PCT",
                   help="stereo vs mono marker position, median, in %% of range (default 3)")
    p.add_argument("--max-reproj-px", type=float, default=1.0, metavar="PX",
                   help="median RMS reprojection error of per-marker fixes (default 1.0 px)")
    p.add_argument("--max-corner-sigma-px", type=float, default=0.5, metavar="PX",
                   help="a camera's corner sigma learned from its mono residuals (default 0.5 px)")
    p.add_argument("--no-link", action="store_true", help="do not check the MAVLink/NMEA links")
    p.add_argument("--link-timeout-s", type=float, default=3.0, metavar="S",
                   help="how long to wait for the autopilot's HEARTBEAT (default 3 s)")
    p.add_argument("--mavlink", metavar="URL", help="MAVLink URL (default: outputs.mavlink.url)")
    p.add_argument("--nmea", metavar="URL", help="NMEA URL (default: outputs.nmea.url, if enabled)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(handler=run)


def _device(text: str):
    return int(text) if text.isdigit() else text


def live_frames(left: str, right: str | None, n: int) -> Iterator[StereoFrame]:
    """Grab n frames (pairs) from OpenCV cameras, timestamped on the monotonic clock at grab.

    Raises VisposError when a camera cannot be opened.
    """
    import cv2

    from vispos.records import StereoFrame

    caps = []
    try:
        for name, dev in (("left", left), ("right", right)):
            if dev is None:
                caps.append(None)
                continue
            cap = cv2.VideoCapture(_device(dev))
            if not cap.isOpened():
                raise VisposError(f"cannot open {name} camera {dev!r} (VideoCapture)")
            caps.append(cap)
        for i in range(n):
            t_l = time.monotonic() if caps[0].grab() else None
            t_r = time.monotonic() if caps[1] is not None and caps[1].grab() else None
            imgs = []
            for cap, t in zip(caps, (t_l, t_r), strict=True):
                if cap is None or t is None:
                    imgs.append(None)
                    continue
                ok, img = cap.retrieve()
                imgs.append(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if ok and img is not None and img.ndim == 3
                            else (img if ok else None))
            if imgs[0] is None:
                yield StereoFrame(i, float("nan"), None, error="left camera gave no image")
                continue
            yield StereoFrame(i, t_l, imgs[0], t_r if imgs[1] is not None else None, imgs[1])
    finally:
        for cap in caps:
            if cap is not None:
                cap.release()


def run_checks(args) -> list[CheckLine]:
    from vispos.config import load_config
    from vispos.errors import ConfigError
    from vispos.progress import Progress
    from vispos.setup.check import (
        OK,
        PROBLEM,
        CheckLine,
        Limits,
        frame_checks,
        gather,
        mavlink_check,
        nmea_check,
    )

    try:
        cfg = load_config(args.config)
    except ConfigError as exc:
        return [CheckLine(PROBLEM, "config", str(exc))]
    lines = [CheckLine(OK, "config", f"{args.config} valid ({'stereo' if cfg.is_stereo else 'mono'} rig, "
                                     f"{len(cfg.markers)} markers, {cfg.aruco.dictionary})")]
    limits = Limits(expected_fps=args.fps, max_disagree_frac=args.max_disagree_pct / 100.0,
                    max_reproj_px=args.max_reproj_px, max_corner_sigma_px=args.max_corner_sigma_px)
    has_attitude = None
    frames = None
    total = None
    if args.recording:
        from vispos.errors import RecordingError
        from vispos.io.sources import RecordingSource

        try:
            frames = RecordingSource(args.recording)
        except RecordingError as exc:
            lines.append(CheckLine(PROBLEM, "recording", str(exc)))
        else:
            total = min(len(frames), args.frames) if args.frames else len(frames)
            has_attitude = (Path(args.recording) / "attitude.csv").is_file()
    elif args.live:
        n = args.frames or 30
        # grab everything first, so that detection time does not slow the measured frame rate
        try:
            frames, total = list(live_frames(args.left_camera,
                                             args.right_camera if cfg.is_stereo else None, n)), n
        except VisposError as exc:
            lines.append(CheckLine(PROBLEM, "cameras", str(exc)))
    if frames is not None:
        try:
            with Progress("vispos check: frames", total, args.quiet) as prog:
                st = gather(cfg, frames, max_frames=total, progress=prog.advance)
        except VisposError as exc:
            lines.append(CheckLine(PROBLEM, "cameras", str(exc)))
        else:
            lines += frame_checks(cfg, st, limits, has_attitude)
            from vispos.setup.check import marker_facing_check

            lines += marker_facing_check(cfg, st.fixes)
            if has_attitude:
                from vispos.setup.check import attitude_level_check

                try:
                    lines += attitude_level_check(cfg, st.fixes, frames.attitude())
                except VisposError as exc:
                    lines.append(CheckLine(PROBLEM, "attitude", str(exc)))
    if not args.no_link:
        if cfg.outputs.mavlink.enabled or args.mavlink:
            lines += mavlink_check(cfg, args.mavlink, args.link_timeout_s)
        if cfg.outputs.nmea.enabled or args.nmea:
            lines += nmea_check(cfg, args.nmea, args.link_timeout_s)
    return lines


def run(args) -> int:
    from vispos.setup.check import PROBLEM, worst

    lines = run_checks(args)
    for line in lines:
        print(line.format())
    verdict = worst(lines)
    n_problems = sum(line.status == PROBLEM for line in lines)
    print(f"vispos check: {verdict}" + (f" ({n_problems} problem{'s' if n_problems > 1 else ''})"
                                        if n_problems else ""))
    return 1 if verdict == PROBLEM else 0
