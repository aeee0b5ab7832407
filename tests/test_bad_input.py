"""Bad input: a clear one-line error or a counted skip, never a traceback or a position from it."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from vispos.bridges.transports import MemoryTransport
from vispos.config import builtin_config_path, load_config
from vispos.errors import RecordingError
from vispos.io.sources import RecordingSource
from vispos.pipeline import Pipeline


def _copy(sample_quay, tmp_path, n=6):
    d = tmp_path / "rec"
    (d / "left").mkdir(parents=True)
    (d / "right").mkdir()
    lines = (sample_quay / "frames.csv").read_text().splitlines()
    (d / "frames.csv").write_text("\n".join(lines[: n + 1]) + "\n")
    for line in lines[1: n + 1]:
        _, _, _, left, right = line.split(",")
        shutil.copy(sample_quay / left, d / left)
        shutil.copy(sample_quay / right, d / right)
    shutil.copy(sample_quay / "truth.csv", d / "truth.csv")
    shutil.copy(sample_quay / "rig.json", d / "rig.json")
    return d


def _vispos(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "vispos.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=120)


def test_missing_and_unreadable_images_are_counted_and_skipped(sample_quay, tmp_path):
    d = _copy(sample_quay, tmp_path)
    (d / "left" / "000002.jpg").unlink()
    (d / "right" / "000003.jpg").write_bytes(b"not a jpeg at all")
    cfg = load_config(builtin_config_path("sample_quay"))

    class Bridge:
        def __init__(self):
            self.sent = []

        def tick(self, now_s):
            pass

        def send_estimate(self, est):
            self.sent.append(est.t_s)
            return True

    bridge = Bridge()
    src = RecordingSource(d)
    res = Pipeline(cfg, tmp_path / "out", mavlink=bridge).run(src)
    assert res.frames == 6 and res.bad_frames == 2
    assert res.bad_frame_reasons == {"missing image left/000002.jpg": 1,
                                     "unreadable image right/000003.jpg": 1}
    bad_times = {7201.0, 7201.5}
    assert not bad_times & {f.t_s for f in res.fixes}
    assert not bad_times & set(bridge.sent)  # no position from a bad frame
    assert len(bridge.sent) > 0


def test_empty_and_malformed_frames_csv(tmp_path):
    d = tmp_path / "rec"
    d.mkdir()
    with pytest.raises(RecordingError, match="no frames.csv"):
        RecordingSource(d)
    (d / "frames.csv").write_text("")
    with pytest.raises(RecordingError, match="missing column"):
        RecordingSource(d)
    (d / "frames.csv").write_text("index,t_left_s,t_right_s,left,right\n")
    with pytest.raises(RecordingError, match="no frames"):
        RecordingSource(d)
    (d / "frames.csv").write_text("index,t_left_s,t_right_s,left,right\nx,abc,,l.png,\n")
    frames = list(RecordingSource(d))
    assert len(frames) == 1 and "row 2" in frames[0].error


def test_cli_errors_are_one_line_without_traceback(sample_quay, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text((builtin_config_path("sample_quay").read_text())
                   .replace("max_skew_s: 0.005", "max_skew_s: -1"))
    cases = [
        (["run", "--config", str(bad), "--recording", str(sample_quay)], "stereo.max_skew_s"),
        (["run", "--recording", str(tmp_path / "nowhere")], "does not exist"),
        (["run", "--config", str(tmp_path / "none.yaml"), "--recording", str(sample_quay)],
         "cannot read config"),
        (["simulate", "--scenario", str(tmp_path / "none.yaml"), str(tmp_path / "o")], "scenario"),
    ]
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "frames.csv").write_text("index,t_left_s,t_right_s,left,right\n")
    cases.append((["run", "--config", str(builtin_config_path("sample_quay")),
                   "--recording", str(empty)], "no frames"))
    for args, needle in cases:
        r = _vispos(*args, "--quiet" if args[0] == "run" else "--quiet", cwd=tmp_path)
        assert r.returncode == 2, (args, r.stderr)
        assert "Traceback" not in r.stderr
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert len(lines) == 1 and lines[0].startswith("vispos: error: "), r.stderr
        assert needle in lines[0], (needle, lines[0])


def test_bad_mavlink_url_is_a_config_error(sample_quay, tmp_path):
    r = _vispos("run", "--recording", str(sample_quay), "--mavlink", "carrier-pigeon:1",
                "--quiet", "--out", str(tmp_path / "o"))
    assert r.returncode == 2 and "outputs.mavlink.url" in r.stderr and "Traceback" not in r.stderr


def test_mavlink_withheld_while_not_ok(sample_quay, tmp_path):
    from vispos.bridges.mavlink import MavlinkBridge

    d = _copy(sample_quay, tmp_path, n=4)
    cfg = load_config(builtin_config_path("sample_quay"))
    t = MemoryTransport()
    bridge = MavlinkBridge(t, 63.0, 10.0, 0.0)
    res = Pipeline(cfg, None, mavlink=bridge).run(RecordingSource(d))
    statuses = [e.status for e in res.estimates]
    assert statuses[0] == "init"
    assert res.mavlink_sent == statuses.count("ok")
    assert res.mavlink_suppressed == len(statuses) - statuses.count("ok")


def test_unreadable_attitude_rows_are_skipped_with_a_warning(sample_quay, tmp_path, capsys):
    """One row of attitude.csv with text where a number belongs, one with NaN: the run goes
    on with the other samples (it stopped with 'bad number in row 3') and says so once."""
    from vispos.cli import main

    d = _copy(sample_quay, tmp_path)
    rows = ["t_s,roll_rad,pitch_rad,yaw_rad,rollspeed_radps,pitchspeed_radps,yawspeed_radps"]
    rows += [f"{7200.0 + 0.1 * k:.1f},0.0,0.0,0.17,0.0,0.0,0.0" for k in range(40)]
    rows[2] = "7200.1,abc,0.0,0.17,0.0,0.0,0.0"
    rows[5] = "7200.4,nan,0.0,0.17,0.0,0.0,0.0"
    (d / "attitude.csv").write_text("\n".join(rows) + "\n")
    src = RecordingSource(d)
    assert len(src.attitude()) == 38
    assert src.attitude_problems == [f"{d / 'attitude.csv'}: 2 row(s) without finite numbers skipped (first: row 3)"]
    assert main(["run", "--recording", str(d), "--out", str(tmp_path / "out"), "--no-mavlink", "--no-nmea",
                 "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "vispos: warning:" in err and "2 row(s) without finite numbers skipped (first: row 3)" in err
