"""Tests of the experiment protocol on the toy contract env, with real GPs and CPD."""

from __future__ import annotations

import math
import sys
from dataclasses import replace
from pathlib import Path

import pytest
import torch

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from sst_toy_env import ENV_ID  # noqa: E402

from sst_torch.acquisition import AcquisitionConfig, Dataset, derive_seed  # noqa: E402
from sst_torch.errors import ConfigError, InputDataError  # noqa: E402
from sst_torch.experiment import (  # noqa: E402
    METHODS,
    ProtocolConfig,
    read_task_data,
    run_protocol,
    warp_grid,
)
from sst_torch.policies.regress import RegressPolicy, pick_demonstrations  # noqa: E402
from sst_torch.policies.sst import SSTPolicy, SSTPolicyConfig  # noqa: E402
from sst_torch.policies.warp import WarpPolicy  # noqa: E402
from sst_torch.registration import CPDConfig  # noqa: E402
from sst_torch.runner import Runner, RunnerConfig  # noqa: E402
from sst_torch.shape_space import LatentFitConfig, ShapeSpaceConfig  # noqa: E402
from sst_torch.trust_region import TrustRegionConfig  # noqa: E402


def _config(**kw) -> ProtocolConfig:
    base = dict(
        env_id=ENV_ID,
        env_module="sst_toy_env",
        partial_env_kwargs={},
        n_repetitions=1,
        n_shape=4,
        n_policy=2,
        iterations=2,
        executions=2,
        n_components=2,
        shape_space=ShapeSpaceConfig(cpd=CPDConfig(max_iter=30, dtype=torch.float64)),
        acquisition=AcquisitionConfig(num_restarts=2, raw_samples=32),
        policy=SSTPolicyConfig(n_samples=256, latent_fit=LatentFitConfig(n_restarts=1, n_steps=20)),
        seed=1,
    )
    base.update(kw)
    return ProtocolConfig(**base)


