"""``scripts/make_demos.py`` reproduces the stored demonstrations (one cup, in a subprocess)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_make_demos_reproduces_a_stored_pour_demo(tmp_path: Path) -> None:
    out = tmp_path / "pour.json"
    argv = [sys.executable, str(ROOT / "scripts" / "make_demos.py"), "--task", "pour", "--objects", "cup_mug", "--out", str(out)]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    made = json.loads(out.read_text())
    stored = json.loads((ROOT / "envs" / "data" / "pour_demos.json").read_text())
    assert made["failed"] == {} and list(made["demos"]) == ["cup_mug"]
    assert made["verification_seeds"] == stored["verification_seeds"]
    for new, old in zip(made["demos"]["cup_mug"], stored["demos"]["cup_mug"], strict=True):
        assert new["label"] == old["label"]
        assert new["psi"] == pytest.approx(old["psi"], abs=1e-9)
        assert new["cost"] == pytest.approx(old["cost"], abs=1e-9)
        assert new["cost"] <= 0.1


def test_make_demos_checks_names_and_protects_the_stored_file() -> None:
    script = [sys.executable, str(ROOT / "scripts" / "make_demos.py")]
    stored = (ROOT / "envs" / "data" / "scoop_demos.json").read_bytes()
    cases = [
        (["--task", "scoop", "--objects", "spatula_wide"], "--objects without --update would rewrite"),
        (["--task", "scoop", "--objects", "spatula_wid", "--update"], "unknown object 'spatula_wid'"),
        (["--task", "scop"], "--task 'scop' is unknown"),
    ]
    for argv, message in cases:  # each stops before the first simulation
        proc = subprocess.run(script + argv, capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert (ROOT / "envs" / "data" / "scoop_demos.json").read_bytes() == stored
