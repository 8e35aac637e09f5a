"""Tests of :mod:`sst_torch.selection` on a real collection of the toy env."""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import sst_toy_env  # noqa: E402, F401  (registers the toy env)
from sst_toy_env import ENV_ID, OBJECTS, PSI_HIGH, PSI_LOW, ToyPourEnv, toy_cost  # noqa: E402

from sst_torch.acquisition import AcquisitionConfig, CollectionConfig, Dataset, collect  # noqa: E402
from sst_torch.cost_model import latent_bounds  # noqa: E402
from sst_torch.errors import ConfigError, InputDataError  # noqa: E402
from sst_torch.policies.sst import SSTPolicyConfig  # noqa: E402
from sst_torch.runner import Runner, RunnerConfig  # noqa: E402
from sst_torch.selection import FoldResult, leave_one_object_out, lowest_mean_cost, summarise_folds  # noqa: E402

D = torch.float64
PSI_BOUNDS = torch.tensor(np.stack([PSI_LOW, PSI_HIGH]), dtype=D)
NAMES = ["cup_a", "cup_b", "cup_c"]
SETTINGS = {
    "uniform": SSTPolicyConfig(n_samples=256),
    "data": SSTPolicyConfig(n_samples=256, data_candidates=64),
}


@pytest.fixture(scope="module")
def collection(tmp_path_factory) -> Dataset:
    theta = {n: torch.tensor(OBJECTS[n], dtype=D) * 10 for n in NAMES}
    env = ToyPourEnv()
    config = CollectionConfig(
        env_id=ENV_ID, iterations=4, seed=1, env_module="sst_toy_env",
        acquisition=AcquisitionConfig(num_restarts=2, raw_samples=64),
    )
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner:
        data, _ = collect(
            objects=NAMES, thetas=torch.stack([theta[n] for n in NAMES]),
            demonstrations={n: torch.tensor(env.demonstrations(n)) for n in NAMES},
            psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(torch.stack(list(theta.values()))),
            runner=runner, config=config, output=tmp_path_factory.mktemp("sel") / "data.pt",
        )
    return data


def _run(data: Dataset, **kw) -> list[FoldResult]:
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner:
        return leave_one_object_out(data, SETTINGS, runner=runner, executions=3, seed=5, **kw)


@pytest.fixture(scope="module")
def baseline(collection: Dataset) -> list[FoldResult]:
    return _run(collection)


def test_each_setting_runs_on_each_left_out_object(collection: Dataset, baseline: list[FoldResult]) -> None:
    results = baseline
    assert [(r.object, r.setting) for r in results] == [(n, s) for n in NAMES for s in SETTINGS]
    for r in results:
        assert len(r.psi) == len(r.costs) == 3 and not any(r.anomaly)
        for psi, cost in zip(r.psi, r.costs):
            assert all(lo - 1e-12 <= p <= hi + 1e-12 for p, lo, hi in zip(psi, PSI_LOW, PSI_HIGH))
            assert cost == pytest.approx(toy_cost(r.object, np.array(psi)), abs=1e-6)  # really simulated
    # the seed is honoured: the same controls again
    again = _run(collection)
    assert [r.psi for r in again] == [r.psi for r in results]
    # the settings are paired: the same reset and policy seeds, so two identical
    # settings under two names execute the same controls at the same costs
    assert all(r.seeds == results[0].seeds and len(set(r.seeds)) == 3 for r in results if r.object == "cup_a")
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner:
        twins = leave_one_object_out(
            collection, {"one": SETTINGS["uniform"], "two": SETTINGS["uniform"]}, runner=runner, executions=3,
            seed=5, objects=["cup_b"],
        )
    assert twins[0].psi == twins[1].psi and twins[0].costs == twins[1].costs
    assert twins[0].psi == next(r.psi for r in results if r.object == "cup_b" and r.setting == "uniform")
    # another seed, other controls
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner:
        other = leave_one_object_out(
            collection, SETTINGS, runner=runner, executions=3, seed=6, objects=["cup_b"]
        )
    assert other[0].psi != twins[0].psi and other[0].seeds != twins[0].seeds


