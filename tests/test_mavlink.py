"""MAVLink bridge and transports, checked against an independent decoder.

The bytes pymavlink produces are decoded by npm's node-mavlink
(tests/decoders/decode_mavlink.mjs), so a mistake in how we drive pymavlink
(wrong field order, MAVLink 1, covariance layout) cannot agree with itself.
Expected values are computed here, independently of vispos.bridges.mavlink.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from vispos.bridges.mavlink import MavlinkBridge
from vispos.bridges.mavlink_fields import (
    pose_covariance_from_upper_triangle,
    pose_covariance_upper_triangle,
)
from vispos.bridges.transports import MemoryTransport, UdpTransport, open_transport
from vispos.records import NavEstimate

DECODER_DIR = Path(__file__).parent / "decoders"
DECODER = DECODER_DIR / "decode_mavlink.mjs"
SETUP_HINT = "run the test setup: npm ci --prefix tests/decoders"

# A southern/eastern datum so sign errors show; altitude with millimetres.
DATUM = dict(datum_lat_deg=-41.2923814, datum_lon_deg=174.7787463, datum_alt_m=12.345)
# the fixed session's texts come faster than the operator's rate limit (tested on its own)
UNLIMITED_TEXTS = dict(text_interval_s=1e-9)

# MAVLink enum values, from the MAVLink XML (not from pymavlink).
MAV_TYPE_ONBOARD_CONTROLLER = 18
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_BOOT, MAV_STATE_ACTIVE = 1, 4
MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY = 197
MAV_SEVERITY_CRITICAL, MAV_SEVERITY_WARNING, MAV_SEVERITY_NOTICE, MAV_SEVERITY_INFO = 2, 4, 5, 6
MAV_FRAME_BODY_FRD, MAV_FRAME_LOCAL_FRD = 12, 20
MAV_ESTIMATOR_TYPE_VISION = 2
MAV_AUTOPILOT_ARDUPILOTMEGA = 3


def distinctive_cov() -> np.ndarray:
    """Every element different and the matrix asymmetric, so any mix-up of
    order, triangle or transpose changes the decoded values."""
    i, j = np.meshgrid(np.arange(6), np.arange(6), indexing="ij")
    upper = 0.01 * (i + 1) + 0.001 * (j + 1)
    return np.where(i <= j, upper, -upper - 0.5)


def estimate(**overrides) -> NavEstimate:
    values = dict(
        t_s=1234.567891,
        p_ned_m=np.array([12.3456, -7.891, 0.4321]),
        v_ned_mps=np.array([0.5, -0.25, 0.0]),
        roll_rad=0.0123,
        pitch_rad=-0.0456,
        yaw_rad=2.3456,
        cov_ned_m2=np.eye(3) * 0.01,
        yaw_var_rad2=0.001,
        cov_pose=distinctive_cov(),
        status="ok",
        reset_counter=3,
    )
    values.update(overrides)
    return NavEstimate(**values)


# -- the independent decoder -------------------------------------------------


@pytest.fixture(scope="session")
def node_decoder():
    """Command prefix for the node decoder; FAILS (not skips) if it is missing."""
    node = shutil.which("node")
    if node is None:
        pytest.fail(f"node (Node.js >= 18) is not on PATH: install it, then {SETUP_HINT}")
    if not (DECODER_DIR / "node_modules" / "node-mavlink").is_dir():
        pytest.fail(f"node-mavlink is not installed in {DECODER_DIR}: {SETUP_HINT}")
    return [node, str(DECODER)]


def decode(node_decoder, data: bytes, tmp_path: Path,
           key: bytes | None = None) -> tuple[int, list[dict]]:
    """Decode with node-mavlink; with ``key``, it also checks every signature."""
    path = tmp_path / "packets.bin"
    path.write_bytes(data)
    extra = [key.hex()] if key is not None else []
    proc = subprocess.run([*node_decoder, str(path), *extra], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode in (0, 1), f"decoder failed ({proc.returncode}): {proc.stderr}"
    return proc.returncode, [json.loads(line) for line in proc.stdout.splitlines()]


def decode_ok(node_decoder, data: bytes, tmp_path: Path) -> list[dict]:
    rc, messages = decode(node_decoder, data, tmp_path)
    errors = [m for m in messages if "error" in m]
    assert rc == 0 and not errors, errors
    return messages


def f32(x) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)


# -- what the autopilot would receive ----------------------------------------


def drive(bridge: MavlinkBridge) -> list[NavEstimate]:
    """A fixed session: heartbeat+origin, estimates with reset counters 3, 257
    and 256 (-> 0, whose zero byte MAVLink 2 trims from the payload)."""
    sent = [
        estimate(),
        estimate(t_s=1235.0, reset_counter=257, p_ned_m=np.array([-1e3, 2e3, -3.5])),
        estimate(t_s=1235.0000006, reset_counter=256, yaw_rad=-3.14159),
    ]
    bridge.tick(1234.5)
    assert bridge.send_estimate(sent[0])
    bridge.tick(1234.9)  # nothing due
    assert bridge.send_estimate(sent[1])
    bridge.tick(1235.5)
    assert bridge.send_estimate(sent[2])
    return sent


def check_session(messages: list[dict], sent: list[NavEstimate]) -> None:
    names = [m["name"] for m in messages]
    per_estimate = ["STATUSTEXT", "VISION_POSITION_ESTIMATE", "VISION_SPEED_ESTIMATE"]
    assert names == [
        "HEARTBEAT",
        "SET_GPS_GLOBAL_ORIGIN",
        *per_estimate,
        *per_estimate,
        "HEARTBEAT",
        "SET_GPS_GLOBAL_ORIGIN",
        *per_estimate,
    ]
    texts = [(m["fields"]["severity"], m["fields"]["text"]) for m in messages
             if m["name"] == "STATUSTEXT"]
    assert texts == [
        (MAV_SEVERITY_INFO, "vispos: tracking, sending vision position"),
        (MAV_SEVERITY_NOTICE, "vispos: re-initialised, reset_counter 257"),
        (MAV_SEVERITY_NOTICE, "vispos: re-initialised, reset_counter 256"),
    ]
    speeds = [m["fields"] for m in messages if m["name"] == "VISION_SPEED_ESTIMATE"]
    for got, est in zip(speeds, sent, strict=True):
        assert got["usec"] == round(est.t_s * 1e6)
        np.testing.assert_array_equal(f32([got["x"], got["y"], got["z"]]), f32(est.v_ned_mps))
        # no velocity covariance in the estimate: "unknown" is NaN first (JSON null)
        assert got["covariance"][0] is None and got["covariance"][1:] == [0.0] * 8
        assert got["reset_counter"] == est.reset_counter % 256
    for seq, m in enumerate(messages):
        assert m["protocol"] == "v2"
        assert m["header"]["seq"] == seq
        assert m["header"]["sysid"] == 1
        assert m["header"]["compid"] == MAV_COMP_ID_VISUAL_INERTIAL_ODOMETRY
        assert m["header"]["incompat_flags"] == 0  # unsigned

    heartbeats = [m["fields"] for m in messages if m["name"] == "HEARTBEAT"]
    for hb, status in zip(heartbeats, (MAV_STATE_BOOT, MAV_STATE_ACTIVE), strict=True):
        assert hb == dict(
            custom_mode=0,
            type=MAV_TYPE_ONBOARD_CONTROLLER,
            autopilot=MAV_AUTOPILOT_INVALID,
            base_mode=0,
            system_status=status,
            mavlink_version=3,
        )

    origins = [m["fields"] for m in messages if m["name"] == "SET_GPS_GLOBAL_ORIGIN"]
    for origin, t_s in zip(origins, (1234.5, 1235.5), strict=True):
        assert origin == dict(
            latitude=-412923814,
            longitude=1747787463,
            altitude=12345,
            target_system=1,
            time_usec=round(t_s * 1e6),
        )

    vpes = [m["fields"] for m in messages if m["name"] == "VISION_POSITION_ESTIMATE"]
    rows, cols = np.triu_indices(6)
    for got, est in zip(vpes, sent, strict=True):
        assert got["usec"] == round(est.t_s * 1e6)
        assert got["reset_counter"] == est.reset_counter % 256
        # Decoded floats are exact float32 values, and float32 rounding is
        # deterministic, so equality after rounding is the float32 tolerance.
        np.testing.assert_array_equal(f32([got["x"], got["y"], got["z"]]), f32(est.p_ned_m))
        np.testing.assert_array_equal(
            f32([got["roll"], got["pitch"], got["yaw"]]),
            f32([est.roll_rad, est.pitch_rad, est.yaw_rad]),
        )
        assert len(got["covariance"]) == 21
        np.testing.assert_array_equal(f32(got["covariance"]), f32(est.cov_pose[rows, cols]))
    assert vpes[2]["usec"] == 1235000001  # rounded, not truncated
    assert vpes[2]["reset_counter"] == 0


def test_session_decodes_independently(node_decoder, tmp_path):
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, **UNLIMITED_TEXTS)
    sent = drive(bridge)
    check_session(decode_ok(node_decoder, transport.data, tmp_path), sent)
    assert (bridge.sent, bridge.heartbeats_sent, bridge.origins_sent) == (3, 2, 2)
    assert bridge.status_texts_sent == 3
    assert transport.errors == 0


def test_session_over_real_udp(node_decoder, tmp_path):
    receiver = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    receiver.bind(("127.0.0.1", 0))
    receiver.settimeout(2.0)
    port = receiver.getsockname()[1]
    transport = open_transport(f"udp:127.0.0.1:{port}")
    try:
        sent = drive(MavlinkBridge(transport, **DATUM, **UNLIMITED_TEXTS))
        datagrams = [receiver.recv(65535) for _ in range(13)]
    finally:
        transport.close()
        receiver.close()
    assert transport.errors == 0, transport.last_error
    check_session(decode_ok(node_decoder, b"".join(datagrams), tmp_path), sent)

    # Same inputs through memory: identical bytes, one packet per datagram.
    memory = MemoryTransport()
    drive(MavlinkBridge(memory, **DATUM, **UNLIMITED_TEXTS))
    assert datagrams == memory.written


def test_decoder_reports_bad_crc(node_decoder, tmp_path):
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM)
    bridge.send_estimate(estimate())
    bridge.send_estimate(estimate(t_s=1234.6, reset_counter=4))
    first, second = [p for p in transport.written if msgid(p) == VISION_POSITION_ESTIMATE_MSGID]
    corrupted = bytearray(second)
    corrupted[20] ^= 0x01  # one bit of the payload
    rc, messages = decode(node_decoder, first + bytes(corrupted), tmp_path)
    assert rc == 1
    assert any(m.get("error") == "bad_crc" for m in messages)
    # The packet before it still decodes. (What follows a bad packet may be
    # lost while the splitter resyncs on STX bytes inside it; that is reported
    # as errors too, never silently.)
    good = [m for m in messages if "name" in m]
    assert [m["fields"]["reset_counter"] for m in good] == [3]


def test_decoder_reports_truncated_packet(node_decoder, tmp_path):
    transport = MemoryTransport()
    MavlinkBridge(transport, **DATUM).send_estimate(estimate())
    rc, messages = decode(node_decoder, transport.data[:-5], tmp_path)
    assert rc == 1
    assert any(m.get("error") == "truncated" for m in messages)


# -- what must not be sent ---------------------------------------------------


@pytest.mark.parametrize("status", ["init", "coasting", "lost"])
def test_unhealthy_status_sends_nothing(status):
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM)
    assert bridge.send_estimate(estimate(status=status)) is False
    assert [msgid(p) for p in transport.written] == [STATUSTEXT_MSGID]  # the status, no pose
    assert (bridge.sent, bridge.suppressed) == (0, 1)
    assert bridge.last_suppressed_reason == f"status {status}"


def _with_nan_cov():
    cov = distinctive_cov()
    cov[2, 5] = np.nan
    return cov


@pytest.mark.parametrize(
    "override",
    [
        dict(p_ned_m=np.array([1.0, np.nan, 0.0])),
        dict(yaw_rad=float("inf")),
        dict(roll_rad=float("nan")),
        dict(cov_pose=_with_nan_cov()),
        dict(p_ned_m=np.array([1e39, 0.0, 0.0])),  # finite in float64, inf in float32
        dict(t_s=float("nan")),
        dict(t_s=-0.5),
    ],
    ids=["nan_p", "inf_yaw", "nan_roll", "nan_cov", "float32_overflow", "nan_t", "negative_t"],
)
def test_non_finite_sends_nothing(override):
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM)
    assert bridge.send_estimate(estimate(**override)) is False
    assert STATUSTEXT_MSGID in [msgid(p) for p in transport.written]
    assert VISION_POSITION_ESTIMATE_MSGID not in [msgid(p) for p in transport.written]
    assert bridge.suppressed == 1 and bridge.sent == 0
    assert bridge.send_estimate(estimate()) is True  # and the next good one goes out
    assert [msgid(p) for p in transport.written].count(VISION_POSITION_ESTIMATE_MSGID) == 1


# -- timing -------------------------------------------------------------------

HEARTBEAT_MSGID = 0
SET_GPS_GLOBAL_ORIGIN_MSGID = 48
VISION_POSITION_ESTIMATE_MSGID = 102
STATUSTEXT_MSGID = 253


def msgid(packet: bytes) -> int:
    assert packet[0] == 0xFD, "not a MAVLink 2 packet"
    return int.from_bytes(packet[7:10], "little")


def test_heartbeat_once_per_second_with_jittery_ticks():
    rng = np.random.default_rng(7)
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM)
    ticks = np.cumsum(rng.uniform(0.01, 0.12, size=2000))
    ticks = ticks[ticks < 20.0]
    sent_at = {HEARTBEAT_MSGID: [], SET_GPS_GLOBAL_ORIGIN_MSGID: []}
    for now_s in ticks:
        before = len(transport.written)
        bridge.tick(float(now_s))
        for packet in transport.written[before:]:
            sent_at[msgid(packet)].append(float(now_s))
    start = ticks[0]
    heartbeat_seconds = np.floor(np.asarray(sent_at[HEARTBEAT_MSGID]) - start)
    # Exactly one per second of now_s: no drift, no doubles, no gaps.
    assert heartbeat_seconds.tolist() == list(range(len(heartbeat_seconds)))
    assert len(heartbeat_seconds) == int(np.floor(ticks[-1] - start)) + 1
    # The origin: once per second, as long as no autopilot confirms it.
    origin_seconds = np.floor(np.asarray(sent_at[SET_GPS_GLOBAL_ORIGIN_MSGID]) - start)
    assert origin_seconds.tolist() == heartbeat_seconds.tolist()


def test_origin_send_count_limits_unconfirmed_resends():
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, origin_send_count=3)
    for k in range(10):
        bridge.tick(float(k))
    assert bridge.origins_sent == 3


def test_heartbeat_resumes_after_clock_goes_back():
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, origin_send_count=0)
    for now_s in (100.0, 100.5, 101.0, 5.0, 5.5, 6.0):
        bridge.tick(now_s)
    assert bridge.heartbeats_sent == 4  # 100, 101, 5, 6
    assert all(msgid(p) == HEARTBEAT_MSGID for p in transport.written)


def test_confirmed_origin_is_not_resent():
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM)
    bridge.tick(0.0)
    bridge.confirm_origin()
    bridge.tick(1.0)
    bridge.tick(2.0)
    assert bridge.origins_sent == 1
    assert [msgid(p) for p in transport.written].count(SET_GPS_GLOBAL_ORIGIN_MSGID) == 1


# -- covariance layout --------------------------------------------------------


def test_upper_triangle_order():
    values = pose_covariance_upper_triangle(distinctive_cov())
    assert len(values) == 21
    rows, cols = np.triu_indices(6)
    np.testing.assert_array_equal(values, distinctive_cov()[rows, cols])
    # ArduPilot reads var(north), var(east), var(down) at 0, 6, 11; yaw at 20.
    diag = np.diag(distinctive_cov())
    np.testing.assert_array_equal(np.asarray(values)[[0, 6, 11, 15, 18, 20]], diag)


@given(arrays(np.float64, (6, 6), elements=st.floats(-1e6, 1e6)))
def test_upper_triangle_round_trip(a):
    cov = a + a.T
    back = pose_covariance_from_upper_triangle(pose_covariance_upper_triangle(cov))
    np.testing.assert_array_equal(back, cov)


def test_covariance_shape_errors():
    with pytest.raises(ValueError, match="6x6"):
        pose_covariance_upper_triangle(np.eye(3))
    with pytest.raises(ValueError, match="21"):
        pose_covariance_from_upper_triangle([0.0] * 20)


def test_bad_datum_names_the_range():
    with pytest.raises(ValueError, match="-90 <= lat <= 90"):
        MavlinkBridge(MemoryTransport(), 91.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="-180 <= lon <= 180"):
        MavlinkBridge(MemoryTransport(), 0.0, 181.0, 0.0)


# -- transports ---------------------------------------------------------------


@pytest.mark.parametrize(
    "url",
    [
        "",
        "udp",
        "udp:127.0.0.1",
        "udp:127.0.0.1:",
        "udp::14550",
        "udp:127.0.0.1:abc",
        "udp:127.0.0.1:0",
        "udp:127.0.0.1:70000",
        "udp:::1:14550",
        "/dev/ttyUSB0",
    ],
)
def test_bad_url_raises_value_error_naming_it(url):
    with pytest.raises(ValueError) as info:
        open_transport(url)
    assert repr(url) in str(info.value)
    assert "udp:HOST:PORT" in str(info.value)


def _closed_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def test_send_to_closed_port_does_not_raise():
    transport = open_transport(f"udp:127.0.0.1:{_closed_port()}")
    bridge = MavlinkBridge(transport, **DATUM)
    for k in range(20):
        bridge.tick(float(k))
        bridge.send_estimate(estimate(t_s=float(k)))
        time.sleep(0.001)  # let ICMP port-unreachable come back
        assert transport.read() == b""
    transport.close()
    assert bridge.sent == 20
    # Linux reports the refusals on a connected socket; they are counted, not raised.
    if transport.errors:
        assert "Connection refused" in transport.last_error


def test_send_to_default_autopilot_port_is_silent():
    transport = open_transport("udp:127.0.0.1:14550")
    bridge = MavlinkBridge(transport, **DATUM)
    bridge.tick(0.0)
    bridge.send_estimate(estimate())
    bridge.tick(1.0)
    transport.close()


def test_unreachable_destination_is_counted():
    # A socket bound on loopback cannot send off the machine (EINVAL on Linux).
    transport = UdpTransport("192.0.2.1", 9, bind_host="127.0.0.1")
    transport.write(b"x")
    transport.write(b"y")
    transport.close()
    transport.write(b"z")  # after close: counted too
    assert transport.errors == 3
    assert "192.0.2.1:9" in transport.last_error


def test_udp_read_is_non_blocking_and_returns_replies():
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    transport = UdpTransport("127.0.0.1", peer.getsockname()[1])
    try:
        t0 = time.monotonic()
        assert transport.read() == b""
        assert time.monotonic() - t0 < 0.1
        transport.write(b"hello")
        _, address = peer.recvfrom(100)
        assert address == transport.local_address
        peer.sendto(b"reply", address)
        deadline = time.monotonic() + 2.0
        got = b""
        while not got and time.monotonic() < deadline:
            got = transport.read()
            time.sleep(0.001)
        assert got == b"reply"
    finally:
        transport.close()
        peer.close()


def test_memory_transport_read_and_feed():
    transport = MemoryTransport()
    assert transport.read() == b""
    transport.feed(b"abcdef")
    assert transport.read(4) == b"abcd"
    assert transport.read() == b"ef"
    transport.write(b"1")
    transport.write(b"23")
    assert transport.written == [b"1", b"23"] and transport.data == b"123"


# -- the whole pipeline's output --------------------------------------------------


def test_pipeline_sends_exactly_its_ok_estimates(node_decoder, tmp_path, sample_quay):
    """Run the real pipeline on the sample recording; the decoded VISION_POSITION_ESTIMATEs
    are the filter's `ok` outputs of filtered.jsonl: time, position, attitude, covariance."""
    from vispos.config import builtin_config_path, load_config
    from vispos.io.logs import read_jsonl
    from vispos.io.sources import RecordingSource
    from vispos.pipeline import Pipeline

    cfg = load_config(builtin_config_path("sample_quay"))
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, cfg.datum.lat_deg, cfg.datum.lon_deg, cfg.datum.alt_m)
    Pipeline(cfg, tmp_path, mavlink=bridge).run(RecordingSource(sample_quay))
    ok = [d for d in read_jsonl(tmp_path / "filtered.jsonl")
          if "gate" not in d and d["status"] == "ok"]
    msgs = decode_ok(node_decoder, transport.data, tmp_path)
    vpes = [m["fields"] for m in msgs if m["name"] == "VISION_POSITION_ESTIMATE"]
    assert len(vpes) == len(ok) > 10
    iu = np.triu_indices(6)
    for v, d in zip(vpes, ok, strict=True):
        assert int(v["usec"]) == round(d["t_s"] * 1e6)
        np.testing.assert_allclose([v["x"], v["y"], v["z"]], f32(d["p_ned_m"]), rtol=1e-6)
        np.testing.assert_allclose([v["roll"], v["pitch"], v["yaw"]],
                                   f32([d["roll_rad"], d["pitch_rad"], d["yaw_rad"]]), rtol=1e-6)
        np.testing.assert_allclose(v["covariance"], f32(np.asarray(d["cov_pose"])[iu]), rtol=1e-6)
        assert v["reset_counter"] == d["reset_counter"]
    assert sum(m["name"] == "HEARTBEAT" for m in msgs) >= 10  # 1 Hz over the 12 s recording


