"""scripts/bench_sim.py --quick runs in a subprocess and reports its figures."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_bench_sim_quick_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_sim.py"), "--task", "scoop", "--quick",
         "--json", str(out)],
        check=True, cwd=ROOT, timeout=300,
    )
    result = json.loads(out.read_text())
    for key in ("episode_s", "parallel_speedup", "rss_growth_mb"):
        assert result[key] > 0 or key == "rss_growth_mb"
    assert result["quick"] is True
