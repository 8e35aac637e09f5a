"""Tests of :mod:`sst_torch.cost_model` with the real BoTorch/GPyTorch stack."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import pytest
import torch
from gpytorch.kernels import RBFKernel, ScaleKernel

from sst_torch.cost_model import (
    CostModel,
    CostModelConfig,
    PsiDirectionFeatures,
    compare_kernels,
    latent_bounds,
    spearman,
)
from sst_torch.errors import (
    ConfigError,
    DroppedDataWarning,
    InputDataError,
    ModelFitWarning,
    NotFittedError,
)

D = torch.float64
PSI_BOUNDS = torch.tensor([[-0.1] * 6, [0.1] * 6], dtype=D)


def data(n: int, *, k: int = 2, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    theta = torch.rand(n, k, generator=g, dtype=D)
    psi = (torch.rand(n, 6, generator=g, dtype=D) - 0.5) * 0.2
    cost = 1 - torch.exp(-((psi[:, :3] - 0.04 * theta[:, :1]) ** 2).sum(-1) / 0.005)
    return theta, psi, cost


class FlakyKernel(RBFKernel):
    """A real kernel that turns non-PSD (negated) when ``broken`` is set."""

    broken = False

    def forward(self, x1, x2, **params):  # type: ignore[override]
        out = super().forward(x1, x2, **params)
        return -out - 10.0 if self.broken else out


@pytest.mark.parametrize("kernel", ["product", "shared", "rbf"])
def test_fits_and_predicts_held_out_cost(kernel: str) -> None:
    theta, psi, cost = data(100)
    model = CostModel(psi_bounds=PSI_BOUNDS, config=CostModelConfig(kernel=kernel))
    model.fit(theta[:80], psi[:80], cost[:80])
    mean, std = model.predict(theta[80:], psi[80:])
    assert mean.shape == std.shape == (20,) and mean.dtype == D
    rmse = (mean - cost[80:]).pow(2).mean().sqrt()
    assert rmse < 0.5 * cost[80:].std()
    assert (std > 0).all()
    # std grows away from the data
    far = model.predict(theta[0], torch.full((6,), 0.1, dtype=D))[1]
    near = model.predict(theta[0], psi[0])[1]
    assert far > near


@pytest.mark.parametrize(
    "settings",
    [
        {"kernel": "product"},
        {"kernel": "shared"},
        {"kernel": "rbf"},
        {"psi_features": "direction"},
        {"prior_mean": "worst"},
        {"control_shift": True},
        {"control_nu": 0.5},
    ],
)
def test_predict_is_botorchs_posterior_marginals(settings: dict, tmp_path: Path) -> None:
    # predict computes each control's marginal without the joint `n x n` covariance;
    # it must give BoTorch's posterior mean and std, and the same gradients
    theta, psi, cost = data(60, seed=3)
    model = CostModel(psi_bounds=PSI_BOUNDS, config=CostModelConfig(**settings)).fit(theta, psi, cost)
    model.save(tmp_path / "m.pt")
    query_theta, query_psi = data(300, seed=4)[:2]
    for m in (model, CostModel.load(tmp_path / "m.pt")):
        p = query_psi.clone().requires_grad_(True)
        mean, std = m.predict(query_theta, p)
        (mean + 0.25 * std).sum().backward()
        p_ref = query_psi.clone().requires_grad_(True)
        post = m.model.posterior(torch.cat([query_theta, p_ref], -1))
        ref_mean, ref_std = post.mean.squeeze(-1), post.variance.squeeze(-1).sqrt()
        (ref_mean + 0.25 * ref_std).sum().backward()
        torch.testing.assert_close(mean, ref_mean, atol=1e-12, rtol=0.0)
        # (the joint covariance's diagonal k(x, x) comes from distances of about 1e-8
        # between a point and itself, which a Matern-1/2 factor turns into an error of
        # that size; predict evaluates k(x, x) at distance 0)
        torch.testing.assert_close(std, ref_std, atol=1e-7, rtol=0.0)
        torch.testing.assert_close(p.grad, p_ref.grad, atol=1e-6, rtol=1e-6)
        assert (std > 0).all() and std.max() > 1.5 * std.min()  # (a real spread to compare)


@pytest.mark.parametrize("sparse", [False, True])
def test_predict_with_a_custom_likelihood_and_kernel_matches_the_posterior(sparse: bool) -> None:
    # a custom likelihood goes through the marginal path; a sparse (SGPR) kernel brings
    # its own prediction strategy, which predict leaves to model.posterior
    from gpytorch.kernels import InducingPointKernel
    from gpytorch.likelihoods import GaussianLikelihood

    theta, psi, cost = data(50, seed=5)
    likelihood = GaussianLikelihood()
    kernel = None
    if sparse:
        inducing = torch.rand(10, 8, generator=torch.Generator().manual_seed(7), dtype=D)
        kernel = InducingPointKernel(ScaleKernel(RBFKernel(ard_num_dims=8)), inducing, likelihood=likelihood)
    model = CostModel(psi_bounds=PSI_BOUNDS, likelihood=likelihood, covar_module=kernel).fit(theta, psi, cost)
    query_theta, query_psi = data(100, seed=6)[:2]
    mean, std = model.predict(query_theta, query_psi)
    post = model.model.posterior(torch.cat([query_theta, query_psi], -1))
    torch.testing.assert_close(mean, post.mean.squeeze(-1), atol=1e-12, rtol=0.0)
    torch.testing.assert_close(std, post.variance.squeeze(-1).sqrt(), atol=1e-10, rtol=0.0)
    strategy = type(model.model.prediction_strategy).__name__
    assert strategy == ("SGPRPredictionStrategy" if sparse else "DefaultPredictionStrategy")


@pytest.mark.parametrize("warm_start", [False, True])
def test_worst_prior_mean_predicts_the_highest_cost_far_from_data(warm_start: bool) -> None:
    theta, psi, cost = data(200)
    keep = cost < 0.6  # only good executions, as demonstrations and UCB give (about 40)
    config = CostModelConfig(prior_mean="worst", warm_start=warm_start)
    model = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=D), config=config)
    model.fit(theta[keep][:10], psi[keep][:10], cost[keep][:10])
    model.update(theta[keep][10:], psi[keep][10:], cost[keep][10:])  # the warm-started refit re-pins the mean
    far_psi = torch.full((6,), 2.0, dtype=D)  # ten box widths from every execution
    far = model.predict(torch.tensor([1.0, 1.0], dtype=D), far_psi)[0]
    torch.testing.assert_close(far, cost[keep].max(), atol=1e-3, rtol=0.0)
    assert not model.model.mean_module.raw_constant.requires_grad
    learned = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=model.theta_bounds).fit(theta[keep], psi[keep], cost[keep])
    assert learned.predict(torch.tensor([1.0, 1.0], dtype=D), far_psi)[0] < far - 0.05


def test_warm_started_refit_matches_a_cold_fit(monkeypatch) -> None:
    import sst_torch.cost_model as cm

    starts = []  # the hyperparameters each fit starts from (the real BoTorch fit still runs)
    real_fit = cm.fit_gpytorch_mll

    def recording_fit(mll, **kwargs):
        starts.append({k: v.clone() for k, v in mll.model.state_dict().items() if "raw_" in k})
        return real_fit(mll, **kwargs)

    monkeypatch.setattr(cm, "fit_gpytorch_mll", recording_fit)
    theta, psi, cost = data(120, seed=3)
    warm = CostModel(psi_bounds=PSI_BOUNDS, config=CostModelConfig(warm_start=True))
    warm.fit(theta[:60], psi[:60], cost[:60])
    first_fit = {k: v.clone() for k, v in warm.model.state_dict().items() if "raw_" in k}
    before = warm.model.covar_module.state_dict()
    warm.fit(theta[:100], psi[:100], cost[:100])
    cold = CostModel(psi_bounds=PSI_BOUNDS, config=CostModelConfig(warm_start=False))
    cold.fit(theta[:60], psi[:60], cost[:60])
    cold.fit(theta[:100], psi[:100], cost[:100])
    # The warm refit starts from the first fit's hyperparameters; a cold refit starts from
    # the defaults, as the very first fit did (a warm start that did nothing passed before)
    assert len(starts) == 4
    assert all(torch.equal(starts[1][k], first_fit[k]) for k in first_fit)
    assert any(not torch.equal(starts[1][k], starts[0][k]) for k in first_fit)
    assert all(torch.equal(starts[3][k], starts[2][k]) for k in starts[2])
    # The refit optimised the hyperparameters (they moved from the previous fit's) ...
    after = warm.model.covar_module.state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before)
    # ... to a model as good as the one fitted from BoTorch's defaults.
    truth = cost[100:]
    rmse = {m: (m.predict(theta[100:], psi[100:])[0] - truth).pow(2).mean().sqrt() for m in (warm, cold)}
    assert rmse[warm] < 0.5 * truth.std()
    assert rmse[warm] < rmse[cold] + 0.1 * truth.std()


def _spread(model: CostModel, theta: torch.Tensor, psi: torch.Tensor) -> float:
    with torch.no_grad():
        return float(model.predict(theta, psi)[0].std())


def test_warm_start_trapped_at_a_constant_is_refitted_cold(tmp_path: Path) -> None:
    theta, psi, cost = data(80, seed=4)
    model = CostModel(psi_bounds=PSI_BOUNDS, config=CostModelConfig(warm_start=True))
    model.fit(theta[:60], psi[:60], cost[:60])
    assert model.cold_refits == 0 and _spread(model, theta, psi) > 0.3 * float(cost.std())
    # A chain that collapsed (output scale ~0, as one scooping collection's did): the
    # lengthscales then get no gradient, and a warm-started refit cannot leave it.
    model.model.covar_module.outputscale = 1e-12
    trapped = _spread(model, theta, psi)
    assert trapped < 1e-4 * float(cost.std())
    model.update(theta[60:], psi[60:], cost[60:])
    assert model.cold_refits == 1 and model.last_fit_ok
    assert _spread(model, theta, psi) > 0.3 * float(cost.std())
    rmse = (model.predict(theta, psi)[0] - cost).pow(2).mean().sqrt()
    assert rmse < 0.5 * cost.std()
    # the count is saved with the model
    model.save(tmp_path / "m.pt")
    assert CostModel.load(tmp_path / "m.pt").cold_refits == 1


def test_warm_start_on_constant_costs_is_not_refitted() -> None:
    theta, psi, _ = data(40, seed=5)
    flat = torch.full((40,), 0.7, dtype=D)  # a constant prediction is right here
    model = CostModel(psi_bounds=PSI_BOUNDS, config=CostModelConfig(warm_start=True))
    model.fit(theta[:30], psi[:30], flat[:30]).update(theta[30:], psi[30:], flat[30:])
    assert model.cold_refits == 0
    torch.testing.assert_close(model.predict(theta, psi)[0], flat, atol=1e-6, rtol=0.0)


def test_bounds_are_fixed_and_broadcasting_and_grad() -> None:
    theta, psi, cost = data(30)
    model = CostModel(psi_bounds=PSI_BOUNDS).fit(theta, psi, cost)
    expected = latent_bounds(theta, margin=0.1)
    torch.testing.assert_close(model.theta_bounds, expected)
    tf = model.model.input_transform
    assert not tf.learn_bounds
    torch.testing.assert_close(tf.bounds, torch.cat([expected, PSI_BOUNDS], 1))
    # theta `k` broadcasts against psi `b1 x b2 x 6`
    p = psi[:6].reshape(2, 3, 6).clone().requires_grad_(True)
    mean, std = model.predict(theta[0], p)
    assert mean.shape == (2, 3)
    (mean + std).sum().backward()
    assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0
    with pytest.raises(InputDataError, match="dims"):
        model.predict(torch.zeros(3, dtype=D), psi[:2])


def test_nan_costs_are_dropped_with_warning_and_recorded() -> None:
    theta, psi, cost = data(20)
    cost[[3, 7]] = torch.tensor([float("nan"), float("inf")], dtype=D)
    model = CostModel(psi_bounds=PSI_BOUNDS)
    with pytest.warns(DroppedDataWarning, match="Dropped 2 of 20"):
        model.fit(theta, psi, cost)
    assert model.num_data == 18 and model.dropped_X.shape == (2, 8)
    torch.testing.assert_close(model.dropped_X[:, 2:], psi[[3, 7]])
    assert torch.isfinite(model.predict(theta, psi)[0]).all()


def test_controls_far_outside_the_box_are_refused_and_nothing_is_lost() -> None:
    theta, psi, cost = data(12)
    model = CostModel(psi_bounds=PSI_BOUNDS).fit(theta, psi, cost)
    before = model.predict(theta, psi)[0]
    # controls in centimetres (the box is in metres): 100 times farther out
    with pytest.raises(InputDataError, match=r"psi row 0 .* \(and 11 more\) lies more than the box's width outside "
                                             r"psi_bounds .*scale centimetres by 0.01"):
        model.fit(theta, psi * 100.0, cost)
    with pytest.raises(InputDataError, match=r"psi row 1 "):
        model.update(theta[:2], torch.stack([psi[0], psi[1] + 0.5]), cost[:2])
    assert model.num_data == 12
    torch.testing.assert_close(model.predict(theta, psi)[0], before, rtol=0, atol=0)
    # up to a box width outside is accepted (a demonstration just outside the box, say)
    model.update(theta[:1], (psi[:1] * 0 + PSI_BOUNDS[1] + 0.19), cost[:1])
    assert model.num_data == 13


def test_zero_points_raise_and_duplicates_are_fine() -> None:
    model = CostModel(psi_bounds=PSI_BOUNDS)
    with pytest.raises(InputDataError, match="at least one"):
        model.fit(torch.zeros(0, 2, dtype=D), torch.zeros(0, 6, dtype=D), torch.zeros(0, dtype=D))
    with pytest.raises(InputDataError, match="at least one"), warnings.catch_warnings():
        warnings.simplefilter("ignore", DroppedDataWarning)
        model.fit(torch.zeros(2, 2, dtype=D), torch.zeros(2, 6, dtype=D), torch.full((2,), float("nan")))
    with pytest.raises(NotFittedError, match=r"not fitted; call fit\(theta, psi, cost\) first"):
        model.predict(torch.zeros(2, dtype=D), torch.zeros(6, dtype=D))
    # n one-dim latents given as a vector are not read as one n-dim latent (they were)
    with pytest.raises(InputDataError, match=r"theta has shape \(8,\), as many values as there are costs"):
        CostModel(psi_bounds=PSI_BOUNDS).fit(torch.rand(8, dtype=D), torch.rand(8, 6, dtype=D), torch.rand(8, dtype=D))
    theta, psi, cost = data(5)
    rep = lambda t: t.repeat(4, *([1] * (t.dim() - 1)))  # noqa: E731
    model.fit(rep(theta), rep(psi), rep(cost))
    assert model.num_data == 20
    mean, _ = model.predict(theta, psi)
    assert (mean - cost).abs().max() < 0.1


def test_fit_failure_keeps_previous_model_and_all_data(tmp_path: Path) -> None:
    theta, psi, cost = data(25)
    kernel = FlakyKernel(ard_num_dims=8)
    model = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(theta), covar_module=kernel)
    model.fit(theta[:20], psi[:20], cost[:20])
    before = model.predict(theta, psi)[0].detach()
    old = model.model
    kernel.broken = True  # every later fit deep-copies the now non-PSD kernel
    with pytest.warns(ModelFitWarning, match="keeping the previous model"):
        model.update(theta[20:], psi[20:], cost[20:])
    assert model.model is old and model.fit_failures == 1 and not model.last_fit_ok
    assert model.fitted_count == 20  # (the kept model's)
    assert model.all_count == 25 and model.num_data == 20  # all data kept; the model's own data
    torch.testing.assert_close(model.predict(theta, psi)[0].detach(), before)
    model.save(tmp_path / "kept.pt")  # what was saved is the model that was kept
    loaded = CostModel.load(tmp_path / "kept.pt", covar_module=FlakyKernel(ard_num_dims=8))
    torch.testing.assert_close(loaded.predict(theta, psi)[0].detach(), before)
    assert loaded.all_count == 25 and not loaded.last_fit_ok
    with pytest.warns(ModelFitWarning, match="last fit of this cost model failed"):
        loaded.condition(theta, psi, cost)  # (it keeps the earlier fit's hyperparameters, and says so)
    assert loaded.num_data == 25 and not loaded.last_fit_ok
    kernel.broken = False
    model.update(theta[:0], psi[:0], cost[:0])
    assert model.last_fit_ok and model.model.train_inputs[0].shape[0] == 25


def test_a_failed_first_fit_keeps_the_initial_hyperparameters_and_all_data() -> None:
    theta, psi, cost = data(12)
    kernel = FlakyKernel(ard_num_dims=8)
    kernel.broken = True
    model = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(theta), covar_module=kernel)
    with pytest.warns(ModelFitWarning, match="keeping the initial hyperparameters and all data"):
        model.fit(theta, psi, cost)
    assert model.is_fitted and not model.last_fit_ok and model.fit_failures == 1
    assert model.num_data == model.all_count == 12 and model.fitted_count == 0 and not model.conditioned
    kernel.broken = False  # (each fit deep-copies the template)
    model.fit(theta, psi, cost)
    assert model.last_fit_ok and model.fitted_count == 12


def test_condition_keeps_the_hyperparameters_and_conditions_on_the_new_data(tmp_path: Path) -> None:
    import copy

    theta, psi, cost = data(50)
    model = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(theta))
    with pytest.raises(NotFittedError, match="call fit first"):
        model.condition(theta, psi, cost)
    model.fit(theta[:40], psi[:40], cost[:40])
    assert not model.conditioned and model.fitted_count == 40
    fitted = {part: copy.deepcopy(getattr(model.model, part).state_dict())
              for part in ("covar_module", "likelihood", "mean_module")}
    before_mean, before_std = (v.detach() for v in model.predict(theta[40:], psi[40:]))
    # on the fit's own data it is the fitted posterior
    same = copy.deepcopy(model).condition(theta[:40], psi[:40], cost[:40])
    for a, b in zip(same.predict(theta, psi), model.predict(theta, psi)):
        torch.testing.assert_close(a, b)
    # ten new executions, one failed: the posterior moves to them, the hyperparameters stay
    cost = cost.clone()
    cost[45] = float("nan")
    with pytest.warns(DroppedDataWarning, match="Dropped 1 of 50"):
        model.condition(theta, psi, cost)
    assert model.num_data == 49 and model.all_count == 50 and model.last_fit_ok and model.fit_failures == 0
    assert model.conditioned and model.fitted_count == 40  # (the hyperparameters' data, not the GP's)
    for part, state in fitted.items():
        for name, value in getattr(model.model, part).state_dict().items():
            torch.testing.assert_close(value, state[name], msg=f"{part}.{name} changed")
    after_mean, after_std = (v.detach() for v in model.predict(theta[40:], psi[40:]))
    seen = torch.arange(10) != 5
    assert (after_std[seen] < before_std[seen]).all()
    error = lambda m: (m[seen] - cost[40:][seen]).abs().mean()  # noqa: E731
    assert error(after_mean) < 0.5 * error(before_mean)
    # it saves and loads as a fitted model does
    model.save(tmp_path / "conditioned.pt")
    loaded = CostModel.load(tmp_path / "conditioned.pt")
    for a, b in zip(loaded.predict(theta, psi), model.predict(theta, psi)):
        torch.testing.assert_close(a, b)
    assert loaded.conditioned and loaded.fitted_count == 40
    with pytest.warns(DroppedDataWarning):
        loaded.fit(theta, psi, cost)  # a fit makes it a fitted model again
    assert not loaded.conditioned and loaded.fitted_count == 49
    # a file saved before the two were recorded reads as unknown
    state = torch.load(tmp_path / "conditioned.pt", weights_only=True)
    del state["conditioned"], state["fitted_count"]
    old = CostModel.from_state(state)
    assert old.conditioned is None and old.fitted_count is None


@pytest.mark.parametrize(
    "config", [dict(prior_mean="worst"), dict(psi_features="direction"), dict(kernel="shared"), dict(control_shift=True)],
    ids=str,
)
def test_condition_on_the_fits_own_data_is_the_fitted_posterior(config: dict, tmp_path: Path) -> None:
    import copy

    theta, psi, cost = data(30)
    model = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(theta), config=CostModelConfig(**config))
    model.fit(theta, psi, cost)
    same = copy.deepcopy(model).condition(theta, psi, cost)
    for a, b in zip(same.predict(theta, psi), model.predict(theta, psi)):
        torch.testing.assert_close(a, b)
    same.save(tmp_path / "conditioned.pt")
    for a, b in zip(CostModel.load(tmp_path / "conditioned.pt").predict(theta, psi), model.predict(theta, psi)):
        torch.testing.assert_close(a, b)


def test_save_load_roundtrip_weights_only(tmp_path: Path) -> None:
    theta, psi, cost = data(30)
    cost[0] = float("nan")
    model = CostModel(psi_bounds=PSI_BOUNDS, config=CostModelConfig(kernel="rbf", theta_margin=0.2))
    with pytest.warns(DroppedDataWarning):
        model.fit(theta, psi, cost)
    path = tmp_path / "cost.pt"
    model.save(path)
    torch.load(path, weights_only=True)  # loadable with the safe loader
    loaded = CostModel.load(path)
    assert loaded.config == model.config
    torch.testing.assert_close(loaded.train_X, model.train_X)
    torch.testing.assert_close(loaded.dropped_X, model.dropped_X)
    for a, b in zip(model.predict(theta, psi), loaded.predict(theta, psi)):
        torch.testing.assert_close(a, b)
    custom = CostModel(psi_bounds=PSI_BOUNDS, covar_module=RBFKernel(ard_num_dims=8)).fit(theta[1:], psi[1:], cost[1:])
    custom.save(path)
    with pytest.raises(InputDataError, match="custom kernel"):
        CostModel.load(path)
    torch.testing.assert_close(
        CostModel.load(path, covar_module=RBFKernel(ard_num_dims=8)).predict(theta, psi)[0],
        custom.predict(theta, psi)[0],
    )
    with pytest.raises(InputDataError, match=r"parameters do not fit the model rebuilt .*pass the covar_module"):
        CostModel.load(path, covar_module=ScaleKernel(RBFKernel(ard_num_dims=8)))  # (another structure)
    model.save(path)
    with pytest.raises(InputDataError, match=r"configured kernel \(kernel='rbf'\), not a custom one; load it without "
                                             r"covar_module"):
        CostModel.load(path, covar_module=RBFKernel(ard_num_dims=8))
    # a damaged file, and one from a version with other settings, are named as such
    state = torch.load(path, weights_only=True)
    torch.save({k: v for k, v in state.items() if k != "custom_kernel"}, tmp_path / "damaged.pt")
    with pytest.raises(InputDataError, match=r"damaged \(it lacks \['custom_kernel'\]\); save it again"):
        CostModel.load(tmp_path / "damaged.pt")
    torch.save({**state, "config": {**state["config"], "warp_outcome": True}}, tmp_path / "newer.pt")
    with pytest.raises(InputDataError,
                       match=r"settings \['warp_outcome'\] that this version of sst_torch does not know"):
        CostModel.load(tmp_path / "newer.pt")


def test_control_nu_sets_the_control_factor_and_survives_save_and_load(tmp_path: Path) -> None:
    theta, psi, cost = data(30)
    model = CostModel(psi_bounds=PSI_BOUNDS, config=CostModelConfig(control_nu=0.5)).fit(theta, psi, cost)
    shape, control = model.model.covar_module.base_kernel.kernels
    assert shape.nu == 2.5 and control.nu == 0.5  # the shape factor stays Matern-5/2
    assert list(control.active_dims) == list(range(2, 8))
    default = CostModel(psi_bounds=PSI_BOUNDS).fit(theta, psi, cost)
    # a rougher kernel is another model: its predictions between the data differ
    between = (psi[:10] + psi[10:20]) / 2
    assert not torch.allclose(model.predict(theta[:10], between)[0], default.predict(theta[:10], between)[0], atol=1e-3)
    model.save(tmp_path / "m.pt")
    loaded = CostModel.load(tmp_path / "m.pt")
    assert loaded.config.control_nu == 0.5 and loaded.model.covar_module.base_kernel.kernels[1].nu == 0.5
    torch.testing.assert_close(loaded.predict(theta, between[0])[0], model.predict(theta, between[0])[0])


def test_shared_kernel_keeps_the_control_surface_at_a_far_shape(tmp_path: Path) -> None:
    # every training shape has the same cost surface over psi: low around one control
    g = torch.Generator().manual_seed(1)
    theta = torch.rand(60, 2, generator=g, dtype=D)
    psi = (torch.rand(60, 6, generator=g, dtype=D) - 0.5) * 0.2
    good = torch.tensor([0.05, -0.05, 0.0, 0.0, 0.0, 0.0], dtype=D)
    cost = 1 - torch.exp(-((psi[:, :3] - good[:3]) ** 2).sum(-1) / 0.005)
    bounds = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=D)
    far_theta = torch.tensor([1.0, 1.0], dtype=D) * 30  # beyond every shape lengthscale
    probe = torch.stack([good, -good])  # the good control and its mirror, which fails
    cfg = CostModelConfig(kernel="shared")
    shared = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=bounds, config=cfg).fit(theta, psi, cost)
    assert list(shared.model.covar_module.kernels[0].base_kernel.active_dims) == list(range(2, 8))
    assert shared.psi_lengthscales.shape == (6,)
    mean = shared.predict(far_theta, probe)[0]
    assert mean[0] < mean[1] - 0.5  # the far shape still prefers the control that worked
    product = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=bounds).fit(theta, psi, cost)
    pmean = product.predict(far_theta, probe)[0]
    assert (pmean[0] - pmean[1]).abs() < 0.05  # the product reverts to its constant mean at both
    shared.save(tmp_path / "m.pt")
    loaded = CostModel.load(tmp_path / "m.pt")
    assert loaded.config.kernel == "shared"
    torch.testing.assert_close(loaded.predict(far_theta, probe)[0], mean)


def test_bad_settings_raise() -> None:
    with pytest.raises(InputDataError, match="out of order"):
        CostModel(psi_bounds=PSI_BOUNDS.flip(0))
    with pytest.raises(InputDataError, match="2 x 6"):
        CostModel(psi_bounds=torch.zeros(2, 5))
    with pytest.raises(ConfigError, match="kernel"):
        CostModelConfig(kernel="linear")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"control_nu=1.0 is not a Matern smoothness; use one of \(0.5, 1.5, 2.5\)"):
        CostModelConfig(control_nu=1.0)
    with pytest.raises(ConfigError, match="theta_margin"):
        CostModelConfig(theta_margin=-1.0)
    with pytest.raises(ConfigError, match="prior_mean='zero'"):
        CostModelConfig(prior_mean="zero")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="psi_features='angles'"):
        CostModelConfig(psi_features="angles")  # type: ignore[arg-type]
    theta, psi, cost = data(5)
    psi[0, 0] = float("nan")
    with pytest.raises(InputDataError, match="only costs"):
        CostModel(psi_bounds=PSI_BOUNDS).fit(theta, psi, cost)
    # theta and psi of different n: named, not torch's broadcast RuntimeError
    theta, psi, cost = data(5)
    with pytest.raises(InputDataError, match=r"theta \(5, 2\) and psi \(4, 6\) do not broadcast"):
        CostModel(psi_bounds=PSI_BOUNDS).fit(theta, psi[:4], cost)
    model = CostModel(psi_bounds=PSI_BOUNDS).fit(theta, psi, cost)
    with pytest.raises(InputDataError, match="do not broadcast"):
        model.predict(theta[:3], psi[:4])


def test_compare_kernels_and_spearman() -> None:
    theta, psi, cost = data(60)
    group = torch.arange(60) % 3
    res = compare_kernels(theta, psi, cost, psi_bounds=PSI_BOUNDS, group=group)
    assert set(res) == {"product", "shared", "rbf"}
    for r in res.values():
        assert r["rmse"] < cost.std() and r["spearman"] > 0.5
    x = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    assert spearman(torch.tensor([1.0, 1.0, 2.0]), torch.tensor([0.0, 0.0, 5.0])) == pytest.approx(1.0)
    # NaN has no rank: an error, not a confident -1
    with pytest.raises(InputDataError, match=r"NaN or inf in b at indices \[3\]"):
        spearman(x, torch.tensor([4.0, 3.0, 2.0, float("nan")]))
    with pytest.raises(InputDataError, match="NaN or inf in a"):
        spearman(torch.full((4,), float("nan")), x)
    bad = cost.clone()
    bad[7] = float("nan")
    with pytest.raises(InputDataError, match=r"finite costs; got NaN or inf at indices \[7\]"):
        compare_kernels(theta, psi, bad, psi_bounds=PSI_BOUNDS, group=group)
    for n_folds in (0, 1, 61):  # (0 was a ZeroDivisionError, 1 left an empty training fold)
        with pytest.raises(ConfigError, match=r"n_folds must be an integer in \[2, n=60\]"):
            compare_kernels(theta, psi, cost, psi_bounds=PSI_BOUNDS, n_folds=n_folds)
    with pytest.raises(ConfigError, match="at least 2 distinct groups"):
        compare_kernels(theta, psi, cost, psi_bounds=PSI_BOUNDS, group=torch.zeros(60, dtype=torch.long))
    # a group per row, of integers (a wrong length was a bare IndexError from the mask)
    for bad_group in (torch.arange(3), group.double(), group.reshape(20, 3)):
        with pytest.raises(InputDataError, match=r"group must be a `n` integer tensor \(n=60"):
            compare_kernels(theta, psi, cost, psi_bounds=PSI_BOUNDS, group=bad_group)


def test_compare_kernels_counts_the_folds_whose_fit_failed(monkeypatch: pytest.MonkeyPatch) -> None:
    from botorch.exceptions import ModelFittingError

    import sst_torch.cost_model as cm

    theta, psi, cost = data(30)
    group = torch.arange(30) % 3
    real, calls = cm.fit_gpytorch_mll, []

    def fails_first(mll, **kw):  # the first fold's fit fails, as a non-PSD kernel would make it
        calls.append(1)
        if len(calls) == 1:
            raise ModelFittingError("injected")
        return real(mll, **kw)

    monkeypatch.setattr(cm, "fit_gpytorch_mll", fails_first)
    with pytest.warns(ModelFitWarning, match=r"'product' failed on 1 of 3 folds"):
        res = compare_kernels(theta, psi, cost, psi_bounds=PSI_BOUNDS, group=group, kernels=("product", "rbf"))
    assert res["product"]["failed_folds"] == 1 and res["rbf"]["failed_folds"] == 0
    assert all(map(math.isfinite, (res["product"]["rmse"], res["product"]["nlpd"])))


def test_direction_features_see_only_p1_and_the_unit_direction(tmp_path: Path) -> None:
    tf = PsiDirectionFeatures()
    X = torch.tensor([[0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 3.0, 4.0], [0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=D)
    out = tf(X)
    torch.testing.assert_close(out[0], torch.tensor([0.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.6, 0.8], dtype=D))
    assert torch.isfinite(out[1]).all()  # p1 == p2: no NaN
    # The learned cost depends on the direction: stretching p2 - p1 changes nothing.
    theta, psi, _ = data(80, seed=4)
    d = psi[:, 3:] - psi[:, :3]
    cost = torch.sigmoid(8 * d[:, 0] / d.norm(dim=-1)) + psi[:, 1]
    model = CostModel(psi_bounds=PSI_BOUNDS, config=CostModelConfig(psi_features="direction"))
    model.fit(theta[:60], psi[:60], cost[:60])
    stretched = torch.cat([psi[60:, :3], psi[60:, :3] + 0.5 * d[60:]], dim=-1)
    mean, std = model.predict(theta[60:], psi[60:])
    torch.testing.assert_close(model.predict(theta[60:], stretched)[0], mean)
    assert (mean - cost[60:]).pow(2).mean().sqrt() < 0.5 * cost[60:].std()
    psi_grad = psi[60:].clone().requires_grad_(True)
    model.predict(theta[60:], psi_grad)[0].sum().backward()
    assert torch.isfinite(psi_grad.grad).all() and psi_grad.grad.abs().sum() > 0
    path = tmp_path / "direction.pt"
    model.save(path)
    torch.testing.assert_close(CostModel.load(path).predict(theta[60:], psi[60:])[0], mean)


def test_latent_bounds_treat_a_rounding_noise_range_as_zero() -> None:
    latents = torch.tensor([[0.2, 1.0, 5.0], [0.6, 1.0 + 1e-14, 5.0 + 1e-6], [0.4, 1.0 - 1e-15, 5.0]], dtype=D)
    bounds = latent_bounds(latents)
    # a normal range keeps its 10 % margin, however small; noise gets the half-width 1
    torch.testing.assert_close(bounds[:, 0], torch.tensor([0.16, 0.64], dtype=D))
    torch.testing.assert_close(bounds[:, 1], torch.tensor([0.0, 2.0], dtype=D))
    torch.testing.assert_close(bounds[:, 2], torch.tensor([5.0 - 1e-7, 5.0 + 1.1e-6], dtype=D), rtol=0, atol=1e-12)
    assert (bounds[1] - bounds[0]).min() > 1e-6


def test_predict_rejects_non_finite_inputs() -> None:
    theta, psi, cost = data(20)
    model = CostModel(psi_bounds=PSI_BOUNDS).fit(theta, psi, cost)
    bad = theta[0].clone()
    bad[1] = float("nan")
    with pytest.raises(InputDataError, match=r"theta contains NaN or inf \(\[.*nan\]\)"):
        model.predict(bad, psi[:3])
    wild = psi[:3].clone()
    wild[2, 0] = float("inf")
    with pytest.raises(InputDataError, match="psi contains NaN or inf"):
        model.predict(theta[:3], wild)
    # finite inputs stay differentiable
    p = psi[:3].clone().requires_grad_(True)
    model.predict(theta[0], p)[0].sum().backward()
    assert p.grad is not None and torch.isfinite(p.grad).all()


def test_fit_retries_are_seeded_and_leave_the_global_rng_alone(fit_that_retries) -> None:
    fits = fit_that_retries("sst_torch.cost_model")
    theta, psi, cost = data(20)
    states = []
    for seed in (1, 2):
        torch.manual_seed(seed)
        expected = torch.rand(3)
        torch.manual_seed(seed)
        model = CostModel(psi_bounds=PSI_BOUNDS).fit(theta, psi, cost)
        assert model.last_fit_ok
        assert torch.equal(torch.rand(3), expected)  # the global RNG was not consumed
        # the retry happened, from hyperparameters sampled away from the initial ones
        first, retry = fits[-1]
        assert any(not torch.equal(first[name], retry[name]) for name in first)
        states.append(model.model.state_dict())
    for name, value in states[0].items():
        assert torch.equal(value, states[1][name]), name


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_latents_train_the_cpu_gp() -> None:
    # a shape space fitted on CUDA clouds gives CUDA latents; the GP half lives on the CPU
    # (a CUDA theta met CPU psi in torch.cat at the first fit)
    theta, psi, cost = data(12)
    on_cuda = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(theta.cuda())).fit(theta.cuda(), psi, cost)
    on_cpu = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=latent_bounds(theta)).fit(theta, psi, cost)
    mean, std = on_cuda.predict(theta[0].cuda(), psi[:3])
    assert mean.device.type == "cpu" and on_cuda.bounds.device.type == "cpu"
    torch.testing.assert_close(mean, on_cpu.predict(theta[0], psi[:3])[0])
