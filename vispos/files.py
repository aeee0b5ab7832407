"""Writing a file so that no reader ever sees it half-written.

Who may touch this: any layer (it knows paths and bytes, nothing of vispos).
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from pathlib import Path


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` (text as UTF-8) to ``path`` through a temporary name beside it and one
    rename: a reader sees the old file or the new one, and an interrupted write leaves the
    old one (the temporary is removed). Creates the parent folders."""
    return write_lines_atomic(path, [data], newline=False)


def write_lines_atomic(path: str | Path, lines: Iterable[str | bytes], newline: bool = True) -> Path:
    """:func:`write_atomic` for a stream of lines (each followed by a newline unless
    ``newline`` is False), written as they come: a long log is never held whole."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp{os.getpid()}")
    try:
        with tmp.open("wb") as fh:
            for line in lines:
                fh.write(line if isinstance(line, bytes) else line.encode("utf-8"))
                if newline:
                    fh.write(b"\n")
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
    return p
