"""The Regress (R) ablation: a GP regression from shape straight to control.

Use :class:`RegressPolicy` to show why SST learns a cost rather than a policy: it fits
one BoTorch GP per control dimension from the latent ``theta`` of the policy objects to
one demonstration each (for cups, a left or a right pour picked at random per object),
then predicts ``psi`` for a new shape. With two distinct modes the regression averages
them, which is the failure the paper reports.
"""

from __future__ import annotations

import warnings

import torch
from botorch.exceptions.warnings import InputDataWarning
from botorch.fit import fit_gpytorch_mll
from botorch.models import SingleTaskGP
from botorch.models.transforms import Normalize, Standardize
from gpytorch.mlls import ExactMarginalLogLikelihood
from torch import Tensor

from sst_torch.config_values import check_type
from sst_torch.cost_model import _FIT_ERRORS, _FIT_SEED, PSI_DIM, latent_bounds
from sst_torch.errors import InputDataError, ModelFitWarning
from sst_torch.policies.base import Policy, check_shape_space
from sst_torch.policies.sst import _as_latent
from sst_torch.shape_space import LatentFitConfig, ShapeSpace

__all__ = ["RegressPolicy", "pick_demonstrations"]

DTYPE = torch.float64


def pick_demonstrations(demos: list[Tensor], *, seed: int) -> Tensor:
    r"""One demonstration per object, picked uniformly at random (seeded).

    Args:
        demos: For each object, a `d_i x 6` tensor of demonstrations.
        seed: The seed of the picks.

    Returns:
        A `n x 6` tensor.
    """
    gen = torch.Generator().manual_seed(seed)
    rows = []
    for i, d in enumerate(demos):
        d = torch.as_tensor(d, dtype=DTYPE)
        d = d.reshape(1, -1) if d.dim() == 1 else d
        if d.dim() != 2 or d.shape[-1] != PSI_DIM:
            raise InputDataError(
                f"the demonstrations of object {i} must be a `d_i x 6` tensor (or one `6` control); got shape "
                f"{tuple(d.shape)}. Stack each object's controls as rows."
            )
        if d.shape[0] == 0:
            raise InputDataError(f"object {i} has no demonstrations")
        rows.append(d[torch.randint(d.shape[0], (1,), generator=gen).item()])
    return torch.stack(rows)


class RegressPolicy(Policy):
    r"""``psi = GP(theta)``: regression from the latent to the demonstrated control.

    Args:
        shape_space: The fitted shape space that encodes clouds.
        theta: A `n x k` tensor of the policy objects' latents in ``shape_space``
            (n >= 1, k its ``n_components``).
        psi: A `n x 6` tensor of one demonstration per object.
        latent_fit: Settings of the latent fit for partial clouds.
    """

    name = "R"

    def __init__(
        self,
        *,
        shape_space: ShapeSpace,
        theta: Tensor,
        psi: Tensor,
        latent_fit: LatentFitConfig | None = None,
    ) -> None:
        check_shape_space(shape_space)
        if latent_fit is not None:
            check_type(latent_fit, LatentFitConfig, "latent_fit", fix="pass LatentFitConfig(**d) for a dict d")
        theta = torch.as_tensor(theta, dtype=DTYPE, device="cpu")  # (the regression GP lives on the CPU)
        psi = torch.as_tensor(psi, dtype=DTYPE, device="cpu")
        if theta.dim() != 2 or psi.shape != (theta.shape[0], PSI_DIM) or theta.shape[0] < 1:
            raise InputDataError(
                f"theta must be `n x k` and psi `n x 6` with n >= 1; got {tuple(theta.shape)} "
                f"and {tuple(psi.shape)}"
            )
        if not (torch.isfinite(theta).all() and torch.isfinite(psi).all()):
            raise InputDataError("theta or psi contain NaN or inf")
        if theta.shape[1] != shape_space.n_components:
            raise InputDataError(
                f"theta has k={theta.shape[1]} but the shape space has k={shape_space.n_components}; "
                "pass the policy objects' latents in this shape space (its training_latents)."
            )
        self.shape_space = shape_space
        self.latent_fit = latent_fit if latent_fit is not None else LatentFitConfig()
        self.theta, self.psi = theta, psi
        bounds = latent_bounds(theta)
        with warnings.catch_warnings():
            # A control coordinate that every demonstration shares (a scoop's y on the
            # spatula's mid-plane) standardises to a constant column, which BoTorch's
            # check reports as "not standardized"; the GP then predicts that constant.
            warnings.simplefilter("ignore", category=InputDataWarning)
            self.model = SingleTaskGP(
                theta,
                psi,
                input_transform=Normalize(d=theta.shape[1], bounds=bounds),
                outcome_transform=Standardize(m=PSI_DIM),
            )
        mll = ExactMarginalLogLikelihood(self.model.likelihood, self.model)
        try:
            with warnings.catch_warnings(), torch.random.fork_rng():
                warnings.simplefilter("ignore", category=UserWarning)
                torch.manual_seed(_FIT_SEED + theta.shape[0])  # retries sample the priors
                fit_gpytorch_mll(mll)
        except _FIT_ERRORS as exc:
            # With a handful of points the fit may fail; the GP then keeps its prior
            # hyperparameters, which is the honest small-data regression.
            warnings.warn(
                f"Fitting the Regress GP on {theta.shape[0]} demonstrations failed ({exc!r}); "
                "keeping its initial hyperparameters (a smoother regression); more policy "
                "objects make the fit better posed.",
                ModelFitWarning,
                stacklevel=2,
            )
        self.model.eval()

    def act_latent(self, theta: Tensor) -> Tensor:
        r"""The predicted control for a `k` latent: a `6` float64 tensor."""
        theta = _as_latent(theta, k=self.theta.shape[1]).reshape(1, -1).to(self.theta.device)
        with torch.no_grad():
            return self.model.posterior(theta).mean.reshape(PSI_DIM)

    def act(self, cloud: Tensor, *, partial: bool = False) -> Tensor:
        cloud = torch.as_tensor(cloud)
        if cloud.dim() != 2:
            raise InputDataError(f"cloud must be one `n x 3` cloud; got shape {tuple(cloud.shape)}.")
        theta = self.shape_space.encode(
            cloud.to(self.shape_space.canonical.dtype), partial=partial, fit=self.latent_fit
        )
        return self.act_latent(theta)
