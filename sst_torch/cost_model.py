"""The GP cost model ``C(theta, psi)`` of SST (section III.B of the paper).

Use this module to learn, from executions ``(theta, psi, cost)``, a Gaussian process that
predicts the cost of control ``psi`` on an object of latent shape ``theta``, with its
uncertainty. The acquisition loop (:mod:`sst_torch.acquisition`) and the SST policy
(:mod:`sst_torch.policies.sst`) work on top of it.

The model is a BoTorch :class:`~botorch.models.SingleTaskGP` over GP inputs
`n x (k + 6)` (``theta`` first, then ``psi``), in float64, with

- a :class:`~botorch.models.transforms.input.Normalize` input transform whose bounds are
  fixed when the model is built (theta bounds from the training latents with a margin,
  psi bounds given by the environment), so normalisation never depends on train or eval
  mode;
- a :class:`~botorch.models.transforms.outcome.Standardize` outcome transform;
- a kernel chosen by :attr:`CostModelConfig.kernel`:

  * ``"product"`` (default): ``ScaleKernel(Matern52_theta * Matern52_psi)``, a shape
    kernel over the `k` theta dims times a control kernel over the 6 psi dims, each with
    ARD lengthscales and BoTorch's dimension-scaled log-normal lengthscale prior. The
    product says: two executions are alike only if both the shapes and the controls are
    alike. Matern-5/2 lets the cost change faster than an RBF allows, which the pour
    cost (a fraction of particles, with sharp edges between spilling and not) needs;
    :attr:`CostModelConfig.control_nu` makes the control factor rougher still (1.5 or
    0.5).
  * ``"shared"``: ``ScaleKernel(Matern52_psi) + ScaleKernel(Matern52_theta * Matern52_psi)``,
    a control surface common to every shape plus the shape-specific product. The
    product alone says nothing about a shape far from the training shapes: there its
    prediction reverts to the constant prior mean at every control, so the SST policy has
    no low region to choose. With the shared term, what worked on the training shapes
    (their demonstrations, above all) stays the prediction at a far shape, and the
    shape-specific term corrects it near the training shapes. Both control factors have
    their own ARD lengthscales and the same :attr:`CostModelConfig.control_nu`.
  * ``"rbf"``: BoTorch's default, one RBF kernel with ARD over all `k + 6` dims and the
    dimension-scaled prior, no output scale.

  :attr:`CostModelConfig.control_shift` wraps any of them in a
  :class:`~sst_torch.control_shift.ControlShiftKernel`, which sees the control relative to
  a fitted linear function of the shape, so that good controls may move with the shape.

  The choice is checked on held-out data with :func:`compare_kernels` (numbers in the
  project README). On pouring data the winner follows the data: collected with the
  product kernel, one RBF kernel scores better leave-one-object-out; collected with the
  RBF kernel, the product has the better Spearman, and collecting with the product
  gave the better held-out correlation over random controls. The default stays
  ``"product"``. Pass ``covar_module`` to use any other kernel.
"""

from __future__ import annotations

import copy
import math
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from os import PathLike
from pathlib import Path
from typing import Literal

import torch
from botorch.exceptions.errors import ModelFittingError
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from botorch.models.transforms.input import ChainedInputTransform, InputTransform, Normalize
from botorch.models.transforms.outcome import Standardize
from botorch.models.utils.assorted import gpt_posterior_settings
from botorch.models.utils.gpytorch_modules import get_covar_module_with_dim_scaled_prior
from gpytorch.kernels import Kernel, ScaleKernel
from gpytorch.likelihoods import Likelihood
from gpytorch.mlls import ExactMarginalLogLikelihood
from gpytorch.models.exact_prediction_strategies import DefaultPredictionStrategy
from linear_operator.utils.errors import NotPSDError
from torch import Tensor

from sst_torch.config_values import check_choices, normalise_numbers
from sst_torch.control_shift import ControlShiftKernel, initial_shift
from sst_torch.errors import (
    ConfigError,
    DroppedDataWarning,
    InputDataError,
    ModelFitWarning,
    NotFittedError,
)

__all__ = [
    "PSI_DIM",
    "CostModel",
    "CostModelConfig",
    "PsiDirectionFeatures",
    "build_kernel",
    "compare_kernels",
    "check_inside_bounds",
    "latent_bounds",
    "spearman",
]

#: Dimension of the control ``psi``: an oriented point ``(x1, y1, z1, x2, y2, z2)``.
PSI_DIM = 6
_FORMAT = "sst_torch.CostModel/1"
DTYPE = torch.float64

KernelName = Literal["product", "shared", "rbf"]
_KERNELS = ("product", "shared", "rbf")
PsiFeatures = Literal["points", "direction"]
_PSI_FEATURES = ("points", "direction")
PriorMean = Literal["learned", "worst"]
_PRIOR_MEANS = ("learned", "worst")
#: The Matern smoothness values GPyTorch's MaternKernel supports.
_NUS = (0.5, 1.5, 2.5)
#: Length (m) below which ``p2 - p1`` counts as no direction in the ``"direction"`` features.
_DIRECTION_EPS = 1e-6
#: A latent dim whose range is at most ``_ZERO_WIDTH_ATOL + _ZERO_WIDTH_RTOL * max|theta|``
#: counts as constant in :func:`latent_bounds` (a range of rounding noise, not of shapes).
_ZERO_WIDTH_ATOL = 1e-10
_ZERO_WIDTH_RTOL = 1e-10
#: Base of the seed of the global torch RNG during a hyperparameter fit (plus the number of
#: points); BoTorch draws retry starting points from the priors with it.
_FIT_SEED = 0
#: A fitted posterior mean whose spread over the training inputs is below this fraction
#: of the training costs' spread counts as constant (:func:`_predicts_constant`); a collapsed
#: scooping fit gave 7e-7, working fits 0.43-0.73.
_CONSTANT_SPREAD = 1e-3
#: What a failed hyperparameter fit raises.
_FIT_ERRORS = (ModelFittingError, NotPSDError, torch.linalg.LinAlgError, ValueError)


