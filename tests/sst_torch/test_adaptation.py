"""Tests of :func:`sst_torch.adaptation.adapt`: transfer, then UCB trials on the new object."""

from __future__ import annotations

import copy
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

from sst_toy_env import ENV_ID, OBJECTS, PSI_HIGH, PSI_LOW, ToyPourEnv, targets, toy_cost  # noqa: E402

from sst_torch.acquisition import (  # noqa: E402
    AcquisitionConfig,
    CollectionConfig,
    Dataset,
    collect,
    derive_seed,
    job_seed,
)
from sst_torch.adaptation import AdaptationConfig, adapt  # noqa: E402
from sst_torch.cost_model import CostModelConfig, latent_bounds  # noqa: E402
from sst_torch.errors import ConfigError, DroppedDataWarning, ImputedDataWarning, InputDataError  # noqa: E402
from sst_torch.policies import SSTPolicy, SSTPolicyConfig  # noqa: E402
from sst_torch.registration import CPDConfig  # noqa: E402
from sst_torch.runner import Runner, RunnerConfig  # noqa: E402
from sst_torch.shape_space import ShapeSpace, ShapeSpaceConfig  # noqa: E402

D = torch.float64
PSI_BOUNDS = torch.tensor(np.stack([PSI_LOW, PSI_HIGH]), dtype=D)
POLICY = ["cup_a", "cup_b", "cup_c"]
NEW = "cup_f"
FAST = AcquisitionConfig(num_restarts=2, raw_samples=64)


def cloud(name: str, seed: int = 0) -> torch.Tensor:
    return torch.tensor(ToyPourEnv(n_points=120).cloud(name, np.random.default_rng(seed)))


@pytest.fixture(scope="module")
def runner(tmp_path_factory: pytest.TempPathFactory):
    """One worker and its cache for the module (each test counts the simulations it adds)."""
    cache = tmp_path_factory.mktemp("adaptation") / "cache"
    with Runner(RunnerConfig(n_workers=1, progress=False, cache_dir=str(cache))) as runner:
        yield runner


@pytest.fixture(scope="module")
def collection(runner: Runner):
    """A shape space of the toy cups, and a small UCB collection on three of them."""
    config = ShapeSpaceConfig(n_components=2, cpd=CPDConfig(low_rank=None))
    space = ShapeSpace.fit([cloud(n) for n in OBJECTS], config=config, canonical=0)
    thetas = torch.stack([space.encode(cloud(n, seed=1)).to(D) for n in POLICY])
    env = ToyPourEnv()
    data, model = collect(
        objects=POLICY, thetas=thetas, demonstrations={n: torch.tensor(env.demonstrations(n)) for n in POLICY},
        psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(space.training_latents), runner=runner,
        config=CollectionConfig(env_id=ENV_ID, iterations=3, seed=2, acquisition=FAST, env_module="sst_toy_env",
                                # (warm-started fits: fast, and a rerun of adapt must still repeat its controls)
                                cost_model=CostModelConfig(warm_start=True)),
    )
    policy = SSTPolicy(shape_space=space, cost_model=model, psi_bounds=PSI_BOUNDS,
                       config=SSTPolicyConfig(n_samples=512, seed=4))
    return policy, data, policy.latent(cloud(NEW, seed=3))


def run_adaptation(runner, collection, *, config, env_kwargs=None, initial=None):
    """``adapt`` on the new cup, and the simulations it ran (not found in the cache)."""
    policy, data, theta = collection
    before = runner.n_executed
    out = adapt(policy, theta, data=data, runner=runner, env_id=ENV_ID, object=NEW, env_kwargs=env_kwargs,
                env_module="sst_toy_env", config=config, initial=initial)
    return out, runner.n_executed - before


