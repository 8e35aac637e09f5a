"""``scripts/collect.py`` end to end in a subprocess (``--quick``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]
TOY = ROOT / "tests" / "sst_torch"


def run(*argv: str, timeout: float = 180) -> dict:
    """The JSON summary of ``scripts/collect.py argv...``, run in a subprocess."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TOY), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "collect.py"), *argv, "--no-progress"],
        capture_output=True, text=True, timeout=timeout, env=env, cwd=ROOT,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture
def refused(run_script, monkeypatch):
    """``scripts/collect.py argv...`` run in this process, for the runs it refuses before
    any simulation (the toy env's module on the path)."""
    monkeypatch.syspath_prepend(str(TOY))
    return lambda *argv: run_script("collect", *argv, "--no-progress")


def test_collect_quick_on_toy_env_and_resume(tmp_path: Path, refused) -> None:
    from sst_torch.acquisition import Dataset
    from sst_torch.cost_model import CostModel

    output = tmp_path / "data.pt"
    common = ("--env-id", "sst_test/ToyPour-v0", "--env-module", "sst_toy_env", "--quick", "--output", str(output), "--workers", "2")
    first = run(*common, "--batch", "2")
    data = Dataset.load(output)
    assert first["rows"] == len(data) == 2 * 2 + 2 * 3 == first["executed"]
    assert data.config["collection"]["acquisition"]["batch"] == 2 and len(set(data.objects)) == 2
    assert torch.isfinite(data.cost).all() and data.theta.shape == (10, 2)
    model = CostModel.load(tmp_path / "data_cost_model.pt")
    assert model.num_data == 10
    # the shape space the latents live in is saved too: it re-encodes the objects to them
    sys.path.insert(0, str(TOY))
    from sst_torch.acquisition import read_task
    from sst_torch.shape_space import ShapeSpace

    space = ShapeSpace.load(first["shape_space"])
    assert first["shape_space"] == str(tmp_path / "data_shape_space.pt")
    task = read_task("sst_test/ToyPour-v0", env_module="sst_toy_env", seed=0)  # collect.py's default seed
    for name, theta in zip(data.objects, data.theta):
        torch.testing.assert_close(space.encode(task.clouds[name].to(space.canonical.dtype)).double(), theta)
    space_written = (tmp_path / "data_shape_space.pt").stat().st_mtime_ns
    again = run(*common, "--batch", "2", "--resume")
    assert again["executed"] == 0 and again["rows"] == 10  # nothing left, nothing re-run
    # the resume loaded the saved shape space instead of fitting (and saving) it again
    assert (tmp_path / "data_shape_space.pt").stat().st_mtime_ns == space_written
    # an existing dataset is not replaced by a run that forgot --resume, and a refused
    # resume (other settings) leaves the dataset and its shape space as they were
    files = {p: p.read_bytes() for p in (output, tmp_path / "data_shape_space.pt")}
    for argv, message in [
        ((), "exists; pass --resume to continue it, --overwrite to replace it"),
        (("--resume", "--overwrite"), "pass one"),
        (("--resume", "--seed", "3"), "resume: "),
        (("--resume", "--n-components", "1"), "has 2 components, not --n-components 1"),
    ]:
        proc = refused(*common, *argv)
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert all(p.read_bytes() == b for p, b in files.items())
    # --initial beyond --iterations is refused (only --quick caps it), before any work
    other = tmp_path / "other.pt"
    proc = refused("--env-id", "sst_test/ToyPour-v0", "--env-module", "sst_toy_env", "--output", str(other),
                   "--iterations", "2", "--initial", "3")
    assert proc.returncode != 0 and "initial=3 must be an integer in [0, iterations=2]" in proc.stderr
    assert not other.exists()
    toy = ("--env-id", "sst_test/ToyPour-v0", "--env-module", "sst_toy_env", "--output", str(other))
    for argv, message in [
        # (a seed of 2**32 gave seed 0's jobs: derive_seed splits it into 32-bit words)
        (("--seed", str(2**32)), "--seed must be at least 0 and below 2**32"),
        # four toy cups of two demonstrations: six of the others' for each, beyond 2 iterations
        # (named once the catalogue is read, before the shape space is fitted)
        (("--cross-demonstrations", "--iterations", "2"), "--cross-demonstrations: cross_demonstrations gives an "
                                                          "object 6 executions of the other objects' demonstrations"),
    ]:
        proc = refused(*toy, *argv)
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert not other.exists()
    replaced = run(*common, "--overwrite", "--iterations", "1")
    assert replaced["rows"] == len(Dataset.load(output)) == 2 * 2 + 2 * 1
    # overwritten in a given shape space, the old run's space beside the dataset goes
    given = tmp_path / "given_space.pt"
    given.write_bytes((tmp_path / "data_shape_space.pt").read_bytes())
    in_given = run(*common, "--overwrite", "--iterations", "1", "--shape-space", str(given))
    assert in_given["shape_space"] == str(given) and not (tmp_path / "data_shape_space.pt").exists()
    # so it does in a new run (no --overwrite) where only the old dataset was removed
    run(*common, "--iterations", "1", "--overwrite")
    assert (tmp_path / "data_shape_space.pt").is_file()
    output.unlink()
    anew = run(*common, "--iterations", "1", "--shape-space", str(given))
    assert anew["shape_space"] == str(given) and not (tmp_path / "data_shape_space.pt").exists()