def test_protocol_runs_every_method_and_resumes_from_the_cache(tmp_path):
    config = _config()
    runner = Runner(RunnerConfig(n_workers=1, cache_dir=str(tmp_path / "cache"), progress=False))
    data = read_task_data(config)
    result = run_protocol(config, runner=runner, out_dir=tmp_path, data=data, log=lambda s: None)
    rep = result.repetitions[0]
    assert len(rep.split.test_set) == 2
    # 5 methods x 2 test objects x 2 executions.
    assert len(result.executions) == len(METHODS) * 2 * 2
    assert {e.method for e in result.executions} == set(METHODS)
    assert all(math.isfinite(e.cost) and 0 <= e.cost <= 1 for e in result.executions)
    assert set(result.table) == set(METHODS) - {"WARP"}
    out = result.to_json()
    assert set(out) == {
        "SST-W", "FSST-W", "R-W", "SSTpartial-W", "n", "including_anomalous", "per_object", "cost_model_on_test_objects",
        "failed", "unpaired",
    }
    assert out["failed"] == {m: 0 for m in sorted(METHODS)} and out["unpaired"] == {}
    # the SST model's prediction is recorded at every executed control, of every method
    check = out["cost_model_on_test_objects"]
    assert set(check) == set(METHODS) | {"all"}
    assert check["all"]["n"] == sum(not e.anomaly and math.isfinite(e.cost) for e in result.executions)
    assert all(math.isfinite(e.predicted) for e in result.executions)
    sst = [e for e in result.executions if e.method == "SST"]
    mean_pred = sum(e.predicted for e in sst) / len(sst)
    assert check["SST"]["predicted"] == pytest.approx(mean_pred, abs=1e-12)
    assert check["SST"]["simulated"] == pytest.approx(sum(e.cost for e in sst) / len(sst), abs=1e-12)
    # it is the model's posterior mean at the control as executed (WARP's: the canonical
    # object's demonstrations warped, in the object's box), on the object's latent
    warp = WarpPolicy(shape_space=rep.shape_space, demonstrations=data.spec.demonstrations[rep.canonical])
    name = rep.split.test_set[0]
    lo, hi = data.spec.object_psi_bounds[name]
    executed = torch.clamp(warp.candidates(data.spec.clouds[name])[0], lo, hi)
    theta = rep.shape_space.encode(data.spec.clouds[name].to(rep.shape_space.canonical.dtype))
    with torch.no_grad():
        expected = float(rep.cost_model.predict(theta, executed)[0])
    first_warp = next(e for e in result.executions if e.method == "WARP" and e.object == name)
    assert first_warp.predicted == pytest.approx(expected, abs=1e-9)
    # R's control, clamped into the box as executed
    regress = RegressPolicy(
        shape_space=rep.shape_space,
        theta=rep.shape_space.training_latents[[rep.split.shape_set.index(n) for n in rep.split.policy_set]],
        psi=pick_demonstrations(
            [data.spec.demonstrations[n] for n in rep.split.policy_set], seed=derive_seed(config.seed, 0, 7)
        ),
    )
    r_psi = torch.clamp(regress.act_latent(theta), lo, hi)
    with torch.no_grad():
        expected_r = float(rep.cost_model.predict(theta, r_psi)[0])
    assert all(
        e.predicted == pytest.approx(expected_r, abs=1e-9) for e in result.executions if e.method == "R" and e.object == name
    )
    # SST on partial clouds chooses with the partial cloud's latent, but is predicted on
    # the full cloud's, like every other method
    theta_partial = rep.shape_space.encode(
        data.partial_clouds[name].to(rep.shape_space.canonical.dtype), partial=True, fit=config.policy.latent_fit
    )
    policy = SSTPolicy(
        shape_space=rep.shape_space, cost_model=rep.cost_model, psi_bounds=data.spec.object_psi_bounds[name],
        config=replace(config.policy, seed=derive_seed(config.seed, 0, 0, 0, 11)),
    )
    partial_psi = torch.clamp(policy.act_latent(theta_partial), lo, hi)
    with torch.no_grad():
        expected_p = float(rep.cost_model.predict(theta, partial_psi)[0])
    first_partial = next(e for e in result.executions if e.method == "SSTpartial" and e.object == name)
    assert first_partial.predicted == pytest.approx(expected_p, abs=1e-9)
    assert out["n"]["SST-W"] == 4
    assert out["per_object"]["SST-W"][2] == 2  # one sample per test object
    assert out["per_object"]["SST-W"][0] == pytest.approx(out["SST-W"][0])  # equal counts: the same mean
    # the table's figure, recomputed by hand: SST's cost minus WARP's mean on the same object
    warp_mean = {}
    for e in result.executions:
        if e.method == "WARP":
            warp_mean.setdefault(e.object, []).append(e.cost)
    diffs = [e.cost - sum(warp_mean[e.object]) / len(warp_mean[e.object]) for e in result.executions if e.method == "SST"]
    assert out["SST-W"][0] == pytest.approx(sum(diffs) / len(diffs), abs=1e-12)
    # Every method runs on the same objects with the same seeds: the pairing.
    pairs = {}
    for e in result.executions:
        pairs.setdefault(e.method, []).append((e.object, e.seed))
    assert all(p == pairs["WARP"] for p in pairs.values())
    # The collection: 2 policy objects x (2 demonstrations + 2 UCB executions).
    assert (tmp_path / "rep0_dataset.pt").is_file()
    assert rep.cost_model.num_data == 8
    # A second run with the same settings gives the same numbers, from the cache: it
    # runs no simulation (the toy cost is deterministic, so equal costs alone do not say so)
    executed = runner.n_executed
    again = run_protocol(config, runner=runner, out_dir=tmp_path, data=data, log=lambda s: None)
    assert runner.n_executed == executed
    assert [e.cost for e in again.executions] == [e.cost for e in result.executions]
    assert [e.seed for e in again.executions] == [e.seed for e in result.executions]
    # Fig. 3: the first object's demonstration warped onto every object.
    grid = warp_grid(data, config=config, runner=runner)
    assert list(grid) == list(data.spec.catalogue)
    assert all(0 <= c <= 1 for c in grid.values())
    # onto its own shape the warp is the identity: the source's demonstration costs what it
    # costs unwarped (the toy demonstrations sit 4 mm per coordinate off the ideal: 0.019)
    source = data.demonstrated[0]
    assert grid[source] == pytest.approx(0.019, abs=0.01)


