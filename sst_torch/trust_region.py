"""Trust regions for UCB data collection, after TuRBO (Eriksson et al., NeurIPS 2019).

Plain GP-UCB over the whole 6-d control box spends a budget of 50 executions almost
entirely on exploration: the upper bound is lowest wherever the GP knows least. When
the good controls form a narrow region (a scoop succeeds only with the pivot within
millimetres of the spatula head), the data then hold the demonstration and hardly any
other success. A trust region keeps each object's UCB proposals inside a box around the
best control executed on it so far, and lets the box grow after repeated improvements
and shrink after repeated failures, as TuRBO-1 does.

The state of an object's region (its side length) is not stored: :func:`region_length`
replays it from the object's costs, round by round, so a resumed collection proposes
exactly what an uninterrupted one would. Use :func:`region_box` for the box itself.

The defaults are TuRBO's published ones. As in TuRBO, the side length and the GP's
lengthscales are fractions of the GP's normalised input box (here the cost model's psi
bounds), the lengthscales are clamped to TuRBO's GP constraint ``[0.005, 2]`` before they
weight the sides, and the box is then clipped to the object's own control bounds. One
thing differs: a region that shrinks below ``length_min`` restarts at ``length_init``
around the same incumbent but keeps all data (TuRBO starts a fresh GP elsewhere).

Measured on the paper's two protocols (``results/README.md``), it helped SST a little on
scooping and made it worse on pouring, so :class:`~sst_torch.acquisition.CollectionConfig`
leaves it off by default.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from sst_torch.config_values import normalise_numbers
from sst_torch.errors import ConfigError, InputDataError

__all__ = ["LENGTHSCALE_BOUNDS", "TrustRegionConfig", "region_box", "region_length"]

#: TuRBO's interval constraint on the GP's ARD lengthscales (in the unit box), applied
#: before they weight the sides: a dimension the cost ignores (lengthscale 40) would
#: otherwise squeeze every other side to a few percent even at ``length_init``.
LENGTHSCALE_BOUNDS = (0.005, 2.0)


@dataclass(frozen=True)
class TrustRegionConfig:
    """Settings of the per-object trust region (TuRBO-1's defaults).

    Attributes:
        length_init: Initial side length, as a fraction of the GP's control box (the
            cost model's psi bounds; the box is then clipped to the object's bounds).
        length_min: A region shorter than this restarts at ``length_init``.
        length_max: Largest side length.
        success_tolerance: Consecutive improving rounds after which the side doubles.
        failure_tolerance: Consecutive rounds without improvement after which the side
            halves; ``None`` is TuRBO's ``ceil(max(4 / q, 6 / q))`` for ``q``
            proposals per round and 6 control dimensions.
    """

    length_init: float = 0.8
    length_min: float = 0.5**7
    length_max: float = 1.6
    success_tolerance: int = 3
    failure_tolerance: int | None = None

    def __post_init__(self) -> None:
        normalise_numbers(self)
        for name in ("length_init", "length_min", "length_max"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
                    and value > 0):
                raise ConfigError(f"TrustRegionConfig.{name}={value!r} must be a positive number.")
        if not self.length_min <= self.length_init <= self.length_max:
            raise ConfigError(
                f"TrustRegionConfig needs length_min <= length_init <= length_max; got {self.length_min}, "
                f"{self.length_init}, {self.length_max}."
            )
        for name in ("success_tolerance", "failure_tolerance"):
            value = getattr(self, name)
            if value is None and name == "failure_tolerance":
                continue
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise ConfigError(f"TrustRegionConfig.{name}={value!r} must be an integer >= 1.")

    def failures_allowed(self, q: int) -> int:
        """The failure tolerance for ``q`` proposals per round."""
        _check_q(q)
        if self.failure_tolerance is not None:
            return self.failure_tolerance
        return math.ceil(max(4.0 / q, 6.0 / q))


def _check_q(q: int) -> None:
    if isinstance(q, bool) or not isinstance(q, numbers.Integral) or q < 1:
        raise ConfigError(f"q={q!r} must be an integer >= 1 (the proposals per round).")


def region_length(start_best: float, rounds: Sequence[Tensor], *, config: TrustRegionConfig, q: int) -> float:
    r"""Replay an object's trust region and return its current side length.

    Args:
        start_best: The lowest cost the object had before its first UCB round (its
            demonstrations, and any cross-demonstration or space-filling executions;
            ``inf`` if none was usable). Not NaN.
        rounds: The costs of each of its UCB rounds, in order (NaN: left out of the
            model, counted as no improvement).
        config: The region's settings.
        q: Proposals per round.

    Returns:
        The side length, a fraction of the GP's control box (see :func:`region_box`).
    """
    if math.isnan(start_best):
        raise InputDataError("start_best is NaN; pass math.inf when the object has no usable cost yet.")
    length, best = float(config.length_init), float(start_best)
    successes = failures = 0
    fail_tol = config.failures_allowed(q)
    for costs in rounds:
        costs = torch.as_tensor(costs, dtype=torch.float64).reshape(-1)
        costs = costs[torch.isfinite(costs)]
        low = float(costs.min()) if costs.numel() else math.inf
        if low < best - 1e-3 * abs(best) or (best == math.inf and low < math.inf):
            successes, failures = successes + 1, 0
        else:
            successes, failures = 0, failures + 1
        if successes == config.success_tolerance:
            length, successes = min(2.0 * length, config.length_max), 0
        elif failures == fail_tol:
            length, failures = length / 2.0, 0
        best = min(best, low)
        if length < config.length_min:
            length, successes, failures = float(config.length_init), 0, 0
    return length


def region_box(
    center: Tensor,
    length: float,
    bounds: Tensor,
    *,
    lengthscales: Tensor | None = None,
    widths: Tensor | None = None,
) -> Tensor:
    r"""The trust region's `2 x d` box, clipped to ``bounds``.

    Args:
        center: A `d` tensor, the incumbent control.
        length: The side length, a fraction of ``widths``.
        bounds: A `2 x d` tensor of the object's control bounds.
        lengthscales: Optional positive `d` ARD lengthscales of the GP (in units of
            ``widths``). Clamped to :data:`LENGTHSCALE_BOUNDS` and rescaled to geometric
            mean 1, they weight the sides, so that the box is longer along dimensions
            the cost changes slowly in; None: a cube.
        widths: The `d` widths of the GP's normalised input box, which ``length`` and
            ``lengthscales`` are fractions of; None: the widths of ``bounds``.

    Returns:
        A `2 x d` tensor with ``lower <= center <= upper`` (center clamped to bounds).
    """
    bounds = torch.as_tensor(bounds, dtype=torch.float64)
    center = torch.as_tensor(center, dtype=torch.float64).reshape(-1)
    if bounds.shape != (2, center.shape[0]):
        raise InputDataError(
            f"bounds must be a `2 x {center.shape[0]}` tensor (lower, upper), as center has {center.shape[0]} "
            f"dims; got shape {tuple(bounds.shape)}."
        )
    if not (bounds[1] >= bounds[0]).all():
        bad = (~(bounds[1] >= bounds[0])).nonzero().flatten().tolist()  # (NaN ones too)
        raise InputDataError(
            f"bounds must be ordered (lower <= upper); in dims {bad} lower {bounds[0, bad].tolist()} is not <= "
            f"upper {bounds[1, bad].tolist()}."
        )
    if not (math.isfinite(length) and length > 0) or not torch.isfinite(center).all():
        raise InputDataError(f"length must be positive and center finite; got {length!r}, {center.tolist()}.")
    if widths is None:
        widths = bounds[1] - bounds[0]
    else:
        widths = torch.as_tensor(widths, dtype=torch.float64).reshape(-1)
        if widths.shape != center.shape or not (torch.isfinite(widths).all() and (widths > 0).all()):
            raise InputDataError(f"widths must be a positive `{center.shape[0]}` tensor; got {widths.tolist()}.")
    if lengthscales is None:
        weights = torch.ones_like(center)
    else:
        weights = torch.as_tensor(lengthscales, dtype=torch.float64).reshape(-1)
        if weights.shape != center.shape or not (weights > 0).all():  # (NaN > 0 is False)
            raise InputDataError(
                f"lengthscales must be a positive `{center.shape[0]}` tensor; got {weights.tolist()}."
            )
        weights = weights.clamp(*LENGTHSCALE_BOUNDS)
        weights = weights / weights.log().mean().exp()
    center = torch.clamp(center, bounds[0], bounds[1])
    half = 0.5 * length * weights * widths
    return torch.stack([torch.maximum(center - half, bounds[0]), torch.minimum(center + half, bounds[1])])
