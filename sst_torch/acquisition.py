"""BoTorch UCB acquisition and the self-supervised data-collection loop (GP-UCB).

Use :func:`propose_controls` to pick the next control(s) ``psi`` for an object of known
latent shape ``theta``: BoTorch's ``UpperConfidenceBound(model, beta, maximize=False)``
(or ``qUpperConfidenceBound`` on the negated cost for a batch of ``q``), optimised with
``optimize_acqf(..., fixed_features=...)`` so that only the 6 psi dims move. Use
:func:`collect` to run the whole loop of the paper (section V.A): start from each
object's expert demonstrations, then, round after round, propose by UCB for every
object, execute the batch through the :class:`~sst_torch.runner.Runner`, and refit the
:class:`~sst_torch.cost_model.CostModel` on all data. The :class:`Dataset` is saved
atomically after every batch, and ``resume=True`` continues it.
"""

from __future__ import annotations

import copy
import math
import pickle
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, fields
from os import PathLike
from pathlib import Path
from typing import Any

import numpy as np
import torch
from botorch.acquisition import UpperConfidenceBound, qUpperConfidenceBound
from botorch.acquisition.objective import LinearMCObjective
from botorch.optim import optimize_acqf
from botorch.sampling import SobolQMCNormalSampler
from botorch.utils.sampling import draw_sobol_samples
from torch import Tensor

from sst_torch.atomic import atomic_torch_save, load_torch_file, unwritable_folder
from sst_torch.config_values import check_choices, check_seed, normalise_numbers
from sst_torch.cost_model import PSI_DIM, CostModel, CostModelConfig, _as_bounds, check_inside_bounds
from sst_torch.errors import ConfigError, DroppedDataWarning, ImputedDataWarning, InputDataError
from sst_torch.runner import Job, JobResult, Runner
from sst_torch.trust_region import TrustRegionConfig, region_box, region_length

__all__ = [
    "AcquisitionConfig",
    "CollectionConfig",
    "Dataset",
    "check_cross_demonstrations",
    "collect",
    "companion_path",
    "model_checkpoint_path",
    "TaskSpec",
    "job_seed",
    "model_costs",
    "propose_controls",
    "read_task",
]

DTYPE = torch.float64
#: The exploration schedules of :class:`AcquisitionConfig` (``beta_schedule``).
BETA_SCHEDULES = ("constant", "gp-ucb")
_FORMAT = "sst_torch.Dataset/1"


@dataclass(frozen=True)
class AcquisitionConfig:
    """Settings of :func:`propose_controls`.

    Attributes:
        beta: UCB trade-off; the bound is ``mu - sqrt(beta_t) * sigma`` on the cost.
            With ``beta_schedule="constant"``, ``beta_t = beta`` in every round; with
            ``"gp-ucb"``, ``beta`` scales the schedule (see :meth:`beta_at`).
        beta_schedule: ``"constant"`` (default; the committed results use it) or
            ``"gp-ucb"``: the exploration weight of Srinivas et al. (2010), the GP-UCB
            paper the SST paper cites, in the form for a continuous box of ``d`` searched
            dims (Theorem 2 with its constants dropped, as in Brochu et al., 2010):
            ``beta_t = (beta / 2) * 2 log(t^(d/2 + 2) pi^2 / (3 delta))``, where ``t`` is
            the index of the object's next execution after its demonstrations (1, 2, ...)
            and ``d = 6`` (theta is fixed). ``beta = 2`` gives the theorem's schedule;
            Srinivas et al. ran their experiments with it scaled down by 5 (``beta = 0.4``).
        delta: The schedule's confidence parameter, in (0, 1) (``"gp-ucb"`` only).
        batch: ``q``, the controls proposed at once (``q > 1`` uses qUCB).
        num_restarts: Restarts of the acquisition optimiser.
        raw_samples: Raw samples for the optimiser's initial conditions.
        mc_samples: Quasi-MC samples of qUCB (``batch > 1`` only).
    """

    beta: float = 2.0
    beta_schedule: str = "constant"
    delta: float = 0.1
    batch: int = 1
    num_restarts: int = 8
    raw_samples: int = 256
    mc_samples: int = 256

    def __post_init__(self) -> None:
        normalise_numbers(self)
        if not (isinstance(self.beta, (int, float)) and math.isfinite(self.beta) and self.beta >= 0):
            raise ConfigError(f"beta={self.beta} must be a finite number >= 0 (e.g. 2.0).")
        check_choices(self, {"beta_schedule": BETA_SCHEDULES})
        if not (isinstance(self.delta, (int, float)) and 0 < self.delta < 1):
            raise ConfigError(f"delta={self.delta!r} must be a number in (0, 1) (e.g. 0.1), the schedule's confidence.")
        for name in ("batch", "num_restarts", "raw_samples", "mc_samples"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name}={value!r} must be an integer >= 1.")
        if self.raw_samples < self.num_restarts:
            raise ConfigError(
                f"raw_samples={self.raw_samples} must be at least num_restarts={self.num_restarts}: the optimiser "
                "starts its restarts from the best raw samples."
            )

    def beta_at(self, step: int) -> float:
        """``beta_t`` for the object's ``step``-th execution after its demonstrations
        (``step >= 1``). A batch of ``q`` controls takes the ``beta_t`` of its first."""
        if isinstance(step, bool) or not isinstance(step, (int, np.integer)) or step < 1:
            raise InputDataError(f"step={step!r} must be an integer >= 1 (1: the first execution after the demonstrations).")
        step = int(step)
        if self.beta_schedule == "constant":
            return float(self.beta)
        d = PSI_DIM
        return float(self.beta) * math.log(step ** (d / 2 + 2) * math.pi**2 / (3 * self.delta))


