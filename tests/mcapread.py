"""Independent readers of what ``--mcap`` and ``--ros2-bag`` write (test helper).

Only the MCAP reference reader (``mcap``) with its protobuf decoder (``mcap_protobuf``,
which builds the classes from the file's own descriptor sets) and its ROS 2 CDR decoder
(``mcap_ros2``, from the message definitions in the file), plus ``json``: nothing of
vispos's or foxglove-sdk's writing code.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass
class McapContents:
    """Channels (topic -> schema name, message encoding), counts from the summary, and every
    message in log-time order as (topic, log_time_ns, decoded)."""

    schemas: dict[str, str] = field(default_factory=dict)
    encodings: dict[str, str] = field(default_factory=dict)
    counts: dict[str, int] = field(default_factory=dict)
    messages: list[tuple[str, int, object]] = field(default_factory=list)
    profile: str = ""

    def on(self, topic: str) -> list:
        return [m for t, _, m in self.messages if t == topic]

    def times(self, topic: str) -> list[int]:
        return [ts for t, ts, _ in self.messages if t == topic]

    def by_time(self, topic: str) -> dict[int, list]:
        out: dict[int, list] = defaultdict(list)
        for t, ts, m in self.messages:
            if t == topic:
                out[ts].append(m)
        return out


def read_mcap(path: str | Path) -> McapContents:
    """Everything in an MCAP file, decoded: protobuf, ROS 2 CDR, or JSON."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoders
    from mcap_ros2.decoder import DecoderFactory as Ros2Decoders

    out = McapContents()
    factories = [ProtobufDecoders(), Ros2Decoders()]
    decoders: dict[int, object] = {}
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        out.profile = reader.get_header().profile
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        for cid, ch in summary.channels.items():
            out.schemas[ch.topic] = summary.schemas[ch.schema_id].name
            out.encodings[ch.topic] = ch.message_encoding
            out.counts[ch.topic] = summary.statistics.channel_message_counts.get(cid, 0)
        for schema, ch, msg in reader.iter_messages(log_time_order=True):
            if ch.message_encoding == "json":
                decoded = json.loads(msg.data)
            else:
                if ch.id not in decoders:
                    decoders[ch.id] = next(d for f in factories
                                           if (d := f.decoder_for(ch.message_encoding, schema)))
                decoded = decoders[ch.id](msg.data)
            out.messages.append((ch.topic, msg.log_time, decoded))
    return out


# the channels (topic -> schema name) a run with images writes (docs/foxglove.md): what the MCAP
# and the live-view tests expect, written down once
FOXGLOVE_TOPICS = {
    "/tf": "foxglove.FrameTransforms",
    "/camera/left/image": "foxglove.CompressedImage",
    "/camera/left/annotations": "foxglove.ImageAnnotations",
    "/camera/right/image": "foxglove.CompressedImage",
    "/camera/right/annotations": "foxglove.ImageAnnotations",
    "/scene": "foxglove.SceneUpdate",
    "/pose": "foxglove.PoseInFrame",
    "/location": "foxglove.LocationFix",
    "/vispos/gates": "vispos.Gate",
    "/vispos/filtered": "vispos.Filtered",
    "/vispos/status": "vispos.Status",
}


def assert_pose_is(pose, e: dict) -> None:
    """A decoded foxglove.PoseInFrame is the filtered.jsonl output ``e``: dock frame, the
    NED position value for value, the orientation's Z-Y-X angles its yaw, pitch, roll."""
    assert pose.frame_id == "dock"
    p = pose.pose.position
    assert [p.x, p.y, p.z] == e["p_ned_m"]
    q = pose.pose.orientation
    ypr = Rotation.from_quat([q.x, q.y, q.z, q.w]).as_euler("ZYX")
    assert np.allclose(ypr, [e["yaw_rad"], e["pitch_rad"], e["roll_rad"]], atol=1e-9)
