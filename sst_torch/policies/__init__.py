"""Policies that map an object's point cloud to a metric control ``psi``.

Use :class:`SSTPolicy` for shape-based skill transfer (a learned shape space and a GP
cost model). Every policy implements :class:`Policy`, so the evaluation protocol can
run any of them the same way.
"""

from __future__ import annotations

from sst_torch.policies.base import Policy
from sst_torch.policies.sst import SSTPolicy, SSTPolicyConfig

__all__ = ["Policy", "SSTPolicy", "SSTPolicyConfig"]
