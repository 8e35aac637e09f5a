"""Tests of :mod:`sst_torch.acquisition`: UCB proposals and the collection loop."""

from __future__ import annotations

import math
import re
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

from sst_torch.acquisition import (  # noqa: E402
    AcquisitionConfig,
    CollectionConfig,
    Dataset,
    collect,
    derive_seed,
    job_seed,
    propose_controls,
)
from sst_torch.cost_model import CostModel, latent_bounds  # noqa: E402
from sst_torch.errors import ConfigError, DroppedDataWarning, InputDataError  # noqa: E402
from sst_torch.runner import JobResult, Runner, RunnerConfig  # noqa: E402

D = torch.float64
PSI_BOUNDS = torch.tensor(np.stack([PSI_LOW, PSI_HIGH]), dtype=D)
THETA = {name: torch.tensor(rh, dtype=D) * 10 for name, rh in OBJECTS.items()}  # (radius, height)
FAST = AcquisitionConfig(num_restarts=2, raw_samples=64, mc_samples=64)


def fitted_model(n: int = 80, seed: int = 0) -> CostModel:
    rng = np.random.default_rng(seed)
    names = list(OBJECTS)[:3]
    obj = rng.integers(0, 3, n)
    psi = rng.uniform(PSI_LOW, PSI_HIGH, (n, 6))
    psi[: 2 * 3] = np.concatenate([ToyPourEnv().demonstrations(m) for m in names])
    obj[: 2 * 3] = np.repeat(np.arange(3), 2)
    cost = [toy_cost(names[o], p) for o, p in zip(obj, psi)]
    theta = torch.stack([THETA[names[o]] for o in obj])
    return CostModel(psi_bounds=PSI_BOUNDS).fit(theta, torch.tensor(psi), torch.tensor(cost))


def test_derived_seeds_are_pinned_31_bit_and_distinct() -> None:
    # the runner's cache keys and every committed result hold these seeds: a change to
    # the derivation would silently re-run (and change) every recorded execution
    assert job_seed(0, 0, 0) == derive_seed(0, 0, 0) == 1484405855
    assert job_seed(3, 100, 7) == 1354803550
    assert derive_seed(0, 1) == 1982462498 and derive_seed(0, 1, 7) == 126994665
    seeds = {derive_seed(s, i, e) for s in range(3) for i in range(4) for e in range(20)}
    assert len(seeds) == 240 and all(0 <= x < 2**31 for x in seeds)
    assert derive_seed(np.int64(3), np.int32(100), 7) == job_seed(3, 100, 7)


def test_settings_are_validated() -> None:
    with pytest.raises(ConfigError, match="beta=-1"):
        AcquisitionConfig(beta=-1.0)
    with pytest.raises(ConfigError, match="beta"):
        AcquisitionConfig(beta=float("nan"))
    with pytest.raises(ConfigError, match="batch=0"):
        AcquisitionConfig(batch=0)
    with pytest.raises(ConfigError, match="iterations"):
        CollectionConfig(env_id=ENV_ID, iterations=-1)
    with pytest.raises(ConfigError, match="raw_samples=4 must be at least num_restarts=8"):  # (botorch's RuntimeError, after the demos)
        AcquisitionConfig(raw_samples=4)
    with pytest.raises(ConfigError, match=r"seed=-1 must be an integer in \[0, 2\*\*32\)"):
        CollectionConfig(env_id=ENV_ID, seed=-1)
    # (derive_seed splits a larger seed into 32-bit words: another seed's jobs)
    assert job_seed(2**32, 3, 0) == job_seed(0, 1, 3)
    with pytest.raises(ConfigError, match=r"seed=4294967296 must be an integer in \[0, 2\*\*32\).*another seed's"):
        CollectionConfig(env_id=ENV_ID, seed=2**32)
    assert CollectionConfig(env_id=ENV_ID, seed=2**32 - 1).seed == 2**32 - 1
    with pytest.raises(ConfigError, match="derive_seed takes integers >= 0"):
        derive_seed(-1, 2)
    assert CollectionConfig(env_id=ENV_ID, env_kwargs=None).to_dict()["env_kwargs"] == {}  # as read_task takes None
    with pytest.raises(ConfigError, match="env_kwargs must be a dict"):
        CollectionConfig(env_id=ENV_ID, env_kwargs=["x"])
    with pytest.raises(InputDataError, match="out of order"):
        collect(
            objects=["cup_a"], thetas=THETA["cup_a"][None], demonstrations={"cup_a": torch.zeros(1, 6)},
            psi_bounds=PSI_BOUNDS.flip(0), theta_bounds=torch.tensor([[0.0, 0.0], [1.0, 1.0]]),
            runner=Runner(RunnerConfig(progress=False)), config=CollectionConfig(env_id=ENV_ID),
        )
    # every input is checked before the first simulation (the runner here has no workers)
    good = dict(
        objects=["cup_a"], thetas=THETA["cup_a"][None], demonstrations={"cup_a": torch.zeros(1, 6)},
        psi_bounds=PSI_BOUNDS, theta_bounds=torch.tensor([[-5.0, -5.0], [5.0, 5.0]]),
        runner=Runner(RunnerConfig(progress=False)), config=CollectionConfig(env_id=ENV_ID),
    )
    bad_cases = [
        ({"demonstrations": {"cup_a": torch.zeros(0, 6)}}, "demonstrations of 'cup_a' must be a non-empty"),
        ({"demonstrations": {"cup_a": torch.full((1, 6), float("nan"))}}, "non-empty, finite"),
        ({"demonstrations": {}}, "No demonstrations for object 'cup_a'"),
        ({"thetas": torch.full((1, 2), float("nan"))}, r"thetas of \['cup_a'\] contain NaN"),
        ({"objects": ["cup_a", "cup_a"], "thetas": THETA["cup_a"].expand(2, 2)}, "distinct"),
        ({"psi_bounds": PSI_BOUNDS * float("inf")}, "psi_bounds contains NaN or inf"),
        ({"object_psi_bounds": {"cup_a": PSI_BOUNDS.flip(0)}}, r"object_psi_bounds\['cup_a'\] are out of order"),
    ]
    for change, message in bad_cases:
        with pytest.raises(InputDataError, match=message):
            collect(**{**good, **change})
    wide = PSI_BOUNDS + torch.tensor([[-0.5], [0.5]], dtype=D)  # an object's box beyond the model's
    # (named as the object's box inside collect's, not as a model's psi_bounds and "or None")
    message = r"object_psi_bounds\['cup_a'\] \(lower=.*\) extend outside collect's psi_bounds \(the cost model's\)"
    with pytest.raises(ConfigError, match=message + r".* Pass bounds inside collect's psi_bounds \(the cost model's\), or widen those\."):
        collect(**{**good, "object_psi_bounds": {"cup_a": wide}})


