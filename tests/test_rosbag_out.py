"""``--ros2-bag DIR`` (vispos/io/rosbag_out.py) and the REP-103 conversion (vispos/io/rep103.py).

The bag is read back with rosbags' reader and, independently of rosbags, with the MCAP
reference reader and its ROS 2 CDR decoder (tests/mcapread.py, from the message
definitions in the file); the expected poses are worked out here by index swaps and sign
flips, not with the module under test."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mcapread import read_mcap
from scipy.spatial.transform import Rotation

from vispos.cli import main
from vispos.geometry import ned_from_body_rpy
from vispos.io.rep103 import (
    R_enu_from_flu,
    cov_enu_from_ned,
    cov_pose_ros_from_ned,
    enu_from_ned,
    quat_xyzw_from_R,
)

S45 = math.sqrt(0.5)


# --- the hand-worked case of docs/foxglove.md ------------------------------------------------

def test_hand_worked_position_and_heading():
    """The vessel 1 m north, 2 m east, 0.5 m above the datum (down -0.5) is at ENU x 2, y 1,
    z 0.5. Bow east (our yaw +90 deg) is ROS yaw 0 (x east): the identity quaternion; bow
    north (our yaw 0) is ROS yaw +90 deg: (0, 0, sin 45, cos 45)."""
    assert enu_from_ned([1.0, 2.0, -0.5]).tolist() == [2.0, 1.0, 0.5]
    q_east = quat_xyzw_from_R(R_enu_from_flu(ned_from_body_rpy(0.0, 0.0, math.pi / 2)))
    assert q_east == pytest.approx([0.0, 0.0, 0.0, 1.0], abs=1e-15)
    q_north = quat_xyzw_from_R(R_enu_from_flu(ned_from_body_rpy(0.0, 0.0, 0.0)))
    assert q_north == pytest.approx([0.0, 0.0, S45, S45], abs=1e-15)


def test_hand_worked_roll_and_pitch():
    """Starboard down (our roll +10 deg) lifts the left side: ROS roll +10 deg about the
    forward axis; bow up (our pitch +5 deg) is ROS pitch -5 deg (y left: nose up is a
    negative turn about it). Bow north, so ROS yaw is +90 deg."""
    R = R_enu_from_flu(ned_from_body_rpy(math.radians(10), math.radians(5), 0.0))
    yaw, pitch, roll = Rotation.from_matrix(R).as_euler("ZYX", degrees=True)
    assert (roll, pitch, yaw) == pytest.approx((10.0, -5.0, 90.0), abs=1e-12)
    # and physically: the body's left axis (FLU y) points up-ish (positive ENU z) after the roll
    assert (R @ [0.0, 1.0, 0.0])[2] == pytest.approx(math.sin(math.radians(10)) * math.cos(math.radians(5)), abs=1e-12)


def test_hand_worked_covariance():
    """(north, east, down, roll, pitch, yaw) -> (x east, y north, z up, rot x, rot y, rot z):
    the variances swap north and east; a term with one flipped axis (up, pitch, yaw) changes
    sign, one with two keeps it."""
    C = np.zeros((6, 6))
    C[0, 0], C[1, 1], C[2, 2] = 4.0, 9.0, 16.0
    C[3, 3], C[4, 4], C[5, 5] = 0.01, 0.02, 0.05
    C[0, 1] = C[1, 0] = 1.0      # north-east
    C[0, 5] = C[5, 0] = 0.3      # north-yaw
    C[1, 4] = C[4, 1] = 0.07     # east-pitch
    C[2, 5] = C[5, 2] = 0.11     # down-yaw: two flips, sign kept
    R = cov_pose_ros_from_ned(C)
    want = np.zeros((6, 6))
    want[0, 0], want[1, 1], want[2, 2] = 9.0, 4.0, 16.0
    want[3, 3], want[4, 4], want[5, 5] = 0.01, 0.02, 0.05
    want[0, 1] = want[1, 0] = 1.0
    want[1, 5] = want[5, 1] = -0.3   # y (north) with rot z (-yaw)
    want[0, 4] = want[4, 0] = -0.07  # x (east) with rot y (-pitch)
    want[2, 5] = want[5, 2] = 0.11   # z (up = -down) with rot z (-yaw)
    assert np.array_equal(R, want)
    assert np.array_equal(cov_enu_from_ned(C[:3, :3]), want[:3, :3])


def test_quaternion_of_a_non_rotation_is_refused():
    with pytest.raises(ValueError, match="proper rotation"):
        quat_xyzw_from_R(np.diag([1.0, 1.0, -1.0]))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_quaternion_round_trips_against_scipy(seed):
    R = Rotation.random(50, random_state=seed).as_matrix()
    for m in R:
        q = quat_xyzw_from_R(m)
        assert np.allclose(Rotation.from_quat(q).as_matrix(), m, atol=1e-12)
        assert q[3] >= 0


# --- the bag ----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def quay_bag(tmp_path_factory, sample_quay):
    out = tmp_path_factory.mktemp("bag")
    cfg = str(sample_quay.parents[1] / "config" / "sample_quay.yaml")
    assert main(["run", "--recording", str(sample_quay), "--config", cfg, "--out", str(out),
                 "--no-mavlink", "--quiet", "--ros2-bag", str(out / "bag")]) == 0
    lines = [json.loads(x) for x in (out / "filtered.jsonl").read_text().splitlines()]
    return out, [d for d in lines if "gate" not in d]


def _expected_pose(e: dict):
    """The ROS pose of one filtered.jsonl line, by hand: ENU = (east, north, -down); ROS
    roll = roll, pitch = -pitch, yaw = 90 deg - yaw; covariance rows/columns permuted
    (north <-> east) with the signs of up, pitch and yaw flipped."""
    n, east, d = e["p_ned_m"]
    P, s = [1, 0, 2, 3, 4, 5], np.array([1, 1, -1, 1, -1, -1])
    C = np.asarray(e["cov_pose"])[np.ix_(P, P)] * np.outer(s, s)
    return [east, n, -d], (e["roll_rad"], -e["pitch_rad"], math.pi / 2 - e["yaw_rad"]), C


def _check_pose(pose_cov, e):
    p, (roll, pitch, yaw), C = _expected_pose(e)
    pos = pose_cov.pose.position
    assert [pos.x, pos.y, pos.z] == pytest.approx(p, abs=1e-12)
    q = pose_cov.pose.orientation
    z, y, x = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_euler("ZYX")
    assert (x, y) == pytest.approx((roll, pitch), abs=1e-9)
    assert math.remainder(z - yaw, 2 * math.pi) == pytest.approx(0.0, abs=1e-9)
    assert np.allclose(np.reshape(pose_cov.covariance, (6, 6)), C, rtol=0, atol=1e-18)


def test_rosbags_reads_the_bag(quay_bag):
    from rosbags.highlevel import AnyReader

    out, est = quay_bag
    with AnyReader([out / "bag"]) as reader:
        topics = {c.topic: (c.msgtype, c.msgcount) for c in reader.connections}
        assert topics == {"/vispos/odometry": ("nav_msgs/msg/Odometry", len(est)),
                          "/vispos/pose": ("geometry_msgs/msg/PoseWithCovarianceStamped", len(est)),
                          "/vispos/camera/left/image/compressed": ("sensor_msgs/msg/CompressedImage", 5),
                          "/vispos/camera/right/image/compressed": ("sensor_msgs/msg/CompressedImage", 5)}
        odom = [(t, reader.deserialize(raw, c.msgtype)) for c, t, raw in reader.messages()
                if c.topic == "/vispos/odometry"]
    assert len(odom) == len(est) == 24
    for (t, m), e in zip(odom, est, strict=True):
        assert t == round(e["t_s"] * 1e9)
        assert m.header.stamp.sec + m.header.stamp.nanosec * 1e-9 == pytest.approx(e["t_s"], abs=1e-9)
        assert (m.header.frame_id, m.child_frame_id) == ("map", "base_link")
        _check_pose(m.pose, e)
        # the velocity, turned into the body (FLU): its length is the filtered speed
        v = m.twist.twist.linear
        assert np.hypot(np.hypot(v.x, v.y), v.z) == pytest.approx(np.linalg.norm(e["v_ned_mps"]), abs=1e-12)


def test_an_independent_cdr_decoder_reads_the_same(quay_bag):
    """mcap_ros2 decodes from the message definitions rosbags wrote into the file."""
    out, est = quay_bag
    m = read_mcap(out / "bag" / "bag.mcap")
    assert m.profile == "ros2"
    assert m.schemas["/vispos/pose"] == "geometry_msgs/msg/PoseWithCovarianceStamped"
    assert m.encodings["/vispos/pose"] == "cdr"
    poses = m.on("/vispos/pose")
    assert len(poses) == len(est)
    for msg, e in zip(poses, est, strict=True):
        assert msg.header.frame_id == "map"
        _check_pose(msg.pose, e)
    import cv2

    imgs = m.on("/vispos/camera/left/image/compressed")
    assert [x.format for x in imgs] == ["jpeg"] * 5
    assert imgs[0].header.frame_id == "camera_left_optical_frame"
    img = cv2.imdecode(np.frombuffer(bytes(imgs[0].data), np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (512, 640)


def test_an_existing_bag_directory_is_refused(tmp_path, sample_quay, capsys):
    (tmp_path / "bag").mkdir()
    assert main(["run", "--recording", str(sample_quay), "--out", str(tmp_path / "o"),
                 "--no-mavlink", "--quiet", "--ros2-bag", str(tmp_path / "bag")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("vispos: error: --ros2-bag ") and "does not exist yet" in err


def test_frame_ids_are_configurable_and_checked(tmp_path, sample_quay, capsys):
    out = tmp_path / "o"
    assert main(["run", "--recording", str(sample_quay), "--out", str(out), "--no-mavlink",
                 "--quiet", "--set", "outputs.ros2_bag.base_frame=vessel",
                 "--set", "outputs.ros2_bag.images.enabled=false",
                 "--ros2-bag", str(out / "bag")]) == 0
    m = read_mcap(out / "bag" / "bag.mcap")
    assert {x.child_frame_id for x in m.on("/vispos/odometry")} == {"vessel"}
    assert "/vispos/camera/left/image/compressed" not in m.counts or \
        m.counts["/vispos/camera/left/image/compressed"] == 0
    assert main(["run", "--recording", str(sample_quay), "--out", str(out), "--no-mavlink",
                 "--quiet", "--set", "outputs.ros2_bag.base_frame=base link"]) == 2
    assert "outputs.ros2_bag.base_frame: String should match pattern" in capsys.readouterr().err
