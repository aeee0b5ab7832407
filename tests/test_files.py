"""vispos.files: a file is replaced whole or not at all."""

from __future__ import annotations

import pytest

from vispos.files import write_atomic, write_lines_atomic


def test_write_atomic_replaces_the_file_and_creates_its_folder(tmp_path):
    p = tmp_path / "a" / "b.txt"
    write_atomic(p, "first\n")
    write_atomic(p, b"second\n")
    assert p.read_bytes() == b"second\n"
    assert [q.name for q in p.parent.iterdir()] == ["b.txt"]


def test_an_interrupted_write_leaves_the_old_file_and_no_temporary(tmp_path):
    p = tmp_path / "log.jsonl"
    write_lines_atomic(p, ["one", "two"])
    assert p.read_text() == "one\ntwo\n"

    def lines():
        yield "three"
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        write_lines_atomic(p, lines())
    assert p.read_text() == "one\ntwo\n"
    assert [q.name for q in tmp_path.iterdir()] == ["log.jsonl"]
