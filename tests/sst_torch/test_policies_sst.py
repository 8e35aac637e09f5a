"""Tests of :class:`sst_torch.policies.SSTPolicy` with a real shape space and GP."""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

from sst_toy_env import OBJECTS, PSI_HIGH, PSI_LOW, ToyPourEnv, targets, toy_cost  # noqa: E402

from sst_torch.cost_model import CostModel, latent_bounds  # noqa: E402
from sst_torch.errors import ConfigError, InputDataError  # noqa: E402
from sst_torch.policies import Policy, SSTPolicy, SSTPolicyConfig  # noqa: E402
from sst_torch.registration import CPDConfig  # noqa: E402
from sst_torch.shape_space import ShapeSpace, ShapeSpaceConfig  # noqa: E402

D = torch.float64
PSI_BOUNDS = torch.tensor(np.stack([PSI_LOW, PSI_HIGH]), dtype=D)
TRAIN = ["cup_a", "cup_b", "cup_c", "cup_d", "cup_e"]
HELD_OUT = "cup_f"


def cloud(name: str, seed: int = 0) -> torch.Tensor:
    return torch.tensor(ToyPourEnv(n_points=120).cloud(name, np.random.default_rng(seed)))


@pytest.fixture(scope="module")
def trained() -> tuple[ShapeSpace, CostModel]:
    config = ShapeSpaceConfig(n_components=2, cpd=CPDConfig(low_rank=None))
    space = ShapeSpace.fit([cloud(n) for n in OBJECTS], config=config, canonical=0)
    rng = np.random.default_rng(0)
    theta, psi, cost = [], [], []
    for name in TRAIN:
        t = space.encode(cloud(name, seed=1))
        for scale, n in ((0.0, 1), (0.01, 6), (0.03, 6)):
            for p in targets(name):
                p = np.clip(p + scale * rng.standard_normal((n, 6)), PSI_LOW, PSI_HIGH)
                psi.append(p)
        psi.append(rng.uniform(PSI_LOW, PSI_HIGH, (16, 6)))
        theta.append(t)
    # one theta per row
    per = 2 * (1 + 6 + 6) + 16
    psi = torch.tensor(np.concatenate(psi))
    theta = torch.stack(theta).repeat_interleave(per, 0)
    names = [n for n in TRAIN for _ in range(per)]
    cost = torch.tensor([toy_cost(n, p.numpy()) for n, p in zip(names, psi)])
    model = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(space.training_latents))
    return space, model.fit(theta, psi, cost)


def test_act_transfers_to_a_held_out_cup(trained: tuple[ShapeSpace, CostModel]) -> None:
    space, model = trained
    policy = SSTPolicy(shape_space=space, cost_model=model, config=SSTPolicyConfig(n_samples=2048, seed=1))
    assert isinstance(policy, Policy)
    obs = cloud(HELD_OUT, seed=5)
    psi = policy.act(obs)
    assert psi.shape == (6,) and psi.dtype == D
    assert (psi >= PSI_BOUNDS[0]).all() and (psi <= PSI_BOUNDS[1]).all()
    # far better than a random control (whose cost is ~1)
    assert toy_cost(HELD_OUT, psi.numpy()) < 0.5
    torch.testing.assert_close(policy.act(obs), psi)  # seeded
    # gradient refinement improves on the best of few samples (act keeps the unrefined
    # best among its candidates, so "never worse" alone could not fail)
    coarse = SSTPolicy(shape_space=space, cost_model=model, config=SSTPolicyConfig(n_samples=64, seed=1))
    refined = SSTPolicy(shape_space=space, cost_model=model, config=SSTPolicyConfig(n_samples=64, seed=1, refine_steps=30))
    theta = policy.latent(obs)
    start, better = coarse.act_latent(theta), refined.act_latent(theta)
    with torch.no_grad():
        gain = coarse.score(theta, start) - refined.score(theta, better)
    assert gain > 0.05  # (measured 0.59 on this model)
    assert not torch.equal(better, start)


