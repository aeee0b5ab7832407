"""The ``vispos`` command.

    vispos run [--config FILE] [--recording DIR | --scenario NAME|FILE] [--out DIR]
    vispos simulate [--scenario NAME|FILE] OUT_DIR

The other commands (process, replay, metrics, report, tune, calibrate, markers, detect,
check, survey, daemon, status, mavlink-key, sitl) live in their own modules of this package (``vispos/cli/<command>.py``),
listed in ``_COMMAND_MODULES``; ``vispos --help`` lists them all.

Errors the user can fix (bad config, bad recording, bad scenario) are printed
as one line ``vispos: error: ...`` with exit status 2, never a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from vispos import __version__
from vispos.errors import VisposError
from vispos.progress import Progress as _Progress

DEFAULT_SCENARIO = "thesis"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="vispos", description=(
        "Vision-based positioning for unmanned surface vessels: ArUco markers on a quay -> "
        "raw fixes -> gated EKF -> MAVLink / NMEA."))
    p.add_argument("--version", action="version", version=f"vispos {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    r = sub.add_parser("run", help="run the whole pipeline on a recording or a simulated scenario",
                       description=(
                           "Run frames -> fixes -> EKF -> MAVLink. With no arguments: simulate the "
                           "thesis docking experiment and process it. Writes fixes.jsonl and "
                           "filtered.jsonl to --out and prints the error table when truth is known."))
    r.add_argument("--config", metavar="FILE",
                   help="YAML config (default: the recording's rig.json, or the scenario's config)")
    src = r.add_mutually_exclusive_group()
    src.add_argument("--recording", metavar="DIR", help="a recording directory (docs/formats.md)")
    src.add_argument("--scenario", metavar="NAME|FILE",
                     help=f"simulate this scenario (built-in name or YAML file; default {DEFAULT_SCENARIO})")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config key after loading it (repeatable; the value is read as "
                        "YAML), e.g. --set filter.attitude_bias_sigma_rad=0.01")
    r.add_argument("--out", metavar="DIR", help="output directory (default: ./vispos_out/<name>)")
    r.add_argument("--mavlink", metavar="URL",
                   help="MAVLink output URL (default: the config's outputs.mavlink.url)")
    r.add_argument("--no-mavlink", action="store_true", help="do not send MAVLink")
    r.add_argument("--nmea", metavar="URL",
                   help="send NMEA 0183 to URL (enables outputs.nmea; e.g. tcp-server:127.0.0.1:10110, "
                        "serial:/dev/ttyUSB0:38400)")
    r.add_argument("--no-nmea", action="store_true", help="do not send NMEA")
    add_recording_arguments(r)
    r.add_argument("--live-view", action="store_true",
                   help="serve the run live to Foxglove / Lichtblick (the MCAP's channels, "
                        "WebSocket on outputs.live_view.host, default 127.0.0.1:8765; "
                        "docs/foxglove.md)")
    r.add_argument("--live-port", type=int, metavar="N",
                   help="the live view's port (implies --live-view; 0: any free port)")
    r.add_argument("--workers", type=int, default=None,
                   help="simulator render processes (default: all cores)")
    r.add_argument("--quiet", action="store_true", help="no progress bar")

    s = sub.add_parser("simulate", help="write a simulated recording (frames, truth, attitude, rig)",
                       description="Render a scenario into a recording (docs/formats.md) that `vispos run` reads.")
    s.add_argument("out_dir", metavar="OUT_DIR")
    s.add_argument("--scenario", metavar="NAME|FILE", default=DEFAULT_SCENARIO,
                   help=f"built-in scenario name or YAML file (default {DEFAULT_SCENARIO})")
    s.add_argument("--workers", type=int, default=None, help="render processes (default: all cores)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")

    for mod in _command_modules():
        mod.add_parser(sub)
    return p


# Commands that live in modules of their own. Each module has
# ``add_parser(subparsers)``, which calls ``set_defaults(handler=...)`` with a
# function ``handler(args) -> int`` (exit status). Keep one name per line.
_COMMAND_MODULES: tuple[str, ...] = (
    "vispos.bridges.mavlink_key",
    "vispos.cli.process",
    "vispos.cli.replay",
    "vispos.cli.metrics",
    "vispos.cli.report",
    "vispos.cli.tune",
    "vispos.cli.calibrate",
    "vispos.cli.markers",
    "vispos.cli.detect",
    "vispos.cli.check",
    "vispos.cli.survey",
    "vispos.cli.daemon",
    "vispos.cli.status",
    "vispos.cli.sitl",
)


def _command_modules():
    import importlib

    return [importlib.import_module(name) for name in _COMMAND_MODULES]


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == "run":
            return _cmd_run(args)
        if args.command == "simulate":
            return _cmd_simulate(args)
        if getattr(args, "handler", None) is not None:
            return args.handler(args)
    except VisposError as exc:
        print(f"vispos: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("vispos: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader went away (`vispos detect ... | head`): no traceback, nothing more to say
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return 1


def add_recording_arguments(p) -> None:
    """``--mcap FILE`` and ``--ros2-bag DIR`` (vispos run, vispos replay; docs/foxglove.md)."""
    p.add_argument("--mcap", metavar="FILE",
                   help="also write the run as MCAP for Foxglove / Lichtblick (images, overlays, "
                        "rig, poses; settings outputs.mcap; docs/foxglove.md)")
    p.add_argument("--ros2-bag", metavar="DIR",
                   help="also write a ROS 2 bag (rosbag2, MCAP storage) with nav_msgs/Odometry, "
                        "PoseWithCovarianceStamped and CompressedImage (settings outputs.ros2_bag; "
                        "DIR must not exist)")


def make_recorders(cfg, args, live: bool = False) -> list:
    """The recorders ``--mcap`` / ``--ros2-bag`` and, with ``live``, the live view ask for
    (vispos.pipeline.Pipeline recorders). The live view's server starts first: a port in
    use stops here, before a file or a bag directory is made."""
    out = []
    if getattr(args, "mcap", None) or live:
        from vispos.io.mcap_out import FoxgloveRecorder

        out.append(FoxgloveRecorder(cfg, mcap=getattr(args, "mcap", None), live=live))
    if getattr(args, "ros2_bag", None):
        from vispos.io.rosbag_out import Ros2BagRecorder

        try:
            out.append(Ros2BagRecorder(args.ros2_bag, cfg))
        except VisposError:
            for rec in out:
                rec.close()
            raise
    return out


def live_view_config(cfg, args):
    """``cfg`` with ``--live-view`` / ``--live-port`` applied (outputs.live_view.enabled,
    .port), validated like the config file (a bad port names the key)."""
    overrides: dict[str, object] = {}
    if args.live_view or args.live_port is not None:
        overrides["outputs.live_view.enabled"] = True
    if args.live_port is not None:
        overrides["outputs.live_view.port"] = args.live_port
    if not overrides:
        return cfg
    from vispos.config import config_with_overrides

    return config_with_overrides(cfg, overrides, "--live-view / --live-port")


def start_live_view(recorders: list, settings) -> None:
    """Say where the live view is, and hold the first frame until a viewer subscribes when
    ``outputs.live_view.wait_for_viewer_s`` > 0 (say when none came)."""
    live = next((r.live for r in recorders if getattr(r, "live", None) is not None), None)
    if live is None:
        return
    print(f"live view: {live.url} (Foxglove / Lichtblick: Open connection -> Foxglove "
          "WebSocket)", flush=True)
    if settings.host not in ("127.0.0.1", "localhost", "::1"):
        print(f"vispos: warning: outputs.live_view.host {settings.host}: anyone who can reach "
              "this machine can watch (no authentication; docs/foxglove.md)", file=sys.stderr)
    if settings.wait_for_viewer_s > 0:
        print(f"live view: waiting up to {settings.wait_for_viewer_s:g} s for a viewer "
              "(outputs.live_view.wait_for_viewer_s)", flush=True)
        if not live.wait_for_viewer(settings.wait_for_viewer_s):
            print("live view: no viewer came, running without one", flush=True)


def _make_mavlink(cfg, args, clock=None, receive_thread: bool = False):
    """The MAVLink bridge of ``outputs.mavlink`` (or None): ``clock`` the capture clock's
    now (None: the caller's tick times); ``receive_thread``: a thread of the caller reads
    the link as bytes arrive (then a TIMESYNC answer is timed there, not waited for)."""
    if args.no_mavlink or (not cfg.outputs.mavlink.enabled and not args.mavlink):
        return None
    from vispos.bridges.mavlink import MavlinkBridge
    from vispos.bridges.signing import load_signing_key
    from vispos.bridges.transports import open_transport

    m = cfg.outputs.mavlink
    key = load_signing_key(m.signing_key_file) if m.signing_key_file else None
    url = args.mavlink or m.url
    try:
        transport = open_transport(url)
    except (ValueError, OSError) as exc:
        raise VisposError(f"outputs.mavlink.url: {exc}") from None
    return MavlinkBridge(transport, cfg.datum.lat_deg, cfg.datum.lon_deg, cfg.datum.alt_m,
                         system_id=m.system_id, component_id=m.component_id,
                         target_system=m.target_system, profile=m.profile, rate_hz=m.rate_hz,
                         clock=clock, timesync=m.timesync, signing_key=key,
                         accept_unsigned=m.accept_unsigned,
                         signing_link_id=m.signing_link_id,
                         signing_timestamp_file=m.signing_timestamp_file,
                         text_interval_s=m.statustext_interval_s,
                         delay_advice_samples=m.delay_advice_samples,
                         **({"timesync_wait_s": 0.0} if receive_thread else {})), url


def _make_nmea(cfg, args):
    nmea = cfg.outputs.nmea
    if args.no_nmea or (not nmea.enabled and not args.nmea):
        return None
    from vispos.bridges.nmea import Datum, NmeaBridge, NmeaSettings
    from vispos.bridges.transports import open_transport

    url = args.nmea or nmea.url
    try:
        transport = open_transport(url)
    except (ValueError, OSError) as exc:
        raise VisposError(f"outputs.nmea.url: {exc}") from None
    settings = NmeaSettings(talker=nmea.talker, sentences=tuple(nmea.sentences),
                            lost_policy=nmea.lost_policy, utc_offset_s=nmea.utc_offset_s)
    datum = Datum(cfg.datum.lat_deg, cfg.datum.lon_deg, cfg.datum.alt_m)
    return NmeaBridge(transport, datum, settings, rate_hz=nmea.max_rate_hz), url


def _mavlink_report(bridge) -> list[str]:
    """Rate, latency and the delay parameter to set, from a MavlinkBridge's counters."""
    lines = []
    rate = bridge.achieved_rate_hz
    if rate is not None:
        low = f" (below the {bridge.min_rate_hz:g} Hz the autopilot needs)" \
            if rate < bridge.min_rate_hz else ""
        lines.append(f"rate while sending: {rate:.1f} Hz{low}")
    if bridge.latency.count:
        lines.append(f"capture -> send latency: median {bridge.latency_median_s * 1e3:.1f} ms, "
                     f"p99 {bridge.latency_p99_s * 1e3:.1f} ms over {bridge.latency.count} "
                     f"estimates")
        name, ms = bridge.delay_advice()
        lines.append(f"set {name} = {ms} ms on the autopilot")
    sync = bridge.clock_sync
    if bridge.timesync_enabled:
        lines.append(f"clock sync: {sync.source}" + (
            f", offset {sync.offset_s:.6f} s" if sync.offset_s is not None else
            " (no TIMESYNC/SYSTEM_TIME answer: usec on the capture clock)"))
    return lines


def _cmd_run(args) -> int:
    from vispos.config import load_config

    t_start = time.perf_counter()
    truth_rows = None
    attitude = []
    if args.recording:
        from vispos.io.sources import RecordingSource, read_truth

        source = RecordingSource(args.recording)
        rec_dir = Path(args.recording)
        if args.config:
            cfg = load_config(args.config)
        elif (rec_dir / "rig.json").is_file():
            cfg = load_config(rec_dir / "rig.json")
        else:
            raise VisposError(f"{rec_dir} has no rig.json: give --config FILE")
        attitude = source.attitude()
        for w in source.attitude_problems:
            print(f"vispos: warning: {w}", file=sys.stderr)
        tp = source.truth_path()
        truth_rows = read_truth(tp) if tp is not None else None
        frames, total, name = source, len(source), rec_dir.resolve().name
    else:
        from vispos.simulator import load_scenario, simulated_frames

        scenario = load_scenario(args.scenario or DEFAULT_SCENARIO)
        cfg = load_config(args.config) if args.config else scenario.load_rig_config()
        sim = simulated_frames(scenario, workers=args.workers)
        frames, total, name = sim, len(sim), Path(str(args.scenario or DEFAULT_SCENARIO)).stem
        truth_rows = sim.truth_rows()
        attitude = sim.attitude_samples()

    if args.set:
        from vispos.config import config_with_overrides, parse_overrides

        cfg = config_with_overrides(cfg, parse_overrides(args.set), "--set")
    cfg = live_view_config(cfg, args)
    out_dir = Path(args.out) if args.out else Path("vispos_out") / name
    from vispos.bridges.timesync import ReplayClock

    clock = ReplayClock()  # replayed frames: latency = processing time, delivery -> send
    frames = clock.frames(frames)
    mav = _make_mavlink(cfg, args, clock)
    bridge, url = mav if mav else (None, None)

    from vispos.pipeline import Pipeline

    nmea = _make_nmea(cfg, args)
    nmea_bridge, nmea_url = nmea if nmea else (None, None)
    recorders = make_recorders(cfg, args, live=cfg.outputs.live_view.enabled)
    pipeline = Pipeline(cfg, out_dir, mavlink=bridge,
                        outputs=[nmea_bridge] if nmea_bridge is not None else [],
                        recorders=recorders)
    try:
        start_live_view(recorders, cfg.outputs.live_view)
    except BaseException:  # Ctrl-C while waiting for a viewer: the MCAP is still completed
        pipeline.close()
        raise
    with _Progress(f"vispos run {name}", total, args.quiet) as prog:
        result = pipeline.run(frames, attitude, progress=prog.advance)
    if truth_rows is not None and args.recording is None:
        from vispos.io.sources import TRUTH_COLUMNS
        from vispos.simulator.recording import write_csv_table

        write_csv_table(out_dir / "truth.csv", TRUTH_COLUMNS, truth_rows)

    elapsed = time.perf_counter() - t_start
    ok = sum(1 for e in result.estimates if e.status == "ok")
    print(f"vispos run: {result.frames} frames ({result.bad_frames} skipped), "
          f"{len(result.fixes)} fixes, {sum(g.accepted for g in result.gates)} fused, "
          f"{ok} outputs ok, in {elapsed:.1f} s")
    for reason, n in sorted(result.bad_frame_reasons.items()):
        print(f"  skipped frames: {n} x {reason}")
    from vispos.offline.metrics import rejection_summary

    kept_out = rejection_summary(result.gates)
    if kept_out:
        print("  fixes kept out: " + ", ".join(f"{n} x {kind}" for kind, n in kept_out))
    for ev in result.events[:20]:
        print(f"  {ev}")
    if bridge is not None:
        also = f" with {', '.join(bridge.messages[1:])}" if len(bridge.messages) > 1 else ""
        print(f"MAVLink to {url}: {result.mavlink_sent} {bridge.messages[0]} sent{also}, "
              f"{result.mavlink_suppressed} withheld; profile {bridge.profile}, "
              f"at most {bridge.rate_hz:g} Hz"
              + (", signed" if bridge.signing_key is not None else ""))
        for reason, n in sorted(bridge.suppressed_by_reason.items()):
            print(f"  withheld: {n} x {reason}")
        for line in _mavlink_report(bridge):
            print(f"  {line}")
    if nmea_bridge is not None:
        print(f"NMEA to {nmea_url}: {nmea_bridge.sent} positions sent "
              f"({nmea_bridge.sentences_sent} sentences), "
              f"{nmea_bridge.sent_invalid} no-fix sets, {nmea_bridge.suppressed} not sent "
              f"(rate limit or no fix)")
    print(f"logs: {out_dir / 'fixes.jsonl'}, {out_dir / 'filtered.jsonl'}")
    for what, path in (("MCAP", args.mcap), ("ROS 2 bag", args.ros2_bag)):
        if path:
            print(f"{what}: {path}")
    for line in filter(None, (getattr(r, "live_summary", lambda: None)() for r in recorders)):
        print(line)
    if truth_rows is not None:
        from vispos.offline.metrics import Truth, evaluate, format_report

        report = evaluate(pipeline.rig, Truth(truth_rows), result.fixes, result.estimates)
        print()
        print(format_report(report))
    return 0


def _cmd_simulate(args) -> int:
    from vispos.simulator import load_scenario, write_recording

    scenario = load_scenario(args.scenario)
    out = Path(args.out_dir)
    t0 = time.perf_counter()
    with _Progress(f"vispos simulate {Path(str(args.scenario)).stem}", scenario.n_frames,
                   args.quiet) as prog:
        write_recording(scenario, out, progress=lambda done, total: prog.advance(1),
                        workers=args.workers)
    print(f"vispos simulate: {scenario.n_frames} frame pairs -> {out} "
          f"in {time.perf_counter() - t0:.1f} s")
    return 0