def propose_controls(
    model: CostModel,
    theta: Tensor,
    *,
    config: AcquisitionConfig | None = None,
    psi_bounds: Tensor | None = None,
    seed: int = 0,
    step: int = 1,
) -> Tensor:
    r"""The next control(s) to try on an object of latent shape ``theta``, by UCB.

    Args:
        model: A fitted cost model.
        theta: A `k` latent, held fixed while psi is optimised.
        config: Settings; None means defaults (``q = config.batch``).
        psi_bounds: A `2 x 6` tensor of this object's control bounds (inside the
            model's); None uses the model's psi bounds.
        seed: Seed of the optimiser's random initial conditions and qUCB's samples.
        step: The index of the object's next execution after its demonstrations (1,
            2, ...), which sets ``beta_t`` under ``config.beta_schedule="gp-ucb"``; a
            batch of ``q`` takes the ``beta_t`` of its first execution.

    Returns:
        A `q x 6` float64 tensor of metric controls inside the model's psi bounds.
    """
    config = config if config is not None else AcquisitionConfig()
    if model.model is None:
        raise InputDataError("propose_controls needs a fitted cost model; call model.fit first.")
    theta = torch.as_tensor(theta, dtype=DTYPE).reshape(-1)
    k = model.dim_theta
    if theta.shape[0] != k or not torch.isfinite(theta).all():
        raise InputDataError(f"theta must be a finite `k` tensor with k={k}; got {theta.tolist()}.")
    q = config.batch
    beta = config.beta_at(step)
    if q == 1:
        acq = UpperConfidenceBound(model.model, beta=beta, maximize=False)
    else:
        acq = qUpperConfidenceBound(
            model.model,
            beta=beta,
            sampler=SobolQMCNormalSampler(torch.Size([config.mc_samples]), seed=seed),
            objective=LinearMCObjective(weights=-torch.ones(1, dtype=DTYPE)),
        )
    bounds = model.bounds.clone()
    if psi_bounds is not None:
        bounds[:, k:] = _as_bounds(psi_bounds, dim=PSI_DIM, name="psi_bounds")
        check_inside_bounds(bounds[:, k:], model.psi_bounds)
    bounds[0, :k] = torch.minimum(bounds[0, :k], theta)
    bounds[1, :k] = torch.maximum(bounds[1, :k], theta)
    with torch.random.fork_rng(), warnings.catch_warnings():
        torch.manual_seed(seed)
        warnings.simplefilter("ignore", category=RuntimeWarning)
        candidates, _ = optimize_acqf(
            acq,
            bounds=bounds,
            q=q,
            num_restarts=config.num_restarts,
            raw_samples=config.raw_samples,
            fixed_features={i: float(theta[i]) for i in range(k)},
        )
    psi = candidates.detach().reshape(q, -1)[:, k:]
    return torch.clamp(psi, bounds[0, k:], bounds[1, k:])


def derive_seed(*parts: int) -> int:
    """A reproducible, well-mixed 31-bit seed from integers (e.g. a run's seed and indices), each >= 0.

    Beware: numpy's ``SeedSequence`` pads entropy shorter than 4 words with zeros, so
    up to 4 parts trailing zeros do not count (``derive_seed(s, i) == derive_seed(s, i,
    0)``), and an integer of ``2**32`` or more is split into 32-bit words
    (``derive_seed(2**32) == derive_seed(0, 1)``). For a new use, append a tag of its
    own that is not 0 (the protocol tags with 3, 5, 7 and 11; its collection seed,
    ``derive_seed(seed, rep)``, has none). The scheme is kept as it is because every
    cached simulation and committed result is keyed by these seeds.
    """
    if any(int(p) < 0 for p in parts):
        raise ConfigError(f"derive_seed takes integers >= 0 (a seed and indices); got {list(parts)}.")
    return int(np.random.SeedSequence([int(p) for p in parts]).generate_state(1)[0] >> 1)


def job_seed(seed: int, object_index: int, execution: int) -> int:
    """A reproducible, well-mixed 31-bit env seed for one execution."""
    return derive_seed(seed, object_index, execution)


def model_costs(cost: Tensor, anomaly: Sequence[bool]) -> Tensor:
    """The costs a cost model is fitted on: ``cost``, with each anomalous row at the
    highest valid cost (finite, not anomalous) among them.

    An anomalous execution's own cost describes the simulator's failure (a launched
    patty's 11-14 m), so it is not used. It is not dropped either: a dropped control
    leaves the model unchanged, so UCB proposes it, or one next to it, again, and on a
    held-out cup one collection repeated a single anomalous control 19 times. At the
    worst valid cost the model learns to avoid it, as it would a failure. With no valid
    cost among them the anomalous rows are NaN (dropped, with a warning, by the fit);
    NaN and inf costs (failed simulations) stay as they are.

    Args:
        cost: A `n` tensor of simulated costs.
        anomaly: Whether the env flagged each of them anomalous.
    """
    flags = torch.as_tensor(list(anomaly), dtype=torch.bool).reshape(cost.shape)
    valid = torch.isfinite(cost) & ~flags
    worst = cost[valid].max() if valid.any() else torch.tensor(math.nan, dtype=cost.dtype)
    return torch.where(flags, worst.to(cost), cost)


#: The sources of the rows that count in an object's ``CollectionConfig.iterations``.
COUNTED_SOURCES = ("ucb", "sobol", "cross_demo")