@dataclass(frozen=True)
class CostModelConfig:
    """Settings of :class:`CostModel`.

    Attributes:
        kernel: ``"product"`` (shape kernel times control kernel, Matern-5/2, ARD),
            ``"shared"`` (a control kernel common to all shapes plus the product) or
            ``"rbf"`` (one RBF with ARD over all dims). Ignored when a ``covar_module``
            is passed to :class:`CostModel`.
        control_nu: Smoothness of the Matern control factors (the product kernel's one,
            the shared kernel's two): 2.5 (default), 1.5 or 0.5 (the roughest: the
            exponential kernel, whose sample paths are continuous but nowhere
            differentiable). Ignored by ``"rbf"``.
            The shape factor stays Matern-5/2. Compared on pouring and scooping data in
            the project README (*Cost model*): no better than 2.5 on data it collected
            itself, and with ``warm_start`` 0.5 let two of three pouring collections end
            in a model that predicts a constant (fitted cold, it did not).
        theta_margin: Margin added on each side of the theta range of the training
            latents, as a fraction of that range, when the theta bounds are derived
            from data: by :class:`CostModel` without ``theta_bounds``, and by
            :func:`~sst_torch.acquisition.collect`'s callers, the protocol and
            :func:`compare_kernels`, from the shape space's latents.
        max_fit_attempts: Attempts :func:`botorch.fit.fit_gpytorch_mll` makes before a
            fit counts as failed.
        psi_features: What the kernel sees of ``psi``. ``"points"`` (default, as in the
            paper): the two points ``(p1, p2)``. ``"direction"``: ``p1`` and the unit
            direction ``(p2 - p1) / |p2 - p1|``, which is all the environments' controllers
            use of ``psi`` (:func:`envs.sim.poses.psi_frame`); the length of ``p2 - p1``,
            which does not change an execution, is then not a dimension the GP must learn
            to ignore. Applied by :class:`PsiDirectionFeatures` before normalisation.
        prior_mean: The GP's constant prior mean, which is what it predicts far from
            every execution. ``"learned"`` (default, BoTorch's): fitted with the other
            hyperparameters (on one pouring collection it ended 1.2 standard deviations
            above the average training cost, below the cost of a failed pour).
            ``"worst"``: fixed at the highest training cost, not fitted: the pessimistic
            prior of manipulation, where most of the control box fails, so a control is
            predicted to work only near executions that worked. On pouring it ranked
            held-out random controls worse (README, *Cost model*).
        warm_start: Start each fit's hyperparameter search from the previous fit's
            hyperparameters (kernel, likelihood and mean; the outcome standardisation is
            always recomputed). In a collection loop each fit adds a few points, so the
            optimum moves little and L-BFGS needs far fewer steps (7.4x in
            ``scripts/bench_cost_model.py``). The first fit, and a fit whose shapes do
            not match the previous one, start from BoTorch's defaults. Off by default:
            a warm-started fit depends on the history of fits, not only on the data, so
            a model fitted once on a collected dataset differs slightly from the
            collection's last model. :func:`~sst_torch.acquisition.collect` saves each
            fitted model beside its dataset, so a resumed collection continues from it
            and repeats the uninterrupted run's models and controls exactly. A
            warm-started fit that ends predicting a constant (a collapsed output
            scale, from which a warm start cannot climb out) is fitted again from the
            defaults, and the better of the two kept (:attr:`CostModel.cold_refits`).
        control_shift: Wrap the kernel in a
            :class:`~sst_torch.control_shift.ControlShiftKernel`, which sees each control
            relative to a linear function of the shape, ``psi - A theta`` (on the
            normalised inputs), with the `6 x k` matrix ``A`` fitted with the other
            hyperparameters, starting from each object's best control regressed on its
            latent (:func:`~sst_torch.control_shift.initial_shift`). A region of good
            controls that moves with the shape can then be carried to a new shape, where
            the plain kernel reverts to its prior mean. Off by default (the paper's
            kernel, and every committed reproduction): on our two skills it measured
            worse (README, *Cost model*). Fitted on a pouring collection of the default
            model it ranked held-out cups' random controls better (0.47 against 0.32),
            but collecting with it, it ranked them at 0.06 and 0.18 on two splits (the
            default on its own collections: 0.32 and 0.28), and fits are slower; choosing
            scoops for a policy spatula left out, SST with it had a higher mean cost
            (0.41 against 0.39; with ``data_candidates=1024`` 0.38 against 0.34).
            Ignored when a ``covar_module`` is passed to :class:`CostModel`.
    """

    kernel: KernelName = "product"
    control_nu: float = 2.5
    psi_features: PsiFeatures = "points"
    prior_mean: PriorMean = "learned"
    theta_margin: float = 0.1
    max_fit_attempts: int = 5
    warm_start: bool = False
    control_shift: bool = False

    def __post_init__(self) -> None:
        normalise_numbers(self)
        check_choices(self, {"kernel": _KERNELS})
        _check_control_nu(self.control_nu)
        check_choices(self, {"prior_mean": _PRIOR_MEANS, "psi_features": _PSI_FEATURES})
        if not (math.isfinite(self.theta_margin) and self.theta_margin >= 0):
            raise ConfigError(
                f"theta_margin={self.theta_margin} must be a finite number >= 0, e.g. 0.1."
            )
        if self.max_fit_attempts < 1:
            raise ConfigError(f"max_fit_attempts={self.max_fit_attempts} must be >= 1.")
        for name in ("warm_start", "control_shift"):
            if not isinstance(getattr(self, name), bool):
                raise ConfigError(f"{name}={getattr(self, name)!r} must be True or False.")


def _check_control_nu(nu: float) -> None:
    if nu not in _NUS:
        raise ConfigError(f"control_nu={nu!r} is not a Matern smoothness; use one of {_NUS}.")


def _as_bounds(bounds: Tensor, *, dim: int | None, name: str) -> Tensor:
    bounds = torch.as_tensor(bounds, dtype=DTYPE, device="cpu").detach().clone()  # (the GP lives on the CPU)
    if bounds.dim() != 2 or bounds.shape[0] != 2 or (dim is not None and bounds.shape[1] != dim):
        want = f"`2 x {dim}`" if dim is not None else "`2 x d`"
        raise InputDataError(f"{name} must have shape {want}; got {tuple(bounds.shape)}.")
    if not torch.isfinite(bounds).all():
        raise InputDataError(f"{name} contains NaN or inf: {bounds.tolist()}.")
    bad = (bounds[0] >= bounds[1]).nonzero().flatten().tolist()
    if bad:
        raise InputDataError(
            f"{name} are out of order (lower >= upper) in dims {bad}: lower="
            f"{bounds[0, bad].tolist()}, upper={bounds[1, bad].tolist()}; row 0 must hold "
            "the lower bounds and row 1 the upper bounds."
        )
    return bounds


def check_inside_bounds(
    bounds: Tensor, model_bounds: Tensor, *, name: str = "psi_bounds", within: str | None = None
) -> None:
    """A ConfigError unless the `2 x 6` control ``bounds`` lie inside the cost model's
    ``model_bounds`` (to 1e-6 of its range): outside them, the model only extrapolates.

    ``name`` names ``bounds`` in the error, and ``within`` names ``model_bounds`` (None:
    the cost model's, where a caller may also pass None to use them)."""
    model_bounds = model_bounds.to(bounds)
    tol = 1e-6 * (model_bounds[1] - model_bounds[0])
    out = ((bounds[0] < model_bounds[0] - tol) | (bounds[1] > model_bounds[1] + tol)).nonzero().flatten()
    if out.numel():
        where = within or "the cost model's psi_bounds"
        fix = (
            "Pass bounds inside the cost model's (e.g. one object's box), or None to use them."
            if within is None
            else f"Pass bounds inside {within}, or widen those."
        )
        raise ConfigError(
            f"{name} (lower={bounds[0].tolist()}, upper={bounds[1].tolist()}) extend outside "
            f"{where} (lower={model_bounds[0].tolist()}, upper={model_bounds[1].tolist()}) in dims "
            f"{out.tolist()}; the model is not trained there, so its predictions would be "
            f"extrapolation. {fix}"
        )


