"""scripts/bench_cost_model.py runs in a subprocess (--quick) and writes its JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_bench_cost_model_quick_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_cost_model.py"), "--quick", "--json", str(out)],
        check=True, cwd=ROOT, timeout=300,
    )
    result = json.loads(out.read_text())
    for key in ("warm_refit_s", "cold_refit_s", "speedup", "warm_rmse", "cold_rmse"):
        assert result[key] > 0
    assert result["points"] == 30 + 2 * 4
