"""``scripts/demo_robustness.py --quick`` in a subprocess: every row and the JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("first_seed", [None, 1000])
def test_demo_robustness_quick_on_scoop(tmp_path: Path, first_seed: int | None) -> None:
    out_path = tmp_path / "robust.json"
    extra = [] if first_seed is None else ["--first-seed", str(first_seed)]
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "demo_robustness.py"), "--task", "scoop", "--quick",
         "--json", str(out_path), *extra],
        check=False, capture_output=True, text=True, timeout=300, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out_path.read_text())
    assert set(result["provenance"]) >= {"commit", "machine", "cpu", "cpu_count", "versions"}  # (what it ran on)
    # by default, seeds the scoop demonstrations were not chosen or verified on; on their
    # verification seeds (1000-1019) a warning says so
    assert result["seeds"] == ([2000, 2001] if first_seed is None else [1000, 1001]) and len(result["demos"]) == 2
    assert ("was chosen or verified on seeds [1000, 1001]" in proc.stderr) == (first_seed == 1000)
    for key, row in result["demos"].items():
        assert key in proc.stdout and len(row["costs"]) == 2
        assert min(row["costs"]) <= row["mean_cost"] <= row["worst_cost"] == max(row["costs"])
        assert row["success_rate"] == sum(c <= 0.05 for c in row["costs"]) / 2
        assert 0.0 <= row["stored_cost"] <= 0.05 == result["bound"]  # the stored, verified cost


def test_demo_robustness_rejects_unknown_task(run_script) -> None:
    proc = run_script("demo_robustness", "--task", "stir")
    assert proc.returncode != 0 and "--task 'stir' is unknown; use one of ['pour', 'scoop']" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_demo_robustness_rejects_a_negative_first_seed(run_script) -> None:
    proc = run_script("demo_robustness", "--task", "pour", "--quick", "--first-seed", "-3")
    assert proc.returncode != 0 and "--first-seed must be at least 0" in proc.stderr and "Traceback" not in proc.stderr


def test_demo_robustness_checks_the_bound_and_the_last_seed(script_module, monkeypatch) -> None:
    module = script_module("demo_robustness")
    for bound in ("nan", "-1"):  # (each reported a 0 % success rate for every demonstration)
        monkeypatch.setattr("sys.argv", ["demo_robustness", "--bound", bound])
        with pytest.raises(SystemExit, match=f"--bound must be a finite cost of at least 0 .*; got {float(bound)}"):
            module.parse_args()
    # the last seed may be 2**32 - 1 (was refused one seed early), not 2**32
    monkeypatch.setattr("sys.argv", ["demo_robustness", "--num-seeds", "2", "--first-seed", str(2**32 - 2)])
    assert module.parse_args().first_seed == 2**32 - 2
    monkeypatch.setattr("sys.argv", ["demo_robustness", "--num-seeds", "2", "--first-seed", str(2**32 - 1)])
    with pytest.raises(SystemExit, match=r"--first-seed must be at least 0, and its --num-seeds 2 seeds below 2\*\*32"):
        module.parse_args()
