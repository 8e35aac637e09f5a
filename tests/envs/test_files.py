"""``envs.files.atomic_write``: all or nothing, and no temporary file left behind."""

from __future__ import annotations

import pytest

from envs.files import atomic_write


def test_atomic_write_replaces_whole_files_and_cleans_up_on_failure(tmp_path):
    path = tmp_path / "sub" / "piece.obj"
    atomic_write(path, lambda f: f.write("v 0 0 0\n"))
    assert path.read_text() == "v 0 0 0\n"

    def half_then_fail(f):
        f.write("v 1 1 1\n")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        atomic_write(path, half_then_fail)
    assert path.read_text() == "v 0 0 0\n"  # the old file, whole
    assert sorted(p.name for p in path.parent.iterdir()) == ["piece.obj"]  # no temporary left
    atomic_write(path, lambda f: f.write(b"\x00\x01"), binary=True)
    assert path.read_bytes() == b"\x00\x01"
