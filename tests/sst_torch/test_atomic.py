"""``sst_torch.atomic``: the files it writes get the umask's mode, as a plain ``open`` gives."""

from __future__ import annotations

import os
import stat

import pytest
import torch

from sst_torch import atomic

pytestmark = pytest.mark.skipif(os.name != "posix", reason="file modes are POSIX")


@pytest.mark.parametrize("proc", [True, False], ids=["proc-status", "umask-swap"])
@pytest.mark.parametrize("umask", [0o022, 0o077, 0o002])
def test_atomic_writes_give_the_umask_mode_not_mkstemps_0600(tmp_path, monkeypatch, umask, proc):
    if not proc:  # the fallback where /proc/self/status cannot be read

        def no_proc(*args, **kwargs):
            raise OSError("no /proc")

        monkeypatch.setattr(atomic, "open", no_proc, raising=False)
    old = os.umask(umask)
    try:
        atomic.atomic_write_bytes(b"\x00\x01", tmp_path / "sub" / "data.bin")
        atomic.atomic_json_dump({"cost": float("nan")}, tmp_path / "result.json")
        atomic.atomic_torch_save({"x": torch.zeros(2)}, tmp_path / "model.pt")
        assert atomic._umask() == umask
    finally:
        os.umask(old)
    for path in (tmp_path / "sub" / "data.bin", tmp_path / "result.json", tmp_path / "model.pt"):
        assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask, path.name
    assert (tmp_path / "sub" / "data.bin").read_bytes() == b"\x00\x01"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.pt", "result.json", "sub"]  # no temporary left
