"""Smoke tests of scripts/reproduce.py (--quick) and of the demo, in subprocesses."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def test_reproduce_quick_writes_every_output(tmp_path, run_script):
    out = tmp_path / "repro"
    summary_path = tmp_path / "scoop.json"
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--task", "scoop", "--quick", "--warm-start",
         "--no-progress", "--workers", "2", "--out", str(out), "--json", str(summary_path)],
        check=True, cwd=ROOT, timeout=600,
    )
    summary = json.loads(summary_path.read_text())
    for key in ("SST-W", "FSST-W", "R-W", "SSTpartial-W"):
        mean, ci = summary[key]
        assert -1.0 <= mean <= 1.0 and ci >= 0.0
        assert summary["n"][key] == 5 * 2  # 5 test objects x 2 executions
    assert summary["task"] == "scoop" and summary["wall_s"] > 0
    # what it ran on; "commit" stays at the top level, as in the committed results
    assert summary["provenance"]["commit"] == summary["commit"] and summary["provenance"]["versions"]["botorch"]
    rows = list(csv.DictReader((out / "executions.csv").open()))
    assert len(rows) == 5 * 5 * 2
    # the summary, recomputed from the CSV by hand: each valid execution's cost minus
    # WARP's mean over its valid executions on the same object (one repetition here)
    valid = [r for r in rows if r["anomaly"] == "0" and r["cost"] != "nan"]
    warp = {}
    for r in valid:
        if r["method"] == "WARP":
            warp.setdefault(r["object"], []).append(float(r["cost"]))
    for method in ("SST", "FSST", "R", "SSTpartial"):
        diffs = [float(r["cost"]) - sum(warp[r["object"]]) / len(warp[r["object"]]) for r in valid if r["method"] == method]
        assert summary[f"{method}-W"][0] == pytest.approx(sum(diffs) / len(diffs), abs=1e-5)
        assert summary["n"][f"{method}-W"] == len(diffs)
    assert {r["method"] for r in rows} == {"WARP", "SST", "FSST", "R", "SSTpartial"}
    assert {r["anomaly"] for r in rows} <= {"0", "1"}
    # the SST model's prediction at every executed control, and its summary in the JSON
    assert all(math.isfinite(float(r["predicted"])) for r in rows)
    check = summary["cost_model_on_test_objects"]
    sst = [r for r in valid if r["method"] == "SST"]
    assert check["SST"]["n"] == len(sst)
    assert check["SST"]["predicted"] == pytest.approx(sum(float(r["predicted"]) for r in sst) / len(sst), abs=1e-5)
    assert -1.0 <= check["all"]["spearman"] <= 1.0  # a number, not NaN: the predictions vary
    flagged = {m: sum(r["anomaly"] == "1" for r in rows if r["method"] == m) for m in {r["method"] for r in rows}}
    assert summary["anomalous_executions"] == {m: n for m, n in sorted(flagged.items()) if n}
    for name in ("table.md", "bars.png", "warp_grid.png", "warp_grid.json", "results.json"):
        assert (out / name).stat().st_size > 0
    assert "SST-W" in (out / "table.md").read_text()
    grid = json.loads((out / "warp_grid.json").read_text())
    assert len(grid) == 12
    # The CSV re-summarised without simulating gives the same table, and the per-object one
    resummed = tmp_path / "resummed.json"
    proc = run_script("reproduce", "--task", "scoop", "--from-csv", str(out / "executions.csv"), "--json", str(resummed))
    assert proc.returncode == 0, proc.stderr[-2000:]
    again = json.loads(resummed.read_text())
    assert again["provenance"]["commit"] == again["commit"]
    for key in ("SST-W", "FSST-W", "R-W", "SSTpartial-W"):
        # the CSV keeps every float exactly (it kept 6 digits, and a rounding tie moved a
        # Spearman figure by 1.4e-5)
        assert again[key] == pytest.approx(summary[key], abs=1e-12)
        assert again["per_object"][key][:2] == pytest.approx(summary["per_object"][key][:2], abs=1e-12)
        assert summary["per_object"][key][2] == 5  # 5 test objects in the one repetition
    for method, figures in check.items():
        assert again["cost_model_on_test_objects"][method] == pytest.approx(figures, abs=1e-12, nan_ok=True)
    # SST's settings chosen on the run's policy spatulas alone (leave one out), from
    # its collection; its simulations go to their own cache, not the run's
    chosen = tmp_path / "select.json"
    run_cache = sorted(p.name for p in (out / "cache").iterdir())
    subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "select_sst.py"), "--run", str(out), "--quick", "--no-progress",
         "--workers", "2", "--success-below", "0.05", "--json", str(chosen)],
        check=True, cwd=ROOT, timeout=600,
    )
    selection = json.loads(chosen.read_text())
    assert selection["provenance"]["commit"] == selection["commit"] and selection["provenance"]["cpu_count"]
    names = ["data_candidates=0,kappa=0.25", "data_candidates=1024,kappa=0.25"]
    assert list(selection["summary"]) == names
    assert selection["best"] == min(names, key=lambda n: selection["summary"][n]["mean_cost"])
    policy = {r["object"] for r in rows}.isdisjoint({f["object"] for f in selection["folds"]})  # no test object
    assert policy and len(selection["folds"]) == 2 * len({f["object"] for f in selection["folds"]}) >= 4
    for fold in selection["folds"]:
        assert len(fold["costs"]) == 2 and fold["repetition"] == 0 and fold["dataset"].endswith("rep0_dataset.pt")
        assert len(set(fold["seeds"])) == 2  # replayable: each execution's reset seed
    for name in names:
        valid = [c for f in selection["folds"] if f["setting"] == name for c, a in zip(f["costs"], f["anomaly"]) if not a]
        assert selection["summary"][name]["mean_cost"] == pytest.approx(sum(valid) / len(valid))
    assert sorted(p.name for p in (out / "cache").iterdir()) == run_cache
    # (two settings that chose the same control share its simulation)
    assert 0 < len(list((out / "select_cache").glob("*.json"))) <= 2 * len(selection["folds"])
    # The SST variant that also scores the data's controls reuses the collection: only
    # SST's and FSST's test executions change, WARP's and R's come from the cache.
    # Into the same --out that needs --overwrite: without it the run is refused, and the
    # first run's outputs are kept.
    dataset = (out / "rep0_dataset.pt").read_bytes()
    variant_argv = [sys.executable, str(ROOT / "scripts" / "reproduce.py"), "--task", "scoop", "--quick", "--warm-start",
                    "--no-progress", "--workers", "2", "--out", str(out), "--data-candidates", "64"]
    first_results = (out / "results.json").read_bytes()
    proc = run_script("reproduce", *variant_argv[2:])  # (refused before any work: in this process)
    assert proc.returncode != 0 and "holds a run with other settings (--data-candidates 0 -> 64)" in proc.stderr
    assert (out / "results.json").read_bytes() == first_results
    # Stopped in the Fig. 3 grid (its grid made to fail; reproduce imports warp_grid when
    # it is loaded): the new executions are written with their settings, and the first
    # run's table is gone.
    stopped = (
        "import runpy, sys\n"
        f"sys.path.insert(0, {str(ROOT / 'scripts')!r})  # (for its `from _cli import ...`)\n"
        "import sst_torch.experiment as experiment\n"
        "def stopped(*args, **kwargs):\n"
        "    raise RuntimeError('stopped in the grid')\n"
        "experiment.warp_grid = stopped\n"
        f"sys.argv = [{str(ROOT / 'scripts' / 'reproduce.py')!r}, *sys.argv[1:]]\n"
        "runpy.run_path(sys.argv[0], run_name='__main__')\n"
    )
    proc = subprocess.run([sys.executable, "-c", stopped, *variant_argv[2:], "--overwrite"], capture_output=True,
                          text=True, cwd=ROOT, timeout=600)
    assert proc.returncode != 0 and "stopped in the grid" in proc.stderr, proc.stderr[-2000:]
    assert not any((out / name).exists() for name in ("table.md", "results.json", "bars.png", "warp_grid.json"))
    assert json.loads((out / "settings.json").read_text())["data_candidates"] == 64
    assert len(list(csv.DictReader((out / "executions.csv").open()))) == len(rows)
    # so the same command resumes it, without --overwrite, and repeats it: every simulation
    # comes from the cache and every execution is the stopped run's. The collections are
    # warm-started, so this holds only because each resumes from its saved cost model.
    stopped_rows, cached = (out / "executions.csv").read_text(), len(list((out / "cache").glob("*.json")))
    subprocess.run(variant_argv, check=True, cwd=ROOT, timeout=600)
    assert (out / "executions.csv").read_text() == stopped_rows
    assert len(list((out / "cache").glob("*.json"))) == cached
    assert (out / "rep0_dataset.pt").read_bytes() == dataset
    variant = json.loads((out / "results.json").read_text())
    assert variant["args"]["data_candidates"] == 64
    rows_variant = list(csv.DictReader((out / "executions.csv").open()))
    fixed = [(r["object"], r["method"], r["seed"], r["cost"]) for r in rows if r["method"] in ("WARP", "R")]
    assert fixed == [
        (r["object"], r["method"], r["seed"], r["cost"]) for r in rows_variant if r["method"] in ("WARP", "R")
    ]


def test_demo_runs_end_to_end_on_a_small_budget(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "demo.py"), "--iterations", "1", "--executions", "2",
         "--policy-objects", "2", "--frames", "3", "--out", str(tmp_path)],
        check=True, cwd=ROOT, timeout=600, capture_output=True, text=True,
    )
    for name in ("SST ", "WARP"):
        line = next(row for row in proc.stdout.splitlines() if row.strip().startswith(f"{name} psi"))
        mean = float(re.search(r"mean cost = ([\d.]+)", line).group(1))
        costs = [float(c) for c in re.search(r"\(([\d., ]+)\)", line).group(1).split(",")]
        assert len(costs) == 2 and mean == pytest.approx(sum(costs) / 2, abs=1e-3) and 0 <= mean <= 1
    assert (tmp_path / "sst_pour.png").stat().st_size > 0


def test_executions_csv_round_trip_and_older_files(tmp_path, script_module):
    from sst_torch.evaluation import Execution

    reproduce = script_module("reproduce")
    ex = [
        Execution(0, "cup_a", "WARP", 11, 0.25, False, 0.375),
        Execution(0, "cup_a", "SST", 11, float("nan"), True, float("nan")),
        Execution(1, "cup_b", "R", 12, 1.0, False, 0.5),
    ]
    path = tmp_path / "executions.csv"
    reproduce.write_csv(ex, path)
    back = reproduce.read_csv(path)
    assert [(e.repetition, e.object, e.method, e.seed, e.anomaly) for e in back] == [
        (e.repetition, e.object, e.method, e.seed, e.anomaly) for e in ex
    ]
    assert back[0].cost == 0.25 and back[0].predicted == 0.375 and back[2].predicted == 0.5
    assert math.isnan(back[1].cost) and math.isnan(back[1].predicted)
    # files written before the anomaly and prediction columns existed still load
    old = tmp_path / "old.csv"
    old.write_text("repetition,object,method,seed,cost\n0,cup_a,WARP,11,0.25\n")
    (row,) = reproduce.read_csv(old)
    assert row.cost == 0.25 and row.anomaly is False and math.isnan(row.predicted)


def test_a_bad_executions_csv_is_named_with_its_line(tmp_path, script_module):
    reproduce = script_module("reproduce")
    header = "repetition,object,method,seed,cost\n"
    cases = {
        "missing.csv": (None, "no such file"),
        "columns.csv": ("a,b\n1,2\n", "the columns ['repetition', 'object', 'method', 'seed', 'cost'] are missing"),
        "blank.csv": (header + "0,cup_a,WARP,11,0.25\n0,cup_a,SST,11,\n", "line 3: could not convert string to float"),
        "empty.csv": (header, "holds no executions"),
    }
    for name, (text, message) in cases.items():
        path = tmp_path / name
        if text is not None:
            path.write_text(text)
        with pytest.raises(SystemExit, match=re.escape(message)):
            reproduce.read_csv(path)


def test_the_table_names_failed_executions(script_module):
    from sst_torch.evaluation import Execution
    from sst_torch.experiment import ProtocolResult

    reproduce = script_module("reproduce")
    ex = [Execution(0, o, m, s, c) for o, m, s, c in [
        ("cup_a", "WARP", 1, 0.5), ("cup_a", "SST", 1, 0.2), ("cup_a", "R", 1, float("nan")),
        ("cup_b", "WARP", 2, 0.4), ("cup_b", "SST", 2, float("nan")), ("cup_b", "R", 2, float("nan")),
    ]]
    result = ProtocolResult.from_executions(ex)
    assert result.failed_executions == {"R": 2, "SST": 1, "WARP": 0}
    table = reproduce.markdown_table("pour", result)
    # SST is scored on its one execution that ran, whose interval is unknown; R on none
    assert "| SST-W | -0.300 ± n/a (n=1) | -0.300 ± n/a (n=1) |" in table and "| R-W" not in table
    assert "Failed and left out (a failed simulation or a non-finite control): 3 executions (R 2, SST 1)" in table


def test_reproduce_names_a_bad_count_even_with_quick(tmp_path, run_script):
    script = ["--out", str(tmp_path / "out"), "--no-progress"]
    (tmp_path / "taken").write_text("")
    for argv, message in [
        (["--quick", "--iterations", "-1"], "--iterations must be at least 0; got -1"),
        (["--repetitions", "0"], "--repetitions must be at least 1; got 0"),
        (["--quick", "--json", str(tmp_path)], "is a folder; give a file path"),
        (["--quick", "--out", str(tmp_path / "taken")], "is a file; give a folder"),
        (["--quick", "--kernel", "foo"], "kernel='foo' is unknown"),  # no settings.json left to block a rerun
        (["--quick", "--select-executions", "0"], "--select-executions must be at least 1; got 0"),
        (["--quick", "--refine-steps", "-1"], "--refine-steps must be at least 0; got -1"),
        (["--quick", "--select-data-candidates", "0,x"], "--select-data-candidates '0,x' must be comma-separated ints"),
        (["--quick", "--select-data-candidates", "0,-8"], "must hold integers >= 0, e.g. 0,1024"),
        (["--quick", "--select-data-candidates", "0,1024", "--data-candidates", "64"],
         "--data-candidates 64 and --select-data-candidates '0,1024' both set SST's data candidates"),
    ]:
        proc = run_script("reproduce", *script, *argv)
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "out").exists()  # nothing ran


def test_the_table_names_unpaired_executions(script_module):
    from sst_torch.evaluation import Execution
    from sst_torch.experiment import ProtocolResult

    reproduce = script_module("reproduce")
    ex = [Execution(0, o, m, s, c, a) for o, m, s, c, a in [
        ("cup_a", "WARP", 1, 0.5, False), ("cup_a", "SST", 1, 0.2, False),
        ("cup_b", "WARP", 2, 0.0, True), ("cup_b", "SST", 2, 0.1, False),
    ]]
    table = reproduce.markdown_table("pour", ProtocolResult.from_executions(ex))
    assert "| SST-W | -0.300 ± n/a (n=1) |" in table
    assert "Unpaired and left out (WARP has no valid execution on their test object): 1 executions (SST 1)" in table


def test_from_csv_refuses_another_tasks_executions(script_module):
    from sst_torch.evaluation import Execution

    reproduce = script_module("reproduce")
    scoop = [Execution(0, "spatula_flat", "WARP", 1, 0.4)]
    with pytest.raises(SystemExit, match="a scoop run, but --task is 'pour'; add --task scoop"):
        reproduce.check_csv_task("pour", scoop, "x.csv")
    reproduce.check_csv_task("scoop", scoop, "x.csv")
    reproduce.check_csv_task("pour", [Execution(0, "my_cup", "WARP", 1, 0.4)], "x.csv")  # a user object: no guess


def test_quick_caps_the_counts_and_keeps_smaller_ones(script_module):
    reproduce = script_module("reproduce")
    args = reproduce.Args(quick=True, iterations=0, executions=5, select_executions=1)
    reproduce.apply_quick(args)
    assert (args.repetitions, args.iterations, args.executions, args.select_executions) == (1, 0, 2, 1)
    full = reproduce.Args()
    reproduce.apply_quick(full)
    assert (full.repetitions, full.iterations, full.executions, full.select_executions) == (5, 50, 20, 10)


def test_the_test_phase_flags_reach_sst(script_module):
    reproduce = script_module("reproduce")
    policy = reproduce.policy_config(reproduce.Args(kappa=0.5, data_candidates=64, refine_steps=30))
    assert (policy.kappa, policy.data_candidates, policy.refine_steps, policy.n_samples) == (0.5, 64, 30, 4096)
    quick = reproduce.policy_config(reproduce.Args(quick=True, refine_steps=30))
    assert (quick.refine_steps, quick.n_samples, quick.latent_fit.n_restarts) == (30, 1024, 2)
    default = reproduce.policy_config(reproduce.Args())
    assert (default.kappa, default.data_candidates, default.refine_steps) == (0.25, 0, 0)  # the paper's


def test_a_rerun_into_the_same_out_must_repeat_the_settings(tmp_path, script_module):
    reproduce = script_module("reproduce")
    out = tmp_path / "run"
    reproduce.check_same_settings(reproduce.Args(kappa=0.5), out)  # nothing recorded: anything goes
    reproduce.record_settings(reproduce.Args(kappa=0.25), out)  # a finished run
    reproduce.check_same_settings(reproduce.Args(kappa=0.25, workers=1, json="x.json"), out)  # how it runs: free
    reproduce.check_same_settings(reproduce.Args(kappa=0.25, iterations=60), out)  # more iterations: continues
    with pytest.raises(SystemExit, match=r"other settings \(--kappa 0.25 -> 0.5\).*--overwrite to replace its table"):
        reproduce.check_same_settings(reproduce.Args(kappa=0.5), out)
    reproduce.check_same_settings(reproduce.Args(kappa=0.5, overwrite=True), out)  # a test-phase setting
    with pytest.raises(SystemExit, match=r"other settings \(--refine-steps 0 -> 100\).*--overwrite"):
        reproduce.check_same_settings(reproduce.Args(kappa=0.25, refine_steps=100), out)
    reproduce.check_same_settings(reproduce.Args(kappa=0.25, refine_steps=100, overwrite=True), out)  # SST's refinement
    reproduce.check_same_settings(  # choosing SST's data candidates on the policy objects: the test phase too
        reproduce.Args(kappa=0.25, select_data_candidates="0,1024", select_executions=5, overwrite=True), out
    )
    # settings that change the collections it would resume need another --out, even with --overwrite
    for args, flag in [(reproduce.Args(kappa=0.25, iterations=40), "--iterations"),
                       (reproduce.Args(kappa=0.25, beta=1.0, overwrite=True), "--beta")]:
        with pytest.raises(SystemExit, match=f"{flag} change the collections it would resume.*another --out"):
            reproduce.check_same_settings(args, out)
    assert json.loads((out / "settings.json").read_text())["kappa"] == 0.25  # only a finished run records
    # a run made before settings.json existed is checked against its results.json's args
    legacy = tmp_path / "legacy"
    legacy.mkdir()
    (legacy / "results.json").write_text(json.dumps({"args": {**dataclasses.asdict(reproduce.Args()), "out": "x"}}))
    with pytest.raises(SystemExit, match=r"--data-candidates 0 -> 64"):
        reproduce.check_same_settings(reproduce.Args(data_candidates=64), legacy)
    reproduce.check_same_settings(reproduce.Args(out="elsewhere"), legacy)
    # a flag newer than the recorded run counts as its default there (it used to pass unchecked)
    older = tmp_path / "older"
    older.mkdir()
    recorded = {k: v for k, v in dataclasses.asdict(reproduce.Args()).items() if k != "beta_schedule"}
    (older / "settings.json").write_text(json.dumps(recorded))
    reproduce.check_same_settings(reproduce.Args(), older)
    with pytest.raises(SystemExit, match=r"--beta-schedule 'constant' -> 'gp-ucb'.*change the collections"):
        reproduce.check_same_settings(reproduce.Args(beta_schedule="gp-ucb"), older)


def test_new_executions_record_their_settings_and_drop_the_old_tables(tmp_path, script_module):
    # An --overwrite run that stops after replacing executions.csv (in the Fig. 3 grid,
    # say) must not leave the earlier run's table beside executions it was not made from,
    # nor the earlier run's settings, which would refuse the same command's resume.
    reproduce = script_module("reproduce")
    earlier, variant = reproduce.Args(kappa=0.25), reproduce.Args(kappa=0.5, overwrite=True)
    reproduce.record_settings(earlier, tmp_path)
    kept = ["rep0_dataset.pt"]
    for name in (*reproduce.DERIVED_OUTPUTS, *kept, "executions.csv"):
        (tmp_path / name).write_text("earlier run")
    (tmp_path / "cache").mkdir()
    execution = reproduce.Execution(repetition=0, object="cup_a", method="SST", seed=5, cost=0.25, anomaly=False,
                                    predicted=0.3)
    reproduce.record_executions([execution], variant, tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*kept, "cache", "executions.csv", "settings.json"])
    assert reproduce.read_csv(tmp_path / "executions.csv") == [execution]
    # the stopped variant resumes without --overwrite; the earlier settings need it now
    reproduce.check_same_settings(dataclasses.replace(variant, overwrite=False), tmp_path)
    with pytest.raises(SystemExit, match=r"other settings \(--kappa 0.5 -> 0.25\).*--overwrite"):
        reproduce.check_same_settings(earlier, tmp_path)
    reproduce.record_executions([], variant, tmp_path)  # (a first run has no tables to drop)
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*kept, "cache", "executions.csv", "settings.json"])