# -- profiles, status texts and the autopilot's side of the link -------------------------


def test_px4_profile_sends_odometry_decoded_independently(node_decoder, tmp_path):
    from scipy.spatial.transform import Rotation

    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, profile="px4")
    est = estimate(roll_rad=0.1, pitch_rad=-0.2, yaw_rad=2.5,
                   v_ned_mps=np.array([0.7, -0.3, 0.05]))
    assert bridge.send_estimate(est)
    msgs = decode_ok(node_decoder, transport.data, tmp_path)
    assert [m["name"] for m in msgs] == ["STATUSTEXT", "ODOMETRY"]
    odo = msgs[1]["fields"]
    assert odo["time_usec"] == round(est.t_s * 1e6)
    assert (odo["frame_id"], odo["child_frame_id"]) == (MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD)
    assert odo["estimator_type"] == MAV_ESTIMATOR_TYPE_VISION
    assert odo["reset_counter"] == 3
    np.testing.assert_array_equal(f32([odo["x"], odo["y"], odo["z"]]), f32(est.p_ned_m))
    # scipy's intrinsic Z-Y-X: body -> NED; scalar-last, so reorder to w-x-y-z
    rot = Rotation.from_euler("ZYX", [2.5, -0.2, 0.1])
    x, y, z, w = rot.as_quat()
    q = np.asarray(odo["q"])
    q = q if q[0] >= 0 else -q
    expected_q = np.array([w, x, y, z]) * (1 if w >= 0 else -1)
    np.testing.assert_allclose(q, expected_q, atol=1e-7)
    v_body = rot.inv().apply(est.v_ned_mps)
    np.testing.assert_allclose([odo["vx"], odo["vy"], odo["vz"]], v_body, atol=1e-6)
    assert [odo["rollspeed"], odo["pitchspeed"], odo["yawspeed"]] == [None] * 3  # NaN: unknown
    rows, cols = np.triu_indices(6)
    np.testing.assert_array_equal(f32(odo["pose_covariance"]), f32(est.cov_pose[rows, cols]))
    assert odo["velocity_covariance"][0] is None