def test_ucb_proposals_fix_theta_stay_in_bounds_and_exploit() -> None:
    model = fitted_model()
    theta = THETA["cup_b"]
    exploit = AcquisitionConfig(beta=0.0, num_restarts=4, raw_samples=128)
    psi = propose_controls(model, theta, config=exploit, seed=1)
    assert psi.shape == (1, 6) and psi.dtype == D
    assert (psi >= PSI_BOUNDS[0]).all() and (psi <= PSI_BOUNDS[1]).all()
    # beta = 0 minimises the posterior mean: no demo or random control predicts lower
    g = torch.Generator().manual_seed(0)
    others = torch.cat([
        torch.tensor(ToyPourEnv().demonstrations("cup_b")),
        PSI_BOUNDS[0] + torch.rand(512, 6, generator=g, dtype=D) * (PSI_BOUNDS[1] - PSI_BOUNDS[0]),
    ])
    with torch.no_grad():
        assert model.predict(theta, psi)[0] <= model.predict(theta, others)[0].min() + 1e-6
    torch.testing.assert_close(psi, propose_controls(model, theta, config=exploit, seed=1))
    # exploration: a large beta picks a point with a larger posterior std
    explore = propose_controls(model, theta, config=AcquisitionConfig(beta=100.0, num_restarts=4), seed=1)
    assert model.predict(theta, explore)[1] > model.predict(theta, psi)[1]


def test_gp_ucb_schedule_grows_as_srinivas_et_al_and_is_validated() -> None:
    constant = AcquisitionConfig(beta=3.0)
    assert constant.beta_at(1) == constant.beta_at(50) == 3.0
    theorem = AcquisitionConfig(beta_schedule="gp-ucb")  # beta 2: 2 log(t^(d/2+2) pi^2 / (3 delta)), d = 6
    assert theorem.beta_at(1) == pytest.approx(2 * np.log(np.pi**2 / 0.3))  # 6.98
    assert theorem.beta_at(50) == pytest.approx(2 * np.log(50.0**5 * np.pi**2 / 0.3))  # 46.1
    values = [theorem.beta_at(t) for t in range(1, 60)]
    assert all(b > a for a, b in zip(values, values[1:]))
    scaled = AcquisitionConfig(beta=0.4, beta_schedule="gp-ucb", delta=0.05)  # Srinivas et al.'s experiments: / 5
    assert scaled.beta_at(10) == pytest.approx(0.4 * np.log(10.0**5 * np.pi**2 / 0.15))
    with pytest.raises(ConfigError, match=r"beta_schedule='srinivas' is unknown; use one of \['constant', 'gp-ucb'\]"):
        AcquisitionConfig(beta_schedule="srinivas")
    for delta in (0.0, 1.0, float("nan")):
        with pytest.raises(ConfigError, match=r"delta=.* must be a number in \(0, 1\)"):
            AcquisitionConfig(beta_schedule="gp-ucb", delta=delta)
    for bad in (0, True, 2.0):
        with pytest.raises(InputDataError, match=rf"step={bad!r} must be an integer >= 1"):
            theorem.beta_at(bad)
    assert theorem.beta_at(np.int64(3)) == theorem.beta_at(3)
    # propose_controls takes beta_t at the step: at step 1 the schedule's, here larger than 2
    model = fitted_model()
    explore = propose_controls(model, THETA["cup_b"], config=replace(FAST, beta_schedule="gp-ucb"), seed=1, step=40)
    same = propose_controls(model, THETA["cup_b"], config=replace(FAST, beta=theorem.beta_at(40)), seed=1)
    torch.testing.assert_close(explore, same)