def latent_bounds(latents: Tensor, *, margin: float = 0.1) -> Tensor:
    r"""Bounds of a set of latents, widened by a margin.

    Args:
        latents: A `n x k` tensor of latents, e.g. the shape space's training latents.
        margin: Added on each side, as a fraction of each dim's range. A dim whose range
            is zero, or only rounding noise (at most ``1e-10 * (1 + max|latent|)``), gets
            a half-width of 1.

    Returns:
        A `2 x k` float64 tensor: row 0 the lower bounds, row 1 the upper bounds.
    """
    latents = torch.as_tensor(latents, dtype=DTYPE, device="cpu")
    if latents.dim() != 2 or latents.shape[0] == 0:
        raise InputDataError(
            f"latents must have shape `n x k` with n >= 1; got {tuple(latents.shape)}."
        )
    if not torch.isfinite(latents).all():
        raise InputDataError("latents contain NaN or inf; encode the shapes again.")
    lo, hi = latents.min(0).values, latents.max(0).values
    width = hi - lo
    scale = torch.maximum(lo.abs(), hi.abs())
    constant = width <= _ZERO_WIDTH_ATOL + _ZERO_WIDTH_RTOL * scale
    pad = torch.where(constant, torch.ones_like(width), margin * width)
    return torch.stack([lo - pad, hi + pad])


def build_kernel(name: KernelName, *, dim_theta: int, control_nu: float = 2.5) -> Kernel:
    r"""Build one of the named kernels over GP inputs `n x (k + 6)`.

    Args:
        name: ``"product"``, ``"shared"`` or ``"rbf"`` (see the module docstring).
        dim_theta: ``k``, the latent dimension; the psi dims follow the theta dims.
        control_nu: The Matern smoothness of the control factors
            (:attr:`CostModelConfig.control_nu`).

    Returns:
        A GPyTorch kernel, in float64.
    """
    if name not in _KERNELS:
        raise ConfigError(f"kernel={name!r} is unknown; use one of {list(_KERNELS)}.")
    d = dim_theta + PSI_DIM
    if name == "rbf":
        return get_covar_module_with_dim_scaled_prior(ard_num_dims=d).to(DTYPE)
    _check_control_nu(control_nu)

    def control_kernel() -> Kernel:
        control = get_covar_module_with_dim_scaled_prior(
            ard_num_dims=PSI_DIM, use_rbf_kernel=False, active_dims=list(range(dim_theta, d))
        )
        control.nu = control_nu
        return control

    shape = get_covar_module_with_dim_scaled_prior(
        ard_num_dims=dim_theta, use_rbf_kernel=False, active_dims=list(range(dim_theta))
    )
    specific = ScaleKernel(shape * control_kernel())
    if name == "product":
        return specific.to(DTYPE)
    # "shared": a control kernel common to every shape plus the shape-specific product
    return (ScaleKernel(control_kernel()) + specific).to(DTYPE)


def _inputs(theta: Tensor, psi: Tensor) -> Tensor:
    """Concatenate broadcast ``theta`` (`... x k`) and ``psi`` (`... x 6`)."""
    theta = torch.as_tensor(theta, dtype=DTYPE, device="cpu")  # (latents of a shape space on CUDA too)
    psi = torch.as_tensor(psi, dtype=DTYPE, device="cpu")
    if psi.dim() == 0 or psi.shape[-1] != PSI_DIM:
        raise InputDataError(f"psi must have shape `batch_shape x 6`; got {tuple(psi.shape)}.")
    if theta.dim() == 0:
        raise InputDataError("theta must have shape `batch_shape x k`; got a scalar.")
    try:
        batch = torch.broadcast_shapes(theta.shape[:-1], psi.shape[:-1])
    except RuntimeError as exc:
        raise InputDataError(
            f"theta {tuple(theta.shape)} and psi {tuple(psi.shape)} do not broadcast: give one "
            "theta per control (`n x k` with `n x 6`) or one theta for all (`k` with `n x 6`)."
        ) from exc
    theta = theta.expand(*batch, theta.shape[-1])
    psi = psi.expand(*batch, PSI_DIM)
    return torch.cat([theta, psi], dim=-1)


def _marginal_posterior(model: SingleTaskGP, X: Tensor) -> tuple[Tensor, Tensor]:
    r"""The posterior mean and variance of the latent cost at each row of ``X`` (`n x d`,
    raw inputs), each `n`, in cost units.

    ``model.posterior(X)`` builds the joint `n x n` posterior covariance, of which a
    decision needs only the diagonal; on the SST policy's 4096 candidates that dense
    covariance is most of the time of a decision. This computes the same quantities
    from the same caches of GPyTorch's exact prediction strategy (``mean_cache``
    ``= (K + noise)^-1 (y - m)``, and ``covar_cache``, a root ``S`` with ``S S^T = (K +
    noise)^-1``), under BoTorch's posterior settings: the mean is ``m(x) + k(x, X)
    mean_cache`` and the variance ``k(x, x) - |k(x, X) S|^2``, untransformed by the
    model's outcome transform (the ``Standardize`` that :meth:`CostModel._build` gives
    every model). Means agree with ``model.posterior`` to the last bit in
    our checks, variances to about 1e-15 (the diagonal is summed in another order, and
    ``k(x, x)`` is evaluated at distance 0, where the joint covariance has distances of
    about 1e-8 from rounding); several times faster on 4096 controls
    (``scripts/bench_cost_model.py``). A model whose prediction strategy is not
    GPyTorch's default exact one (e.g. with an ``InducingPointKernel``) goes through
    ``model.posterior``.
    """
    with gpt_posterior_settings():
        if model.prediction_strategy is None:  # (built by the first eval-mode call)
            model.posterior(X[:1])
        strategy = model.prediction_strategy
        if type(strategy) is not DefaultPredictionStrategy:
            post = model.posterior(X)
            return post.mean.reshape(-1), post.variance.reshape(-1)
        Z = model.transform_inputs(X)
        cross = model.covar_module(Z, model.train_inputs[0]).to_dense()  # `n x n_train`
        mean = model.mean_module(Z) + cross @ strategy.mean_cache
        root = cross @ strategy.covar_cache
        variance = model.covar_module(Z, diag=True) - root.pow(2).sum(-1)
        mean, variance = model.outcome_transform.untransform(mean.unsqueeze(-1), variance.unsqueeze(-1))
    return mean.squeeze(-1), variance.squeeze(-1)


