"""Tests of batched non-rigid CPD: accuracy, invariances, bad input, devices."""

from __future__ import annotations

import math
import re

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sst_torch.errors import ConfigError, InputDataError
from sst_torch.geometry import nn_distances
from sst_torch.registration import CPDConfig, LowRankG, pad_clouds, register


def blob(n: int, *, seed: int, stretch: tuple[float, float, float] = (1.0, 1.0, 1.0)) -> torch.Tensor:
    """A `n x 3` float64 cloud filling a bent, stretched ellipsoid (units ~0.1 m)."""
    gen = torch.Generator().manual_seed(seed)
    pts = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    pts = pts / pts.norm(dim=1, keepdim=True) * torch.rand(n, 1, generator=gen, dtype=torch.float64) ** (1 / 3)
    pts = pts * torch.tensor(stretch, dtype=torch.float64) * 0.05
    pts[:, 2] += 2.0 * pts[:, 0] ** 2  # a bend, so the warp is not affine
    return pts


def random_rotation(seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    q, r = torch.linalg.qr(torch.randn(3, 3, generator=gen, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r))
    if torch.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


SRC = blob(150, seed=0)
TGT = blob(160, seed=1, stretch=(1.3, 0.8, 1.1))
CFG = CPDConfig(max_iter=60, tol=0.0)


def mean_nn(target: torch.Tensor, warped: torch.Tensor) -> float:
    return float(nn_distances(target, warped).mean())


def test_registration_recovers_the_target_shape_and_orders_like_source():
    # Judged against an independent, denser sample of the target's shape: matching the
    # target's own sample points more closely than that would be over-fitting.
    stretch = (2.0, 0.6, 1.3)
    target, reference = blob(160, seed=1, stretch=stretch), blob(400, seed=7, stretch=stretch)
    res = register(SRC, target, config=CFG)
    assert res.warped.shape == SRC.shape == res.displacements.shape
    assert torch.allclose(res.warped, SRC + res.displacements)
    floor = mean_nn(reference, target)  # two samples of the same shape
    before, after = mean_nn(reference, SRC), mean_nn(reference, res.warped)
    assert after - floor < 0.1 * (before - floor)
    assert int(res.n_iter) == 60 and not bool(res.converged)


def test_converges_with_tolerance():
    res = register(SRC, TGT, config=CPDConfig(tol=1e-3, max_iter=500))
    assert bool(res.converged) and 1 <= int(res.n_iter) < 500


def test_displacement_field_matches_displacements_at_source_points():
    for cfg in (CFG, CPDConfig(max_iter=30, low_rank=40)):
        res = register(SRC, TGT, config=cfg)
        assert torch.allclose(res.displacement_at(SRC), res.displacements, atol=1e-7)
        # The field is smooth: a point 1 mm from a source point moves almost like it.
        near = SRC[:10] + torch.tensor([1e-3, 0.0, 0.0], dtype=torch.float64)
        field = res.displacement_at(near)
        assert field.shape == (10, 3)
        assert (field - res.displacements[:10]).norm(dim=-1).max() < 3e-3
        # Far from the source the kernel part vanishes: only the similarity part is left.
        far = res.displacement_at(SRC[:3] + 10.0)
        far_expect = (res.target_scale / res.source_scale - 1) * (SRC[:3] + 10.0 - res.source_mean) + (
            res.target_mean - res.source_mean
        )
        assert torch.allclose(far, far_expect, atol=1e-9)


def test_batch_with_masks_equals_single_registrations():
    targets = [TGT, blob(120, seed=2, stretch=(0.9, 1.2, 1.0))]
    batch, mask = pad_clouds(targets)
    res = register(SRC, batch, config=CFG, target_mask=mask)
    assert res.warped.shape == (2, len(SRC), 3)
    for i, tgt in enumerate(targets):
        single = register(SRC, tgt, config=CFG)
        assert torch.allclose(res.warped[i], single.warped, atol=1e-8)
        assert torch.allclose(res.displacement_at(SRC[:5])[i], single.displacement_at(SRC[:5]), atol=1e-8)


def test_low_rank_reused_across_targets_is_close_to_full_rank():
    cfg = CPDConfig(beta=0.6, max_iter=60, tol=0.0)
    full = register(SRC, TGT, config=cfg)
    exact = register(SRC, TGT, config=cfg, low_rank=LowRankG.build(SRC, beta=cfg.beta, k=len(SRC)))
    assert torch.allclose(exact.warped, full.warped, atol=1e-8)
    lr = LowRankG.build(SRC, beta=cfg.beta, k=100)
    low = register(SRC, TGT, config=cfg, low_rank=lr)
    again = register(SRC, torch.stack([TGT[:150], TGT[10:]]), config=cfg, low_rank=lr)
    assert again.warped.shape == (2, 150, 3)
    assert mean_nn(TGT, low.warped) < 1.3 * mean_nn(TGT, full.warped)
    with pytest.raises(InputDataError, match="another source"):
        register(SRC + 1.0, TGT, config=cfg, low_rank=lr)
    with pytest.raises(InputDataError, match="another source"):
        register(SRC, TGT, config=CPDConfig(beta=0.3), low_rank=lr)


def test_randomised_low_rank_is_seeded_and_accurate():
    big = blob(600, seed=3)
    a = LowRankG.build(big, beta=0.3, k=40, seed=1)
    b = LowRankG.build(big, beta=0.3, k=40, seed=1)
    assert torch.equal(a.q, b.q) and torch.equal(a.lam, b.lam)
    from sst_torch.registration.cpd import _normalise, gaussian_kernel

    y, _, _ = _normalise(big)
    g = gaussian_kernel(y, y, 0.3)
    top = torch.linalg.eigvalsh(g).flip(0)[:40]
    assert torch.allclose(a.lam[:10], top[:10], rtol=1e-3)
    assert torch.allclose(a.lam, top, rtol=0.05)
    assert torch.allclose(g @ a.extend, a.q, atol=1e-8)


def test_float32_matches_float64():
    r64 = register(SRC, TGT, config=CFG)
    r32 = register(SRC.float(), TGT.float(), config=CFG)
    assert r32.warped.dtype == torch.float32
    assert (r32.warped.double() - r64.warped).abs().max() < 1e-3 * 0.05


def test_float32_low_rank_is_finite_at_tiny_sigma():
    cfg = CPDConfig(max_iter=200, tol=0.0, low_rank=40, dtype=torch.float32, sigma2_min=1e-8)
    res = register(SRC, SRC[torch.randperm(150, generator=torch.Generator().manual_seed(0))], config=cfg)
    assert torch.isfinite(res.warped).all() and torch.isfinite(res.coeffs).all()


def test_units_do_not_change_the_result():
    metres = register(SRC, TGT, config=CFG)
    cm = register(SRC * 100, TGT * 100, config=CFG)
    assert torch.allclose(cm.warped / 100, metres.warped, atol=1e-9)
    assert int(cm.n_iter) == int(metres.n_iter)


def test_identical_source_and_target_give_zero_warp():
    res = register(SRC, SRC.clone(), config=CPDConfig(max_iter=100))
    assert torch.isfinite(res.displacements).all()
    assert res.displacements.norm(dim=-1).max() < 1e-3 * 0.05


@pytest.mark.parametrize("name", ["spatula_turner", "spatula_narrow", "cup_tumbler"])
def test_real_shape_registered_onto_itself_is_the_identity(name):
    # Thin parts (a spatula's head) fold under a narrow, weak kernel (beta=0.3,
    # lambda=2 left 4-5 cm); the defaults must leave the shape where it is.
    import envs

    cloud = torch.as_tensor(envs.get_object(name).sample_volume(800, seed=0), dtype=torch.float32)
    res = register(cloud, cloud, config=CPDConfig(low_rank=150, dtype=torch.float32))
    assert torch.isfinite(res.displacements).all()
    assert res.displacements.norm(dim=-1).max() < 1e-3


def test_all_coincident_points_are_handled():
    point = torch.full((50, 3), 0.2, dtype=torch.float64)
    res = register(SRC, point, config=CFG)
    assert torch.isfinite(res.warped).all()
    # The source points nearest to the target point are pulled onto it.
    assert (res.warped - 0.2).norm(dim=-1).min() < 1e-3
    res = register(point, TGT, config=CFG)
    assert torch.isfinite(res.warped).all()
    lr = LowRankG.build(point, beta=0.5, k=10)
    assert lr.lam.numel() == 1  # a constant cloud has a rank-1 kernel


def test_outlier_weight_ignores_far_outliers():
    outliers = TGT.mean(0) + torch.tensor([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    noisy = torch.cat([TGT, outliers])
    clean = register(SRC, TGT, config=CFG).warped
    robust = register(SRC, noisy, config=CPDConfig(max_iter=60, tol=0.0, w=0.1)).warped
    plain = register(SRC, noisy, config=CFG).warped
    assert (robust - clean).norm(dim=-1).mean() < (plain - clean).norm(dim=-1).mean()


@pytest.mark.parametrize(
    "bad, match",
    [
        (torch.zeros(0, 3), r"has 0 points, but at least 2 are needed"),
        (torch.zeros(1, 3), r"has 1 points, but at least 2 are needed"),
        (torch.tensor([[0.0, 0.0, float("nan")], [1.0, 1.0, 1.0]]), r"1 point\(s\) with NaN or inf coordinates; remove them"),
        (torch.tensor([[0.0, 0.0, float("inf")], [1.0, 1.0, 1.0]]), r"1 point\(s\) with NaN or inf coordinates; remove them"),
        (torch.zeros(5, 2), r"must have shape `n x 3`.*got shape \(5, 2\)"),
        (torch.zeros(3, 10), r"got shape \(3, 10\)\. It looks transposed.*pass cloud\.T"),
        (torch.zeros(10), r"got shape \(10,\)\. Reshape it to `n x 3`"),
    ],
    ids=["empty", "one-point", "nan", "inf", "2d-points", "transposed", "flat"],
)
def test_bad_clouds_raise(bad, match):
    # each message names the cloud (source or target), what is wrong with it and the fix
    with pytest.raises(InputDataError, match=rf"^target .*{match}"):
        register(SRC, bad)
    with pytest.raises(InputDataError, match=rf"^source .*{match}"):
        register(bad, TGT)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_clouds_are_refused_with_the_fix(dtype):
    # torch's solvers (the M-step) take no half precision: named, not a NotImplementedError
    with pytest.raises(InputDataError, match=r"float32 or float64; pass the clouds as float32"):
        register(SRC.to(dtype), TGT.to(dtype))
    out = register(SRC.to(dtype), TGT.to(dtype), config=CPDConfig(dtype=torch.float32, max_iter=5))
    assert out.warped.dtype == torch.float32


def test_bad_masks_raise():
    batch, mask = pad_clouds([TGT, TGT[:50]])
    # the padding is NaN: a batch without its mask is refused, not registered onto
    # phantom points at the origin
    assert batch[1, 50:].isnan().all() and torch.equal(batch[1, :50], TGT[:50].to(batch))
    with pytest.raises(InputDataError, match="NaN or inf"):
        register(SRC, batch)
    with pytest.raises(InputDataError, match="shape"):
        register(SRC, batch, target_mask=mask[:, :10])
    with pytest.raises(InputDataError, match="boolean"):
        register(SRC, batch, target_mask=mask.float())
    mask[1, 1:] = False
    with pytest.raises(InputDataError, match="at least 2"):
        register(SRC, batch, target_mask=mask)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"w": 1.0},
        {"w": -0.1},
        {"beta": 0.0},
        {"beta": -1.0},
        {"lambda_": 0.0},
        {"lambda_": float("nan")},
        {"tol": -1.0},
        {"tol_abs": -1e-3},
        {"tol_abs": True},
        {"tol": float("inf")},
        {"tol_abs": float("inf")},
        {"max_iter": 0},
        {"sigma2_min": 0.0},
        {"low_rank": 0},
        {"dtype": torch.int32},
        {"dtype": torch.float16},
        {"dtype": torch.bfloat16},
        {"refine_beta": 0.0},
        {"refine_beta": 0.5, "refine_lambda": -1.0},
    ],
)
def test_bad_config_raises(kwargs):
    # each message names the field and the value it got
    field, value = list(kwargs.items())[-1]
    got = f"({re.escape(repr(value))}|{re.escape(str(value))})"
    with pytest.raises(ConfigError, match=rf"^CPDConfig\.{field} .*got {got}"):
        CPDConfig(**kwargs)
    with pytest.raises(ConfigError, match=r"^CPDConfig\.refine_lambda is set but refine_beta is not; set refine_beta too"):
        CPDConfig(refine_lambda=3.0)


