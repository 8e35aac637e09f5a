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


def test_make_demos_checks_names_and_protects_the_stored_file(run_script) -> None:
    stored = (ROOT / "envs" / "data" / "scoop_demos.json").read_bytes()
    cases = [
        (["--task", "scoop", "--objects", "spatula_wide"], "--objects without --update would rewrite"),
        (["--task", "scoop", "--objects", "spatula_wid", "--update"], "unknown object 'spatula_wid'"),
        (["--task", "scop"], "--task 'scop' is unknown"),
        # a repeated name searched the same spatula twice
        (["--task", "scoop", "--objects", "spatula_wide,spatula_wide", "--update"], "--objects lists 'spatula_wide' twice"),
        # a name of the other family (it was a traceback from gym.make)
        (["--task", "pour", "--objects", "spatula_turner", "--update"], "--objects 'spatula_turner' for --task pour:"),
    ]
    for argv, message in cases:  # each stops before the first simulation
        proc = run_script("make_demos", *argv)
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert (ROOT / "envs" / "data" / "scoop_demos.json").read_bytes() == stored


SCRIPT = ROOT / "scripts" / "make_demos.py"

#: Runs make_demos.py with envs.demos.find_pour_demo replaced (argv: the script's flags),
#: so that a run whose every search fails, or only some, takes seconds, not a search.
#: The replacement finds, for the cups in FOUND, the stored demonstration the real search
#: found and verified (envs/data/pour_demos.json), and none for the others.
PATCHED_RUN = """
import runpy, sys
sys.path.insert(0, {scripts!r})
from envs import demos
from envs.errors import DemoSearchError

STORED = demos.load_demos("pour")

def find_pour_demo(env, name, side, *, seeds=(0, 1), bound=0.1):
    if name in {found!r}:
        (record,) = [d for d in STORED[name] if d["label"] == side]
        return {{k: v for k, v in record.items() if k != "verify_seeds"}}
    raise DemoSearchError(f"test: no {{side}} pour of {{name}}")

demos.find_pour_demo = find_pour_demo
sys.argv = [{script!r}, *sys.argv[1:]]
runpy.run_path({script!r}, run_name="__main__")
"""


def _run_patched(argv: list[str], found: list[str]) -> subprocess.CompletedProcess:
    code = PATCHED_RUN.format(scripts=str(ROOT / "scripts"), script=str(SCRIPT), found=found)
    return subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=300, cwd=ROOT)


def test_make_demos_refuses_counts_below_one_before_anything_runs(tmp_path: Path, run_script) -> None:
    stored = (ROOT / "envs" / "data" / "pour_demos.json").read_bytes()
    out = tmp_path / "pour.json"
    out.write_bytes(stored)
    cases = [
        (["--num-seeds", "0"], "--num-seeds must be at least 1; got 0"),
        (["--cem-iterations", "0"], "--cem-iterations must be at least 1; got 0"),
        (["--cem-population", "-1"], "--cem-population must be at least 2; got -1"),
        (["--seed", "-1"], "--seed must be at least 0 and below 2**32 (numpy's seed range); got -1"),
    ]
    for argv, message in cases:
        proc = run_script("make_demos", "--task", "pour", *argv, "--out", str(out))
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
        assert out.read_bytes() == stored
    # without --out the target is the package's own file, which used to be emptied
    proc = run_script("make_demos", "--task", "pour", "--num-seeds", "0")
    assert proc.returncode != 0 and "--num-seeds must be at least 1; got 0" in proc.stderr, proc.stderr[-2000:]
    assert (ROOT / "envs" / "data" / "pour_demos.json").read_bytes() == stored


def test_make_demos_writes_nothing_when_every_object_fails(tmp_path: Path) -> None:
    stored = (ROOT / "envs" / "data" / "pour_demos.json").read_bytes()
    out = tmp_path / "pour.json"
    out.write_bytes(stored)
    for update in ([], ["--update"]):  # --update would drop the old demos of these cups
        proc = _run_patched(["--task", "pour", "--objects", "cup_mug,cup_bowl", *update, "--out", str(out)], found=[])
        assert proc.returncode != 0, proc.stderr[-2000:]
        assert "every requested object failed (cup_mug, cup_bowl" in proc.stderr, proc.stderr[-2000:]
        assert "nothing was written" in proc.stderr
        assert "FAILED cup_mug: test: no left pour of cup_mug" in proc.stdout
        assert out.read_bytes() == stored