class PsiDirectionFeatures(InputTransform):
    r"""Replace ``p2`` of the GP inputs `... x (k + 6)` by the unit direction of ``p2 - p1``.

    The output keeps the layout ``(theta, p1, d)``, `... x (k + 6)`, with ``d`` on the
    unit sphere (``p2 - p1`` shorter than 1 micrometre gives a shorter ``d``, never a
    NaN). Differentiable, so acquisition optimisation still works in raw ``psi``.
    """

    def __init__(self) -> None:
        super().__init__()
        self.transform_on_train = True
        self.transform_on_eval = True
        self.transform_on_fantasize = True

    def transform(self, X: Tensor) -> Tensor:
        p1, p2 = X[..., -PSI_DIM:-3], X[..., -3:]
        v = p2 - p1
        d = v / (v.square().sum(-1, keepdim=True) + _DIRECTION_EPS**2).sqrt()
        return torch.cat([X[..., :-PSI_DIM], p1, d], dim=-1)


def feature_bounds(bounds: Tensor, psi_features: PsiFeatures) -> Tensor:
    """Bounds `2 x (k + 6)` of the kernel's inputs: ``bounds`` (theta, then psi) as they
    are for ``"points"``, and with ``[-1, 1]`` for the direction for ``"direction"``."""
    if psi_features == "points":
        return bounds
    out = bounds.clone()
    out[0, -3:], out[1, -3:] = -1.0, 1.0
    return out


