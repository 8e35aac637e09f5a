"""``scripts/cpd_settings.py --quick`` in a subprocess: grid rows, the rule, the JSON."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from sst_torch.registration import CPDConfig

ROOT = Path(__file__).resolve().parents[2]


def test_cpd_settings_quick(tmp_path: Path) -> None:
    out_path = tmp_path / "cpd.json"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "cpd_settings.py"), "--quick", "--threads", "1", "--json", str(out_path)],
        check=False, capture_output=True, text=True, timeout=300, env=env, cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads(out_path.read_text())
    assert set(result["provenance"]) >= {"commit", "machine", "cpu", "cpu_count", "versions"}  # (what it ran on)
    rows = result["rows"]
    assert {(r["beta"], r["lambda"]) for r in rows} == {(0.3, 2.0), (0.3, 3.0), (2.0, 2.0), (2.0, 3.0)}
    for row in rows:
        for family in ("cup", "spatula"):
            # Landmark errors and fits are a few mm to a few cm on shapes ~10-40 cm long.
            assert 0 < row[f"{family}_landmark_err"] < 0.1
            assert 0 < row[f"{family}_nn"] < 0.02
            assert row[f"{family}_self_max_w"] >= 0
        # The combined figures are the worst and the mean of the two families.
        assert row["self_max_w"] == max(row["cup_self_max_w"], row["spatula_self_max_w"])
        assert row["landmark_err"] == pytest.approx((row["cup_landmark_err"] + row["spatula_landmark_err"]) / 2)
    by_pair = {(r["beta"], r["lambda"]): r for r in rows}
    # Checked here, not taken from the script's verdict: the published defaults register
    # every generated cup and spatula onto itself as the identity, within the 1 mm of
    # tests/sst_torch/test_cpd.py; the narrow kernel (beta=0.3) folds the thin spatula
    # heads by centimetres, so the check can fail and does discriminate.
    published = by_pair[(2.0, 3.0)]
    assert published["cup_self_max_w"] < 1e-3 and published["spatula_self_max_w"] < 1e-3
    for lam in (2.0, 3.0):
        assert by_pair[(0.3, lam)]["spatula_self_max_w"] > 1e-2
    assert result["identity_met"] == any(r["self_max_w"] < 1e-3 for r in rows)
    # The published defaults pass the identity check and are chosen; CPDConfig uses them.
    default = CPDConfig()
    assert result["published_passes"]
    assert result["chosen"] == {"beta": 2.0, "lambda": 3.0} == {"beta": default.beta, "lambda": default.lambda_}
    assert "| 2.0 | 3.0 **chosen** |" in proc.stdout