@dataclass
class Dataset:
    """Executions ``(object, theta, psi, cost)`` collected for the cost model.

    Attributes:
        objects: Object name of each row.
        theta: A `n x k` float64 tensor of latents.
        psi: A `n x 6` float64 tensor of metric controls.
        cost: A `n` float64 tensor; NaN where the simulation failed (kept on record,
            dropped by the cost model).
        seeds: The env seed of each row.
        source: ``"demo"``, ``"cross_demo"`` (another object's demonstration, see
            :attr:`CollectionConfig.cross_demonstrations`), ``"sobol"`` (space-filling)
            or ``"ucb"`` for each row; an adapted dataset's trials
            (:func:`~sst_torch.adaptation.adapt`) add ``"transfer"``, ``"initial"``,
            ``"ucb"`` and ``"random"``.
        rounds: The collection round of each row (0: demonstrations).
        errors: The runner's error for each row, or None.
        anomaly: Whether the env flagged each row's simulation as anomalous
            (``info["anomaly"]``: e.g. the patty pushed through the table and launched
            at 5 m/s, with a cost of 11-14 m). Such a cost describes a simulator
            failure, not the control, but the control did make the simulator fail, so
            :attr:`model_cost` gives the row the dataset's highest valid cost.
        config: The collection configuration, as plain values.
    """

    objects: list[str] = field(default_factory=list)
    theta: Tensor = field(default_factory=lambda: torch.empty(0, 0, dtype=DTYPE))
    psi: Tensor = field(default_factory=lambda: torch.empty(0, PSI_DIM, dtype=DTYPE))
    cost: Tensor = field(default_factory=lambda: torch.empty(0, dtype=DTYPE))
    seeds: list[int] = field(default_factory=list)
    source: list[str] = field(default_factory=list)
    rounds: list[int] = field(default_factory=list)
    errors: list[str | None] = field(default_factory=list)
    anomaly: list[bool] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        # rows of datasets saved before the flag existed count as not anomalous
        self.anomaly = list(self.anomaly) + [False] * (len(self.objects) - len(self.anomaly))
        self._check_rows()

    def _check_rows(self) -> None:
        """Refuse columns of different lengths (one entry per row in each)."""
        n = len(self.objects)
        lengths = {
            "theta": self.theta.shape[0],
            "psi": self.psi.shape[0], "cost": self.cost.shape[0], "seeds": len(self.seeds),
            "source": len(self.source), "rounds": len(self.rounds), "errors": len(self.errors),
            "anomaly": len(self.anomaly),
        }
        off = {name: count for name, count in lengths.items() if count != n}
        if off:
            raise InputDataError(
                f"the dataset's columns disagree: objects has {n} rows, but {off}; a dataset holds one entry "
                "per row in each column (for a damaged file: load the original, or collect it again)."
            )

    def __len__(self) -> int:
        return len(self.objects)

    @property
    def model_cost(self) -> Tensor:
        """What the cost model is fitted on: :attr:`cost`, with each anomalous row at the
        highest valid cost of the dataset (:func:`model_costs`)."""
        return model_costs(self.cost, self.anomaly)

    @property
    def valid_cost(self) -> Tensor:
        """:attr:`cost` with NaN at anomalous rows: the simulated outcomes that are real,
        for reporting (a best cost, a success) rather than fitting."""
        flags = torch.tensor(self.anomaly, dtype=torch.bool)
        return torch.where(flags, torch.full_like(self.cost, math.nan), self.cost)

    def append(
        self,
        *,
        objects: Sequence[str],
        theta: Tensor,
        psi: Tensor,
        results: Sequence[JobResult],
        seeds: Sequence[int],
        source: str,
        round_index: int,
    ) -> None:
        """Add one batch of executions (one row per result)."""
        counts = {"objects": len(objects), "seeds": len(seeds)}
        if any(c != len(results) for c in counts.values()):
            raise InputDataError(
                f"append: {counts} for {len(results)} results; give one object and one seed per result."
            )
        try:
            theta = torch.as_tensor(theta, dtype=DTYPE).reshape(len(results), -1)
            psi = torch.as_tensor(psi, dtype=DTYPE).reshape(len(results), PSI_DIM)
        except RuntimeError:
            raise InputDataError(
                f"append: theta {tuple(torch.as_tensor(theta).shape)} and psi {tuple(torch.as_tensor(psi).shape)} "
                f"must hold one `k` latent and one `6` control per result ({len(results)})."
            ) from None
        if len(self) and theta.shape[1] != self.theta.shape[1]:
            raise InputDataError(
                f"append: {theta.shape[1]}-d latents, but the dataset holds {self.theta.shape[1]}-d ones; encode "
                "with the dataset's shape space."
            )
        cost = torch.tensor([r.cost for r in results], dtype=DTYPE)
        self.theta = theta if len(self) == 0 else torch.cat([self.theta, theta])
        self.psi = torch.cat([self.psi, psi])
        self.cost = torch.cat([self.cost, cost])
        self.objects += list(objects)
        self.seeds += [int(s) for s in seeds]
        self.source += [source] * len(results)
        self.rounds += [round_index] * len(results)
        self.errors += [r.error for r in results]
        self.anomaly += [r.anomaly for r in results]

    @property
    def adapted_objects(self) -> list[str]:
        """The objects an adapted dataset holds trials on, in the order they were adapted
        (its record's ``"adaptations"``, from :func:`~sst_torch.adaptation.adapt`; none
        for a collection)."""
        return [a.get("object") for a in self.config.get("adaptations", [])]

    def joined(self, other: Dataset, *, config: Mapping[str, Any] | None = None) -> Dataset:
        """A new dataset: this one's rows, then ``other``'s (``other``'s latents must have
        this one's `k`), with ``config`` as its record (default: this one's)."""
        if len(self) and len(other) and other.theta.shape[1] != self.theta.shape[1]:
            raise InputDataError(
                f"cannot join a dataset of {other.theta.shape[1]}-d latents to one of {self.theta.shape[1]}-d "
                "latents: they live in different shape spaces."
            )
        # (an empty dataset's latents are `0 x 0`)
        parts = [d.theta for d in (self, other) if len(d)]
        theta = torch.cat(parts) if parts else self.theta
        return Dataset(
            objects=self.objects + other.objects, theta=theta, psi=torch.cat([self.psi, other.psi]),
            cost=torch.cat([self.cost, other.cost]), seeds=self.seeds + other.seeds,
            source=self.source + other.source, rounds=self.rounds + other.rounds, errors=self.errors + other.errors,
            anomaly=self.anomaly + other.anomaly,
            config=copy.deepcopy(dict(self.config if config is None else config)),
        )

    def count(self, name: str, *, source: str | None = None) -> int:
        """Rows of object ``name`` (optionally of one source)."""
        return sum(o == name and (source is None or s == source) for o, s in zip(self.objects, self.source))

    def counted(self, name: str) -> int:
        """Rows of object ``name`` that count in its collection's ``iterations``
        (:data:`COUNTED_SOURCES`: UCB's, the space-filling ones and other objects'
        demonstrations; not its own demonstrations, nor an adaptation's ``"transfer"``,
        ``"initial"`` and ``"random"`` trials, though its ``"ucb"`` ones count)."""
        return sum(self.count(name, source=s) for s in COUNTED_SOURCES)

    @property
    def policy_objects(self) -> list[str]:
        """The objects the dataset was collected on: its record's ``"objects"`` (an
        adapted dataset's rows hold trials on other objects too, which are not policy
        objects), or, for a dataset saved without it, its rows' objects in order."""
        return list(self.config.get("objects") or dict.fromkeys(self.objects))

    def unfinished(self) -> dict[str, int]:
        """``{object: counted rows}`` for each object the collection was run on that holds
        fewer than the collection's ``iterations``: a collection stopped before it
        finished (``collect(..., resume=True)``, ``collect.py --resume``, finishes it).
        Empty for a finished collection, and for a dataset without a collection record."""
        iterations = self.config.get("collection", {}).get("iterations")
        if not isinstance(iterations, int):
            return {}
        return {name: n for name in self.policy_objects if (n := self.counted(name)) < iterations}

    def save(self, path: str | PathLike[str]) -> None:
        """Save atomically (temp file, fsync, rename); loadable with ``weights_only=True``."""
        atomic_torch_save({"format": _FORMAT, **asdict(self)}, Path(path))

    @classmethod
    def load(cls, path: str | PathLike[str]) -> Dataset:
        """Load a dataset written by :meth:`save` (on the CPU)."""
        state = load_torch_file(path, what="a saved SST dataset", writer="Dataset.save")
        found = state.pop("format", None) if isinstance(state, dict) else None
        if isinstance(found, str) and found.startswith("sst_torch.Dataset/") and found != _FORMAT:
            raise InputDataError(
                f"{path} is a saved SST dataset of format {found!r}, which this version of sst_torch does not read "
                f"(it reads {_FORMAT!r}); load it with the version that saved it."
            )
        if found != _FORMAT:
            raise InputDataError(f"{path} is not a saved SST dataset (format {_FORMAT!r}).")
        unknown = sorted(set(state) - {f.name for f in fields(cls)})
        if unknown:
            raise InputDataError(
                f"{path} holds fields {unknown} that this version of sst_torch does not know; load it with the "
                "version that saved it."
            )
        try:
            return cls(**state)
        except InputDataError as exc:
            raise InputDataError(f"{path}: {exc}") from None