def test_unknown_profile_is_rejected():
    with pytest.raises(ValueError, match="ardupilot"):
        MavlinkBridge(MemoryTransport(), **DATUM, profile="inav")


def _texts(node_decoder, data: bytes, tmp_path) -> list[tuple[int, str]]:
    return [(m["fields"]["severity"], m["fields"]["text"])
            for m in decode_ok(node_decoder, data, tmp_path) if m["name"] == "STATUSTEXT"]


STATUS_SEQUENCE = [("init", 0), ("init", 0), ("ok", 0), ("ok", 0), ("coasting", 0), ("lost", 0),
                   ("init", 1), ("ok", 1)]


def test_status_changes_are_announced(node_decoder, tmp_path):
    """One second apart and a rate limit under a second: every change is told."""
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, text_interval_s=0.5)
    for k, (status, reset) in enumerate(STATUS_SEQUENCE):
        bridge.send_estimate(estimate(t_s=100.0 + k, status=status, reset_counter=reset))
    texts = _texts(node_decoder, transport.data, tmp_path)
    assert texts == [
        (MAV_SEVERITY_NOTICE, "vispos: initialising, output withheld"),
        (MAV_SEVERITY_INFO, "vispos: tracking, sending vision position"),
        (MAV_SEVERITY_WARNING, "vispos: coasting, no marker fix, withheld"),
        (MAV_SEVERITY_CRITICAL, "vispos: lost, output stopped"),
        (MAV_SEVERITY_NOTICE, "vispos: re-initialised, reset_counter 1"),
        (MAV_SEVERITY_INFO, "vispos: tracking, sending vision position"),
    ]
    assert all(len(t) <= 50 for _, t in texts)


