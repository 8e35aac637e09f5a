"""Tests of the ShapeEncoder interface (one mixin, run for PCA and the autoencoder)."""

from __future__ import annotations

import io
import re

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from sst_torch.encoders import (
    AutoencoderConfig,
    AutoencoderEncoder,
    PCAEncoder,
    ShapeEncoder,
    encoder_from_state,
)
from sst_torch.errors import ConfigError, InputDataError, NotFittedError


def low_dim_warps(n: int, *, m: int = 40, k: int = 3, seed: int = 0) -> torch.Tensor:
    """`n x 3m` warps that lie on a k-dimensional linear subspace plus small noise."""
    gen = torch.Generator().manual_seed(seed)
    basis = torch.randn(k, 3 * m, generator=gen, dtype=torch.float64)
    coef = torch.randn(n, k, generator=gen, dtype=torch.float64)
    return 0.01 * (coef @ basis + 0.01 * torch.randn(n, 3 * m, generator=gen, dtype=torch.float64))


class ShapeEncoderTestMixin:
    """Interface tests every ShapeEncoder must pass; subclasses set ``make``."""

    rel_tol: float = 0.05  # relative reconstruction error allowed on k-dim data

    def make(self, n_components: int) -> ShapeEncoder:
        raise NotImplementedError

    def test_shapes_and_reconstruction(self):
        warps = low_dim_warps(30)
        enc = self.make(3).fit(warps)
        assert enc.is_fitted and enc.dim == warps.shape[1] and enc.n_components == 3
        latent = enc.encode(warps)
        assert latent.shape == (30, 3)
        recon = enc.decode(latent)
        assert recon.shape == warps.shape
        rel = (recon - warps).norm() / (warps - warps.mean(0)).norm()
        assert rel < self.rel_tol

    def test_batch_shapes(self):
        warps = low_dim_warps(20)
        enc = self.make(2).fit(warps)
        batched = warps[:6].reshape(2, 3, -1)
        assert enc.encode(batched).shape == (2, 3, 2)
        assert enc.decode(torch.zeros(4, 5, 2, dtype=torch.float64)).shape == (4, 5, warps.shape[1])
        assert enc.encode(warps[0]).shape == (2,)

    def test_decode_is_differentiable(self):
        enc = self.make(2).fit(low_dim_warps(20))
        theta = torch.zeros(3, 2, dtype=torch.float64, requires_grad=True)
        enc.decode(theta).pow(2).sum().backward()
        assert theta.grad is not None and torch.isfinite(theta.grad).all()
        assert theta.grad.abs().sum() > 0

    def test_state_dict_round_trip_through_torch_load_weights_only(self):
        warps = low_dim_warps(25)
        enc = self.make(3).fit(warps)
        buf = io.BytesIO()
        torch.save(enc.state_dict(), buf)
        buf.seek(0)
        state = torch.load(buf, weights_only=True)
        fresh = type(enc)(3).load_state_dict(state)
        rebuilt = encoder_from_state(state)
        for other in (fresh, rebuilt):
            assert type(other) is type(enc)
            assert torch.equal(other.encode(warps), enc.encode(warps))
            theta = enc.encode(warps[:4])
            assert torch.equal(other.decode(theta), enc.decode(theta))

    def test_same_data_same_result(self):
        warps = low_dim_warps(25)
        a, b = self.make(3).fit(warps), self.make(3).fit(warps)
        assert torch.equal(a.encode(warps), b.encode(warps))

    def test_not_fitted_raises(self):
        enc = self.make(2)
        with pytest.raises(NotFittedError, match="fit"):
            enc.encode(low_dim_warps(3))
        with pytest.raises(NotFittedError, match=r"is not fitted; call fit\(warps\) or load_state_dict\(state\) first"):
            enc.decode(torch.zeros(1, 2))
        with pytest.raises(NotFittedError, match=r"is not fitted; call fit\(warps\) or load_state_dict\(state\) first"):
            enc.state_dict()

    def test_too_many_components_raises(self):
        with pytest.raises(InputDataError, match="n_components=8"):
            self.make(8).fit(low_dim_warps(5))

    def test_wrong_size_at_encode_raises(self):
        enc = self.make(2).fit(low_dim_warps(10, m=40))
        with pytest.raises(InputDataError, match="120"):
            enc.encode(low_dim_warps(3, m=41))
        with pytest.raises(InputDataError, match="Flatten"):
            enc.encode(torch.zeros(40, 3, dtype=torch.float64))
        with pytest.raises(InputDataError, match="latent"):
            enc.decode(torch.zeros(3, 5, dtype=torch.float64))

    def test_bad_training_data_raises(self):
        warps = low_dim_warps(10)
        warps[2, 5] = float("nan")
        with pytest.raises(InputDataError, match="NaN"):
            self.make(2).fit(warps)
        with pytest.raises(InputDataError, match="n x 3M"):
            self.make(2).fit(torch.zeros(2, 3, 4))
        with pytest.raises(InputDataError, match=r"non-empty; got \(0, 12\)"):
            self.make(2).fit(torch.zeros(0, 12))

    def test_bad_n_components_raises(self):
        for bad in (0, -1, 2.5):
            with pytest.raises(ConfigError, match="n_components"):
                self.make(bad)  # type: ignore[arg-type]

    def test_load_into_wrong_type_raises(self):
        enc = self.make(2).fit(low_dim_warps(10))
        other = AutoencoderEncoder(2) if isinstance(enc, PCAEncoder) else PCAEncoder(2)
        with pytest.raises(InputDataError, match="state dict"):
            other.load_state_dict(enc.state_dict())

    def test_a_damaged_state_is_refused_and_leaves_the_encoder_as_it_was(self):
        warps = low_dim_warps(10)
        enc = self.make(2).fit(warps)
        state = enc.state_dict()
        variant_key = next(k for k in state if k not in ("type", "n_components", "mean", "scale"))
        fresh = self.make(2)
        # a missing key left a half-loaded encoder that failed in encode with an AttributeError
        with pytest.raises(InputDataError, match=rf"misses the key '{variant_key}'"):
            fresh.load_state_dict({k: v for k, v in state.items() if k != variant_key})
        with pytest.raises(NotFittedError, match=r"is not fitted; call fit\(warps\) or load_state_dict\(state\) first"):
            fresh.encode(warps)
        # tensors of the wrong shapes gave latents of the wrong size, without a word
        wrong = {**state, "n_components": 3}
        with pytest.raises(InputDataError, match="does not fit together"):
            fresh.load_state_dict(wrong)
        assert torch.equal(fresh.load_state_dict(state).encode(warps), enc.encode(warps))


