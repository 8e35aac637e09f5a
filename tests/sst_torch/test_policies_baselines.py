"""Tests of the baselines WARP, FSST and Regress on small real shape spaces and GPs."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch

from sst_torch.cost_model import CostModel
from sst_torch.errors import InputDataError, ModelFitWarning
from sst_torch.policies.fsst import FeatureEncoder, FSSTPolicy
from sst_torch.policies.regress import RegressPolicy, pick_demonstrations
from sst_torch.policies.sst import SSTPolicy, SSTPolicyConfig
from sst_torch.policies.warp import WarpPolicy
from sst_torch.registration import CPDConfig
from sst_torch.shape_space import ShapeSpace, ShapeSpaceConfig

DTYPE = torch.float64


def _blob(n: int, scale: tuple[float, float, float], seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, 3, generator=g, dtype=DTYPE)
    x = x / x.norm(dim=1, keepdim=True) * torch.rand(n, 1, generator=g, dtype=DTYPE) ** (1 / 3)
    return x * torch.tensor(scale, dtype=DTYPE) * 0.05


SCALES = [(1.0, 1.0, 1.0), (1.2, 1.0, 1.0), (1.0, 1.3, 1.0), (1.0, 1.0, 1.4), (0.8, 0.9, 1.1), (1.3, 1.2, 0.9)]


@pytest.fixture(scope="module")
def space() -> ShapeSpace:
    clouds = [_blob(150, s, i) for i, s in enumerate(SCALES)]
    config = ShapeSpaceConfig(n_components=3, cpd=CPDConfig(max_iter=100, dtype=DTYPE))
    return ShapeSpace.fit(clouds, config=config, canonical=0)


def test_warp_carries_demo_points_with_the_shape(space):
    demo = torch.tensor([[0.03, 0.0, 0.0, 0.03, 0.0, 0.02]], dtype=DTYPE)
    warp = WarpPolicy(shape_space=space, demonstrations=demo)
    # The same object: the demonstration comes back unchanged.
    same = warp.act(space.canonical)
    assert torch.allclose(same, demo[0], atol=2e-3)
    # An object stretched 1.5x along x: p1 moves outwards along x.
    stretched = space.canonical * torch.tensor([1.5, 1.0, 1.0], dtype=DTYPE)
    moved = warp.act(stretched)
    assert moved[0] > demo[0, 0] + 0.008
    assert abs(moved[1]) < 5e-3


def test_warp_gives_one_candidate_per_demonstration(space):
    demos = torch.tensor([[0.02, 0, 0, 0.02, 0, 0.02], [-0.02, 0, 0, -0.02, 0, 0.02]], dtype=DTYPE)
    warp = WarpPolicy(shape_space=space, demonstrations=demos, demonstration=1)
    cands = warp.candidates(space.canonical * 1.1)
    assert cands.shape == (2, 6)
    assert torch.equal(warp.act(space.canonical * 1.1), cands[1])
    assert cands[0, 0] > 0 > cands[1, 0]


def test_warp_bad_input(space):
    with pytest.raises(InputDataError, match="d x 6"):
        WarpPolicy(shape_space=space, demonstrations=torch.zeros(2, 5))
    with pytest.raises(InputDataError, match="NaN"):
        WarpPolicy(shape_space=space, demonstrations=torch.full((1, 6), float("nan")))
    with pytest.raises(InputDataError, match="demonstration=3"):
        WarpPolicy(shape_space=space, demonstrations=torch.zeros(1, 6), demonstration=3)
    # a bool passed the range check and act returned `1 x 2 x 6`; a float gave an IndexError
    for bad in (True, 1.5):
        with pytest.raises(InputDataError, match=rf"demonstration={bad} must be an int index"):
            WarpPolicy(shape_space=space, demonstrations=torch.zeros(2, 6), demonstration=bad)


def test_regress_interpolates_one_mode(space):
    theta = space.training_latents[:4]
    # psi's first coordinate follows theta's first; fine for one mode.
    psi = torch.zeros(4, 6, dtype=DTYPE)
    psi[:, 0] = 0.01 * theta[:, 0] / theta[:, 0].abs().max()
    policy = RegressPolicy(shape_space=space, theta=theta, psi=psi)
    pred = policy.act_latent(theta[1])
    assert pred.shape == (6,)
    assert pred[0].item() == pytest.approx(psi[1, 0].item(), abs=4e-3)
    assert policy.act(space.canonical).shape == (6,)


def test_regress_predicts_a_shared_coordinate_without_warning(space):
    # every demonstration with the same y (a spatula's mid-plane): BoTorch's
    # "not standardized" InputDataWarning reached the user on every scoop repetition
    theta = space.training_latents[:4]
    psi = 0.01 * torch.randn(4, 6, generator=torch.Generator().manual_seed(0), dtype=DTYPE)
    psi[:, 1] = 0.0
    psi[:, 4] = 0.02
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        policy = RegressPolicy(shape_space=space, theta=theta, psi=psi)
    pred = policy.act_latent(space.training_latents[5])
    assert pred[1].item() == pytest.approx(0.0, abs=1e-9)
    assert pred[4].item() == pytest.approx(0.02, abs=1e-9)


def test_regress_averages_two_modes(space):
    # Each shape demonstrated from both sides: the regression predicts the average,
    # a control in neither mode (the paper's failure of R).
    t = space.training_latents[:2]
    theta = torch.cat([t, t])
    psi = torch.zeros(4, 6, dtype=DTYPE)
    psi[:, 0] = torch.tensor([0.04, 0.04, -0.04, -0.04], dtype=DTYPE)
    policy = RegressPolicy(shape_space=space, theta=theta, psi=psi)
    pred = policy.act_latent(t[0])
    assert abs(pred[0].item()) < 0.01


def test_regress_rejects_a_bad_latent_or_cloud(space):
    theta = space.training_latents[:4]
    psi = torch.zeros(4, 6, dtype=DTYPE)
    psi[:, 0] = 0.01 * theta[:, 0]
    policy = RegressPolicy(shape_space=space, theta=theta, psi=psi)
    # NaN gave `[nan] * 6` silently; a wrong size gave BoTorch's "Received 6, expected 3"
    with pytest.raises(InputDataError, match=r"theta contains NaN or inf \(\[0.1, nan, 0.0\]\)"):
        policy.act_latent(torch.tensor([0.1, float("nan"), 0.0], dtype=DTYPE))
    with pytest.raises(InputDataError, match=r"one `k` latent with k=3; got shape \(6,\)"):
        policy.act_latent(torch.zeros(6, dtype=DTYPE))
    with pytest.raises(InputDataError, match=r"k=3; got shape \(2, 3\)"):
        policy.act_latent(theta[:2])
    assert policy.act_latent(theta[:1]).shape == (6,)
    with pytest.raises(InputDataError, match=r"one `n x 3` cloud; got shape \(2, 150, 3\)"):
        policy.act(torch.stack([space.canonical, space.canonical]))
    # a training theta of another k was accepted and failed only at act time
    with pytest.raises(InputDataError, match="theta has k=2 but the shape space has k=3"):
        RegressPolicy(shape_space=space, theta=theta[:, :2], psi=psi)


def test_pick_demonstrations_is_seeded():
    demos = [torch.stack([torch.full((6,), 1.0), torch.full((6,), -1.0)]) for _ in range(20)]
    a = pick_demonstrations(demos, seed=1)
    assert torch.equal(a, pick_demonstrations(demos, seed=1))
    assert {a[i, 0].item() for i in range(20)} == {1.0, -1.0}
    with pytest.raises(InputDataError, match="no demonstrations"):
        pick_demonstrations([torch.zeros(0, 6)], seed=0)
    # a transposed `6 x 2` used to be reshaped into rows that mix coordinates
    with pytest.raises(InputDataError, match=r"object 1 must be a `d_i x 6` tensor .* got shape \(6, 2\)"):
        pick_demonstrations([torch.zeros(2, 6), torch.arange(12.0).reshape(6, 2)], seed=0)
    assert pick_demonstrations([torch.arange(6.0)], seed=0).shape == (1, 6)  # one control, unstacked


@pytest.fixture(scope="module")
def fsst() -> tuple[list[dict[str, float]], FeatureEncoder, CostModel]:
    """Cup features, their encoder, and a cost model whose best x1 equals the height."""
    feats = [{"height": h, "width": 0.05} for h in (0.06, 0.08, 0.10, 0.12)]
    enc = FeatureEncoder(["height", "width"], feats)
    z = torch.stack([enc.encode(f) for f in feats])
    # Cost: the best x1 equals the height; a GP learns it from a grid of executions.
    g = torch.Generator().manual_seed(0)
    rows_t, rows_p, rows_c = [], [], []
    for f, zi in zip(feats, z):
        psi = torch.rand(25, 6, generator=g, dtype=DTYPE) * 0.2
        rows_t.append(zi.expand(25, -1))
        rows_p.append(psi)
        rows_c.append((psi[:, 0] - f["height"]).abs() * 5)
    bounds = torch.tensor([[0.0] * 6, [0.2] * 6], dtype=DTYPE)
    model = CostModel(psi_bounds=bounds).fit(torch.cat(rows_t), torch.cat(rows_p), torch.cat(rows_c))
    return feats, enc, model


def test_fsst_acts_on_standardised_features(fsst):
    feats, enc, model = fsst
    z = torch.stack([enc.encode(f) for f in feats])
    assert z[:, 0].mean().abs() < 1e-12 and z[:, 0].std(unbiased=False) == pytest.approx(1.0)
    assert torch.all(z[:, 1] == 0)  # constant feature keeps unit scale
    policy = FSSTPolicy(features=enc, cost_model=model, config=SSTPolicyConfig(n_samples=2048))
    psi = policy.act_features({"height": 0.09, "width": 0.05})
    assert psi[0].item() == pytest.approx(0.09, abs=0.025)
    with pytest.raises(InputDataError, match="act_features"):
        policy.act(torch.zeros(10, 3))
    with pytest.raises(InputDataError, match="missing"):
        enc.encode({"height": 0.1})


def test_feature_encoder_and_fsst_name_bad_arguments(fsst):
    feats, enc, model = fsst
    with pytest.raises(InputDataError,
                       match=r"names must be a list of feature names; got the string 'height': pass \['height'\]"):
        FeatureEncoder("height", feats)
    with pytest.raises(InputDataError, match=r"one mapping per object .*pass \[features\] for one object"):
        FeatureEncoder(["height"], feats[0])
    with pytest.raises(InputDataError, match=r"features must be numbers .*\{'height': '10cm'\}"):
        FeatureEncoder(["height"], [{"height": "10cm"}])
    with pytest.raises(InputDataError, match=r"an object's features must be a mapping .*got list"):
        enc.encode([0.1, 0.05])
    with pytest.raises(InputDataError, match=r"features must be a FeatureEncoder; got list"):
        FSSTPolicy(features=["height", "width"], cost_model=model)
    with pytest.raises(InputDataError, match=r"shape_space must be a ShapeSpace; got str 'space.pt'"):
        WarpPolicy(shape_space="space.pt", demonstrations=torch.zeros(1, 6))
    with pytest.raises(InputDataError, match=r"shape_space must be a ShapeSpace; got str 'space.pt'"):
        RegressPolicy(shape_space="space.pt", theta=torch.zeros(1, 2), psi=torch.zeros(1, 6))


def test_fsst_latent_propose_save_and_load(fsst, tmp_path: Path):
    feats, enc, model = fsst
    policy = FSSTPolicy(features=enc, cost_model=model, config=SSTPolicyConfig(n_samples=512, seed=3))
    obj = {"height": 0.09, "width": 0.05}
    torch.testing.assert_close(policy.latent(obj), enc.encode(obj))
    with pytest.raises(InputDataError, match="latent\\(info"):
        policy.latent(torch.zeros(10, 3))
    cands = policy.propose_features(obj, 2)
    assert cands.shape == (2, 6)
    assert (cands >= 0).all() and (cands <= 0.2).all()
    with pytest.raises(InputDataError, match="propose_features"):
        policy.propose(torch.zeros(10, 3), 2)
    path = tmp_path / "fsst.pt"
    policy.save(path)
    torch.load(path, weights_only=True)
    loaded = FSSTPolicy.load(path)
    assert loaded.config == policy.config and loaded.features.names == enc.names
    torch.testing.assert_close(loaded.latent(obj), policy.latent(obj))
    torch.testing.assert_close(loaded.act_features(obj), policy.act_features(obj))
    with pytest.raises(InputDataError, match=r"not a saved SSTPolicy .*it holds a saved FSSTPolicy: load it with "
                                             r"FSSTPolicy.load"):
        SSTPolicy.load(path)


def test_regress_fit_failure_warns_and_keeps_the_initial_hyperparameters(space, monkeypatch):
    from botorch.exceptions.errors import ModelFittingError

    initial = {}

    def fail(mll, **kwargs):  # BoTorch's fit, failing before it changes anything
        initial.update({k: v.clone() for k, v in mll.model.state_dict().items()})
        raise ModelFittingError("All attempts to fit the model have failed.")

    monkeypatch.setattr("sst_torch.policies.regress.fit_gpytorch_mll", fail)
    theta = space.training_latents[:4]
    psi = torch.linspace(-0.05, 0.05, 24, dtype=DTYPE).reshape(4, 6)
    with pytest.warns(ModelFitWarning, match="Regress GP on 4 demonstrations failed"):
        policy = RegressPolicy(shape_space=space, theta=theta, psi=psi)
    kept = policy.model.state_dict()
    assert initial and set(kept) == set(initial)
    for key, value in initial.items():  # the hyperparameters the fit started from, untouched
        torch.testing.assert_close(kept[key], value, rtol=0, atol=0)
    out = policy.act_latent(theta[0])
    assert torch.isfinite(out).all() and out.shape == (6,)


def test_regress_fit_retries_are_seeded_and_leave_the_global_rng_alone(space, fit_that_retries):
    fits = fit_that_retries("sst_torch.policies.regress")
    theta = space.training_latents[:4]
    psi = torch.zeros(4, 6, dtype=DTYPE)
    psi[:, 0] = theta[:, 0]
    states = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        expected = torch.rand(3)
        torch.manual_seed(seed)
        policy = RegressPolicy(shape_space=space, theta=theta, psi=psi)
        assert torch.equal(torch.rand(3), expected)  # the global RNG was not consumed
        # the retry happened, from hyperparameters sampled away from the initial ones
        (first, retry), = fits
        assert any(not torch.equal(first[name], retry[name]) for name in first)
        fits.clear()
        states.append(policy.model.state_dict())
    for name, value in states[0].items():
        assert torch.equal(value, states[1][name]), name


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_warp_and_regress_take_a_cuda_cloud(space):
    # the shape space registers a CUDA cloud on the GPU; the controls come back as on the CPU
    demo = torch.tensor([[0.03, 0.0, 0.0, 0.03, 0.0, 0.02]], dtype=DTYPE)
    stretched = space.canonical * torch.tensor([1.5, 1.0, 1.0], dtype=DTYPE)
    warp = WarpPolicy(shape_space=space, demonstrations=demo)
    torch.testing.assert_close(warp.act(stretched.cuda()), warp.act(stretched), atol=1e-6, rtol=1e-6)
    theta = space.training_latents[:4]
    regress = RegressPolicy(shape_space=space, theta=theta, psi=0.01 * torch.randn(4, 6, dtype=DTYPE,
                            generator=torch.Generator().manual_seed(0)))
    torch.testing.assert_close(regress.act(stretched.cuda()), regress.act(stretched), atol=1e-6, rtol=1e-6)