def test_status_texts_are_rate_limited_per_kind_and_the_last_state_told(node_decoder, tmp_path):
    """The same changes with the default 5 s per kind: the status kind says init (100 s),
    then lost (105 s, the interval over; ok and coasting between were held back and
    replaced), the reset kind its own text at once (106 s); ok (107 s) waits until 110 s
    and goes out at the first tick then; a flapping filter costs no more texts."""
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM)
    for k, (status, reset) in enumerate(STATUS_SEQUENCE):
        bridge.send_estimate(estimate(t_s=100.0 + k, status=status, reset_counter=reset))
    before_tick = _texts(node_decoder, transport.data, tmp_path)
    assert before_tick == [
        (MAV_SEVERITY_NOTICE, "vispos: initialising, output withheld"),
        (MAV_SEVERITY_CRITICAL, "vispos: lost, output stopped"),
        (MAV_SEVERITY_NOTICE, "vispos: re-initialised, reset_counter 1"),
    ]
    bridge.tick(109.9)
    assert len(_texts(node_decoder, transport.data, tmp_path)) == 3  # still inside 5 s
    bridge.tick(110.0)
    assert _texts(node_decoder, transport.data, tmp_path)[3:] == [
        (MAV_SEVERITY_INFO, "vispos: tracking, sending vision position")]
    for k in range(40):  # ok / coasting every 0.1 s for 4 s: nothing new before 115 s
        bridge.send_estimate(estimate(t_s=110.1 + 0.1 * k, status=("coasting", "ok")[k % 2],
                                      reset_counter=1))
    assert len(_texts(node_decoder, transport.data, tmp_path)) == 4
    bridge.tick(116.0)  # ended ok, as last told: nothing to say
    assert len(_texts(node_decoder, transport.data, tmp_path)) == 4


