"""SST: shape-based skill transfer in PyTorch, GPyTorch and BoTorch.

The learning half of the project: point-cloud geometry, non-rigid registration, the
learned shape space, the GP cost model, acquisition and policies. It talks to a skill
only through the Gymnasium API, so it serves any skill.

The names below are imported on first use (:pep:`562`), so that importing a light
module such as :mod:`sst_torch.runner` does not import torch: each of the runner's
spawned simulation workers imports this package, and torch alone took 1.7 s of a
worker's start on the 2-core CI machine.
"""

from __future__ import annotations

import importlib
from typing import Any

__all__ = ["errors", "geometry", "select_canonical", "summed_distance"]
__version__ = "0.1.0"

_MODULES = {"errors", "geometry"}
_FROM_GEOMETRY = {"select_canonical", "summed_distance"}


def __getattr__(name: str) -> Any:
    if name in _MODULES:
        return importlib.import_module(f"sst_torch.{name}")
    if name in _FROM_GEOMETRY:
        return getattr(importlib.import_module("sst_torch.geometry"), name)
    raise AttributeError(f"module 'sst_torch' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
