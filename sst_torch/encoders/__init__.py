"""Shape encoders: maps between flattened warps (`n x 3M`) and latents (`n x k`).

Use :class:`PCAEncoder` by default and :class:`AutoencoderEncoder` to compare; both
implement :class:`ShapeEncoder`. :func:`encoder_from_state` rebuilds either from a
state dict.
"""

from __future__ import annotations

from typing import Any

from sst_torch.encoders.autoencoder import AutoencoderConfig, AutoencoderEncoder
from sst_torch.encoders.base import ShapeEncoder
from sst_torch.encoders.pca import PCAEncoder
from sst_torch.errors import InputDataError

__all__ = [
    "AutoencoderConfig",
    "AutoencoderEncoder",
    "PCAEncoder",
    "ShapeEncoder",
    "encoder_from_state",
]

_TYPES: dict[str, type[ShapeEncoder]] = {"PCAEncoder": PCAEncoder, "AutoencoderEncoder": AutoencoderEncoder}


def encoder_from_state(state: dict[str, Any]) -> ShapeEncoder:
    """Rebuild a fitted encoder from its :meth:`ShapeEncoder.state_dict`.

    Args:
        state: A state dict, e.g. from ``torch.load(path, weights_only=True)``.

    Returns:
        A fitted :class:`PCAEncoder` or :class:`AutoencoderEncoder`.
    """
    kind = state.get("type")
    if kind not in _TYPES:
        raise InputDataError(
            f"unknown encoder type {kind!r} in the state dict; expected one of {sorted(_TYPES)}."
        )
    return _TYPES[kind](int(state["n_components"])).load_state_dict(state)
