"""scripts/transfer_grid.py runs in a subprocess and writes its JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_transfer_grid_writes_json(tmp_path):
    out = tmp_path / "grid.json"
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "transfer_grid.py"), "--task", "scoop",
         "--objects", "spatula_pancake,spatula_long,spatula_mini", "--json", str(out)],
        check=True, cwd=ROOT, timeout=300,
    )
    result = json.loads(out.read_text())
    # spatula_mini (retired from the catalogue) has no demonstration: a target, not a source.
    assert result["objects"] == ["spatula_pancake", "spatula_long"]
    assert result["targets"] == ["spatula_pancake", "spatula_long", "spatula_mini"]
    assert len(result["cost"]) == 2 and len(result["cost"][0]) == 3
    for key in ("off_diagonal_mean", "diagonal_mean", "leave_on_table_cost", "target", "meets_target"):
        assert key in result
    assert result["diagonal_mean"] <= 0.05