@pytest.mark.parametrize("refine_steps", [0, 30])
def test_act_latent_seeds_decides_like_one_policy_per_seed(trained: tuple[ShapeSpace, CostModel], refine_steps: int) -> None:
    space, model = trained
    config = SSTPolicyConfig(n_samples=64, refine_steps=refine_steps)
    theta = space.encode(cloud(HELD_OUT, seed=5))
    seeds = [3, 11, 3, 42]
    together = SSTPolicy(shape_space=space, cost_model=model, config=config).act_latent_seeds(theta, seeds)
    alone = torch.stack([
        SSTPolicy(shape_space=space, cost_model=model, config=replace(config, seed=s)).act_latent(theta) for s in seeds
    ])
    assert together.shape == (4, 6) and together.dtype == D
    if refine_steps == 0:  # the same samples and the same ranking: bit for bit
        assert torch.equal(together, alone)
    else:  # one Adam run over every seed's candidates: each moves as alone, up to rounding
        torch.testing.assert_close(together, alone, atol=1e-9, rtol=0)
    assert torch.equal(together[0], together[2]) and not torch.equal(together[0], together[1])  # seeded per row


def test_act_latent_seeds_names_bad_seeds(trained: tuple[ShapeSpace, CostModel]) -> None:
    space, model = trained
    policy = SSTPolicy(shape_space=space, cost_model=model, config=SSTPolicyConfig(n_samples=16))
    theta = space.encode(cloud(HELD_OUT, seed=5))
    for seeds, message in [([], "seeds is empty"), (3, "must be a sequence of integer seeds"),
                           ("12", "must be a sequence of integer seeds"), ([1, True], "seeds holds True"),
                           ([0.5], "seeds holds 0.5"), ([2**64], "seeds holds 18446744073709551616")]:
        with pytest.raises(ConfigError, match=message):
            policy.act_latent_seeds(theta, seeds)
    assert policy.act_latent_seeds(theta, np.array([1, 2])).shape == (2, 6)  # numpy integers are seeds too


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_act_takes_a_cuda_cloud(trained: tuple[ShapeSpace, CostModel]) -> None:
    space, model = trained  # (the GP on the CPU; the cloud's registration on the GPU)
    policy = SSTPolicy(shape_space=space, cost_model=model, config=SSTPolicyConfig(n_samples=2048, seed=1))
    obs = cloud(HELD_OUT, seed=5)
    psi = policy.act(obs.cuda())
    assert psi.device.type == "cpu" and psi.shape == (6,)
    torch.testing.assert_close(psi, policy.act(obs), atol=1e-4, rtol=1e-4)


def test_propose_returns_distinct_modes(trained: tuple[ShapeSpace, CostModel]) -> None:
    space, model = trained
    policy = SSTPolicy(shape_space=space, cost_model=model, config=SSTPolicyConfig(n_samples=2048, min_separation=0.3, refine_steps=40, refine_top=16))
    cands = policy.propose(cloud(HELD_OUT, seed=5), 2)
    assert cands.shape == (2, 6)
    # a left pour and a right pour
    assert torch.sign(cands[0, 0]) != torch.sign(cands[1, 0])
    unit = (cands - PSI_BOUNDS[0]) / (PSI_BOUNDS[1] - PSI_BOUNDS[0])
    assert (unit[0] - unit[1]).norm() >= 0.3
    for c in cands:
        assert toy_cost(HELD_OUT, c.numpy()) < 0.5
    with pytest.raises(ConfigError, match="k=0"):
        policy.propose(cloud(HELD_OUT), 0)
    with pytest.raises(ConfigError, match="k=True"):
        policy.propose(cloud(HELD_OUT), True)
    assert policy.propose(cloud(HELD_OUT), np.int64(2)).shape == (2, 6)  # was refused
    # without refinement the candidates come from every ranked sample: they were kept
    # among max(k, refine_top) seeds only half min_separation apart, so 2 came back closer
    for s in range(4):
        config = SSTPolicyConfig(n_samples=2048, min_separation=0.3, refine_top=1, seed=s)
        plain = SSTPolicy(shape_space=space, cost_model=model, config=config)
        two = plain.propose(cloud(HELD_OUT, seed=5), 2)
        unit = (two - PSI_BOUNDS[0]) / (PSI_BOUNDS[1] - PSI_BOUNDS[0])
        assert (unit[0] - unit[1]).norm() >= 0.3
        torch.testing.assert_close(two[0], plain.act(cloud(HELD_OUT, seed=5)))  # the best comes first
    # so far apart that hardly two samples qualify: the best others fill the k places
    # (it returned 2 and then 1 row of the 4 asked for)
    for separation in (3.0, 4.0):
        far = SSTPolicy(shape_space=space, cost_model=model, config=SSTPolicyConfig(n_samples=256, min_separation=separation))
        assert far.propose_latent(far.latent(cloud(HELD_OUT)), 4).shape == (4, 6)


