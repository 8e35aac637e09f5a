"""Tests of point-cloud geometry: validation, D and canonical selection."""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sst_torch.errors import InputDataError
from sst_torch.geometry import (
    as_cloud,
    nn_distances,
    pairwise_summed_distance,
    rms_radius,
    select_canonical,
    summed_distance,
)


def _cloud(n: int, seed: int) -> torch.Tensor:
    return torch.randn(n, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)


def test_distance_to_itself_is_zero():
    a = _cloud(200, 0)
    assert summed_distance(a, a).item() == pytest.approx(0.0, abs=1e-9)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), n=st.integers(2, 60), m=st.integers(2, 60))
def test_distance_ignores_point_order(seed, n, m):
    a, b = _cloud(n, seed), _cloud(m, seed + 1)
    g = torch.Generator().manual_seed(seed)
    pa, pb = torch.randperm(n, generator=g), torch.randperm(m, generator=g)
    assert summed_distance(a[pa], b[pb]).item() == pytest.approx(summed_distance(a, b).item())


def test_distance_matches_brute_force_and_is_batched():
    a, b = _cloud(50, 1), _cloud(70, 2)
    brute = torch.cdist(a, b).min(dim=1).values.sum()
    assert summed_distance(a, b).item() == pytest.approx(brute.item(), rel=1e-10)
    batch = summed_distance(torch.stack([a, a + 1]), b)
    assert batch.shape == (2,)
    assert batch[0].item() == pytest.approx(brute.item(), rel=1e-10)
    # Chunked evaluation gives the same answer as one block.
    torch.testing.assert_close(nn_distances(a, b, chunk_size=7), nn_distances(a, b))


def test_distance_is_differentiable():
    a = _cloud(30, 3).requires_grad_(True)
    summed_distance(a, _cloud(40, 4)).backward()
    assert torch.isfinite(a.grad).all() and a.grad.abs().sum() > 0


def test_canonical_is_the_central_shape():
    base = _cloud(100, 5)
    clouds = [base + 2.0, base, base - 2.0, base + torch.tensor([0.0, 2.0, 0.0])]
    assert select_canonical(clouds) == 1
    dist = pairwise_summed_distance(clouds)
    assert dist.shape == (4, 4) and torch.all(dist.diagonal() < 1e-9)
    assert select_canonical(torch.stack(clouds)) == 1


def test_canonical_can_be_restricted_to_candidates():
    base = _cloud(100, 5)
    # base + 0.5 is central but may not be chosen; of the two allowed, base - 1 is
    # nearer to the others than base + 3.
    clouds = [base + 3.0, base + 0.5, base - 1.0, base]
    assert select_canonical(clouds) in (1, 3)
    assert select_canonical(clouds, candidates=[0, 2]) == 2
    with pytest.raises(InputDataError, match="candidates"):
        select_canonical(clouds, candidates=[7])
    with pytest.raises(InputDataError, match="candidates"):
        select_canonical(clouds, candidates=[])


def test_canonical_accepts_clouds_of_different_sizes():
    assert select_canonical([_cloud(30, 1), _cloud(50, 2) * 0.1, _cloud(40, 3)]) == 1


@pytest.mark.parametrize(
    "cloud, match",
    [
        (torch.zeros(0, 3), "0 points"),
        (torch.zeros(3, 50), "transposed"),
        (torch.zeros(12), "Reshape"),
        (torch.tensor([[0.0, float("nan"), 0.0], [1.0, 1.0, 1.0]]), "NaN"),
        (torch.tensor([[0.0, float("inf"), 0.0]]), "inf"),
        ("not a cloud", "tensor or array"),
    ],
)
def test_bad_clouds_get_clear_errors(cloud, match):
    with pytest.raises(InputDataError, match=match):
        as_cloud(cloud)
    with pytest.raises(ValueError, match=match):
        summed_distance(cloud, _cloud(10, 0))


def test_empty_list_of_clouds():
    with pytest.raises(InputDataError, match="at least one cloud"):
        select_canonical([])


def test_as_cloud_dtypes_match_its_docstring():
    import numpy as np

    assert as_cloud(np.zeros((2, 3))).dtype == torch.float64
    assert as_cloud(torch.zeros(2, 3, dtype=torch.float64)).dtype == torch.float64
    assert as_cloud(torch.zeros(2, 3, dtype=torch.int64)).dtype == torch.get_default_dtype()
    assert as_cloud(np.zeros((2, 3), dtype=np.int32)).dtype == torch.get_default_dtype()
    assert as_cloud([[0.0, 1.0, 2.0]]).dtype == torch.get_default_dtype()


def test_rms_radius_of_known_clouds():
    # six points at distance 2 from a centroid at (1, -1, 3): RMS radius 2, shift-free
    axes = torch.cat([torch.eye(3), -torch.eye(3)]).double() * 2.0
    shifted = axes + torch.tensor([1.0, -1.0, 3.0], dtype=torch.float64)
    assert float(rms_radius(shifted)) == pytest.approx(2.0)
    assert torch.allclose(rms_radius(torch.stack([axes, 3.0 * axes])), torch.tensor([2.0, 6.0], dtype=torch.float64))
    assert float(rms_radius(torch.ones(4, 3))) == 0.0
    with pytest.raises(InputDataError, match=r"`n x 3`.*got shape \(4, 2\)"):
        rms_radius(torch.ones(4, 2))


def test_distance_is_accurate_far_from_the_origin_and_in_half_precision():
    gen = torch.Generator().manual_seed(0)
    a = torch.rand(1500, 3, generator=gen, dtype=torch.float64) * 0.1
    b = torch.rand(1500, 3, generator=gen, dtype=torch.float64) * 0.1
    ref = summed_distance(a, b)
    for offset in (1.0, 5.0, 20.0):  # float32 clouds left in a world frame
        shift = torch.tensor([offset, 0.0, 0.0], dtype=torch.float64)
        far_a, far_b = (a + shift).float(), (b + shift).float()
        assert summed_distance(far_a, far_a) < 1e-6
        torch.testing.assert_close(summed_distance(far_a, far_b).double(), ref, rtol=1e-4, atol=0.0)
    for dtype in (torch.float16, torch.bfloat16):  # (the sum of 1500 was twice the truth in float16)
        d = summed_distance(a.to(dtype), b.to(dtype))
        assert d.dtype == dtype and abs(float(d) - float(ref)) < 0.01 * float(ref)


def test_distance_arguments_that_do_not_fit_get_clear_errors():
    with pytest.raises(InputDataError, match=r"batch shapes of a \(2, 5, 3\) and b \(3, 6, 3\) do not broadcast"):
        summed_distance(torch.rand(2, 5, 3), torch.rand(3, 6, 3))
    with pytest.raises(InputDataError, match="chunk_size must be an integer >= 1; got 0"):
        nn_distances(torch.rand(5, 3), torch.rand(6, 3), chunk_size=0)


@pytest.mark.parametrize("candidates", [[1.7], 1, [], [True], [0, 9], ["0"]])
def test_bad_canonical_candidates_are_refused(candidates):
    clouds = [_cloud(20, s) for s in range(3)]
    with pytest.raises(InputDataError, match="candidates must be a non-empty list of integer indices into the 3 clouds"):
        select_canonical(clouds, candidates=candidates)