class CostModel:
    r"""GP cost model ``C(theta, psi)`` with fixed normalisation bounds.

    Example:
        >>> model = CostModel(psi_bounds=env_psi_bounds, theta_bounds=latent_bounds(Z))
        >>> model.fit(theta, psi, cost)        # `n x k`, `n x 6`, `n`
        >>> mean, std = model.predict(theta_new, psi_candidates)   # `k`, `N x 6`

    Args:
        psi_bounds: A `2 x 6` tensor of control bounds (metric, from the env).
        theta_bounds: A `2 x k` tensor of latent bounds, e.g. :func:`latent_bounds` of
            the shape space's training latents. When None, they are derived from the
            theta of the first fit, with :attr:`CostModelConfig.theta_margin`, and then
            kept fixed.
        config: Settings; None means :class:`CostModelConfig` defaults.
        covar_module: A kernel over `n x (k + 6)` to use instead of the configured one.
            It is deep-copied for every fit. A model with a custom kernel saves, but
            :meth:`load` then needs the same kernel passed again.
        likelihood: A likelihood to use instead of BoTorch's default Gaussian
            likelihood (deep-copied for every fit).
    """

    def __init__(
        self,
        *,
        psi_bounds: Tensor,
        theta_bounds: Tensor | None = None,
        config: CostModelConfig | None = None,
        covar_module: Kernel | None = None,
        likelihood: Likelihood | None = None,
    ) -> None:
        self.config = config if config is not None else CostModelConfig()
        if not isinstance(self.config, CostModelConfig):
            raise TypeError(f"config must be a CostModelConfig; got {type(config).__name__}.")
        self.psi_bounds = _as_bounds(psi_bounds, dim=PSI_DIM, name="psi_bounds")
        self.theta_bounds = (
            None if theta_bounds is None else _as_bounds(theta_bounds, dim=None, name="theta_bounds")
        )
        self._covar_template = covar_module
        self._likelihood_template = likelihood
        self.model: SingleTaskGP | None = None
        self.train_X = torch.empty(0, 0, dtype=DTYPE)
        self.train_Y = torch.empty(0, dtype=DTYPE)
        #: GP inputs `m x (k + 6)` whose cost was NaN or inf, dropped from training.
        self.dropped_X = torch.empty(0, 0, dtype=DTYPE)
        self._all_X = torch.empty(0, 0, dtype=DTYPE)
        self._all_y = torch.empty(0, dtype=DTYPE)
        #: Number of fits that failed (the previous model was kept each time).
        self.fit_failures = 0
        #: Whether the latest call to :meth:`fit` optimised the hyperparameters.
        self.last_fit_ok = False
        #: Number of warm-started fits that ended predicting a constant and were fitted
        #: again from the default hyperparameters (:attr:`CostModelConfig.warm_start`).
        self.cold_refits = 0
        #: Whether the GP's hyperparameters were fitted on other data and the GP then
        #: conditioned on its training data by :meth:`condition` (False after a fit).
        #: None for a file saved before it was recorded.
        self.conditioned: bool | None = False
        #: Number of training points (finite costs) the GP's hyperparameters were
        #: optimised on: :attr:`num_data` after a successful :meth:`fit`, the fit's own
        #: count after :meth:`condition`, and 0 for the initial ones (a first fit that
        #: failed). None for a file saved before it was recorded.
        self.fitted_count: int | None = 0

    # ------------------------------------------------------------------ properties
    @property
    def dim_theta(self) -> int:
        """``k``, the latent dimension (known once bounds or data are set)."""
        if self.theta_bounds is None:
            raise NotFittedError("dim_theta is unknown until theta_bounds are set or fit is called.")
        return self.theta_bounds.shape[1]

    @property
    def bounds(self) -> Tensor:
        """A `2 x (k + 6)` tensor: theta bounds, then psi bounds."""
        if self.theta_bounds is None:
            raise NotFittedError("bounds are unknown until theta_bounds are set or fit is called.")
        return torch.cat([self.theta_bounds, self.psi_bounds], dim=1)

    @property
    def is_fitted(self) -> bool:
        """Whether a model is available for prediction."""
        return self.model is not None

    @property
    def all_count(self) -> int:
        """Number of executions given to the last fit, including dropped (non-finite) ones."""
        return self._all_X.shape[0]

    @property
    def all_data(self) -> tuple[Tensor, Tensor]:
        """``(X, cost)`` of every execution given to the last fit: `n x (k + 6)` and `n` (NaN kept)."""
        return self._all_X, self._all_y

    @property
    def num_data(self) -> int:
        """Number of training points (finite costs) of the current model."""
        return self.train_Y.shape[0]

    @property
    def psi_lengthscales(self) -> Tensor | None:
        """The fitted kernel's 6 ARD lengthscales of the control dims, in units of the psi
        box (inputs are normalised to it); None if unfitted, if the kernel is a custom one
        or if the kernel sees direction features rather than the control's points."""
        if self.model is None or self._covar_template is not None or self.config.psi_features != "points":
            return None
        covar = self.model.covar_module
        k = self.dim_theta
        if isinstance(covar, ControlShiftKernel):
            covar = covar.base_kernel  # (the lengthscales of the shifted control)
        if self.config.kernel == "rbf":
            return covar.lengthscale.detach().reshape(-1)[-PSI_DIM:].clone()
        if self.config.kernel == "shared":
            covar = covar.kernels[1]  # the shape-specific product
        control = next(  # the factor of the product kernel over the control dims
            kern for kern in covar.base_kernel.kernels if kern.active_dims.tolist() == list(range(k, k + PSI_DIM))
        )
        return control.lengthscale.detach().reshape(-1).clone()

    # ------------------------------------------------------------------ fitting
    def _check_data(self, theta: Tensor, psi: Tensor, cost: Tensor) -> tuple[Tensor, Tensor]:
        X = _inputs(theta, psi)
        cost = torch.as_tensor(cost, dtype=DTYPE, device="cpu").reshape(-1)
        n = cost.shape[0]
        shape = torch.as_tensor(theta).shape
        if self.theta_bounds is None and len(shape) == 1 and n > 1 and shape[0] == n:
            # one `k` latent for all n points, or n latents of one dim? (was read as the former)
            raise InputDataError(
                f"theta has shape ({n},), as many values as there are costs, and no theta_bounds fix k: give "
                f"`n x k` latents, e.g. theta.unsqueeze(-1) for {n} one-dim latents, or theta.expand({n}, -1) "
                f"for one {n}-dim latent shared by every point."
            )
        if X.dim() != 2 or X.shape[0] != cost.shape[0]:
            raise InputDataError(
                f"theta `n x k`, psi `n x 6` and cost `n` must agree in n; got inputs "
                f"{tuple(X.shape)} and cost {tuple(cost.shape)}."
            )
        if not torch.isfinite(X).all():
            raise InputDataError(
                "theta or psi contain NaN or inf; only costs may be non-finite (they are "
                "dropped). Check the shape encoding and the controls."
            )
        if self.theta_bounds is not None and X.shape[1] != self.theta_bounds.shape[1] + PSI_DIM:
            raise InputDataError(
                f"theta has {X.shape[1] - PSI_DIM} dims but theta_bounds has "
                f"{self.theta_bounds.shape[1]}; encode with the same shape space."
            )
        self._check_psi_near_bounds(X[:, -PSI_DIM:])
        return X, cost

    def _check_psi_near_bounds(self, psi: Tensor) -> None:
        """Refuse controls that lie more than the box's width outside :attr:`psi_bounds` in
        some coordinate: controls in other units than the bounds (centimetres lie 100 times
        farther), or normalised actions not mapped to metres, which the GP would fit far
        outside the box it normalises. Executed controls lie inside the env's box."""
        low, high = self.psi_bounds
        unit = (psi - low) / (high - low).clamp_min(1e-12)
        far = ((unit < -1.0) | (unit > 2.0)).any(-1).nonzero().flatten()
        if far.numel():
            i = int(far[0])
            raise InputDataError(
                f"psi row {i} {[round(v, 4) for v in psi[i].tolist()]}"
                + (f" (and {far.numel() - 1} more)" if far.numel() > 1 else "")
                + f" lies more than the box's width outside psi_bounds {[round(v, 4) for v in low.tolist()]} .. "
                f"{[round(v, 4) for v in high.tolist()]}: controls are metric, in metres in the object frame like "
                "the bounds; scale centimetres by 0.01 and map normalised actions to metres first."
            )

    def fit(self, theta: Tensor, psi: Tensor, cost: Tensor) -> CostModel:
        r"""Fit the GP to all of the given executions (replacing earlier data).

        NaN or inf costs (failed simulations) are dropped with a
        :class:`~sst_torch.errors.DroppedDataWarning` and kept in :attr:`dropped_X`.
        Duplicate points are fine. If the hyperparameter fit fails, the previous model
        is kept with its training data (or, on a first fit, the initial hyperparameters
        on the new data), all data is kept in :attr:`all_data` for the next fit,
        :attr:`fit_failures` grows and a :class:`~sst_torch.errors.ModelFitWarning` is
        issued.

        Args:
            theta: A `n x k` tensor of latents (or `k`, broadcast over n).
            psi: A `n x 6` tensor of metric controls.
            cost: A `n` tensor of costs.

        Returns:
            ``self``.

        Raises:
            InputDataError: If there are no finite costs, the shapes disagree, or a
                control lies more than the box's width outside :attr:`psi_bounds` (other
                units than the bounds'; also refused by :meth:`update` and
                :meth:`condition`, before anything is recorded).
        """
        X, cost = self._take_data(theta, psi, cost)
        model = self._build(X, cost)
        warm = self.config.warm_start and self.model is not None
        if warm:
            _copy_hyperparameters(self.model, model)
            self._pin_mean(model)
        try:
            self._optimise(model)
            if warm and _predicts_constant(model, X, cost):
                model = self._refit_cold(X, cost, model)
        except _FIT_ERRORS as exc:
            self.fit_failures += 1
            self.last_fit_ok = False
            kept = "the previous model" if self.model is not None else "the initial hyperparameters"
            warnings.warn(
                f"Fitting the cost model on {X.shape[0]} points failed ({exc!r}); keeping "
                f"{kept} and all data. Check for extreme costs or use kernel='rbf'.",
                ModelFitWarning,
                stacklevel=2,
            )
            if self.model is None:
                model.load_state_dict(self._build(X, cost).state_dict())
                self.model = model.eval()
                self.train_X, self.train_Y = X, cost
                self.conditioned, self.fitted_count = False, 0
            # (otherwise train_X and train_Y stay the kept model's; all_data has everything)
            return self
        self.model = model.eval()
        self.train_X, self.train_Y = X, cost
        self.last_fit_ok = True
        self.conditioned, self.fitted_count = False, X.shape[0]
        return self

    def condition(self, theta: Tensor, psi: Tensor, cost: Tensor) -> CostModel:
        r"""Condition the GP on the given executions (replacing earlier data), keeping
        its hyperparameters: the posterior of the fitted kernel, likelihood and mean on
        the new data, with no hyperparameter fit.

        A few executions added to a large collection (an adaptation's trials) then move
        the posterior near them but leave the kernel's lengthscales as the collection
        fitted them, where a refit on a few new points can move them a lot. The
        outcome transform is refitted to the costs (``Standardize``), so the
        hyperparameters act on the new data's standardised costs, as in a warm-started
        :meth:`fit`. Failed (NaN or inf) costs are dropped as in :meth:`fit`;
        :attr:`last_fit_ok` and :attr:`fit_failures` are left as they were. Where the
        last fit failed, the hyperparameters kept are the ones it fell back to (an
        earlier fit's, or the initial ones), with a ``ModelFitWarning``.

        Args:
            theta: A `n x k` tensor of latents (or `k`, broadcast over n).
            psi: A `n x 6` tensor of metric controls.
            cost: A `n` tensor of costs.

        Returns:
            ``self``.

        Raises:
            NotFittedError: If the model has not been fitted (there are no
                hyperparameters to keep): call :meth:`fit` first.
            InputDataError: As :meth:`fit`.
        """
        if self.model is None:
            raise NotFittedError("condition keeps the fitted hyperparameters, and this model has none; call fit first.")
        if not self.last_fit_ok:
            warnings.warn(
                "The last fit of this cost model failed, so condition keeps the hyperparameters it fell back to "
                "(an earlier fit's, or the initial ones); fit it again first to condition on fitted ones.",
                ModelFitWarning,
                stacklevel=2,
            )
        X, cost = self._take_data(theta, psi, cost)
        model = self._build(X, cost)
        for part in ("covar_module", "likelihood", "mean_module"):
            getattr(model, part).load_state_dict(getattr(self.model, part).state_dict())
        self._pin_mean(model)
        self.model = model.eval()
        self.train_X, self.train_Y = X, cost
        self.conditioned = True  # (fitted_count stays the fit's)
        return self

    def _take_data(self, theta: Tensor, psi: Tensor, cost: Tensor) -> tuple[Tensor, Tensor]:
        """Check the executions, record them all (:attr:`all_data`, :attr:`dropped_X`),
        warn of the non-finite costs and return the finite ones' inputs and costs."""
        X, cost = self._check_data(theta, psi, cost)
        finite = torch.isfinite(cost)
        if not finite.all():
            bad = (~finite).nonzero().flatten().tolist()
            warnings.warn(
                f"Dropped {len(bad)} of {cost.shape[0]} points with NaN or inf cost "
                f"(indices {bad[:10]}{'...' if len(bad) > 10 else ''}): failed simulations "
                "(or, in Dataset.model_cost, ones flagged anomalous before any valid execution).",
                DroppedDataWarning,
                stacklevel=3,  # (the caller of fit or condition)
            )
        if not finite.any():
            raise InputDataError(
                f"The cost model needs at least one point with a finite cost; got none of "
                f"{cost.shape[0]}. Collect demonstrations or executions first."
            )
        self._all_X, self._all_y = X, cost
        self.dropped_X = X[~finite]
        X, cost = X[finite], cost[finite]
        if self.theta_bounds is None:
            self.theta_bounds = latent_bounds(X[:, :-PSI_DIM], margin=self.config.theta_margin)
        return X, cost

    def update(self, theta: Tensor, psi: Tensor, cost: Tensor) -> CostModel:
        r"""Add executions to the training data and refit on all of it.

        Args:
            theta: A `n x k` tensor of latents (or `k`).
            psi: A `n x 6` tensor of metric controls.
            cost: A `n` tensor of costs (non-finite ones are dropped).

        Returns:
            ``self``.
        """
        X, cost = self._check_data(theta, psi, cost)
        if self._all_X.numel():
            X, cost = torch.cat([self._all_X, X]), torch.cat([self._all_y, cost])
        k = X.shape[1] - PSI_DIM
        return self.fit(X[:, :k], X[:, k:], cost)

    def _optimise(self, model: SingleTaskGP) -> None:
        """Fit ``model``'s hyperparameters in place (MAP, :func:`fit_gpytorch_mll`)."""
        mll = ExactMarginalLogLikelihood(model.likelihood, model)
        with warnings.catch_warnings(), torch.random.fork_rng():
            warnings.simplefilter("ignore", category=UserWarning)
            torch.manual_seed(_FIT_SEED + model.train_targets.shape[-1])  # retries sample the priors
            fit_gpytorch_mll(mll, max_attempts=self.config.max_fit_attempts)

    def _refit_cold(self, X: Tensor, y: Tensor, warm: SingleTaskGP) -> SingleTaskGP:
        """A warm-started fit that ended predicting a constant, fitted again from the
        default hyperparameters; the one with the higher objective is returned.

        A warm start can trap the search: once the output scale has gone to zero, the
        lengthscales get no gradient from the data, and every later warm-started fit
        starts (and so ends) there, whatever the new data say. (In one 204-point scooping
        collection the chain ended at an objective of -1.58 predicting a constant, where
        a cold fit on the same data reached -1.46 and a model that varies.)
        """
        self.cold_refits += 1
        cold = self._build(X, y)
        try:
            self._optimise(cold)
        except _FIT_ERRORS:
            return warm
        return cold if _objective(cold) > _objective(warm) else warm

    def _build(self, X: Tensor, y: Tensor) -> SingleTaskGP:
        k = X.shape[1] - PSI_DIM
        if self._covar_template is not None:
            covar = copy.deepcopy(self._covar_template)
        else:
            covar = build_kernel(self.config.kernel, dim_theta=k, control_nu=self.config.control_nu)
            if self.config.control_shift:
                covar = ControlShiftKernel(covar, dim_theta=k, dim_psi=PSI_DIM).to(DTYPE)
        likelihood = (
            copy.deepcopy(self._likelihood_template) if self._likelihood_template is not None else None
        )
        features = self.config.psi_features
        transform = Normalize(d=X.shape[1], bounds=feature_bounds(self.bounds, features))
        if features == "direction":
            transform = ChainedInputTransform(features=PsiDirectionFeatures(), normalize=transform)
        model = SingleTaskGP(
            X,
            y.unsqueeze(-1),
            likelihood=likelihood,
            covar_module=covar,
            input_transform=transform,
            outcome_transform=Standardize(m=1),
        ).to(DTYPE)
        self._pin_mean(model)
        if isinstance(model.covar_module, ControlShiftKernel) and self._covar_template is None:
            with torch.no_grad():  # (the fit starts from each object's best control on its latent)
                Z = model.input_transform.transform(X)
                model.covar_module.shift.copy_(initial_shift(Z, y, dim_theta=k))
        return model

    def _pin_mean(self, model: SingleTaskGP) -> None:
        """With ``prior_mean="worst"``, fix the constant mean at the highest (standardised) cost."""
        if self.config.prior_mean == "worst":
            model.mean_module.constant = model.train_targets.max()
            model.mean_module.raw_constant.requires_grad_(False)

    # ------------------------------------------------------------------ prediction
    def predict(self, theta: Tensor, psi: Tensor) -> tuple[Tensor, Tensor]:
        r"""Posterior mean and standard deviation of the cost (latent f, no noise).

        Differentiable with respect to ``theta`` and ``psi``.

        Args:
            theta: A `batch_shape x k` tensor of latents (broadcast against psi).
            psi: A `batch_shape x 6` tensor of metric controls.

        Returns:
            ``(mean, std)``, each a `batch_shape` tensor in cost units.

        Raises:
            InputDataError: If theta has the wrong size, or theta or psi is not finite.
        """
        if self.model is None:
            raise NotFittedError("The cost model is not fitted; call fit(theta, psi, cost) first.")
        X = _inputs(theta, psi)
        if X.shape[-1] != self.bounds.shape[1]:
            raise InputDataError(
                f"theta has {X.shape[-1] - PSI_DIM} dims; this model expects {self.dim_theta}."
            )
        if not torch.isfinite(X).all():
            rows = X.detach().reshape(-1, X.shape[-1])
            row = rows[~torch.isfinite(rows).all(-1)][0]
            theta_ok = bool(torch.isfinite(row[:-PSI_DIM]).all())
            name, value = ("psi", row[-PSI_DIM:]) if theta_ok else ("theta", row[:-PSI_DIM])
            raise InputDataError(
                f"{name} contains NaN or inf ({value.tolist()}), which gives a NaN prediction; "
                "check the shape encoding (theta) or the controls (psi)."
            )
        batch = X.shape[:-1]
        mean, variance = _marginal_posterior(self.model, X.reshape(-1, X.shape[-1]))
        return mean.reshape(batch), variance.clamp_min(0).sqrt().reshape(batch)

    # ------------------------------------------------------------------ persistence
    def state(self) -> dict[str, object]:
        """Everything :meth:`from_state` needs, as tensors and plain values."""
        if self.model is None:
            raise NotFittedError("Only a fitted cost model can be saved; call fit first.")
        return {
            "format": _FORMAT,
            "config": asdict(self.config),
            "custom_kernel": self._covar_template is not None,
            "custom_likelihood": self._likelihood_template is not None,
            "theta_bounds": self.theta_bounds,
            "psi_bounds": self.psi_bounds,
            "train_X": self.train_X,
            "train_Y": self.train_Y,
            "all_X": self._all_X,
            "all_y": self._all_y,
            "fit_failures": self.fit_failures,
            "last_fit_ok": self.last_fit_ok,
            "cold_refits": self.cold_refits,
            "conditioned": self.conditioned,
            "fitted_count": self.fitted_count,
            "model_state": self.model.state_dict(),
        }

    @classmethod
    def from_state(
        cls,
        state: dict[str, object],
        *,
        covar_module: Kernel | None = None,
        likelihood: Likelihood | None = None,
    ) -> CostModel:
        """Rebuild a model saved by :meth:`state` (no refit: same predictions)."""
        if not isinstance(state, dict) or state.get("format") != _FORMAT:
            raise InputDataError(f"Not a saved CostModel (expected format {_FORMAT!r}).")
        missing = sorted(_STATE_KEYS - state.keys())
        if missing:
            raise InputDataError(f"The saved cost model is damaged (it lacks {missing}); save it again.")
        configured = {"kernel": f"kernel={state['config'].get('kernel')!r}",
                      "likelihood": "SingleTaskGP's Gaussian one"}
        for custom, given, what, argument in ((state["custom_kernel"], covar_module, "kernel", "covar_module"),
                                              (state["custom_likelihood"], likelihood, "likelihood", "likelihood")):
            if custom and given is None:
                raise InputDataError(
                    f"This cost model was saved with a custom {what}; pass the same {argument} to load it."
                )
            if given is not None and not custom:
                raise InputDataError(
                    f"This cost model was saved with its configured {what} ({configured[what]}), not a custom one; "
                    f"load it without {argument}."
                )
        config = dict(state["config"])
        unknown = sorted(set(config) - {f.name for f in fields(CostModelConfig)})
        if unknown:
            raise InputDataError(
                f"The saved cost model has settings {unknown} that this version of sst_torch does not know; load it "
                "with the version that saved it, or fit the model again from its dataset."
            )
        out = cls(
            psi_bounds=state["psi_bounds"],
            theta_bounds=state["theta_bounds"],
            config=CostModelConfig(**config),
            covar_module=covar_module,
            likelihood=likelihood,
        )
        out.train_X, out.train_Y = state["train_X"], state["train_Y"]
        out._all_X, out._all_y = state["all_X"], state["all_y"]
        out.dropped_X = out._all_X[~torch.isfinite(out._all_y)]
        out.fit_failures = int(state["fit_failures"])
        model = out._build(out.train_X, out.train_Y)
        try:
            model.load_state_dict(state["model_state"])
        except RuntimeError as exc:  # (a custom kernel or likelihood of another structure)
            raise InputDataError(
                "The saved GP's parameters do not fit the model rebuilt from its settings: pass the covar_module "
                f"and likelihood it was saved with ({str(exc).splitlines()[0]})."
            ) from None
        out.model = model.eval()
        out.last_fit_ok = bool(state.get("last_fit_ok", True))
        out.cold_refits = int(state.get("cold_refits", 0))  # (files saved before it was recorded: 0)
        # (None for a file saved before they were recorded: it may hold a conditioned GP)
        conditioned, count = state.get("conditioned"), state.get("fitted_count")
        out.conditioned = None if conditioned is None else bool(conditioned)
        out.fitted_count = None if count is None else int(count)
        return out

    def save(self, path: str | PathLike[str]) -> None:
        """Save training data, state dict and configuration to one file (atomically)."""
        from sst_torch.atomic import atomic_torch_save

        atomic_torch_save(self.state(), Path(path))

    @classmethod
    def load(
        cls,
        path: str | PathLike[str],
        *,
        covar_module: Kernel | None = None,
        likelihood: Likelihood | None = None,
    ) -> CostModel:
        """Load a model saved by :meth:`save` (uses ``torch.load(weights_only=True)``, on the CPU)."""
        from sst_torch.atomic import load_torch_file

        state = load_torch_file(path, what="a saved cost model", writer="CostModel.save")
        if not isinstance(state, dict) or state.get("format") != _FORMAT:
            raise InputDataError(
                f"{path} is not a saved CostModel (expected format {_FORMAT!r}); load it with the class that "
                "saved it (e.g. ShapeSpace.load or Dataset.load)."
            )
        return cls.from_state(state, covar_module=covar_module, likelihood=likelihood)


