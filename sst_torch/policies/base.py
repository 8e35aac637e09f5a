"""The :class:`Policy` interface shared by SST and its baselines (WARP, FSST, Regress).

Implement it for any method that, given an object's point cloud in the object frame,
chooses one control ``psi`` for the skill.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

from torch import Tensor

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
