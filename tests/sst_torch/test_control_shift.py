"""Tests of :mod:`sst_torch.control_shift` and ``CostModelConfig(control_shift=True)``,
with the real GPyTorch kernels and BoTorch fits."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from sst_torch.control_shift import ControlShiftKernel, initial_shift
from sst_torch.cost_model import CostModel, CostModelConfig, build_kernel
from sst_torch.errors import ConfigError

D = torch.float64
PSI_BOUNDS = torch.tensor([[0.0] * 6, [1.0] * 6], dtype=D)
THETA_BOUNDS = torch.tensor([[0.0, 0.0], [1.0, 1.0]], dtype=D)
#: The control that works on shape ``theta`` (first two psi dims): it moves with the shape.
SLOPE = torch.tensor([[0.6, 0.0], [0.0, -0.5]], dtype=D)
WIDTH = 0.06


def best_psi(theta: torch.Tensor) -> torch.Tensor:
    """The control of the lowest cost on ``theta`` (the other four dims do not matter)."""
    first = 0.2 + theta @ SLOPE.T + torch.tensor([0.0, 0.5], dtype=D)
    return torch.cat([first, torch.full((*theta.shape[:-1], 4), 0.5, dtype=D)], dim=-1)


def cost_of(theta: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
    """A narrow good region of the controls, at :func:`best_psi`, on a flat failing plateau."""
    miss = (psi[..., :2] - best_psi(theta)[..., :2]).square().sum(-1)
    return 1 - torch.exp(-miss / (2 * WIDTH**2))


def moving_needle_data(seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Four training shapes, each with its best control, controls near it and random ones;
    the costs carry a little noise, as simulated ones do."""
    g = torch.Generator().manual_seed(seed)
    shapes = torch.tensor([[0.1, 0.2], [0.9, 0.1], [0.2, 0.9], [0.8, 0.8]], dtype=D)
    theta, psi = [], []
    for t in shapes:
        near = best_psi(t) + 0.05 * torch.randn(6, 6, generator=g, dtype=D)
        far = torch.rand(8, 6, generator=g, dtype=D)
        rows = torch.cat([best_psi(t).unsqueeze(0), near, far]).clamp(0, 1)
        psi.append(rows)
        theta.append(t.expand(rows.shape[0], 2))
    theta, psi = torch.cat(theta), torch.cat(psi)
    return theta, psi, cost_of(theta, psi) + 0.02 * torch.randn(psi.shape[0], generator=g, dtype=D)


def test_a_zero_shift_is_the_base_kernel_and_a_shift_moves_the_controls() -> None:
    base = build_kernel("product", dim_theta=2)
    covar = ControlShiftKernel(base, dim_theta=2)
    x = torch.rand(7, 8, generator=torch.Generator().manual_seed(1), dtype=D)
    assert covar.shift.shape == (6, 2) and covar.shift.dtype == D and not covar.shift.any()
    torch.testing.assert_close(covar(x).to_dense(), base(x).to_dense())
    with torch.no_grad():
        covar.shift.copy_(torch.rand(6, 2, generator=torch.Generator().manual_seed(2), dtype=D))
    moved = x.clone()
    moved[:, 2:] = x[:, 2:] - x[:, :2] @ covar.shift.T
    torch.testing.assert_close(covar.shifted(x), moved)
    torch.testing.assert_close(covar(x).to_dense(), base(moved).to_dense())
    torch.testing.assert_close(covar(x, diag=True), base(moved, diag=True))
    assert not torch.allclose(covar(x).to_dense(), base(x).to_dense())


def test_the_kernel_names_inputs_of_the_wrong_size() -> None:
    covar = ControlShiftKernel(build_kernel("product", dim_theta=2), dim_theta=2)
    with pytest.raises(ValueError, match=r"inputs have 7 dims; this kernel expects k \+ d = 2 \+ 6"):
        covar.shifted(torch.zeros(3, 7, dtype=D))
    with pytest.raises(ValueError, match="dim_theta=0 and dim_psi=6 must both be >= 1"):
        ControlShiftKernel(build_kernel("product", dim_theta=2), dim_theta=0)