def test_save_load_one_file(trained: tuple[ShapeSpace, CostModel], tmp_path: Path) -> None:
    space, model = trained
    policy = SSTPolicy(shape_space=space, cost_model=model, config=SSTPolicyConfig(n_samples=512, kappa=0.5, seed=2))
    path = tmp_path / "sst.pt"
    policy.save(path)
    assert [p.name for p in tmp_path.iterdir()] == ["sst.pt"]
    torch.load(path, weights_only=True)
    loaded = SSTPolicy.load(path)
    assert loaded.config == policy.config
    torch.testing.assert_close(loaded.psi_bounds, policy.psi_bounds)
    from gpytorch.kernels import RBFKernel

    with pytest.raises(InputDataError,
                       match=r"saved with its configured kernel \(kernel='product'\).*without covar_module"):
        SSTPolicy.load(path, covar_module=RBFKernel())
    state = torch.load(path, weights_only=True)
    del state["cost_model"]
    torch.save(state, tmp_path / "damaged.pt")
    with pytest.raises(InputDataError,
                       match=r"damaged.pt: the saved SSTPolicy is damaged \(it lacks \['cost_model'\]\)"):
        SSTPolicy.load(tmp_path / "damaged.pt")
    del state["shape_space"]
    torch.save(state, tmp_path / "damaged.pt")
    with pytest.raises(InputDataError, match=r"it lacks \['cost_model', 'shape_space'\]"):
        SSTPolicy.load(tmp_path / "damaged.pt")
    torch.save({**torch.load(path, weights_only=True), "format": "sst_torch.SSTPolicy/2"}, tmp_path / "newer.pt")
    with pytest.raises(InputDataError, match=r"newer.pt is a saved SSTPolicy of format 'sst_torch.SSTPolicy/2', which"):
        SSTPolicy.load(tmp_path / "newer.pt")
    obs = cloud(HELD_OUT, seed=3)
    torch.testing.assert_close(loaded.act(obs), policy.act(obs))


def test_save_load_with_a_custom_kernel(trained: tuple[ShapeSpace, CostModel], tmp_path: Path) -> None:
    # the file saved, but SSTPolicy.load had no way to pass the kernel: it always failed
    from gpytorch.kernels import RBFKernel, ScaleKernel

    space, model = trained
    custom = CostModel(
        psi_bounds=PSI_BOUNDS, theta_bounds=model.theta_bounds, covar_module=ScaleKernel(RBFKernel(ard_num_dims=8))
    ).fit(model.train_X[:, :2], model.train_X[:, 2:], model.train_Y)
    policy = SSTPolicy(shape_space=space, cost_model=custom, config=SSTPolicyConfig(n_samples=256, seed=4))
    path = tmp_path / "custom.pt"
    policy.save(path)
    with pytest.raises(InputDataError, match=r"custom kernel.*SSTPolicy.load takes covar_module="):
        SSTPolicy.load(path)
    with pytest.raises(InputDataError, match=r"parameters do not fit .*pass the covar_module"):
        SSTPolicy.load(path, covar_module=ScaleKernel(RBFKernel(ard_num_dims=3)))  # (another structure)
    loaded = SSTPolicy.load(path, covar_module=ScaleKernel(RBFKernel(ard_num_dims=8)))
    obs = cloud(HELD_OUT, seed=3)
    torch.testing.assert_close(loaded.act(obs), policy.act(obs))


def test_bad_settings_raise(trained: tuple[ShapeSpace, CostModel]) -> None:
    space, model = trained
    with pytest.raises(ConfigError, match="kappa"):
        SSTPolicyConfig(kappa=-0.1)
    with pytest.raises(ConfigError, match="n_samples"):
        SSTPolicyConfig(n_samples=0)
    with pytest.raises(InputDataError, match="out of order"):
        SSTPolicy(shape_space=space, cost_model=model, psi_bounds=PSI_BOUNDS.flip(0))
    infinite = PSI_BOUNDS.clone()
    infinite[1, 2] = float("inf")
    with pytest.raises(InputDataError, match="psi_bounds contains NaN or inf"):
        SSTPolicy(shape_space=space, cost_model=model, psi_bounds=infinite)
    with pytest.raises(InputDataError, match="2 x 6"):
        SSTPolicy(shape_space=space, cost_model=model, psi_bounds=PSI_BOUNDS[:, :5])
    with pytest.raises(InputDataError, match="fitted"):
        SSTPolicy(shape_space=space, cost_model=CostModel(psi_bounds=PSI_BOUNDS))
    # arguments of the wrong type are named where they are passed, not at the first act()
    with pytest.raises(ConfigError, match=r"config must be a SSTPolicyConfig; got dict \{'kappa': 0.5\}.*\(\*\*d\)"):
        SSTPolicy(shape_space=space, cost_model=model, config={"kappa": 0.5})
    with pytest.raises(InputDataError, match=r"cost_model must be a CostModel; got str '/tmp/cm.pt'.*CostModel.load"):
        SSTPolicy(shape_space=space, cost_model="/tmp/cm.pt")
    with pytest.raises(InputDataError, match=r"shape_space must be a ShapeSpace; got str 'x'.*ShapeSpace.load"):
        SSTPolicy(shape_space="x", cost_model=model)