@dataclass(frozen=True)
class CollectionConfig:
    """Settings of :func:`collect`.

    Attributes:
        env_id: The Gymnasium id of the skill.
        iterations: Executions per object after its demonstrations (50 in the paper):
            ``initial`` space-filling ones, then UCB ones.
        initial: Space-filling controls per object (a scrambled Sobol sequence in the
            object's control bounds, seeded), executed with the demonstrations in
            round 0 and counted in ``iterations``. 0 (the paper's protocol): UCB only.
            They show the model the failures a random control meets, which
            demonstrations and UCB, both near good controls, rarely do.
        cross_demonstrations: Also execute, in round 0, every other policy object's
            demonstrations on each object (clamped into the object's control bounds),
            counted in ``iterations``. Off (the paper's protocol): an object's data then
            start near its own demonstrations, so the GP rarely sees one control on two
            shapes and can explain costs by the control alone. These executions show it
            directly how a control's cost changes with the shape. ``collect`` raises
            ``ConfigError`` if they and ``initial`` exceed ``iterations``. Measured on
            both protocols, it made SST worse (``results/README.md``): most of these
            executions fail, which made the GP find the scooping costs noisier and
            sent UCB away from the good pours.
        trust_region: ``None`` (the paper's protocol): UCB searches each object's whole
            control box. A :class:`~sst_torch.trust_region.TrustRegionConfig`: UCB
            searches a TuRBO-style box around the best control executed on the object so
            far (lowest cost left in the model), which grows after improving rounds and
            shrinks after failing ones; its side length is replayed from the dataset,
            so resuming proposes what an uninterrupted run would. Measured on both
            protocols (``results/README.md``): on scooping it helped SST a little, but
            its UCB found 11 scoops in 1000 executions and SST still never scooped; on
            pouring the collection poured as often, but SST chose worse on new cups.
        seed: Seed of every random choice (env seeds and the acquisition optimiser).
        acquisition: UCB settings (``beta``, ``batch`` q, optimiser effort).
        cost_model: Cost-model settings.
        env_module: The module that registers ``env_id`` (imported by the workers).
        env_kwargs: ``gymnasium.make`` keyword arguments (JSON values).
    """

    env_id: str
    iterations: int = 50
    initial: int = 0
    cross_demonstrations: bool = False
    trust_region: TrustRegionConfig | None = None
    seed: int = 0
    acquisition: AcquisitionConfig = field(default_factory=AcquisitionConfig)
    cost_model: CostModelConfig = field(default_factory=CostModelConfig)
    env_module: str = "envs"
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.env_kwargs is None:
            object.__setattr__(self, "env_kwargs", {})  # (as read_task takes it)
        normalise_numbers(self)
        check_seed(self.seed)
        if not isinstance(self.env_kwargs, Mapping):
            raise ConfigError(f"env_kwargs must be a dict of gym.make keyword arguments (or None); got {self.env_kwargs!r}.")
        if not isinstance(self.iterations, int) or self.iterations < 0:
            raise ConfigError(f"iterations={self.iterations!r} must be an integer >= 0.")
        if not isinstance(self.initial, int) or not 0 <= self.initial <= self.iterations:
            raise ConfigError(
                f"initial={self.initial!r} must be an integer in [0, iterations={self.iterations}]: "
                "the space-filling controls are counted in the iterations."
            )
        if not isinstance(self.cross_demonstrations, bool):
            raise ConfigError(f"cross_demonstrations={self.cross_demonstrations!r} must be True or False.")
        if self.trust_region is not None and not isinstance(self.trust_region, TrustRegionConfig):
            raise ConfigError(
                f"trust_region={self.trust_region!r} must be None (the whole box) or a TrustRegionConfig."
            )
        if not isinstance(self.acquisition, AcquisitionConfig):
            raise TypeError("acquisition must be an AcquisitionConfig.")
        if not isinstance(self.cost_model, CostModelConfig):
            raise TypeError("cost_model must be a CostModelConfig.")

    def to_dict(self) -> dict[str, Any]:
        """Plain values, for the dataset's record."""
        out = asdict(self)
        out["env_kwargs"] = dict(self.env_kwargs)
        return out


def _differences(stored: Mapping[str, Any], given: Mapping[str, Any], default: Mapping[str, Any], prefix: str = "") -> list[str]:
    """Each setting of ``given`` that differs from ``stored`` (absent there: ``default``,
    what a dataset saved before the setting existed was collected with). Nested groups
    are compared setting by setting, a group against None (or ``env_kwargs``) as a whole;
    ``iterations`` may grow."""
    out = []
    for key, value in given.items():
        name = f"{prefix}{key}"
        before = stored[key] if key in stored else default.get(key)
        if isinstance(value, Mapping) and isinstance(before, Mapping) and key != "env_kwargs":
            sub_default = default.get(key) if isinstance(default.get(key), Mapping) else {}
            out += _differences(before, value, sub_default, f"{name}.")
        elif before != value and not (name == "iterations" and isinstance(before, int) and value >= before):
            out.append(f"{name}: {before!r} in the dataset, {value!r} given")
    return out