def test_config_is_frozen_and_keyword_only():
    with pytest.raises(TypeError):
        CPDConfig(2.0)  # type: ignore[misc]
    with pytest.raises(AttributeError):
        CPDConfig().beta = 1.0  # type: ignore[misc]


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_target_permutation_does_not_change_result(seed):
    perm = torch.randperm(len(TGT), generator=torch.Generator().manual_seed(seed))
    cfg = CPDConfig(max_iter=20, tol=0.0)
    a = register(SRC, TGT, config=cfg)
    b = register(SRC, TGT[perm], config=cfg)
    assert torch.allclose(a.warped, b.warped, atol=1e-9)


@settings(max_examples=10, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    scale=st.floats(0.01, 100.0),
    shift=st.lists(st.floats(-10.0, 10.0), min_size=3, max_size=3),
)
def test_similarity_equivariance(seed, scale, shift):
    rot = random_rotation(seed)
    t = torch.tensor(shift, dtype=torch.float64)
    cfg = CPDConfig(max_iter=20, tol=0.0)
    ref = register(SRC, TGT, config=cfg)
    # Moving both clouds rigidly and scaling them moves the warped source the same way.
    both = register(scale * SRC @ rot.T + t, scale * TGT @ rot.T + t, config=cfg)
    expect = scale * ref.warped @ rot.T + t
    assert torch.allclose(both.warped, expect, atol=1e-7 * scale + 1e-7 * t.abs().max())
    # Scaling and shifting only the target moves the result with it.
    tgt_only = register(SRC, scale * TGT + t, config=cfg)
    assert torch.allclose(tgt_only.warped, scale * ref.warped + t, atol=1e-7 * scale + 1e-7 * t.abs().max())
    # The field at new points is equivariant too.
    pts = SRC[:7] + 0.01
    field = both.displacement_at(scale * pts @ rot.T + t)
    expect_pts = scale * (pts + ref.displacement_at(pts)) @ rot.T + t
    assert torch.allclose(scale * pts @ rot.T + t + field, expect_pts, atol=1e-7 * scale + 1e-7 * t.abs().max())


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.gpu
def test_cuda_matches_cpu():
    cfg = CPDConfig(max_iter=30, tol=0.0, low_rank=50, dtype=torch.float32)
    cpu = register(SRC, TGT, config=cfg)
    gpu = register(SRC.cuda(), TGT.cuda(), config=cfg)
    assert gpu.warped.is_cuda
    assert (gpu.warped.cpu() - cpu.warped).abs().max() < 1e-4
    assert math.isfinite(float(gpu.displacement_at(SRC.cuda()[:5]).abs().sum()))