def test_make_demos_writes_the_found_and_lists_the_failed_when_some_fail(tmp_path: Path) -> None:
    out = tmp_path / "pour.json"
    proc = _run_patched(["--task", "pour", "--objects", "cup_mug,cup_bowl", "--out", str(out)], found=["cup_mug"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    made = json.loads(out.read_text())
    assert list(made["demos"]) == ["cup_mug"] and [d["label"] for d in made["demos"]["cup_mug"]] == ["left", "right"]
    stored = json.loads((ROOT / "envs" / "data" / "pour_demos.json").read_text())["demos"]["cup_mug"]
    assert [d["psi"] for d in made["demos"]["cup_mug"]] == [d["psi"] for d in stored]  # (what the search found)
    assert made["failed"] == {"cup_bowl": ["test: no left pour of cup_bowl", "test: no right pour of cup_bowl"]}
    # said once more at the end: a full rebuild drops a failed object's stored demonstrations
    assert f"WARNING: 1 object(s) have no demonstration in {out} now: ['cup_bowl']" in proc.stdout
    assert "--objects cup_bowl --update" in proc.stdout


def test_make_demos_update_checks_the_existing_file_before_searching(tmp_path: Path, run_script) -> None:
    pour = (ROOT / "envs" / "data" / "pour_demos.json").read_bytes()
    cases = [
        (json.dumps({"task": "scoop", "frame": "object frame"}).encode(), 'is not a demo file (no "demos" object)'),
        (pour, "holds demonstrations of task 'pour', not --task 'scoop'"),
        (b"{not json", "cannot read"),
    ]
    for i, (content, message) in enumerate(cases):
        path = tmp_path / f"existing_{i}.json"
        path.write_bytes(content)
        # a scoop search takes minutes: the refusal has to come before it (and the timeout)
        argv = ["--task", "scoop", "--objects", "spatula_wide", "--update", "--out", str(path)]
        proc = run_script("make_demos", *argv)
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
        assert "spatula_wide" not in proc.stdout  # no object was searched
        assert path.read_bytes() == content


def test_make_demos_update_keeps_a_verified_demo_whose_new_search_fails(script_module, capsys) -> None:
    make_demos = script_module("make_demos")
    left = {"label": "left", "psi": [1.0] * 6, "cost": 0.0}
    right = {"label": "right", "psi": [2.0] * 6, "cost": 0.05}
    old = {
        "task": "pour", "verification_seeds": [0, 1],
        "demos": {"cup_jar": [left, right], "cup_mug": [left]}, "failed": {"cup_old": ["x"]},
    }
    new_left = {"label": "left", "psi": [3.0] * 6, "cost": 0.0, "verify_seeds": [5, 6]}
    # cup_jar: left found anew, right failed; cup_tulip: both failed, nothing old
    result = {"cup_jar": [new_left]}
    failures = {"cup_jar": ["no right pour"], "cup_tulip": ["no left pour", "no right pour"]}
    merged, failed = make_demos.merge_update(old, result, failures, ["cup_jar", "cup_tulip"])
    # the verified right pour survives the failed search, with the seeds it was verified on
    assert merged["cup_jar"] == [new_left, {**right, "verify_seeds": [0, 1]}]
    assert merged["cup_mug"] == [{**left, "verify_seeds": [0, 1]}]  # untouched object, provenance kept
    assert "cup_tulip" not in merged
    assert failed == {"cup_old": ["x"], **failures}
    assert "cup_jar: kept the old right demonstration (its new search failed)" in capsys.readouterr().out


def test_make_demos_full_rebuild_keeps_the_keys_it_does_not_write(tmp_path: Path) -> None:
    out = tmp_path / "pour.json"
    stored = json.loads((ROOT / "envs" / "data" / "pour_demos.json").read_text())
    out.write_text(json.dumps({**stored, "retired": ["cup_old"], "retired_note": "why cup_old left"}))
    proc = _run_patched(["--task", "pour", "--objects", "cup_mug", "--out", str(out)], found=["cup_mug"])
    assert proc.returncode == 0, proc.stderr[-2000:]
    made = json.loads(out.read_text())
    assert made["retired"] == ["cup_old"] and made["retired_note"] == "why cup_old left"  # (were dropped)
    assert list(made["demos"]) == ["cup_mug"]  # without --update, only this run's demonstrations
    # a file of another task is replaced, none of its keys kept
    out.write_text(json.dumps({"task": "scoop", "demos": {}, "retired_note": "a spatula's"}))
    proc = _run_patched(["--task", "pour", "--objects", "cup_mug", "--out", str(out)], found=["cup_mug"])
    assert proc.returncode == 0 and "retired_note" not in json.loads(out.read_text())
