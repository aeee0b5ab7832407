"""systemd's notify protocol (sd_notify(3)) with the socket module only.

Under ``Type=notify`` systemd passes ``$NOTIFY_SOCKET`` (a path, or ``@name``
for the abstract namespace) and, with ``WatchdogSec=``, ``$WATCHDOG_USEC``.
Outside systemd there is no socket and every call is a no-op returning False,
so the daemon has no hard dependency on systemd.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Mapping


class Notifier:
    """Sends ``READY=1``, ``WATCHDOG=1``, ``STATUS=...``, ``STOPPING=1``, ``RELOADING=1``."""

    def __init__(self, env: Mapping[str, str] | None = None):
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET") or None
        if addr and addr.startswith("@"):
            addr = "\0" + addr[1:]
        self.address = addr
        self.failures = 0
        self.sent = 0
        self._sock: socket.socket | None = None
        self.watchdog_s = watchdog_period_s(env)

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, message: str) -> bool:
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
            self._sock.sendto(message.encode("utf-8"), self.address)
        except OSError:
            self.failures += 1
            self.close()
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


def watchdog_period_s(env: Mapping[str, str]) -> float | None:
    """The watchdog timeout systemd expects pings within (s), or None.

    ``WATCHDOG_PID`` set to another process means the watchdog is not ours.
    """
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    pid = env.get("WATCHDOG_PID")
    if pid and pid.strip() != str(os.getpid()):
        return None
    try:
        v = int(usec)
    except ValueError:
        return None
    return v / 1e6 if v > 0 else None