def test_blocked_estep_matches_one_block(monkeypatch):
    import sst_torch.registration.cpd as cpd_module

    targets = [TGT, blob(120, seed=2)]
    batch, mask = pad_clouds(targets)
    whole = register(SRC, batch, config=CFG, target_mask=mask)
    monkeypatch.setattr(cpd_module, "_BLOCK_CPU", 7 * len(SRC) + 5)  # 7 rows of one target
    blocked = register(SRC, batch, config=CFG, target_mask=mask)
    assert torch.allclose(blocked.warped, whole.warped, atol=1e-9)


REFINE = CPDConfig(refine_beta=0.5, refine_lambda=37.0)


def test_refinement_fits_closer_and_keeps_the_field_consistent():
    # A second, narrower kernel from the first stage's warp and sigma2 fits closer.
    coarse = register(SRC, TGT, config=CPDConfig())
    fine = register(SRC, TGT, config=REFINE)
    assert fine.refine_coeffs is not None and coarse.refine_coeffs is None
    assert mean_nn(TGT, fine.warped) < 0.9 * mean_nn(TGT, coarse.warped)
    assert int(fine.n_iter) > int(coarse.n_iter)  # both stages are counted
    # the field is the sum of both stages' kernels: exact at the source points
    torch.testing.assert_close(fine.displacement_at(SRC), fine.displacements, atol=1e-9, rtol=0)
    # data are normalised inside, so the refinement is unit free too
    cm = register(SRC * 100, TGT * 100, config=REFINE)
    assert torch.allclose(cm.warped / 100, fine.warped, atol=1e-9)


