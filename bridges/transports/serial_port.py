"""The serial transport (``serial:DEVICE:BAUD``, pyserial), reopened with backoff when the
device vanishes.

In: bytes to send; out: bytes the port has. Writes never block; an unplugged adapter is
logged once and retried on later writes. pyserial is imported only when a port is used (off
the start-up path). A newcomer may touch the port settings and the error handling here.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from .base import _Backoff, _wait_for, log


class SerialTransport:
    """A serial port (pyserial), e.g. ``/dev/ttyUSB0`` at 38400 baud.

    Writes never block (``write_timeout=0``): what the port cannot take now is
    counted as an error and dropped. When the device vanishes (unplugged USB
    adapter) the port is closed, the event is logged once, and it is reopened
    on a later write after a backoff (0.5 s doubling to 8 s on ``clock``);
    writes in between are dropped and counted in ``dropped_writes``.
    """

    def __init__(self, device: str, baud: int, clock: Callable[[], float] = time.monotonic,
                 open_now: bool = True) -> None:
        if baud <= 0:
            raise ValueError(f"serial baud {baud} must be > 0")
        self.device = device
        self.baud = baud
        self.errors = 0
        self.last_error: str | None = None
        self.dropped_writes = 0
        self.opens = 0
        self._backoff = _Backoff(clock)
        self._port = None
        self._closed = False
        if open_now:
            self._open()

    @property
    def is_open(self) -> bool:
        return self._port is not None

    def _open(self) -> bool:
        import serial  # pyserial; imported here to keep it off the start-up path

        if self._closed or not self._backoff.due():
            return False
        try:
            self._port = serial.Serial(self.device, self.baud, timeout=0, write_timeout=0)
        except (serial.SerialException, OSError, ValueError) as exc:
            self._lost(f"open: {exc}")
            return False
        self.opens += 1
        if self._backoff.up():
            log.info("serial %s: open again", self.device)
        return True

    def _lost(self, why: str) -> None:
        self.errors += 1
        self.last_error = self._backoff.lost(f"serial {self.device}: {why}")
        if self._port is not None:
            try:
                self._port.close()
            except Exception:  # noqa: BLE001 - closing a vanished device may fail any way
                pass
        self._port = None

    def write(self, data: bytes) -> None:
        import serial

        if self._port is None and not self._open():
            self.dropped_writes += 1
            return
        try:
            self._port.write(data)
        except serial.SerialTimeoutException:  # output buffer full: drop, keep the port
            self.errors += 1
            self.dropped_writes += 1
            self.last_error = f"serial {self.device}: output buffer full"
        except (serial.SerialException, OSError) as exc:
            self._lost(f"write: {exc}")

    def wait_readable(self, timeout_s: float) -> None:
        """Until the port has bytes or ``timeout_s`` (s) passed (closed: the timeout)."""
        port = self._port
        try:
            fds = [port.fileno()] if port is not None else []
        except (AttributeError, OSError, ValueError):  # a port without a descriptor
            fds = []
        _wait_for(fds, timeout_s)

    def read(self, max_bytes: int = 65535) -> bytes:
        import serial

        if self._port is None and not self._open():
            return b""
        try:
            return self._port.read(max_bytes)
        except (serial.SerialException, OSError) as exc:
            self._lost(f"read: {exc}")
            return b""

    def close(self) -> None:
        self._closed = True
        if self._port is not None:
            self._port.close()
        self._port = None