def test_collect_quick_on_pour(quick_pour_collection) -> None:
    from sst_torch.acquisition import Dataset

    path, summary = quick_pour_collection  # (`collect.py --task pour --quick`, shared with test_transfer.py)
    data = Dataset.load(path)
    # 2 cups x (a left and a right demonstration + 3 UCB executions), all simulated
    assert summary["rows"] == summary["executed"] == len(data) == 2 * (2 + 3)
    assert data.source == ["demo"] * 4 + ["ucb"] * 6
    assert torch.isfinite(data.cost).all() and ((data.cost >= 0) & (data.cost <= 1)).all()  # fractions spilled
    # the demonstrations pour on other reset seeds too (worst 0.125 over 10 seeds in
    # results/demo_robustness_pour.json; a random control spills about 0.8)
    assert all(c <= 0.2 for c, s in zip(data.cost.tolist(), data.source) if s == "demo")


def test_collect_passes_the_cost_model_flags(tmp_path: Path, refused) -> None:
    from sst_torch.acquisition import Dataset
    from sst_torch.cost_model import CostModel

    output = tmp_path / "data.pt"
    common = ("--env-id", "sst_test/ToyPour-v0", "--env-module", "sst_toy_env", "--quick", "--output", str(output),
              "--iterations", "1")
    bad = refused(*common, "--control-nu", "3")
    assert bad.returncode != 0 and "control_nu=3.0 is not a Matern smoothness" in bad.stderr, bad.stderr[-2000:]
    assert not output.exists()  # checked before anything ran
    (tmp_path / "notes.txt").write_text("not a shape space")
    for space, message in ((tmp_path / "none.pt", "--shape-space '{}': [Errno 2] No such file or directory"),
                           (tmp_path / "notes.txt", "--shape-space '{}': {} is not a saved shape space")):
        message = message.format(space, space)
        bad = refused(*common, "--shape-space", str(space))  # (a traceback after the catalogue was read)
        assert bad.returncode != 0 and message in bad.stderr and "Traceback" not in bad.stderr, bad.stderr[-2000:]
    # every flag at a value other than its default, so that a flag the script dropped fails
    run(*common, "--warm-start", "--control-nu", "1.5", "--prior-mean", "worst", "--psi-features", "direction")
    stored = Dataset.load(output).config["collection"]["cost_model"]
    assert stored["warm_start"] is True and stored["control_nu"] == 1.5
    assert stored["prior_mean"] == "worst" and stored["psi_features"] == "direction"
    model = CostModel.load(tmp_path / "data_cost_model.pt")
    assert model.config.warm_start and model.config.control_nu == 1.5
    assert model.config.prior_mean == "worst" and model.config.psi_features == "direction"
    # a resume with other cost-model flags is refused: its fits would not continue these
    proc = refused(*common, "--resume")
    assert proc.returncode != 0 and "resume: " in proc.stderr and "warm_start" in proc.stderr, proc.stderr[-2000:]
