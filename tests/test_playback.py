"""A looping recording without holes: vispos.io.playback's play order (bounce / restart),
the daemon's schedule and attitude on it (fake clocks), and what the autopilot gets from
the short drift played both ways (filter and MAVLink bridge, decoded by node-mavlink)."""

from __future__ import annotations

import numpy as np
import pytest
import test_daemon  # its fixture: a simulated short recording
import test_mavlink as tm  # the independent decoder (node-mavlink)
from fakerec import ClockStop, left_recording

from vispos.daemon.config import SourceConfig
from vispos.io.capture import PlaybackClock, RecordingSide
from vispos.io.playback import (
    Schedule,
    ScheduledAttitude,
    attitude_cycle,
    frame_cycle,
    played_cycles,
)
from vispos.records import AttitudeSample

node_decoder = tm.node_decoder
short_rec = test_daemon.short_rec


def test_bounce_plays_back_and_forth_without_showing_an_end_twice():
    order, times, duration = frame_cycle([0.0, 0.2, 0.4, 0.6], 0.2, "bounce")
    assert order == [0, 1, 2, 3, 2, 1]
    assert times == pytest.approx([0.0, 0.2, 0.4, 0.6, 0.8, 1.0])
    assert duration == pytest.approx(1.2)  # frame 0 again at 1.2: one period after frame 1
    assert frame_cycle([0.0, 0.2, 0.4, 0.6], 0.2, "restart") == ([0, 1, 2, 3],
                                                                 [0.0, 0.2, 0.4, 0.6],
                                                                 pytest.approx(0.8))
    assert frame_cycle([0.0, 0.2], 0.2, "bounce")[0] == [0, 1]  # nothing between the ends
    with pytest.raises(ValueError, match="bounce, restart"):
        frame_cycle([0.0, 0.2], 0.2, "pingpong")
    with pytest.raises(ValueError, match="> 0"):
        frame_cycle([0.0, 0.2], 0.0, "bounce")


def test_bounce_mirrors_the_attitude_and_reverses_its_rates():
    samples = [AttitudeSample(10.0 + t, 0.1 * t, 0.0, 1.0, 0.5, -0.25, 0.125)
               for t in (0.0, 0.3, 0.6)]
    cyc = attitude_cycle(samples, 10.0, 0.6)
    assert [t for t, _ in cyc] == pytest.approx([0.0, 0.3, 0.6, 0.9])
    back = cyc[2][1]
    assert back.roll_rad == pytest.approx(0.06) and (back.rollspeed_radps, back.pitchspeed_radps,
                                                    back.yawspeed_radps) == (-0.5, 0.25, -0.125)
    assert cyc[1][1].rollspeed_radps == 0.5  # forward: as recorded
    played = ScheduledAttitude(samples, 10.0, 1.2, PlaybackClock(100.0, lambda: 0.0), loop=True,
                               turn_s=0.6)
    t = [a.t_s for a in played.until(102.5, history_s=10.0)]
    assert t == pytest.approx([100.0, 100.3, 100.6, 100.9, 101.2, 101.5, 101.8, 102.1, 102.4])


def test_a_bounced_recording_plays_its_images_back_and_forth_at_increasing_times(tmp_path):
    # 4 frames 0.2 s apart, image k filled with k
    left_recording(tmp_path, [np.full((4, 4), k, np.uint8) for k in range(4)])
    now = [100.0]
    stop = ClockStop(now)  # waiting moves the fake clock on

    src = RecordingSide("left", SourceConfig(kind="recording", location=str(tmp_path), loop=True),
                        PlaybackClock(epoch_s=100.0, clock=lambda: now[0]))
    seen = []
    for _ in range(3):  # the capture thread reopens the source at each cycle's end
        src.open()
        while (img := src.read(stop)) is not None:
            seen.append((int(img.image[0, 0]), img.t_capture_s, img.seq))
    assert [k for k, _, _ in seen] == [0, 1, 2, 3, 2, 1] * 3
    assert np.diff([t for _, t, _ in seen]) == pytest.approx([0.2] * 17)
    assert [s for _, _, s in seen] == list(range(1, 19))
    restart = RecordingSide("left", SourceConfig(kind="recording", location=str(tmp_path),
                                                 loop=True, loop_mode="restart"),
                            PlaybackClock(epoch_s=now[0], clock=lambda: now[0]))
    restart.open()
    assert [restart.read(stop).image[0, 0] for _ in range(4)] == [0, 1, 2, 3]
    assert restart.read(stop) is None  # and from frame 0 again


def test_the_schedule_joins_a_bounce_on_its_way_back():
    now = [0.0]
    s = Schedule([0.0, 0.2, 0.4, 0.6], PlaybackClock(epoch_s=100.0, clock=lambda: now[0]),
                  "bounce")
    now[0] = 100.85  # on the way back: frame 2 played at 100.8, frame 1 is due at 101.0
    s.join()
    assert (s.pass_n, s.order[s.k], s.due_s()) == (0, 1, pytest.approx(101.0))