def test_a_state_told_by_the_daemon_is_a_statustext_of_its_own_kind(node_decoder, tmp_path):
    """MavlinkBridge.tell (the daemon's vision overload): WARNING when it starts, NOTICE when
    it ends, rate-limited in its own kind (5 s: the end told 1 s after the start waits for
    the tick at 105 s) and not held back by the status kind's text of the same moment;
    decoded by the independent decoder."""
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM)
    bridge.send_estimate(estimate(t_s=100.0, status="init"))
    bridge.tell("vision", True, "vispos: vision overloaded, lower fps", 100.0)
    bridge.tell("vision", False, "vispos: vision keeps up again", 101.0)  # inside 5 s: held
    assert _texts(node_decoder, transport.data, tmp_path) == [
        (MAV_SEVERITY_NOTICE, "vispos: initialising, output withheld"),
        (MAV_SEVERITY_WARNING, "vispos: vision overloaded, lower fps"),
    ]
    bridge.tick(104.9)
    assert len(_texts(node_decoder, transport.data, tmp_path)) == 2
    bridge.tick(105.0)
    assert _texts(node_decoder, transport.data, tmp_path)[2:] == [
        (MAV_SEVERITY_NOTICE, "vispos: vision keeps up again")]
    bridge.tell("vision", False, "vispos: vision keeps up again", 111.0)  # the same state
    bridge.tick(112.0)
    assert len(_texts(node_decoder, transport.data, tmp_path)) == 3