def _inputs_record(
    objects: Sequence[str],
    demonstrations: Mapping[str, Tensor],
    psi_bounds: Tensor,
    theta_bounds: Tensor,
    object_psi_bounds: Mapping[str, Tensor] | None,
) -> dict[str, Any]:
    """The collection's inputs beside its settings, as plain lists: the boxes and the
    demonstrations of the collected objects."""
    def rows(t: Tensor) -> list:
        return torch.as_tensor(t, dtype=DTYPE).tolist()

    return {
        "psi_bounds": rows(psi_bounds),
        "theta_bounds": rows(theta_bounds),
        "object_psi_bounds": None if object_psi_bounds is None else {
            name: rows(object_psi_bounds[name]) for name in objects if name in object_psi_bounds
        },
        "demonstrations": {name: rows(demonstrations[name]) for name in objects},
    }


def _same_numbers(a: Any, b: Any) -> bool:
    """Whether two nested lists (or dicts of them, or None) hold the same numbers, to 1e-9."""
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        return a.keys() == b.keys() and all(_same_numbers(a[k], b[k]) for k in a)
    if a is None or b is None:
        return a is b
    ta, tb = torch.as_tensor(a, dtype=DTYPE), torch.as_tensor(b, dtype=DTYPE)
    return ta.shape == tb.shape and torch.allclose(ta, tb, rtol=1e-9, atol=1e-12)


def _object_names(objects: Sequence[str], *, empty: str) -> list[str]:
    """``objects`` as a list of names: a bare string (a sequence of one-letter names) and
    an empty list are refused, the latter with ``empty`` as what to give instead."""
    if isinstance(objects, str):
        raise InputDataError(f"objects must be a list of names; got the string {objects!r}: pass [{objects!r}].")
    names = list(objects)
    if not names:
        raise InputDataError(f"objects is empty; give {empty}.")
    return names


def _check_resumable(
    data: Dataset, path: Path, config: CollectionConfig, objects: Sequence[str], thetas: Tensor, inputs: Mapping[str, Any]
) -> None:
    """Raise if the dataset at ``path`` was collected with other settings, objects, latents,
    boxes or demonstrations."""
    if data.adapted_objects:
        raise ConfigError(
            f"resume: {path} is an adapted collection (it holds adaptation trials on {data.adapted_objects}, "
            "from sst_torch.adaptation.adapt or transfer.py --adapted-out); collect resumes only a dataset it "
            "wrote: resume the original collection, or write to a new output path."
        )
    stored = data.config.get("collection", {})
    default = CollectionConfig(env_id=config.env_id).to_dict()
    differ = _differences(stored, config.to_dict(), default)
    if data.config.get("objects") != list(objects):
        differ.insert(0, f"objects: {data.config.get('objects')} in the dataset, {list(objects)} given")
    else:
        rows = torch.tensor([objects.index(o) for o in data.objects], dtype=torch.long)
        if len(data) and (data.theta.shape[1] != thetas.shape[1] or not torch.allclose(data.theta, thetas[rows], rtol=1e-6, atol=1e-9)):
            differ.append(
                "theta: the objects' latents differ from the dataset's (another shape space: pass the one it was "
                "collected in; collect.py resumes in the one saved beside the dataset, which is still the earlier "
                "run's if an --overwrite run in another shape space stopped right after its first save, so start "
                "that run again with --overwrite)"
            )
    before = data.config.get("inputs")
    if isinstance(before, Mapping):  # (datasets saved before the inputs were recorded are not checked)
        differ += [
            f"{key}: other values than the dataset's"
            for key, value in inputs.items()
            if key in before and not _same_numbers(before[key], value)
        ]
    if differ:
        raise ConfigError(
            f"resume: {path} was collected with other settings ({'; '.join(differ)}); resume with the "
            "same settings (iterations may grow) or write to a new output path."
        )