def test_protocol_cross_demonstrations_reach_the_collection(tmp_path):
    config = _config(cross_demonstrations=True, methods=("WARP",))
    runner = Runner(RunnerConfig(n_workers=1, progress=False))
    result = run_protocol(config, runner=runner, out_dir=tmp_path, data=read_task_data(config), log=lambda s: None)
    data = Dataset.load(tmp_path / "rep0_dataset.pt")
    policy = list(result.repetitions[0].split.policy_set)
    # 2 policy objects: each runs its own 2 demonstrations, then the other's 2, which use
    # up its 2 iterations
    assert data.source == ["demo"] * 4 + ["cross_demo"] * 4
    for name in policy:
        other = next(n for n in policy if n != name)
        own = [p for o, p, s in zip(data.objects, data.psi, data.source) if o == other and s == "demo"]
        cross = [p for o, p, s in zip(data.objects, data.psi, data.source) if o == name and s == "cross_demo"]
        torch.testing.assert_close(torch.stack(cross), torch.stack(own))
    assert {e.method for e in result.executions} == {"WARP"}


def test_protocol_trust_region_reaches_the_collection(tmp_path):
    config = _config(trust_region=TrustRegionConfig(length_init=0.5), methods=("WARP",))
    runner = Runner(RunnerConfig(n_workers=1, progress=False))
    run_protocol(config, runner=runner, out_dir=tmp_path, data=read_task_data(config), log=lambda s: None)
    data = Dataset.load(tmp_path / "rep0_dataset.pt")
    assert data.config["collection"]["trust_region"]["length_init"] == 0.5
    assert data.source.count("ucb") == 4


def test_bad_protocol_settings():
    with pytest.raises(ConfigError, match="unknown methods"):
        _config(methods=("WARP", "MAGIC"))
    with pytest.raises(ConfigError, match="executions"):
        _config(executions=0)
    for seed in (-1, 2**32):
        with pytest.raises(ConfigError, match=rf"seed={seed} must be an integer in \[0, 2\*\*32\)"):
            _config(seed=seed)
    with pytest.raises(ConfigError, match="cross_demonstrations='yes'"):
        _config(cross_demonstrations="yes")
    with pytest.raises(ConfigError, match="trust_region=True"):
        _config(trust_region=True)
    # the sizes against each other, before any work
    with pytest.raises(ConfigError, match=r"0 < n_policy \(5\) <= n_shape \(4\)"):
        _config(n_policy=5)
    with pytest.raises(ConfigError, match=r"n_policy \(0\)"):
        _config(n_policy=0)
    with pytest.raises(ConfigError, match=r"n_components=4 is too large for PCA on a shape set of n_shape=4 .* <= 3"):
        _config(n_components=4)
    # task data read without partial clouds, given to a protocol with SSTpartial (was a KeyError after the collection)
    without = read_task_data(_config(methods=("WARP",)))
    assert without.partial_clouds == {}
    with pytest.raises(InputDataError, match=r"no partial cloud of \[.*\], which SSTpartial needs; pass data=read_task_data"):
        run_protocol(_config(), runner=Runner(RunnerConfig(progress=False)), data=without, log=lambda s: None)
    # nor features (only FSST reads them), for a protocol with FSST
    assert without.features == {}
    with pytest.raises(InputDataError, match=r"no features of \[.*\], which FSST needs"):
        run_protocol(_config(methods=("WARP", "FSST")), runner=Runner(RunnerConfig(progress=False)), data=without,
                     log=lambda s: None)
    # settings groups given as dicts, and env kwargs of None (which mean none)
    for name in ("shape_space", "acquisition", "cost_model", "policy"):
        with pytest.raises(ConfigError, match=rf"{name}=\{{'seed': 1\}} must be a \w+Config"):
            _config(**{name: {"seed": 1}})
    assert _config(env_kwargs=None).env_kwargs == {} and _config(partial_env_kwargs=None).partial_env_kwargs == {}
    with pytest.raises(ConfigError, match="env_kwargs=3 must be a mapping"):
        _config(env_kwargs=3)
    # the policy objects' choice of SST's data candidates
    assert _config(select_data_candidates=[0, 64]).select_data_candidates == (0, 64)
    for bad, match in (((0, 0), "repeats a value"), ((-1,), "integers >= 0"), ("0,64", "integers >= 0"),
                       ((0, True), "integers >= 0"), ((0.5,), "integers >= 0")):
        with pytest.raises(ConfigError, match=rf"select_data_candidates=.*{match}"):
            _config(select_data_candidates=bad)
    with pytest.raises(ConfigError, match="select_executions=0 must be an integer >= 1"):
        _config(select_data_candidates=(0, 64), select_executions=0)
    # the choice leaves each policy object out in turn: named before any collection
    with pytest.raises(ConfigError, match=r"needs n_policy >= 2 \(got 1\)"):
        _config(select_data_candidates=(0, 64), n_policy=1)


