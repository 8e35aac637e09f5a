"""The WARP baseline: warp the canonical object's demonstration onto the new object.

Use :class:`WarpPolicy` as the paper's state-of-the-art baseline (section V.B,
after Schulman et al. and Lee et al.): the demonstration's two points ``p1`` and ``p2``
on the canonical object are carried to the novel object through the CPD displacement
field of the canonical cloud onto the novel cloud. Where the canonical object has
several demonstrations (a left and a right pour), each gives one candidate; the
evaluation averages over them.
"""

from __future__ import annotations

from numbers import Integral

import torch
from torch import Tensor

from sst_torch.config_values import check_type
from sst_torch.cost_model import PSI_DIM
from sst_torch.errors import InputDataError
from sst_torch.geometry import as_cloud
from sst_torch.policies.base import Policy, check_shape_space
from sst_torch.shape_space import LatentFitConfig, ShapeSpace

__all__ = ["WarpPolicy"]

DTYPE = torch.float64


class WarpPolicy(Policy):
    r"""Warp a demonstration ``psi`` from the canonical object to a novel one.

    Example:
        >>> warp = WarpPolicy(shape_space=space, demonstrations=demos_on_canonical)
        >>> psi = warp.act(cloud)               # `6`, the first demonstration warped
        >>> both = warp.candidates(cloud)       # `d x 6`, every demonstration warped

    Args:
        shape_space: The fitted shape space; its canonical cloud and CPD settings
            define the warp.
        demonstrations: A `d x 6` tensor of metric demonstrations on the canonical
            object, in its frame.
        demonstration: Which demonstration :meth:`act` warps: an int index (not a bool).
        latent_fit: Settings of the latent fit used for partial clouds, where CPD of a
            full cloud is not possible: the warp is then the field decoded from the
            fitted latent.
    """

    name = "WARP"

    def __init__(
        self,
        *,
        shape_space: ShapeSpace,
        demonstrations: Tensor,
        demonstration: int = 0,
        latent_fit: LatentFitConfig | None = None,
    ) -> None:
        check_shape_space(shape_space)
        if latent_fit is not None:
            check_type(latent_fit, LatentFitConfig, "latent_fit", fix="pass LatentFitConfig(**d) for a dict d")
        demos = torch.as_tensor(demonstrations, dtype=DTYPE)
        if demos.dim() == 1:
            demos = demos.unsqueeze(0)
        if demos.dim() != 2 or demos.shape[-1] != PSI_DIM or demos.shape[0] < 1:
            raise InputDataError(
                f"demonstrations must be a `d x 6` tensor with d >= 1; got shape "
                f"{tuple(demos.shape)}"
            )
        if not torch.isfinite(demos).all():
            raise InputDataError("demonstrations contain NaN or inf; fix the demonstration file")
        if isinstance(demonstration, bool) or not isinstance(demonstration, Integral):
            raise InputDataError(
                f"demonstration={demonstration!r} must be an int index into the "
                f"{demos.shape[0]} demonstrations, e.g. 0 for the first"
            )
        if not -demos.shape[0] <= demonstration < demos.shape[0]:
            raise InputDataError(
                f"demonstration={demonstration} is not an index of the {demos.shape[0]} "
                "demonstrations"
            )
        self.shape_space = shape_space
        self.demonstrations = demos
        self.demonstration = int(demonstration)
        self.latent_fit = latent_fit if latent_fit is not None else LatentFitConfig()

    def candidates(self, cloud: Tensor, *, partial: bool = False) -> Tensor:
        r"""Every demonstration, warped onto the object of ``cloud``.

        Args:
            cloud: A `n x 3` cloud of the novel object, in its frame.
            partial: Whether the cloud may be partial (then the warp is decoded from the
                fitted latent instead of registering the cloud with CPD).

        Returns:
            A `d x 6` float64 tensor of metric controls.
        """
        cloud = as_cloud(cloud, name="cloud", min_points=2)
        if cloud.dim() != 2:
            raise InputDataError(f"cloud must be one `n x 3` cloud; got {tuple(cloud.shape)}")
        points = self.demonstrations.reshape(-1, 3)  # `2d x 3`: p1, p2 of each demo
        space = self.shape_space
        if partial:
            theta = space.encode(cloud, partial=True, fit=self.latent_fit)
            shift = space.displacement_at(points, theta)
        else:
            result = space.register(cloud.to(space.canonical.dtype))
            shift = result.displacement_at(points.to(space.canonical.dtype))
        warped = points + shift.to(device=points.device, dtype=DTYPE).reshape(points.shape)
        return warped.reshape(-1, PSI_DIM)

    def act(self, cloud: Tensor, *, partial: bool = False) -> Tensor:
        r"""The chosen demonstration, warped onto the object: a `6` float64 tensor."""
        return self.candidates(cloud, partial=partial)[self.demonstration].clone()
