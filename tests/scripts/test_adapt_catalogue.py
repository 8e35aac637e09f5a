"""``scripts/adapt_catalogue.py``: transfer and adaptation tabulated over the catalogue (``--quick``)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_adapt_catalogue_quick_tabulates_each_objects_transfer(tmp_path: Path, run_script, script_module,
                                                              quick_pour_collection, capsys) -> None:
    from envs.demos import BOUNDS
    from sst_torch.acquisition import Dataset

    source, _ = quick_pour_collection
    out = tmp_path / "adapt.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "adapt_catalogue.py"), "--task", "pour", "--dataset", str(source),
         "--quick", "--json", str(out), "--cache-dir", str(tmp_path / "runs"), "--no-progress"],
        cwd=ROOT, timeout=300, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(out.read_text())
    # --quick: the first catalogue cup outside the collection's policy cups, 2 trials, 1 execution
    policy = Dataset.load(source).config["objects"]
    (name,) = report["objects"]
    assert name not in policy and report["adapt"] == 2 and report["executions"] == 1
    assert report["success_bound"] == BOUNDS["pour"] == 0.1
    # each cell is the object's transfer report, summarised
    full = json.loads((tmp_path / "adapt" / f"{name}.json").read_text())
    row = report["objects"][name]
    for method in ("SST", "SST adapted", "R"):
        costs = full["methods"][method]["costs"]
        assert row[method]["executions"] == len(costs) == 1
        assert row[method]["mean_cost"] == pytest.approx(costs[0])
        assert row[method]["successes"] == int(costs[0] <= 0.1)
    warp = [c for m, r in full["methods"].items() if m.startswith("WARP ") for c in r["costs"]]
    assert row["WARP"]["executions"] == len(warp) == 2 and row["WARP"]["mean_cost"] == pytest.approx(sum(warp) / 2)
    assert row["trials"]["cost"] == full["adaptation"]["cost"] and len(row["trials"]["cost"]) == 2
    assert row["trials"]["best_index"] == full["adaptation"]["best_index"]
    assert report["mean_cost"]["SST adapted"] == pytest.approx(row["SST adapted"]["mean_cost"])
    assert "| object | SST | SST adapted | WARP | R | demonstrations |" in proc.stdout
    assert report["provenance"]["versions"]["botorch"] and report["hyperparameters"] == "refit"
    assert report["resumed"] == [] and name in json.loads((tmp_path / "adapt" / "progress.json").read_text())["objects"]
    # a rerun with the same settings resumes (the object is not transferred again); another setting runs it
    main = script_module("adapt_catalogue").main
    argv = ["--task", "pour", "--dataset", str(source), "--quick", "--json", str(out),
            "--cache-dir", str(tmp_path / "runs"), "--no-progress"]
    again = main(argv + ["--workers", "1"])  # (how it runs is not a setting)
    assert again["resumed"] == [name] and again["objects"] == report["objects"]
    commit = report["provenance"]["commit"]
    assert again["resumed_commits"] == {name: commit} and "not this run's" not in capsys.readouterr().out
    # a record made at another commit still resumes, and says so
    progress_path = tmp_path / "adapt" / "progress.json"
    record = json.loads(progress_path.read_text())
    record["objects"][name]["commit"] = "0123abc"
    progress_path.write_text(json.dumps(record))
    assert main(argv)["resumed_commits"] == {name: "0123abc"}
    assert f"at commit 0123abc, not this run's {commit}" in capsys.readouterr().out
    assert main(argv + ["--recommend", "observed"])["resumed"] == []
    assert main(argv + ["--recommend", "observed"])["resumed"] == [name]
    # a report that is not the one the record was made with (another run's, stopped before it
    # recorded its own) is not resumed from: the object runs again, and its report is rewritten
    report_path = tmp_path / "adapt" / f"{name}.json"
    report_path.write_text(json.dumps({**full, "object": "another run's"}))
    assert main(argv + ["--recommend", "observed"])["resumed"] == []
    assert json.loads(report_path.read_text())["object"] == name
    # a record made before reports were hashed resumes while the report is there
    record = json.loads(progress_path.read_text())
    del record["objects"][name]["report"]
    progress_path.write_text(json.dumps(record))
    assert main(argv + ["--recommend", "observed"])["resumed"] == [name]

    # --sequential: each object starts from the collection adapted on the one before it; on
    # the same cache the first object's row is the independent run's
    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids)

    env = gym.make("sst/Pour-v1")
    second = next(o for o in env.unwrapped.objects if o not in policy and o != name)  # (the next cup outside)
    env.close()
    seq = tmp_path / "seq.json"
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "adapt_catalogue.py"), "--task", "pour", "--dataset", str(source),
         "--quick", "--sequential", "--objects", f"{name},{second}", "--json", str(seq),
         "--cache-dir", str(tmp_path / "runs"), "--no-progress"],
        cwd=ROOT, timeout=300, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    chained = json.loads(seq.read_text())
    assert chained["sequential"] and chained["order"] == [name, second] and not report["sequential"]
    assert chained["objects"][name] == row
    first = tmp_path / "seq" / f"{name}_collection.pt"
    assert chained["started_from"] == {name: str(source), second: str(first)}
    assert chained["adapted_on"] == {name: [], second: [name]} and report["adapted_on"] is None
    chained_report = json.loads((tmp_path / "seq" / f"{second}.json").read_text())
    assert chained_report["dataset"] == str(first)
    # R stays the regression on the policy cups' demonstrations (the first cup's trials are none)
    assert chained_report["baselines"]["R"]["objects"] == full["baselines"]["R"]["objects"] == policy
    assert not any(note.startswith("R:") for note in chained_report["baselines"]["notes"])
    data = Dataset.load(tmp_path / "seq" / f"{second}_collection.pt")
    assert len(data) == len(Dataset.load(source)) + 4 and data.objects[-4:] == [name] * 2 + [second] * 2
    assert [a["object"] for a in data.config["adaptations"]] == [name, second]
    # without --json the adapted collections live in a scratch folder, removed at the end:
    # the report names no path that is gone (the simulations: the run above's cache)
    scratch = script_module("adapt_catalogue").main(
        ["--task", "pour", "--dataset", str(source), "--quick", "--sequential", "--objects", f"{name},{second}",
         "--cache-dir", str(tmp_path / "runs"), "--no-progress"])
    assert scratch["started_from"] == {name: str(source), second: None}
    assert scratch["adapted_on"] == chained["adapted_on"] and scratch["objects"] == chained["objects"]
    # --sequential resumes too, and an object whose adapted collection is gone runs again
    argv = ["--task", "pour", "--dataset", str(source), "--quick", "--sequential", "--objects", f"{name},{second}",
            "--json", str(seq), "--cache-dir", str(tmp_path / "runs"), "--no-progress"]
    assert main(argv)["resumed"] == [name, second]
    (tmp_path / "seq" / f"{second}_collection.pt").unlink()
    again = main(argv)
    assert again["resumed"] == [name] and again["objects"] == chained["objects"]
    assert (tmp_path / "seq" / f"{second}_collection.pt").is_file() and main(argv + ["--no-resume"])["resumed"] == []
    # an adapted collection that another run rewrote (one with other settings, say, stopped
    # after transfer.py saved it) is not resumed from: its object runs again
    Dataset.load(source).save(first)
    rerun = main(argv)
    assert name not in rerun["resumed"] and rerun["objects"] == chained["objects"]
    assert len(Dataset.load(first)) == len(Dataset.load(source)) + 2
    # a progress record it did not write is named, before anything runs
    (tmp_path / "bad").mkdir()
    (tmp_path / "bad" / "progress.json").write_text('{"objects": []}')
    with pytest.raises(SystemExit, match=r"bad/progress.json is not the record this script writes .*--no-resume"):
        main(["--task", "pour", "--dataset", str(source), "--quick", "--json", str(tmp_path / "bad.json")])

    # bad input: named, before anything is simulated
    cases = [
        ([], "--dataset is required"),
        (["--dataset", str(source), "--adapt", "0"], "--adapt must be at least 1"),
        (["--dataset", str(source), "--task", "stir"], "--task 'stir' is unknown"),
        (["--dataset", str(tmp_path / "none.pt")], f"--dataset '{tmp_path / 'none.pt'}': no such file; give the dataset"),
        (["--dataset", str(source), "--objects", "cup_tulip,cup_nope"], "['cup_nope'] are not in the catalogue"),
        (["--dataset", str(source), "--objects", "cup_tulip,cup_tulip"], "lists 'cup_tulip' twice"),
        (["--dataset", str(source), "--task", "scoop"], "was collected on sst/Pour-v1"),
        (["--dataset", str(source), "--proposals", "grid"], "--proposals 'grid' is unknown"),
        (["--dataset", str(source), "--recommend", "best"], "--recommend 'best' is unknown"),
        (["--dataset", str(source), "--hyperparameters", "fixed"], "--hyperparameters 'fixed' is unknown"),
        (["--dataset", str(source), "--json", str(tmp_path / "table")], f"--json {tmp_path / 'table'} has no suffix"),
    ]
    for argv, message in cases:
        proc = run_script("adapt_catalogue", *argv)
        assert proc.returncode != 0 and message in proc.stderr, (argv, proc.stderr[-2000:])
    assert not (tmp_path / "table").exists()