#: The keys of :meth:`CostModel.state` that :meth:`CostModel.from_state` cannot do without
#: (the others came later, and files saved before them load with their defaults).
_STATE_KEYS = frozenset({
    "config", "custom_kernel", "custom_likelihood", "theta_bounds", "psi_bounds", "train_X", "train_Y", "all_X",
    "all_y", "fit_failures", "model_state",
})


def _objective(model: SingleTaskGP) -> float:
    """The MAP objective :func:`fit_gpytorch_mll` maximises (the marginal log likelihood
    per point plus the priors' log densities), at the model's current hyperparameters
    (the model is returned to eval mode)."""
    mll = ExactMarginalLogLikelihood(model.likelihood, model)
    model.train()
    with torch.no_grad():
        value = float(mll(model(*model.train_inputs), model.train_targets))
    model.eval()
    return value


def _predicts_constant(model: SingleTaskGP, X: Tensor, y: Tensor) -> bool:
    """Whether the fitted posterior mean is flat over the training inputs ``X`` (raw, not
    normalised) with costs ``y``: its spread is
    below ``_CONSTANT_SPREAD`` of the training costs' (a collapsed fit, e.g. an output
    scale of zero). Costs that are all equal predict a constant rightly: False."""
    model.eval()
    with torch.no_grad():
        mean = model.posterior(X).mean.reshape(-1)
    spread = float(y.std()) if y.numel() > 1 else 0.0
    return spread > 0 and float(mean.std()) < _CONSTANT_SPREAD * spread


