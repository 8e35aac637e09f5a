"""Non-rigid point-cloud registration (batched Coherent Point Drift).

Use :func:`register` to warp a canonical cloud onto one or many targets, and
:meth:`CPDResult.displacement_at` to move other points with the same warp.
"""

from __future__ import annotations

from sst_torch.registration.cpd import (
    CPDConfig,
    CPDResult,
    LowRankG,
    gaussian_kernel,
    pad_clouds,
    register,
)

__all__ = ["CPDConfig", "CPDResult", "LowRankG", "gaussian_kernel", "pad_clouds", "register"]
