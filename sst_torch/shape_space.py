"""The learned shape space: canonical cloud, CPD warps and a shape encoder.

Use :meth:`ShapeSpace.fit` once per object category (offline), then
:meth:`ShapeSpace.encode` to get the latent ``theta`` of a new object from a full or
a partial cloud, :meth:`ShapeSpace.decode` to turn a latent back into a cloud, and
:meth:`ShapeSpace.displacement_at` to warp other points (demonstrations, meshes).
"""

from __future__ import annotations

import math
import numbers
import operator
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import torch
from torch import Tensor

from sst_torch.atomic import atomic_torch_save, load_torch_file
from sst_torch.config_values import as_count, check_type, normalise_numbers
from sst_torch.encoders import (
    AutoencoderConfig,
    AutoencoderEncoder,
    PCAEncoder,
    ShapeEncoder,
    encoder_from_state,
)
from sst_torch.errors import ConfigError, InputDataError
from sst_torch.geometry import _as_cloud_list, as_cloud, masked_cloud, nn_distances, rms_radius, select_canonical
from sst_torch.registration import CPDConfig, CPDResult, LowRankG, gaussian_kernel, pad_clouds, register

__all__ = ["LatentFitConfig", "ShapeSpace", "ShapeSpaceConfig", "register_all"]

#: Format tag of the files that :meth:`ShapeSpace.save` writes. Files written before the
#: tag existed have none and are recognised by :data:`_KEYS`.
_FORMAT = "sst_torch.ShapeSpace/1"
_KEYS = frozenset({"canonical", "canonical_index", "encoder", "cpd", "training_latents"})


@dataclass(frozen=True, kw_only=True)
class ShapeSpaceConfig:
    """How a :class:`ShapeSpace` is fitted.

    Attributes:
        n_components: Latent dimension ``k``.
        encoder: ``"pca"`` or ``"autoencoder"``; ignored when an encoder instance is
            passed to :meth:`ShapeSpace.fit`.
        cpd: CPD settings for the warps (default: float32, rank-150 kernel).
        autoencoder: Training settings used when ``encoder == "autoencoder"``.
        batch_size: Number of targets registered in one batched CPD call.
    """

    n_components: int = 5
    encoder: Literal["pca", "autoencoder"] = "pca"
    cpd: CPDConfig = field(default_factory=lambda: CPDConfig(low_rank=150, dtype=torch.float32))
    autoencoder: AutoencoderConfig = field(default_factory=AutoencoderConfig)
    batch_size: int = 16

    def __post_init__(self) -> None:
        normalise_numbers(self)
        if not (isinstance(self.n_components, int) and self.n_components >= 1):
            raise ConfigError(
                f"ShapeSpaceConfig.n_components must be an integer >= 1; got {self.n_components!r}."
            )
        if self.encoder not in ("pca", "autoencoder"):
            raise ConfigError(
                f"ShapeSpaceConfig.encoder must be 'pca' or 'autoencoder'; got {self.encoder!r}."
            )
        if not (isinstance(self.batch_size, int) and self.batch_size >= 1):
            raise ConfigError(
                f"ShapeSpaceConfig.batch_size must be an integer >= 1; got {self.batch_size!r}."
            )
        for name, kind in (("cpd", CPDConfig), ("autoencoder", AutoencoderConfig)):
            value = getattr(self, name)
            if not isinstance(value, kind):
                raise ConfigError(
                    f"ShapeSpaceConfig.{name} must be a {kind.__name__}; got {value!r} "
                    f"(e.g. {name}={kind.__name__}(**{value!r}) for a dict of its settings)."
                )