def test_ucb_proposals_refuse_a_box_beyond_the_models() -> None:
    model = fitted_model()
    wide = PSI_BOUNDS + torch.tensor([[-0.5], [0.5]], dtype=D)
    with pytest.raises(ConfigError, match=r"extend outside the cost model's psi_bounds .* in dims \[0, 1, 2, 3, 4, 5\]"):
        propose_controls(model, THETA["cup_b"], config=FAST, psi_bounds=wide)


def test_qucb_batch_gives_q_distinct_controls() -> None:
    model = fitted_model()
    psi = propose_controls(model, THETA["cup_c"], config=AcquisitionConfig(batch=3, num_restarts=2, raw_samples=64, mc_samples=64), seed=0)
    assert psi.shape == (3, 6)
    assert torch.pdist(psi).min() > 1e-3


def test_collect_runs_demos_then_ucb_and_resumes(tmp_path: Path) -> None:
    names = ["cup_a", "cup_c"]
    env = ToyPourEnv()
    demos = {n: torch.tensor(env.demonstrations(n)) for n in names}
    thetas = torch.stack([THETA[n] for n in names])
    tb = latent_bounds(torch.stack(list(THETA.values())))
    out = tmp_path / "data.pt"
    cache = tmp_path / "cache"
    kw = dict(objects=names, thetas=thetas, demonstrations=demos, psi_bounds=PSI_BOUNDS, theta_bounds=tb, output=out)
    cfg = lambda it: CollectionConfig(env_id=ENV_ID, iterations=it, seed=3, acquisition=AcquisitionConfig(batch=2, **{  # noqa: E731
        k: getattr(FAST, k) for k in ("num_restarts", "raw_samples", "mc_samples")}), env_module="sst_toy_env")
    saves = []  # (on_save: the rows on disk at every save; on_batch: after every refit)
    with Runner(RunnerConfig(n_workers=2, progress=False, cache_dir=str(cache))) as runner:
        data, model = collect(runner=runner, config=cfg(3), on_save=lambda d: saves.append(len(Dataset.load(out))),
                              **kw)
        first = runner.n_executed
        assert saves == [4, 8, 10]  # the first right after the demonstrations, before any fit
        assert len(data) == 4 + 2 * 3 and first == len(data)
        assert data.source == ["demo"] * 4 + ["ucb"] * 6
        assert data.rounds == [0] * 4 + [1] * 4 + [2] * 2  # q=2, then the one left
        assert [data.count(n, source="ucb") for n in names] == [3, 3]
        for o, p, c in zip(data.objects, data.psi, data.cost):
            assert c.item() == pytest.approx(toy_cost(o, p.numpy()), abs=1e-5)
        assert model.num_data == len(data)
        saved = Dataset.load(out)
        assert saved.objects == data.objects and torch.equal(saved.cost, data.cost)
        assert saved.config["collection"]["iterations"] == 3 and len(set(saved.seeds)) == len(saved)
        # resume with a larger budget: only the new executions run
        more, _ = collect(runner=runner, config=cfg(5), resume=True, **kw)
        assert runner.n_executed - first == 4
        assert more.objects[:10] == data.objects and torch.equal(more.psi[:10], data.psi)
        assert [more.count(n, source="ucb") for n in names] == [5, 5]
        # the demos and UCB found good pours on both cups
        for n in names:
            rows = [c for o, c in zip(more.objects, more.cost.tolist()) if o == n]
            assert min(rows) < 0.2
        # an existing dataset is neither continued nor replaced without being asked
        before = out.read_bytes()
        with pytest.raises(ConfigError, match=r"data.pt exists; pass resume=True \(--resume\) to continue it, overwrite=True"):
            collect(runner=runner, config=cfg(1), **kw)
        with pytest.raises(ConfigError, match="pass one"):
            collect(runner=runner, config=cfg(1), resume=True, overwrite=True, **kw)
        assert out.read_bytes() == before
        # a resume given other boxes or demonstrations is refused, naming them (it ran
        # with them, unchecked, proposing in the new box after the old one's rounds)
        narrow = torch.stack([PSI_BOUNDS[0], PSI_BOUNDS[0] + 0.1 * (PSI_BOUNDS[1] - PSI_BOUNDS[0])])
        shifted = {n: d + 0.05 for n, d in demos.items()}
        for change, key in [
            ({"object_psi_bounds": {n: narrow for n in names}}, "object_psi_bounds"),
            ({"demonstrations": shifted}, "demonstrations"),
            ({"theta_bounds": tb * 2}, "theta_bounds"),
        ]:
            with pytest.raises(ConfigError, match=rf"resume: .*{key}: other values than the dataset's"):
                collect(runner=runner, config=cfg(6), resume=True, on_save=saves.append, **{**kw, **change})
        assert out.read_bytes() == before and saves == [4, 8, 10]  # (a refused resume saves nothing)
        # asked to, it starts afresh and replaces it
        fresh, _ = collect(runner=runner, config=cfg(1), overwrite=True, **kw)
        assert len(fresh) == len(Dataset.load(out)) == 4 + 2 * 1
        assert torch.equal(fresh.psi[:4], data.psi[:4]) and fresh.source == ["demo"] * 4 + ["ucb"] * 2


