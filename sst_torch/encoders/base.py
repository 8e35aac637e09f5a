"""The :class:`ShapeEncoder` interface: a map between flattened warps and latents.

Use it to write a new encoder variant (subclass it and implement ``_fit``,
``_encode``, ``_decode`` and the state hooks), or to type code that takes any
encoder. The base class owns validation and the data normalisation, which is fitted
once in :meth:`fit` and then applied explicitly (there is no train/eval mode).
"""

from __future__ import annotations

import abc
import numbers
from typing import Any

import torch
from torch import Tensor

from sst_torch.errors import ConfigError, InputDataError, NotFittedError

__all__ = ["ShapeEncoder"]


class ShapeEncoder(abc.ABC):
    r"""Encode flattened warps (`n x 3M`) to latents (`n x k`) and decode them back.

    Warps are `M x 3` displacement matrices ordered like the canonical cloud,
    flattened row-major to `3M`. Before the variant sees them, warps are centred on
    the training mean and divided by one global scale (the RMS of the centred
    training data); both are fitted in :meth:`fit` and stored in the state dict.

    Args:
        n_components: The latent dimension ``k``, at least 1.
    """

    def __init__(self, n_components: int) -> None:
        # (numpy integers too, e.g. np.argmax(explained > 0.95) + 1; never a bool)
        if not (isinstance(n_components, numbers.Integral) and not isinstance(n_components, bool) and n_components >= 1):
            raise ConfigError(f"n_components must be an integer >= 1; got {n_components!r}.")
        self.n_components = int(n_components)
        self.mean: Tensor | None = None
        self.scale: Tensor | None = None

    # ------------------------------------------------------------------ public API
    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` (or :meth:`load_state_dict`) has been called."""
        return self.mean is not None

    @property
    def dim(self) -> int:
        """The warp dimension `3M` the encoder was fitted on."""
        self._check_fitted()
        return int(self.mean.shape[-1])

    def fit(self, warps: Tensor) -> ShapeEncoder:
        r"""Fit the normalisation and the encoder.

        Args:
            warps: A `n x 3M` tensor of flattened training warps.

        Returns:
            ``self``, fitted.

        Raises:
            InputDataError: If ``warps`` is not a finite 2-D tensor, or has too few
                rows or columns for ``n_components`` (see :meth:`_check_n_components`).
        """
        warps = self._as_warps(warps, name="warps", expect_dim=None)
        if warps.dim() != 2:
            raise InputDataError(f"warps must have shape `n x 3M`; got {tuple(warps.shape)}.")
        self._check_n_components(warps.shape[0], warps.shape[1])
        mean = warps.mean(dim=0)
        centred = warps - mean
        scale = centred.pow(2).mean().sqrt()
        scale = torch.where(scale > 0, scale, torch.ones_like(scale))
        self._fit(centred / scale)  # (a fit that raises leaves the encoder as it was)
        self.mean, self.scale = mean, scale
        return self

    def encode(self, warps: Tensor) -> Tensor:
        r"""Map flattened warps to latents.

        Args:
            warps: A `batch_shape x 3M` tensor.

        Returns:
            A `batch_shape x k` tensor.
        """
        self._check_fitted()
        warps = self._as_warps(warps, name="warps", expect_dim=self.dim)
        z = (warps - self.mean.to(warps)) / self.scale.to(warps)
        return self._encode(z)

    def decode(self, latent: Tensor) -> Tensor:
        r"""Map latents back to flattened warps; differentiable in ``latent``.

        Args:
            latent: A `batch_shape x k` tensor.

        Returns:
            A `batch_shape x 3M` tensor.
        """
        self._check_fitted()
        latent = torch.as_tensor(latent)
        if latent.dim() < 1 or latent.shape[-1] != self.n_components:
            raise InputDataError(
                f"latent must have shape `batch_shape x {self.n_components}`; got "
                f"{tuple(latent.shape)}."
            )
        if not torch.isfinite(latent).all():
            raise InputDataError("latent contains NaN or inf; check the latent fit.")
        latent = latent.to(self.mean.dtype) if not latent.is_floating_point() else latent
        return self._decode(latent) * self.scale.to(latent) + self.mean.to(latent)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to rebuild the fitted encoder: tensors and plain numbers.

        The result can be saved with ``torch.save`` and read back with
        ``torch.load(path, weights_only=True)``.
        """
        self._check_fitted()
        return {
            "type": type(self).__name__,
            "n_components": self.n_components,
            "mean": self.mean,
            "scale": self.scale,
            **self._state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> ShapeEncoder:
        """Restore a fitted encoder from :meth:`state_dict`; returns ``self``.

        Raises:
            InputDataError: If ``state`` is another encoder's, misses a key, or holds
                tensors whose shapes do not make an encoder of ``n_components`` latents
                (checked by encoding and decoding the mean warp). The encoder is then
                left as it was.
        """
        if state.get("type") != type(self).__name__:
            raise InputDataError(
                f"this state dict is for a {state.get('type')!r}, not a {type(self).__name__}; "
                "load it into an encoder of that type."
            )
        before = dict(self.__dict__)
        try:
            self.n_components = int(state["n_components"])
            self.mean, self.scale = state["mean"], state["scale"]
            self._load_state(state)
            dim = self.mean.numel()
            with torch.no_grad():
                latent = self._encode(torch.zeros(1, dim, dtype=self.mean.dtype))
                back = self._decode(latent)
            if self.mean.shape != (dim,) or latent.shape != (1, self.n_components) or back.shape != (1, dim):
                raise ValueError(
                    f"mean {tuple(self.mean.shape)} encodes to {tuple(latent.shape)} and decodes to "
                    f"{tuple(back.shape)}, not (1, {self.n_components}) and (1, {dim})"
                )
        except (KeyError, AttributeError, TypeError, ValueError, RuntimeError) as exc:
            self.__dict__.clear()
            self.__dict__.update(before)
            missing = f"misses the key {exc.args[0]!r}" if isinstance(exc, KeyError) else f"does not fit together ({exc})"
            raise InputDataError(
                f"this {type(self).__name__} state dict {missing}; save the encoder again with state_dict()."
            ) from None
        return self

    # ------------------------------------------------------------- variant hooks
    @abc.abstractmethod
    def _fit(self, z: Tensor) -> None:
        """Fit on normalised warps `n x 3M`."""

    @abc.abstractmethod
    def _encode(self, z: Tensor) -> Tensor:
        """Normalised warps `batch_shape x 3M` to latents `batch_shape x k`."""

    @abc.abstractmethod
    def _decode(self, latent: Tensor) -> Tensor:
        """Latents `batch_shape x k` to normalised warps `batch_shape x 3M`."""

    @abc.abstractmethod
    def _state(self) -> dict[str, Any]:
        """The variant's own entries of the state dict."""

    @abc.abstractmethod
    def _load_state(self, state: dict[str, Any]) -> None:
        """Restore the variant's own entries."""

    # ------------------------------------------------------------------ helpers
    def _check_n_components(self, n_samples: int, n_features: int) -> None:
        """Raise if ``n_samples`` warps of ``n_features`` cannot support ``n_components``.

        The default needs ``n_components <= min(n_samples, n_features)``; a variant
        whose components come from the centred data (PCA) overrides it.
        """
        limit = min(n_samples, n_features)
        if self.n_components > limit:
            raise InputDataError(
                f"n_components={self.n_components} is larger than the number of training "
                f"samples ({n_samples}) or features ({n_features}); use n_components <= "
                f"{limit} or add training shapes."
            )

    def _check_fitted(self) -> None:
        if not self.is_fitted:
            raise NotFittedError(
                f"this {type(self).__name__} is not fitted; call fit(warps) or "
                "load_state_dict(state) first."
            )

    @staticmethod
    def _as_warps(warps: Tensor, *, name: str, expect_dim: int | None) -> Tensor:
        if not isinstance(warps, Tensor):
            warps = torch.as_tensor(warps)
        if not warps.is_floating_point():
            warps = warps.to(torch.get_default_dtype())
        if warps.dim() < 1 or warps.shape[-1] == 0 or warps.numel() == 0:
            raise InputDataError(f"{name} must have shape `n x 3M` and be non-empty; got {tuple(warps.shape)}.")
        if expect_dim is not None and warps.shape[-1] != expect_dim:
            hint = ""
            if warps.shape[-1] == 3:
                hint = " Flatten `M x 3` warps with .flatten(-2)."
            raise InputDataError(
                f"{name} has {warps.shape[-1]} features but the encoder was fitted on "
                f"{expect_dim} (= 3 x {expect_dim // 3} points); register the cloud onto the "
                f"canonical shape first so it has {expect_dim // 3} points.{hint}"
            )
        if not torch.isfinite(warps).all():
            raise InputDataError(f"{name} contains NaN or inf values; clean the warps first.")
        return warps