@dataclass(frozen=True, kw_only=True)
class LatentFitConfig:
    r"""Settings of the latent fit to a partial cloud.

    The fit minimises ``mean_n min_m ||x_n - (s_C + decode(theta))_m|| / r_C`` (``r_C``
    is the canonical cloud's RMS radius) plus ``prior_weight * relu(d(theta) - radius)^2``,
    where ``d`` is the Mahalanobis distance of ``theta`` under the training latents and
    ``radius`` the largest such distance among the training shapes: the prior is flat
    inside the training distribution and keeps shapes from growing outside it.

    Attributes:
        n_restarts: Number of starts: the training mean, then draws from the training
            Gaussian.
        n_steps: Adam steps per start.
        lr: Adam learning rate, in whitened latent units.
        prior_weight: Weight of the prior term; 0 disables it.
        seed: Seed of the random starts.
    """

    n_restarts: int = 5
    n_steps: int = 150
    lr: float = 0.05
    prior_weight: float = 1.0
    seed: int = 0

    def __post_init__(self) -> None:
        normalise_numbers(self)
        for name in ("n_restarts", "n_steps"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ConfigError(f"LatentFitConfig.{name} must be an integer >= 1; got {value!r}.")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"LatentFitConfig.lr must be a finite number > 0 (e.g. 0.05); got {self.lr!r}.")
        if not (isinstance(self.prior_weight, (int, float)) and math.isfinite(self.prior_weight) and self.prior_weight >= 0):
            raise ConfigError(
                f"LatentFitConfig.prior_weight must be a finite number >= 0 (e.g. 1.0); got {self.prior_weight!r}."
            )


