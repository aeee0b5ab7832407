"""An independent Foxglove WebSocket viewer (test and bench helper): the Foxglove WebSocket
protocol v1 spoken with the ``websockets`` package, payloads decoded with the MCAP
reference decoders' protobuf support (``mcap_protobuf``, classes built from the advertised
descriptor sets) or ``json``; nothing of vispos's or foxglove-sdk's code.

The viewer offers both names of the protocol: ``foxglove.sdk.v1`` (what foxglove-sdk's
server, since the SDK took over from ws-protocol, accepts; it rejects the other with HTTP
400 "Missing expected sec-websocket-protocol header") and ``foxglove.websocket.v1`` (the
original name; the messages are the same).

The protocol as used here: the server sends JSON text messages ``serverInfo`` and
``advertise`` (``channels``: id, topic, encoding, schemaName, schema, schemaEncoding; a
protobuf schema is a base64 FileDescriptorSet); the client sends ``subscribe``
(``subscriptions``: [{id, channelId}]); the server then sends binary messages: opcode
0x01, subscription id (uint32 LE), log time (uint64 LE, ns), the message payload.
"""

from __future__ import annotations

import base64
import json
import socket
import struct
from dataclasses import dataclass, field

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 0x01


@dataclass
class Received:
    """What a viewer got: advertised channels by topic (the advertise entries), and every
    message as (topic, log_time_ns, decoded)."""

    channels: dict[str, dict] = field(default_factory=dict)
    messages: list[tuple[str, int, object]] = field(default_factory=list)
    server_info: dict = field(default_factory=dict)

    def on(self, topic: str) -> list[tuple[int, object]]:
        return [(t, m) for top, t, m in self.messages if top == topic]


def _decoder(ch: dict):
    if ch["encoding"] == "json":
        return lambda data: json.loads(data)
    from mcap.records import Schema
    from mcap_protobuf.decoder import DecoderFactory

    assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf", ch
    schema = Schema(id=int(ch["id"]), name=ch["schemaName"], encoding="protobuf",
                    data=base64.b64decode(ch["schema"]))
    return DecoderFactory().decoder_for("protobuf", schema)


class Viewer:
    """Connects to ``url``, reads the server's advertisements until ``expect_topics`` are all
    advertised, subscribes to every advertised channel. ``rcvbuf_bytes``: the socket's
    receive buffer (small, with :meth:`stall`, makes a viewer that never reads)."""

    def __init__(self, url: str, expect_topics: set[str], rcvbuf_bytes: int | None = None,
                 max_queue: int | None = 16, timeout_s: float = 30.0):
        from urllib.parse import urlparse

        from websockets.sync.client import connect

        u = urlparse(url)
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf_bytes is not None:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf_bytes)
        sock.settimeout(timeout_s)
        sock.connect((u.hostname, u.port))
        self.ws = connect(url, sock=sock, subprotocols=list(SUBPROTOCOLS), max_size=None,
                          max_queue=max_queue, open_timeout=timeout_s, legacy=True)
        self.subprotocol = self.ws.subprotocol
        self.timeout_s = timeout_s
        self.got = Received()
        self._by_sub: dict[int, tuple[str, object]] = {}
        while not expect_topics <= set(self.got.channels):
            self._text(self.ws.recv(timeout=timeout_s))
        subs = []
        for i, ch in enumerate(self.got.channels.values()):
            self._by_sub[i] = (ch["topic"], _decoder(ch))
            subs.append({"id": i, "channelId": ch["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def _text(self, msg) -> None:
        if isinstance(msg, bytes):
            self._binary(msg)
            return
        d = json.loads(msg)
        if d["op"] == "serverInfo":
            self.got.server_info = d
        elif d["op"] == "advertise":
            for ch in d["channels"]:
                self.got.channels[ch["topic"]] = ch

    def _binary(self, data: bytes) -> None:
        if data[0] != MESSAGE_DATA:
            return
        sub, t_ns = struct.unpack_from("<IQ", data, 1)
        topic, decode = self._by_sub[sub]
        self.got.messages.append((topic, t_ns, decode(data[13:])))

    def read_until_closed(self) -> Received:
        """Read every message until the server closes the connection (the run ended)."""
        from websockets.exceptions import ConnectionClosed

        try:
            while True:
                self._text(self.ws.recv(timeout=self.timeout_s))
        except ConnectionClosed:
            pass
        return self.got

    def close(self, timeout_s: float = 1.0) -> None:
        """Close, waiting ``timeout_s`` s at most for the server's answer (a stopped one has none)."""
        self.ws.close_timeout = timeout_s
        self.ws.close()