def two_cups() -> dict:
    """``collect``'s inputs for the toy cups ``cup_a`` and ``cup_c`` (objects, latents, demos, boxes)."""
    names = ["cup_a", "cup_c"]
    env = ToyPourEnv()
    return dict(
        objects=names, thetas=torch.stack([THETA[n] for n in names]),
        demonstrations={n: torch.tensor(env.demonstrations(n)) for n in names},
        psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(torch.stack(list(THETA.values()))),
    )


def test_collect_takes_beta_t_at_each_objects_execution_index(tmp_path: Path) -> None:
    kw = two_cups()
    # one space-filling control first, so the first UCB execution is each object's 2nd (t = 2, not round 1);
    # scaled so that beta_2 = 2: that round matches constant beta 2, the next one explores more
    schedule = replace(FAST, beta=2.0 / np.log(2.0**5 * np.pi**2 / 0.3), beta_schedule="gp-ucb")
    assert schedule.beta_at(2) == pytest.approx(2.0) and schedule.beta_at(3) > 2.5 and schedule.beta_at(1) < 1.5
    runs = {}
    with Runner(RunnerConfig(n_workers=1, progress=False, cache_dir=str(tmp_path / "cache"))) as runner:
        for name, acq in (("constant", replace(FAST, beta=2.0)), ("gp-ucb", schedule)):
            config = CollectionConfig(env_id=ENV_ID, iterations=3, initial=1, seed=4, acquisition=acq,
                                      env_module="sst_toy_env")
            runs[name], _ = collect(runner=runner, config=config, output=tmp_path / f"{name}.pt", **kw)
        first, second = [r for r in range(len(runs["constant"])) if runs["constant"].rounds[r] == 1], \
            [r for r in range(len(runs["constant"])) if runs["constant"].rounds[r] == 2]
        torch.testing.assert_close(runs["gp-ucb"].psi[first], runs["constant"].psi[first])
        assert not torch.allclose(runs["gp-ucb"].psi[second], runs["constant"].psi[second], atol=1e-4)
        assert Dataset.load(tmp_path / "gp-ucb.pt").config["collection"]["acquisition"]["beta_schedule"] == "gp-ucb"
        # the schedule is a collection setting: resuming with the other one is refused
        with pytest.raises(ConfigError, match="acquisition.beta_schedule: 'gp-ucb' in the dataset, 'constant' given"):
            collect(runner=runner, config=CollectionConfig(env_id=ENV_ID, iterations=3, initial=1, seed=4,
                    acquisition=replace(schedule, beta_schedule="constant"), env_module="sst_toy_env"),
                    output=tmp_path / "gp-ucb.pt", resume=True, **kw)


class _Interrupt(Exception):
    pass