def test_psi_bounds_must_lie_inside_the_cost_models(trained: tuple[ShapeSpace, CostModel]) -> None:
    space, model = trained
    # 10x the model's box was accepted and gave controls far outside the training data
    with pytest.raises(ConfigError, match=r"extend outside the cost model's psi_bounds .* in dims \[0, 1, 2, 3, 4, 5\]"):
        SSTPolicy(shape_space=space, cost_model=model, psi_bounds=PSI_BOUNDS * 10)
    wider = PSI_BOUNDS.clone()
    wider[1, 4] += 0.01
    with pytest.raises(ConfigError, match=r"in dims \[4\]"):
        SSTPolicy(shape_space=space, cost_model=model, psi_bounds=wider)
    # an object's box inside the union box is what the protocol passes; rounding is tolerated
    mid, half = PSI_BOUNDS.mean(0), (PSI_BOUNDS[1] - PSI_BOUNDS[0]) / 2
    inner = torch.stack([mid - 0.5 * half, mid + 0.5 * half])
    policy = SSTPolicy(shape_space=space, cost_model=model, psi_bounds=inner, config=SSTPolicyConfig(n_samples=64))
    psi = policy.act(cloud(HELD_OUT))
    assert (psi >= inner[0]).all() and (psi <= inner[1]).all()
    SSTPolicy(shape_space=space, cost_model=model, psi_bounds=PSI_BOUNDS + 1e-12)


def test_data_candidates_find_narrow_low_cost_regions(trained: tuple[ShapeSpace, CostModel]) -> None:
    space, model = trained
    theta = space.encode(cloud(HELD_OUT, seed=5))
    uniform_only = SSTPolicy(
        shape_space=space, cost_model=model,
        config=SSTPolicyConfig(n_samples=16, data_candidates=0, seed=2),
    )
    informed = SSTPolicy(
        shape_space=space, cost_model=model,
        config=SSTPolicyConfig(n_samples=16, data_candidates=256, seed=2),
    )
    a, b = uniform_only.act_latent(theta), informed.act_latent(theta)
    # The informed candidates contain the same uniform samples, and more.
    with torch.no_grad():
        assert informed.score(theta, b) <= uniform_only.score(theta, a) + 1e-12
    assert (b >= PSI_BOUNDS[0]).all() and (b <= PSI_BOUNDS[1]).all()
    assert toy_cost(HELD_OUT, b.numpy()) < 0.5
    # ... where 16 uniform samples alone miss the narrow region ("<=" above holds by
    # construction; measured: uniform only 0.54, informed 0.01)
    assert toy_cost(HELD_OUT, b.numpy()) < 0.5 * toy_cost(HELD_OUT, a.numpy())
    with pytest.raises(ConfigError, match="data_candidates"):
        SSTPolicyConfig(data_candidates=-1)


def test_act_latent_rejects_a_bad_latent(trained: tuple[ShapeSpace, CostModel]) -> None:
    space, model = trained
    policy = SSTPolicy(shape_space=space, cost_model=model, config=SSTPolicyConfig(n_samples=64))
    nan = torch.tensor([0.1, float("nan")], dtype=D)
    with pytest.raises(InputDataError, match=r"theta contains NaN or inf \(\[0.1, nan\]\)"):
        policy.act_latent(nan)
    with pytest.raises(InputDataError, match="theta contains NaN or inf"):
        policy.propose_latent(nan, 2)
    with pytest.raises(InputDataError, match=r"one `k` latent with k=2; got shape \(3,\)"):
        policy.act_latent(torch.zeros(3, dtype=D))
    with pytest.raises(InputDataError, match=r"got shape \(2, 2\)"):
        policy.act_latent(torch.zeros(2, 2, dtype=D))
    assert policy.act_latent(torch.zeros(1, 2, dtype=D)).shape == (6,)