def test_initial_shift_regresses_each_objects_best_control_on_its_latent() -> None:
    g = torch.Generator().manual_seed(3)
    shapes = torch.rand(6, 2, generator=g, dtype=D)
    A = torch.rand(6, 2, generator=g, dtype=D)
    theta = shapes.repeat_interleave(3, dim=0)
    psi = torch.rand(18, 6, generator=g, dtype=D)
    cost = torch.ones(18, dtype=D)
    best = torch.arange(6) * 3 + torch.tensor([0, 2, 1, 1, 0, 2])  # each object's lowest cost
    cost[best] = 0.1
    psi[best] = 0.3 + shapes @ A.T  # (exactly linear in the latent, plus an offset)
    torch.testing.assert_close(initial_shift(torch.cat([theta, psi], -1), cost, dim_theta=2), A)
    one = torch.cat([shapes[:1].expand(5, 2), psi[:5]], -1)  # a single object: nothing to regress
    assert not initial_shift(one, cost[:5], dim_theta=2).any()


def test_the_shifted_model_carries_a_moving_good_region_to_a_new_shape(tmp_path: Path) -> None:
    theta, psi, cost = moving_needle_data()
    fit, later = slice(0, -5), slice(-5, None)  # (the last 5 rows come in a warm-started refit)
    new = torch.tensor([0.5, 0.5], dtype=D)  # between the four training shapes
    candidates = torch.cat([best_psi(new).unsqueeze(0), best_psi(theta[::15])])  # its best, then the others'
    plain = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=THETA_BOUNDS).fit(theta[fit], psi[fit], cost[fit])
    config = CostModelConfig(control_shift=True, warm_start=True)
    shifted = CostModel(psi_bounds=PSI_BOUNDS, theta_bounds=THETA_BOUNDS, config=config)
    shifted.fit(theta[fit], psi[fit], cost[fit])
    assert shifted.last_fit_ok and shifted.psi_lengthscales is not None
    mine, others = shifted.predict(new, candidates)[0].detach().split([1, 4])
    # the new shape's own best control is predicted to work, and better than the
    # training shapes' best controls (which miss it on the new shape)
    assert float(mine) < 0.5 < float(others.min())
    assert float(mine) < float(plain.predict(new, candidates[:1])[0]) - 0.2
    # the fitted shift is, in the normalised box, the slope of the good control on the shape
    first = shifted.model.covar_module.shift.detach().clone()
    torch.testing.assert_close(first[:2], SLOPE, atol=0.1, rtol=0.0)

    shifted.save(tmp_path / "m.pt")
    loaded = CostModel.load(tmp_path / "m.pt")
    assert loaded.config.control_shift and isinstance(loaded.model.covar_module, ControlShiftKernel)
    torch.testing.assert_close(loaded.model.covar_module.shift, shifted.model.covar_module.shift)
    torch.testing.assert_close(loaded.predict(theta, psi)[0], shifted.predict(theta, psi)[0])
    # a warm-started refit starts from the fitted shift (not from initial_shift again),
    # so with a few new points it ends close to where it was
    shifted.update(theta[later], psi[later], cost[later])
    assert shifted.last_fit_ok and shifted.cold_refits == 0 and shifted.num_data == theta.shape[0]
    torch.testing.assert_close(shifted.model.covar_module.shift[:2], first[:2], atol=0.05, rtol=0.0)


def test_control_shift_must_be_a_bool() -> None:
    with pytest.raises(ConfigError, match=r"control_shift='yes' must be True or False"):
        CostModelConfig(control_shift="yes")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=r"warm_start=1 must be True or False"):
        CostModelConfig(warm_start=1)  # type: ignore[arg-type]