def test_warm_started_collection_resumes_exactly(tmp_path: Path) -> None:
    """A warm-started fit depends on the previous fits; the saved model carries them over."""
    import dataclasses
    import shutil

    from sst_torch.acquisition import model_checkpoint_path
    from sst_torch.cost_model import CostModelConfig

    kw = dict(
        two_cups(),
        config=CollectionConfig(env_id=ENV_ID, iterations=4, seed=5, acquisition=FAST, env_module="sst_toy_env",
                                cost_model=CostModelConfig(warm_start=True)),
    )
    with Runner(RunnerConfig(n_workers=1, progress=False, cache_dir=str(tmp_path / "cache"))) as runner:
        whole, whole_model = collect(runner=runner, output=tmp_path / "whole.pt", **kw)
        assert model_checkpoint_path(tmp_path / "whole.pt") == tmp_path / "whole_cost_model.pt"
        assert model_checkpoint_path(tmp_path / "whole") == tmp_path / "whole.cost_model.pt"  # not whole.pt's
        from sst_torch.acquisition import companion_path  # (collect.py names the shape space so)

        assert companion_path(tmp_path / "whole", "shape_space") == tmp_path / "whole.shape_space.pt"
        assert companion_path(tmp_path / "whole.pt", "shape_space") == tmp_path / "whole_shape_space.pt"
        torch.testing.assert_close(CostModel.load(tmp_path / "whole_cost_model.pt").predict(THETA["cup_c"], whole.psi)[0],
                                   whole_model.predict(THETA["cup_c"], whole.psi)[0])
        for lag in (0, 1):  # 1: killed after a round's data was saved but before its model was
            out = tmp_path / f"cut{lag}.pt"
            ckpt = model_checkpoint_path(out)
            rounds = []

            def stop(data: Dataset, model: CostModel, out=out, ckpt=ckpt, rounds=rounds) -> None:
                rounds.append(len(data))
                shutil.copy(ckpt, tmp_path / f"round{len(rounds)}.pt")
                if len(rounds) == 3:
                    if lag:
                        shutil.copy(tmp_path / "round2.pt", ckpt)
                    raise _Interrupt

            with pytest.raises(_Interrupt):
                collect(runner=runner, output=out, on_batch=stop, **kw)
            assert len(Dataset.load(out)) == rounds[-1] < len(whole)
            resumed, model = collect(runner=runner, output=out, resume=True, **kw)
            assert torch.equal(resumed.psi, whole.psi)
            torch.testing.assert_close(model.predict(THETA["cup_a"], whole.psi)[0], whole_model.predict(THETA["cup_a"], whole.psi)[0])
        # a dataset is not continued with other settings (a mixed record), nor with other latents
        other = dataclasses.replace(kw["config"], cost_model=CostModelConfig(kernel="rbf"))
        with pytest.raises(ConfigError, match=r"cost_model.kernel: 'product' in the dataset, 'rbf' given"):
            collect(runner=runner, output=tmp_path / "whole.pt", resume=True, **{**kw, "config": other})
        with pytest.raises(ConfigError, match=r"theta: the objects' latents differ .*pass the one it was collected in"):
            collect(runner=runner, output=tmp_path / "whole.pt", resume=True, **{**kw, "thetas": kw["thetas"] + 0.01})
        # a saved model fitted with other settings is not reused: a warning, and a fit from the data
        rbf = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=kw["theta_bounds"], config=CostModelConfig(kernel="rbf"))
        rbf.fit(whole.theta, whole.psi, whole.cost).save(model_checkpoint_path(tmp_path / "whole.pt"))
        with pytest.warns(UserWarning, match="not fitted on this dataset with these settings"):
            _, refitted = collect(runner=runner, output=tmp_path / "whole.pt", resume=True, **kw)
        assert refitted.config.kernel == "product" and refitted.num_data == whole_model.num_data
        # an unreadable one neither: a warning, a fit from the data, and the data kept
        model_checkpoint_path(tmp_path / "whole.pt").write_bytes(b"not a model")
        with pytest.warns(UserWarning, match="Ignoring the cost model"):
            kept, _ = collect(runner=runner, output=tmp_path / "whole.pt", resume=True, **kw)
        assert torch.equal(kept.psi, whole.psi)


def test_collect_space_filling_controls_count_in_the_budget(tmp_path: Path) -> None:
    names = ["cup_a", "cup_b"]
    env = ToyPourEnv()
    demos = {n: torch.tensor(env.demonstrations(n)) for n in names}
    thetas = torch.stack([THETA[n] for n in names])
    narrow = {"cup_b": torch.stack([PSI_BOUNDS[0], PSI_BOUNDS[0] + 0.5 * (PSI_BOUNDS[1] - PSI_BOUNDS[0])])}
    cfg = CollectionConfig(env_id=ENV_ID, iterations=4, initial=3, seed=5, acquisition=FAST, env_module="sst_toy_env")
    kw = dict(
        objects=names, thetas=thetas, demonstrations=demos, psi_bounds=PSI_BOUNDS,
        theta_bounds=latent_bounds(torch.stack(list(THETA.values()))), object_psi_bounds=narrow,
    )
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner:
        data, _ = collect(runner=runner, config=cfg, output=tmp_path / "a.pt", **kw)
        again, _ = collect(runner=runner, config=cfg, output=tmp_path / "b.pt", **kw)
    assert data.source == ["demo"] * 4 + ["sobol"] * 6 + ["ucb"] * 2
    assert [data.count(n, source="sobol") for n in names] == [3, 3]
    assert [data.count(n, source="ucb") for n in names] == [1, 1]
    sobol = [(o, p) for o, p, s in zip(data.objects, data.psi, data.source) if s == "sobol"]
    # spread over each object's own bounds (cup_b's are the lower half of the box)
    for o, p in sobol:
        lo, hi = narrow.get(o, PSI_BOUNDS)
        assert ((p >= lo) & (p <= hi)).all()
    a = torch.stack([p for o, p in sobol if o == "cup_a"])
    assert torch.pdist(a).min() > 0.05 * (PSI_BOUNDS[1] - PSI_BOUNDS[0]).norm()
    torch.testing.assert_close(again.psi, data.psi)  # seeded
    with pytest.raises(ConfigError, match="initial=5"):
        CollectionConfig(env_id=ENV_ID, iterations=4, initial=5)


