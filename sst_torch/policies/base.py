"""The :class:`Policy` interface shared by SST and its baselines (WARP, FSST, Regress).

Implement it for any method that, given an object's point cloud in the object frame,
chooses one control ``psi`` for the skill.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from torch import Tensor

from sst_torch.config_values import check_type
from sst_torch.cost_model import CostModel
from sst_torch.errors import InputDataError
from sst_torch.shape_space import ShapeSpace

__all__ = ["Policy"]


class Policy(ABC):
    """Maps an object's point cloud to one metric control ``psi``."""

    #: A short name used in tables and logs (e.g. ``"SST"``).
    name: str = "policy"

    @abstractmethod
    def act(self, cloud: Tensor, *, partial: bool = False) -> Tensor:
        r"""Choose the control for one object.

        Args:
            cloud: A `n x 3` point cloud of the object, in the object frame (metres).
            partial: Whether the cloud may cover only part of the object (a depth view).

        Returns:
            A `6` float64 tensor: the metric control ``(x1, y1, z1, x2, y2, z2)`` in the
            object frame.
        """


def check_shape_space(shape_space: object) -> None:
    """Refuse a ``shape_space`` argument that is not a :class:`ShapeSpace` (a path, say)."""
    check_type(shape_space, ShapeSpace, "shape_space",
               fix="fit one with ShapeSpace.fit, or load a saved one with ShapeSpace.load(path)", error=InputDataError)


def check_cost_model(cost_model: object) -> None:
    """Refuse a ``cost_model`` argument that is not a :class:`CostModel` (a path, say)."""
    check_type(cost_model, CostModel, "cost_model",
               fix="load a saved one with CostModel.load(path), or fit one", error=InputDataError)
