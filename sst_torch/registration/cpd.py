"""Non-rigid Coherent Point Drift (Myronenko & Song, 2010), batched, in torch.

Use this module to warp one source cloud (the canonical shape) onto one target or a
batch of targets, and to evaluate the resulting displacement field at arbitrary
points (demonstration points, mesh vertices). For many targets and one source, build
a :class:`LowRankG` once and pass it to every :func:`register` call.

The data are normalised internally (each cloud centred and scaled to unit RMS radius),
so ``beta``, ``lambda_``, ``tol`` and ``sigma2_min`` are unit-free and the defaults work
in metres and in centimetres alike. The E-step is computed in a log-sum-exp-safe way,
so float32 is fine; it never materialises more than a bounded block of the `N x M`
posterior at once, which keeps it in cache on a CPU.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from sst_torch.config_values import as_count, as_positive, normalise_numbers
from sst_torch.errors import ConfigError, InputDataError
from sst_torch.geometry import as_cloud, masked_cloud

__all__ = ["CPDConfig", "CPDResult", "LowRankG", "gaussian_kernel", "pad_clouds", "register"]

# exp() of arguments below about -87 (float32) takes a slow path on x86 CPUs (30x
# slower), so the shifted log-posterior is clamped here; exp(-80) ~ 1e-35 is negligible
# next to the row maximum exp(0) = 1.
_LOG_CLAMP = {torch.float32: -80.0, torch.float64: -700.0}
#: The dtypes CPD computes in: those torch's linear solvers (the M-step) accept.
_SOLVER_DTYPES = (torch.float32, torch.float64)
# Largest block of the posterior handled at once (elements).
_BLOCK_CPU = 1 << 22
_BLOCK_CUDA = 1 << 27


@dataclass(frozen=True, kw_only=True)
class CPDConfig:
    """Settings of non-rigid CPD, in normalised (unit RMS radius) units.

    The defaults of ``beta`` and ``lambda_`` are Myronenko & Song's published ones for
    the same normalisation. Narrower or weaker kernels fit a little closer but fold
    thin parts: with ``beta=0.3, lambda_=2`` a spatula registered onto itself keeps
    displacements of 4-5 cm. ``scripts/cpd_settings.py`` measures this trade-off on
    generated shapes.

    Attributes:
        beta: Width of the Gaussian kernel ``G`` that couples the displacements of
            nearby source points; larger is smoother. Must be positive.
        lambda_: Weight of the smoothness regulariser against the fit. Must be positive.
        w: Weight of the uniform outlier component, in ``[0, 1)``.
        tol: Stop when the relative change of ``sigma2`` between two iterations falls
            below ``tol``. Must be non-negative.
        tol_abs: Also stop when the absolute change of ``sigma2`` (normalised units)
            falls below ``tol_abs``; 0 (the default) disables it. This is pycpd's rule,
            whose ``tolerance`` is in squared data units; :func:`pycpd_config` converts
            it (pycpd stops at a change ``<= tolerance``, so the two differ only at
            equality, e.g. with ``tolerance=0`` once ``sigma2`` stops changing). Must be
            non-negative.
        max_iter: Largest number of EM iterations. At least 1.
        sigma2_min: Floor of the GMM variance ``sigma2``; keeps identical or
            coincident clouds from dividing by zero. Must be positive.
        low_rank: ``None`` for the exact `M x M` solve; an integer ``K`` for a rank-``K``
            approximation of ``G`` (top-``K`` eigenpairs, Woodbury solve), which is
            what makes large clouds fast.
        dtype: The dtype of the computation; ``None`` uses the promoted dtype of the
            source and target (float32 inputs compute in float32).
        seed: Seed of the randomised eigen-solver used when ``low_rank`` is set.
        refine_beta: ``None`` (the default): one kernel. A width (normalised units,
            usually below ``beta``): once EM with ``beta`` has stopped, it continues
            from that warp with a second kernel of this width, keeping the final
            ``sigma2`` (coarse to fine). Starting at the small final ``sigma2``, the
            narrow kernel makes only local corrections, so it fits closer without
            folding thin parts (a narrow kernel from the start does fold them). The
            warp is then ``Y + G_beta C + G_refine C_refine``, both kernels on the
            source points, and the second stage gets up to ``max_iter`` iterations.
        refine_lambda: The regulariser of the second stage; ``None`` uses ``lambda_``.
    """

    beta: float = 2.0
    lambda_: float = 3.0
    w: float = 0.0
    tol: float = 1e-2
    tol_abs: float = 0.0
    max_iter: int = 100
    sigma2_min: float = 1e-6
    low_rank: int | None = None
    dtype: torch.dtype | None = None
    seed: int = 0
    refine_beta: float | None = None
    refine_lambda: float | None = None

    def __post_init__(self) -> None:
        normalise_numbers(self)
        for name in ("refine_beta", "refine_lambda"):
            value = getattr(self, name)
            if value is not None and not (
                isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value > 0
            ):
                raise ConfigError(f"CPDConfig.{name} must be None or a positive number; got {value!r}.")
        if self.refine_lambda is not None and self.refine_beta is None:
            raise ConfigError("CPDConfig.refine_lambda is set but refine_beta is not; set refine_beta too.")
        for name in ("beta", "lambda_", "sigma2_min"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                raise ConfigError(f"CPDConfig.{name} must be a positive number; got {value!r}.")
        if not (isinstance(self.w, (int, float)) and 0.0 <= self.w < 1.0):
            raise ConfigError(
                f"CPDConfig.w is the outlier weight and must lie in [0, 1); got {self.w!r}. "
                "Use e.g. w=0.1 for noisy targets, w=0.0 for clean ones."
            )
        for name in ("tol", "tol_abs"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) and value >= 0):
                raise ConfigError(
                    f"CPDConfig.{name} must be a finite number >= 0; got {value!r} (an infinite one stops EM after "
                    "its first iteration; 0 never stops before max_iter)."
                )
        if not (isinstance(self.max_iter, int) and self.max_iter >= 1):
            raise ConfigError(f"CPDConfig.max_iter must be an integer >= 1; got {self.max_iter!r}.")
        if self.low_rank is not None and not (
            isinstance(self.low_rank, int) and self.low_rank >= 1
        ):
            raise ConfigError(
                f"CPDConfig.low_rank must be None (exact) or an integer >= 1; got {self.low_rank!r}."
            )
        if self.dtype is not None and self.dtype not in _SOLVER_DTYPES:
            raise ConfigError(
                f"CPDConfig.dtype must be None, torch.float32 or torch.float64; got {self.dtype!r} "
                "(torch's linear solvers, which the M-step uses, take no lower precision)."
            )


def gaussian_kernel(a: Tensor, b: Tensor, beta: float) -> Tensor:
    r"""The CPD kernel ``G[i, j] = exp(-||a_i - b_j||^2 / (2 beta^2))``.

    Args:
        a: A `batch_shape x P x 3` tensor.
        b: A `batch_shape x M x 3` tensor.
        beta: The kernel width, in the units of ``a`` and ``b``.

    Returns:
        A `batch_shape x P x M` tensor.
    """
    beta = as_positive(beta, "beta (the kernel width)")
    sq_a, sq_b = a.pow(2).sum(-1, keepdim=True), b.pow(2).sum(-1).unsqueeze(-2)
    if torch.is_grad_enabled() and (a.requires_grad or b.requires_grad):
        d2 = (sq_a - 2.0 * a @ b.transpose(-1, -2) + sq_b).clamp_min(0.0)
        return torch.exp(d2 * (-0.5 / beta**2))
    # In place on one `P x M` buffer: the same numbers, without five temporaries of its
    # size (for 1500 x 1500 in float64, 9x faster; the page faults dominated).
    d2 = a @ b.transpose(-1, -2)
    d2.mul_(-2.0).add_(sq_a).add_(sq_b)
    return d2.clamp_(min=0.0).mul_(-0.5 / beta**2).exp_()


def _scale_floor(dtype: torch.dtype) -> float:
    """RMS radii at or below this are all-coincident points, which are not scaled."""
    return torch.finfo(dtype).eps * 1e3


def _normalise(cloud: Tensor, mask: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
    """Centre and scale to unit RMS radius: returns ``(normalised, mean, scale)``."""
    if mask is None:
        mean = cloud.mean(dim=-2)
        centred = cloud - mean.unsqueeze(-2)
        ms = centred.pow(2).sum(-1).mean(-1)
    else:
        m = mask.to(cloud.dtype).unsqueeze(-1)
        count = m.sum(-2).clamp_min(1.0)
        mean = (cloud * m).sum(-2) / count
        centred = (cloud - mean.unsqueeze(-2)) * m
        ms = centred.pow(2).sum(-1).sum(-1) / count.squeeze(-1)
    scale = ms.sqrt()
    # All-coincident points: keep them at the centre, without scaling.
    scale = torch.where(scale > _scale_floor(cloud.dtype), scale, torch.ones_like(scale))
    return centred / scale[..., None, None], mean, scale


@dataclass(frozen=True)
class LowRankG:
    r"""A rank-``K`` factorisation ``G ~= Q diag(lam) Q^T`` of one source's CPD kernel.

    Build it once per canonical source with :meth:`build` and pass it to every
    :func:`register` call with that source. It is a Nystrom approximation, so the
    warp it gives extends exactly to other points: ``G @ extend == Q``.

    Attributes:
        q: A `M x K` tensor with orthonormal columns (normalised source frame).
        lam: A `K` tensor of the positive eigenvalues, largest first.
        extend: A `M x K` float64 tensor with ``G @ extend = q``; maps low-rank
            coefficients to kernel coefficients for :meth:`CPDResult.displacement_at`.
        source: The `M x 3` source cloud it was built from (original units).
        beta: The kernel width (normalised units).
    """

    q: Tensor
    lam: Tensor
    extend: Tensor
    source: Tensor
    beta: float

    @classmethod
    def build(
        cls,
        source: Tensor,
        *,
        beta: float,
        k: int,
        seed: int = 0,
        dtype: torch.dtype | None = None,
    ) -> LowRankG:
        r"""Factorise the kernel of ``source`` at rank ``k``.

        A seeded randomised range finder (``k + 20`` columns, one power iteration)
        gives a basis ``B``; the Nystrom approximation ``G B (B^T G B)^-1 B^T G`` is
        then factorised exactly. Done in float64, stored in ``dtype``.

        Args:
            source: A `M x 3` cloud, in any units.
            beta: Kernel width in normalised units (``CPDConfig.beta``).
            k: Rank, at least 1; capped at ``M``.
            seed: Seed of the random test matrix.
            dtype: Storage dtype of ``q`` and ``lam``; ``None`` keeps the source's dtype.

        Returns:
            The factorisation. Directions with eigenvalues below ``1e-10`` of the
            largest are dropped, so ``K`` may be below ``k`` (e.g. coincident points).
        """
        source = as_cloud(source, name="source", min_points=2)
        if source.dim() != 2:
            raise InputDataError(f"source must have shape `M x 3`; got {tuple(source.shape)}.")
        k = as_count(k, "k (the rank)")
        beta = as_positive(beta, "beta")
        dtype = dtype or source.dtype
        f64 = torch.float64
        y, _, _ = _normalise(source.to(f64))
        g = gaussian_kernel(y, y, beta)
        m = g.shape[0]
        k = min(k, m)
        width = k + 20
        if width >= m // 2:
            basis = torch.eye(m, dtype=f64, device=g.device)
        else:
            gen = torch.Generator(device="cpu").manual_seed(seed)
            omega = torch.randn(m, width, generator=gen, dtype=f64).to(g.device)
            basis, _ = torch.linalg.qr(g @ omega)
            basis, _ = torch.linalg.qr(g @ basis)
        c = g @ basis  # `M x L`
        core_val, core_vec = torch.linalg.eigh(basis.T @ c)
        keep = core_val > core_val.max() * 1e-12
        inv_sqrt = core_vec[:, keep] / core_val[keep].sqrt()  # W^-1/2, `L x L'`
        u, sv, vh = torch.linalg.svd(c @ inv_sqrt, full_matrices=False)
        lam = sv.pow(2)[:k]
        keep = lam > lam[0] * 1e-10
        lam, u = lam[keep], u[:, :k][:, keep]
        # q = G basis W^-1/2 V S^-1, so `extend` = basis W^-1/2 V S^-1 satisfies G extend = q.
        extend = inv_sqrt @ (vh.T[:, : lam.numel()] / sv[: lam.numel()])
        extend = basis @ extend
        return cls(q=u.to(dtype), lam=lam.to(dtype), extend=extend, source=source, beta=float(beta))

    def matches(self, source: Tensor, beta: float) -> bool:
        """Whether this factorisation was built for ``source`` (`M x 3`) and ``beta``."""
        return (
            self.source.shape == source.shape
            and math.isclose(self.beta, beta)
            and torch.equal(self.source.to(source.device, source.dtype), source)
        )


@dataclass(frozen=True)
class CPDResult:
    r"""The outcome of :func:`register`.

    ``batch_shape`` is empty for one target and ``B`` for a batch of targets.

    Attributes:
        warped: A `batch_shape x M x 3` tensor, the source warped onto each target
            (original units of the target).
        displacements: A `batch_shape x M x 3` tensor ``W = warped - source``, ordered
            like the source.
        coeffs: A `batch_shape x M x 3` float64 tensor of kernel coefficients ``C`` in
            normalised units: ``warped_n = source_n + G(source_n, source_n) @ C``.
        sigma2: A `batch_shape` tensor, the final GMM variance (normalised units).
        n_iter: A `batch_shape` integer tensor, the EM iterations run.
        converged: A `batch_shape` boolean tensor, whether ``tol`` (or ``tol_abs``) was reached before
            ``max_iter``.
        source: The `M x 3` source (original units).
        source_mean: A `3` tensor, the source's centroid.
        source_scale: A scalar tensor, the source's RMS radius.
        target_mean: A `batch_shape x 3` tensor, the targets' centroids.
        target_scale: A `batch_shape` tensor, the targets' RMS radii.
        beta: The kernel width (normalised units).
        refine_coeffs: With ``CPDConfig.refine_beta``: a `batch_shape x M x 3` float64
            tensor, the second stage's kernel coefficients
            (``warped_n = source_n + G @ coeffs + G_refine @ refine_coeffs``); else None.
        refine_beta: The second stage's kernel width, or None.
    """

    warped: Tensor
    displacements: Tensor
    coeffs: Tensor
    sigma2: Tensor
    n_iter: Tensor
    converged: Tensor
    source: Tensor
    source_mean: Tensor
    source_scale: Tensor
    target_mean: Tensor
    target_scale: Tensor
    beta: float
    refine_coeffs: Tensor | None = None
    refine_beta: float | None = None

    def displacement_at(self, points: Tensor) -> Tensor:
        r"""The displacement field of the warp, evaluated at arbitrary points.

        At the source points it equals :attr:`displacements`; elsewhere it is the
        smooth kernel interpolation ``G(points, source) @ coeffs`` (plus the change of
        centroid and scale between source and target), de-normalised.

        Args:
            points: A `P x 3` tensor (the same points for every target) or a
                `batch_shape x P x 3` tensor, in the source's units and frame.

        Returns:
            A `batch_shape x P x 3` tensor of displacements; ``points + result`` are
            the warped points.
        """
        points = as_cloud(points, name="points")
        out_dtype = self.warped.dtype
        f64 = torch.float64  # the kernel sum is done in float64: coefficients can be large
        points = points.to(device=self.coeffs.device, dtype=f64)
        batch_shape = self.coeffs.shape[:-2]
        if points.dim() == 2:
            points = points.expand(*batch_shape, *points.shape)
        elif points.shape[:-2] != batch_shape:
            raise InputDataError(
                f"points must have shape `P x 3` or `{tuple(batch_shape)} x P x 3`; got "
                f"{tuple(points.shape)}."
            )
        src_mean = self.source_mean.to(f64)
        src_scale = self.source_scale.to(f64)
        y_n = ((self.source.to(f64) - src_mean) / src_scale).expand(*batch_shape, -1, -1)
        z_n = (points - src_mean) / src_scale
        warped_n = z_n + gaussian_kernel(z_n, y_n, self.beta) @ self.coeffs.to(f64)
        if self.refine_coeffs is not None:
            warped_n = warped_n + gaussian_kernel(z_n, y_n, self.refine_beta) @ self.refine_coeffs.to(f64)
        warped = warped_n * self.target_scale.to(f64)[..., None, None] + self.target_mean.to(
            f64
        ).unsqueeze(-2)
        return (warped - points).to(out_dtype)


def pad_clouds(clouds: Sequence[Tensor]) -> tuple[Tensor, Tensor]:
    r"""Stack clouds of different sizes into a padded batch with a mask.

    Args:
        clouds: A list of `n_i x 3` tensors.

    Returns:
        ``(batch, mask)``: a `B x N x 3` tensor (``N = max n_i``) and a `B x N` boolean
        tensor that is True at real points. The padding is NaN, so a batch passed without
        its mask is refused (non-finite points) rather than registered onto phantom points
        at the origin.
    """
    if len(clouds) == 0:
        raise InputDataError("pad_clouds needs at least one cloud; got an empty list.")
    clouds = [as_cloud(c, name=f"clouds[{i}]") for i, c in enumerate(clouds)]
    for i, c in enumerate(clouds):
        if c.dim() != 2:
            raise InputDataError(f"clouds[{i}] must have shape `n x 3`; got {tuple(c.shape)}.")
    n = max(c.shape[0] for c in clouds)
    dtype = clouds[0].dtype
    for c in clouds[1:]:
        dtype = torch.promote_types(dtype, c.dtype)
    batch = torch.full((len(clouds), n, 3), float("nan"), dtype=dtype, device=clouds[0].device)
    mask = torch.zeros(len(clouds), n, dtype=torch.bool, device=clouds[0].device)
    for i, c in enumerate(clouds):
        batch[i, : c.shape[0]] = c.to(dtype)
        mask[i, : c.shape[0]] = True
    return batch, mask


def register(
    source: Tensor,
    target: Tensor,
    *,
    config: CPDConfig = CPDConfig(),
    target_mask: Tensor | None = None,
    low_rank: LowRankG | None = None,
) -> CPDResult:
    r"""Warp ``source`` non-rigidly onto ``target`` (or onto each of a batch of targets).

    Args:
        source: A `M x 3` cloud, the shape that is warped (e.g. the canonical shape).
        target: A `N x 3` cloud, or a `B x N x 3` batch of clouds (pad clouds of
            different sizes with :func:`pad_clouds` and pass the mask).
        config: The CPD settings.
        target_mask: A `B x N` (or `N`) boolean tensor, True at the real points of
            ``target``; ``None`` means every point is real.
        low_rank: A prebuilt :class:`LowRankG` of ``source`` to reuse across calls.
            ``None`` builds one when ``config.low_rank`` is set.

    Returns:
        A :class:`CPDResult` whose tensors have ``batch_shape`` ``()`` for one target
        and ``(B,)`` for a batch. Results are in ``config.dtype`` (or the inputs' dtype).

    Raises:
        InputDataError: If a cloud has the wrong shape, fewer than 2 points, NaN or inf,
            or if ``low_rank`` was built for another source.
    """
    # (CPD is not differentiable: a cloud that requires grad is registered as its values)
    source = as_cloud(source, name="source", min_points=2).detach()
    if source.dim() != 2:
        raise InputDataError(
            f"source must have shape `M x 3`; got {tuple(source.shape)}. Register one "
            "source at a time (batch over targets instead)."
        )
    target, target_mask = masked_cloud(target, target_mask, name="target")
    single = target.dim() == 2
    target = as_cloud(target, name="target", min_points=2).detach()
    if target.dim() not in (2, 3):
        raise InputDataError(
            f"target must have shape `N x 3` or `B x N x 3`; got {tuple(target.shape)}."
        )
    if single:
        target = target.unsqueeze(0)
        target_mask = None if target_mask is None else target_mask.unsqueeze(0)
    dtype = config.dtype or torch.promote_types(source.dtype, target.dtype)
    if dtype not in _SOLVER_DTYPES:
        raise InputDataError(
            f"CPD computes in the clouds' dtype, here {dtype}, but torch's linear solvers take only "
            "float32 or float64; pass the clouds as float32 (cloud.float()) or set CPDConfig(dtype=torch.float32)."
        )
    device = target.device
    source = source.to(device)
    if low_rank is None and config.low_rank is not None:
        low_rank = LowRankG.build(
            source, beta=config.beta, k=config.low_rank, seed=config.seed, dtype=dtype
        )
    elif low_rank is not None and not low_rank.matches(source, config.beta):
        raise InputDataError(
            "low_rank was built for another source or beta; build it with "
            "LowRankG.build(source, beta=config.beta, k=...) for this source."
        )

    y, y_mean, y_scale = _normalise(source.to(dtype))
    x, x_mean, x_scale = _normalise(target.to(dtype), target_mask)
    coeffs, refine_coeffs, warped_n, sigma2, n_iter, converged = _em(
        y, x, target_mask, config=config, low_rank=low_rank
    )
    warped = warped_n * x_scale[:, None, None] + x_mean[:, None, :]
    src = source.to(dtype)
    result = CPDResult(
        warped=warped,
        displacements=warped - src,
        coeffs=coeffs,
        sigma2=sigma2,
        n_iter=n_iter,
        converged=converged,
        source=src,
        source_mean=y_mean,
        source_scale=y_scale,
        target_mean=x_mean,
        target_scale=x_scale,
        beta=float(config.beta),
        refine_coeffs=refine_coeffs,
        refine_beta=None if config.refine_beta is None else float(config.refine_beta),
    )
    if single:
        result = CPDResult(
            **{
                name: (value[0] if name in _BATCHED and value is not None else value)
                for name, value in result.__dict__.items()
            }
        )
    return result


_BATCHED = (
    "warped", "displacements", "coeffs", "sigma2", "n_iter", "converged", "target_mean", "target_scale",
    "refine_coeffs",
)


def _block_shape(b: int, n: int, m: int, *, cuda: bool) -> tuple[int, int]:
    """Targets and rows of the posterior block handled at once (bounded memory)."""
    budget = _BLOCK_CUDA if cuda else _BLOCK_CPU
    rows = max(1, min(n, budget // max(1, m)))
    return max(1, min(b, budget // (rows * m))), rows


def _estep(
    x: Tensor,
    x_sq: Tensor,
    mask: Tensor | None,
    t: Tensor,
    sigma2: Tensor,
    log_c: Tensor,
    buf: Tensor,
) -> tuple[Tensor, Tensor, Tensor]:
    """Posterior statistics for targets ``x`` (`b x N x 3`) and means ``t`` (`b x M x 3`).

    Returns ``(P1, PX, xpx)``: `b x M`, `b x M x 3` and `b`, where
    ``xpx = sum_n (P^T 1)_n |x_n|^2``.
    """
    b, n, _ = x.shape
    m = t.shape[1]
    dtype = x.dtype
    clamp = _LOG_CLAMP.get(dtype, -80.0)
    inv = (1.0 / sigma2)[:, None, None]
    ones_m = torch.ones(b, m, 1, dtype=dtype, device=x.device)
    # l[n, m] = -(|x|^2 - 2 x.t + |t|^2) / (2 sigma2) as one matmul of augmented rows.
    t_aug = torch.cat([t, ones_m, -0.5 * t.pow(2).sum(-1, keepdim=True) * inv], dim=-1)
    stats = torch.zeros(b, 4, m, dtype=dtype, device=x.device)
    xpx = torch.zeros(b, dtype=dtype, device=x.device)
    targets, rows = buf.shape[0], buf.shape[1]
    for b0 in range(0, b, targets):
        b1 = min(b, b0 + targets)
        for start in range(0, n, rows):
            stop = min(n, start + rows)
            xs = x[b0:b1, start:stop]
            block = buf[: b1 - b0, : stop - start]
            x_aug = torch.cat(
                [xs * inv[b0:b1], -0.5 * x_sq[b0:b1, start:stop, None] * inv[b0:b1], torch.ones_like(xs[..., :1])],
                dim=-1,
            )
            torch.bmm(x_aug, t_aug[b0:b1].transpose(1, 2), out=block)
            a = block.amax(dim=-1)
            block.sub_(a.unsqueeze(-1)).clamp_(min=clamp).exp_()
            s = block.sum(dim=-1)  # >= 1: the row maximum contributes exp(0)
            log_denom = torch.logaddexp(a + s.log(), log_c[b0:b1, None])
            row_w = torch.exp(a - log_denom)
            if mask is not None:
                row_w = row_w * mask[b0:b1, start:stop]
            xpx[b0:b1] += (s * row_w * x_sq[b0:b1, start:stop]).sum(-1)
            lhs = torch.cat([xs * row_w.unsqueeze(-1), row_w.unsqueeze(-1)], dim=-1).transpose(1, 2)
            # `b x 4 x M`: [PX^T; P1^T], reading the block row-wise
            stats[b0:b1].baddbmm_(lhs, block)
    return stats[:, 3], stats[:, :3].transpose(1, 2), xpx


def _em(
    y: Tensor,
    x: Tensor,
    mask: Tensor | None,
    *,
    config: CPDConfig,
    low_rank: LowRankG | None,
) -> tuple[Tensor, Tensor | None, Tensor, Tensor, Tensor, Tensor]:
    """EM on normalised data: `M x 3` source, `B x N x 3` targets.

    Returns ``(coeffs, refine_coeffs, warped, sigma2, n_iter, converged)``; with
    ``config.refine_beta`` a second stage continues from the first one's warp and
    ``sigma2`` with the narrower kernel (``n_iter`` counts both stages).
    """
    bsz, n, d = x.shape
    m = y.shape[0]
    dtype, device = x.dtype, x.device
    if mask is None:
        n_real = torch.full((bsz,), float(n), dtype=dtype, device=device)
    else:
        n_real = mask.sum(-1).to(dtype)
    x_sq = x.pow(2).sum(-1)
    if mask is not None:
        x_sq = x_sq * mask
    # Initial sigma2 = sum_{n,m} |x_n - y_m|^2 / (D N M); both clouds are centred.
    sigma2 = (n_real * y.pow(2).sum() + m * x_sq.sum(-1)) / (d * n_real * m)
    sigma2 = sigma2.clamp_min(config.sigma2_min)
    if config.w > 0:
        log_w = math.log(config.w / (1.0 - config.w)) + math.log(m) - n_real.log()
    else:
        log_w = torch.full((bsz,), -math.inf, dtype=dtype, device=device)
    # One posterior buffer for all iterations: re-allocating it costs page faults.
    buf = torch.empty(*_block_shape(bsz, n, m, cuda=x.is_cuda), m, dtype=dtype, device=device)
    stage = dict(x=x, x_sq=x_sq, mask=mask, log_w=log_w, buf=buf, config=config)

    coeffs, t, sigma2, n_iter, converged = _em_stage(
        y.expand(bsz, m, d), sigma2, kernel=_Kernel.of(y, config.beta, low_rank), lam_reg=config.lambda_,
        **stage,
    )
    refine_coeffs = None
    if config.refine_beta is not None:
        fine = None
        if config.low_rank is not None:
            fine = LowRankG.build(y, beta=config.refine_beta, k=config.low_rank, seed=config.seed, dtype=dtype)
        lam_fine = config.lambda_ if config.refine_lambda is None else config.refine_lambda
        refine_coeffs, t, sigma2, more, converged = _em_stage(
            t, sigma2, kernel=_Kernel.of(y, config.refine_beta, fine), lam_reg=lam_fine, **stage
        )
        n_iter = n_iter + more
    return coeffs, refine_coeffs, t, sigma2, n_iter, converged


@dataclass(frozen=True)
class _Kernel:
    """One stage's kernel: exact `M x M` (``g``) or low rank (``low_rank``)."""

    g: Tensor | None
    low_rank: LowRankG | None
    q: Tensor | None
    lam: Tensor | None

    @classmethod
    def of(cls, y: Tensor, beta: float, low_rank: LowRankG | None) -> _Kernel:
        if low_rank is None:
            return cls(gaussian_kernel(y, y, beta), None, None, None)
        return cls(None, low_rank, low_rank.q.to(y), low_rank.lam.to(y))

    @property
    def width(self) -> int:
        return self.g.shape[0] if self.g is not None else self.q.shape[1]

    def coefficients(self, c: Tensor) -> Tensor:
        """Kernel coefficients ``C`` (float64) of the stage's solution ``c``."""
        if self.low_rank is None:
            return c.to(torch.float64)
        # The warp is base + Q u; kernel coefficients C with G C = Q u are `extend` u.
        return self.low_rank.extend.to(c.device) @ c.to(torch.float64)


def _em_stage(
    base: Tensor,
    sigma2: Tensor,
    *,
    kernel: _Kernel,
    lam_reg: float,
    x: Tensor,
    x_sq: Tensor,
    mask: Tensor | None,
    log_w: Tensor,
    buf: Tensor,
    config: CPDConfig,
) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
    """EM iterations of the warp ``base + G C`` (`B x M x 3` each) from ``sigma2``.

    Returns ``(coeffs, warped, sigma2, n_iter, converged)``; ``coeffs`` are kernel
    coefficients in float64.
    """
    bsz, m, d = base.shape
    dtype, device = x.dtype, x.device
    sigma2 = sigma2.clone()
    g, q, lam = kernel.g, kernel.q, kernel.lam
    if g is not None:
        eye = torch.eye(m, dtype=dtype, device=device)
    coeffs = torch.zeros(bsz, kernel.width, d, dtype=dtype, device=device)
    t = base.clone()
    n_iter = torch.zeros(bsz, dtype=torch.long, device=device)
    converged = torch.zeros(bsz, dtype=torch.bool, device=device)
    active = torch.arange(bsz, device=device)
    for _ in range(config.max_iter):
        if active.numel() == 0:
            break
        xa, s2, ya = x[active], sigma2[active], base[active]
        ma = None if mask is None else mask[active]
        log_c = log_w[active] + 1.5 * torch.log(2.0 * math.pi * s2)
        p1, px, xpx = _estep(xa, x_sq[active], ma, t[active], s2, log_c, buf)
        # M-step: (diag(P1) G + lambda sigma2 I) C = PX - diag(P1) base.
        f = px - p1.unsqueeze(-1) * ya
        ls2 = (lam_reg * s2)[:, None, None]
        if g is not None:
            c = torch.linalg.solve(p1.unsqueeze(-1) * g + ls2 * eye, f)
            gc = g @ c
        else:
            # Woodbury with G = Q diag(lam) Q^T and S = lambda sigma2 diag(1/lam) + Q^T diag(P1) Q:
            # G C = Q S^-1 Q^T F and Q^T C = diag(1/lam) S^-1 Q^T F, with no cancellation.
            small = torch.diag_embed(ls2[:, :, 0] / lam) + q.T @ (p1.unsqueeze(-1) * q)
            c = torch.linalg.solve(small, q.T @ f)  # `b x K x 3`, mapped to C at the end
            gc = q @ c
        ta = ya + gc
        # sigma2 = (sum_n Pt1_n |x_n|^2 - 2 tr(PX^T T) + sum_m P1_m |T_m|^2) / (Np D)
        np_ = p1.sum(-1).clamp_min(torch.finfo(dtype).tiny)
        new_s2 = (xpx - 2.0 * (px * ta).sum((-1, -2)) + (p1 * ta.pow(2).sum(-1)).sum(-1)) / (np_ * d)
        new_s2 = new_s2.clamp_min(config.sigma2_min)
        change = (s2 - new_s2).abs()
        coeffs[active], t[active], sigma2[active] = c, ta, new_s2
        n_iter[active] += 1
        done = (change / s2 < config.tol) | (change < config.tol_abs)
        converged[active] = done
        active = active[~done]
    return kernel.coefficients(coeffs), t, sigma2, n_iter, converged