def test_collect_cross_demonstrations_run_other_objects_demos_in_the_budget(tmp_path: Path) -> None:
    names = ["cup_a", "cup_b", "cup_c"]
    env = ToyPourEnv()
    demos = {n: torch.tensor(env.demonstrations(n)) for n in names}
    # cup_c's bounds leave out the top of the box, so demonstrations are clamped into them
    top = 0.5 * (PSI_BOUNDS[0] + PSI_BOUNDS[1])
    narrow = {"cup_c": torch.stack([PSI_BOUNDS[0], top])}
    cfg = CollectionConfig(
        env_id=ENV_ID, iterations=5, cross_demonstrations=True, seed=5, acquisition=FAST, env_module="sst_toy_env"
    )
    kw = dict(
        objects=names, thetas=torch.stack([THETA[n] for n in names]), demonstrations=demos, psi_bounds=PSI_BOUNDS,
        theta_bounds=latent_bounds(torch.stack(list(THETA.values()))), object_psi_bounds=narrow,
    )
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner:
        data, _ = collect(runner=runner, config=cfg, output=tmp_path / "a.pt", **kw)
        n_before = runner.n_executed
        resumed, _ = collect(runner=runner, config=cfg, output=tmp_path / "a.pt", resume=True, **kw)
        assert runner.n_executed == n_before  # a finished collection, resumed, runs nothing
        with pytest.raises(ConfigError, match="exceed iterations=3"):
            collect(runner=runner, config=replace(cfg, iterations=3), **kw)
        assert runner.n_executed == n_before  # refused before any simulation
    d = len(demos["cup_a"])  # 2 demonstrations per toy cup
    assert data.source == ["demo"] * 3 * d + ["cross_demo"] * 3 * 2 * d + ["ucb"] * 3 * (5 - 2 * d)
    for i, name in enumerate(names):
        rows = [p for o, p, s in zip(data.objects, data.psi, data.source) if o == name and s == "cross_demo"]
        lo, hi = narrow.get(name, PSI_BOUNDS)
        others = torch.cat([demos[n] for n in names if n != name]).to(D)
        torch.testing.assert_close(torch.stack(rows), torch.minimum(torch.maximum(others, lo), hi))
        # each object's cost is its own simulation of the other objects' controls
        costs = [c for o, c, s in zip(data.objects, data.cost.tolist(), data.source) if o == name and s == "cross_demo"]
        assert costs == pytest.approx([toy_cost(name, p.numpy()) for p in torch.stack(rows)])
    assert any((p > narrow["cup_c"][1]).any() for p in demos["cup_a"].to(D))  # the clamp was needed
    # and keeps every row
    assert resumed.source == data.source and torch.equal(resumed.psi, data.psi)
    with pytest.raises(ConfigError, match="cross_demonstrations"):
        CollectionConfig(env_id=ENV_ID, cross_demonstrations=1)


def test_collect_names_each_failed_execution_once(tmp_path: Path) -> None:
    import re
    import warnings

    names = ["cup_a", "cup_c"]
    env = ToyPourEnv()
    # simulations with x1 > 0 raise: a NaN cost, kept in the dataset, left out of the model
    cfg = lambda it: CollectionConfig(  # noqa: E731
        env_id=ENV_ID, iterations=it, seed=1, acquisition=FAST, env_module="sst_toy_env", env_kwargs={"raise_above_x": 0.0}
    )
    kw = dict(
        objects=names, thetas=torch.stack([THETA[n] for n in names]),
        demonstrations={n: torch.tensor(env.demonstrations(n)) for n in names}, psi_bounds=PSI_BOUNDS,
        theta_bounds=latent_bounds(torch.stack(list(THETA.values()))), output=tmp_path / "data.pt",
    )
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        collect(runner=runner, config=cfg(2), **kw)
        # a resumed run names only its own rounds' failures (it used to name the first
        # session's again)
        data, model = collect(runner=runner, config=cfg(4), resume=True, **kw)
    failed = (~torch.isfinite(data.cost)).nonzero().flatten().tolist()
    assert failed and len(data) == 4 + 2 * 4 and model.num_data == len(data) - len(failed)
    messages = [str(w.message) for w in caught if issubclass(w.category, DroppedDataWarning)]
    named = [int(i) for m in messages for i in re.search(r"rows \[([\d, ]+)\]", m).group(1).split(",")]
    assert named == failed  # each failed execution named once, in the round it arrived
    # with why: the runner's error of the round's first failure
    assert all("The first failure: ValueError: simulated failure at x1=" in m for m in messages)


def test_collect_where_every_simulation_fails_names_the_runners_error(tmp_path: Path) -> None:
    names = ["cup_a"]
    env = ToyPourEnv()
    cfg = CollectionConfig(env_id=ENV_ID, iterations=2, seed=1, acquisition=FAST, env_module="sst_toy_env",
                           env_kwargs={"raise_above_x": -1.0})  # every control raises in the env
    out = tmp_path / "d.pt"
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner:
        with pytest.raises(InputDataError, match=r"All 2 executions so far failed.* at .*d.pt\. The first failure: \w+Error: "):
            collect(
                objects=names, thetas=THETA["cup_a"].unsqueeze(0),
                demonstrations={n: torch.tensor(env.demonstrations(n)) for n in names}, psi_bounds=PSI_BOUNDS,
                theta_bounds=latent_bounds(torch.stack(list(THETA.values()))), runner=runner, config=cfg, output=out,
            )
    kept = Dataset.load(out)  # the failures are on record
    assert len(kept) == 2 and not torch.isfinite(kept.cost).any() and all(kept.errors)