def _autopilot():
    """pymavlink as the autopilot (system 1, component 1)."""
    from pymavlink.dialects.v20 import common as mav2

    return mav2, mav2.MAVLink(None, srcSystem=1, srcComponent=1)


def test_fake_autopilot_over_udp_confirms_origin_and_feeds_attitude(caplog):
    """The autopilot end is a UDP socket driven by pymavlink: it decodes what we
    send, answers with HEARTBEAT, ATTITUDE, garbage and GPS_GLOBAL_ORIGIN; the
    origin stops, the attitude arrives, garbage is counted; nothing goes out while lost."""
    import logging

    mav2, ap = _autopilot()
    ap_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap_sock.bind(("127.0.0.1", 0))
    ap_sock.settimeout(0.01)
    transport = open_transport(f"udp:127.0.0.1:{ap_sock.getsockname()[1]}")
    bridge = MavlinkBridge(transport, **DATUM)
    rx = mav2.MAVLink(None)
    received: list = []
    peer = None

    def pump():
        nonlocal peer
        while True:
            try:
                data, peer = ap_sock.recvfrom(65535)
            except TimeoutError:
                return
            received.extend(rx.parse_buffer(data) or [])

    def names():
        return [m.get_type() for m in received]

    caplog.set_level(logging.WARNING, logger="vispos.bridges.mavlink")
    try:
        t = 0.0
        for _ in range(40):  # 4 s of 10 Hz frames, no answer yet
            bridge.tick(t)
            bridge.send_estimate(estimate(t_s=1000.0 + t))
            t += 0.1
        deadline = time.monotonic() + 5.0
        while names().count("VISION_POSITION_ESTIMATE") < 40 and time.monotonic() < deadline:
            pump()
        assert names().count("SET_GPS_GLOBAL_ORIGIN") == 4  # resent each second
        assert names().count("HEARTBEAT") == 4
        origin = next(m for m in received if m.get_type() == "SET_GPS_GLOBAL_ORIGIN")
        answers = [
            ap.heartbeat_encode(mav2.MAV_TYPE_SURFACE_BOAT, mav2.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                0, 0, mav2.MAV_STATE_ACTIVE).pack(ap),
            ap.attitude_encode(123456, 0.01, -0.02, 1.5, 0.001, 0.002, 0.03).pack(ap),
            bytes(np.random.default_rng(5).integers(0, 256, 300, dtype=np.uint8)),
            ap.gps_global_origin_encode(origin.latitude, origin.longitude, origin.altitude,
                                        origin.time_usec).pack(ap),
        ]
        for a in answers:
            ap_sock.sendto(a, peer)
        deadline = time.monotonic() + 5.0
        while not bridge.origin_confirmed and time.monotonic() < deadline:
            bridge.tick(t)
            time.sleep(0.001)
        assert bridge.origin_confirmed
        assert bridge.autopilot_type == MAV_AUTOPILOT_ARDUPILOTMEGA
        assert bridge.autopilot_heartbeat_s == pytest.approx(t)
        att = bridge.attitude
        assert (att.time_boot_ms, att.yaw_rad) == (123456, pytest.approx(1.5))
        assert bridge.attitude_age_s(t + 0.25) == pytest.approx(0.25)
        assert bridge.bad_packets >= 1
        assert sum("undecodable" in r.getMessage() for r in caplog.records) == 1
        assert not [r for r in caplog.records if "differs from our datum" in r.getMessage()]
        origins = bridge.origins_sent
        received.clear()
        for _ in range(30):  # 3 s more, then lost: no origin, no pose
            t += 0.1
            bridge.tick(t)
            bridge.send_estimate(estimate(t_s=1000.0 + t, status="lost"))
        deadline = time.monotonic() + 2.0
        while names().count("HEARTBEAT") < 3 and time.monotonic() < deadline:
            pump()
        assert bridge.origins_sent == origins
        assert set(names()) == {"HEARTBEAT", "STATUSTEXT"}
        assert names().count("STATUSTEXT") == 1
    finally:
        transport.close()
        ap_sock.close()


