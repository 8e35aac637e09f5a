"""Non-rigid point-cloud registration (batched Coherent Point Drift).

Use :func:`register` to warp a canonical cloud onto one or many targets, and
:meth:`CPDResult.displacement_at` to move other points with the same warp;
:func:`pycpd_config` gives the settings that run pycpd's model.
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
from sst_torch.registration.pycpd_compat import pycpd_config

__all__ = ["CPDConfig", "CPDResult", "LowRankG", "gaussian_kernel", "pad_clouds", "pycpd_config", "register"]