def test_adapt_starts_from_sst_refits_on_all_data_and_resumes_from_the_cache(runner, collection) -> None:
    policy, data, theta = collection
    before = policy.cost_model.all_count
    config = AdaptationConfig(trials=5, acquisition=FAST, seed=1)
    out, executed = run_adaptation(runner, collection, config=config)
    trials = out.trials
    assert executed == 5 and len(trials) == 5
    assert trials.source == ["transfer"] + ["ucb"] * 4 and trials.rounds == [0, 1, 2, 3, 4]
    # the first trial is SST's transfer, every trial stays in the object's box and was executed on it
    assert torch.equal(trials.psi[0], policy.act_latent(theta))
    assert ((trials.psi >= PSI_BOUNDS[0]) & (trials.psi <= PSI_BOUNDS[1])).all()
    assert trials.objects == [NEW] * 5 and torch.equal(trials.theta, theta.expand(5, -1))
    for p, c in zip(trials.psi, trials.cost):
        assert c.item() == pytest.approx(toy_cost(NEW, p.numpy()), abs=1e-5)
    # the trials' env seeds: the adaptation's own (tag 23, last), never a collection's job_seed
    assert trials.seeds == [derive_seed(1, t, 0, 23) for t in range(1, 6)]
    assert not set(trials.seeds) & {job_seed(1, i, e) for i in range(30) for e in range(100)}
    # the collection's model is left as it was; the adapted one holds the collection and the trials
    assert policy.cost_model.all_count == before == len(data)
    assert out.model.all_count == len(data) + 5 and out.policy.cost_model is out.model
    assert torch.equal(out.model.all_data[0][len(data):, -6:], trials.psi)
    # the recommendation: the trial the adapted model scores best
    with torch.no_grad():
        scores = out.policy.score(theta, trials.psi)
    assert out.best_index == int(scores.argmin()) and torch.equal(out.best_psi, trials.psi[out.best_index])
    assert out.best_score == pytest.approx(float(scores.min()))
    assert not out.stopped_early
    # the trials taught the model the new cup: its prediction there moved to what was simulated
    with torch.no_grad():
        was, _ = policy.cost_model.predict(theta, trials.psi)
        now, _ = out.model.predict(theta, trials.psi)
    assert (now - trials.cost).abs().mean() < (was - trials.cost).abs().mean()
    # run again on the same cache: the same trials, none simulated twice
    again, executed = run_adaptation(runner, collection, config=config)
    assert executed == 0 and torch.equal(again.trials.psi, trials.psi) and again.best_index == out.best_index
    summary = out.summary()
    assert summary["cost"] == pytest.approx(trials.cost.tolist()) and summary["best_index"] == out.best_index


def test_adapt_with_kept_hyperparameters_conditions_the_collections_model(runner, collection) -> None:
    policy, data, theta = collection
    config = AdaptationConfig(trials=4, acquisition=FAST, seed=1, hyperparameters="keep")
    out, _ = run_adaptation(runner, collection, config=config)
    refit, _ = run_adaptation(runner, collection, config=replace(config, hyperparameters="refit"))
    # the same first trial (SST's choice on the collection's model); the kernel the collection's
    kept = out.model.model.covar_module.state_dict()
    for name, value in policy.cost_model.model.covar_module.state_dict().items():
        torch.testing.assert_close(kept[name], value, msg=name)
    assert torch.equal(out.trials.psi[0], refit.trials.psi[0]) and out.model.all_count == len(data) + 4
    assert any(not torch.equal(kept[n], v) for n, v in refit.model.model.covar_module.state_dict().items())
    # it is the collection's model conditioned on the collection and the trials
    both = data.joined(out.trials)
    expected = copy.deepcopy(policy.cost_model).condition(both.theta, both.psi, both.model_cost)
    with torch.no_grad():
        for a, b in zip(out.model.predict(theta, out.trials.psi), expected.predict(theta, out.trials.psi)):
            torch.testing.assert_close(a, b)
        was, _ = policy.cost_model.predict(theta, out.trials.psi)
        now, _ = out.model.predict(theta, out.trials.psi)
    assert (now - out.trials.cost).abs().mean() < (was - out.trials.cost).abs().mean()
    assert out.trials.config["adaptation"]["hyperparameters"] == "keep"


