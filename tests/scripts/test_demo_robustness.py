"""``scripts/demo_robustness.py --quick`` in a subprocess: every row and the JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_demo_robustness_quick_on_scoop(tmp_path: Path) -> None:
    out_path = tmp_path / "robust.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "demo_robustness.py"), "--task", "scoop", "--quick",
         "--json", str(out_path)],
        check=False, capture_output=True, text=True, timeout=300, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out_path.read_text())
    assert result["seeds"] == [1000, 1001] and len(result["demos"]) == 2
    for key, row in result["demos"].items():
        assert key in proc.stdout and len(row["costs"]) == 2
        assert min(row["costs"]) <= row["mean_cost"] <= row["worst_cost"] == max(row["costs"])
        assert row["success_rate"] == sum(c <= 0.05 for c in row["costs"]) / 2
        assert 0.0 <= row["stored_cost"] <= 0.05 == result["bound"]  # the stored, verified cost


def test_demo_robustness_rejects_unknown_task() -> None:
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "demo_robustness.py"), "--task", "stir"],
        check=False, capture_output=True, text=True, timeout=120, cwd=ROOT,
    )
    assert proc.returncode != 0 and "stir" in proc.stderr
