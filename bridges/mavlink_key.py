"""``vispos mavlink-key``: make a MAVLink 2 signing key file.

    vispos mavlink-key --out FILE [--passphrase TEXT] [--force]

Writes 32 bytes as 64 hex digits, readable by the owner only (mode 0600): new
random bytes, or SHA-256 of ``--passphrase`` (the key MAVProxy's ``signing
setup TEXT`` and Mission Planner make from the same text, so the autopilot can
be given the same key). ``outputs.mavlink.signing_key_file`` then names it.
"""

from __future__ import annotations

from pathlib import Path

from vispos.errors import VisposError


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "mavlink-key", help="write a MAVLink 2 signing key file",
        description=("Write a 32-byte MAVLink 2 signing key (64 hex digits, mode 0600) for "
                     "outputs.mavlink.signing_key_file: random, or from a passphrase the way "
                     "MAVProxy and Mission Planner derive it (SHA-256)."))
    p.add_argument("--out", metavar="FILE", required=True, help="key file to write")
    p.add_argument("--passphrase", metavar="TEXT",
                   help="derive the key from TEXT (SHA-256) instead of random bytes")
    p.add_argument("--force", action="store_true", help="overwrite FILE if it exists")
    p.set_defaults(handler=run)


def run(args) -> int:
    from vispos.bridges.signing import key_from_passphrase, new_signing_key, write_signing_key

    out = Path(args.out)
    if out.exists() and not args.force:
        raise VisposError(f"mavlink-key: {out} exists (use --force to overwrite it)")
    if args.passphrase is not None and not args.passphrase:
        raise VisposError("mavlink-key: --passphrase must not be empty")
    key = key_from_passphrase(args.passphrase) if args.passphrase else new_signing_key()
    try:
        write_signing_key(out, key)
    except OSError as exc:
        raise VisposError(f"mavlink-key: cannot write {out}: {exc}") from None
    how = "from the passphrase" if args.passphrase else "random"
    print(f"vispos mavlink-key: wrote a {how} signing key to {out} (mode 0600); set "
          f"outputs.mavlink.signing_key_file: {out}")
    return 0