class ShapeSpace:
    r"""Canonical cloud ``s_C`` (`M x 3`), warps ``W_i`` and an encoder ``theta <-> W``.

    Build it with :meth:`fit` or :meth:`load`. All latents and decoded clouds are
    float64; warps (:meth:`warp`) come back in CPD's dtype (:attr:`CPDConfig.dtype`, or
    the promoted dtype of the canonical and the given cloud).
    """

    def __init__(
        self,
        *,
        canonical: Tensor,
        encoder: ShapeEncoder,
        cpd: CPDConfig,
        low_rank: LowRankG | None,
        training_latents: Tensor,
        canonical_index: int = -1,
    ) -> None:
        self.canonical = canonical
        self.encoder = encoder
        self.cpd = cpd
        self.low_rank = low_rank
        self.canonical_index = canonical_index
        #: The `N x M x 3` training warps (set by :meth:`fit`; ``None`` after :meth:`load`).
        self.training_warps: Tensor | None = None
        self._set_latents(training_latents)

    # ----------------------------------------------------------------- fitting
    @classmethod
    def fit(
        cls,
        clouds: Sequence[Tensor] | Tensor,
        *,
        config: ShapeSpaceConfig = ShapeSpaceConfig(),
        canonical: int | Tensor | None = None,
        encoder: ShapeEncoder | None = None,
    ) -> ShapeSpace:
        r"""Fit the shape space to a set of training clouds.

        Args:
            clouds: A list of `n_i x 3` clouds (sizes may differ) or a `N x n x 3`
                tensor, in metres.
            config: The fit settings.
            canonical: ``None`` selects the canonical cloud with
                :func:`~sst_torch.geometry.select_canonical` (quadratic in ``N``); an
                integer index (numpy integers included) picks one of ``clouds``; a
                `M x 3` tensor gives it directly.
            encoder: An unfitted encoder to use; ``None`` builds the one named in
                ``config.encoder`` with ``config.n_components``.

        Returns:
            The fitted shape space.

        Raises:
            InputDataError: If a training cloud's points lie, on average, more than
                :attr:`max_scale_ratio` (10) times the canonical cloud's RMS radius from
                its centre, or less than a tenth of it (a cloud in millimetres, or in
                another frame), as :meth:`encode` would refuse it.
        """
        check_type(config, ShapeSpaceConfig, "config", fix="pass ShapeSpaceConfig(**d) for a dict d")
        if encoder is not None:
            check_type(encoder, ShapeEncoder, "encoder",
                       fix="pass an unfitted encoder such as AutoencoderEncoder(k), or name one with "
                           "config=ShapeSpaceConfig(encoder='autoencoder')")
        cloud_list = _as_cloud_list(clouds)
        if encoder is None:
            if config.encoder == "pca":
                encoder = PCAEncoder(config.n_components)
            else:
                encoder = AutoencoderEncoder(config.n_components, config=config.autoencoder)
        if isinstance(canonical, bool):
            raise InputDataError(
                f"canonical={canonical!r} is a bool; pass an integer index of the "
                f"{len(cloud_list)} clouds, a `M x 3` tensor, or None."
            )
        elif isinstance(canonical, numbers.Integral):
            position = operator.index(canonical)
            if not -len(cloud_list) <= position < len(cloud_list):
                raise InputDataError(
                    f"canonical={position} is not an index of the {len(cloud_list)} clouds; use an "
                    f"index in [{-len(cloud_list)}, {len(cloud_list) - 1}] or None."
                )
            index = position % len(cloud_list)
            s_c = cloud_list[index]
        elif canonical is not None:
            index = -1
            s_c = as_cloud(canonical, name="canonical", min_points=2)
            if s_c.dim() != 2:
                raise InputDataError(f"canonical must be `M x 3`; got {tuple(s_c.shape)}.")
        # k is checked before the canonical selection and the registrations, which take
        # minutes on many clouds (encoder.fit checks it again, with the canonical's size)
        encoder._check_n_components(len(cloud_list), 3 * max(c.shape[0] for c in cloud_list))
        if canonical is None:
            index = select_canonical(cloud_list)
            s_c = cloud_list[index]
        # its own storage: a view into a `N x n x 3` stack of clouds (or its unbind) saved,
        # and kept alive, the whole stack, and aliased the caller's tensor
        s_c = s_c.clone()
        _check_training_frames(s_c, cloud_list, cls.max_scale_ratio)  # (before the registrations)
        low_rank = None
        if config.cpd.low_rank is not None:
            low_rank = LowRankG.build(
                s_c,
                beta=config.cpd.beta,
                k=config.cpd.low_rank,
                seed=config.cpd.seed,
                dtype=config.cpd.dtype or s_c.dtype,
            )
        warps = register_all(s_c, cloud_list, cpd=config.cpd, low_rank=low_rank, batch_size=config.batch_size)
        return cls.from_warps(
            s_c, warps, encoder=encoder, cpd=config.cpd, low_rank=low_rank, canonical_index=index
        )

    @classmethod
    def from_warps(
        cls,
        canonical: Tensor,
        warps: Tensor,
        *,
        encoder: ShapeEncoder,
        cpd: CPDConfig,
        low_rank: LowRankG | None = None,
        canonical_index: int = -1,
    ) -> ShapeSpace:
        r"""Fit only the encoder, on warps computed before (e.g. shared by several fits).

        Args:
            canonical: The `M x 3` canonical cloud.
            warps: A `N x M x 3` tensor of CPD displacements of ``canonical``.
            encoder: An unfitted encoder.
            cpd: The CPD settings the warps were computed with (used by :meth:`encode`).
            low_rank: The low-rank kernel of ``canonical``, if ``cpd.low_rank`` is set.
            canonical_index: Index of the canonical cloud in the training set, or -1.

        Returns:
            The fitted shape space.
        """
        canonical = as_cloud(canonical, name="canonical", min_points=2).clone()  # (its own storage, as in fit)
        warps = torch.as_tensor(warps)
        if warps.dim() != 3 or warps.shape[1:] != canonical.shape:
            raise InputDataError(
                f"warps must have shape `N x {canonical.shape[0]} x 3` to match the canonical "
                f"cloud; got {tuple(warps.shape)}."
            )
        if cpd.low_rank is not None and low_rank is None:
            low_rank = LowRankG.build(
                canonical, beta=cpd.beta, k=cpd.low_rank, seed=cpd.seed, dtype=cpd.dtype or canonical.dtype
            )
        if encoder.is_fitted:  # (refitting it would change the shape space it was fitted for)
            raise InputDataError(
                f"encoder {type(encoder).__name__} is already fitted, perhaps by another shape space, which "
                "refitting it would silently change; pass a new, unfitted encoder, e.g. PCAEncoder(k)."
            )
        flat = warps.flatten(-2).to(torch.float64)
        encoder.fit(flat)
        space = cls(
            canonical=canonical,
            encoder=encoder,
            cpd=cpd,
            low_rank=low_rank,
            training_latents=encoder.encode(flat).detach(),
            canonical_index=canonical_index,
        )
        space.training_warps = warps
        return space

    # --------------------------------------------------------------- properties
    @property
    def n_points(self) -> int:
        """``M``, the number of points of the canonical cloud."""
        return int(self.canonical.shape[0])

    @property
    def n_components(self) -> int:
        """``k``, the latent dimension."""
        return self.encoder.n_components

    @property
    def training_latents(self) -> Tensor:
        """The `N x k` float64 latents of the training clouds (e.g. for GP bounds)."""
        return self._latents

    @property
    def latent_bounds(self) -> Tensor:
        """A `2 x k` tensor: the per-dimension min and max of the training latents.

        This is the raw range of :attr:`training_latents`, with no margin. It is not the
        GP's ``theta`` bounds: for those use
        :func:`sst_torch.cost_model.latent_bounds` ``(space.training_latents)``, which
        widens each dim by 10% of its range (by 1 where the range is zero).
        """
        return torch.stack([self._latents.min(0).values, self._latents.max(0).values])

    # ----------------------------------------------------------- warps & clouds
    def register(self, cloud: Tensor, *, target_mask: Tensor | None = None) -> CPDResult:
        r"""CPD registration of the canonical cloud onto full clouds, with this space's
        settings and low-rank kernel: the warp and its displacement field at any point
        (:meth:`~sst_torch.registration.CPDResult.displacement_at`).

        Args:
            cloud: A `n x 3` cloud or a `B x n x 3` batch (with ``target_mask``).
            target_mask: Optional `B x n` boolean mask of real points.
        """
        return register(
            self.canonical, cloud, config=self.cpd, target_mask=target_mask, low_rank=self.low_rank
        )

    def warp(self, cloud: Tensor, *, target_mask: Tensor | None = None) -> Tensor:
        r"""CPD warp of the canonical cloud onto full clouds.

        Args:
            cloud: A `n x 3` cloud or a `B x n x 3` batch (with ``target_mask``).
            target_mask: Optional `B x n` boolean mask of real points.

        Returns:
            Displacements `batch_shape x M x 3`, ordered like the canonical cloud.
        """
        return self.register(cloud, target_mask=target_mask).displacements

    def encode(
        self,
        cloud: Tensor,
        *,
        partial: bool = False,
        target_mask: Tensor | None = None,
        fit: LatentFitConfig = LatentFitConfig(),
    ) -> Tensor:
        r"""Latent of a full cloud (CPD, then the encoder) or of a partial one (fit).

        Args:
            cloud: A `n x 3` cloud or a `B x n x 3` batch, in metres, in the frame of
                the training clouds.
            partial: ``False``: the cloud covers the whole object and is registered
                with CPD. ``True``: it may cover only part of the object (a depth
                view), and ``theta`` is fitted by gradient descent on
                ``D(cloud -> s_C + decode(theta))`` with restarts and a prior.
            target_mask: Optional `B x n` (or `n`) boolean mask of real points; each
                cloud needs at least 2. Masked points may hold anything (e.g. NaN
                padding), in both the full and the partial path.
            fit: Settings of the partial fit (ignored when ``partial`` is False).

        Returns:
            A `batch_shape x k` float64 latent.

        Raises:
            InputDataError: If a cloud's points lie, on average, more than
                :attr:`max_scale_ratio` (10) times the canonical cloud's RMS radius from
                its centre, or less than a tenth of it: a cloud in millimetres, or in
                another frame than the training clouds'.
        """
        if partial and not isinstance(fit, LatentFitConfig):
            raise ConfigError(
                f"fit must be a LatentFitConfig; got {type(fit).__name__} {fit!r}. Pass e.g. "
                "fit=LatentFitConfig(n_steps=100)."
            )
        self._check_frame(cloud, target_mask)
        if not partial:
            warps = self.warp(cloud, target_mask=target_mask)
            return self.encoder.encode(warps.flatten(-2).to(torch.float64)).detach()
        return self._fit_partial(cloud, target_mask=target_mask, config=fit)

    #: How many times farther from the canonical cloud's centre than its RMS radius a
    #: cloud's points may lie, on average, before :meth:`encode` refuses it. Shapes of one
    #: category differ by far less; a cloud in millimetres lies 1000 times farther, one in
    #: centimetres 100 times, one left in a robot frame a metre away some 10-20 times.
    max_scale_ratio: float = 10.0

    def _check_frame(self, cloud: Tensor, target_mask: Tensor | None) -> None:
        """Refuse a cloud that is not in metres in the training clouds' frame (see :attr:`max_scale_ratio`)."""
        cloud, target_mask = masked_cloud(cloud, target_mask, name="cloud", purpose="encode")
        cloud = as_cloud(cloud, name="cloud", min_points=2)
        spread, ratio, radius = _spread_ratio(self.canonical, cloud, target_mask)
        bad = ((ratio > self.max_scale_ratio) | (ratio < 1.0 / self.max_scale_ratio)).nonzero().flatten()
        if bad.numel():
            i = int(bad[0])
            which = "" if spread.numel() == 1 else f" {i} of the batch"
            raise InputDataError(
                f"cloud{which} lies {float(spread[i]):.4g} (RMS) from the canonical cloud's centre, "
                f"{float(ratio[i]):.3g} times the canonical's RMS radius ({float(radius):.4g}): clouds must be in "
                "metres, in the object frame of the training clouds. Scale a cloud in millimetres by 0.001, "
                "or transform one in a camera, robot or world frame into the object frame first."
            )

    def decode(self, theta: Tensor) -> Tensor:
        r"""The cloud ``s_C + decode(theta)`` of latents; differentiable in ``theta``.

        Args:
            theta: A `batch_shape x k` tensor.

        Returns:
            A `batch_shape x M x 3` cloud (float64).
        """
        theta = torch.as_tensor(theta, dtype=torch.float64)
        flat = self.encoder.decode(theta)  # (on theta's device, like the result)
        return self.canonical.to(flat) + flat.unflatten(-1, (self.n_points, 3))

    def displacement_at(self, points: Tensor, theta: Tensor) -> Tensor:
        r"""The displacement field of the warp that ``theta`` decodes to, at any points.

        The decoded warp is split into an affine part (least squares) and a smooth
        residual, which is interpolated with the CPD kernel (projected on the
        low-rank basis of ``G`` when there is one, ridge-regularised otherwise).

        Args:
            points: A `P x 3` tensor in the canonical cloud's frame.
            theta: A `batch_shape x k` tensor of latents.

        Returns:
            A `batch_shape x P x 3` float64 tensor; ``points + result`` are the warped
            points. For a cloud rather than a latent, use
            ``register(space.canonical, cloud, ...).displacement_at(points)``.
        """
        points = as_cloud(points, name="points")
        if points.dim() != 2:
            raise InputDataError(f"points must be `P x 3`; got {tuple(points.shape)}.")
        out_device = points.device  # (the space may live on another device: work on its own)
        points = points.to(device=self.canonical.device, dtype=torch.float64)
        theta = torch.as_tensor(theta, dtype=torch.float64).to(self.canonical.device)
        warps = self.decode(theta) - self.canonical.to(torch.float64)  # `batch x M x 3`
        y = self.canonical.to(torch.float64)
        mean = y.mean(0)
        scale = rms_radius(y).clamp_min(1e-12)
        y_n, z_n = (y - mean) / scale, (points - mean) / scale
        y_aug = torch.cat([y_n, torch.ones_like(y_n[:, :1])], dim=-1)
        z_aug = torch.cat([z_n, torch.ones_like(z_n[:, :1])], dim=-1)
        if torch.linalg.matrix_rank(y_aug) < y_aug.shape[-1]:
            # a planar (or straight) canonical has no unique affine part, and "gels" fails on
            # it: the least-norm one
            affine = torch.linalg.pinv(y_aug) @ warps
        else:
            # "gels" (QR; y_aug has full column rank): deterministic to the bit, unlike the CPU
            # default "gelsy", whose result varies in the last bit from call to call, which
            # changed WARP's controls and so the runner's cache keys; also CUDA's only driver
            affine = torch.linalg.lstsq(y_aug.expand(*warps.shape[:-2], -1, -1), warps, driver="gels").solution
        resid = warps - y_aug @ affine
        if self.low_rank is not None:
            q = self.low_rank.q.to(torch.float64)
            coeffs = self.low_rank.extend.to(torch.float64) @ (q.T @ resid)
        else:
            g = gaussian_kernel(y_n, y_n, self.cpd.beta)
            coeffs = torch.linalg.solve(g + 1e-6 * torch.eye(len(y_n), dtype=g.dtype, device=g.device), resid)
        return (z_aug @ affine + gaussian_kernel(z_n, y_n, self.cpd.beta) @ coeffs).to(out_device)

    def reconstruction_error(self, cloud: Tensor) -> Tensor:
        r"""Mean per-point error of ``decode(encode(cloud))`` against the cloud itself.

        The error is the mean nearest-neighbour distance from the cloud's points to
        the reconstruction (metres), the paper's reconstruction measure.

        Args:
            cloud: A `n x 3` cloud or `B x n x 3` batch.

        Returns:
            A `batch_shape` tensor.
        """
        cloud = as_cloud(cloud, name="cloud", min_points=2)
        recon = self.decode(self.encode(cloud))
        return nn_distances(cloud.to(recon), recon).mean(-1)

    # --------------------------------------------------------------- partial fit
    def _set_latents(self, latents: Tensor) -> None:
        latents = latents.to(torch.float64)
        self._latents = latents
        k = latents.shape[-1]
        self._prior_mean = latents.mean(0)
        centred = latents - self._prior_mean
        n = max(latents.shape[0] - 1, 1)
        cov = centred.T @ centred / n
        jitter = 1e-6 * cov.diagonal().mean().clamp_min(1e-12)
        cov = cov + jitter * torch.eye(k, dtype=torch.float64, device=latents.device)
        self._prior_chol = torch.linalg.cholesky(cov)
        white = torch.linalg.solve_triangular(self._prior_chol, centred.T, upper=False).T
        self._prior_radius = white.norm(dim=-1).max()

    def _fit_partial(self, cloud: Tensor, *, target_mask: Tensor | None, config: LatentFitConfig) -> Tensor:
        # the mask is checked as register checks it; masked points may hold NaN padding
        cloud, target_mask = masked_cloud(cloud, target_mask, name="cloud", purpose="the latent fit")
        # (detached: the fit's gradients are the latents', not the cloud's)
        cloud = as_cloud(cloud, name="cloud", min_points=2).detach().to(torch.float64)
        device = cloud.device
        single = cloud.dim() == 2
        if single:
            cloud = cloud.unsqueeze(0)
            target_mask = None if target_mask is None else target_mask.unsqueeze(0)
        if cloud.dim() != 3:
            raise InputDataError(f"cloud must be `n x 3` or `B x n x 3`; got {tuple(cloud.shape)}.")
        bsz, n, _ = cloud.shape
        if target_mask is None:
            weight = torch.ones(bsz, n, dtype=torch.float64, device=device)
        else:
            weight = target_mask.to(torch.float64)
        weight = weight / weight.sum(-1, keepdim=True).clamp_min(1.0)
        k, r = self.n_components, config.n_restarts
        gen = torch.Generator(device="cpu").manual_seed(config.seed)
        # The same starts for every cloud of the batch: the first is the training
        # mean, the others are draws from the training Gaussian. They are drawn on the
        # CPU so that every device gets the same starts.
        z0 = torch.randn(r, k, generator=gen, dtype=torch.float64).to(device)
        z0[0] = 0.0
        z = z0.expand(bsz, r, k).clone().requires_grad_(True)
        # The fit runs on the cloud's device (like :func:`register`).
        prior_mean = self._prior_mean.to(device)
        prior_chol = self._prior_chol.to(device)
        prior_radius = self._prior_radius.to(device)
        y = self.canonical.to(device=device, dtype=torch.float64)
        length = rms_radius(y).clamp_min(1e-12)
        opt = torch.optim.Adam([z], lr=config.lr)

        def objective(z_: Tensor) -> Tensor:
            theta = prior_mean + z_ @ prior_chol.T
            shape = self.decode(theta)  # `B x R x M x 3`
            d = nn_distances(cloud.unsqueeze(1), shape)  # `B x R x n`
            fit_term = (d * weight.unsqueeze(1)).sum(-1) / length
            excess = torch.relu(z_.norm(dim=-1) - prior_radius)
            return fit_term + config.prior_weight * excess.pow(2)

        for _ in range(config.n_steps):
            opt.zero_grad(set_to_none=True)
            loss = objective(z)
            loss.sum().backward()
            opt.step()
        with torch.no_grad():
            final = objective(z)
            best = final.argmin(dim=-1)
            z_best = z.detach()[torch.arange(bsz, device=device), best]
            theta = prior_mean + z_best @ prior_chol.T
        return theta[0] if single else theta

    # ------------------------------------------------------------- persistence
    def state_dict(self) -> dict[str, Any]:
        """Tensors and plain values that :meth:`from_state_dict` rebuilds the space from."""
        cpd = asdict(self.cpd)
        cpd["dtype"] = None if self.cpd.dtype is None else str(self.cpd.dtype).removeprefix("torch.")
        state: dict[str, Any] = {
            "canonical": self.canonical,
            "canonical_index": self.canonical_index,
            "encoder": self.encoder.state_dict(),
            "cpd": cpd,
            "training_latents": self._latents,
        }
        if self.low_rank is not None:
            state["low_rank"] = {
                "q": self.low_rank.q,
                "lam": self.low_rank.lam,
                "extend": self.low_rank.extend,
                "beta": self.low_rank.beta,
            }
        return state

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> ShapeSpace:
        """Rebuild a shape space from :meth:`state_dict`.

        Raises:
            InputDataError: If a key is missing, or the parts do not fit together.
        """
        missing = sorted(_KEYS - state.keys())
        if missing:
            raise InputDataError(
                f"the saved shape space misses the keys {missing}; save it again with ShapeSpace.save."
            )
        try:  # (a part's own keys and values: a damaged part is named, not a bare KeyError)
            cpd = dict(state["cpd"])
            cpd["dtype"] = None if cpd["dtype"] is None else getattr(torch, cpd["dtype"])
            cpd = CPDConfig(**cpd)
            low_rank = None
            if "low_rank" in state:
                lr = state["low_rank"]
                low_rank = LowRankG(
                    q=lr["q"], lam=lr["lam"], extend=lr["extend"], source=state["canonical"], beta=float(lr["beta"])
                )
            encoder = encoder_from_state(state["encoder"])
        except InputDataError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise InputDataError(
                f"the saved shape space is damaged ({exc!r} in its cpd, low_rank or encoder part); save it again "
                "with ShapeSpace.save."
            ) from None
        canonical, latents = state["canonical"], state["training_latents"]
        if not (
            canonical.dim() == 2 and canonical.shape[1] == 3 and encoder.dim == 3 * canonical.shape[0]
            and latents.dim() == 2 and latents.shape[1] == encoder.n_components
            and (low_rank is None or (low_rank.q.dim() == 2 and low_rank.q.shape[0] == canonical.shape[0]))
        ):
            raise InputDataError(
                f"the saved shape space is inconsistent: canonical {tuple(canonical.shape)} (`M x 3`), an encoder of "
                f"warps of dim {encoder.dim} (must be 3M) and {encoder.n_components} components, training_latents "
                f"{tuple(latents.shape)} (must be `n x {encoder.n_components}`)"
                + ("" if low_rank is None else f", low-rank q {tuple(low_rank.q.shape)} (must be `M x K`)")
                + "; save it again with ShapeSpace.save."
            )
        return cls(
            canonical=canonical,
            encoder=encoder,
            cpd=cpd,
            low_rank=low_rank,
            training_latents=latents,
            canonical_index=int(state["canonical_index"]),
        )

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the space to ``path`` atomically (temp file, fsync, rename) for :meth:`load`."""
        atomic_torch_save({"format": _FORMAT, **self.state_dict()}, path)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> ShapeSpace:
        """Read a space written by :meth:`save` (``torch.load(weights_only=True)``), on the CPU.

        Files written before :meth:`save` tagged its format load too, as long as they
        hold a shape space's keys.

        Raises:
            InputDataError: If ``path`` holds something else (e.g. a saved cost model or
                dataset).
        """
        state = load_torch_file(path, what="a saved shape space", writer="ShapeSpace.save")
        tag = state.get("format") if isinstance(state, dict) else None
        if not isinstance(state, dict) or not (tag == _FORMAT or (tag is None and _KEYS <= state.keys())):
            if not isinstance(state, dict):
                found = f"a {type(state).__name__}"
            else:
                found = f"format {tag!r}" if tag is not None else f"the keys {sorted(map(str, state))}"
            raise InputDataError(
                f"{os.fspath(path)} is not a saved shape space (expected format {_FORMAT!r}, or the keys "
                f"{sorted(_KEYS)} of an older file); found {found}. Load it with the class that saved it "
                "(e.g. CostModel.load or Dataset.load), or write the shape space with ShapeSpace.save."
            )
        state = {key: value for key, value in state.items() if key != "format"}
        return cls.from_state_dict(state)


def _spread_ratio(canonical: Tensor, cloud: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """The RMS distance of ``cloud``'s (real) points from ``canonical``'s centre, that
    distance over ``canonical``'s RMS radius, and the radius: the units and frame check of
    :meth:`ShapeSpace.encode` and :meth:`ShapeSpace.fit`."""
    y = canonical.to(device=cloud.device, dtype=torch.float64)
    centre, radius = y.mean(0), rms_radius(y).clamp_min(1e-12)
    sq = (cloud.to(torch.float64) - centre).pow(2).sum(-1)  # `batch_shape x n`
    weight = torch.ones_like(sq) if mask is None else mask.to(sq)
    spread = ((sq * weight).sum(-1) / weight.sum(-1).clamp_min(1.0)).sqrt().reshape(-1)
    return spread, spread / radius, radius


def _check_training_frames(canonical: Tensor, clouds: Sequence[Tensor], max_ratio: float) -> None:
    """Refuse training clouds that :meth:`ShapeSpace.encode` would refuse in the space they
    fit: a cloud in other units or another frame than the canonical's, on which PCA would
    spend its first component."""
    for i, cloud in enumerate(clouds):
        spread, ratio, radius = _spread_ratio(canonical, cloud)
        if not 1.0 / max_ratio <= float(ratio) <= max_ratio:
            raise InputDataError(
                f"clouds[{i}] lies {float(spread):.4g} (RMS) from the canonical cloud's centre, {float(ratio):.3g} "
                f"times the canonical's RMS radius ({float(radius):.4g}): the training clouds must share their "
                "units (metres) and the object frame. Scale a cloud in millimetres by 0.001, or transform one in "
                "a camera, robot or world frame into the object frame first."
            )


def register_all(
    source: Tensor,
    clouds: Sequence[Tensor],
    *,
    cpd: CPDConfig,
    low_rank: LowRankG | None = None,
    batch_size: int = 16,
) -> Tensor:
    r"""CPD displacements of ``source`` onto every cloud, registered in batches.

    Args:
        source: The `M x 3` canonical cloud.
        clouds: A list of `n_i x 3` clouds (sizes may differ).
        cpd: CPD settings.
        low_rank: A prebuilt low-rank kernel of ``source`` (built here if ``None`` and
            ``cpd.low_rank`` is set).
        batch_size: Number of targets per batched CPD call.

    Returns:
        A `N x M x 3` tensor of displacements, ordered like ``source``.
    """
    if len(clouds) == 0:
        raise InputDataError("register_all needs at least one cloud to register onto; got none.")
    batch_size = as_count(batch_size, "batch_size (targets per batched CPD call)")
    if cpd.low_rank is not None and low_rank is None:
        low_rank = LowRankG.build(
            source, beta=cpd.beta, k=cpd.low_rank, seed=cpd.seed, dtype=cpd.dtype or source.dtype
        )
    out = []
    for start in range(0, len(clouds), batch_size):
        batch, mask = pad_clouds(clouds[start : start + batch_size])
        res = register(source, batch, config=cpd, target_mask=mask, low_rank=low_rank)
        out.append(res.displacements)
    return torch.cat(out, dim=0)
