"""``scripts/transfer.py``: a collected skill transferred to a catalogue object."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


def _transfer(*argv: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "transfer.py"), *argv, "--no-progress"],
                          cwd=ROOT, timeout=300, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def test_transfer_scores_sst_on_a_novel_cup_and_saves_the_policy(tmp_path: Path, run_script, quick_pour_collection) -> None:
    from sst_torch.policies import SSTPolicy

    data = tmp_path / "pour.pt"  # a copy, with its cost model and shape space, so that the shared run stays as it is
    source, _ = quick_pour_collection
    for suffix in ("", "_cost_model", "_shape_space"):
        shutil.copy(source.with_name(source.stem + suffix + ".pt"), tmp_path / f"pour{suffix}.pt")
    report_path, policy_path, strip = tmp_path / "tulip.json", tmp_path / "sst.pt", tmp_path / "tulip.png"
    proc = _transfer("--task", "pour", "--dataset", str(data), "--object", "cup_tulip", "--executions", "2",
                     "--samples", "512", "--candidates", "2", "--json", str(report_path), "--policy-out", str(policy_path),
                     "--png", str(strip), "--adapt", "5", "--adapt-baselines")
    report = json.loads(report_path.read_text())
    assert report["object"] == "cup_tulip" and not report["policy_object"] and report["seeds"] == [0, 1]
    assert report["partial"] is False and report["adapted_object"] is False
    sst = report["methods"]["SST"]
    assert len(sst["costs"]) == 2 and all(0.0 <= c <= 1.0 for c in sst["costs"])
    assert sst["mean_cost"] == pytest.approx(sum(sst["costs"]) / 2) and sst["left_out"] == 0
    assert report["predicted"]["std"] >= 0.0 and abs(report["predicted"]["mean"]) < 2.0
    with torch.no_grad():
        alone = SSTPolicy.load(policy_path).cost_model.predict(torch.tensor(report["theta"], dtype=torch.float64),
                                                               torch.tensor([sst["psi"]], dtype=torch.float64))
    # (SST's row and the top-level prediction; predicted in one batch with the others, to the last bits)
    assert report["predicted"]["mean"] == sst["predicted"]["mean"] == pytest.approx(float(alone[0][0]), abs=1e-12)
    # the cost model's prediction at every method's control, as the model gives it
    from sst_torch.cost_model import CostModel

    model = CostModel.load(tmp_path / "pour_cost_model.pt")
    for method, r in report["methods"].items():
        with torch.no_grad():
            mean, std = model.predict(torch.tensor(report["theta"], dtype=torch.float64),
                                      torch.tensor([r["psi"]], dtype=torch.float64))
        assert r["predicted"]["mean"] == pytest.approx(float(mean[0]), abs=1e-9), method
        assert r["predicted"]["std"] == pytest.approx(float(std[0]), abs=1e-9), method
    # cup_tulip's two expert pours, on the same seeds, for reference (they pour: worst
    # 0.125 over 10 seeds in results/demo_robustness_pour.json)
    demos = [v for k, v in report["methods"].items() if k.startswith("demonstration")]
    assert len(demos) == 2 and all(d["mean_cost"] <= 0.2 for d in demos)
    # ... though they were verified on these very reset seeds, 0 and 1: the report and a warning say so
    assert report["reused_demonstration_seeds"] == {"demonstration 0": [0, 1], "demonstration 1": [0, 1]}
    assert ("warning: demonstration 1 was chosen or verified on reset seeds [0, 1] executed here" in proc.stderr
            and "--reset-seed 2 or more gives new ones" in proc.stderr)
    # WARP beside SST: the canonical object's two demonstrations (left, right), warped onto
    # cup_tulip's cloud by the collection's shape space and clipped into its box
    from sst_torch.acquisition import read_task
    from sst_torch.policies.warp import WarpPolicy
    from sst_torch.shape_space import ShapeSpace

    space = ShapeSpace.load(tmp_path / "pour_shape_space.pt")
    task = read_task("sst/Pour-v1", seed=0)  # (the catalogue, as the collection and the transfer read it)
    canonical = report["baselines"]["canonical"]
    assert canonical == task.catalogue[space.canonical_index]
    lo, hi = task.object_psi_bounds["cup_tulip"]
    expected = WarpPolicy(shape_space=space, demonstrations=task.demonstrations[canonical]).candidates(task.clouds["cup_tulip"])
    inside = torch.minimum(torch.maximum(expected, lo), hi)
    clipped = [j for j in range(len(expected)) if not torch.equal(inside[j], expected[j])]
    assert [n for n in report["baselines"]["notes"] if n.startswith("WARP")] == [
        f"WARP {j}: clipped into the object's control box" for j in clipped]
    for j, control in enumerate(inside):
        warp = report["methods"][f"WARP {j}"]
        assert torch.allclose(torch.tensor(warp["psi"], dtype=torch.float64), control, rtol=0, atol=1e-12)
        assert len(warp["costs"]) == 2 and all(0.0 <= c <= 1.0 for c in warp["costs"])
    assert len([k for k in report["methods"] if k.startswith("WARP")]) == len(expected) == 2
    # R: the regression from the 2 policy cups' latents to one demonstration each (seed 0),
    # at cup_tulip's latent
    from sst_torch.acquisition import Dataset
    from sst_torch.policies.regress import RegressPolicy, pick_demonstrations

    collected = Dataset.load(data)
    fitted = report["baselines"]["R"]
    assert fitted["objects"] == collected.config["objects"] and fitted["seed"] == 0  # (the 2 policy cups)
    for cup, demo in zip(fitted["objects"], fitted["demonstrations"]):  # one of each cup's own demonstrations
        assert any(torch.allclose(torch.tensor(demo, dtype=torch.float64), d) for d in task.demonstrations[cup])
    assert pick_demonstrations([task.demonstrations[o] for o in fitted["objects"]], seed=0).tolist() == fitted["demonstrations"]
    theta_policy = torch.stack([collected.theta[collected.objects.index(o)] for o in fitted["objects"]])
    regress = RegressPolicy(shape_space=space, theta=theta_policy, psi=torch.tensor(fitted["demonstrations"], dtype=torch.float64))
    raw = regress.act_latent(torch.tensor(report["theta"], dtype=torch.float64))
    r = report["methods"]["R"]
    assert torch.allclose(torch.tensor(r["psi"], dtype=torch.float64), torch.clamp(raw, lo, hi), rtol=0, atol=1e-9)
    assert ("R: clipped into the object's control box" in report["baselines"]["notes"]) == bool(
        (torch.clamp(raw, lo, hi) != raw).any())
    assert len(r["costs"]) == 2 and r["left_out"] == 0 and all(0.0 <= c <= 1.0 for c in r["costs"])
    # the saved policy is the one that chose: the same control for the same latent
    policy = SSTPolicy.load(policy_path)
    psi = policy.act_latent(torch.tensor(report["theta"], dtype=torch.float64))
    assert torch.allclose(psi, torch.tensor(sst["psi"], dtype=torch.float64), rtol=0, atol=1e-12)
    # --candidates 2: propose's spread candidates, executed too; the best is SST's choice
    # (no refinement), the other at least min_separation from it in the unit control box
    first, second = (torch.tensor(report["methods"][f"SST candidate {j}"]["psi"], dtype=torch.float64) for j in (0, 1))
    assert torch.equal(first, torch.tensor(sst["psi"], dtype=torch.float64))
    lo, hi = policy.psi_bounds
    assert ((first - second) / (hi - lo)).norm() >= policy.config.min_separation
    assert len(report["methods"]["SST candidate 1"]["costs"]) == 2
    # the strip renders the first scored execution: the same control, reset and cost
    assert strip.stat().st_size > 0 and report["png"]["cost"] == sst["costs"][0]
    assert report["provenance"]["versions"]["botorch"]
    # --adapt 5 --adapt-baselines: SST's choice, then the baselines' controls (WARP's two, R's)
    # as one round, then one UCB trial; the recommendation is one of them
    adaptation = report["adaptation"]
    assert adaptation["initial_methods"] == ["WARP 0", "WARP 1", "R"]
    assert adaptation["source"] == ["transfer", "initial", "initial", "initial", "ucb"]
    assert adaptation["config"]["trials"] == 5
    assert adaptation["psi"][0] == sst["psi"]
    assert adaptation["psi"][1:4] == [report["methods"][m]["psi"] for m in ("WARP 0", "WARP 1", "R")]
    assert report["methods"]["SST adapted"]["psi"] == adaptation["psi"][adaptation["best_index"]]

    # bad input: named, before anything is simulated
    bare = tmp_path / "bare"
    bare.mkdir()
    shutil.copy(data, bare / "pour.pt")  # (without the cost model and shape space beside it)
    scoop = tmp_path / "scoop.pt"
    from sst_torch.acquisition import Dataset

    Dataset(config={"collection": {"env_id": "sst/Scoop-v1", "env_module": "envs"}}).save(scoop)
    cases = [
        ([], "--dataset is required"),
        (["--dataset", str(data)], "give one of --object (a catalogue object) and --mesh"),
        (["--dataset", str(data), "--object", "cup_tulip", "--executions", "0"], "--executions must be at least 1"),
        (["--dataset", str(data), "--object", "cup_tulip", "--reset-seed", "-1"],
         "--reset-seed must be at least 0, and its --executions 5 seeds below 2**32 (Gymnasium's reset seeds); got -1"),
        (["--dataset", str(data), "--object", "cup_tulip", "--reset-seed", str(2**32 - 2)], "--reset-seed must be"),
        (["--dataset", str(data), "--object", "cup_tulip", "--kappa", "-1"], "--kappa must be a finite number >= 0"),
        (["--dataset", str(data), "--object", "cup_tulip", "--candidates", "9", "--samples", "8"],
         "--candidates 9 exceeds --samples 8"),
        (["--dataset", str(data), "--object", "cup_tulip", "--json", str(tmp_path)], "is a folder"),
        (["--dataset", str(tmp_path / "none.pt"), "--object", "cup_tulip"],
         f"--dataset '{tmp_path / 'none.pt'}': no such file; give the dataset that collect.py --output wrote"),
        (["--dataset", str(scoop), "--object", "cup_tulip"], "was collected on sst/Scoop-v1"),
        (["--dataset", str(bare / "pour.pt"), "--object", "cup_tulip"], "is missing; collect.py saves both"),
        (["--dataset", str(data), "--object", "cup_nope"], "--object 'cup_nope' is not in the catalogue"),
        (["--dataset", str(data), "--object", "cup_tulip", "--adapt-baselines"], "apply with --adapt N"),
        (["--dataset", str(data), "--object", "cup_tulip", "--adapt-recommend", "observed"], "apply with --adapt N"),
        (["--dataset", str(data), "--object", "cup_tulip", "--adapt", "2", "--adapt-recommend", "best"],
         "--adapt-recommend 'best' is unknown; use one of ['model', 'observed']"),
        (["--dataset", str(data), "--object", "cup_tulip", "--adapt-hyperparameters", "keep"], "apply with --adapt N"),
        (["--dataset", str(data), "--object", "cup_tulip", "--adapt", "2", "--adapt-hyperparameters", "fixed"],
         "--adapt-hyperparameters 'fixed' is unknown; use one of ['refit', 'keep']"),
        # (the baselines' three controls do not fit in the 2 trials after SST's choice)
        (["--dataset", str(data), "--object", "cup_tulip", "--adapt", "3", "--adapt-baselines", "--no-progress"],
         "--adapt 3 --adapt-baselines: 3 initial controls do not fit in trials=3"),
    ]
    for argv, message in cases:
        proc = run_script("transfer", *argv)
        assert proc.returncode != 0 and message in proc.stderr, (argv, proc.stderr[-2000:])


def test_transfer_to_a_user_mesh_runs_it_through_the_runner(tmp_path: Path, run_script, script_module,
                                                            quick_pour_collection, monkeypatch) -> None:
    import gymnasium as gym
    import numpy as np
    import trimesh

    import envs  # noqa: F401  (registers the ids)
    from envs.objects.mesh_import import file_sha256

    monkeypatch.setenv("SST_CACHE_DIR", str(tmp_path / "sst_cache"))  # (the decompositions; the script inherits it)
    source, _ = quick_pour_collection
    # a plain cup drawn in millimetres (the one tests/envs/test_pour.py pours), not a catalogue cup
    outline = np.array([[0, 0], [35, 0], [35, 90], [31, 90], [31, 6], [0, 6]], dtype=float)
    mesh = tmp_path / "my_cup.stl"
    trimesh.creation.revolve(outline, sections=32).export(mesh)
    report_path = tmp_path / "my_cup.json"
    _transfer("--task", "pour", "--dataset", str(source), "--mesh", str(mesh), "--mesh-scale", "0.001",
              "--executions", "2", "--reset-seed", "7", "--samples", "512", "--adapt", "3", "--json", str(report_path),
              "--cache-dir", str(tmp_path / "runs"), "--adapted-out", str(tmp_path / "adapted" / "pour.pt"),
              "--adapt-hyperparameters", "keep")
    report = json.loads(report_path.read_text())
    assert report["object"] == "my_cup" and not report["policy_object"]
    assert report["seeds"] == [7, 8]  # (--reset-seed; SST's samples, R's picks and the trials keep --seed 0's)
    # (the baselines, a mesh having no demonstrations, and the adapted control)
    assert sorted(report["methods"]) == ["R", "SST", "SST adapted", "WARP 0", "WARP 1"]
    assert report["reused_demonstration_seeds"] == {}  # (a mesh has no demonstration)
    assert report["mesh"]["sha256"] == file_sha256(mesh) and report["mesh"]["scale"] == 0.001
    sst = report["methods"]["SST"]
    assert len(sst["costs"]) == 2 and sst["left_out"] == 0 and all(0.0 <= c <= 1.0 for c in sst["costs"])
    # --adapt 3: SST's choice first, then two UCB trials, with the collection's beta; the
    # recommendation is a trial's control, executed on the scored seeds
    adaptation = report["adaptation"]
    assert adaptation["source"] == ["transfer", "ucb", "ucb"] and adaptation["psi"][0] == sst["psi"]
    from sst_torch.acquisition import Dataset

    collected_beta = Dataset.load(source).config["collection"]["acquisition"]["beta"]
    assert adaptation["config"]["acquisition"]["beta"] == collected_beta and adaptation["config"]["trials"] == 3
    best = adaptation["psi"][adaptation["best_index"]]
    assert report["methods"]["SST adapted"]["psi"] == adaptation["best_psi"] == best
    from sst_torch.acquisition import derive_seed

    assert adaptation["seeds"] == [derive_seed(0, t, 0, 23) for t in (1, 2, 3)]  # (--seed 0; the adaptation's own tag)
    # (SST's, WARP's two and R's controls on two seeds, the 3 trials and the adapted
    # control on two seeds unless it is SST's, cached under the mesh's job keys)
    assert len(list((tmp_path / "runs").rglob("*.json"))) == 8 + 3 + (2 if adaptation["best_index"] else 0)
    # --adapted-out: the collection and the trials, with the adapted model and the shape
    # space beside them in collect.py's layout (what transfer.py --dataset reads)
    from sst_torch.acquisition import Dataset
    from sst_torch.cost_model import CostModel
    from sst_torch.shape_space import ShapeSpace

    files = adaptation["adapted_out"]
    assert files == {"dataset": str(tmp_path / "adapted" / "pour.pt"),
                     "cost model": str(tmp_path / "adapted" / "pour_cost_model.pt"),
                     "shape space": str(tmp_path / "adapted" / "pour_shape_space.pt")}
    collection, adapted = Dataset.load(source), Dataset.load(files["dataset"])
    assert len(adapted) == len(collection) + 3 and adapted.objects[-3:] == ["my_cup"] * 3
    assert adapted.psi[-3:].tolist() == adaptation["psi"] and adapted.seeds[-3:] == adaptation["seeds"]
    assert adapted.config["collection"] == collection.config["collection"]
    assert [a["object"] for a in adapted.config["adaptations"]] == ["my_cup"]
    # (read back with --dataset, the mesh keeps its name: its own trials do not take it)
    names = script_module("transfer").taken_names(adapted)
    assert "my_cup" not in names and {"cup_tulip", *collection.policy_objects} <= names
    assert CostModel.load(files["cost model"]).all_count == len(adapted)
    # --adapt-hyperparameters keep: the saved model is the collection's kernel, conditioned on the trials
    assert adaptation["config"]["hyperparameters"] == "keep"
    collected = CostModel.load(source.with_name("pour_cost_model.pt"))
    assert report["cost_model"] == {"conditioned": False, "fitted_count": collected.num_data,
                                    "num_data": collected.num_data}
    saved = CostModel.load(files["cost model"])  # (the collection's rows and the three trials; the file says so too)
    assert saved.conditioned and saved.num_data == collected.num_data + 3
    assert adaptation["cost_model"] == {"conditioned": True, "fitted_count": collected.num_data,
                                        "num_data": saved.num_data}
    kept = CostModel.load(files["cost model"]).model.covar_module.state_dict()
    for name, value in CostModel.load(source.with_name("pour_cost_model.pt")).model.covar_module.state_dict().items():
        assert torch.equal(kept[name], value), name
    assert torch.equal(ShapeSpace.load(files["shape space"]).training_latents,
                       ShapeSpace.load(source.with_name("pour_shape_space.pt")).training_latents)
    # the runner executed the mesh: the same control on the env built from the report's spec gives the same costs
    env = gym.make("sst/Pour-v1", objects=[report["mesh"]])
    executed = [(sst["psi"], seed, cost) for seed, cost in zip(report["seeds"], sst["costs"])]
    executed += list(zip(adaptation["psi"], adaptation["seeds"], adaptation["cost"]))
    try:
        for psi, seed, cost in executed:
            env.reset(seed=seed, options={"object": "my_cup"})
            action = env.unwrapped.psi_to_action(np.asarray(psi)).astype(np.float32)
            assert -env.step(action)[1] == cost
    finally:
        env.close()

    # bad input: named, before anything is simulated
    brick = tmp_path / "brick.stl"
    trimesh.creation.box(extents=[0.06, 0.06, 0.06], transform=trimesh.transformations.translation_matrix([0, 0, 0.03])
                         ).export(brick)
    taken = tmp_path / f"{Dataset.load(source).objects[0]}.stl"  # (named as a policy cup)
    taken.write_bytes(mesh.read_bytes())
    cases = [
        (["--dataset", str(source), "--object", "cup_tulip", "--mesh", str(mesh)], "give one of --object"),
        (["--dataset", str(source), "--mesh", str(taken), "--mesh-scale", "0.001"],
         f"is named {taken.stem!r}, as a catalogue object or a policy object of --dataset"),
        (["--dataset", str(source), "--object", "cup_tulip", "--mesh-name", "x"], "--mesh-name applies to --mesh only"),
        (["--dataset", str(source), "--mesh", str(mesh), "--mesh-name", " "], "--mesh-name must not be empty"),
        (["--dataset", str(source), "--mesh", str(mesh), "--mesh-scale", "0.001", "--mesh-name", "cup_tulip"],
         "is named 'cup_tulip', as a catalogue object"),
        (["--dataset", str(source), "--mesh", str(mesh), "--mesh-scale", "0"], "--mesh-scale must be a positive number"),
        (["--dataset", str(source), "--mesh", str(tmp_path / "none.stl")], "--mesh: mesh file"),
        (["--dataset", str(source), "--mesh", str(mesh)], "pass --mesh-scale 0.001 if it is in millimetres"),
        (["--dataset", str(source), "--object", "cup_tulip", "--mesh-scale", "0.001"],
         "--mesh-scale applies to --mesh only"),
        (["--dataset", str(source), "--mesh", str(mesh), "--mesh-scale", "0.004"],  # (a 36 cm cup)
         "leaves the cost model's"),
        (["--dataset", str(source), "--mesh", str(brick)], "sst/Pour-v1 refuses it: "),  # (no cavity to fill)
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt", "-1"], "--adapt must be at least 0"),
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt-beta", "1"], "apply with --adapt N"),
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt", "2", "--adapt-beta", "-1"],
         "--adapt-beta must be a finite number >= 0"),
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt", "2", "--adapt-target", "nan"],
         "--adapt-target must be a finite cost"),
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt-proposals", "random"], "apply with --adapt N"),
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt", "2", "--adapt-proposals", "grid"],
         "--adapt-proposals 'grid' is unknown"),
        (["--dataset", str(source), "--object", "cup_tulip", "--adapted-out", str(tmp_path / "a.pt")],
         "apply with --adapt N"),
        # (the collection is never overwritten: neither the dataset nor a file beside it)
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt", "2", "--adapted-out", str(source)],
         "would write its dataset to"),
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt", "2", "--adapted-out",
          str(source.with_name("pour_cost_model.pt"))], "which is the cost model of --dataset"),
        # (a relative path is resolved: the dataset itself, named from the working folder)
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt", "2", "--adapted-out",
          os.path.relpath(source)], "would write its dataset to"),
        (["--dataset", str(source), "--shape-space", str(tmp_path / "space.pt"), "--object", "cup_tulip", "--adapt",
          "2", "--adapted-out", str(tmp_path / "space.pt")], "which is the shape space of --dataset"),
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt", "2", "--adapted-out", str(tmp_path / "a.pt"),
          "--policy-out", str(tmp_path / "a_cost_model.pt")], "which is --policy-out's file"),
        (["--dataset", str(source), "--object", "cup_tulip", "--adapt", "2", "--adapted-out", str(tmp_path / "a.pt"),
          "--json", str(tmp_path / "a.pt")], "which is --json's file"),
    ]
    for argv, message in cases:
        proc = run_script("transfer", *argv)
        assert proc.returncode != 0 and message in proc.stderr, (argv, proc.stderr[-2000:])


def test_transfer_leaves_warp_out_where_the_canonical_object_is_unknown(script_module, quick_pour_collection) -> None:
    from sst_torch.acquisition import Dataset, read_task
    from sst_torch.shape_space import ShapeSpace

    transfer = script_module("transfer")
    source, _ = quick_pour_collection
    data = Dataset.load(source)
    space = ShapeSpace.load(source.with_name("pour_shape_space.pt"))
    cloud = read_task("sst/Pour-v1", objects=["cup_tulip"]).clouds["cup_tulip"]
    theta = space.encode(cloud)
    bounds = torch.tensor([[-1.0] * 6, [1.0] * 6], dtype=torch.float64)

    def baselines():
        return transfer.baseline_controls(data, space, "sst/Pour-v1", theta, cloud, bounds, partial=False, seed=0)

    name, controls, notes, fitted = baselines()
    assert name is not None and list(controls) == ["WARP 0", "WARP 1", "R"] and notes == []
    index = space.canonical_index
    space.canonical_index = -1  # (a shape space fitted elsewhere: its canonical cloud is no catalogue cloud)
    name, controls, notes, _ = baselines()
    assert name is None and list(controls) == ["R"]
    assert notes == ["WARP: the shape space's canonical cloud is not a catalogue cloud (a --shape-space fitted elsewhere)"]
    space.canonical_index = (index + 1) % 12  # (another object's index: its cloud is not the canonical one)
    assert baselines()[0] is None
    space.canonical_index = index
    # R is fitted on the demonstrations the collection recorded: a policy object recorded
    # without any is left out (named), and with none at all there is no R
    first, second = fitted["R"]["objects"]
    data.config["inputs"]["demonstrations"][first] = []
    _, controls, notes, fitted = baselines()
    assert fitted["R"]["objects"] == [second] and "R" in controls
    assert notes == [f"R: {[first]} have no demonstration; fitted without them"]
    data.config["inputs"]["demonstrations"][second] = []
    _, controls, notes, fitted = baselines()
    assert "R" not in controls and "R" not in fitted and notes == [f"R: {[first, second]} have no demonstration; no R"]
