"""scripts/bench_cost_model.py runs in a subprocess (--quick) and writes its JSON."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_bench_cost_model_quick_writes_json(tmp_path, script_module):
    out = tmp_path / "bench.json"
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_cost_model.py"), "--quick", "--json", str(out)],
        check=True, cwd=ROOT, timeout=300,
    )
    result = json.loads(out.read_text())
    assert set(result["provenance"]) >= {"commit", "machine", "cpu", "cpu_count", "versions"}  # (what it ran on)
    for key in ("warm_refit_s", "cold_refit_s"):
        assert result[key] > 0
    n = 30 + 2 * 4  # --quick: 30 starting points, 2 rounds of 4
    assert result["points"] == n
    # The speed-up is defined as the cold refit time over the warm one.
    assert result["speedup"] == pytest.approx(result["cold_refit_s"] / result["warm_refit_s"], rel=1e-12)

    # The scale of the synthetic cost (in [0, 1), mostly near 1): the held-out RMSE of
    # the best constant predictor, the training mean. The script predicts the 200 points
    # after the first n. A model in the wrong units (standardised, or the variance) is
    # off by ~0.8; with only 38 points in 11 inputs the GP barely beats the constant
    # (cold 0.170, warm 0.200 against 0.196 at seed 0), hence the 10% allowance.
    _, _, cost = script_module("bench_cost_model").synthetic(n + 200, 0)
    constant_rmse = float((cost[n:] - cost[:n].mean()).pow(2).mean().sqrt())
    assert 0.1 < constant_rmse < 0.3
    for key in ("warm_rmse", "cold_rmse"):
        assert 0 < result[key] < 1.1 * constant_rmse
    # Warm start only changes where the hyperparameter search starts. On 38 points it
    # can stay in a slightly worse likelihood basin (1.18x cold at seed 0, up to 1.28x
    # on seeds 1-3; equal from 60 points on), so 1.5x cold, not equality.
    assert result["warm_rmse"] < 1.5 * result["cold_rmse"]

    # The prediction timing (--quick: 512 candidates): predict's marginals are the
    # posterior's, so the two differ by rounding only.
    assert result["predict_512_s"] > 0 and result["posterior_512_s"] > 0
    assert result["predict_speedup"] == pytest.approx(result["posterior_512_s"] / result["predict_512_s"], rel=1e-12)
    assert 0 <= result["predict_max_abs_difference"] < 1e-7


def test_bench_cost_model_refuses_counts_below_one_before_fitting(tmp_path, run_script):
    out = tmp_path / "bench.json"
    out.write_text('{"kept": true}\n')
    for flag in ("--rounds", "--add", "--start", "--candidates", "--repeats"):
        proc = run_script("bench_cost_model", flag, "0", "--json", str(out))
        assert proc.returncode != 0 and f"{flag} must be at least 1; got 0" in proc.stderr, proc.stderr[-2000:]
        assert proc.stdout == ""  # nothing was fitted or printed
        assert out.read_text() == '{"kept": true}\n'