def test_refinement_batch_with_masks_equals_single_registrations():
    targets = [TGT, blob(140, seed=3, stretch=(0.9, 1.2, 1.0))]
    batch, mask = pad_clouds(targets)
    cfg = CPDConfig(refine_beta=0.5, refine_lambda=37.0, low_rank=60)
    together = register(SRC, batch, target_mask=mask, config=cfg)
    for i, t in enumerate(targets):
        alone = register(SRC, t, config=cfg)
        torch.testing.assert_close(together.warped[i], alone.warped, atol=1e-6, rtol=0)
        assert int(together.n_iter[i]) == int(alone.n_iter)


@pytest.mark.parametrize("name", ["spatula_turner", "spatula_narrow", "cup_tumbler"])
def test_refined_registration_of_a_shape_onto_itself_is_the_identity(name):
    # The narrow second kernel starts at the first stage's small sigma2, so it leaves the
    # shape be; the same kernel from the start moves spatula_narrow onto itself by 1.2 cm.
    import envs

    cloud = torch.as_tensor(envs.get_object(name).sample_volume(800, seed=0), dtype=torch.float32)
    res = register(cloud, cloud, config=CPDConfig(low_rank=150, dtype=torch.float32, refine_beta=0.46, refine_lambda=37.0))
    assert torch.isfinite(res.displacements).all()
    assert res.displacements.norm(dim=-1).max() < 1e-3


