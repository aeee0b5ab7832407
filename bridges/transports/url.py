"""The transport URL grammar, one for every bridge: ``url`` -> the transport it names.

In: a URL string from the config or the command line (``outputs.mavlink.url``,
``outputs.nmea.url``, ``--url``); out: the parsed (scheme, host or device, port or baud),
or an open :class:`~vispos.bridges.transports.base.Transport`. Malformed URLs raise
``ValueError`` naming the URL and :data:`URL_FORMS`. A new transport kind gets its scheme
here, its form in ``URL_FORMS``, and a module of its own beside udp.py, tcp.py, serial_port.py.
"""

from __future__ import annotations

import ipaddress
import time
from collections.abc import Callable

from .base import Transport
from .serial_port import SerialTransport
from .tcp import TcpClientTransport, TcpServerTransport
from .udp import UdpListenTransport, UdpTransport

URL_FORMS = (
    "udp:HOST:PORT (e.g. udp:127.0.0.1:14550), udp-broadcast:ADDR:PORT, "
    "udpin:HOST:PORT (e.g. udpin:127.0.0.1:14550, udpin:0.0.0.0:14550), "
    "tcp-server:HOST:PORT (e.g. tcp-server:127.0.0.1:10110), tcp:HOST:PORT, "
    "serial:DEVICE:BAUD (e.g. serial:/dev/ttyUSB0:38400)"
)


def _bad_url(url: str, why: str = "") -> ValueError:
    detail = f": {why}" if why else ""
    return ValueError(f"cannot parse transport url {url!r}{detail}; accepted: {URL_FORMS}")


def _host_port(url: str, rest: str, min_port: int = 1) -> tuple[str, int]:
    host, sep, port_text = rest.rpartition(":")
    if not sep or not host or ":" in host:  # IPv4 or a host name; no IPv6 yet
        raise _bad_url(url)
    if not port_text.isdigit():
        raise _bad_url(url, f"port {port_text!r} is not a number")
    port = int(port_text)
    if not min_port <= port <= 65535:
        raise _bad_url(url, f"port {port} outside {min_port} <= port <= 65535")
    return host, port


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def parse_url(url: str) -> tuple[str, str, int]:
    """``url`` -> (scheme, host or device, port or baud); ValueError if malformed."""
    scheme, sep, rest = url.partition(":")
    if not sep:
        raise _bad_url(url)
    if scheme in ("udp", "udp-broadcast", "tcp"):
        return (scheme, *_host_port(url, rest))
    if scheme in ("tcp-server", "udpin"):
        return (scheme, *_host_port(url, rest, min_port=0))
    if scheme == "serial":
        device, sep2, baud_text = rest.rpartition(":")
        if not sep2 or not device:
            raise _bad_url(url)
        if not baud_text.isdigit() or int(baud_text) <= 0:
            raise _bad_url(url, f"baud {baud_text!r} is not a positive number")
        return scheme, device, int(baud_text)
    raise _bad_url(url, f"unknown scheme {scheme!r}")


def open_transport(url: str, clock: Callable[[], float] = time.monotonic) -> Transport:
    """Open the transport a URL names; forms are listed in ``URL_FORMS``.

    Raises ``ValueError`` naming the URL and the accepted forms when the URL
    cannot be parsed, and ``OSError`` when a socket cannot be bound (a TCP
    server's port in use). A serial device that is missing at start is not an
    error: it is retried like one that vanishes later.
    """
    scheme, where, number = parse_url(url)
    if scheme == "udp":
        bind_host = "127.0.0.1" if _is_loopback(where) else "0.0.0.0"
        return UdpTransport(where, number, bind_host=bind_host)
    if scheme == "udp-broadcast":
        return UdpTransport(where, number, bind_host="0.0.0.0", broadcast=True)
    if scheme == "udpin":
        return UdpListenTransport(where, number)
    if scheme == "tcp-server":
        return TcpServerTransport(where, number)
    if scheme == "tcp":
        return TcpClientTransport(where, number, clock=clock)
    return SerialTransport(where, number, clock=clock)