def test_adapted_data_continue_to_the_next_object_and_refuse_a_collection_resume(runner, collection,
                                                                                tmp_path: Path) -> None:
    policy, data, theta = collection
    config = AdaptationConfig(trials=3, acquisition=FAST, seed=6)
    out, _ = run_adaptation(runner, collection, config=config)
    # the data the adapted model holds: the collection's rows, then the trials, with the record of both
    assert len(out.data) == len(data) + 3 == out.model.all_count
    assert out.data.objects == data.objects + [NEW] * 3 and out.data.seeds == data.seeds + out.trials.seeds
    assert torch.equal(out.data.psi, torch.cat([data.psi, out.trials.psi]))
    X, y = out.model.all_data  # (the model was fitted on exactly these rows and costs)
    assert torch.equal(X[:, -6:], out.data.psi) and torch.equal(X[:, :-6], out.data.theta)
    assert torch.equal(y, out.data.model_cost)
    assert out.data.config["objects"] == data.config["objects"] == POLICY
    assert [a["object"] for a in out.data.config["adaptations"]] == [NEW]
    assert out.data.config["adaptations"][0]["adaptation"]["seed"] == 6
    assert out.data.config["adaptations"][0]["adaptation"]["trials"] == 3
    assert "adaptations" not in data.config and len(data) == policy.cost_model.all_count  # (left as it was)
    # continual transfer: the next object starts from the adapted model and its data
    nxt = SSTPolicy(shape_space=out.policy.shape_space, cost_model=out.model, psi_bounds=PSI_BOUNDS,
                    config=out.policy.config)
    second = adapt(nxt, nxt.latent(cloud("cup_e", seed=3)), data=out.data, runner=runner, env_id=ENV_ID,
                   object="cup_e", env_module="sst_toy_env", config=replace(config, trials=2))
    assert second.model.all_count == len(second.data) == len(data) + 5
    assert second.data.adapted_objects == [NEW, "cup_e"]
    assert second.data.objects[-5:] == [NEW] * 3 + ["cup_e"] * 2
    # the adapted data saved and loaded keep every row; collect refuses to resume them as its own
    path = tmp_path / "adapted.pt"
    second.data.save(path)
    loaded = Dataset.load(path)
    assert loaded.objects == second.data.objects and torch.equal(loaded.cost, second.data.cost)
    assert loaded.config["adaptations"] == second.data.config["adaptations"]
    with pytest.raises(ConfigError, match=r"adapted collection \(it holds adaptation trials on \['cup_f', 'cup_e'\]"):
        collect(objects=POLICY, thetas=data.theta[[data.objects.index(o) for o in POLICY]],
                demonstrations={n: torch.tensor(ToyPourEnv().demonstrations(n)) for n in POLICY},
                psi_bounds=PSI_BOUNDS, theta_bounds=out.model.theta_bounds, runner=runner,
                config=CollectionConfig(env_id=ENV_ID, iterations=3, seed=2, acquisition=FAST,
                                        env_module="sst_toy_env", cost_model=CostModelConfig(warm_start=True)),
                output=path, resume=True)
    # joining datasets of two shape spaces is refused
    with pytest.raises(InputDataError, match="cannot join a dataset of 3-d latents to one of 2-d"):
        data.joined(replace(out.trials, theta=torch.zeros(3, 3, dtype=D)))


def test_joined_datasets_keep_every_row_and_price_anomalies_over_both() -> None:
    def rows(objects, cost, anomaly, theta):
        n = len(objects)
        return Dataset(objects=objects, theta=torch.full((n, 2), theta, dtype=D), psi=torch.zeros(n, 6, dtype=D),
                       cost=torch.tensor(cost, dtype=D), seeds=list(range(n)), source=["demo"] * n, rounds=[0] * n,
                       errors=[None] * n, anomaly=anomaly, config={"objects": ["x"]})

    first, second = rows(["x", "x"], [0.2, 0.7], [False, False], 0.0), rows(["y"], [5.0], [True], 1.0)
    both = first.joined(second)
    assert both.objects == ["x", "x", "y"] and both.seeds == [0, 1, 0] and both.anomaly == [False, False, True]
    assert both.theta[:, 0].tolist() == [0.0, 0.0, 1.0]
    # an anomalous row enters the fit at the worst valid cost of both parts (here the first's)
    assert both.model_cost.tolist() == [0.2, 0.7, 0.7] and second.model_cost.isnan().all()
    # the record is copied: changing the joined one leaves the first's as it was
    both.config["objects"].append("y")
    assert first.config == {"objects": ["x"]}
    # empty parts: an empty dataset's `0 x 0` latents are no obstacle
    assert Dataset().joined(second).theta.shape == (1, 2) and len(first.joined(Dataset())) == 2
    assert len(Dataset().joined(Dataset())) == 0


def test_adapt_stops_at_the_target_and_runs_batches(runner, collection) -> None:
    # every toy cost is at most 1: the transfer reaches the target, and nothing more runs
    out, executed = run_adaptation(runner, collection,
                                   config=AdaptationConfig(trials=4, target=1.0, acquisition=FAST, seed=2))
    assert executed == 1 and len(out.trials) == 1 and out.stopped_early and out.best_index == 0
    # q = 2 per UCB round, the last one cut to the trials left
    out, executed = run_adaptation(runner, collection,
                                   config=AdaptationConfig(trials=4, acquisition=replace(FAST, batch=2), seed=3))
    assert executed == 4 and out.trials.rounds == [0, 1, 1, 2]
    assert not torch.equal(out.trials.psi[1], out.trials.psi[2])
    # the ablation: the later trials drawn uniformly in the box, seeded, refitted and recommended alike
    config = AdaptationConfig(trials=3, acquisition=FAST, seed=3, proposals="random")
    out, executed = run_adaptation(runner, collection, config=config)
    again, _ = run_adaptation(runner, collection, config=config)
    assert executed == 2 and out.trials.source == ["transfer", "random", "random"]  # (the transfer: cached above)
    assert torch.equal(again.trials.psi, out.trials.psi) and out.model.all_count == len(collection[1]) + 3
    assert ((out.trials.psi >= PSI_BOUNDS[0]) & (out.trials.psi <= PSI_BOUNDS[1])).all()
    ucb, _ = run_adaptation(runner, collection, config=replace(config, proposals="ucb"))
    assert torch.equal(ucb.trials.psi[0], out.trials.psi[0]) and not torch.equal(ucb.trials.psi[1:], out.trials.psi[1:])


