"""vispos check: the sample recording passes with a (fake) autopilot on the link; a
deliberately broken recording, broken configs and a dead link each give the precise
PROBLEM line and a nonzero exit status."""

from __future__ import annotations

import csv
import math
import os
import shutil
import socket
import threading
from pathlib import Path

import pytest
import yaml

from vispos.cli import main
from vispos.config import builtin_config_path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

N_FRAMES = 6


class FakeAutopilot:
    """UDP 'autopilot': answers every datagram with HEARTBEAT (ArduPilot) and ATTITUDE."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.got = 0
        self._stop = False
        self._mav = mavlink2.MAVLink(None, 1, 1)
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self):
        while not self._stop:
            try:
                _, peer = self.sock.recvfrom(2048)
            except OSError:
                continue
            self.got += 1
            hb = self._mav.heartbeat_encode(mavlink2.MAV_TYPE_SURFACE_BOAT,
                                            mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
            att = self._mav.attitude_encode(1000, 0.01, 0.02, 0.5, 0.0, 0.0, 0.0)
            for m in (hb, att):
                self.sock.sendto(m.pack(self._mav), peer)

    def close(self):
        self._stop = True
        self._thread.join(1)
        self.sock.close()


def _config(tmp_path: Path, name: str = "cfg.yaml", **edit) -> Path:
    data = yaml.safe_load(builtin_config_path("sample_quay").read_text())
    for key, value in edit.items():
        node = data
        *path, last = key.split("__")
        for p in path:
            node = node[int(p)] if p.isdigit() else node.setdefault(p, {})
        node[last] = value
    p = tmp_path / name
    p.write_text(yaml.safe_dump(data, sort_keys=False))
    return p


def _copy_recording(src: Path, dst: Path, n: int, edit_rows=None) -> Path:
    (dst / "left").mkdir(parents=True)
    (dst / "right").mkdir()
    with (src / "frames.csv").open() as f:
        rows = list(csv.DictReader(f))[:n]
    for r in rows:
        for side in ("left", "right"):
            shutil.copy(src / r[side], dst / r[side])
    if edit_rows is not None:
        rows = edit_rows(rows)
    with (dst / "frames.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["index", "t_left_s", "t_right_s", "left", "right"])
        w.writeheader()
        w.writerows(rows)
    return dst


def _run(capsys, args) -> tuple[int, str]:
    rc = main(["check", "--quiet", *args])
    return rc, capsys.readouterr().out


def _line(out: str, status: str, item: str) -> str:
    lines = [ln for ln in out.splitlines() if ln.split()[:2] == [status, item]]
    assert lines, f"no {status} {item} line in:\n{out}"
    return lines[0]


def test_sample_recording_passes_with_autopilot(sample_quay, tmp_path, capsys):
    ap = FakeAutopilot()
    try:
        cfg = _config(tmp_path, outputs__mavlink__url=f"udp:127.0.0.1:{ap.port}")
        rc, out = _run(capsys, ["--config", str(cfg), "--recording", str(sample_quay),
                                "--frames", str(N_FRAMES), "--fps", "2", "--link-timeout-s", "3"])
    finally:
        ap.close()
    assert rc == 0, out
    assert "PROBLEM" not in out
    for item in ("config", "frames", "images", "rate", "skew", "sync", "markers", "reprojection",
                 "stereo/mono", "mavlink"):
        _line(out, "OK", item)
    assert "id 3: 6/6, id 4: 6/6, id 5: 6/6" in out
    assert "autopilot HEARTBEAT from system 1" in out
    _line(out, "WARN", "attitude")  # the sample has no attitude.csv
    assert out.strip().endswith("vispos check: WARN")
    assert ap.got >= 1  # we announced ourselves


def test_pairs_stamped_together_but_not_of_one_instant(sample_quay, tmp_path, capsys):
    """Every right image the previous trigger's (0.5 s old), stamped as its left's: the
    stamps look perfect, the images are not of one instant (a broken hardware trigger)."""
    def edit(rows):
        rights = [r["right"] for r in rows]
        for k, r in enumerate(rows[1:], start=1):
            r["right"] = rights[k - 1]
        return rows[1:]

    rec = _copy_recording(sample_quay, tmp_path / "rec", N_FRAMES + 1, edit)
    rc, out = _run(capsys, ["--config", str(_config(tmp_path)), "--recording", str(rec),
                            "--fps", "2", "--no-link"])
    assert rc == 1
    _line(out, "OK", "skew")  # the stamps say nothing is wrong
    sync = _line(out, "PROBLEM", "sync")
    assert f"{N_FRAMES} of {N_FRAMES} pairs stamped together but not of one instant" in sync


def test_broken_recording(sample_quay, tmp_path, capsys):
    def edit(rows):
        for r in rows:  # the right camera lags 61 ms behind
            r["t_right_s"] = f"{float(r['t_left_s']) + 0.061:.6f}"
        rows[2]["left"] = "left/missing.jpg"  # an image that is not there
        del rows[4]  # a dropped frame
        return rows

    rec = _copy_recording(sample_quay, tmp_path / "rec", N_FRAMES + 1, edit)
    rc, out = _run(capsys, ["--config", str(_config(tmp_path)), "--recording", str(rec),
                            "--fps", "5", "--no-link"])
    assert rc == 1
    assert "stereo skew 61.0 ms > 5.0 ms (stereo.max_skew_s) in 5 of 5 pairs" in _line(out, "PROBLEM", "skew")
    assert "1 of 6 frames unreadable (first: frame 2: missing image left/missing.jpg)" in \
        _line(out, "PROBLEM", "frames")
    rate = _line(out, "PROBLEM", "rate")
    assert "frame rate 2.00 Hz, expected 5 Hz" in rate and "about 1 frames dropped" in rate
    assert "no stereo fix" in _line(out, "PROBLEM", "stereo/mono")
    assert "mavlink" not in out


def test_config_disagreeing_with_the_recording(sample_quay, tmp_path, capsys):
    # markers printed at another size than the map says; cameras configured at another size
    cfg = _config(tmp_path, markers__0__size_m=0.30, markers__1__size_m=0.30, markers__2__size_m=0.30,
                  cameras__left__size_px=[1280, 960])
    rc, out = _run(capsys, ["--config", str(cfg), "--recording", str(sample_quay), "--frames", "3",
                            "--no-link"])
    assert rc == 1
    assert "left images are 1280x1024, cameras.left.size_px is 1280x960" in _line(out, "PROBLEM", "images")
    dis = _line(out, "PROBLEM", "stereo/mono")
    assert "stereo and mono fixes disagree by" in dis and "markers[].size_m" in dis
    pct = float(dis.split("disagree by ")[1].split(" %")[0])
    assert 10 < pct < 18  # 0.30 / 0.2628 = +14 % range for mono


def test_invalid_config_and_dead_link(tmp_path, capsys):
    data = yaml.safe_load(builtin_config_path("sample_quay").read_text())
    del data["cameras"]
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump(data))
    rc, out = _run(capsys, ["--config", str(bad)])
    assert rc == 1
    assert "cameras: required key missing" in _line(out, "PROBLEM", "config")
    # nothing listens on this port
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    cfg = _config(tmp_path, outputs__mavlink__url=f"udp:127.0.0.1:{port}")
    rc, out = _run(capsys, ["--config", str(cfg), "--link-timeout-s", "0.3"])
    assert rc == 1
    assert f"no autopilot HEARTBEAT from system 1 on udp:127.0.0.1:{port} within 0.3 s" in \
        _line(out, "PROBLEM", "mavlink")


def test_nmea_link(tmp_path, capsys):
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2)
    try:
        cfg = _config(tmp_path, outputs__mavlink__enabled=False, outputs__nmea__enabled=True,
                      outputs__nmea__url=f"udp:127.0.0.1:{rx.getsockname()[1]}")
        rc, out = _run(capsys, ["--config", str(cfg)])
        data = rx.recv(1024)
    finally:
        rx.close()
    assert rc == 0, out
    _line(out, "OK", "nmea")
    assert data.startswith(b"$GPTXT,01,01,02,vispos check*") and data.endswith(b"\r\n")


def test_live_camera_that_cannot_open(tmp_path, capsys):
    cfg = _config(tmp_path)
    rc, out = _run(capsys, ["--config", str(cfg), "--live", "--left-camera", str(tmp_path / "nocam"),
                            "--no-link"])
    assert rc == 1
    assert "cannot open left camera" in _line(out, "PROBLEM", "cameras")


@pytest.mark.parametrize("bad", [["--recording", "/nonexistent/rec"]])
def test_missing_recording(tmp_path, capsys, bad):
    rc, out = _run(capsys, ["--config", str(_config(tmp_path)), *bad, "--no-link"])
    assert rc == 1
    assert "does not exist" in _line(out, "PROBLEM", "recording")


def test_gather_applies_the_configs_consistency_checks(sample_quay):
    """`vispos check` runs the fix maker with the config's `checks:` section, not defaults:
    a precision limit below every fix keeps them all out, checks switched off keep none out."""
    from vispos.config import config_from_dict, load_config
    from vispos.io.sources import RecordingSource
    from vispos.setup.check import gather

    base = load_config(sample_quay / "rig.json").model_dump()

    def failed(**checks):
        data = {**base, "checks": {**base["checks"], **checks}}
        st = gather(config_from_dict(data), RecordingSource(sample_quay), max_frames=3)
        per_marker = [f for f in st.fixes if f.method != "multi"]
        assert per_marker
        return [f.extra.get("check_failed", "") for f in per_marker]

    reasons = failed(max_range_sigma_m=1e-6)
    # every fix is kept out; those another check fails first (a mono pair that disagrees) aside,
    # by the precision check
    assert all(reasons) and any(r.startswith("precision") for r in reasons)
    assert all(r.startswith("precision") for r in reasons if not r.startswith("agree"))
    assert not any(failed(enabled=False))


def test_corner_sigma_line_reports_the_learned_value(sample_quay):
    """`vispos check` reports each camera's corner sigma learned from its mono residuals:
    not learned on a few frames, learned on the whole sample (the independent renderer's
    corners are 0.13-0.14 px off rms), a warning above --max-corner-sigma-px."""
    from vispos.config import load_config
    from vispos.io.sources import RecordingSource
    from vispos.setup.check import WARN, Limits, frame_checks, gather

    cfg = load_config(sample_quay / "rig.json")
    few = gather(cfg, RecordingSource(sample_quay), max_frames=3)
    lines = [ln for ln in frame_checks(cfg, few, Limits(), None) if ln.item == "corners"]
    assert [ln.status for ln in lines] == ["OK", "OK"]
    assert all("not learned" in ln.message for ln in lines)
    st = gather(cfg, RecordingSource(sample_quay))
    for cam in ("left", "right"):
        sigma, n = st.corner_sigma[cam]
        assert n >= 20 and 0.08 <= sigma <= 0.2, (cam, sigma, n)
    lines = [ln for ln in frame_checks(cfg, st, Limits(), None) if ln.item == "corners"]
    assert [ln.status for ln in lines] == ["OK", "OK"] and "learned from" in lines[0].message
    lines = [ln for ln in frame_checks(cfg, st, Limits(max_corner_sigma_px=0.05), None)
             if ln.item == "corners"]
    assert [ln.status for ln in lines] == [WARN, WARN]
    assert "cameras.left.K, D" in lines[0].message


def _with_attitude(sample: Path, dst: Path, roll_bias_deg: float, pitch_bias_deg: float) -> Path:
    """The sample recording with an attitude.csv made from its truth (an independent renderer's
    pose) plus a constant roll/pitch error: an autopilot board not levelled to the cameras."""
    rec = _copy_recording(sample, dst, 24)
    with (sample / "truth.csv").open() as f:
        rows = list(csv.DictReader(f))
    with (rec / "attitude.csv").open("w") as f:
        f.write("t_s,roll_rad,pitch_rad,yaw_rad,rollspeed_radps,pitchspeed_radps,yawspeed_radps\n")
        for r in rows:
            f.write(f"{r['t_s']},{float(r['roll_rad']) + math.radians(roll_bias_deg)},"
                    f"{float(r['pitch_rad']) + math.radians(pitch_bias_deg)},{r['yaw_rad']},0,0,0\n")
    return rec


def test_level_check_finds_an_autopilot_not_levelled_to_the_cameras(sample_quay, tmp_path, capsys):
    cfg = builtin_config_path("sample_quay")
    rec = _with_attitude(sample_quay, tmp_path / "biased", 1.0, -0.8)
    rc, out = _run(capsys, ["--config", str(cfg), "--recording", str(rec), "--no-link"])
    line = _line(out, "WARN", "level")
    roll = float(line.split("roll ")[1].split(" deg")[0])
    pitch = float(line.split("pitch ")[1].split(" deg")[0])
    assert abs(roll - 1.0) < 0.2 and abs(pitch + 0.8) < 0.3, line
    assert "filter.attitude_bias_sigma_rad" in line and "AHRS_TRIM" in line
    assert rc == 0  # a WARN, not a reason to stay in port
    rec0 = _with_attitude(sample_quay, tmp_path / "level", 0.0, 0.0)
    rc, out = _run(capsys, ["--config", str(cfg), "--recording", str(rec0), "--no-link"])
    line = _line(out, "OK", "level")
    assert abs(float(line.split("roll ")[1].split(" deg")[0])) < 0.2, line


def _lagged_recording(tmp_path: Path, lag_s: float) -> Path:
    """The short hard-turn scene recorded by the simulator, its attitude.csv stamped lag_s
    late (the autopilot reports each attitude lag_s after the instant it describes)."""
    rec = tmp_path / f"turn_{lag_s:g}"
    assert main(["simulate", "--scenario", "fault_hard_turn_short", str(rec), "--quiet"]) == 0
    p = rec / "attitude.csv"
    with p.open() as f:
        rows = list(csv.DictReader(f))
    with p.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            r["t_s"] = f"{float(r['t_s']) + lag_s:.6f}"
            w.writerow(r)
    return rec


def test_attitude_delay_setting_takes_a_late_autopilot_out(tmp_path, capsys):
    """A 40 ms late attitude in a hard turn (50 deg/s: 2 degrees of heading, as the gyro's
    rate is integrated): filter.attitude_delay_s fuses each sample at its stamp minus the
    delay. The filtered outputs' 95th percentile error halves with it, and their NEES falls
    (before the heading budget tested each frame against the rest, the late attitude took
    the NEES to ~8; since, the frames' disagreement widens the heading: 1.39 against 0.92)."""
    cfg = builtin_config_path("thesis")
    rec = _lagged_recording(tmp_path, 0.04)
    capsys.readouterr()
    nees, p95 = {}, {}
    for d in (0.0, 0.04):
        assert main(["run", "--recording", str(rec), "--config", str(cfg), "--no-mavlink", "--quiet",
                     "--out", str(tmp_path / f"o{d}"), "--set", f"filter.attitude_delay_s={d}",
                     # the edge fit's corners: with the photometric fit's the vision alone is so
                     # sure that the late attitude costs little (p95 1.0 -> 0.6 cm with the delay)
                     "--set", "aruco.photometric_max_side_px=0"]) == 0
        o = capsys.readouterr().out
        nees[d] = float(o.split("mean horizontal NEES ")[1].split(",")[0])
        p95[d] = float(_line(o, "filtered", "4-7").split()[5])
    assert p95[0.0] > 2.0 * p95[0.04] and nees[0.0] > nees[0.04] + 0.2, (p95, nees)


def test_facing_check_finds_a_marker_facing_off_its_map(sample_quay, tmp_path, capsys):
    """The independent sample recording, its map's marker 4 turned 2 degrees: the stereo
    yaw of marker 4 against the heading the other markers' centres give reads +2 (its map
    facing minus its true one) and the line is a WARN naming it; the exact map reads within
    0.5 deg for every marker (measured +0.13 / +0.27 / -0.42) and is OK."""
    cfg = builtin_config_path("sample_quay")
    rc, out = _run(capsys, ["--config", str(cfg), "--recording", str(sample_quay), "--no-link"])
    line = _line(out, "OK", "facing")
    vals = [float(p.split(" deg")[0].split()[1]) for p in line.split("id ")[1:]]
    assert len(vals) == 3 and max(abs(v) for v in vals) < 0.6, line
    d = yaml.safe_load(cfg.read_text())
    for m in d["markers"]:
        if m["id"] == 4:
            m["facing_deg"] += 2.0
    bad = tmp_path / "turned.yaml"
    bad.write_text(yaml.safe_dump(d))
    rc, out = _run(capsys, ["--config", str(bad), "--recording", str(sample_quay), "--no-link"])
    line = _line(out, "WARN", "facing")
    v4 = float(line.split("id 4 ")[1].split(" deg")[0])
    assert 1.5 < v4 < 3.0, line
    assert "id 4: facing_deg" in line and "id 3: facing_deg" not in line and "id 5: facing_deg" not in line
    assert rc == 0