class TestPCAEncoder(ShapeEncoderTestMixin):
    rel_tol = 0.02

    def make(self, n_components: int) -> ShapeEncoder:
        return PCAEncoder(n_components)

    def test_full_rank_is_exact(self):
        warps = low_dim_warps(9, m=10)
        enc = PCAEncoder(8).fit(warps)  # 9 centred warps have rank 8
        assert torch.allclose(enc.decode(enc.encode(warps)), warps, atol=1e-12)

    def test_as_many_components_as_samples_raises(self):
        # The N-th component of N centred warps is noise (singular value ~1e-16);
        # its latents would span ~1e-14 and blow up any normalisation downstream.
        warps = low_dim_warps(6, m=10)
        with pytest.raises(InputDataError, match=r"n_components=6 .* 6 training samples.*n_components <= 5"):
            PCAEncoder(6).fit(warps)
        with pytest.raises(InputDataError, match="add training shapes"):
            PCAEncoder(1).fit(warps[:1])
        assert not PCAEncoder(6).is_fitted
        assert PCAEncoder(5).fit(warps).singular_values.min() > 1e-6

    @settings(max_examples=15, deadline=None)
    @given(seed=st.integers(0, 10_000), n=st.integers(4, 12))
    def test_error_does_not_increase_with_k(self, seed, n):
        gen = torch.Generator().manual_seed(seed)
        warps = torch.randn(n, 30, generator=gen, dtype=torch.float64)
        errors = []
        for k in range(1, n):
            enc = PCAEncoder(k).fit(warps)
            errors.append(float((enc.decode(enc.encode(warps)) - warps).pow(2).sum()))
        assert all(b <= a + 1e-9 for a, b in zip(errors, errors[1:]))
        assert errors[-1] < 1e-12 * errors[0]  # k = n - 1 is full rank: exact


