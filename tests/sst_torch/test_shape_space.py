"""Tests of the shape space: fit, full and partial encode, decode, field, persistence."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sst_torch.acquisition import Dataset
from sst_torch.cost_model import CostModel
from sst_torch.encoders import AutoencoderConfig, PCAEncoder
from sst_torch.errors import ConfigError, InputDataError
from sst_torch.geometry import nn_distances
from sst_torch.registration import CPDConfig
from sst_torch.shape_space import LatentFitConfig, ShapeSpace, ShapeSpaceConfig


def ellipsoid(params: tuple[float, float, float, float], n: int, seed: int) -> torch.Tensor:
    """`n x 3` points filling a bent ellipsoid with semi-axes ``params[:3]`` (metres)."""
    a, b, c, bend = params
    gen = torch.Generator().manual_seed(seed)
    pts = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    pts = pts / pts.norm(dim=1, keepdim=True) * torch.rand(n, 1, generator=gen, dtype=torch.float64) ** (1 / 3)
    pts = pts * torch.tensor([a, b, c], dtype=torch.float64)
    pts[:, 2] += bend * pts[:, 0] ** 2
    return pts


def family(count: int, seed: int) -> list[tuple[float, float, float, float]]:
    gen = torch.Generator().manual_seed(seed)
    u = torch.rand(count, 3, generator=gen, dtype=torch.float64)
    return [(0.08 + 0.08 * p[0].item(), 0.03 + 0.04 * p[1].item(), 0.02, 6.0 * p[2].item()) for p in u]


PARAMS = family(12, seed=0)
CLOUDS = [ellipsoid(p, 200, seed=i) for i, p in enumerate(PARAMS)]


@pytest.fixture(scope="module")
def space() -> ShapeSpace:
    return ShapeSpace.fit(CLOUDS, config=ShapeSpaceConfig(n_components=3))


def test_fit_exposes_canonical_latents_and_bounds(space):
    assert 0 <= space.canonical_index < len(CLOUDS)
    assert torch.equal(space.canonical, CLOUDS[space.canonical_index])
    assert space.n_points == 200 and space.n_components == 3
    assert space.training_latents.shape == (12, 3)
    assert space.training_latents.dtype == torch.float64
    assert space.training_warps.shape == (12, 200, 3)
    # the raw range of the training latents, no margin (the GP's bounds add one)
    lo, hi = space.latent_bounds
    assert torch.equal(lo, space.training_latents.min(0).values)
    assert torch.equal(hi, space.training_latents.max(0).values)
    assert (lo < hi).all()  # (twelve distinct clouds spread along every component)


def test_full_encode_is_cpd_then_encoder(space):
    i = 4
    theta = space.encode(CLOUDS[i])
    assert theta.shape == (3,)
    assert torch.allclose(theta, space.training_latents[i], atol=1e-6)
    batch = space.encode(torch.stack(CLOUDS[:3]))
    assert torch.allclose(batch, space.training_latents[:3], atol=1e-6)
    # register gives the same warp, and its field moves the canonical points by it
    result = space.register(CLOUDS[i])
    torch.testing.assert_close(result.displacements, space.warp(CLOUDS[i]))
    torch.testing.assert_close(result.displacement_at(space.canonical), result.displacements, atol=1e-5, rtol=0)


def test_decode_gives_clouds_close_to_the_training_shapes(space):
    recon = space.decode(space.training_latents)
    assert recon.shape == (12, 200, 3)
    errors = torch.stack([nn_distances(c, r).mean() for c, r in zip(CLOUDS, recon)])
    canonical_only = torch.stack([nn_distances(c, space.canonical).mean() for c in CLOUDS])
    # 200 random volume points are ~1 cm apart, so even a perfect model scores ~9 mm.
    assert errors.mean() < 0.8 * canonical_only[canonical_only > 0].mean()
    novel = torch.stack([ellipsoid(p, 200, seed=99 + i) for i, p in enumerate(family(4, seed=5))])
    baseline = nn_distances(novel, space.canonical.expand(4, -1, -1)).mean()
    assert space.reconstruction_error(novel).mean() < 0.85 * baseline


@settings(max_examples=3, deadline=None)
@given(index=st.integers(0, 11), axis=st.integers(0, 2), sign=st.sampled_from([-1.0, 1.0]))
def test_partial_fit_recovers_a_training_theta_from_one_half(space, index, axis, sign):
    theta_true = space.training_latents[index]
    shape = space.decode(theta_true).detach()
    side = sign * (shape[:, axis] - shape[:, axis].median()) > 0
    half = shape[side]
    assert 0.4 * len(shape) <= len(half) <= 0.6 * len(shape)
    theta = space.encode(half, partial=True, fit=LatentFitConfig(n_restarts=5, n_steps=150, seed=index))
    spread = space.training_latents.std(0)
    assert ((theta - theta_true) / spread).norm() < 0.15


def test_partial_fit_prior_keeps_theta_in_the_training_distribution(space, monkeypatch):
    # A few points far outside every training shape: without the prior the shape
    # would grow to reach them. (They lie farther out than encode's frame check allows,
    # which is lifted here: this is the prior's test.)
    monkeypatch.setattr(space, "max_scale_ratio", float("inf"))
    far = torch.tensor([[0.6, 0.0, 0.0], [0.6, 0.05, 0.0], [0.6, 0.0, 0.05]], dtype=torch.float64)
    cfg = LatentFitConfig(n_steps=150, prior_weight=10.0)
    theta = space.encode(far, partial=True, fit=cfg)
    free = space.encode(far, partial=True, fit=LatentFitConfig(n_steps=150, prior_weight=0.0))
    lat = space.training_latents
    white = torch.linalg.solve_triangular(space._prior_chol, (torch.stack([theta, free]) - lat.mean(0)).T, upper=False).T
    radius = space._prior_radius
    assert white[0].norm() < 1.2 * radius
    assert white[1].norm() > white[0].norm()


def test_partial_fit_is_seeded_and_batched(space):
    half = CLOUDS[2][CLOUDS[2][:, 0] > 0]
    cfg = LatentFitConfig(n_steps=30, seed=3)
    a = space.encode(half, partial=True, fit=cfg)
    b = space.encode(half, partial=True, fit=cfg)
    assert torch.equal(a, b)
    both = space.encode(torch.stack([half[:80], half[:80]]), partial=True, fit=cfg)
    assert both.shape == (2, 3) and torch.allclose(both[0], both[1])


def test_partial_fit_masks_like_register(space):
    # NaN padding under a mask works with partial=True as with partial=False, and gives
    # the same latent as the unpadded cloud.
    half = CLOUDS[2][CLOUDS[2][:, 0] > 0][:80]
    cfg = LatentFitConfig(n_restarts=2, n_steps=20, seed=3)
    padded = torch.cat([half, torch.full((7, 3), float("nan"), dtype=half.dtype)])
    mask = torch.arange(len(padded)) < len(half)
    plain = space.encode(half, partial=True, fit=cfg)
    assert torch.allclose(space.encode(padded, partial=True, target_mask=mask, fit=cfg), plain)
    batch = space.encode(torch.stack([padded, padded]), partial=True, target_mask=torch.stack([mask, mask]), fit=cfg)
    assert torch.allclose(batch, plain.expand(2, -1))
    with pytest.raises(InputDataError, match="boolean"):
        space.encode(padded, partial=True, target_mask=mask.double(), fit=cfg)
    with pytest.raises(InputDataError, match=r"shape \(87,\)"):
        space.encode(padded, partial=True, target_mask=mask[:10], fit=cfg)
    empty = torch.stack([mask, torch.zeros_like(mask)])
    with pytest.raises(InputDataError, match="cloud 1 has 0 unmasked"):
        space.encode(torch.stack([padded, padded]), partial=True, target_mask=empty, fit=cfg)
    with pytest.raises(InputDataError, match="1 unmasked"):
        space.encode(half, partial=True, target_mask=torch.arange(len(half)) == 0, fit=cfg)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    cpd = CPDConfig(low_rank=None)
    warps = torch.stack([ellipsoid(p, 200, seed=0) for p in PARAMS[:6]]) - CLOUDS[0].unsqueeze(0)
    cpu = ShapeSpace.from_warps(CLOUDS[0], warps, encoder=PCAEncoder(3), cpd=cpd)
    gpu = ShapeSpace.from_warps(CLOUDS[0].cuda(), warps.cuda(), encoder=PCAEncoder(3), cpd=cpd)
    assert gpu.training_latents.is_cuda
    assert torch.allclose(gpu.training_latents.cpu(), cpu.training_latents, atol=1e-8)
    half = CLOUDS[3][CLOUDS[3][:, 0] > 0]
    mask = torch.ones(len(half), dtype=torch.bool)
    cfg = LatentFitConfig(n_restarts=2, n_steps=20)
    theta = gpu.encode(half.cuda(), partial=True, target_mask=mask.cuda(), fit=cfg)
    assert theta.is_cuda
    assert torch.allclose(theta.cpu(), cpu.encode(half, partial=True, target_mask=mask, fit=cfg), atol=1e-6)
    # A CPU space fits a CUDA cloud on the cloud's device, like register.
    assert cpu.encode(half.cuda(), partial=True, fit=cfg).is_cuda
    field = gpu.displacement_at(CLOUDS[0][:5].cuda(), theta)
    assert torch.allclose(field.cpu(), cpu.displacement_at(CLOUDS[0][:5], theta.cpu()), atol=1e-6)


def test_displacement_at_matches_decoded_warps(space):
    theta = space.training_latents[:2]
    field = space.displacement_at(space.canonical, theta)
    assert field.shape == (2, 200, 3)
    warps = space.decode(theta) - space.canonical
    assert (field - warps).norm(dim=-1).mean() < 0.05 * warps.norm(dim=-1).mean() + 1e-4
    # Points near the canonical cloud move like their neighbours.
    near = space.displacement_at(space.canonical[:5] + 1e-3, theta)
    assert (near - warps[:, :5]).norm(dim=-1).max() < 5e-3


def test_displacement_at_a_planar_canonical():
    # flat clouds (z = 0): the affine part is not unique (QR least squares raised); the
    # least-norm one still gives the decoded warps at the canonical points
    flat = [torch.cat([c[:, :2], torch.zeros(len(c), 1, dtype=c.dtype)], 1) for c in CLOUDS[:6]]
    space = ShapeSpace.fit(flat, config=ShapeSpaceConfig(n_components=2, cpd=CPDConfig(max_iter=30, low_rank=None)))
    theta = space.training_latents[:2]
    field = space.displacement_at(space.canonical, theta)
    warps = space.decode(theta) - space.canonical
    assert torch.isfinite(field).all()
    assert (field - warps).norm(dim=-1).mean() < 0.05 * warps.norm(dim=-1).mean() + 1e-4


def test_the_canonical_has_its_own_storage(tmp_path):
    # fitted on a stack of clouds, the canonical was a view of it: saving wrote, and
    # loading kept, every training cloud
    stack = torch.stack(CLOUDS[:6])
    space = ShapeSpace.fit(stack, config=ShapeSpaceConfig(n_components=2, cpd=CPDConfig(max_iter=30)))
    canonical = space.canonical
    assert canonical.untyped_storage().nbytes() == canonical.numel() * canonical.element_size()
    stack.add_(1.0)  # an edit of the caller's tensor leaves the space as it was
    torch.testing.assert_close(space.canonical, CLOUDS[space.canonical_index])
    space.save(tmp_path / "space.pt")
    loaded = ShapeSpace.load(tmp_path / "space.pt").canonical
    assert loaded.untyped_storage().nbytes() == loaded.numel() * loaded.element_size()


@pytest.mark.parametrize("kind", ["pca", "autoencoder"])
def test_save_load_round_trip(tmp_path, kind):
    cfg = ShapeSpaceConfig(
        n_components=2,
        encoder=kind,
        cpd=CPDConfig(max_iter=30, low_rank=60, dtype=torch.float32),
        autoencoder=AutoencoderConfig(epochs=50, hidden=16),
    )
    space = ShapeSpace.fit(CLOUDS[:6], config=cfg, canonical=0)
    path = tmp_path / "space.pt"
    space.save(path)
    loaded = ShapeSpace.load(path)
    assert torch.equal(loaded.training_latents, space.training_latents)
    assert loaded.cpd == space.cpd
    assert torch.equal(loaded.encode(CLOUDS[3]), space.encode(CLOUDS[3]))
    theta = space.training_latents[:2]
    assert torch.equal(loaded.decode(theta), space.decode(theta))
    assert torch.allclose(loaded.displacement_at(CLOUDS[0][:4], theta), space.displacement_at(CLOUDS[0][:4], theta))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["space.pt"]  # no temp file left
    if kind == "autoencoder":  # (its training loss, which a load lost)
        assert loaded.encoder.final_loss == space.encoder.final_loss is not None


def test_load_reads_a_file_saved_before_the_format_tag(tmp_path, space):
    path = tmp_path / "old_space.pt"
    torch.save(space.state_dict(), path)  # what save wrote before it tagged the format
    loaded = ShapeSpace.load(path)
    assert torch.equal(loaded.training_latents, space.training_latents)
    space.save(tmp_path / "new_space.pt")
    assert torch.load(tmp_path / "new_space.pt", weights_only=True)["format"] == "sst_torch.ShapeSpace/1"


def test_load_refuses_an_inconsistent_shape_space(tmp_path, space):
    # a hand-edited or mixed-up file loaded fine and failed later with an unrelated message
    for key, value in (("canonical", space.canonical[:-3]), ("training_latents", space.training_latents[:, :1])):
        torch.save({**space.state_dict(), key: value, "format": "sst_torch.ShapeSpace/1"}, tmp_path / f"{key}.pt")
        with pytest.raises(InputDataError, match=r"the saved shape space is inconsistent: canonical .*save it again"):
            ShapeSpace.load(tmp_path / f"{key}.pt")


def test_load_names_a_damaged_part(tmp_path, space):
    # a part's own keys or values (they raised a bare KeyError or TypeError)
    state = space.state_dict()
    assert "low_rank" in state and "n_components" in state["encoder"]
    damaged = {
        "cpd": {**state, "cpd": {**state["cpd"], "sigma": 1.0}},
        "encoder": {**state, "encoder": {k: v for k, v in state["encoder"].items() if k != "n_components"}},
        "low_rank": {**state, "low_rank": {k: v for k, v in state["low_rank"].items() if k != "q"}},
    }
    for part, value in damaged.items():
        torch.save({**value, "format": "sst_torch.ShapeSpace/1"}, tmp_path / f"{part}.pt")
        with pytest.raises(InputDataError, match=r"the saved shape space is damaged .* save it again"):
            ShapeSpace.load(tmp_path / f"{part}.pt")


def test_load_refuses_a_tagged_file_that_misses_keys(tmp_path, space):
    state = {k: v for k, v in space.state_dict().items() if k != "cpd"}
    torch.save({**state, "format": "sst_torch.ShapeSpace/1"}, tmp_path / "part.pt")
    with pytest.raises(InputDataError, match=r"misses the keys \['cpd'\]"):  # (a bare KeyError: 'cpd')
        ShapeSpace.load(tmp_path / "part.pt")


def test_load_refuses_a_file_that_is_not_a_shape_space(tmp_path):
    theta = torch.rand(8, 2, dtype=torch.float64)
    psi = torch.rand(8, 6, dtype=torch.float64)
    psi_bounds = torch.stack([torch.zeros(6), torch.ones(6)]).to(torch.float64)
    CostModel(psi_bounds=psi_bounds).fit(theta, psi, psi.sum(-1)).save(tmp_path / "cost.pt")
    Dataset().save(tmp_path / "data.pt")
    torch.save({"weights": torch.zeros(3)}, tmp_path / "other.pt")
    torch.save([1, 2], tmp_path / "list.pt")
    for name, found in [
        ("cost.pt", "format 'sst_torch.CostModel/1'"),
        ("data.pt", "format 'sst_torch.Dataset/1'"),
        ("other.pt", "the keys ['weights']"),
        ("list.pt", "a list"),
    ]:
        with pytest.raises(InputDataError, match="is not a saved shape space") as caught:
            ShapeSpace.load(tmp_path / name)
        assert name in str(caught.value) and found in str(caught.value)


def test_canonical_can_be_given_and_encoder_swapped():
    encoder = PCAEncoder(2)
    space = ShapeSpace.fit(CLOUDS[:5], canonical=2, encoder=encoder)
    assert ShapeSpaceConfig().n_components != 2  # (so that the components show which encoder was used)
    assert space.canonical_index == 2 and space.encoder is encoder and space.n_components == 2
    given_cloud = ShapeSpace.fit(CLOUDS[:5], canonical=CLOUDS[7], encoder=PCAEncoder(2))
    assert given_cloud.canonical_index == -1 and torch.equal(given_cloud.canonical, CLOUDS[7])


def test_canonical_index_may_be_a_numpy_integer():
    cfg = ShapeSpaceConfig(n_components=2, cpd=CPDConfig(max_iter=20, low_rank=60, dtype=torch.float32))
    space = ShapeSpace.fit(CLOUDS[:4], config=cfg, canonical=np.int64(-3))
    assert space.canonical_index == 1 and type(space.canonical_index) is int
    assert torch.equal(space.canonical, CLOUDS[1])
    with pytest.raises(InputDataError, match=r"canonical=4 is not an index of the 4 clouds.*\[-4, 3\]"):
        ShapeSpace.fit(CLOUDS[:4], config=cfg, canonical=np.int32(4))
    with pytest.raises(InputDataError, match="bool"):
        ShapeSpace.fit(CLOUDS[:4], config=cfg, canonical=True)


def test_pca_with_as_many_components_as_shapes_raises():
    warps = torch.stack([ellipsoid(p, 200, seed=0) for p in PARAMS[:4]]) - CLOUDS[0].unsqueeze(0)
    with pytest.raises(InputDataError, match="n_components=4 .* 4 training samples.*n_components <= 3"):
        ShapeSpace.from_warps(CLOUDS[0], warps, encoder=PCAEncoder(4), cpd=CPDConfig(low_rank=None))
    space = ShapeSpace.from_warps(CLOUDS[0], warps, encoder=PCAEncoder(3), cpd=CPDConfig(low_rank=None))
    # the fitted encoder is the space's: a second fit with it is refused, the first space kept
    before = space.encode(CLOUDS[1])
    with pytest.raises(InputDataError, match="encoder PCAEncoder is already fitted"):
        ShapeSpace.from_warps(CLOUDS[0], warps[:4], encoder=space.encoder, cpd=CPDConfig(low_rank=None))
    torch.testing.assert_close(space.encode(CLOUDS[1]), before, rtol=0, atol=0)
    assert space.training_latents.shape == (4, 3)


def test_too_many_components_is_refused_before_any_registration(monkeypatch):
    import sst_torch.shape_space as shape_space

    def never(*args, **kwargs):
        raise AssertionError("ran before the component count was checked")

    monkeypatch.setattr(shape_space, "register_all", never)
    monkeypatch.setattr(shape_space, "select_canonical", never)
    with pytest.raises(InputDataError, match="n_components=4 is too large for PCA on 4 training samples"):
        ShapeSpace.fit(CLOUDS[:4], config=ShapeSpaceConfig(n_components=4))


def test_displacement_at_is_the_same_to_the_bit_on_every_call(space):
    # (torch's default CPU least-squares driver, gelsy, varied in the last bit between
    # calls on the same inputs, which changed WARP's controls and the runner's cache keys)
    points = CLOUDS[3][:40]
    theta = space.training_latents[:2]
    first = space.displacement_at(points, theta)
    assert all(torch.equal(first, space.displacement_at(points.clone(), theta.clone())) for _ in range(60))


def test_encode_refuses_clouds_in_millimetres_or_in_another_frame(space):
    cloud = CLOUDS[5]
    for bad, partial in [(cloud * 1000.0, False), (cloud * 1000.0, True), (cloud + torch.tensor([0.0, 3.0, 0.0]), False)]:
        with pytest.raises(InputDataError, match="clouds must be in metres, in the object frame"):
            space.encode(bad, partial=partial, fit=LatentFitConfig(n_restarts=1, n_steps=2))
    # one bad cloud of a batch is named; a masked-out (NaN) padding does not count
    batch = torch.stack([cloud, cloud * 100.0])
    with pytest.raises(InputDataError, match="cloud 1 of the batch lies"):
        space.encode(batch)
    padded = torch.cat([cloud, torch.full((20, 3), float("nan"), dtype=cloud.dtype)])
    mask = torch.arange(len(padded)) < len(cloud)
    # equal up to rounding, which the iterative registration and latent fit amplify: on
    # the machine of 2026-12-23 the padded batch's other summation order moved the latent by
    # 4e-5 (relative 6e-6); a padding that counted would give NaN or move it far more
    torch.testing.assert_close(space.encode(padded, target_mask=mask), space.encode(cloud), rtol=1e-4, atol=1e-4)


def test_bad_input_raises(space):
    # (too many components: test_too_many_components_is_refused_before_any_registration)
    with pytest.raises(InputDataError, match="index"):
        ShapeSpace.fit(CLOUDS[:4], canonical=9)
    with pytest.raises(InputDataError, match="at least one cloud is needed; got an empty list"):
        ShapeSpace.fit([])
    with pytest.raises(InputDataError, match="NaN"):
        space.encode(torch.full((10, 3), float("nan")))
    with pytest.raises(InputDataError, match=r"`n x 3`.*got shape \(10, 2\)"):
        space.encode(torch.zeros(10, 2))
    with pytest.raises(InputDataError, match="latent"):
        space.decode(torch.zeros(4))
    with pytest.raises(InputDataError, match="has 1 points, but at least 2 are needed"):
        space.encode(torch.zeros(1, 3))  # one point cannot be registered


@pytest.mark.parametrize(
    ("cls", "kwargs"),
    [
        (ShapeSpaceConfig, {"n_components": 0}),
        (ShapeSpaceConfig, {"encoder": "vae"}),
        (ShapeSpaceConfig, {"batch_size": 0}),
        (LatentFitConfig, {"n_restarts": 0}),
        (LatentFitConfig, {"lr": -1.0}),
        (LatentFitConfig, {"prior_weight": -1.0}),
        (LatentFitConfig, {"lr": float("inf")}),
        (LatentFitConfig, {"prior_weight": float("inf")}),
        (ShapeSpaceConfig, {"cpd": {"beta": 1.0}}),
        (ShapeSpaceConfig, {"autoencoder": {"lr": 1e-3}}),
    ],
)
def test_bad_config_raises(cls, kwargs):
    # each message names the field and the value it got
    ((field, value),) = kwargs.items()
    got = f"({re.escape(repr(value))}|{re.escape(str(value))})"
    with pytest.raises(ConfigError, match=rf"^{cls.__name__}\.{field} .*got {got}"):
        cls(**kwargs)


def test_fit_refuses_a_training_cloud_in_other_units_before_any_registration(monkeypatch):
    import sst_torch.shape_space as shape_space

    def never(*args, **kwargs):
        raise AssertionError("registered a cloud before the units were checked")

    monkeypatch.setattr(shape_space, "register_all", never)
    # one cloud of six in millimetres: PCA would have spent its first component on it
    for bad, name in [(CLOUDS[5] * 1000.0, "millimetres"), (CLOUDS[5] + torch.tensor([0.0, 3.0, 0.0]), "frame")]:
        with pytest.raises(InputDataError, match=r"clouds\[5\] lies .* the training clouds must share their units"):
            ShapeSpace.fit([*CLOUDS[:5], bad], canonical=0, config=ShapeSpaceConfig(n_components=2))


def test_fit_names_a_config_or_encoder_of_the_wrong_type():
    with pytest.raises(ConfigError, match=r"config must be a ShapeSpaceConfig; got dict .*ShapeSpaceConfig\(\*\*d\)"):
        ShapeSpace.fit(CLOUDS[:4], config={"n_components": 2})
    with pytest.raises(ConfigError, match=r"encoder must be a ShapeEncoder; got str 'autoencoder'.*"
                                          r"config=ShapeSpaceConfig\(encoder='autoencoder'\)"):
        ShapeSpace.fit(CLOUDS[:4], encoder="autoencoder")


def test_a_cloud_that_requires_grad_is_encoded_as_its_values(space):
    cloud = CLOUDS[4].clone().requires_grad_()
    fit = LatentFitConfig(n_restarts=1, n_steps=3)
    torch.testing.assert_close(space.encode(cloud), space.encode(CLOUDS[4]), rtol=0, atol=0)
    torch.testing.assert_close(space.encode(cloud, partial=True, fit=fit),
                               space.encode(CLOUDS[4], partial=True, fit=fit), rtol=0, atol=0)
    assert cloud.grad is None  # (the latent fit's gradients are the latents', not the caller's cloud's)


def test_a_path_given_as_a_cloud_is_named(space):
    for call in (lambda: space.encode("cup.npy"), lambda: space.encode("cup.npy", target_mask=torch.ones(3).bool())):
        with pytest.raises(InputDataError, match=r"must be a tensor or array .*got str 'cup.npy' \(load the file"):
            call()