def test_anomalous_executions_are_recorded_and_fitted_at_the_worst_valid_cost(tmp_path: Path) -> None:
    from sst_torch.acquisition import model_costs

    data = Dataset()
    costs = [0.1, 14.0, 0.3, 0.2]
    results = [JobResult(key=str(i), cost=c, info={"anomaly": c > 1.0}) for i, c in enumerate(costs)]
    psi = torch.rand(4, 6, generator=torch.Generator().manual_seed(0), dtype=D) * 0.1
    data.append(objects=["cup_a"] * 4, theta=THETA["cup_a"].expand(4, -1), psi=psi, results=results, seeds=[0, 1, 2, 3], source="ucb", round_index=1)
    assert data.anomaly == [False, True, False, False]
    assert data.cost[1] == 14.0  # the simulated cost stays on record
    # fitted at the highest valid cost (not 14 m, not dropped); reported as no outcome
    assert data.model_cost.tolist() == pytest.approx([0.1, 0.3, 0.3, 0.2])
    assert torch.isnan(data.valid_cost[1]) and torch.equal(data.valid_cost[[0, 2, 3]], data.cost[[0, 2, 3]])
    data.save(tmp_path / "d.pt")
    assert Dataset.load(tmp_path / "d.pt").anomaly == data.anomaly
    model = CostModel(psi_bounds=PSI_BOUNDS).fit(data.theta, data.psi, data.model_cost)
    assert model.num_data == 4
    # a failed simulation stays NaN (dropped by the fit) and is no valid cost to impute
    nan = torch.tensor([math.nan, 0.5, 9.0], dtype=D)
    assert torch.equal(model_costs(nan, [False, False, True]).isnan(), torch.tensor([True, False, False]))
    assert model_costs(nan, [False, False, True])[2] == 0.5
    # with no valid cost at all, the anomalous rows have nothing to stand in: NaN
    assert model_costs(torch.tensor([2.0, math.nan], dtype=D), [True, False]).isnan().all()
    # a dataset saved before the flag existed: its rows count as not anomalous
    old = Dataset(objects=["cup_a"] * 2, theta=data.theta[:2], psi=data.psi[:2], cost=data.cost[:2], seeds=[0, 1], source=["ucb"] * 2, rounds=[1, 1], errors=[None, None])
    torch.testing.assert_close(old.model_cost, old.cost)
    old.append(objects=["cup_a"], theta=data.theta[:1], psi=data.psi[:1], results=results[1:2], seeds=[5], source="ucb", round_index=2)
    assert old.anomaly == [False, False, True]


def test_an_anomalous_execution_teaches_the_model_to_avoid_its_control() -> None:
    """A dropped anomalous execution left the model unchanged, so UCB could propose the
    same control again (on a held-out cup it did, 19 times in a row); fitted at the worst
    valid cost, it is a failure the model has seen."""
    import warnings

    from sst_torch.errors import ImputedDataWarning

    env = ToyPourEnv()
    cfg = CollectionConfig(env_id=ENV_ID, iterations=8, seed=3, acquisition=FAST, env_module="sst_toy_env",
                           env_kwargs={"anomaly_below_x": -0.1})  # the "simulator" fails at the box's left end
    demos = torch.tensor(env.demonstrations("cup_a"))
    # one anomalous execution for certain, after a valid one: a demonstration in the failing
    # region (whether UCB's own chain goes there depends on floating point, which differs
    # between machines)
    bad = demos[:1].clone()
    bad[0, 0] = -0.11
    demos = torch.cat([demos, bad])
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner, warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        data, model = collect(
            objects=["cup_a"], thetas=THETA["cup_a"][None], demonstrations={"cup_a": demos},
            psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(torch.stack(list(THETA.values()))), runner=runner, config=cfg,
        )
    flagged = [r for r, a in enumerate(data.anomaly) if a]
    assert flagged and all(data.cost[r] == 14.0 and data.psi[r, 0] < -0.1 for r in flagged)  # on record as simulated
    assert model.num_data == len(data)  # every row fitted, the anomalous ones at the worst valid cost
    valid = [r for r in range(len(data)) if r not in flagged]
    worst = data.cost[valid].max()
    assert torch.equal(data.model_cost[flagged], worst.expand(len(flagged)))
    # the model predicts a failure there, worse than at most executed controls
    with torch.no_grad():
        at_flagged = model.predict(THETA["cup_a"], data.psi[flagged])[0]
    assert (at_flagged > data.cost[valid].median()).all()
    # no anomalous control is tried twice
    u = (data.psi - PSI_BOUNDS[0]) / (PSI_BOUNDS[1] - PSI_BOUNDS[0])
    assert all(float((u[i] - u[j]).abs().max()) > 1e-3 for i in flagged for j in flagged if j < i)
    # each named once, with the value it was fitted at
    named = [str(w.message) for w in caught if issubclass(w.category, ImputedDataWarning)]
    rows = [int(i) for m in named for i in re.search(r"rows \[([\d, ]+)\]", m).group(1).split(",")]
    assert rows == flagged and "enter the cost model at the highest valid cost" in named[0]


