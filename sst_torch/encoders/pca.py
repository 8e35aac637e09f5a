"""PCA shape encoder (torch SVD).

Use it as the default shape encoder: it is exact at full rank (``k = N - 1`` for
``N`` training shapes), deterministic, and the paper found it at least as good as
the autoencoder with few training shapes.
"""

from __future__ import annotations

from typing import Any

import torch
from torch import Tensor

from sst_torch.encoders.base import ShapeEncoder
from sst_torch.errors import InputDataError

__all__ = ["PCAEncoder"]


class PCAEncoder(ShapeEncoder):
    r"""Principal components of the normalised warps.

    ``encode(w) = ((w - mean) / scale) @ components^T`` and
    ``decode(theta) = theta @ components * scale + mean``, with ``components`` the
    top-``k`` right singular vectors (`k x 3M`) of the centred training warps.

    Args:
        n_components: The latent dimension ``k``. Fitting needs at least ``k + 1``
            training warps, since ``N`` centred warps have rank at most ``N - 1``.
    """

    def __init__(self, n_components: int) -> None:
        super().__init__(n_components)
        self.components: Tensor | None = None
        self.singular_values: Tensor | None = None

    def _check_n_components(self, n_samples: int, n_features: int) -> None:
        # The centred warps of N samples have rank at most N - 1: a further component
        # would be numerical noise (singular value ~1e-16) whose latents span ~1e-14.
        limit = min(n_samples - 1, n_features)
        if self.n_components > limit:
            fix = f"use n_components <= {limit} or add training shapes" if limit >= 1 else "add training shapes"
            raise InputDataError(
                f"n_components={self.n_components} is too large for PCA on {n_samples} training "
                f"samples of {n_features} features: the centred warps have rank at most "
                f"min(n_samples - 1, n_features) = {limit}, so more components would be numerical noise; "
                f"{fix} (PCA needs n_samples >= n_components + 1 = {self.n_components + 1})."
            )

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
