"""scripts/draw_spatulas.py: resuming keeps the draw order and simulates nothing twice."""

from __future__ import annotations

import json
from dataclasses import asdict

import numpy as np
import pytest

from envs.objects.spatulas import random_spatula_params


@pytest.fixture
def draw(run_script):
    """``scripts/draw_spatulas.py args...``, run in this process."""
    return lambda *args: run_script("draw_spatulas", *args)


def test_resume_continues_the_recorded_draws_without_simulating(tmp_path, draw):
    rng = np.random.default_rng(7)
    params = [asdict(random_spatula_params(rng)) for _ in range(2)]
    recorded = {
        "seed": 7,
        "count": 1,
        "draws": [
            {"index": 0, "params": params[0], "admitted": False, "reason": "recorded"},
            {"index": 1, "params": params[1], "admitted": True, "psi": [0.0] * 6, "cost": 0.01, "success_rate": 0.6},
        ],
    }
    path = tmp_path / "draws.json"
    path.write_text(json.dumps(recorded))
    done = draw("--seed", "7", "--count", "1", "--json", str(path), "--resume")
    assert done.returncode == 0, done.stderr
    # the count was already reached: the recorded draws stand, nothing was simulated
    assert json.loads(done.stdout.strip().splitlines()[-1]) == {"draws": 2, "admitted": [1]}
    assert json.loads(path.read_text()) == recorded
    # a recorded draw that this seed does not draw here (other code) is refused, the file kept
    recorded["draws"][1]["params"] = {**params[1], "head_width": params[1]["head_width"] + 1e-3}
    path.write_text(json.dumps(recorded))
    before = path.read_bytes()
    other = draw("--seed", "7", "--count", "1", "--json", str(path), "--resume")
    assert other.returncode != 0 and "draw 1 in" in other.stderr and "has other parameters than --seed 7" in other.stderr
    assert path.read_bytes() == before


def test_bad_input_is_refused(tmp_path, draw):
    path = tmp_path / "draws.json"
    path.write_text(json.dumps({"seed": 1, "count": 1, "draws": []}))
    wrong_seed = draw("--seed", "2", "--json", str(path), "--resume")
    assert wrong_seed.returncode != 0 and "--seed 2" in wrong_seed.stderr
    zero = draw("--count", "0", "--json", str(path))
    assert zero.returncode != 0 and "--count must be at least 1" in zero.stderr
    negative = draw("--seed", "-1", "--json", str(tmp_path / "new.json"))
    assert negative.returncode != 0 and "--seed must be at least 0; got -1" in negative.stderr
    # a file of another script, or not JSON, is named (they were a KeyError / a traceback)
    for content, message in [({"seed": 1}, 'holds no "draws" list'), ("{not json", "cannot read")]:
        path.write_text(content if isinstance(content, str) else json.dumps(content))
        proc = draw("--seed", "1", "--json", str(path), "--resume")
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]


def test_an_existing_output_is_kept_unless_resumed_or_overwritten(tmp_path, draw):
    path = tmp_path / "draws.json"
    path.write_text(json.dumps({"seed": 1, "count": 1, "draws": [{"index": 0, "admitted": False, "reason": "old"}]}))
    before = path.read_bytes()
    fresh = draw("--seed", "1", "--json", str(path))  # would have replaced the file at its first draw
    assert fresh.returncode != 0 and "exists; add --resume to continue its draws, --overwrite" in fresh.stderr
    both = draw("--seed", "1", "--json", str(path), "--resume", "--overwrite")
    assert both.returncode != 0 and "give one of them, not both" in both.stderr
    assert "draw 0" not in fresh.stdout + both.stdout  # nothing was simulated
    assert path.read_bytes() == before
