"""``envs.files.atomic_write``: all or nothing, no temporary file left behind, and the umask's mode."""

from __future__ import annotations

import os
import stat

import pytest

from envs import files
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


@pytest.mark.skipif(os.name != "posix", reason="file modes are POSIX")
@pytest.mark.parametrize("proc", [True, False], ids=["proc-status", "umask-swap"])
@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_atomic_write_gives_the_umask_mode_not_mkstemps_0600(tmp_path, monkeypatch, umask, proc):
    if not proc:  # the fallback where /proc/self/status cannot be read

        def no_proc(*args, **kwargs):
            raise OSError("no /proc")

        monkeypatch.setattr(files, "open", no_proc, raising=False)
    path = tmp_path / "data" / "demos.json"
    old = os.umask(umask)
    try:
        atomic_write(path, lambda f: f.write("{}"))
        assert files._umask() == umask
    finally:
        os.umask(old)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    assert path.read_text() == "{}"


def test_cache_dir_expands_home_and_treats_an_empty_value_as_unset(monkeypatch):
    from pathlib import Path

    monkeypatch.setenv("SST_CACHE_DIR", "")  # used to mean the current folder
    assert files.default_cache_dir() == Path.home() / ".cache" / "sst"
    monkeypatch.setenv("SST_CACHE_DIR", "~/sst_cache")  # used to create a folder named "~"
    assert files.default_cache_dir() == Path.home() / "sst_cache"
    monkeypatch.delenv("SST_CACHE_DIR")
    assert files.default_cache_dir() == Path.home() / ".cache" / "sst"