def collect(
    *,
    objects: Sequence[str],
    thetas: Tensor,
    demonstrations: Mapping[str, Tensor],
    psi_bounds: Tensor,
    theta_bounds: Tensor,
    runner: Runner,
    config: CollectionConfig,
    object_psi_bounds: Mapping[str, Tensor] | None = None,
    output: str | PathLike[str] | None = None,
    resume: bool = False,
    overwrite: bool = False,
    on_batch: Callable[[Dataset, CostModel], None] | None = None,
    on_save: Callable[[Dataset], None] | None = None,
) -> tuple[Dataset, CostModel]:
    r"""Self-supervised GP-UCB data collection over the policy objects.

    Round 0 executes every object's demonstrations (and, when set, the other objects'
    demonstrations and ``config.initial`` space-filling controls per object). Each
    later round proposes, for every object that has UCB executions left, ``q`` controls
    by UCB with its theta fixed, runs them all as one runner batch, saves the dataset
    and refits the cost model on all data. With ``output``, each fitted model is saved
    too, next to the dataset (:func:`model_checkpoint_path`), so a resumed run
    continues from the same model, including a warm-started one
    (``CostModelConfig.warm_start``), whose fit depends on the previous fits: a resumed
    run proposes the same controls as an uninterrupted one (and hits the runner's
    cache).

    Args:
        objects: Names of the policy objects.
        thetas: A `n_objects x k` tensor of their latents.
        demonstrations: Each object's expert demonstrations, a `d x 6` metric tensor.
        psi_bounds: A `2 x 6` tensor of control bounds (from the env).
        theta_bounds: A `2 x k` tensor of latent bounds (from the shape space).
        object_psi_bounds: Optional `2 x 6` control bounds of each object (the env's
            action box for it); UCB proposals stay inside them.
        runner: Executes the simulations.
        config: Collection settings.
        output: Where the dataset is saved after every batch (None: not saved).
        resume: Continue the dataset at ``output`` if it exists.
        overwrite: Start afresh and replace an existing dataset at ``output`` (and its
            saved model) when it is first saved. Without ``resume`` or ``overwrite``,
            an existing ``output`` is an error, so no collection is lost to a
            forgotten flag.
        on_batch: Called after every refit with the dataset and the refitted model: once
            after round 0 (the demonstrations, and the cross demonstrations and
            space-filling controls where set), then after every UCB batch.
        on_save: Called with the dataset right after every save at ``output``; the first
            call comes once the output has been accepted (a refused resume or a
            refused setting makes none) and holds the first round's executions: the
            place to write, or remove, files kept beside the dataset.

    Returns:
        The dataset and the cost model fitted on all of it.
    """
    thetas = torch.as_tensor(thetas, dtype=DTYPE, device="cpu")  # (a shape space's CUDA latents too)
    objects = _object_names(objects, empty="the objects to collect on")
    if thetas.dim() != 2 or thetas.shape[0] != len(objects) or len(objects) == 0:
        raise InputDataError(
            f"thetas must be `n_objects x k` with n_objects={len(objects)} >= 1; got {tuple(thetas.shape)}."
        )
    if not torch.isfinite(thetas).all():
        bad = sorted({objects[i] for i in (~torch.isfinite(thetas)).nonzero()[:, 0].tolist()})
        raise InputDataError(f"thetas of {bad} contain NaN or inf; check their shape encoding.")
    if len(set(objects)) != len(objects):
        raise InputDataError(f"objects must be distinct; got {list(objects)}.")
    psi_bounds = _as_bounds(psi_bounds, dim=PSI_DIM, name="psi_bounds")
    theta_bounds = _as_bounds(theta_bounds, dim=thetas.shape[1], name="theta_bounds")
    for name in objects:
        if name not in demonstrations:
            raise InputDataError(f"No demonstrations for object {name!r}; every object needs at least one.")
        demo = torch.as_tensor(demonstrations[name], dtype=DTYPE)
        if demo.numel() == 0 or demo.shape[-1] != PSI_DIM or demo.dim() > 2 or not torch.isfinite(demo).all():
            raise InputDataError(
                f"The demonstrations of {name!r} must be a non-empty, finite `d x {PSI_DIM}` tensor; "
                f"got shape {tuple(demo.shape)}."
            )
    for name, bounds in (object_psi_bounds or {}).items():
        where = f"object_psi_bounds[{name!r}]"
        check_inside_bounds(_as_bounds(bounds, dim=PSI_DIM, name=where), psi_bounds, name=where,
                            within="collect's psi_bounds (the cost model's)")
    cross = []
    if config.cross_demonstrations:
        cross = _cross_demonstrations(objects, demonstrations, psi_bounds, object_psi_bounds)
    if cross:
        check_cross_demonstrations(objects, demonstrations, config)
    out_path = None if output is None else Path(output)
    record = {
        "collection": config.to_dict(),
        "objects": list(objects),
        # what a resume must be given again (datasets saved before this key resume unchecked)
        "inputs": _inputs_record(objects, demonstrations, psi_bounds, theta_bounds, object_psi_bounds),
    }

    if resume and overwrite:
        raise ConfigError("resume=True continues the dataset at output and overwrite=True replaces it; pass one.")
    if out_path is not None and out_path.exists() and not (resume or overwrite):
        raise ConfigError(
            f"{out_path} exists; pass resume=True "
            "(--resume) to continue it, overwrite=True (--overwrite) to replace it, or another output."
        )
    if out_path is not None and (folder := unwritable_folder(out_path)) is not None:
        raise ConfigError(
            f"output {out_path}: no file can be created in {folder} (permissions, or a read-only file system); "
            "choose another output."
        )
    if resume and out_path is not None and out_path.exists():
        data = Dataset.load(out_path)
        _check_resumable(data, out_path, config, objects, thetas, record["inputs"])
    else:
        data = Dataset(config=record)
    data.config = record
    model_path = None if out_path is None else model_checkpoint_path(out_path)
    # with overwrite, the old dataset's model goes when the new dataset first replaces it
    stale_model = overwrite and model_path is not None and model_path.exists()

    def job(i: int, psi: Tensor, execution: int) -> Job:
        return Job(
            config.env_id,
            objects[i],
            tuple(psi.tolist()),
            seed=job_seed(config.seed, i, execution),
            env_kwargs=config.env_kwargs,
            env_module=config.env_module,
        )

    def run_round(batch: list[tuple[int, Tensor]], source: str, round_index: int) -> None:
        jobs = []
        for i, psi in batch:
            # execution index: rows of this object so far plus earlier ones in this batch
            done = data.count(objects[i]) + sum(1 for j in jobs if j.object == objects[i])
            jobs.append(job(i, psi, done))
        results = runner.run(jobs)
        data.append(
            objects=[objects[i] for i, _ in batch],
            theta=thetas[[i for i, _ in batch]],
            psi=torch.stack([p for _, p in batch]),
            results=results,
            seeds=[j.seed for j in jobs],
            source=source,
            round_index=round_index,
        )
        nonlocal stale_model
        if out_path is not None:
            data.save(out_path)
            if stale_model:
                model_path.unlink(missing_ok=True)
                stale_model = False
            if on_save is not None:
                on_save(data)

    restored = None
    if resume and model_path is not None and model_path.exists() and len(data):
        restored = _restore_model(model_path, data, psi_bounds, theta_bounds, config.cost_model)
    model = restored if restored is not None else CostModel(
        psi_bounds=psi_bounds, theta_bounds=theta_bounds, config=config.cost_model
    )

    # rows a warning has named so far, left out of the model (failed) or at the worst
    # valid cost (anomalous): a resumed run's earlier session named those of the dataset
    # it saved (rows it saved but did not refit on before it stopped count as named
    # too, and are not named again)
    def unusual(cost: Tensor) -> tuple[list[int], list[int]]:  # (of data.model_cost)
        left_out = (~torch.isfinite(cost)).nonzero().flatten().tolist()
        imputed = [r for r, a in enumerate(data.anomaly) if a and math.isfinite(float(cost[r]))]
        return left_out, imputed

    named = set(sum(unusual(data.model_cost), []))

    def refit() -> None:
        # CostModel.fit warns about every left-out point on every refit; here each is
        # named once, in the round it arrives.
        cost = data.model_cost
        left_out, imputed = unusual(cost)

        def why(rows: list[int]) -> str:  # the runner's error of the first failure among rows
            return next((f" The first failure: {data.errors[r].splitlines()[0][:500]}" for r in rows if data.errors[r]), "")

        if len(left_out) == len(data):
            raise InputDataError(
                f"All {len(data)} executions so far failed or were flagged anomalous, so there is "
                f"nothing to fit the cost model on; they are kept in the dataset{' at ' + str(out_path) if out_path else ''}."
                f"{why(left_out)} Check the env id, the object names and the controls' box."
            )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DroppedDataWarning)
            model.fit(data.theta, data.psi, cost)
        new = [r for r in left_out if r not in named]
        if new:
            warnings.warn(
                f"Left {len(new)} execution(s) out of the cost model (dataset rows {new}): a NaN or "
                f"inf cost (failed simulation), or flagged anomalous before any valid execution; they stay "
                f"in the dataset ({len(left_out)} of {len(data)} left out so far).{why(new)}",
                DroppedDataWarning,
                stacklevel=3,
            )
        new_imputed = [r for r in imputed if r not in named]
        if new_imputed:
            warnings.warn(
                f"{len(new_imputed)} execution(s) flagged anomalous by the env (dataset rows {new_imputed}) enter "
                f"the cost model at the highest valid cost, {float(cost[new_imputed[0]]):.4g}, not at "
                "their simulated cost (Dataset.model_cost); they stay in the dataset as simulated.",
                ImputedDataWarning,
                stacklevel=3,
            )
        named.update(left_out, imputed)
        if model_path is not None:
            model.save(model_path)

    if len(data) == 0:
        demos = []
        for i, name in enumerate(objects):
            demos += [(i, p) for p in _demo_rows(demonstrations, name)]
        run_round(demos, "demo", 0)
    if cross and "cross_demo" not in data.source:
        run_round(cross, "cross_demo", 0)
    if config.initial and "sobol" not in data.source:
        run_round(_space_filling(objects, psi_bounds, object_psi_bounds, config), "sobol", 0)
    if restored is None or restored.all_count < len(data):
        refit()  # (a restored model fitted on all of the data is the model that was saved)
    if on_batch is not None:
        on_batch(data, model)
    round_index = max(data.rounds) + 1
    while True:
        batch = []
        for i, name in enumerate(objects):
            done = data.counted(name)
            left = config.iterations - done
            if left <= 0:
                continue
            q = min(config.acquisition.batch, left)
            acq = config.acquisition if q == config.acquisition.batch else AcquisitionConfig(
                **{**asdict(config.acquisition), "batch": q}
            )
            seed = job_seed(config.seed, i, 1_000_000 + round_index)
            ob = None if object_psi_bounds is None else object_psi_bounds.get(name)
            if config.trust_region is not None:
                ob = _trust_region(data, model, name, _object_bounds(name, psi_bounds, object_psi_bounds), config)
            proposed = propose_controls(model, thetas[i], config=acq, psi_bounds=ob, seed=seed, step=done + 1)
            batch += [(i, p) for p in proposed]
        if not batch:
            break
        run_round(batch, "ucb", round_index)
        refit()
        if on_batch is not None:
            on_batch(data, model)
        round_index += 1
    return data, model


