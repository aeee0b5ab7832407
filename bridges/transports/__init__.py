"""Byte transports for the bridges: anything that moves bytes to a peer.

A transport has ``write(data) -> None``, ``read(max_bytes) -> bytes``
(non-blocking, ``b""`` when nothing has arrived) and ``close()``. Encoders such
as :class:`vispos.bridges.mavlink.MavlinkBridge` only see this interface, so a
UDP socket and an in-memory buffer (tests) are interchangeable.

Send failures never raise out of ``write``: a positioning sensor must keep
running when the autopilot link is down. They are counted in ``errors``, the
last one is kept in ``last_error`` for health reporting, and each *event* (a
link going down, a client dropping, a device vanishing) is logged once on the
``vispos.bridges.transports`` logger, not once per message. Nothing is
queued while a link is down: a position is worth sending only when it is new.

URLs (:func:`open_transport`), one grammar for every bridge:

* ``udp:HOST:PORT``: datagrams to HOST:PORT (from 127.0.0.1 when HOST is a
  loopback address, otherwise from all interfaces, an ephemeral port);
* ``udp-broadcast:ADDR:PORT``: datagrams to a broadcast address (from all
  interfaces: a loopback socket cannot broadcast);
* ``udpin:HOST:PORT``: listen on HOST:PORT and answer whoever sent the last
  datagram (what MAVProxy's ``udpin`` and an autopilot's UDP client mode
  expect); use 127.0.0.1 unless other machines must reach it, 0.0.0.0 for all
  interfaces. Nothing is sent until a peer has spoken;
* ``tcp-server:HOST:PORT``: listen on HOST:PORT (use 127.0.0.1 unless other
  machines must connect) and send to every connected client;
* ``tcp:HOST:PORT``: connect to a TCP server, reconnecting with backoff;
* ``serial:DEVICE:BAUD``: a serial port through pyserial, reopened with
  backoff when the device vanishes.

The modules, one per transport kind beside what they share:

* ``base.py``: the :class:`Transport` interface, the wait for input, the retry backoff and
  the one logger;
* ``memory.py``: :class:`MemoryTransport` (tests); ``udp.py``: :class:`UdpTransport`,
  :class:`UdpListenTransport`; ``tcp.py``: :class:`TcpServerTransport`,
  :class:`TcpClientTransport`; ``serial_port.py``: :class:`SerialTransport`;
* ``url.py``: the URL grammar (:func:`parse_url`, :func:`open_transport`, ``URL_FORMS``).

A new transport kind is a module of its own here, with its scheme in ``url.py``.

Import from the package (``from vispos.bridges.transports import open_transport``): these
names are its public interface.
"""


from __future__ import annotations

from .base import Transport
from .memory import MemoryTransport
from .serial_port import SerialTransport
from .tcp import TcpClientTransport, TcpServerTransport
from .udp import UdpListenTransport, UdpTransport
from .url import URL_FORMS, open_transport, parse_url

__all__ = [
    "URL_FORMS", "MemoryTransport", "SerialTransport", "TcpClientTransport",
    "TcpServerTransport", "Transport", "UdpListenTransport", "UdpTransport", "open_transport",
    "parse_url",
]
