"""scripts/transfer_grid.py runs in a subprocess and writes its JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_transfer_grid_writes_json(tmp_path):
    out = tmp_path / "grid.json"
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "transfer_grid.py"), "--task", "scoop",
         "--objects", "spatula_pancake,spatula_long,spatula_mini", "--json", str(out)],
        check=True, cwd=ROOT, timeout=300,
    )
    result = json.loads(out.read_text())
    assert set(result["provenance"]) >= {"commit", "machine", "cpu", "cpu_count", "versions"}  # (what it ran on)
    # spatula_mini (retired from the catalogue) has no demonstration: a target, not a source.
    assert result["objects"] == ["spatula_pancake", "spatula_long"]
    assert result["targets"] == ["spatula_pancake", "spatula_long", "spatula_mini"]
    assert len(result["cost"]) == 2 and len(result["cost"][0]) == 3
    # The statistics, recomputed from the matrix (stored rounded to 4 decimals); no
    # execution was flagged anomalous, so none is left out of them.
    assert result["anomalous"] == []
    cost = np.array(result["cost"])
    same = np.array([[s == t for t in result["targets"]] for s in result["objects"]])
    assert same.sum() == 2  # each source is also a target
    off = cost[~same]
    assert result["diagonal_mean"] == pytest.approx(cost[same].mean(), abs=1e-4)
    assert result["off_diagonal_mean"] == pytest.approx(off.mean(), abs=1e-4)
    assert result["off_diagonal_min"] == pytest.approx(off.min(), abs=1e-4)
    assert result["off_diagonal_max"] == pytest.approx(off.max(), abs=1e-4)
    assert result["off_diagonal_std"] == pytest.approx(off.std(), abs=1e-4)
    # Scooping's target is half the cost of leaving the patty on the table.
    assert 0 < result["leave_on_table_cost"]
    assert result["target"] == 0.5 * result["leave_on_table_cost"]
    assert result["meets_target"] == (result["off_diagonal_mean"] >= result["target"])
    # Each demonstration works on its own object; shape must matter, so transferring it
    # unchanged to another object costs more on average.
    assert result["diagonal_mean"] <= 0.05
    assert result["diagonal_mean"] < result["off_diagonal_mean"]


@pytest.mark.parametrize(
    "argv, message",
    [
        # one object has no off-diagonal pair (its JSON held a bare NaN and a "false" verdict)
        (["--objects", "cup_jar"], "--objects 'cup_jar' / --label 'left': a transfer grid needs at least 2 objects"),
        (["--objects", "cup_jar,spatula_turner"], "--objects 'cup_jar,spatula_turner' / --label 'left':"),
        (["--objects", "cup_jar,cup_nope"], "cup_nope"),
        (["--objects", "cup_jar,cup_bowl", "--label", "bogus"], "--label 'bogus'"),
        (["--seed", "-1"], "--seed must be at least 0"),
        # a repeated name gave the grid the same object's row twice
        (["--objects", "cup_jar,cup_bowl,cup_jar"], "--objects lists 'cup_jar' twice"),
        (["--objects", ","], "--objects ',' names nothing"),
    ],
)
def test_bad_arguments_exit_naming_the_flag(tmp_path, argv, message, run_script):
    out = tmp_path / "grid.json"
    proc = run_script("transfer_grid", "--task", "pour", "--json", str(out), *argv)
    assert proc.returncode != 0 and message in proc.stderr and "Traceback" not in proc.stderr, proc.stderr[-2000:]
    assert not out.exists()
