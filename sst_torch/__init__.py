"""SST: shape-based skill transfer in PyTorch, GPyTorch and BoTorch.

The learning half of the project: point-cloud geometry, non-rigid registration, the
learned shape space, the GP cost model, acquisition and policies. It talks to a skill
only through the Gymnasium API, so it serves any skill.
"""

from __future__ import annotations

from sst_torch import errors, geometry
from sst_torch.geometry import select_canonical, summed_distance

__all__ = ["errors", "geometry", "select_canonical", "summed_distance"]
__version__ = "0.1.0"
