"""Tests of pycpd_config: our registration runs pycpd 2.0.0's model on the same pair."""

from __future__ import annotations

import numpy as np
import pycpd  # (the test extra pins pycpd 2.0.0: a missing one is a broken set-up, not a skip)
import pytest
import torch

from sst_torch.errors import ConfigError, InputDataError
from sst_torch.registration import CPDConfig, pycpd_config, register


def cloud(n: int, *, seed: int, stretch: tuple[float, float, float], radius: float) -> torch.Tensor:
    """A bent ellipsoid of `n` points, centred, with RMS radius `radius` (cm-like units)."""
    gen = torch.Generator().manual_seed(seed)
    pts = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    pts = pts / pts.norm(dim=1, keepdim=True) * torch.rand(n, 1, generator=gen, dtype=torch.float64) ** (1 / 3)
    pts = pts * torch.tensor(stretch, dtype=torch.float64)
    pts[:, 2] += 0.8 * pts[:, 0] ** 2
    pts = pts - pts.mean(0)
    return pts * radius / pts.square().sum(-1).mean().sqrt()


# Same centroid and RMS radius (3 units, so a conversion that forgot a factor of R shows):
# then our normalised problem is pycpd's problem, and the two must agree to rounding.
SRC = cloud(120, seed=0, stretch=(1.0, 1.0, 1.0), radius=3.0)
TGT = cloud(130, seed=1, stretch=(1.4, 0.7, 1.1), radius=3.0)
EXACT = CPDConfig(dtype=torch.float64)  # exact M x M solve, like pycpd's default


def run_pycpd(source, target, **kwargs):
    reg = pycpd.DeformableRegistration(X=target.numpy(), Y=source.numpy(), **kwargs)
    warped, _ = reg.register()
    return torch.as_tensor(warped), int(reg.iteration)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"beta": 1.5, "alpha": 0.5, "tolerance": 1e-4}, {"w": 0.1}],
    ids=["defaults", "narrow-weak-tight", "outliers"],
)
def test_same_model_as_pycpd(kwargs):
    ours = register(SRC, TGT, config=pycpd_config(SRC, TGT, base=EXACT, **kwargs))
    theirs, iters = run_pycpd(SRC, TGT, **kwargs)
    moved = float((theirs - SRC).norm(dim=-1).mean())
    assert moved > 0.3  # the warp is far from the identity, so agreement means something
    assert int(ours.n_iter) == iters and 3 < iters < 100
    assert float((ours.warped - theirs).norm(dim=-1).max()) < 1e-6 * moved


def test_a_source_of_another_size_is_first_scaled_to_the_target():
    # Ours matches centroid and scale before warping; pycpd, given the source already
    # scaled to the target's size (and its kernel width scaled alike), then solves the
    # same problem. This pins down which radius each setting is converted with.
    big = SRC * (5.0 / 3.0) + torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    ours = register(big, TGT, config=pycpd_config(big, TGT, base=EXACT, beta=2.5, alpha=0.7, w=0.05))
    theirs, iters = run_pycpd(SRC, TGT, beta=2.5 * 3.0 / 5.0, alpha=0.7, w=0.05)
    assert int(ours.n_iter) == iters and 3 < iters < 100  # stopped by the converted tolerance
    assert float((ours.warped - theirs).norm(dim=-1).max()) < 1e-6


def test_conversion_follows_the_units():
    # the same pair in other units (x 0.01) with pycpd's settings converted by hand
    # (lengths x 0.01; alpha, which weighs sigma2, x 1e4; the sigma2 tolerance x 1e-4)
    # gives the same warp, scaled
    cfg_cm = pycpd_config(SRC, TGT, base=EXACT, beta=2.0, alpha=2.0, tolerance=1e-3)
    cfg_m = pycpd_config(SRC * 0.01, TGT * 0.01, base=EXACT, beta=0.02, alpha=2e4, tolerance=1e-7)
    assert cfg_cm.beta == pytest.approx(cfg_m.beta) and cfg_cm.lambda_ == pytest.approx(cfg_m.lambda_)
    assert cfg_cm.tol_abs == pytest.approx(cfg_m.tol_abs) and cfg_cm.tol == 0.0
    res_cm, res_m = register(SRC, TGT, config=cfg_cm), register(SRC * 0.01, TGT * 0.01, config=cfg_m)
    assert int(res_cm.n_iter) == int(res_m.n_iter)
    assert torch.allclose(res_cm.warped * 0.01, res_m.warped, atol=1e-9)


def test_base_settings_are_kept():
    base = CPDConfig(low_rank=40, dtype=torch.float32, seed=3, sigma2_min=1e-5)
    cfg = pycpd_config(SRC, TGT, base=base, max_iterations=17)
    assert (cfg.low_rank, cfg.dtype, cfg.seed, cfg.sigma2_min, cfg.max_iter) == (40, torch.float32, 3, 1e-5, 17)


def test_absolute_tolerance_stops_early():
    loose = register(SRC, TGT, config=CPDConfig(tol=0.0, tol_abs=1e3, max_iter=50))
    off = register(SRC, TGT, config=CPDConfig(tol=0.0, tol_abs=0.0, max_iter=50))
    assert int(loose.n_iter) == 1 and bool(loose.converged)
    assert int(off.n_iter) == 50 and not bool(off.converged)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"beta": 0.0}, "pycpd_config's beta"),
        ({"alpha": -1.0}, "pycpd_config's alpha"),
        ({"tolerance": float("nan")}, "pycpd_config's tolerance"),
        ({"tolerance": "1e-3"}, "pycpd_config's tolerance must be a real number"),
        ({"w": 1.0}, "pycpd_config's w"),
        ({"max_iterations": 0}, "pycpd_config's max_iterations"),
        ({"max_iterations": 2.5}, "pycpd_config's max_iterations"),
        ({"max_iterations": True}, "pycpd_config's max_iterations"),
        ({"base": CPDConfig(refine_beta=0.5)}, "refine_beta"),
    ],
)
def test_bad_settings_raise(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        pycpd_config(SRC, TGT, **kwargs)


def test_numpy_scalars_are_accepted_as_numbers():
    cfg = pycpd_config(SRC, TGT, beta=np.float32(2.0), alpha=np.float64(2.0), max_iterations=np.int64(50))
    assert cfg == pycpd_config(SRC, TGT, beta=2.0, alpha=2.0, max_iterations=50)
    assert type(cfg.beta) is float and type(cfg.max_iter) is int


def test_outlier_weight_that_rounds_to_one_raises():
    # at a radius of 1e6 data units the converted w / (1 - w) is 1e18 times larger
    with pytest.raises(ConfigError, match="w=0.5 becomes"):
        pycpd_config(SRC * 1e6 / 3.0, TGT * 1e6 / 3.0, w=0.5)


def test_bad_clouds_raise():
    with pytest.raises(InputDataError, match="one config per target"):
        pycpd_config(SRC, torch.stack([TGT, TGT]))
    with pytest.raises(InputDataError, match="coincide"):
        pycpd_config(SRC, torch.ones(10, 3))
    with pytest.raises(InputDataError, match="coincide"):  # below register's float32 floor
        pycpd_config(SRC, TGT.float() * 1e-6, base=CPDConfig(dtype=torch.float32))
    with pytest.raises(InputDataError, match="NaN"):
        pycpd_config(SRC, torch.tensor(np.full((5, 3), np.nan)))
