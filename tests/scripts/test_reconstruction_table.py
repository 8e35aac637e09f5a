"""``scripts/reconstruction_table.py --quick`` in a subprocess: table and JSON layout."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]


def test_reconstruction_table_quick(tmp_path: Path) -> None:
    out_path = tmp_path / "table.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "reconstruction_table.py"), "--quick", "--threads", "1",
         "--json", str(out_path)],
        capture_output=True, text=True, timeout=300, env=env, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    table = json.loads(out_path.read_text())
    assert table.pop("provenance")["versions"]["torch"]  # (the commit and machine it ran on)
    assert set(table) == {"pca", "autoencoder"}
    for row in table.values():
        assert set(row) == {"6", "8"}
        for mean, std in row.values():
            # Spatulas are ~0.3 m long: a reconstruction is off by millimetres to centimetres.
            assert 0 < mean < 0.05 and math.isfinite(std) and std >= 0
    assert "| pca |" in proc.stdout and "| autoencoder |" in proc.stdout
    assert sorted(p.name for p in tmp_path.iterdir()) == ["table.json"]


def test_reconstruction_table_refuses_bad_sizes_before_any_warp(tmp_path: Path, run_script) -> None:
    script = ["--json", str(tmp_path / "t.json")]
    cases = [
        (["--train-sizes", "5,40"], "PCA with --n-components 5 needs more training spatulas"),
        (["--train-sizes", "6,x"], "--train-sizes '6,x' must be comma-separated ints"),
        (["--train-sizes", "50,6,50"], "--train-sizes '50,6,50' repeats a value"),
        (["--fit-points", "301", "--n-points", "300"], "--fit-points 301 is more than the --n-points 300"),
        (["--n-novel", "1"], "--n-novel must be at least 2; got 1"),  # (the std over them needs two)
    ]
    for argv, message in cases:
        proc = run_script("reconstruction_table", *script, *argv)
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "t.json").exists()
