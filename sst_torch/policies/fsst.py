"""The FSST ablation: SST with hand-picked features in place of the learned latent.

Use :class:`FeatureEncoder` to standardise an object's features (the paper's cup and
spatula measurements) once, from the policy objects, and :class:`FSSTPolicy` to choose
controls from them with SST's second phase unchanged (``argmin mu + kappa * sigma``).
It stands for an "upper bound" on what the learned shape space can achieve.
"""

from __future__ import annotations

import numbers
from collections.abc import Mapping, Sequence
from os import PathLike

import torch
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import Likelihood
from torch import Tensor

from sst_torch.config_values import check_type
from sst_torch.cost_model import CostModel
from sst_torch.errors import InputDataError
from sst_torch.policies.base import check_cost_model
from sst_torch.policies.sst import SSTPolicy, SSTPolicyConfig, _FeatureSpace, _read_policy, _write_policy

__all__ = ["FeatureEncoder", "FSSTPolicy"]

DTYPE = torch.float64
_FORMAT = "sst_torch.FSSTPolicy/1"


class FeatureEncoder:
    r"""Standardise named features: ``theta = (f - mean) / std``, fitted once.

    Args:
        names: The feature names, in the order of ``theta``'s dimensions.
        features: The training objects' features, one mapping per object (at least one).
    """

    def __init__(self, names: Sequence[str], features: Sequence[Mapping[str, float]]) -> None:
        if isinstance(names, str):  # (a string is a sequence of one-letter names)
            raise InputDataError(f"names must be a list of feature names; got the string {names!r}: pass [{names!r}].")
        self.names = tuple(names)
        if not self.names:
            raise InputDataError("FeatureEncoder needs at least one feature name")
        if isinstance(features, Mapping):
            raise InputDataError(
                "features must hold one mapping per object (info['features'] of each); got one mapping "
                f"{dict(features)!r}: pass [features] for one object."
            )
        if not features:
            raise InputDataError("FeatureEncoder needs the features of at least one object")
        table = torch.stack([self._row(f) for f in features])
        self.mean = table.mean(0)
        std = table.std(0, unbiased=False) if len(table) > 1 else torch.ones_like(self.mean)
        # A feature that does not vary among the training objects keeps unit scale.
        self.std = torch.where(std > 1e-12, std, torch.ones_like(std))

    def _row(self, features: Mapping[str, float]) -> Tensor:
        if not isinstance(features, Mapping):
            raise InputDataError(
                f"an object's features must be a mapping of name to value (info['features']); got "
                f"{type(features).__name__} {features!r:.60}"
            )
        missing = [n for n in self.names if n not in features]
        if missing:
            raise InputDataError(
                f"features {missing} are missing; the object has {sorted(features)}"
            )
        try:
            row = torch.tensor([float(features[n]) for n in self.names], dtype=DTYPE)
        except (TypeError, ValueError):
            bad = {n: features[n] for n in self.names if not isinstance(features[n], numbers.Real)}
            raise InputDataError(f"features must be numbers (in metres, radians, ...); got {bad}") from None
        if not torch.isfinite(row).all():
            raise InputDataError(f"features contain NaN or inf: {dict(features)}")
        return row

    def encode(self, features: Mapping[str, float]) -> Tensor:
        r"""The standardised `k` feature vector of one object."""
        return (self._row(features) - self.mean) / self.std

    def state_dict(self) -> dict[str, object]:
        """The names and the fitted ``mean`` and ``std`` (`k` each), for :meth:`from_state_dict`."""
        return {"names": list(self.names), "mean": self.mean, "std": self.std}

    @classmethod
    def from_state_dict(cls, state: Mapping[str, object]) -> FeatureEncoder:
        """The encoder saved by :meth:`state_dict` (the same standardisation, no refit)."""
        out = cls.__new__(cls)
        out.names = tuple(state["names"])
        out.mean = torch.as_tensor(state["mean"], dtype=DTYPE)
        out.std = torch.as_tensor(state["std"], dtype=DTYPE)
        return out