def test_overwrite_removes_the_old_datasets_model_when_it_replaces_the_dataset(tmp_path: Path) -> None:
    from sst_torch.acquisition import model_checkpoint_path

    kw = dict(**two_cups(), output=tmp_path / "data.pt")
    cfg = lambda **env_kwargs: CollectionConfig(  # noqa: E731
        env_id=ENV_ID, iterations=1, seed=1, acquisition=FAST, env_module="sst_toy_env", env_kwargs=env_kwargs
    )
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner:
        collect(runner=runner, config=cfg(), **kw)
        assert model_checkpoint_path(kw["output"]).exists()
        # every simulation of the new run fails, so no new model is fitted: the old
        # one must not stay beside the new dataset
        with pytest.raises(InputDataError, match="All 4 executions so far failed"):
            collect(runner=runner, config=cfg(raise_above_x=-1e9), overwrite=True, **kw)
    assert len(Dataset.load(kw["output"])) == 4
    assert not model_checkpoint_path(kw["output"]).exists()


def _results(*costs: float) -> list[JobResult]:
    return [JobResult(key=f"k{i}", cost=c, info={}, error=None) for i, c in enumerate(costs)]


def test_a_dataset_refuses_rows_that_do_not_line_up(tmp_path: Path) -> None:
    data = Dataset()
    data.append(objects=["cup_a", "cup_c"], theta=torch.zeros(2, 2), psi=torch.zeros(2, 6), results=_results(0.1, 0.2),
                seeds=[1, 2], source="demo", round_index=0)
    before = (len(data), data.cost.clone())
    for kw, message in [
        ({"objects": ["cup_a"]}, r"append: \{'objects': 1, 'seeds': 2\} for 2 results; give one object and one seed"),
        ({"seeds": []}, r"append: \{'objects': 2, 'seeds': 0\} for 2 results"),
        ({"psi": torch.zeros(2, 5)}, r"append: theta \(2, 2\) and psi \(2, 5\) must hold one `k` latent and one `6`"),
        ({"theta": torch.zeros(2, 3)}, r"append: 3-d latents, but the dataset holds 2-d ones"),
    ]:
        args = dict(objects=["cup_a", "cup_c"], theta=torch.zeros(2, 2), psi=torch.zeros(2, 6), results=_results(0.3, 0.4),
                    seeds=[3, 4], source="ucb", round_index=1) | kw
        with pytest.raises(InputDataError, match=message):
            data.append(**args)
    assert (len(data), data.cost.tolist()) == (before[0], before[1].tolist())  # nothing half-appended
    path = tmp_path / "data.pt"
    data.save(path)
    state = torch.load(path, weights_only=True)
    damaged = {**state, "cost": state["cost"][:1]}
    for name, value, message in [
        ("cut.pt", damaged, r"cut.pt: the dataset's columns disagree: objects has 2 rows, but \{'cost': 1\}"),
        ("newer.pt", {**state, "format": "sst_torch.Dataset/2"},
         r"newer.pt is a saved SST dataset of format 'sst_torch.Dataset/2', which this version .* does not read"),
        ("extra.pt", {**state, "weights": [1.0, 2.0]}, r"extra.pt holds fields \['weights'\] that this version"),
    ]:
        torch.save(value, tmp_path / name)
        with pytest.raises(InputDataError, match=message):
            Dataset.load(tmp_path / name)


def test_collect_names_bad_object_lists_and_an_output_it_cannot_write(tmp_path: Path, locked_folder) -> None:
    from sst_torch.acquisition import read_task
    from sst_torch.atomic import unwritable_folder

    kw = two_cups()
    config = CollectionConfig(env_id=ENV_ID, iterations=1, seed=1, acquisition=FAST, env_module="sst_toy_env")
    with Runner(RunnerConfig(n_workers=1, progress=False)) as runner:
        with pytest.raises(InputDataError, match=r"objects must be a list of names; got the string 'cup_a': pass \['cup_a'\]"):
            collect(runner=runner, config=config, **{**kw, "objects": "cup_a", "thetas": kw["thetas"][:1]})
        with pytest.raises(InputDataError, match=r"objects must be a list of names; got the string 'cup_a'"):
            read_task(ENV_ID, env_module="sst_toy_env", objects="cup_a")
        with pytest.raises(InputDataError, match=r"objects is empty; give None for the whole catalogue"):
            read_task(ENV_ID, env_module="sst_toy_env", objects=[])
        # an output folder it cannot write in is named before any simulation (it was found at the first save)
        locked = locked_folder
        assert unwritable_folder(locked / "runs" / "data.pt") == locked
        assert unwritable_folder(locked / "x.pt") == locked
        assert unwritable_folder(tmp_path / "missing" / ".." / "locked" / "x.pt") == locked  # (".." collapsed)
        assert unwritable_folder(tmp_path / "data.pt") is None
        with pytest.raises(ConfigError, match=r"output .*data.pt: no file can be created in .*locked"):
            collect(runner=runner, config=config, output=locked / "runs" / "data.pt", **kw)
        assert runner.n_executed == 0
    (tmp_path / "notes.txt").write_text("a file")
    assert unwritable_folder(tmp_path / "notes.txt" / "data.pt") is None  # (a file above: the writer names that)