def model_checkpoint_path(output: str | PathLike[str]) -> Path:
    """Where :func:`collect` saves the cost model of a dataset saved at ``output``.

    ``runs/pour_data.pt`` gives ``runs/pour_data_cost_model.pt``, and ``runs/pour_data``
    (no suffix) ``runs/pour_data.cost_model.pt``, so that the two never share a file; load
    it with :meth:`CostModel.load <sst_torch.cost_model.CostModel.load>`.
    """
    return companion_path(output, "cost_model")


def companion_path(output: str | PathLike[str], label: str) -> Path:
    """A file saved beside the dataset at ``output``: ``data.pt`` gives
    ``data_<label>.pt``, and ``data`` (no suffix) ``data.<label>.pt``, so that two
    datasets never share one (see :func:`model_checkpoint_path`)."""
    output = Path(output)
    if not output.suffix:
        return output.with_name(f"{output.name}.{label}.pt")
    return output.with_name(f"{output.stem}_{label}{output.suffix}")


def _restore_model(
    path: Path, data: Dataset, psi_bounds: Tensor, theta_bounds: Tensor, config: CostModelConfig
) -> CostModel | None:
    """The saved model if it was fitted, with these settings, on a prefix of ``data``."""
    try:
        model = CostModel.load(path)
    except (InputDataError, RuntimeError, KeyError, TypeError, EOFError, pickle.UnpicklingError) as exc:
        warnings.warn(f"Ignoring the cost model at {path} ({exc!r}); refitting from the data.", stacklevel=3)
        return None
    n = model.all_count
    X = torch.cat([data.theta, data.psi], dim=-1)
    saved_X, saved_cost = model.all_data
    if (
        model.config != config
        or n > len(data)
        or X.shape[1] != model.bounds.shape[1]
        or not torch.equal(model.psi_bounds, psi_bounds.to(model.psi_bounds))
        or not torch.equal(model.theta_bounds, theta_bounds.to(model.theta_bounds))
        or not torch.equal(saved_X, X[:n])
        # (the costs it was fitted on: the anomalous rows at the worst valid cost of its n rows)
        or not torch.allclose(saved_cost, model_costs(data.cost[:n], data.anomaly[:n]), rtol=0.0, atol=0.0, equal_nan=True)
    ):
        warnings.warn(
            f"The cost model at {path} was not fitted on this dataset with these settings; refitting from the data.",
            stacklevel=3,
        )
        return None
    return model


def check_cross_demonstrations(
    objects: Sequence[str], demonstrations: Mapping[str, Tensor], config: CollectionConfig
) -> None:
    """Refuse ``config.cross_demonstrations`` when the other objects' demonstrations, with
    ``config.initial``, would exceed an object's ``config.iterations``.

    Cheap: call it before fitting a shape space, as the protocol does for every split.

    Raises:
        ConfigError: Naming the counts and how to fix them.
    """
    if not config.cross_demonstrations or len(objects) < 2:
        return
    counts = {name: len(_demo_rows(demonstrations, name)) for name in set(objects)}
    per_object = max(sum(counts[o] for o in objects if o != name) for name in objects)
    if per_object + config.initial > config.iterations:
        raise ConfigError(
            f"cross_demonstrations gives an object {per_object} executions of the other objects' "
            f"demonstrations (of {list(objects)}), which with initial={config.initial} exceed "
            f"iterations={config.iterations}; raise iterations or turn cross_demonstrations off."
        )


def _cross_demonstrations(
    objects: Sequence[str],
    demonstrations: Mapping[str, Tensor],
    psi_bounds: Tensor,
    object_psi_bounds: Mapping[str, Tensor] | None,
) -> list[tuple[int, Tensor]]:
    """Every other object's demonstrations for each object, clamped into its bounds."""
    batch = []
    for i, name in enumerate(objects):
        lo, hi = _object_bounds(name, psi_bounds, object_psi_bounds)
        for other in objects:
            if other != name:
                batch += [(i, p) for p in torch.clamp(_demo_rows(demonstrations, other), lo, hi)]
    return batch


