"""``sst_torch.atomic``: the files it writes get the umask's mode, as a plain ``open`` gives, and
``load_torch_file`` names a file it cannot read."""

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


def test_load_torch_file_names_the_file_it_cannot_read(tmp_path) -> None:
    from sst_torch.atomic import atomic_torch_save, load_torch_file
    from sst_torch.errors import InputDataError

    good = tmp_path / "good.pt"
    atomic_torch_save({"x": torch.arange(3.0)}, good)
    (tmp_path / "text.txt").write_text("hello")
    (tmp_path / "empty.pt").write_bytes(b"")
    (tmp_path / "cut.pt").write_bytes(good.read_bytes()[:40])  # a copy that stopped half-way
    for name, kind in [("text.txt", "KeyError"), ("empty.pt", "EOFError"), ("cut.pt", "RuntimeError")]:
        with pytest.raises(InputDataError, match=rf"{name} is not a saved thing: torch.load could not read it \({kind}"):
            load_torch_file(tmp_path / name, what="a saved thing", writer="Thing.save")
    # every cut length is named: cuts inside a larger tensor's record used to raise a bare
    # OSError(EINVAL) from a seek past the end
    big = tmp_path / "big.pt"
    atomic_torch_save({"x": torch.arange(3.0), "y": torch.zeros(2000, dtype=torch.float64)}, big)
    blob = big.read_bytes()
    for n in range(1, len(blob), len(blob) // 40):
        (tmp_path / "cut_n.pt").write_bytes(blob[:n])
        with pytest.raises(InputDataError, match=r"cut_n.pt is not a saved thing: torch.load could not read it"):
            load_torch_file(tmp_path / "cut_n.pt", what="a saved thing", writer="Thing.save")
    with pytest.raises(InputDataError, match="is a folder, not a saved thing; give the file written by Thing.save"):
        load_torch_file(tmp_path, what="a saved thing", writer="Thing.save")
    with pytest.raises(FileNotFoundError, match="missing.pt"):  # (the path, as open() names it)
        load_torch_file(tmp_path / "missing.pt", what="a saved thing", writer="Thing.save")
    assert torch.equal(load_torch_file(good, what="a saved thing", writer="Thing.save")["x"], torch.arange(3.0))


def test_load_torch_file_maps_tensors_saved_on_a_gpu_to_the_cpu(tmp_path, monkeypatch) -> None:
    # A file written on a CUDA machine tags its storages "cuda:0"; plain torch.load then
    # fails on a machine without CUDA. Here the tag is forged at save time.
    import torch.serialization as serialization

    from sst_torch.atomic import load_torch_file

    path = tmp_path / "gpu.pt"
    with monkeypatch.context() as m:
        m.setattr(serialization, "location_tag", lambda storage: "cuda:0")
        torch.save({"x": torch.arange(3.0)}, path)
    if not torch.cuda.is_available():
        with pytest.raises(RuntimeError, match="CUDA"):
            torch.load(path, weights_only=True)
    loaded = load_torch_file(path, what="a saved thing", writer="Thing.save")
    assert loaded["x"].device.type == "cpu" and torch.equal(loaded["x"], torch.arange(3.0))


def test_json_reports_are_standard_json(tmp_path) -> None:
    import json

    import numpy as np

    from sst_torch.atomic import atomic_json_dump

    report = {"spearman": float("nan"), "best": [0.5, float("inf")], "n": np.float64("nan"), "ok": np.float32(0.25)}
    atomic_json_dump(report, tmp_path / "r.json")
    text = (tmp_path / "r.json").read_text()
    assert "NaN" not in text and "Infinity" not in text  # (bare NaN is not JSON: jq and browsers refuse it)
    assert json.loads(text) == {"spearman": None, "best": [0.5, None], "n": None, "ok": 0.25}
    # the runner's own cache keeps NaN, which only Python's json reads back
    atomic_json_dump({"info": {"x": float("nan")}}, tmp_path / "c.json", strict=False)
    assert np.isnan(json.loads((tmp_path / "c.json").read_text())["info"]["x"])