def _copy_hyperparameters(source: SingleTaskGP, target: SingleTaskGP) -> None:
    """Copy the kernel, likelihood and mean hyperparameters of ``source`` into ``target``."""
    parts = ("covar_module", "likelihood", "mean_module")
    states = [getattr(source, p).state_dict() for p in parts]
    backup = [getattr(target, p).state_dict() for p in parts]
    try:
        for part, state in zip(parts, states):
            getattr(target, part).load_state_dict(state)
    except (RuntimeError, KeyError):  # another kernel or latent size: start from defaults
        for part, state in zip(parts, backup):
            getattr(target, part).load_state_dict(state)


def compare_kernels(
    theta: Tensor,
    psi: Tensor,
    cost: Tensor,
    *,
    psi_bounds: Tensor,
    kernels: tuple[KernelName, ...] = _KERNELS,
    n_folds: int = 5,
    group: Tensor | None = None,
    seed: int = 0,
    psi_features: PsiFeatures = "points",
    configs: Mapping[str, CostModelConfig] | None = None,
) -> dict[str, dict[str, float]]:
    r"""Compare kernels by cross-validation on held-out data.

    Args:
        theta: A `n x k` tensor of latents.
        psi: A `n x 6` tensor of controls.
        cost: A `n` tensor of costs (finite).
        psi_bounds: A `2 x 6` tensor of control bounds.
        kernels: Names of the kernels to compare.
        n_folds: Number of folds (random folds, or one fold per group when ``group``
            is given: leave-one-object-out).
        group: Optional `n` integer tensor, e.g. the object index of each point.
        seed: Seed of the random fold assignment.
        psi_features: :attr:`CostModelConfig.psi_features` of every model compared.
        configs: Named model settings to compare instead of ``kernels`` (e.g. kernels
            with another :attr:`CostModelConfig.control_nu`); ``psi_features`` is then
            each config's own.

    Returns:
        For each kernel (or each name of ``configs``): ``rmse``, ``nlpd`` (mean negative log predictive density, with
        the fitted noise) and ``spearman`` of the held-out predictions, and ``failed_folds``, the number of folds
        whose hyperparameter fit failed. Such a fold is scored with the initial hyperparameters (what
        :meth:`CostModel.fit` keeps on a first fit), and a :class:`~sst_torch.errors.ModelFitWarning` names the
        setting and the count.
    """
    X = _inputs(theta, psi)
    cost = torch.as_tensor(cost, dtype=DTYPE).reshape(-1)
    if not torch.isfinite(cost).all():
        bad = (~torch.isfinite(cost)).nonzero().flatten().tolist()
        raise InputDataError(
            f"compare_kernels needs finite costs; got NaN or inf at indices {bad[:10]}. Leave "
            "those rows out (e.g. keep = torch.isfinite(Dataset.model_cost))."
        )
    k = X.shape[1] - PSI_DIM
    n = X.shape[0]
    if group is None:
        if isinstance(n_folds, bool) or not isinstance(n_folds, int) or not 2 <= n_folds <= n:
            raise ConfigError(f"n_folds must be an integer in [2, n={n}] (each fold is held out once); got {n_folds!r}.")
        gen = torch.Generator().manual_seed(seed)
        folds = torch.randperm(n, generator=gen) % n_folds
    else:
        group = torch.as_tensor(group)
        if group.shape != (n,) or group.is_floating_point() or group.is_complex():
            raise InputDataError(
                f"group must be a `n` integer tensor (n={n}, one group index per row of X, e.g. the object's index); "
                f"got {group.dtype} of shape {tuple(group.shape)}."
            )
        folds = torch.unique(group, return_inverse=True)[1]
        if int(folds.max()) < 1:
            raise ConfigError("group must hold at least 2 distinct groups (each is held out once); got 1.")
    if configs is None:
        configs = {name: CostModelConfig(kernel=name, psi_features=psi_features) for name in kernels}
    out: dict[str, dict[str, float]] = {}
    for name, config in configs.items():
        mus, sds, noises, ys, failed = [], [], [], [], 0
        tb = latent_bounds(X[:, :k], margin=config.theta_margin)  # (one box per config, shared by its folds)
        for f in folds.unique():
            test = folds == f
            m = CostModel(psi_bounds=psi_bounds, theta_bounds=tb, config=config)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ModelFitWarning)
                m.fit(X[~test, :k], X[~test, k:], cost[~test])
            failed += not m.last_fit_ok
            with torch.no_grad():
                mu, sd = m.predict(X[test, :k], X[test, k:])
                noise = m.model.likelihood.noise.reshape(()) * m.model.outcome_transform.stdvs.reshape(()) ** 2
            mus.append(mu)
            sds.append(sd)
            noises.append(noise.expand_as(mu))
            ys.append(cost[test])
        mu, sd, noise, y = map(torch.cat, (mus, sds, noises, ys))
        var = sd**2 + noise
        nlpd = 0.5 * (torch.log(2 * math.pi * var) + (y - mu) ** 2 / var)
        out[name] = {
            "rmse": float(((y - mu) ** 2).mean().sqrt()),
            "nlpd": float(nlpd.mean()),
            "spearman": spearman(mu, y),
            "failed_folds": failed,
        }
        if failed:
            warnings.warn(
                f"compare_kernels: the hyperparameter fit of {name!r} failed on {failed} of "
                f"{len(mus)} folds; those folds are scored with the initial hyperparameters, "
                "so its figures understate what the setting can do.",
                ModelFitWarning,
                stacklevel=2,
            )
    return out


