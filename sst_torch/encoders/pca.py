"""PCA shape encoder (torch SVD).

Use it as the default shape encoder: it is exact at full rank, deterministic, and
the paper found it at least as good as the autoencoder with few training shapes.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from sst_torch.encoders.base import ShapeEncoder

__all__ = ["PCAEncoder"]


class PCAEncoder(ShapeEncoder):
    r"""Principal components of the normalised warps.

    ``encode(w) = ((w - mean) / scale) @ components^T`` and
    ``decode(theta) = theta @ components * scale + mean``, with ``components`` the
    top-``k`` right singular vectors (`k x 3M`) of the centred training warps.

    Args:
        n_components: The latent dimension ``k``.
    """

    def __init__(self, n_components: int) -> None:
        super().__init__(n_components)
        self.components: Tensor | None = None
        self.singular_values: Tensor | None = None

    def _fit(self, z: Tensor) -> None:
        _, s, vh = torch.linalg.svd(z, full_matrices=False)
        # Fix the sign of each component (largest-magnitude entry positive), so that
        # the same data give the same latents on every platform.
        comps = vh[: self.n_components]
        sign = torch.sign(comps.gather(1, comps.abs().argmax(dim=1, keepdim=True)))
        sign = torch.where(sign == 0, torch.ones_like(sign), sign)
        self.components = comps * sign
        self.singular_values = s[: self.n_components]

    def _encode(self, z: Tensor) -> Tensor:
        return z @ self.components.to(z).T

    def _decode(self, latent: Tensor) -> Tensor:
        return latent @ self.components.to(latent)

    def _state(self) -> dict[str, Any]:
        return {"components": self.components, "singular_values": self.singular_values}

    def _load_state(self, state: dict[str, Any]) -> None:
        self.components = state["components"]
        self.singular_values = state["singular_values"]
