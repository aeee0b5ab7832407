"""MAVLink 2 signing: keys, their files and timestamps, and the signature check.

The key is 32 bytes (a file of 64 hex digits, mode 0600: ``vispos mavlink-key``); a
packet's signature is SHA-256(key + packet)[:6] with a timestamp in 10 us units since
2015-01-01 UTC. The signing rules the bridge applies to what it receives (new streams,
timestamps that never go back across restarts) live in
:class:`vispos.bridges.mavlink.MavlinkBridge`; this module holds what they and
``vispos mavlink-key`` share.

Who may touch this: vispos.bridges.mavlink, vispos.bridges.mavlink_key, the CLI.
"""

from __future__ import annotations

import hashlib
import logging
import os
import secrets
from pathlib import Path

from vispos.errors import VisposError

log = logging.getLogger("vispos.bridges.mavlink")

SIGNING_KEY_BYTES = 32
_SIGNING_EPOCH_UNIX_S = 1420070400.0  # 2015-01-01T00:00:00Z; timestamps count 10 us from it


# MAVLink 2 signing, "accepting signed packets": a stream (link id, system, component) not seen
# before is accepted only if its timestamp is at most this much (10 us units: one minute) older
# than the receiver's own signing timestamp
NEW_STREAM_MAX_AGE = 60 * 100_000
# the highest signing timestamp (ours or any accepted input's) is written to
# signing_timestamp_file at most this often (s, wall clock), so that it never goes back
SIGNING_TIMESTAMP_SAVE_S = 10.0


def signing_timestamp(unix_s: float) -> int:
    """MAVLink 2 signature timestamp: units of 10 us since 2015-01-01 UTC."""
    return max(0, int((unix_s - _SIGNING_EPOCH_UNIX_S) * 1e5))


def key_from_passphrase(passphrase: str) -> bytes:
    """The 32-byte key MAVProxy (``signing setup PASS``) and Mission Planner make
    from a passphrase: SHA-256 of its UTF-8 bytes."""
    return hashlib.sha256(passphrase.encode("utf-8")).digest()


def new_signing_key() -> bytes:
    """32 random bytes from the OS's cryptographic generator."""
    return secrets.token_bytes(SIGNING_KEY_BYTES)


def write_signing_key(path: Path, key: bytes) -> None:
    """Write ``key`` as 64 hex digits and a newline, readable by the owner only."""
    if len(key) != SIGNING_KEY_BYTES:
        raise ValueError(f"signing key must be {SIGNING_KEY_BYTES} bytes, got {len(key)}")
    path = Path(path)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(key.hex() + "\n")
    os.chmod(path, 0o600)  # also when the file existed with wider permissions


def read_signing_timestamp(path: str | Path | None) -> int:
    """The signing timestamp saved in ``path`` (MavlinkBridge.save_signing_timestamp), 0
    when there is none; an unreadable or malformed file is logged and counts as none."""
    if path is None:
        return 0
    try:
        text = Path(path).read_text().strip()
    except FileNotFoundError:
        return 0
    except OSError as exc:
        log.warning("MAVLink signing: cannot read the saved signing timestamp %s: %s", path, exc)
        return 0
    if not text.isdigit() or int(text) >= 2 ** 48:
        log.warning("MAVLink signing: %s does not hold a signing timestamp (%r): ignored", path, text[:40])
        return 0
    return int(text)


def load_signing_key(path: str | Path) -> bytes:
    """Read a key file: 64 hex digits (what :func:`write_signing_key` and
    ``vispos mavlink-key`` write), surrounding whitespace ignored.

    Raises :class:`~vispos.errors.VisposError` naming the file when it is
    missing or not a 32-byte hex key.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError) as exc:
        raise VisposError(f"outputs.mavlink.signing_key_file {path}: cannot read: {exc}") from None
    try:
        key = bytes.fromhex(text)
    except ValueError:
        key = b""
    if len(key) != SIGNING_KEY_BYTES:
        raise VisposError(f"outputs.mavlink.signing_key_file {path}: need {2 * SIGNING_KEY_BYTES} "
                          f"hex digits (a 32-byte key; make one with `vispos mavlink-key --out "
                          f"FILE`)")
    return key


def signature_valid(packet: bytes, key: bytes) -> bool:
    """Whether a signed MAVLink 2 packet's 6-byte signature is SHA-256(key +
    packet up to the signature)[:6], as the MAVLink 2 signing spec defines."""
    return len(packet) > 13 and hashlib.sha256(key + packet[:-6]).digest()[:6] == packet[-6:]