def test_adapt_takes_gp_ucb_beta_at_the_index_of_the_trial_to_come(runner, collection, monkeypatch) -> None:
    # GP-UCB's beta_t grows with the execution's index, counted as collect counts a policy
    # object's: SST's choice is trial 1, so the first UCB trial is step 2
    steps = []
    beta_at = AcquisitionConfig.beta_at
    monkeypatch.setattr(AcquisitionConfig, "beta_at", lambda self, step: steps.append(step) or beta_at(self, step))
    acquisition = replace(FAST, beta_schedule="gp-ucb")
    run_adaptation(runner, collection, config=AdaptationConfig(trials=4, acquisition=acquisition, seed=5))
    assert steps == [2, 3, 4]
    steps.clear()  # (an initial control is trial 2; q = 2 takes the beta_t of its first)
    initial = PSI_BOUNDS.mean(dim=0, keepdim=True)
    run_adaptation(runner, collection, config=AdaptationConfig(trials=5, acquisition=replace(acquisition, batch=2),
                                                               seed=5), initial=initial)
    assert steps == [3, 5]


def test_adapt_tries_the_initial_controls_after_sst_and_before_ucb(runner, collection) -> None:
    policy, data, theta = collection
    initial = torch.tensor(targets(NEW), dtype=D)  # (the toy cup's two ideal controls, as a baseline would give)
    out, executed = run_adaptation(runner, collection, config=AdaptationConfig(trials=4, acquisition=FAST, seed=7),
                                   initial=initial)
    trials = out.trials
    assert executed == 4 and trials.source == ["transfer", "initial", "initial", "ucb"]
    assert trials.rounds == [0, 1, 1, 2]
    assert torch.equal(trials.psi[0], policy.act_latent(theta)) and torch.equal(trials.psi[1:3], initial)
    assert trials.seeds == [derive_seed(7, t, 0, 23) for t in range(1, 5)]
    assert trials.config["initial"] == initial.tolist()
    # the ideal controls cost (almost) nothing, so the recommendation is one of them or as good
    assert trials.cost[1:3].max() < 1e-3 and float(trials.cost[out.best_index]) < 1e-3
    assert out.model.all_count == len(data) + 4
    # recommend="observed": the same trials (all from the cache), the lowest simulated cost recommended
    seen, executed = run_adaptation(runner, collection, initial=initial,
                                    config=AdaptationConfig(trials=4, acquisition=FAST, seed=7, recommend="observed"))
    assert executed == 0 and torch.equal(seen.trials.psi, trials.psi)
    assert seen.best_index == int(trials.cost.argmin()) and seen.trials.config["adaptation"]["recommend"] == "observed"
    # in a noisy env the same control three times: the model scores the three alike (its
    # pick: the first), the lowest observed cost is the luckiest reset's (at seed 10 not
    # the first's, so the two rules pick different trials)
    same = initial[:1].repeat(3, 1)
    for recommend in ("model", "observed"):
        noisy, _ = run_adaptation(runner, collection, env_kwargs={"cost_noise": 0.05}, initial=same,
                                  config=AdaptationConfig(trials=4, acquisition=FAST, seed=10, recommend=recommend))
        if recommend == "model":
            assert noisy.best_index == 1 and len(set(noisy.trials.cost[1:4].tolist())) == 3
        else:
            assert noisy.best_index == 1 + int(noisy.trials.cost[1:4].argmin()) != 1
    # refused before anything runs, the value named
    before = runner.n_executed
    kw = dict(config=AdaptationConfig(trials=3, acquisition=FAST))
    for bad, error, match in (
        (initial[0], InputDataError, r"initial must be an `m x 6` tensor of controls \(m >= 1\); got shape \(6,\)"),
        (initial.new_full((1, 6), math.nan), InputDataError, "non-finite control"),
        (PSI_BOUNDS[1:] + 0.01, InputDataError, r"initial controls \[0\] lie outside the policy's box"),
        (initial.repeat(2, 1), ConfigError, r"4 initial controls do not fit in trials=3 after SST's choice"),
    ):
        with pytest.raises(error, match=match):
            run_adaptation(runner, collection, initial=bad, **kw)
    assert runner.n_executed == before


