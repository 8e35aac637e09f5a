"""scripts/bench_sim.py --quick runs in a subprocess and reports its figures."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_bench_sim_quick_writes_json(tmp_path):
    out = tmp_path / "bench.json"
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_sim.py"), "--task", "scoop", "--quick",
         "--json", str(out)],
        check=True, cwd=ROOT, timeout=300,
    )
    result = json.loads(out.read_text())
    assert set(result["provenance"]) >= {"commit", "machine", "cpu", "cpu_count", "versions"}  # (what it ran on)
    assert result["task"] == "scoop" and result["quick"] is True
    # --quick sets 3 timed episodes and 5 create/reset/close cycles.
    assert result["episodes"] == 3 and result["rss_cycles"] == 5
    for key in ("episode_s", "episode_s_mean", "episodes_per_s_1_worker", "episodes_per_s_2_workers"):
        assert math.isfinite(result[key]) and result[key] > 0
    # The speed-up is defined as the 2-worker throughput over the 1-worker one.
    assert result["parallel_speedup"] == pytest.approx(
        result["episodes_per_s_2_workers"] / result["episodes_per_s_1_worker"], rel=1e-12
    )
    # Memory growth over 5 cycles: finite and bounded. A fresh process's first scoop
    # cycles still allocate (about 20 MB measured, then about 0 per further 5 cycles), so
    # this is no leak check; tests/envs/test_env_api.py checks 20 cycles after warm-up.
    assert math.isfinite(result["rss_growth_mb"]) and result["rss_growth_mb"] < 100.0
    assert result["rss_resets"] == 10 and math.isfinite(result["rss_growth_resets_mb"])


def test_bench_sim_refuses_bad_counts_before_any_episode(tmp_path, run_script):
    out = tmp_path / "bench.json"
    out.write_text('{"kept": true}\n')
    cases = [
        (["--episodes", "0"], "--episodes must be at least 1; got 0"),
        (["--parallel-episodes", "0"], "--parallel-episodes must be at least 1; got 0"),
        (["--rss-resets", "-1"], "--rss-resets must be at least 0; got -1"),
        (["--rss-cycles", "-1"], "--rss-cycles must be at least 0; got -1"),
        (["--seed", "-1"], "--seed must be at least 0 and below 2**32 (numpy's seed range); got -1"),
        (["--task", "pur"], "--task 'pur' is unknown"),
    ]
    for argv, message in cases:
        proc = run_script("bench_sim", *argv, "--json", str(out))
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
        assert proc.stdout == ""  # no result was printed
        assert out.read_text() == '{"kept": true}\n'
