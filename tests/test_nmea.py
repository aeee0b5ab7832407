"""NMEA 0183 output, checked by decoders that are not ours.

Every sentence is parsed by ``pynmea2`` with checksum checking; Debian's
``gpsd`` reads our bytes from a pty (as from a serial GPS) and from UDP and
reports what it understood as JSON. Expected positions come from a WGS84
conversion written here (ECEF by hand), not from pymap3d, which the bridge
uses.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import socket
import subprocess
import time
from dataclasses import replace
from datetime import UTC, datetime

import numpy as np
import pynmea2
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vispos.bridges.nmea import (
    SENTENCE_TYPES,
    Datum,
    NmeaBridge,
    NmeaSettings,
    checksum,
    format_lat,
    format_lon,
    frame_sentence,
    horizontal_error,
    nmea_sentences,
)
from vispos.bridges.transports import MemoryTransport, open_transport
from vispos.records import NavEstimate

# Southern and eastern so sign errors show.
DATUM = Datum(-41.2923814, 174.7787463, 12.345)
T0_S = 1765600000.0  # 2025-12-13T04:26:40Z as UNIX time
ALL = NmeaSettings(sentences=SENTENCE_TYPES)


def estimate(**overrides) -> NavEstimate:
    values = dict(
        t_s=T0_S + 0.12,
        p_ned_m=np.array([12.3456, -7.891, 0.4321]),
        v_ned_mps=np.array([0.5, -0.25, 0.0]),
        roll_rad=0.0123,
        pitch_rad=-0.0456,
        yaw_rad=-0.5,
        cov_ned_m2=np.array([[0.04, 0.012, 0.0], [0.012, 0.09, 0.0], [0.0, 0.0, 0.01]]),
        yaw_var_rad2=0.001,
        cov_pose=np.eye(6),
        status="ok",
        reset_counter=0,
    )
    values.update(overrides)
    return NavEstimate(**values)


# -- an independent geodesy oracle (WGS84 by hand) ----------------------------

A_M = 6378137.0
F = 1.0 / 298.257223563
E2 = F * (2.0 - F)


def _ecef(lat, lon, h):
    lat, lon = math.radians(lat), math.radians(lon)
    n = A_M / math.sqrt(1.0 - E2 * math.sin(lat) ** 2)
    return np.array([(n + h) * math.cos(lat) * math.cos(lon),
                     (n + h) * math.cos(lat) * math.sin(lon),
                     (n * (1.0 - E2) + h) * math.sin(lat)])


def oracle_lat_lon(p_ned_m, datum: Datum) -> tuple[float, float, float]:
    lat0, lon0 = math.radians(datum.lat_deg), math.radians(datum.lon_deg)
    sl, cl, so, co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)
    ecef_from_ned = np.array([[-sl * co, -so, -cl * co],
                              [-sl * so, co, -cl * so],
                              [cl, 0.0, -sl]])
    x, y, z = _ecef(datum.lat_deg, datum.lon_deg, datum.alt_m) + ecef_from_ned @ np.asarray(p_ned_m)
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    lat = math.atan2(z, p * (1.0 - E2))
    for _ in range(10):  # fixed-point iteration, converges to ~1e-15 rad
        n = A_M / math.sqrt(1.0 - E2 * math.sin(lat) ** 2)
        h = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1.0 - E2 * n / (n + h)))
    return math.degrees(lat), math.degrees(lon), h


def parse_all(sentences: list[str]) -> dict[str, pynmea2.NMEASentence]:
    out = {}
    for s in sentences:
        assert s.endswith("\r\n") and s.startswith("$")
        assert len(s) <= 82, f"longer than NMEA's 82 characters: {s!r}"
        msg = pynmea2.parse(s.strip(), check=True)
        out[msg.sentence_type] = msg
    return out


# -- framing ---------------------------------------------------------------------


def test_checksum_of_the_textbook_gga():
    body = "GPGGA,123519,4807.038,N,01131.000,E,1,08,0.9,545.4,M,46.9,M,,"
    assert checksum(body) == "47"
    assert frame_sentence(body) == f"${body}*47\r\n"
    with pytest.raises(ValueError, match="reserved"):
        frame_sentence("GPGGA,1*2")


def test_pynmea2_rejects_a_corrupted_sentence():
    good = nmea_sentences(estimate(), DATUM)[0].strip()
    pynmea2.parse(good, check=True)
    bad = good.replace("4117", "4118", 1)
    with pytest.raises(pynmea2.ChecksumError):
        pynmea2.parse(bad, check=True)


def test_lat_lon_formatting_carries_rounded_minutes():
    assert format_lat(-41.5) == ("4130.0000000", "S")
    assert format_lon(174.0) == ("17400.0000000", "E")
    assert format_lat(10.0 - 1e-12) == ("1000.0000000", "N")  # 59.99999999994' -> next degree
    assert format_lon(-0.5) == ("00030.0000000", "W")
    with pytest.raises(ValueError, match="-90 <= lat <= 90"):
        format_lat(91.0)


# -- content, parsed by pynmea2 -------------------------------------------------------


def test_every_sentence_parses_and_carries_the_estimate():
    est = estimate()
    msgs = parse_all(nmea_sentences(est, DATUM, replace(ALL, talker="GN")))
    assert list(msgs) == list(SENTENCE_TYPES)
    assert all(m.talker == "GN" for m in msgs.values())
    lat, lon, alt = oracle_lat_lon(est.p_ned_m, DATUM)
    for kind in ("GGA", "RMC"):
        assert msgs[kind].latitude == pytest.approx(lat, abs=1e-9)
        assert msgs[kind].longitude == pytest.approx(lon, abs=1e-9)
    gga, rmc, vtg, hdt, gst, zda = (msgs[k] for k in SENTENCE_TYPES)
    utc = datetime.fromtimestamp(T0_S, tz=UTC).replace(microsecond=120000)
    assert gga.timestamp == utc.timetz().replace(tzinfo=gga.timestamp.tzinfo)
    assert rmc.datestamp == utc.date() and zda.datetime.date() == utc.date()
    assert (gga.gps_qual, gga.num_sats, rmc.status, rmc.mode_indicator) == (1, "00", "A", "A")
    # altitude: datum height minus down (the geoid is flat over a dock)
    assert float(gga.altitude) == pytest.approx(DATUM.alt_m - 0.4321, abs=2e-3)
    assert alt == pytest.approx(float(gga.altitude), abs=2e-3)
    assert float(gga.horizontal_dil) == pytest.approx(math.sqrt(0.04 + 0.09), abs=0.005)
    speed_kn = math.hypot(0.5, 0.25) * 3600 / 1852
    course = math.degrees(math.atan2(-0.25, 0.5)) % 360
    assert rmc.spd_over_grnd == pytest.approx(speed_kn, abs=1e-3)
    assert rmc.true_course == pytest.approx(course, abs=0.01)
    assert float(vtg.spd_over_grnd_kts) == pytest.approx(speed_kn, abs=1e-3)
    assert float(vtg.spd_over_grnd_kmph) == pytest.approx(math.hypot(0.5, 0.25) * 3.6, abs=1e-3)
    assert float(vtg.true_track) == pytest.approx(course, abs=0.01)
    assert float(hdt.heading) == pytest.approx(math.degrees(-0.5) % 360, abs=0.01)
    # GST: 1-sigma per axis and the error ellipse of the NE covariance
    assert (float(gst.std_dev_latitude), float(gst.std_dev_longitude),
            float(gst.std_dev_altitude)) == pytest.approx((0.2, 0.3, 0.1), abs=1e-3)
    values, vectors = np.linalg.eigh(est.cov_ned_m2[:2, :2])
    assert float(gst.std_dev_major) == pytest.approx(math.sqrt(values[1]), abs=1e-3)
    assert float(gst.std_dev_minor) == pytest.approx(math.sqrt(values[0]), abs=1e-3)
    orient = math.degrees(math.atan2(vectors[1, 1], vectors[0, 1])) % 180
    assert float(gst.orientation) == pytest.approx(orient, abs=0.01)


def test_sentences_selection_and_order():
    msgs = nmea_sentences(estimate(), DATUM, NmeaSettings(sentences=("RMC", "GGA")))
    assert [m[3:6] for m in msgs] == ["RMC", "GGA"]
    with pytest.raises(ValueError, match="choose from"):
        NmeaSettings(sentences=("GGA", "GSV"))
    with pytest.raises(ValueError, match="talker"):
        NmeaSettings(talker="gps")


@pytest.mark.parametrize("kind", ["coasting", "prediction"])
def test_coasting_is_dead_reckoning(kind):
    """So is an ``ok`` estimate no fix was fused into (the filter's prediction)."""
    est = estimate(status="coasting") if kind == "coasting" else estimate(fused=False)
    msgs = parse_all(nmea_sentences(est, DATUM, ALL))
    assert msgs["GGA"].gps_qual == 6
    assert (msgs["RMC"].status, msgs["RMC"].mode_indicator) == ("A", "E")
    assert msgs["VTG"].faa_mode == "E"
    assert parse_all(nmea_sentences(estimate(), DATUM, ALL))["GGA"].gps_qual == 1


@pytest.mark.parametrize("status", ["init", "lost"])
def test_no_valid_position_when_not_tracking(status):
    est = estimate(status=status)
    assert nmea_sentences(est, DATUM, ALL) == []  # default policy: silent
    msgs = parse_all(nmea_sentences(est, DATUM, replace(ALL, lost_policy="invalid")))
    assert set(msgs) == {"GGA", "RMC", "VTG", "ZDA"}  # no heading or errors for nothing
    assert msgs["GGA"].gps_qual == 0 and msgs["GGA"].lat == "" and msgs["GGA"].lon == ""
    assert msgs["RMC"].status == "V" and msgs["RMC"].lat == ""
    assert msgs["RMC"].mode_indicator == "N" and msgs["VTG"].faa_mode == "N"


@pytest.mark.parametrize("override", [
    dict(p_ned_m=np.array([np.nan, 0.0, 0.0])),
    dict(v_ned_mps=np.array([0.0, np.inf, 0.0])),
    dict(yaw_rad=float("nan")),
    dict(cov_ned_m2=np.full((3, 3), np.nan)),
])
def test_non_finite_estimate_is_never_valid(override):
    est = estimate(**override)
    assert nmea_sentences(est, DATUM) == []
    msgs = parse_all(nmea_sentences(est, DATUM, NmeaSettings(lost_policy="invalid")))
    assert msgs["GGA"].gps_qual == 0 and msgs["RMC"].status == "V"


def test_utc_offset_maps_the_capture_clock():
    est = estimate(t_s=12.5)  # a recording that starts at 0 s
    assert parse_all(nmea_sentences(est, DATUM))["RMC"].datestamp.year == 1970
    msgs = parse_all(nmea_sentences(est, DATUM, NmeaSettings(utc_offset_s=T0_S)))
    assert msgs["RMC"].datestamp == datetime.fromtimestamp(T0_S, tz=UTC).date()
    assert msgs["GGA"].timestamp.second == 52 and msgs["GGA"].timestamp.microsecond == 500000
    assert nmea_sentences(estimate(t_s=-1.0), DATUM, NmeaSettings(lost_policy="invalid")) == []


def test_antimeridian_and_bad_datum():
    datum = Datum(10.0, 179.99999, 0.0)
    msgs = parse_all(nmea_sentences(estimate(p_ned_m=np.array([0.0, 50.0, 0.0])), datum))
    lat, lon, _ = oracle_lat_lon([0.0, 50.0, 0.0], datum)
    assert -180.0 < lon < -179.9995  # crossed the antimeridian
    assert msgs["GGA"].longitude == pytest.approx(lon, abs=1e-9)
    assert msgs["GGA"].lon_dir == "W"
    with pytest.raises(ValueError, match="-90 <= lat <= 90"):
        Datum(95.0, 0.0)
    with pytest.raises(ValueError, match="-180 <= lon <= 180"):
        Datum(0.0, 200.0)


def test_horizontal_error_ellipse_orientation():
    # major axis along north-east (45 deg)
    err = horizontal_error(np.array([[2.0, 1.0, 0.0], [1.0, 2.0, 0.0], [0.0, 0.0, 1.0]]))
    assert err.orientation_deg == pytest.approx(45.0)
    assert (err.semi_major_m, err.semi_minor_m) == pytest.approx((math.sqrt(3), 1.0))
    assert horizontal_error(np.diag([4.0, 1.0, 1.0])).orientation_deg == pytest.approx(0.0)
    assert horizontal_error(np.diag([1.0, 4.0, 1.0])).orientation_deg == pytest.approx(90.0)
    with pytest.raises(ValueError, match="3x3"):
        horizontal_error(np.eye(2))


@settings(max_examples=200, deadline=None)
@given(
    lat0=st.floats(-80, 80), lon0=st.floats(-180, 180),
    p=st.lists(st.floats(-500, 500), min_size=3, max_size=3),
    v=st.lists(st.floats(-20, 20), min_size=3, max_size=3),
    yaw=st.floats(-10, 10), sig=st.lists(st.floats(1e-4, 30), min_size=3, max_size=3),
    status=st.sampled_from(["ok", "coasting"]),
)
def test_any_estimate_parses_and_round_trips(lat0, lon0, p, v, yaw, sig, status):
    datum = Datum(lat0, lon0, 5.0)
    est = estimate(p_ned_m=np.array(p), v_ned_mps=np.array(v), yaw_rad=yaw,
                   cov_ned_m2=np.diag(np.square(sig)), status=status)
    msgs = parse_all(nmea_sentences(est, datum, ALL))
    lat, lon, _ = oracle_lat_lon(p, datum)
    lon = (lon + 180.0) % 360.0 - 180.0
    assert msgs["GGA"].latitude == pytest.approx(lat, abs=1e-8)
    dlon = (msgs["GGA"].longitude - lon + 180.0) % 360.0 - 180.0
    assert abs(dlon) < 1e-8
    assert 0.0 <= float(msgs["HDT"].heading) < 360.0
    assert 0.0 <= msgs["RMC"].true_course < 360.0


# -- the bridge -----------------------------------------------------------------------


def test_bridge_writes_one_sentence_per_write_and_rate_limits():
    transport = MemoryTransport()
    bridge = NmeaBridge(transport, DATUM, NmeaSettings(sentences=("GGA", "RMC")), rate_hz=5.0)
    results = [bridge.send_estimate(estimate(t_s=T0_S + 0.1 * k)) for k in range(10)]
    assert results == [True, False] * 5  # 10 Hz in, 5 Hz out; skipped ones never sent later
    assert len(transport.written) == 10
    assert all(w.endswith(b"\r\n") and w.count(b"$") == 1 for w in transport.written)
    assert (bridge.sent, bridge.suppressed, bridge.sentences_sent) == (5, 5, 10)
    bridge.send_estimate(estimate(t_s=T0_S + 5.0, status="lost"))
    assert bridge.suppressed == 6 and len(transport.written) == 10
    with pytest.raises(ValueError, match="rate_hz"):
        NmeaBridge(transport, DATUM, rate_hz=0.0)


def test_bridge_counts_invalid_sets():
    transport = MemoryTransport()
    bridge = NmeaBridge(transport, DATUM, NmeaSettings(lost_policy="invalid"))
    assert bridge.send_estimate(estimate(status="lost")) is False
    assert bridge.sent_invalid == 1 and len(transport.written) == 3  # GGA RMC VTG


# -- gpsd: an independent decoder that real setups use --------------------------------

GPSD_HINT = "install Debian's gpsd (./dev.sh test does it with apt-get when run as root)"


def _free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Gpsd:
    """A gpsd reading ``devices``, with its JSON watch stream on ``self.sock``."""

    def __init__(self, tmp_path, devices: list[str]):
        exe = shutil.which("gpsd") or next(
            (p for p in ("/usr/sbin/gpsd", "/sbin/gpsd") if os.access(p, os.X_OK)), None)
        if exe is None:
            pytest.fail(f"gpsd not found: {GPSD_HINT}")
        self.port = _free_port()
        # -N foreground, -n poll without clients, -b read-only (no probes written
        # to our pty), -S our own port, -F our own control socket
        self.proc = subprocess.Popen(
            [exe, "-N", "-n", "-b", "-S", str(self.port), "-F", str(tmp_path / "gpsd.sock"),
             *devices],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        self.sock = None
        deadline = time.monotonic() + 10.0
        while self.sock is None:
            try:
                self.sock = socket.create_connection(("127.0.0.1", self.port), timeout=0.5)
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    self.stop()
                    pytest.fail(f"gpsd did not start: {self.stderr_tail()}")
                time.sleep(0.05)
        self.sock.settimeout(0.1)
        self.sock.sendall(b'?WATCH={"enable":true,"json":true}\n')
        self._buf = b""
        self.reports: list[dict] = []
        # gpsd (re)opens and flushes its devices when a watcher arrives: send only after
        self.collect(lambda rs: any(r.get("class") == "WATCH" for r in rs))

    def stderr_tail(self) -> str:
        if self.proc.poll() is None:
            return "(still running)"
        return (self.proc.stderr.read() or "")[-800:]

    def collect(self, until, timeout_s: float = 10.0) -> list[dict]:
        """Read reports until ``until(reports)`` is true (fails after a generous timeout)."""
        deadline = time.monotonic() + timeout_s
        while not until(self.reports):
            if time.monotonic() > deadline:
                pytest.fail(f"gpsd did not report in time; got {self.reports[-6:]}")
            with contextlib.suppress(TimeoutError):
                data = self.sock.recv(65536)
                if not data:
                    pytest.fail(f"gpsd closed the connection: {self.stderr_tail()}")
                self._buf += data
            *lines, self._buf = self._buf.split(b"\n")
            self.reports.extend(json.loads(line) for line in lines if line.strip())
        return self.reports

    def stop(self) -> None:
        if self.sock is not None:
            self.sock.close()
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.fixture
def pty_and_udp_gpsd(tmp_path):
    """gpsd reading a pty (our side: the master fd) and a UDP port; always stopped."""
    master, slave = os.openpty()
    udp_port = _free_port(socket.SOCK_DGRAM)
    gpsd = None
    try:
        gpsd = Gpsd(tmp_path, [os.ttyname(slave), f"udp://127.0.0.1:{udp_port}"])
        yield gpsd, master, udp_port, os.ttyname(slave)
    finally:
        if gpsd is not None:
            gpsd.stop()
        os.close(master)
        os.close(slave)


def _iso(t_s: float) -> str:
    return datetime.fromtimestamp(round(t_s * 100) / 100, tz=UTC).strftime(
        "%Y-%m-%dT%H:%M:%S.%f")[:-4] + "0Z"


def test_gpsd_reads_our_nmea_from_a_pty_and_from_udp(pty_and_udp_gpsd):
    gpsd, master, udp_port, tty = pty_and_udp_gpsd
    pty_out = MemoryTransport()
    udp_out = open_transport(f"udp:127.0.0.1:{udp_port}")
    pty_bridge = NmeaBridge(pty_out, DATUM, ALL)
    udp_bridge = NmeaBridge(udp_out, DATUM, ALL)
    rng = np.random.default_rng(4)
    expected = {}
    try:
        for k in range(12):
            t = T0_S + 0.2 * k
            sig = rng.uniform(0.05, 0.8, size=3)
            est = estimate(t_s=t, p_ned_m=rng.uniform(-15, 15, 3), v_ned_mps=[*rng.uniform(-2, 2, 2), 0.0],
                           yaw_rad=rng.uniform(-np.pi, np.pi), cov_ned_m2=np.diag(sig**2))
            expected[_iso(t)] = est
            pty_bridge.send_estimate(est)
            for w in pty_out.written:
                os.write(master, w)
            pty_out.written.clear()
            udp_bridge.send_estimate(est)
            time.sleep(0.05)  # let gpsd see one cycle at a time (ordering, not timing, is tested)
        reports = gpsd.collect(lambda rs: all(
            sum(r.get("class") == "TPV" and "lat" in r and r["device"] == dev for r in rs) >= 8
            for dev in (tty, f"udp://127.0.0.1:{udp_port}")))
    finally:
        udp_out.close()
    assert udp_out.errors == 0, udp_out.last_error
    tpvs = [r for r in reports if r.get("class") == "TPV" and "lat" in r]
    atts = [r for r in reports if r.get("class") == "ATT"]
    gsts = [r for r in reports if r.get("class") == "GST"]
    checked = set()
    eph_per_hdop = []
    for tpv in tpvs:
        est = expected[tpv["time"]]
        lat, lon, _ = oracle_lat_lon(est.p_ned_m, DATUM)
        assert tpv["mode"] == 3 and tpv.get("status", 1) == 1
        assert abs(tpv["lat"] - lat) < 1e-7 and abs(tpv["lon"] - lon) < 1e-7
        assert tpv["speed"] == pytest.approx(math.hypot(*est.v_ned_mps[:2]), abs=2e-3)
        course = math.degrees(math.atan2(est.v_ned_mps[1], est.v_ned_mps[0])) % 360
        assert tpv["track"] == pytest.approx(course, abs=0.011)
        eph_per_hdop.append(tpv["eph"] / math.hypot(*np.sqrt(np.diag(est.cov_ned_m2)[:2])))
        checked.add((tpv["device"], tpv["time"]))
    assert len(checked) >= 16
    # gpsd's eph is HDOP times its own range-error model: proportional to ours
    assert max(eph_per_hdop) / min(eph_per_hdop) < 1.05
    assert len(atts) >= 16 and len(gsts) >= 16
    headings = {round(math.degrees(e.yaw_rad) % 360, 2) for e in expected.values()}
    assert all(any(abs(a["heading"] - h) < 0.006 for h in headings) for a in atts)
    for g in gsts:
        est = expected[g["time"]]
        sig = np.sqrt(np.diag(est.cov_ned_m2))
        assert (g["lat"], g["lon"], g["alt"]) == pytest.approx(tuple(sig), abs=1e-3)
        assert (g["major"], g["minor"]) == pytest.approx((sig[:2].max(), sig[:2].min()), abs=1e-3)
        assert g["orient"] == pytest.approx(0.0 if sig[0] > sig[1] else 90.0, abs=0.01)


def test_gpsd_sees_dead_reckoning_then_no_fix(pty_and_udp_gpsd):
    gpsd, master, _, tty = pty_and_udp_gpsd
    out = MemoryTransport()
    bridge = NmeaBridge(out, DATUM, NmeaSettings(lost_policy="invalid"))
    statuses = ["ok"] * 3 + ["coasting"] * 3 + ["lost"] * 3
    for k, status in enumerate(statuses):
        bridge.send_estimate(estimate(t_s=T0_S + 0.2 * k, status=status))
        for w in out.written:
            os.write(master, w)
        out.written.clear()
        time.sleep(0.05)
    last = _iso(T0_S + 0.2 * 8)
    reports = gpsd.collect(lambda rs: any(
        r.get("class") == "TPV" and r.get("time") == last for r in rs))
    tpvs = {r["time"]: r for r in reports if r.get("class") == "TPV" and "time" in r}
    coasting = [tpvs[_iso(T0_S + 0.2 * k)] for k in (4, 5)]
    lost = [tpvs[_iso(T0_S + 0.2 * k)] for k in (7, 8)]
    assert all(r["mode"] == 3 and r["status"] == 5 for r in coasting)  # 5: STATUS_DR
    assert all(r["mode"] == 1 and "lat" not in r for r in lost)


# -- wired into the pipeline and the CLI -------------------------------------------------


def test_pipeline_sends_nmea_for_exactly_its_tracked_estimates(tmp_path, sample_quay):
    """The real pipeline on the sample recording, MAVLink and NMEA side by side: one
    GGA per ok/coasting estimate at its position, none for init/lost."""
    from vispos.bridges.mavlink import MavlinkBridge
    from vispos.config import builtin_config_path, load_config
    from vispos.io.sources import RecordingSource
    from vispos.pipeline import Pipeline

    cfg = load_config(builtin_config_path("sample_quay"))
    datum = Datum(cfg.datum.lat_deg, cfg.datum.lon_deg, cfg.datum.alt_m)
    nmea_out, mav_out = MemoryTransport(), MemoryTransport()
    nmea = NmeaBridge(nmea_out, datum, ALL)
    mav = MavlinkBridge(mav_out, datum.lat_deg, datum.lon_deg, datum.alt_m)
    result = Pipeline(cfg, None, mavlink=mav, outputs=[nmea]).run(RecordingSource(sample_quay))
    tracked = [e for e in result.estimates if e.status in ("ok", "coasting")]
    ggas = [pynmea2.parse(w.decode().strip(), check=True) for w in nmea_out.written
            if w[3:6] == b"GGA"]
    assert len(ggas) == len(tracked) > 10
    assert len(nmea_out.written) == len(SENTENCE_TYPES) * len(tracked)
    for gga, est in zip(ggas, tracked, strict=True):
        lat, lon, _ = oracle_lat_lon(est.p_ned_m, datum)
        assert abs(gga.latitude - lat) < 1e-8 and abs(gga.longitude - lon) < 1e-8
        assert gga.gps_qual == (1 if est.status == "ok" else 6)
    assert result.sent_by_output["nmea"] == len(tracked)
    assert result.withheld_by_output.get("nmea", 0) == len(result.estimates) - len(tracked)
    ok = sum(e.status == "ok" for e in result.estimates)
    assert result.mavlink_sent == ok == result.sent_by_output["mavlink"]


def test_cli_run_sends_nmea_over_udp(tmp_path, sample_quay):
    import sys

    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(5.0)
    try:
        r = subprocess.run(
            [sys.executable, "-m", "vispos.cli", "run", "--recording", str(sample_quay),
             "--no-mavlink", "--nmea", f"udp:127.0.0.1:{receiver.getsockname()[1]}",
             "--quiet", "--out", str(tmp_path / "o")],
            capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        line = next(x for x in r.stdout.splitlines() if x.startswith("NMEA to udp:127.0.0.1"))
        sent = int(line.split(": ")[1].split()[0])
        assert sent > 10
        datagrams = []
        receiver.settimeout(0.5)
        with contextlib.suppress(TimeoutError):
            while True:
                datagrams.append(receiver.recv(200))
    finally:
        receiver.close()
    msgs = [pynmea2.parse(d.decode().strip(), check=True) for d in datagrams]
    assert sum(m.sentence_type == "GGA" for m in msgs) == sent
    assert "MAVLink to" not in r.stdout


@pytest.mark.parametrize("url", ["nmea-over-pigeon:1", "tcp-server:127.0.0.1:99999"])
def test_cli_bad_nmea_url_is_a_one_line_error(tmp_path, sample_quay, url):
    import sys

    r = subprocess.run([sys.executable, "-m", "vispos.cli", "run", "--recording",
                        str(sample_quay), "--nmea", url, "--quiet", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "outputs.nmea.url" in r.stderr and repr(url) in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