def test_adapt_does_not_recommend_a_failed_trial(runner, collection) -> None:
    policy, data, _ = collection
    # the env raises wherever x1 > 0: those trials fail (NaN, left out of the fit) and are not recommended
    with pytest.warns(DroppedDataWarning, match="simulated failure") as caught:
        out, _ = run_adaptation(runner, collection, env_kwargs={"raise_above_x": 0.0},
                                config=AdaptationConfig(trials=4, acquisition=FAST, seed=4))
    failed = [not math.isfinite(c) for c in out.trials.cost.tolist()]
    assert failed == [bool(p[0] > 0) for p in out.trials.psi]
    assert any(failed) and not all(failed)
    assert not failed[out.best_index]
    assert out.summary()["left_out"] == failed
    # each failed trial named once, in the round it ran
    named = [w for w in caught if issubclass(w.category, DroppedDataWarning)]
    assert len(named) == sum(failed) and all("Adaptation trial" in str(w.message) for w in named)
    assert out.model.all_count == len(data) + 4 and out.model.num_data == len(data) + 4 - sum(failed)
    # where x1 < 0 the env flags the simulation anomalous (cost 14): fitted at the worst
    # valid cost, named, and not recommended either
    with pytest.warns(ImputedDataWarning, match="flagged anomalous") as caught:
        out, _ = run_adaptation(runner, collection, env_kwargs={"anomaly_below_x": 0.0},
                                config=AdaptationConfig(trials=4, acquisition=FAST, seed=5))
    flagged = [bool(p[0] < 0) for p in out.trials.psi]
    assert out.trials.anomaly == flagged and any(flagged) and not all(flagged)
    assert out.summary()["left_out"] == flagged and not flagged[out.best_index]
    assert out.model.num_data == len(data) + 4  # (in the fit, at the worst valid cost)
    assert len([w for w in caught if issubclass(w.category, ImputedDataWarning)]) == sum(flagged)


def test_adapt_refuses_bad_input(runner, collection) -> None:
    policy, data, theta = collection
    for bad, match in (
        (dict(trials=0), "trials=0"), (dict(trials=True), "trials"), (dict(target=math.nan), "target=nan"),
        (dict(seed=-1), r"seed=-1 must be an integer in \[0, 2\*\*32\)"), (dict(seed=2**32), "seed=4294967296"),
        (dict(acquisition={"beta": 2.0}), "AcquisitionConfig"),
        (dict(proposals="sobol"), "proposals='sobol' is unknown"),
        (dict(recommend="best"), "recommend='best' is unknown; use one of \\['model', 'observed'\\]"),
        (dict(hyperparameters="fixed"), "hyperparameters='fixed' is unknown; use one of \\['refit', 'keep'\\]"),
    ):
        with pytest.raises(ConfigError, match=match):
            AdaptationConfig(**bad)
    before = runner.n_executed
    kw = dict(runner=runner, env_id=ENV_ID, object=NEW, env_module="sst_toy_env")
    with pytest.raises(InputDataError, match="theta"):
        adapt(policy, torch.zeros(3, dtype=D), data=data, **kw)
    with pytest.raises(InputDataError, match="no executions"):
        adapt(policy, theta, data=Dataset(), **kw)
    wrong = replace(data, theta=torch.zeros(len(data), 3, dtype=D))
    with pytest.raises(InputDataError, match="3-d latents"):
        adapt(policy, theta, data=wrong, **kw)
    fewer = Dataset(**{f: getattr(data, f)[:-1] for f in ("objects", "theta", "psi", "cost", "seeds", "source",
                                                           "rounds", "errors", "anomaly")})
    with pytest.raises(InputDataError, match=f"holds {len(data) - 1} executions but the policy's cost model"):
        adapt(policy, theta, data=fewer, **kw)
    with pytest.raises(ConfigError, match="AdaptationConfig"):
        adapt(policy, theta, data=data, config={"trials": 3}, **kw)
    assert runner.n_executed == before  # (refused before anything ran)
    # a mistyped object: every trial fails in the env, which ends in an error naming the first failure
    message = "Every one of the 2 trials on 'cup_nope' in sst_test/ToyPour-v0 .* The first failure: "
    with pytest.warns(DroppedDataWarning), pytest.raises(InputDataError, match=message):
        adapt(policy, theta, data=data, config=AdaptationConfig(trials=2, acquisition=FAST),
              **(kw | {"object": "cup_nope"}))
