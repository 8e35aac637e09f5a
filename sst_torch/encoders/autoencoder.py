"""Autoencoder shape encoder: one ReLU hidden layer each way, trained with Adam.

Use it to compare against PCA (the paper's reconstruction table) or when the warps
vary non-linearly and there are enough training shapes (hundreds) to fit it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch
from torch import Tensor

from sst_torch.config_values import normalise_numbers
from sst_torch.encoders.base import ShapeEncoder
from sst_torch.errors import ConfigError

__all__ = ["AutoencoderConfig", "AutoencoderEncoder"]


@dataclass(frozen=True, kw_only=True)
class AutoencoderConfig:
    """Training settings of :class:`AutoencoderEncoder`.

    Attributes:
        hidden: Width of the hidden layer of the encoder and of the decoder.
        epochs: Number of full-batch Adam steps.
        lr: Adam learning rate.
        weight_decay: L2 penalty on the weights (Adam's ``weight_decay``).
        seed: Seed of the weight initialisation.
    """

    hidden: int = 64
    epochs: int = 1500
    lr: float = 3e-3
    weight_decay: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        normalise_numbers(self)
        if not (isinstance(self.hidden, int) and self.hidden >= 1):
            raise ConfigError(f"AutoencoderConfig.hidden must be an integer >= 1; got {self.hidden!r}.")
        if not (isinstance(self.epochs, int) and self.epochs >= 0):
            raise ConfigError(f"AutoencoderConfig.epochs must be an integer >= 0; got {self.epochs!r}.")
        if not (isinstance(self.lr, (int, float)) and math.isfinite(self.lr) and self.lr > 0):
            raise ConfigError(f"AutoencoderConfig.lr must be a finite number > 0 (e.g. 3e-3); got {self.lr!r}.")
        if not (isinstance(self.weight_decay, (int, float)) and math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ConfigError(
                f"AutoencoderConfig.weight_decay must be >= 0; got {self.weight_decay!r}."
            )


_PARAMS = ("enc_w1", "enc_b1", "enc_w2", "enc_b2", "dec_w1", "dec_b1", "dec_w2", "dec_b2")


class AutoencoderEncoder(ShapeEncoder):
    r"""``3M -> hidden -> k -> hidden -> 3M`` with ReLU hidden layers and linear ends.

    Args:
        n_components: The latent dimension ``k``.
        config: Training settings; ``None`` uses :class:`AutoencoderConfig` defaults.
    """

    def __init__(self, n_components: int, *, config: AutoencoderConfig | None = None) -> None:
        super().__init__(n_components)
        self.config = config if config is not None else AutoencoderConfig()
        self.params: dict[str, Tensor] = {}
        self.final_loss: float | None = None

    def _fit(self, z: Tensor) -> None:
        cfg = self.config
        gen = torch.Generator(device="cpu").manual_seed(cfg.seed)
        d, h, k = z.shape[1], cfg.hidden, self.n_components
        shapes = {"enc_w1": (h, d), "enc_w2": (k, h), "dec_w1": (h, k), "dec_w2": (d, h)}
        params: dict[str, Tensor] = {}
        for name in _PARAMS:
            if name in shapes:
                fan_out, fan_in = shapes[name]
                bound = math.sqrt(6.0 / fan_in) if name.endswith("1") else math.sqrt(3.0 / fan_in)
                w = (torch.rand(fan_out, fan_in, generator=gen, dtype=torch.float64) * 2 - 1) * bound
                params[name] = w.to(z)
            else:
                params[name] = torch.zeros(shapes[name.replace("_b", "_w")][0], dtype=z.dtype, device=z.device)
        for p in params.values():
            p.requires_grad_(True)
        opt = torch.optim.Adam(params.values(), lr=cfg.lr, weight_decay=cfg.weight_decay)

        def reconstruction_loss() -> Tensor:
            return (self._forward_decode(params, self._forward_encode(params, z)) - z).pow(2).mean()

        loss = first = torch.tensor(float("nan"))
        for epoch in range(cfg.epochs):
            opt.zero_grad(set_to_none=True)
            loss = reconstruction_loss()
            if epoch == 0:
                first = loss.detach()
            loss.backward()
            opt.step()
        if cfg.epochs:  # the loss of the parameters kept (the loop's last was before its step)
            with torch.no_grad():
                loss = reconstruction_loss()
        finite = torch.isfinite(loss) and all(torch.isfinite(p).all() for p in params.values())
        if cfg.epochs and not (finite and loss <= first):
            # the encoder keeps what it had (nothing fitted, or the previous fit)
            raise ConfigError(
                f"The autoencoder's training diverged: loss {float(first)} at the start, {float(loss.detach())} "
                f"after {cfg.epochs} epochs at lr={cfg.lr}; lower AutoencoderConfig.lr (the default is 3e-3)."
            )
        self.params = {name: p.detach() for name, p in params.items()}
        self.final_loss = float(loss.detach())

    @staticmethod
    def _forward_encode(p: dict[str, Tensor], z: Tensor) -> Tensor:
        hid = torch.relu(z @ p["enc_w1"].to(z).T + p["enc_b1"].to(z))
        return hid @ p["enc_w2"].to(z).T + p["enc_b2"].to(z)

    @staticmethod
    def _forward_decode(p: dict[str, Tensor], latent: Tensor) -> Tensor:
        hid = torch.relu(latent @ p["dec_w1"].to(latent).T + p["dec_b1"].to(latent))
        return hid @ p["dec_w2"].to(latent).T + p["dec_b2"].to(latent)

    def _encode(self, z: Tensor) -> Tensor:
        return self._forward_encode(self.params, z)

    def _decode(self, latent: Tensor) -> Tensor:
        return self._forward_decode(self.params, latent)

    def _state(self) -> dict[str, Any]:
        cfg = self.config
        return {
            **{name: self.params[name] for name in _PARAMS},
            "hidden": cfg.hidden,
            "epochs": cfg.epochs,
            "lr": cfg.lr,
            "weight_decay": cfg.weight_decay,
            "seed": cfg.seed,
            "final_loss": self.final_loss,
        }

    def _load_state(self, state: dict[str, Any]) -> None:
        self.config = AutoencoderConfig(
            hidden=int(state["hidden"]),
            epochs=int(state["epochs"]),
            lr=float(state["lr"]),
            weight_decay=float(state["weight_decay"]),
            seed=int(state["seed"]),
        )
        self.params = {name: state[name] for name in _PARAMS}
        loss = state.get("final_loss")  # (None in a file saved before it was)
        self.final_loss = None if loss is None else float(loss)
