"""``scripts/evaluate_cost_model.py`` end to end on the toy env (``--quick``)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TOY = ROOT / "tests" / "sst_torch"


def test_evaluate_cost_model_quick_on_toy_env(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TOY), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    out = tmp_path / "eval.json"
    argv = [
        sys.executable, str(ROOT / "scripts" / "evaluate_cost_model.py"), "--env-id", "sst_test/ToyPour-v0",
        "--env-module", "sst_toy_env", "--quick", "--initial", "2", "--n-components", "2", "--workers", "2",
        "--cache-dir", str(tmp_path / "cache"), "--json", str(out), "--no-progress", "--compare", "product,shared",
    ]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(out.read_text())
    assert set(report["provenance"]) >= {"commit", "machine", "cpu", "cpu_count", "versions"}  # (what it ran on)
    assert len(report["objects"]) == 4 and len(report["held_out"]) == 2
    assert not set(report["objects"]) & set(report["held_out"])
    # 4 objects x (2 demos + 5 executions, 2 of them space-filling)
    assert report["n_train"] == 4 * (2 + 5) and report["initial"] == 2
    # The toy cost is smooth and deterministic: even this small model ranks held-out
    # random controls better than chance (0.45 and 0.66 measured; the bounds leave room
    # for numerical differences between machines), and UCB from the demonstrations finds
    # far better controls than random sampling (0.12 against 0.85 measured).
    assert report["spearman"] > 0.2 and report["spearman_policy_objects"] > 0.4
    assert report["targets_met"]["spearman>=0.6"] == (report["spearman"] >= 0.6)
    assert report["ucb_best_mean"] < 0.5 * report["random_best_mean"]
    # no model that never predicts exact ties ranks better than the simulated order
    assert report["spearman"] <= report["spearman_tie_ceiling"] + 1e-12 <= 1.0 + 1e-12
    assert 0.0 < report["tied_fraction"] <= 1.0
    assert set(report["spearman_per_object"]) == set(report["objects"] + report["held_out"])
    assert set(report["spearman_own_half"]) == set(report["spearman_retest"]) == set(report["held_out"])
    # the toy cost is deterministic, so a re-run with other seeds ranks identically
    assert all(v > 0.999 for v in report["spearman_retest"].values())
    kernels = {"product", "shared"}  # (--compare; the default compares all six, see below)
    assert set(report["kernels_leave_one_object_out"]) == kernels
    # each kernel fitted on the collected data, scored on the random controls; the
    # collecting kernel (the default product) is the model scored above
    on_random = report["kernels_on_random_controls"]
    assert set(on_random) == kernels and report["control_nu"] == 2.5 and report["control_shift"] is False
    assert on_random["product"]["held_out"] == pytest.approx(report["spearman"], abs=1e-9)
    assert on_random["product"]["policy_objects"] == pytest.approx(report["spearman_policy_objects"], abs=1e-9)
    # On the smooth toy cost, more controls drawn like the test controls rank them
    # better (measured: 5 per object 0.40, 20 per object 0.70, and 0.86 with the
    # collected data added, against the collection's 0.45): this separates coverage from
    # what the GP can learn.
    trained = report["spearman_random_trained"]
    assert set(trained) == {"5", "20"}
    assert trained["20"] > 0.5 and trained["20"] > trained["5"]
    assert report["spearman_random_and_collected"] > report["spearman"] + 0.2
    assert report["targets_met"]["ucb_best<=random_best"] == (report["ucb_best_mean"] <= report["random_best_mean"])
    # the same data with FSST's theta: the toy's cost is set by exactly these two
    # features, so they transfer the ranking to the held-out objects (measured 0.63
    # against the latent's 0.45; 0.67 on the policy objects)
    features = report["features"]
    assert features["names"] == ["radius", "height"]
    assert features["spearman"] > 0.3 and features["spearman_policy_objects"] > 0.4
    assert set(features["spearman_random_trained"]) == {"5"}


def test_evaluate_cost_model_rejects_bad_object_lists(tmp_path: Path, monkeypatch, run_script) -> None:
    monkeypatch.syspath_prepend(str(TOY))
    base = ["--env-id", "sst_test/ToyPour-v0", "--env-module", "sst_toy_env", "--quick", "--no-progress",
            "--cache-dir", str(tmp_path / "cache")]
    from sst_toy_env import OBJECTS

    from sst_torch.acquisition import Dataset

    Dataset(config={"collection": {"env_id": "sst/Pour-v1", "env_module": "envs"}}).save(tmp_path / "pour.pt")
    Dataset(config={"collection": {"env_id": "sst_test/ToyPour-v0", "env_module": "sst_toy_env"},
                     "adaptations": [{"object": "my_cup"}]}).save(tmp_path / "adapted.pt")
    (tmp_path / "r.json").write_text("{}")
    a, b, c = list(OBJECTS)[:3]
    cases = [
        # another env's collection: named, not blamed on objects the user did not pass
        (["--dataset", str(tmp_path / "pour.pt")], "was collected on sst/Pour-v1, but this run simulates sst_test/ToyPour-v0"),
        (["--dataset", str(tmp_path / "r.json")], f"--dataset '{tmp_path / 'r.json'}': {tmp_path / 'r.json'} is not a saved SST dataset"),
        # an adapted collection (transfer.py --adapted-out): its trials' objects are no policy objects
        (["--dataset", str(tmp_path / "adapted.pt")], "is an adapted collection (trials on ['my_cup']"),
        (["--objects", f"{a},{b}", "--held-out", f"{b},{c}"], "must not share objects"),
        (["--objects", f"{a},nope"], "['nope'] are not in the catalogue"),
        (["--n-random", "1"], "--n-random must be at least 4 (half to fit, half to rank); got 1"),
        (["--budget", "0"], "--budget must be between 1 and --n-random (20); got 0"),
        (["--kernel", "foo"], "kernel='foo' is unknown"),
        (["--compare", "product,foo"], "--compare 'product,foo' names ['foo']; give a comma-separated list of product,"),
        (["--compare", ","], "--compare ',' names no setting"),
        (["--iterations", "0"], "--iterations must be at least 1"),
        (["--seed", str(2**32)], "--seed must be at least 0 and below 2**32"),
        (["--json", str(tmp_path)], "is a folder; give a file path"),
        (["--objects", a], "needs at least 2 policy objects"),
        (["--objects", ",".join(OBJECTS)], "No held-out object is left"),
    ]
    for argv, message in cases:
        proc = run_script("evaluate_cost_model", *base, *argv)
        assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").iterdir())  # nothing simulated


def test_compare_selects_the_kernel_settings(script_module) -> None:
    from sst_torch.cost_model import CostModelConfig

    evaluate = script_module("evaluate_cost_model")
    every = ["product", "product_nu1.5", "product_nu0.5", "product_shift", "shared", "rbf"]
    assert evaluate.compared_settings(evaluate.Args().compare) == every  # the default: all
    assert evaluate.compared_settings(" shared, product,shared") == ["shared", "product"]
    for name in every:  # each a valid configuration
        config = CostModelConfig(**evaluate.KERNEL_SETTINGS[name])
        assert config.kernel == name.split("_")[0]
        # (each setting names its shift, so a --control-shift run's base does not leak into the others)
        assert "control_shift" in evaluate.KERNEL_SETTINGS[name] and config.control_shift == (name == "product_shift")
    for bad, message in [("product,Shared", r"names \['Shared'\]"), ("", "names no setting")]:
        with pytest.raises(SystemExit, match=message):
            evaluate.compared_settings(bad)


def test_default_policy_objects_leave_out_the_named_held_out_ones(script_module) -> None:
    evaluate = script_module("evaluate_cost_model")
    order = ["o3", "o1", "o5", "o0", "o2", "o4"]
    # --held-out names the first object of the seeded order: the defaults skip it
    objects, held_out = evaluate.choose_objects(evaluate.Args(held_out="o3"), order, None)
    assert objects == ["o1", "o5", "o0", "o2"] and held_out == ["o3"]
    objects, held_out = evaluate.choose_objects(evaluate.Args(), order, None)
    assert objects == ["o3", "o1", "o5", "o0"] and held_out == ["o2", "o4"]
    objects, held_out = evaluate.choose_objects(evaluate.Args(), order, ["o4", "o2"])  # a dataset's
    assert objects == ["o4", "o2"] and held_out == ["o3", "o1"]
    for args, message in [(evaluate.Args(objects="o0,o0,o1"), "--objects lists 'o0' twice"),
                          (evaluate.Args(held_out="o2,o2"), "--held-out lists 'o2' twice")]:
        with pytest.raises(SystemExit, match=message):
            evaluate.choose_objects(args, order, None)
    with pytest.raises(SystemExit, match="--dataset holds"):
        evaluate.choose_objects(evaluate.Args(objects="o0,o1"), order, ["o4", "o2"])


def test_valid_costs_mask_anomalous_and_failed_results(script_module) -> None:
    import math

    from sst_torch.runner import JobResult

    evaluate = script_module("evaluate_cost_model")
    results = [
        JobResult("a", 0.25, {"anomaly": False}),
        JobResult("b", 0.0, {"anomaly": True}),  # a simulator failure that looks like a perfect pour
        JobResult("c", math.nan, {}, error="worker died"),
        JobResult("d", 0.5, {}),  # no flag recorded: valid
    ]
    costs = evaluate.valid_costs(results).tolist()
    assert costs[0] == 0.25 and math.isnan(costs[1]) and math.isnan(costs[2]) and costs[3] == 0.5


def test_quick_keeps_initial_within_its_iterations(script_module) -> None:
    evaluate = script_module("evaluate_cost_model")
    args = evaluate.Args(quick=True, initial=10)  # was a ConfigError naming iterations=5, never given
    evaluate.apply_quick(args)
    assert (args.iterations, args.initial, args.n_random, args.budget) == (5, 5, 20, 5)


def test_a_given_dataset_sets_the_reported_collection(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.syspath_prepend(str(TOY))
    import numpy as np
    import torch
    from sst_toy_env import ENV_ID, OBJECTS, PSI_HIGH, PSI_LOW, ToyPourEnv

    from sst_torch.acquisition import AcquisitionConfig, CollectionConfig, collect
    from sst_torch.runner import Runner, RunnerConfig

    names = list(OBJECTS)[:4]
    env = ToyPourEnv()
    config = CollectionConfig(env_id=ENV_ID, iterations=2, seed=0, env_module="sst_toy_env",
                              acquisition=AcquisitionConfig(num_restarts=2, raw_samples=32, mc_samples=32))
    with Runner(RunnerConfig(n_workers=1, progress=False, cache_dir=str(tmp_path / "cache"))) as runner:
        collect(objects=names, thetas=torch.eye(4, 2, dtype=torch.float64),  # (the script re-encodes the rows)
                demonstrations={n: torch.tensor(env.demonstrations(n)) for n in names},
                psi_bounds=torch.tensor(np.stack([PSI_LOW, PSI_HIGH])), runner=runner, config=config,
                theta_bounds=torch.tensor([[-1.0, -1.0], [2.0, 2.0]], dtype=torch.float64), output=tmp_path / "data.pt")
    out = tmp_path / "eval.json"
    argv = [
        sys.executable, str(ROOT / "scripts" / "evaluate_cost_model.py"), "--env-id", ENV_ID, "--env-module",
        "sst_toy_env", "--quick", "--n-components", "2", "--workers", "1", "--dataset", str(tmp_path / "data.pt"),
        "--cache-dir", str(tmp_path / "cache"), "--json", str(out), "--no-progress", "--compare", "product",
    ]
    env_vars = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TOY), str(ROOT), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=300, env=env_vars, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    report = json.loads(out.read_text())
    # the dataset's 2 executions per object, not the flags' (--quick's 5) (were reported as the flags')
    assert report["iterations"] == 2 and report["collection"]["iterations"] == 2
    assert report["dataset"] == str(tmp_path / "data.pt") and report["objects"] == names
    assert set(report["spearman_random_trained"]) == {"2", "20"}
    assert set(report["features"]["spearman_random_trained"]) == {"2"}
    # --compare leaves the other settings out of both kernel comparisons
    assert set(report["kernels_leave_one_object_out"]) == set(report["kernels_on_random_controls"]) == {"product"}