def test_the_left_out_objects_own_data_play_no_part(collection: Dataset, baseline: list[FoldResult]) -> None:
    # replace cup_a's own executions by arbitrary costs: cup_a's fold is unchanged, and
    # the other folds, which see them, change
    changed = Dataset(**{**collection.__dict__, "cost": collection.cost.clone()})
    mine = torch.tensor([o == "cup_a" for o in collection.objects])
    changed.cost[mine] = torch.linspace(0.0, 1.0, int(mine.sum()), dtype=D)
    before, after = baseline, _run(changed)
    for b, a in zip(before, after):
        if b.object == "cup_a":
            assert a.psi == b.psi
    assert any(a.psi != b.psi for a, b in zip(after, before) if b.object != "cup_a")
    only = _run(collection, objects=["cup_b"])  # seeds follow the collection's order
    assert [r.psi for r in only] == [r.psi for r in before if r.object == "cup_b"]


def test_summary_pairs_folds_and_leaves_invalid_executions_out() -> None:
    results = [
        FoldResult("a", "x", [[0.0] * 6] * 3, [0.5, 0.7, math.nan], [False, False, False]),
        FoldResult("a", "y", [[0.0] * 6] * 3, [0.1, 0.3, 0.2], [False, False, True]),
        FoldResult("b", "x", [[0.0] * 6] * 2, [0.4, 0.4], [False, False]),
        FoldResult("b", "y", [[0.0] * 6] * 2, [0.0, 0.2], [False, False]),
    ]
    s = summarise_folds(results, success_below=0.15)
    assert (s["x"]["anomalous"], s["x"]["failed"], s["y"]["anomalous"], s["y"]["failed"]) == (0, 1, 1, 0)
    assert s["y"]["success_share_all"] == pytest.approx(2 / 5)  # the anomalous one is no success
    assert s["x"]["n"] == 4 and s["x"]["mean_cost"] == pytest.approx(0.5)
    assert s["y"]["n"] == 4 and s["y"]["mean_cost"] == pytest.approx(0.15)
    assert s["y"]["fold_means"] == pytest.approx([0.2, 0.1])
    mean, ci, n = s["y"]["minus_reference"]
    assert n == 2 and mean == pytest.approx(((0.2 - 0.6) + (0.1 - 0.4)) / 2) and ci > 0
    assert s["x"]["minus_reference"][0] == 0.0
    assert s["y"]["success_share"] == pytest.approx(2 / 4)
    assert summarise_folds(results, reference="y")["x"]["minus_reference"][0] == pytest.approx(0.35)
    with pytest.raises(ConfigError, match="reference='z' is not one of the settings"):
        summarise_folds(results, reference="z")
    with pytest.raises(InputDataError, match="no fold results"):
        summarise_folds([])


def test_bad_input_is_named(collection: Dataset) -> None:
    runner = Runner(RunnerConfig(n_workers=1, progress=False))
    with pytest.raises(ConfigError, match="settings must map names to SSTPolicyConfig"):
        leave_one_object_out(collection, {"a": {"kappa": 0.0}}, runner=runner)
    with pytest.raises(ConfigError, match="executions=0"):
        leave_one_object_out(collection, SETTINGS, runner=runner, executions=0)
    with pytest.raises(ConfigError, match=r"seed=4294967296 must be an integer in \[0, 2\*\*32\)"):
        leave_one_object_out(collection, SETTINGS, runner=runner, seed=2**32)
    with pytest.raises(InputDataError, match=r"objects \['cup_z'\] were not collected"):
        leave_one_object_out(collection, SETTINGS, runner=runner, objects=["cup_z"])
    bare = replace(collection, config={})
    with pytest.raises(InputDataError, match="no record of its collection"):
        leave_one_object_out(bare, SETTINGS, runner=runner)
    one = replace(collection, config={**collection.config, "objects": ["cup_a"]})
    with pytest.raises(InputDataError, match="leaves no data"):
        leave_one_object_out(one, SETTINGS, runner=runner)


def test_lowest_mean_cost_ranks_a_setting_without_valid_executions_last_and_keeps_the_first_of_a_tie() -> None:
    summary = {"paper": {"mean_cost": 0.3}, "data": {"mean_cost": 0.2}, "none": {"mean_cost": math.nan}}
    assert lowest_mean_cost(summary) == "data"
    assert lowest_mean_cost({"paper": {"mean_cost": 0.2}, "data": {"mean_cost": 0.2}}) == "paper"
    assert lowest_mean_cost({"none": {"mean_cost": math.nan}, "paper": {"mean_cost": 0.9}}) == "paper"
    with pytest.raises(InputDataError, match="no setting"):
        lowest_mean_cost({})