def test_garbage_and_other_systems_on_the_input_are_ignored():
    mav2, ap = _autopilot()
    other = mav2.MAVLink(None, srcSystem=7, srcComponent=1)
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM)
    origin = ap.gps_global_origin_encode(1, 2, 3).pack(ap)
    transport.feed(other.gps_global_origin_encode(1, 2, 3).pack(other))  # not our autopilot
    transport.feed(b"\xfd\x09garbage" * 20)
    transport.feed(origin[:10])  # split across reads
    transport.feed(origin[10:])
    bridge.tick(0.0)
    assert bridge.bad_packets >= 1
    assert bridge.origin_confirmed and bridge.autopilot_origin == (1, 2, 3)


@pytest.mark.parametrize("profile", ["ardupilot", "px4"])
def test_a_prediction_is_never_sent_as_a_measurement(node_decoder, tmp_path, profile):
    """An ``ok`` estimate no fix was fused into (``fused`` False, the filter's prediction) is
    withheld with its reason; the fused ones before and after it go out."""
    transport = MemoryTransport()
    bridge = MavlinkBridge(transport, **DATUM, profile=profile, rate_hz=100.0)
    assert bridge.send_estimate(estimate(t_s=1234.0))
    assert not bridge.send_estimate(estimate(t_s=1234.2, fused=False))
    assert bridge.last_suppressed_reason == "prediction, no fix fused"
    assert bridge.send_estimate(estimate(t_s=1234.4))
    name = "VISION_POSITION_ESTIMATE" if profile == "ardupilot" else "ODOMETRY"
    field = "usec" if profile == "ardupilot" else "time_usec"
    got = [m["fields"][field] for m in decode_ok(node_decoder, b"".join(transport.written), tmp_path)
           if m.get("name") == name]
    assert got == [1234000000, 1234400000]
    assert bridge.suppressed_by_reason == {"prediction, no fix fused": 1}