def spearman(a: Tensor, b: Tensor) -> float:
    r"""Spearman rank correlation of two `n` tensors (average ranks for ties; NaN when
    either is constant).

    Raises:
        InputDataError: If the sizes differ or are below 2, or a value is NaN or inf
            (ranks of NaN are meaningless; drop those pairs first).
    """
    a = torch.as_tensor(a, dtype=DTYPE).reshape(-1)
    b = torch.as_tensor(b, dtype=DTYPE).reshape(-1)
    if a.shape != b.shape or a.numel() < 2:
        raise InputDataError(f"spearman needs two tensors of the same size >= 2; got {a.shape}, {b.shape}.")
    for name, x in (("a", a), ("b", b)):
        if not torch.isfinite(x).all():
            bad = (~torch.isfinite(x)).nonzero().flatten().tolist()
            raise InputDataError(
                f"spearman got NaN or inf in {name} at indices {bad[:10]}; drop those pairs first "
                "(e.g. keep = torch.isfinite(a) & torch.isfinite(b))."
            )

    def rank(x: Tensor) -> Tensor:
        order = x.argsort()
        r = torch.empty_like(x)
        r[order] = torch.arange(x.numel(), dtype=DTYPE)
        # average the ranks of ties
        uniq, inv = torch.unique(x, return_inverse=True)
        sums = torch.zeros(uniq.numel(), dtype=DTYPE).index_add_(0, inv, r)
        counts = torch.zeros(uniq.numel(), dtype=DTYPE).index_add_(0, inv, torch.ones_like(r))
        return (sums / counts)[inv]

    ra, rb = rank(a), rank(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    denom = (ra.norm() * rb.norm()).item()
    return float((ra * rb).sum() / denom) if denom > 0 else float("nan")