def _sent_by_the_bridge(rec, mode: str, cycles: int, tmp_path, node_decoder):
    """The short drift played ``cycles`` cycles as the daemon plays it, through the
    pipeline's filter and a MAVLink bridge on a fake transport: the (usec, reset_counter)
    of every VISION_POSITION_ESTIMATE on the wire, decoded by node-mavlink."""
    from vispos.bridges.mavlink import MavlinkBridge
    from vispos.config import load_config
    from vispos.io.sources import RecordingSource
    from vispos.pipeline import Pipeline

    class Wire:
        errors, last_error = 0, None

        def __init__(self):
            self.data = bytearray()

        def write(self, b):
            self.data += b

        def read(self):
            return b""

    cfg = load_config(rec / "rig.json")
    vision = Pipeline(cfg, None, fuse=False)
    src = RecordingSource(rec)
    frames = [(f, vision.vision(f)) for f in map(vision.admit, src) if f is not None]
    play, att, _ = played_cycles(frames, src.attitude(), mode, cycles)
    wire = Wire()
    bridge = MavlinkBridge(wire, cfg.datum.lat_deg, cfg.datum.lon_deg, cfg.datum.alt_m)
    pipe = Pipeline(cfg, None, mavlink=bridge)
    k = 0
    for frame, fixes in play:
        while k < len(att) and att[k].t_s - pipe.filter.attitude_delay_s <= frame.t_s:
            pipe.filter.process_attitude(att[k])
            k += 1
        pipe.fuse(frame, fixes)
    msgs = tm.decode_ok(node_decoder, bytes(wire.data), tmp_path)
    return [(m["fields"]["usec"], m["fields"]["reset_counter"]) for m in msgs
            if m["name"] == "VISION_POSITION_ESTIMATE"]


def test_a_bounced_loop_leaves_the_autopilot_no_hole_where_a_restart_left_one(
        short_rec, tmp_path, node_decoder):
    """The short scenario drifts 1 m in 3 s: played from the start again, the vessel jumps
    1 m back, the filter rejects it, coasts and restarts (a 0.6 s hole at 5 fps, over
    ArduPilot's 0.3 s vision health limit, at every restart). Played bounce, the path is
    continuous: every gap is one frame period and the track never restarts."""
    bounce = _sent_by_the_bridge(short_rec, "bounce", 3, tmp_path, node_decoder)
    gaps_s = np.diff([u for u, _ in bounce]) / 1e6
    assert len(bounce) >= 3 * 28 - 2  # every frame but the first's start-up
    assert gaps_s.max() == pytest.approx(0.2, abs=1e-5)
    assert {r for _, r in bounce} == {0}
    restart = _sent_by_the_bridge(short_rec, "restart", 3, tmp_path, node_decoder)
    gaps_s = np.diff([u for u, _ in restart]) / 1e6
    assert (gaps_s > 0.3).sum() == 2 and max(r for _, r in restart) == 2


def test_loop_takes_a_mode_and_bounces_by_default(short_rec):
    from types import SimpleNamespace

    from vispos.cli.daemon import _config_and_daemon

    for loop, mode in (("bounce", "bounce"), ("restart", "restart")):
        _, d, _ = _config_and_daemon(SimpleNamespace(recording=str(short_rec), loop=loop,
                                                     config=None))
        assert (d.sources.left.loop, d.sources.left.loop_mode) == (True, mode)
    from vispos.cli import _parser

    args = _parser().parse_args(["daemon", "--recording", str(short_rec), "--loop"])
    assert args.loop == "bounce"


def test_a_recordings_attitude_bounces_with_its_frames(short_rec):
    """The daemon's attitude stream follows the frames' loop mode: bounced, the samples
    of the way back are there, mirrored, their rates negated; restarted, each sample once."""
    from vispos.io.playback import recording_attitude

    clock = PlaybackClock(epoch_s=100.0, clock=lambda: 0.0)
    cfg = SourceConfig(kind="recording", location=str(short_rec), loop=True)
    bounce = recording_attitude(cfg, clock)
    restart = recording_attitude(cfg.model_copy(update={"loop_mode": "restart"}), clock)
    assert len(bounce.samples) > len(restart.samples) and bounce.duration_s > restart.duration_s
    times = [t for t, _ in bounce.cycle]
    assert all(b > a for a, b in zip(times, times[1:], strict=False))  # one way through time
    back = bounce.cycle[-1][1]
    orig = min(restart.samples, key=lambda a: abs(a.t_s - back.t_s))
    assert back.t_s == orig.t_s and back.yawspeed_radps == -orig.yawspeed_radps