def _trust_region(data: Dataset, model: CostModel, name: str, bounds: Tensor, config: CollectionConfig) -> Tensor:
    """Object ``name``'s trust-region box (`2 x 6`) for its next UCB round."""
    cost = data.valid_cost  # (the region follows real outcomes: an anomalous row is no success nor failure)
    rows = [r for r, o in enumerate(data.objects) if o == name]
    ucb = [r for r in rows if data.source[r] == "ucb"]
    before = cost[[r for r in rows if data.source[r] != "ucb"]]
    before = before[torch.isfinite(before)]
    by_round: dict[int, list[int]] = {}
    for r in ucb:
        by_round.setdefault(data.rounds[r], []).append(r)
    length = region_length(
        float(before.min()) if before.numel() else math.inf,
        [cost[by_round[k]] for k in sorted(by_round)],
        config=config.trust_region,
        q=config.acquisition.batch,
    )
    own = cost[rows]
    if not torch.isfinite(own).any():  # nothing usable yet: the whole box
        return bounds
    center = data.psi[rows[int(torch.where(torch.isfinite(own), own, math.inf).argmin())]]
    lo, hi = model.psi_bounds
    return region_box(center, length, bounds, lengthscales=model.psi_lengthscales, widths=hi - lo)


def _demo_rows(demonstrations: Mapping[str, Tensor], name: str) -> Tensor:
    """``name``'s demonstrations as a `d x 6` float64 tensor."""
    return torch.as_tensor(demonstrations[name], dtype=DTYPE).reshape(-1, PSI_DIM)


def _object_bounds(name: str, psi_bounds: Tensor, object_psi_bounds: Mapping[str, Tensor] | None) -> Tensor:
    """``name``'s `2 x 6` control bounds: its own if given, else the shared ones."""
    bounds = psi_bounds if object_psi_bounds is None else object_psi_bounds.get(name, psi_bounds)
    return torch.as_tensor(bounds, dtype=DTYPE)


def _space_filling(
    objects: Sequence[str],
    psi_bounds: Tensor,
    object_psi_bounds: Mapping[str, Tensor] | None,
    config: CollectionConfig,
) -> list[tuple[int, Tensor]]:
    """``config.initial`` scrambled-Sobol controls per object, inside its bounds."""
    batch = []
    for i, name in enumerate(objects):
        bounds = _object_bounds(name, psi_bounds, object_psi_bounds)
        seed = job_seed(config.seed, i, 2_000_000)
        draws = draw_sobol_samples(bounds, n=config.initial, q=1, seed=seed).squeeze(1)
        batch += [(i, p) for p in draws]
    return batch


@dataclass(frozen=True)
class TaskSpec:
    """What the env tells the library about a skill (the env <-> library contract).

    Attributes:
        env_id: The Gymnasium id.
        catalogue: Every object name the env knows.
        clouds: Each requested object's `M x 3` cloud (from ``reset``), float64.
        demonstrations: Each requested object's `d x 6` metric demonstrations.
        object_psi_bounds: Each requested object's `2 x 6` control bounds.
        psi_bounds: The `2 x 6` union of the objects' bounds (for the cost model).
    """

    env_id: str
    catalogue: tuple[str, ...]
    clouds: dict[str, Tensor]
    demonstrations: dict[str, Tensor]
    object_psi_bounds: dict[str, Tensor]
    psi_bounds: Tensor


def _env_bounds(env: Any) -> Tensor:
    if hasattr(env, "psi_low") and hasattr(env, "psi_high"):
        lo, hi = env.psi_low, env.psi_high
    else:
        b = env.psi_bounds() if callable(getattr(env, "psi_bounds", None)) else getattr(env, "psi_bounds", None)
        if b is None:
            raise InputDataError(
                f"{type(env).__name__} exposes neither psi_low/psi_high nor psi_bounds; the "
                "env <-> library contract needs the metric control box of the current object."
            )
        lo, hi = b
    return torch.stack([torch.as_tensor(np.asarray(lo), dtype=DTYPE), torch.as_tensor(np.asarray(hi), dtype=DTYPE)])


def read_task(
    env_id: str,
    *,
    objects: Sequence[str] | None = None,
    env_module: str = "envs",
    env_kwargs: Mapping[str, Any] | None = None,
    seed: int = 0,
) -> TaskSpec:
    """Read the catalogue, clouds, demonstrations and control bounds from an env.

    Only the Gymnasium API is used (``gymnasium.make`` after importing ``env_module``):
    the unwrapped env's ``objects`` (catalogue), ``demonstrations(name)`` (metric `d x 6`)
    and, after ``reset(options={"object": name})``, ``psi_low``/``psi_high`` (or
    ``psi_bounds``).

    Args:
        env_id: The Gymnasium id.
        objects: The objects to describe; None means the whole catalogue.
        env_module: The module that registers ``env_id``.
        env_kwargs: ``gymnasium.make`` keyword arguments.
        seed: Seed of the resets that sample the clouds: the ``i``-th object of
            ``objects`` is reset with ``seed + i``. A cloud therefore depends on the
            object's position in ``objects``; read the whole catalogue (the default, as
            the scripts and the protocol do) for clouds, and latents, that do not depend
            on which other objects were asked for.
    """
    import importlib

    import gymnasium

    importlib.import_module(env_module)
    env = gymnasium.make(env_id, **dict(env_kwargs or {}))
    try:
        u = env.unwrapped
        catalogue = tuple(str(o) for o in getattr(u, "objects"))
        names = list(catalogue if objects is None else _object_names(objects, empty="None for the whole catalogue"))
        unknown = [n for n in names if n not in catalogue]
        if unknown:
            raise InputDataError(f"Unknown objects {unknown} for {env_id}; the catalogue is {list(catalogue)}.")
        clouds, demos, bounds = {}, {}, {}
        for i, name in enumerate(names):
            obs, _ = env.reset(seed=seed + i, options={"object": name})
            cloud = obs["cloud"] if isinstance(obs, Mapping) else obs
            clouds[name] = torch.as_tensor(np.asarray(cloud), dtype=DTYPE)
            d = u.demonstrations(name) if callable(u.demonstrations) else u.demonstrations[name]
            demos[name] = torch.as_tensor(np.asarray(d), dtype=DTYPE).reshape(-1, PSI_DIM)
            bounds[name] = _env_bounds(u)
    finally:
        env.close()
    allb = torch.stack(list(bounds.values()))
    union = torch.stack([allb[:, 0].min(0).values, allb[:, 1].max(0).values])
    return TaskSpec(env_id, catalogue, clouds, demos, bounds, union)
