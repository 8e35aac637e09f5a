"""``scripts/bench_cpd.py --quick`` in a subprocess: the JSON has every key, sane values."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

from sst_torch.registration import CPDConfig

ROOT = Path(__file__).resolve().parents[2]

KEYS = {
    "ours_s", "pycpd_s", "speedup", "ours_iters", "pycpd_iters", "ours_nn", "pycpd_nn",
    "batched_per_shape_s", "pycpd_units", "ours_nn_reference", "pycpd_nn_reference", "reference_floor_nn",
    "ours_self_max_w", "pycpd_self_max_w",
}


def test_bench_cpd_quick_writes_json(tmp_path: Path) -> None:
    out_path = tmp_path / "bench.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "bench_cpd.py"), "--quick", "--threads", "1", "--json", str(out_path)],
        capture_output=True, text=True, timeout=300, env=env, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out_path.read_text())
    assert set(result["provenance"]) >= {"commit", "machine", "cpu", "cpu_count", "versions"}  # (what it ran on)
    assert KEYS <= set(result)
    assert result == json.loads(proc.stdout)
    assert "centimetres" in result["pycpd_units"]
    # --threads 1 holds for numpy's BLAS too (pycpd's work), not only for torch
    blas = [p for p in result["thread_pools"] if p["user_api"] == "blas"]
    assert blas and all(p["num_threads"] == 1 for p in blas)
    for key in ("ours_s", "pycpd_s", "batched_per_shape_s"):
        assert result[key] > 0
    assert abs(result["speedup"] - result["pycpd_s"] / result["ours_s"]) < 1e-9
    assert 1 <= result["ours_iters"] <= result["max_iter"] and 1 <= result["pycpd_iters"] <= result["max_iter"]
    # Both registrations actually fit the target: a few mm on cups ~10 cm tall.
    assert 0 < result["ours_nn"] < 0.01 and 0 < result["pycpd_nn"] < 0.01
    # Ours runs pycpd's defaults converted by pycpd_config; a cloud registered onto itself
    # stays in place for both (a missed cm -> m conversion would leave ~0.1 m), and with
    # the library's defaults within the 1 mm bound of tests/sst_torch/test_cpd.py
    # (test_real_shape_registered_onto_itself_is_the_identity).
    default = CPDConfig()
    assert result["ours_config"]["tol"] == 0.0 and result["ours_config"]["tol_abs"] > 0
    assert 0 <= result["ours_self_max_w"] < 1e-3 and 0 <= result["pycpd_self_max_w"] < 1e-3
    # pycpd on the source pre-aligned as ours aligns it solves our problem exactly: at
    # --quick's 300 points the rank-150 kernel is near-exact, so only float32 rounding
    # separates the warps (about 1e-5 m; a wrong conversion moves them by millimetres)
    aligned = result["pycpd_aligned"]
    assert aligned["iters"] == result["ours_iters"] and 0 <= aligned["ours_gap_max"] < 1e-4
    defaults = result["ours_defaults"]
    assert (defaults["beta"], defaults["lambda"], defaults["tol"]) == (default.beta, default.lambda_, default.tol)
    assert 0 <= defaults["self_max_w"] < 1e-3 and 0 < defaults["nn"] < 0.01
    assert abs(defaults["speedup"] - result["pycpd_s"] / defaults["s"]) < 1e-9
    # --quick: 300 points, 20 iterations, 1 repeat; the batch is 5 cups less the canonical one.
    assert (result["n_points"], result["max_iter"], result["repeats"], result["batch_size"]) == (300, 20, 1, 4)
    assert result["reference_floor_nn"] > 0 and result["ours_nn_reference"] >= 0.5 * result["reference_floor_nn"]
    assert len(result["batched_nn"]) == result["batch_size"] and max(result["batched_nn"]) < 0.01
    # The opt-in refinement: both stages counted, a cloud onto itself still the identity,
    # and its speed-up defined like the headline one.
    refined = result["ours_refined"]
    assert refined["iters"] > defaults["iters"] and 0 <= refined["self_max_w"] < 1e-3
    assert abs(refined["speedup"] - result["pycpd_s"] / refined["s"]) < 1e-9 and 0 < refined["nn"] < 0.01
