"""The package's top level: lazy names, and a runner that starts without torch."""

from __future__ import annotations

import subprocess
import sys

import pytest


def test_the_runner_and_its_workers_import_no_torch() -> None:
    # each spawned simulation worker imports sst_torch.runner; torch would add seconds
    # to every worker's start (about 1.7 s on the 2-core CI machine)
    code = "import sys, sst_torch.runner, sst_torch.atomic, sst_torch.errors; print('torch' in sys.modules)"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert proc.stdout.strip() == "False"


def test_top_level_names_resolve_on_first_use() -> None:
    import sst_torch
    from sst_torch import geometry

    assert sst_torch.select_canonical is geometry.select_canonical
    assert sst_torch.summed_distance is geometry.summed_distance
    assert sst_torch.errors.ConfigError.__name__ == "ConfigError"
    assert set(sst_torch.__all__) <= set(dir(sst_torch))
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        sst_torch.nope  # noqa: B018