class TestAutoencoderEncoder(ShapeEncoderTestMixin):
    rel_tol = 0.15

    def make(self, n_components: int) -> ShapeEncoder:
        return AutoencoderEncoder(n_components, config=AutoencoderConfig(epochs=400, hidden=32))

    def test_as_many_components_as_samples_is_allowed(self):
        # Unlike PCA, the autoencoder has no rank limit from centring.
        warps = low_dim_warps(4)
        enc = AutoencoderEncoder(4, config=AutoencoderConfig(epochs=5, hidden=8)).fit(warps)
        assert enc.encode(warps).shape == (4, 4)

    def test_seed_changes_initialisation(self):
        warps = low_dim_warps(20)
        a = AutoencoderEncoder(2, config=AutoencoderConfig(epochs=5, seed=0)).fit(warps)
        b = AutoencoderEncoder(2, config=AutoencoderConfig(epochs=5, seed=1)).fit(warps)
        assert not torch.equal(a.encode(warps), b.encode(warps))

    def test_final_loss_is_the_loss_of_the_kept_parameters(self):
        # (it was the last epoch's loss before that epoch's step)
        warps = low_dim_warps(20)
        enc = AutoencoderEncoder(2, config=AutoencoderConfig(epochs=3)).fit(warps)
        recon = enc.decode(enc.encode(warps))
        kept = float(((recon - warps) / enc.scale).pow(2).mean())
        assert enc.final_loss == pytest.approx(kept, rel=1e-9)

    def test_training_lowers_the_loss(self):
        warps = low_dim_warps(20)
        short = AutoencoderEncoder(2, config=AutoencoderConfig(epochs=1)).fit(warps)
        long = AutoencoderEncoder(2, config=AutoencoderConfig(epochs=300)).fit(warps)
        assert long.final_loss < 0.5 * short.final_loss

    @pytest.mark.parametrize(
        "kwargs",
        [{"hidden": 0}, {"epochs": -1}, {"lr": 0.0}, {"lr": float("inf")}, {"weight_decay": -1.0},
         {"weight_decay": float("nan")}],
    )
    def test_bad_config_raises(self, kwargs):
        # each message names the field and the value it got
        ((field, value),) = kwargs.items()
        got = f"({re.escape(repr(value))}|{re.escape(str(value))})"
        with pytest.raises(ConfigError, match=rf"^AutoencoderConfig\.{field} .*got {got}"):
            AutoencoderConfig(**kwargs)

    def test_diverged_training_raises_and_keeps_the_previous_fit(self):
        warps = low_dim_warps(20)
        enc = AutoencoderEncoder(2, config=AutoencoderConfig(epochs=20)).fit(warps)
        before = {k: v.clone() for k, v in enc.params.items()}
        for lr in (50.0, 1e200):  # a loss that grew, and one that overflowed
            enc.config = AutoencoderConfig(epochs=20, lr=lr)
            with pytest.raises(ConfigError, match=rf"training diverged: loss .* after 20 epochs at lr={re.escape(str(lr))}; lower"):
                enc.fit(warps)
            assert all(torch.equal(enc.params[k], v) for k, v in before.items())
        # refitted on other data, the failed fit keeps the old normalisation with the old weights
        latent = enc.encode(warps)
        with pytest.raises(ConfigError, match="training diverged"):
            enc.fit(warps * 100 + 5)
        torch.testing.assert_close(enc.encode(warps), latent, rtol=0, atol=0)
        # and a first fit that fails leaves the encoder unfitted, not half fitted
        fresh = AutoencoderEncoder(2, config=AutoencoderConfig(epochs=20, lr=50.0))
        with pytest.raises(ConfigError, match="training diverged"):
            fresh.fit(warps)
        assert not fresh.is_fitted