def test_protocol_draws_its_splits_from_the_objects_read(tmp_path):
    from sst_torch.acquisition import read_task
    from sst_torch.experiment import TaskData

    config = _config(methods=("WARP",))
    spec = read_task(ENV_ID, env_module="sst_toy_env", seed=config.seed)
    read = list(spec.catalogue)[:5]  # task data for 5 of the catalogue's objects
    sub = replace(spec, clouds={n: spec.clouds[n] for n in read},
                  demonstrations={n: spec.demonstrations[n] for n in read},
                  object_psi_bounds={n: spec.object_psi_bounds[n] for n in read})
    assert len(spec.catalogue) > 5
    result = run_protocol(config, runner=Runner(RunnerConfig(n_workers=1, progress=False)), out_dir=tmp_path,
                          data=TaskData(sub, {}, {}), log=lambda s: None)  # (was a KeyError on an object not read)
    split = result.repetitions[0].split
    assert set(split.shape_set) | set(split.test_set) <= set(read)
    # Fig. 3 on the same data: the objects read (was a KeyError on the first one not read)
    grid = warp_grid(TaskData(sub, {}, {}), config=config, runner=Runner(RunnerConfig(n_workers=1, progress=False)))
    assert list(grid) == read and all(0 <= c <= 1 for c in grid.values())


def test_protocol_warns_where_warp_cannot_weight_its_demonstrations_equally(tmp_path):
    # the toy cups have two demonstrations each: three executions run the first twice
    from sst_torch.errors import SSTWarning

    config = _config(methods=("WARP",), executions=3)
    lines = []
    with pytest.warns(SSTWarning, match="executions=3 is not a multiple of the 2 demonstrations"):
        result = run_protocol(config, runner=Runner(RunnerConfig(n_workers=1, progress=False)), out_dir=tmp_path,
                              data=read_task_data(config), log=lines.append)
    assert any("use a multiple of 2" in line for line in lines)
    assert len(result.executions) == 3 * len(result.repetitions[0].split.test_set)


@pytest.mark.parametrize("value", [math.nan, math.inf])
def test_protocol_records_a_non_finite_control_as_failed_and_unpredicted(tmp_path, monkeypatch, value):
    # fault injection: a regression that returns NaN or inf (e.g. from a degenerate training
    # set); an infinite control is not clipped onto the bound and run
    monkeypatch.setattr(RegressPolicy, "act_latent", lambda self, theta: torch.full((6,), value, dtype=torch.float64))
    config = _config(methods=("WARP", "R"))
    runner = Runner(RunnerConfig(n_workers=1, progress=False))
    lines = []
    result = run_protocol(config, runner=runner, out_dir=tmp_path, data=read_task_data(config), log=lines.append)
    assert any("R gave a non-finite control" in line for line in lines)
    assert any("8 test executions (4 failed, 4 of them not run: {'R': 4})" in line for line in lines)
    r = [e for e in result.executions if e.method == "R"]
    warp = [e for e in result.executions if e.method == "WARP"]
    assert len(r) == 4 and len(warp) == 4
    # the NaN control was not run: a failed execution, with no prediction
    assert all(math.isnan(e.cost) and math.isnan(e.predicted) for e in r)
    # the other method's executions are untouched, and the summary leaves the failures out
    assert all(math.isfinite(e.cost) and math.isfinite(e.predicted) for e in warp)
    check = result.to_json()["cost_model_on_test_objects"]
    assert check["WARP"]["n"] == 4 and check["all"]["n"] == 4
    assert "R" not in check  # no valid execution
    assert result.table == {}  # R has no finite execution to compare with WARP
    assert result.to_json()["failed"] == {"R": 4, "WARP": 0}  # but its failures are on record


def test_protocol_summarises_the_objects_where_warp_ran(tmp_path, monkeypatch):
    # fault injection: WARP's controls on the first test object are non-finite, so it has
    # no valid execution there to pair the others with; the run still gives its table
    calls = []
    candidates = WarpPolicy.candidates

    def first_fails(self, cloud, **kwargs):
        calls.append(1)
        out = candidates(self, cloud, **kwargs)
        return torch.full_like(out, math.nan) if len(calls) == 1 else out

    monkeypatch.setattr(WarpPolicy, "candidates", first_fails)
    config = _config(methods=("WARP", "R"))
    runner = Runner(RunnerConfig(n_workers=1, progress=False))
    result = run_protocol(config, runner=runner, out_dir=tmp_path, data=read_task_data(config), log=lambda s: None)
    first = result.repetitions[0].split.test_set[0]
    assert all(math.isnan(e.cost) for e in result.executions if e.method == "WARP" and e.object == first)
    # R's 2 executions on the other test object are scored, its 2 on the first counted
    assert result.table["R"][2] == 2 and result.table_per_object["R"][2] == 1
    assert result.unpaired_executions == {"R": 2}
    summary = result.to_json()
    assert summary["unpaired"] == {"R": 2} and summary["failed"] == {"R": 0, "WARP": 2}


