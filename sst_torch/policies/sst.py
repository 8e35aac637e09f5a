"""The SST policy: encode the cloud to ``theta``, then minimise ``mu + kappa * sigma``.

Use :class:`SSTPolicy` to act on a new object once a
:class:`~sst_torch.shape_space.ShapeSpace` and a
:class:`~sst_torch.cost_model.CostModel` are trained (section III.C of the paper):
``act`` samples ``N`` random controls in the bounds (seeded), scores them by the upper
bound ``mu + kappa * sigma`` of the predicted cost (``kappa = 0.25`` as in the paper),
optionally refines the best ones by gradient steps, and returns the best. ``propose``
returns ``k`` low-cost candidates that are spread apart (distinct modes, such as a left
and a right pour) for a planner to choose among.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from os import PathLike
from pathlib import Path

import torch
from gpytorch.kernels import Kernel
from gpytorch.likelihoods import Likelihood
from torch import Tensor

from sst_torch.atomic import atomic_torch_save, load_torch_file
from sst_torch.config_values import check_type, normalise_numbers
from sst_torch.cost_model import PSI_DIM, CostModel, _as_bounds, check_inside_bounds
from sst_torch.errors import ConfigError, InputDataError
from sst_torch.policies.base import Policy, check_cost_model, check_shape_space
from sst_torch.shape_space import LatentFitConfig, ShapeSpace

__all__ = ["SSTPolicy", "SSTPolicyConfig"]

DTYPE = torch.float64
_FORMAT = "sst_torch.SSTPolicy/1"


@dataclass(frozen=True)
class SSTPolicyConfig:
    """Settings of :class:`SSTPolicy`.

    Attributes:
        n_samples: ``N``, random controls scored per decision.
        kappa: Weight of the posterior std in the score ``mu + kappa * sigma``.
        refine_steps: Adam steps of gradient refinement on the best candidates (0: off).
        refine_top: How many of the best samples are refined.
        refine_lr: Adam step size, as a fraction of each psi range.
        min_separation: In :meth:`SSTPolicy.propose`, the smallest distance between two
            candidates, in psi normalised to the unit box (the box diagonal is
            ``sqrt(6) ~ 2.45``).
        seed: Seed of the random controls.
        latent_fit: Settings of the latent fit for partial clouds.
        data_candidates: Besides the ``N`` uniform samples, score the controls the cost
            model was trained on (clipped to the bounds) and this many Gaussian
            perturbations of the best observed ones (std 5 % of each psi range). In a
            6-d control space a narrow low-cost region, such as the few centimetres of
            pivot placement in which a scoop succeeds, is almost never hit by uniform
            samples, while the executed controls mark where such regions were found
            (the paper's "more informed approach" for higher-dimensional psi). 0 (the
            default, and what the committed reproduction used) gives uniform samples
            only, as in the paper.
    """

    n_samples: int = 4096
    kappa: float = 0.25
    refine_steps: int = 0
    refine_top: int = 8
    refine_lr: float = 0.02
    min_separation: float = 0.3
    seed: int = 0
    latent_fit: LatentFitConfig = field(default_factory=LatentFitConfig)
    data_candidates: int = 0

    def __post_init__(self) -> None:
        normalise_numbers(self)
        if not isinstance(self.data_candidates, int) or self.data_candidates < 0:
            raise ConfigError(f"data_candidates={self.data_candidates!r} must be an integer >= 0.")
        for name in ("n_samples", "refine_top"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name}={value!r} must be an integer >= 1.")
        if not isinstance(self.refine_steps, int) or self.refine_steps < 0:
            raise ConfigError(f"refine_steps={self.refine_steps!r} must be an integer >= 0.")
        for name in ("kappa", "min_separation"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name}={value} must be a finite number >= 0.")
        if not (math.isfinite(self.refine_lr) and self.refine_lr > 0):
            raise ConfigError(f"refine_lr={self.refine_lr} must be > 0, e.g. 0.02.")


class _FeatureSpace:
    """Stands in for the shape space where the latent is known beforehand (FSST's features,
    a collection's latents in :mod:`sst_torch.selection`): it only reports the input
    dimension, so only the ``*_latent`` methods work."""

    def __init__(self, k: int) -> None:
        self.n_components = k


class SSTPolicy(Policy):
    r"""Shape-based skill transfer: ``argmin_psi mu(theta, psi) + kappa * sigma(theta, psi)``.

    Example:
        >>> policy = SSTPolicy(shape_space=space, cost_model=model)
        >>> psi = policy.act(cloud)                     # `6`
        >>> candidates = policy.propose(cloud, 2)       # `2 x 6`: e.g. left and right

    Args:
        shape_space: The fitted shape space that encodes clouds to ``theta``.
        cost_model: The fitted cost model over ``(theta, psi)``.
        psi_bounds: A `2 x 6` tensor of the bounds random controls are drawn in, inside
            the cost model's psi bounds (e.g. one object's box within the union box the
            model was trained on); None uses the cost model's psi bounds.
        config: Settings; None means :class:`SSTPolicyConfig` defaults.
    """

    name = "SST"

    def __init__(
        self,
        *,
        shape_space: ShapeSpace,
        cost_model: CostModel,
        psi_bounds: Tensor | None = None,
        config: SSTPolicyConfig | None = None,
    ) -> None:
        if not isinstance(shape_space, _FeatureSpace):  # (FSST's features, or latents known beforehand)
            check_shape_space(shape_space)
        check_cost_model(cost_model)
        if config is not None:
            check_type(config, SSTPolicyConfig, "config", fix="pass SSTPolicyConfig(**d) for a dict d")
        if not cost_model.is_fitted:
            raise InputDataError("SSTPolicy needs a fitted cost model; call cost_model.fit first.")
        if shape_space.n_components != cost_model.dim_theta:
            raise InputDataError(
                f"The shape space has k={shape_space.n_components} but the cost model was "
                f"trained on k={cost_model.dim_theta}; use the shape space of the collection."
            )
        self.shape_space = shape_space
        self.cost_model = cost_model
        bounds = cost_model.psi_bounds if psi_bounds is None else psi_bounds
        self.psi_bounds = _as_bounds(bounds, dim=PSI_DIM, name="psi_bounds")
        check_inside_bounds(self.psi_bounds, cost_model.psi_bounds)
        self.config = config if config is not None else SSTPolicyConfig()

    # ------------------------------------------------------------------ scoring
    def latent(self, cloud: Tensor, *, partial: bool = False) -> Tensor:
        r"""The `k` latent of a `n x 3` cloud (full: CPD; partial: latent fit)."""
        cloud = torch.as_tensor(cloud)
        if cloud.dim() != 2:
            raise InputDataError(f"cloud must be one `n x 3` cloud; got shape {tuple(cloud.shape)}.")
        cloud = cloud.to(self.shape_space.canonical.dtype)
        theta = self.shape_space.encode(cloud, partial=partial, fit=self.config.latent_fit)
        # (on the cloud's device; the cost model's GP lives on its training data's)
        return theta.to(device=self.cost_model.psi_bounds.device, dtype=DTYPE).reshape(-1)

    def score(self, theta: Tensor, psi: Tensor) -> Tensor:
        r"""The upper bound ``mu + kappa * sigma`` of the cost.

        Args:
            theta: A `k` latent.
            psi: A `batch_shape x 6` tensor of controls.

        Returns:
            A `batch_shape` tensor (differentiable in ``psi``).
        """
        mean, std = self.cost_model.predict(theta, psi)
        return mean + self.config.kappa * std

    def _samples(self, seed: int) -> Tensor:
        gen = torch.Generator().manual_seed(seed)
        u = torch.rand(self.config.n_samples, PSI_DIM, generator=gen, dtype=DTYPE)
        lo, hi = self.psi_bounds
        uniform = lo + u * (hi - lo)
        n_local = self.config.data_candidates
        data_psi = self.cost_model.train_X[:, -PSI_DIM:]
        if n_local == 0 or data_psi.shape[0] == 0:
            return uniform
        best = data_psi[self.cost_model.train_Y.argsort()[:16]]
        picks = torch.randint(best.shape[0], (n_local,), generator=gen)
        noise = torch.randn(n_local, PSI_DIM, generator=gen, dtype=DTYPE) * 0.05 * (hi - lo)
        local = best[picks] + noise
        return torch.minimum(torch.maximum(torch.cat([uniform, data_psi, local]), lo), hi)

    def _scored(self, theta: Tensor, seed: int) -> tuple[Tensor, Tensor]:
        psi = self._samples(seed)
        with torch.no_grad():
            scores = torch.cat([self.score(theta, chunk) for chunk in psi.split(1024)])
        order = scores.argsort()
        return psi[order], scores[order]

    def _refine(self, theta: Tensor, psi: Tensor) -> tuple[Tensor, Tensor]:
        """Adam on ``psi`` (`m x 6`) in the unit box; returns refined psi and scores."""
        lo, hi = self.psi_bounds
        u = ((psi - lo) / (hi - lo)).detach().clone().requires_grad_(True)
        opt = torch.optim.Adam([u], lr=self.config.refine_lr)
        with torch.enable_grad():
            for _ in range(self.config.refine_steps):
                opt.zero_grad()
                self.score(theta, lo + u * (hi - lo)).sum().backward()
                opt.step()
                with torch.no_grad():
                    u.clamp_(0.0, 1.0)
        out = (lo + u * (hi - lo)).detach()
        with torch.no_grad():
            return out, self.score(theta, out)

    # ------------------------------------------------------------------ acting
    def act_latent(self, theta: Tensor) -> Tensor:
        r"""The best control for a `k` latent: a `6` float64 tensor."""
        return self.act_latent_seeds(theta, [self.config.seed])[0]

    def act_latent_seeds(self, theta: Tensor, seeds: Sequence[int]) -> Tensor:
        r"""The best control for a `k` latent under each of several sample seeds.

        Row ``i`` is what :meth:`act_latent` returns with ``config.seed = seeds[i]`` (up
        to floating-point rounding where ``refine_steps > 0``): a protocol that executes
        one latent many times, each with fresh samples, decides them all in one call.
        The refinement then runs once over every seed's best samples together; its Adam
        updates are per candidate, so each candidate moves as it would alone, at a
        fraction of the cost of one refinement per seed.

        Returns:
            A `len(seeds) x 6` float64 tensor.
        """
        seeds = _as_seeds(seeds)
        theta = _as_latent(theta, k=self.cost_model.dim_theta)
        ranked = [self._scored(theta, seed) for seed in seeds]
        if self.config.refine_steps == 0:
            return torch.stack([psi[0] for psi, _ in ranked])
        tops = [psi[: self.config.refine_top] for psi, _ in ranked]
        refined, new = self._refine(theta, torch.cat(tops))
        best, start = [], 0
        for (psi, scores), top in zip(ranked, tops):
            end = start + top.shape[0]
            candidates = torch.cat([psi[:1], refined[start:end]])
            values = torch.cat([scores[:1], new[start:end]])
            best.append(candidates[values.argmin()])
            start = end
        return torch.stack(best)

    def act(self, cloud: Tensor, *, partial: bool = False) -> Tensor:
        r"""The control with the lowest ``mu + kappa * sigma`` for a `n x 3` cloud.

        Returns:
            A `6` float64 tensor, the metric control in the object frame.
        """
        return self.act_latent(self.latent(cloud, partial=partial))

    def propose_latent(self, theta: Tensor, k: int) -> Tensor:
        r"""``k`` low-score controls at least ``min_separation`` apart, best first.

        The best are kept greedily from the ranked samples, ``min_separation`` apart, so
        the candidates are distinct modes (e.g. a left and a right pour). With
        ``refine_steps > 0``, seeds are first picked greedily, each at least half of
        ``min_separation`` from the others (``max(k, refine_top)`` of them), and refined
        by gradient steps, so each descends into its own basin of the cost; the
        candidates are then kept among the refined seeds. If fewer than ``k`` are far
        enough apart, the best remaining ones fill the list.

        Returns:
            A `k x 6` float64 tensor.
        """
        if isinstance(k, bool) or not isinstance(k, numbers.Integral) or k < 1:
            raise ConfigError(f"k={k!r} must be an integer >= 1.")
        k = int(k)
        if k > self.config.n_samples:
            raise ConfigError(f"k={k} exceeds n_samples={self.config.n_samples}; raise n_samples.")
        theta = _as_latent(theta, k=self.cost_model.dim_theta)
        psi, scores = self._scored(theta, self.config.seed)
        if not self.config.refine_steps:  # nothing moves: spread over every ranked sample
            return self._spread_filled(psi, k)
        seeds = self._spread(psi, self.config.min_separation / 2, max(k, self.config.refine_top))
        if len(seeds) < k:  # too few samples that far apart: the best of the others fill up
            chosen = set(seeds)
            seeds += [i for i in range(psi.shape[0]) if i not in chosen][: k - len(seeds)]
        psi, scores = self._refine(theta, psi[seeds])
        return self._spread_filled(psi[scores.argsort()], k)

    def _spread_filled(self, psi: Tensor, k: int) -> Tensor:
        """``k`` rows of the ranked ``psi``: greedily ``min_separation`` apart, then the
        best remaining ones where too few are."""
        keep = self._spread(psi, self.config.min_separation, k)
        rest = [i for i in range(psi.shape[0]) if i not in keep][: k - len(keep)]
        return psi[keep + rest].clone()

    def _spread(self, psi: Tensor, separation: float, k: int) -> list[int]:
        """Greedy picks (in the given order) at least ``separation`` apart in the unit box."""
        lo, hi = self.psi_bounds
        unit = (psi - lo) / (hi - lo)
        keep: list[int] = []
        for i in range(psi.shape[0]):
            if not keep or (unit[keep] - unit[i]).norm(dim=-1).min() >= separation:
                keep.append(i)
                if len(keep) == k:
                    break
        return keep

    def propose(self, cloud: Tensor, k: int, *, partial: bool = False) -> Tensor:
        r"""``k`` spread-apart low-cost candidates for a `n x 3` cloud: a `k x 6` tensor."""
        return self.propose_latent(self.latent(cloud, partial=partial), k)

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | PathLike[str]) -> None:
        """Save shape space, cost model, bounds and settings to one file (atomically)."""
        _write_policy(self, path, _FORMAT, shape_space=self.shape_space.state_dict())

    @classmethod
    def load(
        cls,
        path: str | PathLike[str],
        *,
        covar_module: Kernel | None = None,
        likelihood: Likelihood | None = None,
    ) -> SSTPolicy:
        """Load a policy written by :meth:`save` (``torch.load(weights_only=True)``).

        Args:
            path: The saved file.
            covar_module: The cost model's kernel, when it was built with a custom one
                (a fresh instance of the same structure; its values are loaded).
            likelihood: Likewise for a custom likelihood.
        """
        state, parts = _read_policy(path, _FORMAT, "SSTPolicy", part="shape_space", covar_module=covar_module,
                                     likelihood=likelihood)
        return cls(shape_space=ShapeSpace.from_state_dict(state["shape_space"]), **parts)


def _as_seeds(seeds: Sequence[int]) -> list[int]:
    """``seeds`` as a non-empty list of integers, or a ConfigError naming the bad one."""
    if isinstance(seeds, (str, bytes, numbers.Number)) or not hasattr(seeds, "__iter__"):
        raise ConfigError(f"seeds={seeds!r} must be a sequence of integer seeds, e.g. [0, 1, 2].")
    values = list(seeds)
    if not values:
        raise ConfigError("seeds is empty; give at least one integer seed, e.g. [0].")
    for seed in values:
        if isinstance(seed, bool) or not isinstance(seed, numbers.Integral) or not -(2**63) <= seed < 2**64:
            raise ConfigError(f"seeds holds {seed!r}; each seed must be an integer (torch.Generator.manual_seed's).")
    return [int(seed) for seed in values]


def _as_latent(theta: Tensor, *, k: int) -> Tensor:
    r"""``theta`` as a finite `k` float64 tensor, or an InputDataError.

    Args:
        theta: A `k` (or `1 x k`) latent of one object.
        k: The latent dimension the policy's model was trained on.
    """
    theta = torch.as_tensor(theta, dtype=DTYPE)
    if theta.numel() != k or theta.dim() > 2 or (theta.dim() == 2 and theta.shape[0] != 1):
        raise InputDataError(
            f"theta must be one `k` latent with k={k}; got shape {tuple(theta.shape)}. "
            "Encode one object with the policy's shape space."
        )
    theta = theta.reshape(-1)
    if not torch.isfinite(theta).all():
        raise InputDataError(
            f"theta contains NaN or inf ({theta.tolist()}); it would give an arbitrary "
            "control. Check the shape encoding of the object."
        )
    return theta


def _write_policy(policy: SSTPolicy, path: str | PathLike[str], fmt: str, **space: object) -> None:
    """Save ``policy``'s cost model, bounds and settings, and its shape representation ``space``."""
    atomic_torch_save(
        {
            "format": fmt,
            **space,
            "cost_model": policy.cost_model.state(),
            "psi_bounds": policy.psi_bounds,
            "config": asdict(policy.config),
        },
        Path(path),
    )


