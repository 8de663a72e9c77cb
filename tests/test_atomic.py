"""Atomic outputs: complete or absent, and readable like any other file the process creates."""

from __future__ import annotations

import os
import stat

import pytest

from slam.io.atomic import atomic_path, atomic_write_bytes, atomic_write_text


@pytest.mark.parametrize("umask", [0o022, 0o027, 0o077])
def test_outputs_follow_the_umask_like_a_plain_file(tmp_path, umask):
    old = os.umask(umask)
    try:
        plain = tmp_path / "plain.txt"
        plain.write_text("x")
        text = atomic_write_text(tmp_path / "a.txt", "x")
        data = atomic_write_bytes(tmp_path / "b.bin", b"x")
    finally:
        os.umask(old)
    expected = 0o666 & ~umask
    assert stat.S_IMODE(plain.stat().st_mode) == expected
    assert stat.S_IMODE(text.stat().st_mode) == expected  # mkstemp alone would give 0600
    assert stat.S_IMODE(data.stat().st_mode) == expected


def test_a_failed_write_leaves_the_previous_file_and_no_temporary(tmp_path):
    target = atomic_write_text(tmp_path / "out.json", "old")
    with pytest.raises(RuntimeError, match="writer died"):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("writer died")
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