def test_protocol_refuses_cross_demonstrations_beyond_the_iterations_before_any_fit(monkeypatch):
    from sst_torch.shape_space import ShapeSpace

    def no_fit(*args, **kwargs):
        raise AssertionError("the shape space was fitted before the settings were checked")

    config = _config(cross_demonstrations=True, iterations=1, methods=("WARP",))
    data = read_task_data(config)
    monkeypatch.setattr(ShapeSpace, "fit", no_fit)
    runner = Runner(RunnerConfig(n_workers=1, progress=False))
    # 2 policy objects with 2 demonstrations each: 2 cross executions, beyond 1 iteration
    with pytest.raises(ConfigError, match="gives an object 2 executions .* exceed iterations=1"):
        run_protocol(config, runner=runner, data=data, log=lambda s: None)


def test_a_result_without_any_valid_warp_execution_has_an_empty_table():
    from sst_torch.evaluation import Execution
    from sst_torch.experiment import ProtocolResult

    ex = [Execution(0, "a", "WARP", 1, math.nan), Execution(0, "a", "SST", 1, 0.2),
          Execution(0, "b", "WARP", 2, 0.1, anomaly=True), Execution(0, "b", "SST", 2, 0.3)]
    result = ProtocolResult.from_executions(ex)  # (raised InputDataError before)
    assert result.table == {} and result.table_per_object == {}
    assert result.unpaired_executions == {"SST": 2}
    # counted with the anomalous ones, WARP's anomalous 0.1 on b pairs SST's 0.3 there
    assert result.table_including_anomalous["SST"][0] == pytest.approx(0.2)
    assert result.to_json()["unpaired"] == {"SST": 2}


def test_protocol_chooses_the_data_candidates_on_the_policy_objects_alone(tmp_path):
    config = _config(methods=("WARP", "SST", "FSST"), select_data_candidates=(0, 64), select_executions=2)
    runner = Runner(RunnerConfig(n_workers=1, cache_dir=str(tmp_path / "cache"), progress=False))
    data = read_task_data(config)
    result = run_protocol(config, runner=runner, out_dir=tmp_path, data=data, log=lambda s: None)
    rep = result.repetitions[0]
    chosen = rep.selection
    assert list(chosen["summary"]) == ["data_candidates=0", "data_candidates=64"]
    means = {name: s["mean_cost"] for name, s in chosen["summary"].items()}
    assert chosen["chosen"] == (64 if means["data_candidates=64"] < means["data_candidates=0"] else 0)
    # every fold is a policy object left out, executed for real; no test object is used
    folds = chosen["folds"]
    assert sorted({f["object"] for f in folds}) == sorted(rep.split.policy_set)
    assert not {f["object"] for f in folds} & set(rep.split.test_set)
    assert len(folds) == 2 * len(rep.split.policy_set) and all(len(f["costs"]) == 2 for f in folds)
    costs = [c for f in folds if f["setting"] == "data_candidates=0" for c in f["costs"]]
    assert means["data_candidates=0"] == pytest.approx(sum(costs) / len(costs))
    # the JSON records it, by repetition
    assert result.to_json()["selection"]["0"]["chosen"] == chosen["chosen"]
    # the test phase is the run with the chosen value given: the same SST and FSST
    # controls (so the same costs, from the cache, and predictions), and WARP's unchanged
    given = replace(config, select_data_candidates=(), policy=replace(config.policy, data_candidates=chosen["chosen"]))
    executed = runner.n_executed
    again = run_protocol(given, runner=runner, out_dir=tmp_path, data=data, log=lambda s: None)
    assert runner.n_executed == executed
    key = [(e.object, e.method, e.seed, e.cost, e.predicted) for e in result.executions]
    assert key == [(e.object, e.method, e.seed, e.cost, e.predicted) for e in again.executions]
    assert again.repetitions[0].selection is None and "selection" not in again.to_json()