def _read_policy(
    path: str | PathLike[str],
    fmt: str,
    kind: str,
    *,
    part: str,
    covar_module: Kernel | None = None,
    likelihood: Likelihood | None = None,
) -> tuple[dict, dict[str, object]]:
    """The saved state at ``path``, and the constructor arguments every policy shares
    (the cost model rebuilt with ``covar_module`` and ``likelihood`` where it had custom ones);
    ``part`` is the key of the policy's own part (its shape space, FSST's features)."""
    state = load_torch_file(path, what=f"a saved {kind}", writer=f"{kind}.save")
    if not isinstance(state, dict) or state.get("format") != fmt:
        found = state.get("format") if isinstance(state, dict) else None
        # (every sst_torch file's format is "sst_torch.<class>/<version>")
        sst_file = isinstance(found, str) and found.startswith("sst_torch.")
        other = found[len("sst_torch."):].split("/")[0] if sst_file else None
        if other == kind:
            raise InputDataError(
                f"{path} is a saved {kind} of format {found!r}, which this version of sst_torch does not read (it "
                f"reads {fmt!r}); load it with the version that saved it."
            )
        raise InputDataError(
            f"{path} is not a saved {kind} (format {fmt!r}); "
            + (f"it holds a saved {other}: load it with {other}.load." if other else f"found format {found!r}.")
        )
    missing = sorted({"cost_model", "psi_bounds", "config", part} - state.keys())
    if missing:
        raise InputDataError(f"{path}: the saved {kind} is damaged (it lacks {missing}); save it again.")
    try:
        model = CostModel.from_state(state["cost_model"], covar_module=covar_module, likelihood=likelihood)
    except InputDataError as exc:
        raise InputDataError(f"{path}: {exc} ({kind}.load takes covar_module= and likelihood=)") from None
    parts = {
        "cost_model": model,
        "psi_bounds": state["psi_bounds"],
        "config": _config_from_dict(state["config"]),
    }
    return state, parts


def _config_from_dict(config: dict[str, object]) -> SSTPolicyConfig:
    """The :class:`SSTPolicyConfig` of ``asdict(config)``, as saved by :meth:`SSTPolicy.save`."""
    config = dict(config)
    config["latent_fit"] = LatentFitConfig(**config["latent_fit"])
    return SSTPolicyConfig(**config)