class FSSTPolicy(SSTPolicy):
    r"""SST on standardised hand-picked features.

    It acts on an object's features (:meth:`act_features`, :meth:`propose_features`,
    :meth:`latent`), which are ground truth, not on its cloud: :meth:`act` and
    :meth:`propose` raise, since the features cannot be measured from an arbitrary cloud.

    Args:
        features: The fitted :class:`FeatureEncoder`.
        cost_model: A cost model fitted on ``(features.encode(f), psi, cost)``.
        psi_bounds: A `2 x 6` tensor of control bounds; None uses the cost model's.
        config: Settings of the second phase; None means :class:`SSTPolicyConfig`.
    """

    name = "FSST"

    def __init__(
        self,
        *,
        features: FeatureEncoder,
        cost_model: CostModel,
        psi_bounds: Tensor | None = None,
        config: SSTPolicyConfig | None = None,
    ) -> None:
        check_type(features, FeatureEncoder, "features",
                   fix="pass FeatureEncoder(names, [info['features'] of each policy object])", error=InputDataError)
        check_cost_model(cost_model)
        if cost_model.is_fitted and cost_model.dim_theta != len(features.names):
            raise InputDataError(
                f"the cost model was trained on k={cost_model.dim_theta} inputs but there "
                f"are {len(features.names)} features; fit it on features.encode(...)"
            )
        # SST's second phase needs only the cost model and the bounds; the shape space
        # is replaced by the feature encoder.
        super().__init__(
            shape_space=_FeatureSpace(len(features.names)),  # type: ignore[arg-type]
            cost_model=cost_model,
            psi_bounds=psi_bounds,
            config=config,
        )
        self.features = features

    def latent(self, features: Mapping[str, float], *, partial: bool = False) -> Tensor:  # type: ignore[override]
        r"""The standardised `k` features of an object (``partial`` is unused: they are ground truth)."""
        if not isinstance(features, Mapping):
            raise InputDataError(
                "FSST's latent is an object's standardised hand-picked features, not a "
                "cloud's: call latent(info['features'])"
            )
        return self.features.encode(features)

    def act_features(self, features: Mapping[str, float]) -> Tensor:
        r"""The best control for an object with these features: a `6` float64 tensor."""
        return self.act_latent(self.features.encode(features))

    def propose_features(self, features: Mapping[str, float], k: int) -> Tensor:
        r"""``k`` spread-apart low-cost candidates for an object with these features: `k x 6`."""
        return self.propose_latent(self.features.encode(features), k)

    def act(self, cloud: Tensor, *, partial: bool = False) -> Tensor:
        raise InputDataError(
            "FSST acts on an object's hand-picked features, not on a cloud: call "
            "act_features(info['features'])"
        )

    def propose(self, cloud: Tensor, k: int, *, partial: bool = False) -> Tensor:
        raise InputDataError(
            "FSST proposes from an object's hand-picked features, not from a cloud: call "
            "propose_features(info['features'], k)"
        )

    def save(self, path: str | PathLike[str]) -> None:
        """Save feature encoder, cost model, bounds and settings to one file (atomically)."""
        _write_policy(self, path, _FORMAT, features=self.features.state_dict())

    @classmethod
    def load(
        cls,
        path: str | PathLike[str],
        *,
        covar_module: Kernel | None = None,
        likelihood: Likelihood | None = None,
    ) -> FSSTPolicy:
        """Load a policy written by :meth:`save` (``torch.load(weights_only=True)``);
        ``covar_module`` and ``likelihood`` as in :meth:`SSTPolicy.load`."""
        state, parts = _read_policy(path, _FORMAT, "FSSTPolicy", part="features", covar_module=covar_module,
                                     likelihood=likelihood)
        return cls(features=FeatureEncoder.from_state_dict(state["features"]), **parts)
