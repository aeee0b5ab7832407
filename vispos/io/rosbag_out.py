"""A run as a ROS 2 bag without a ROS install (``--ros2-bag DIR``): rosbag2, MCAP storage.

Written with ``rosbags`` (CDR serialisation, the ROS 2 Jazzy message definitions and type
hashes, rosbag2 metadata version 9), readable by ``ros2 bag play`` and by rosbags. Frames
follow REP-103 / REP-105: the pose is in ``map`` (ENU), the body is ``base_link`` (FLU); the
conversion from our NED dock and FRD body is vispos/io/rep103.py (docs/foxglove.md works a
case by hand). Bag time and header stamps are the capture clock.

=================================== ======================================= ==================
topic                               type                                    when
=================================== ======================================= ==================
``/vispos/odometry``                nav_msgs/msg/Odometry                   each filter output
``/vispos/pose``                    geometry_msgs/msg/PoseWithCovarianceStamped  each output
``/vispos/camera/<cam>/image/compressed``  sensor_msgs/msg/CompressedImage  every n-th frame
=================================== ======================================= ==================

Odometry: ``pose`` in ``map`` with the 6x6 covariance of (x, y, z, rot x, rot y, rot z);
``twist`` in ``base_link``: the filtered velocity turned into FLU, its covariance where the
filter gives one; angular velocity is not estimated (0 with variance UNKNOWN_VARIANCE).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vispos.config import Config
from vispos.errors import VisposError
from vispos.geometry import ned_from_body_rpy
from vispos.io.rep103 import (
    ENU_FROM_NED,
    R_enu_from_flu,
    cov_pose_ros_from_ned,
    enu_from_ned,
    quat_xyzw_from_R,
)
from vispos.io.view import ImageThrottle
from vispos.records import Fix, GateRecord, NavEstimate, StereoFrame

UNKNOWN_VARIANCE = 1e6  # what the twist covariance says of a part the filter does not estimate
ODOMETRY_TOPIC = "/vispos/odometry"
POSE_TOPIC = "/vispos/pose"


def image_topic(camera: str) -> str:
    return f"/vispos/camera/{camera}/image/compressed"


def optical_frame(camera: str) -> str:
    """The REP-103 optical frame id of a camera (x right, y down, z forward: OpenCV's)."""
    return f"camera_{camera}_optical_frame"


class Ros2BagRecorder:
    """Writes a rosbag2 directory ``path`` (which must not exist); :meth:`record` per frame,
    :meth:`close` at the end (metadata.yaml is written then). Settings:
    ``cfg.outputs.ros2_bag``."""

    def __init__(self, path: str | Path, cfg: Config):
        from rosbags.rosbag2 import StoragePlugin, Writer, WriterError
        from rosbags.typesys import Stores, get_typestore

        self.path = Path(path)
        self.settings = cfg.outputs.ros2_bag
        self.images = ImageThrottle(self.settings.images)
        self._ts = get_typestore(Stores.ROS2_JAZZY)
        self._t = self._ts.types
        try:
            self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
            self._writer.open()
        except (WriterError, OSError) as exc:
            raise VisposError(f"--ros2-bag {self.path}: {exc} (give a directory that does not "
                              "exist yet: rosbag2 writes a new one)") from None
        w, ts = self._writer, self._ts
        self._odom = w.add_connection(ODOMETRY_TOPIC, "nav_msgs/msg/Odometry", typestore=ts)
        self._pose = w.add_connection(POSE_TOPIC, "geometry_msgs/msg/PoseWithCovarianceStamped",
                                      typestore=ts)
        cams = ["left"] + (["right"] if cfg.cameras.right is not None else [])
        self._image = {c: w.add_connection(image_topic(c), "sensor_msgs/msg/CompressedImage",
                                           typestore=ts) for c in cams}

    def _header(self, t_ns: int, frame_id: str):
        T = self._t
        return T["std_msgs/msg/Header"](
            stamp=T["builtin_interfaces/msg/Time"](sec=t_ns // 1_000_000_000,
                                                   nanosec=t_ns % 1_000_000_000),
            frame_id=frame_id)

    def _write(self, conn, t_ns: int, msg) -> None:
        self._writer.write(conn, t_ns, self._ts.serialize_cdr(msg, msg.__msgtype__))

    def pose_with_covariance(self, est: NavEstimate):
        """geometry_msgs/PoseWithCovariance of an estimate: FLU body in ENU map."""
        T = self._t
        p = enu_from_ned(est.p_ned_m)
        q = quat_xyzw_from_R(R_enu_from_flu(ned_from_body_rpy(est.roll_rad, est.pitch_rad,
                                                              est.yaw_rad)))
        pose = T["geometry_msgs/msg/Pose"](
            position=T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
            orientation=T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]),
                                                          z=float(q[2]), w=float(q[3])))
        cov = cov_pose_ros_from_ned(est.cov_pose).ravel().astype(np.float64)
        return T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=cov)

    def twist_with_covariance(self, est: NavEstimate):
        """geometry_msgs/TwistWithCovariance in base_link (FLU) of an estimate's velocity."""
        T = self._t
        R_map_body = R_enu_from_flu(ned_from_body_rpy(est.roll_rad, est.pitch_rad, est.yaw_rad))
        body_from_ned = R_map_body.T @ ENU_FROM_NED
        v = body_from_ned @ np.asarray(est.v_ned_mps, dtype=float)
        cov = np.diag([UNKNOWN_VARIANCE] * 6)
        if est.cov_v_ned_m2ps2 is not None:
            cov[:3, :3] = body_from_ned @ np.asarray(est.cov_v_ned_m2ps2, float) @ body_from_ned.T
        vec = T["geometry_msgs/msg/Vector3"]
        twist = T["geometry_msgs/msg/Twist"](linear=vec(x=float(v[0]), y=float(v[1]), z=float(v[2])),
                                             angular=vec(x=0.0, y=0.0, z=0.0))
        return T["geometry_msgs/msg/TwistWithCovariance"](twist=twist,
                                                          covariance=cov.ravel().astype(np.float64))

    def record(self, t_s: float, fixes: list[Fix], gates: list[GateRecord],
               est: NavEstimate | None, frame: StereoFrame | None = None,
               index: int | None = None) -> None:
        """One processed frame at capture time ``t_s`` (s): its filter output (None: none)
        and, on every n-th frame, its images."""
        T = self._t
        t_ns = max(0, int(round(t_s * 1e9)))
        if frame is not None and self.images.due():
            for name, img, t_img in (("left", frame.left, frame.t_left_s),
                                     ("right", frame.right, frame.t_right_s)):
                if img is None or name not in self._image or t_img is None:
                    continue
                data, _ = self.images.encode(img)
                t_img_ns = max(0, int(round(t_img * 1e9)))
                self._write(self._image[name], t_ns, T["sensor_msgs/msg/CompressedImage"](
                    header=self._header(t_img_ns, optical_frame(name)), format="jpeg",
                    data=np.frombuffer(data, dtype=np.uint8)))
        if est is None:
            return
        pose = self.pose_with_covariance(est)
        s = self.settings
        self._write(self._odom, t_ns, T["nav_msgs/msg/Odometry"](
            header=self._header(t_ns, s.map_frame), child_frame_id=s.base_frame, pose=pose,
            twist=self.twist_with_covariance(est)))
        self._write(self._pose, t_ns, T["geometry_msgs/msg/PoseWithCovarianceStamped"](
            header=self._header(t_ns, s.map_frame), pose=pose))

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