def test_kernel_helpers_name_a_bad_width_rank_or_batch():
    import numpy as np

    from sst_torch.errors import ConfigError
    from sst_torch.registration import LowRankG, gaussian_kernel
    from sst_torch.shape_space import register_all

    cloud = torch.rand(30, 3, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    with pytest.raises(ConfigError, match=r"beta \(the kernel width\) must be a finite number > 0; got 0.0"):
        gaussian_kernel(cloud, cloud, 0.0)  # (a ZeroDivisionError)
    with pytest.raises(ConfigError, match="beta must be a finite number > 0; got inf"):
        LowRankG.build(cloud, beta=float("inf"), k=5)  # (a rank-1 all-ones kernel)
    # numpy integers are ranks, as in the settings dataclasses; bools are not
    assert LowRankG.build(cloud, beta=1.0, k=np.int64(5)).q.shape[1] <= 5
    with pytest.raises(ConfigError, match="k \\(the rank\\) must be an integer >= 1; got True"):
        LowRankG.build(cloud, beta=1.0, k=True)
    for bad in (0, True, 2.0):  # (a bare range() error, silently 1, and a TypeError)
        with pytest.raises(ConfigError, match=rf"batch_size \(targets per batched CPD call\) must be an integer >= 1; got {bad!r}"):
            register_all(cloud, [cloud], cpd=CPDConfig(), batch_size=bad)
