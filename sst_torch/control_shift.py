r"""A kernel that sees the control relative to a linear function of the shape.

Use it (through ``CostModelConfig(control_shift=True)``) when the controls that work
move with the shape, as the demonstrations' controls do from one object to the next.

A stationary kernel over GP inputs ``(theta, psi)`` compares two controls at the same
``psi`` coordinates, whatever the shapes. So a low-cost region of the controls (a good
pour, a scoop) is either tied to the same ``psi`` for every shape, or, where the shape
lengthscales are short, forgotten away from the training shapes: at a new shape the
prediction reverts to the prior mean at every control. :class:`ControlShiftKernel`
evaluates its base kernel at ``(theta, psi - A theta)`` instead, with the `6 x k` matrix
``A`` a hyperparameter fitted with the others (marginal likelihood), so the region may
slide with the shape and the GP can carry it to a new shape.

The shift acts on the kernel's inputs after the model's input transform (normalised to
the unit box), and a constant offset of ``psi`` does not change a stationary kernel, so
no intercept is needed. :func:`initial_shift` gives the fit its starting point: the
least-squares map from each object's latent to its best control.

On the project's two skills it measured worse than the plain kernel, so it is off by
default (:attr:`~sst_torch.cost_model.CostModelConfig.control_shift` gives the figures):
there, four policy objects are too few to fit the map, and their good controls do not
move linearly with the latent.
"""

from __future__ import annotations

import torch
from gpytorch.kernels import Kernel
from torch import Tensor

__all__ = ["ControlShiftKernel", "initial_shift"]


class ControlShiftKernel(Kernel):
    r"""``k((theta, psi), (theta', psi')) = base((theta, psi - A theta), (theta', psi' - A theta'))``.

    Example:
        >>> base = build_kernel("product", dim_theta=5)
        >>> covar = ControlShiftKernel(base, dim_theta=5)   # A starts at zero: covar == base

    Args:
        base_kernel: A kernel over inputs `... x (k + d)`: ``theta`` first, then the
            ``d`` control dims.
        dim_theta: ``k``, the number of leading shape dims.
        dim_psi: ``d``, the number of control dims that follow (6 for ``psi``).

    Attributes:
        shift: ``A``, a `d x k` parameter (zero at construction).
    """

    def __init__(self, base_kernel: Kernel, *, dim_theta: int, dim_psi: int = 6) -> None:
        super().__init__()
        if dim_theta < 1 or dim_psi < 1:
            raise ValueError(f"dim_theta={dim_theta} and dim_psi={dim_psi} must both be >= 1.")
        self.base_kernel = base_kernel
        self.dim_theta = dim_theta
        self.dim_psi = dim_psi
        dtype = next(base_kernel.parameters(), torch.zeros((), dtype=torch.float64)).dtype
        self.register_parameter("shift", torch.nn.Parameter(torch.zeros(dim_psi, dim_theta, dtype=dtype)))

    def shifted(self, x: Tensor) -> Tensor:
        """The base kernel's inputs: ``(theta, psi - A theta)`` for inputs `... x (k + d)`."""
        if x.shape[-1] != self.dim_theta + self.dim_psi:
            raise ValueError(
                f"inputs have {x.shape[-1]} dims; this kernel expects k + d = {self.dim_theta} + {self.dim_psi}."
            )
        theta, psi = x[..., : self.dim_theta], x[..., self.dim_theta :]
        return torch.cat([theta, psi - theta @ self.shift.transpose(-1, -2)], dim=-1)

    def forward(self, x1: Tensor, x2: Tensor, diag: bool = False, **params) -> Tensor:
        return self.base_kernel.forward(self.shifted(x1), self.shifted(x2), diag=diag, **params)


def initial_shift(Z: Tensor, y: Tensor, *, dim_theta: int) -> Tensor:
    r"""Where the fit of ``A`` starts: each object's best control regressed on its latent.

    The rows of ``Z`` that share a latent are one object's executions; the control of
    each object's lowest cost is regressed on its latent (both centred; least squares,
    minimum norm when there are fewer objects than latent dims, as with 4 policy objects
    and 5 dims). With a single object there is nothing to regress: zero.

    Args:
        Z: GP inputs `n x (k + d)`, as the kernel sees them (normalised).
        y: The `n` costs.
        dim_theta: ``k``.

    Returns:
        A `d x k` tensor, in ``Z``'s dtype.
    """
    theta, psi = Z[:, :dim_theta], Z[:, dim_theta:]
    objects, inverse = torch.unique(theta, dim=0, return_inverse=True)
    if objects.shape[0] < 2:
        return torch.zeros(psi.shape[-1], dim_theta, dtype=Z.dtype)
    best = torch.stack([psi[inverse == i][y[inverse == i].argmin()] for i in range(objects.shape[0])])
    return (torch.linalg.pinv(objects - objects.mean(0)) @ (best - best.mean(0))).transpose(0, 1)
