"""The paper's experiment (section V): WARP, SST, FSST, R and SST on partial clouds.

Use :func:`run_protocol` to reproduce the results table for any skill that follows the
env <-> library contract (``scripts/reproduce.py`` is its command line). Each
repetition draws a shape set of 7 catalogue objects, 4 of them policy objects, and
tests on the 5 held-out objects:

1. the shape space is fitted on the shape set's full clouds;
2. every policy object starts from its demonstrations and gets ``iterations`` GP-UCB
   executions (:func:`~sst_torch.acquisition.collect`);
3. SST uses the resulting cost model; FSST fits the same executions with the objects'
   standardised hand-picked features as ``theta``; R regresses ``psi`` on ``theta``
   from one demonstration per policy object; WARP warps the canonical object's
   demonstrations onto each test object;
4. each method executes ``executions`` times on each test object, with fresh seeds
   (SST draws its random candidate controls anew for each execution).

With ``select_data_candidates``, step 3's SST settings are first chosen on the policy
objects alone (leave one out), so that no test object informs them.

Every simulation goes through the :class:`~sst_torch.runner.Runner`, so a run resumes
from its cache and can use Ray.
"""

from __future__ import annotations

import importlib
import math
import warnings
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import gymnasium
import torch
from torch import Tensor

from sst_torch.acquisition import (
    AcquisitionConfig,
    CollectionConfig,
    Dataset,
    TaskSpec,
    check_cross_demonstrations,
    collect,
    derive_seed,
    read_task,
)
from sst_torch.config_values import check_seed, normalise_numbers
from sst_torch.cost_model import CostModel, CostModelConfig, latent_bounds
from sst_torch.errors import ConfigError, InputDataError, SSTWarning
from sst_torch.evaluation import (
    Execution,
    Split,
    prediction_check,
    protocol_splits,
    relative_to_baseline,
    unpaired_executions,
)
from sst_torch.geometry import select_canonical
from sst_torch.policies.fsst import FeatureEncoder, FSSTPolicy
from sst_torch.policies.regress import RegressPolicy, pick_demonstrations
from sst_torch.policies.sst import SSTPolicy, SSTPolicyConfig
from sst_torch.policies.warp import WarpPolicy
from sst_torch.runner import Job, Runner
from sst_torch.selection import COLLECTION_SEED_TAG, leave_one_object_out, lowest_mean_cost, summarise_folds
from sst_torch.shape_space import ShapeSpace, ShapeSpaceConfig
from sst_torch.trust_region import TrustRegionConfig

__all__ = [
    "METHODS",
    "ProtocolConfig",
    "ProtocolResult",
    "TaskData",
    "read_features",
    "read_task_data",
    "run_protocol",
    "run_repetition",
    "select_policy",
    "warp_grid",
    "warp_grid_source",
]

DTYPE = torch.float64

#: The methods of the paper's table, WARP (the baseline) first.
METHODS: tuple[str, ...] = ("WARP", "SST", "FSST", "R", "SSTpartial")


@dataclass(frozen=True, kw_only=True)
class ProtocolConfig:
    """Settings of :func:`run_protocol`.

    Attributes:
        env_id: The skill's Gymnasium id.
        env_module: The module that registers ``env_id``.
        env_kwargs: ``gymnasium.make`` keyword arguments of the full-cloud env.
        partial_env_kwargs: Extra keyword arguments of the env that gives partial clouds.
        n_repetitions: Repetitions of the protocol (5 in the paper).
        n_shape: Size of the shape data set (7).
        n_policy: Policy objects, drawn from the shape set (4).
        iterations: GP-UCB executions per policy object after its demonstrations (50).
        cross_demonstrations: Spend some of them on the other policy objects'
            demonstrations first (:attr:`CollectionConfig.cross_demonstrations
            <sst_torch.acquisition.CollectionConfig>`); off, as in the paper.
        trust_region: The collection's trust region
            (:attr:`CollectionConfig.trust_region <sst_torch.acquisition.CollectionConfig>`);
            None (the whole control box), as in the paper.
        executions: Executions of each method on each test object (20).
        n_components: Latent dimension of the shape space.
        shape_space: How the shape space is fitted (its ``n_components`` is replaced by
            the field above).
        acquisition: The UCB settings of the collection.
        cost_model: Settings of the SST and FSST cost models.
        policy: Settings of SST's (and FSST's) second phase; its seed is replaced per
            execution, and its latent fit's seed (the random starts of SST on partial
            clouds) by ``seed``.
        select_data_candidates: When given (e.g. ``(0, 1024)``), each repetition chooses
            ``policy.data_candidates`` for SST, FSST and SST on partial clouds among these
            values on its policy objects alone, after its collection and before any test
            object is seen: each policy object is left out in turn
            (:func:`~sst_torch.selection.leave_one_object_out`, the procedure of
            ``scripts/select_sst.py``), and the value with the lowest mean cost wins, a
            tie going to the first. Empty (the default): ``policy`` as given, as in the paper.
        select_executions: Executions per value and left-out policy object of that choice.
        methods: Which methods to run; WARP is always run, as the baseline.
        seed: Seed of the splits, the collection, the partial clouds' latent fits and
            every execution. (The shape space's CPD seed is ``shape_space.cpd.seed``.)
    """

    env_id: str
    env_module: str = "envs"
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    partial_env_kwargs: Mapping[str, Any] = field(
        default_factory=lambda: {"observation_mode": "partial"}
    )
    n_repetitions: int = 5
    n_shape: int = 7
    n_policy: int = 4
    iterations: int = 50
    cross_demonstrations: bool = False
    trust_region: TrustRegionConfig | None = None
    executions: int = 20
    n_components: int = 5
    shape_space: ShapeSpaceConfig = field(default_factory=ShapeSpaceConfig)
    acquisition: AcquisitionConfig = field(default_factory=AcquisitionConfig)
    cost_model: CostModelConfig = field(default_factory=CostModelConfig)
    policy: SSTPolicyConfig = field(default_factory=SSTPolicyConfig)
    select_data_candidates: tuple[int, ...] = ()
    select_executions: int = 10
    methods: tuple[str, ...] = METHODS
    seed: int = 0

    def __post_init__(self) -> None:
        normalise_numbers(self)
        for name in ("env_kwargs", "partial_env_kwargs"):  # None means none, as in CollectionConfig
            if getattr(self, name) is None:
                object.__setattr__(self, name, {})
            elif not isinstance(getattr(self, name), Mapping):
                raise ConfigError(f"{name}={getattr(self, name)!r} must be a mapping of gymnasium.make keyword arguments")
        for name, cls in (("shape_space", ShapeSpaceConfig), ("acquisition", AcquisitionConfig),
                          ("cost_model", CostModelConfig), ("policy", SSTPolicyConfig)):
            value = getattr(self, name)
            if not isinstance(value, cls):  # (a dict used to fail late, after a collection)
                raise ConfigError(f"{name}={value!r} must be a {cls.__name__}, e.g. {cls.__name__}(...)")
        check_seed(self.seed)
        unknown = [m for m in self.methods if m not in METHODS]
        if unknown:
            raise ConfigError(f"unknown methods {unknown}; choose from {list(METHODS)}")
        for name in ("n_repetitions", "executions", "n_components"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ConfigError(f"{name}={value!r} must be an integer >= 1")
        if not isinstance(self.iterations, int) or self.iterations < 0:
            raise ConfigError(f"iterations={self.iterations!r} must be an integer >= 0")
        # the sizes against each other, before the catalogue is read and CPD runs
        if not (isinstance(self.n_shape, int) and isinstance(self.n_policy, int) and 0 < self.n_policy <= self.n_shape):
            raise ConfigError(
                f"need integers 0 < n_policy ({self.n_policy!r}) <= n_shape ({self.n_shape!r}): the policy "
                "objects are drawn from the shape set"
            )
        if self.shape_space.encoder == "pca" and self.n_components > self.n_shape - 1:
            raise ConfigError(
                f"n_components={self.n_components} is too large for PCA on a shape set of n_shape={self.n_shape} "
                f"objects (PCA needs n_shape >= n_components + 1); use n_components <= {self.n_shape - 1} "
                "or a larger n_shape"
            )
        if not isinstance(self.cross_demonstrations, bool):
            raise ConfigError(f"cross_demonstrations={self.cross_demonstrations!r} must be True or False")
        if self.trust_region is not None and not isinstance(self.trust_region, TrustRegionConfig):
            raise ConfigError(f"trust_region={self.trust_region!r} must be None or a TrustRegionConfig")
        values = self.select_data_candidates
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or not all(
            isinstance(v, int) and not isinstance(v, bool) and v >= 0 for v in values
        ):
            raise ConfigError(
                f"select_data_candidates={values!r} must be a sequence of integers >= 0 (the "
                "SSTPolicyConfig.data_candidates values to choose among), e.g. (0, 1024), or () for no choice"
            )
        if len(set(values)) < len(values):
            raise ConfigError(f"select_data_candidates={values!r} repeats a value; give each once")
        object.__setattr__(self, "select_data_candidates", tuple(values))
        if values and self.n_policy < 2:
            raise ConfigError(
                f"select_data_candidates={values!r} chooses by leaving each policy object out in turn, which needs "
                f"n_policy >= 2 (got {self.n_policy}); raise n_policy or give () for no choice"
            )
        if not isinstance(self.select_executions, int) or self.select_executions < 1:
            raise ConfigError(f"select_executions={self.select_executions!r} must be an integer >= 1")


@dataclass(frozen=True)
class TaskData:
    """What the protocol reads from the env once.

    Attributes:
        spec: Full clouds, demonstrations and control bounds of every catalogue object.
        partial_clouds: Each object's partial (depth-camera) cloud, `n x 3`.
        features: Each object's hand-picked features (``info["features"]``).
    """

    spec: TaskSpec
    partial_clouds: dict[str, Tensor]
    features: dict[str, dict[str, float]]

    @property
    def objects(self) -> tuple[str, ...]:
        return tuple(self.spec.clouds)

    @property
    def demonstrated(self) -> tuple[str, ...]:
        """The objects with at least one expert demonstration."""
        return tuple(n for n, d in self.spec.demonstrations.items() if len(d) > 0)

    @property
    def feature_names(self) -> tuple[str, ...]:
        return tuple(next(iter(self.features.values())))


def read_features(
    env_id: str,
    names: Sequence[str],
    *,
    env_module: str = "envs",
    env_kwargs: Mapping[str, Any] | None = None,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """Each named object's hand-picked features (FSST's ``theta``), as the env reports
    them in ``info["features"]`` after ``reset(seed=seed, options={"object": name})``."""
    importlib.import_module(env_module)
    env = gymnasium.make(env_id, **dict(env_kwargs or {}))
    try:
        out = {}
        for name in names:
            _, info = env.reset(seed=seed, options={"object": name})
            out[name] = {k: float(v) for k, v in dict(info["features"]).items()}
        return out
    finally:
        env.close()


def _collection_config(config: ProtocolConfig, rep: int) -> CollectionConfig:
    """The collection settings of repetition ``rep``."""
    return CollectionConfig(
        env_id=config.env_id,
        iterations=config.iterations,
        cross_demonstrations=config.cross_demonstrations,
        trust_region=config.trust_region,
        seed=derive_seed(config.seed, rep),
        acquisition=config.acquisition,
        cost_model=config.cost_model,
        env_module=config.env_module,
        env_kwargs=dict(config.env_kwargs),
    )


def read_task_data(config: ProtocolConfig) -> TaskData:
    """Read the catalogue's clouds (full and partial), demonstrations, bounds and features."""
    spec = read_task(
        config.env_id, env_module=config.env_module, env_kwargs=config.env_kwargs, seed=config.seed
    )
    partial: dict[str, Tensor] = {}
    if "SSTpartial" in config.methods:
        kwargs = {**dict(config.env_kwargs), **dict(config.partial_env_kwargs)}
        partial = read_task(
            config.env_id, env_module=config.env_module, env_kwargs=kwargs, seed=config.seed
        ).clouds
    features = {}  # only FSST uses them (an env without features serves the other methods)
    if "FSST" in config.methods:
        features = read_features(
            config.env_id, spec.catalogue, env_module=config.env_module, env_kwargs=config.env_kwargs, seed=config.seed
        )
    return TaskData(spec, partial, features)


@dataclass
class RepetitionOutput:
    """The outcome of one repetition: executions and the trained models."""

    split: Split
    executions: list[Execution]
    shape_space: ShapeSpace
    cost_model: CostModel
    canonical: str
    clipped: dict[str, int]
    #: With ``select_data_candidates``: the value chosen (``"chosen"``), each value's
    #: :func:`~sst_torch.selection.summarise_folds` entry (``"summary"``) and every fold's
    #: executions (``"folds"``); None without a choice.
    selection: dict[str, Any] | None = None


def select_policy(
    dataset: Dataset, config: ProtocolConfig, *, runner: Runner, repetition: int
) -> tuple[SSTPolicyConfig, dict[str, Any]]:
    """Choose ``config.policy.data_candidates`` among ``config.select_data_candidates``
    on the collection's policy objects alone (leave one out; see :class:`ProtocolConfig`).

    Returns:
        The chosen policy settings and the record of the choice
        (:attr:`RepetitionOutput.selection`).
    """
    settings = {
        f"data_candidates={n}": replace(config.policy, data_candidates=n) for n in config.select_data_candidates
    }
    folds = leave_one_object_out(
        dataset, settings, runner=runner, executions=config.select_executions,
        seed=derive_seed(config.seed, repetition, COLLECTION_SEED_TAG),
    )
    summary = summarise_folds(folds)
    best = settings[lowest_mean_cost(summary)]
    return best, {"chosen": best.data_candidates, "summary": summary, "folds": [asdict(f) for f in folds]}


def run_repetition(
    split: Split,
    data: TaskData,
    *,
    config: ProtocolConfig,
    runner: Runner,
    out_dir: str | Path | None = None,
    log: Callable[[str], None] = print,
) -> RepetitionOutput:
    """Run one repetition of the protocol (see the module docstring).

    Args:
        split: The repetition's shape, policy and test objects.
        data: The task data from :func:`read_task_data`.
        config: The protocol settings.
        runner: Executes every simulation.
        out_dir: Where the collected dataset is saved (and resumed from).
        log: Receives one line per stage.

    Returns:
        The executions of every method on every test object, and the models.
    """
    spec, rep = data.spec, split.repetition
    space_config = replace(config.shape_space, n_components=config.n_components)
    clouds = [spec.clouds[n] for n in split.shape_set]
    # WARP needs a demonstration on the canonical object, so it is chosen among the
    # shape objects that have one.
    index = select_canonical(
        clouds, candidates=[i for i, n in enumerate(split.shape_set) if n in data.demonstrated]
    )
    space = ShapeSpace.fit(clouds, config=space_config, canonical=index)
    canonical = split.shape_set[index]
    log(f"[rep {rep}] shape space on {len(split.shape_set)} objects, canonical {canonical}")
    index = {n: i for i, n in enumerate(split.shape_set)}
    policy_theta = space.training_latents[[index[n] for n in split.policy_set]]
    dataset, model = collect(
        objects=split.policy_set,
        thetas=policy_theta,
        demonstrations=spec.demonstrations,
        psi_bounds=spec.psi_bounds,
        theta_bounds=latent_bounds(space.training_latents, margin=config.cost_model.theta_margin),
        runner=runner,
        config=_collection_config(config, rep),
        object_psi_bounds={n: spec.object_psi_bounds[n] for n in split.policy_set},
        output=None if out_dir is None else Path(out_dir) / f"rep{rep}_dataset.pt",
        resume=True,
    )
    log(f"[rep {rep}] collected {len(dataset)} executions on {list(split.policy_set)}")
    policy_config, selection = config.policy, None
    if config.select_data_candidates and {"SST", "FSST", "SSTpartial"} & set(config.methods):
        policy_config, selection = select_policy(dataset, config, runner=runner, repetition=rep)
        log(
            f"[rep {rep}] chose data_candidates={policy_config.data_candidates} on the policy objects (mean cost "
            + ", ".join(f"{name} {s['mean_cost']:.3f}" for name, s in selection["summary"].items())
            + ")"
        )

    # FSST: the same executions, with standardised features in place of theta.
    if "FSST" in config.methods:
        features = FeatureEncoder(data.feature_names, [data.features[n] for n in split.policy_set])
        feature_theta = torch.stack([features.encode(data.features[n]) for n in dataset.objects])
        fsst_model = CostModel(
            config=config.cost_model,
            psi_bounds=spec.psi_bounds,
            theta_bounds=latent_bounds(
                torch.stack([features.encode(data.features[n]) for n in split.policy_set]),
                margin=config.cost_model.theta_margin,
            ),
        ).fit(feature_theta, dataset.psi, dataset.model_cost)
    if "R" in config.methods:
        regress = RegressPolicy(
            shape_space=space,
            theta=policy_theta,
            psi=pick_demonstrations(
                [spec.demonstrations[n] for n in split.policy_set], seed=derive_seed(config.seed, rep, 7)
            ),
        )
    warp = WarpPolicy(shape_space=space, demonstrations=spec.demonstrations[canonical])
    n_demos = len(spec.demonstrations[canonical])
    if config.executions % n_demos:  # (WARP cycles through them, and its baseline is the mean of its executions)
        message = (f"executions={config.executions} is not a multiple of the {n_demos} demonstrations of the "
                   f"canonical object {canonical!r}, so WARP's baseline weights them unequally; use a multiple of "
                   f"{n_demos} for the average over the demonstrations")
        log(f"[rep {rep}] {message}")
        warnings.warn(message, SSTWarning, stacklevel=2)

    jobs: list[Job | None] = []  # None: a non-finite control, not run
    labels: list[tuple[str, str, int, float]] = []
    clipped: dict[str, int] = {}
    unrun: dict[str, int] = {}
    for t, name in enumerate(split.test_set):
        bounds = spec.object_psi_bounds[name]
        cloud = spec.clouds[name]
        theta = space.encode(cloud.to(space.canonical.dtype))
        psis: dict[str, list[Tensor]] = {}
        warped = warp.candidates(cloud)
        psis["WARP"] = [warped[e % len(warped)] for e in range(config.executions)]
        if "R" in config.methods:
            psis["R"] = [regress.act_latent(theta)] * config.executions
        if "SSTpartial" in config.methods:
            theta_partial = space.encode(
                data.partial_clouds[name].to(space.canonical.dtype),
                partial=True,
                fit=replace(config.policy.latent_fit, seed=config.seed),
            )
        for method in ("SST", "FSST", "SSTpartial"):
            if method not in config.methods:
                continue
            # each execution has its own samples; one call decides them all (and refines
            # them together where refine_steps > 0)
            seeds = [derive_seed(config.seed, rep, t, e, 11) for e in range(config.executions)]
            if method == "FSST":
                policy = FSSTPolicy(
                    features=features, cost_model=fsst_model, psi_bounds=bounds, config=policy_config
                )
                latent = features.encode(data.features[name])
            else:
                policy = SSTPolicy(
                    shape_space=space, cost_model=model, psi_bounds=bounds, config=policy_config
                )
                latent = theta if method == "SST" else theta_partial
            psis[method] = list(policy.act_latent_seeds(latent, seeds).unbind(0))
        for method, values in psis.items():
            # the SST model's prediction at every executed control (of every method); a
            # non-finite control is not run: it is a failed execution, with no prediction
            # (tested before clipping, which would move an infinite value onto the bound)
            finite = torch.isfinite(torch.stack(values)).all(-1)
            executed = torch.stack([torch.clamp(psi, bounds[0], bounds[1]) for psi in values])
            if not finite.all():
                unrun[method] = unrun.get(method, 0) + int((~finite).sum())
                log(f"[rep {rep}] {method} gave a non-finite control on {name}: "
                    f"{values[int((~finite).nonzero()[0])].tolist()}; recorded as failed, not run")
            predicted = torch.full((len(values),), math.nan, dtype=torch.float64)
            if finite.any():
                with torch.no_grad():
                    predicted[finite] = model.predict(theta, executed[finite])[0]
            predicted = predicted.tolist()
            for e, psi in enumerate(values):
                inside = executed[e]
                seed = derive_seed(config.seed, rep, t, e, 3)  # the same seeds for every method
                labels.append((name, method, seed, predicted[e]))
                if not finite[e]:
                    jobs.append(None)
                    continue
                if not torch.equal(inside, psi):
                    clipped[method] = clipped.get(method, 0) + 1
                jobs.append(
                    Job(
                        config.env_id,
                        name,
                        tuple(inside.tolist()),
                        seed=seed,
                        env_kwargs=dict(config.env_kwargs),
                        env_module=config.env_module,
                    )
                )
    ran = iter(runner.run([j for j in jobs if j is not None]))
    executions = []
    for (name, method, seed, pred), job in zip(labels, jobs):
        r = next(ran) if job is not None else None
        cost, anomaly = (math.nan, False) if r is None else (float(r.cost), r.anomaly)
        executions.append(Execution(rep, name, method, seed, cost, anomaly, pred))
    failed = sum(not math.isfinite(e.cost) for e in executions)
    log(
        f"[rep {rep}] {len(executions)} test executions ({failed} failed, "
        f"{sum(unrun.values())} of them not run: {unrun}), clipped {clipped}"
    )
    return RepetitionOutput(split, executions, space, model, canonical, clipped, selection)


@dataclass
class ProtocolResult:
    """All executions and the summary table of a protocol run."""

    executions: list[Execution]
    #: ``{method: (mean, ci, n)}`` against WARP, without the anomalous executions and
    #: without those on a (repetition, object) where WARP has no valid execution
    #: (:attr:`unpaired_executions`).
    table: dict[str, tuple[float, float, int]]
    repetitions: list[RepetitionOutput]

    @classmethod
    def from_executions(
        cls, executions: list[Execution], repetitions: list[RepetitionOutput] | None = None
    ) -> ProtocolResult:
        """The result of these executions: the table against WARP, without the anomalous ones.

        A (repetition, object) where every WARP execution failed or was flagged
        anomalous has nothing to pair the other methods with; their executions there are
        left out of the tables and counted in :attr:`unpaired_executions` (which counts
        for :attr:`table`; :attr:`table_including_anomalous` pairs with WARP's anomalous
        executions too), so that one such object does not lose a whole run's summary.
        """
        return cls(executions, _against_warp(executions), repetitions or [])

    @property
    def unpaired_executions(self) -> dict[str, int]:
        """Valid executions of each method left out of :attr:`table` because WARP has no
        valid execution on their (repetition, object) (only methods with some)."""
        return unpaired_executions(self.executions, baseline="WARP")

    @property
    def anomalous_executions(self) -> dict[str, int]:
        """How many executions of each method the env flagged anomalous (sorted by method)."""
        counts = Counter(e.method for e in self.executions if e.anomaly)
        return dict(sorted(counts.items()))

    @property
    def failed_executions(self) -> dict[str, int]:
        """How many executions of each method failed (a NaN or inf cost: the simulation
        failed, or the method gave a non-finite control); every method is listed. The
        tables leave them out, so a method is scored only where it ran."""
        counts = Counter(e.method for e in self.executions if not math.isfinite(e.cost))
        return {m: counts.get(m, 0) for m in sorted({e.method for e in self.executions})}

    @property
    def table_including_anomalous(self) -> dict[str, tuple[float, float, int]]:
        """:attr:`table` with the executions flagged anomalous counted at their cost."""
        return _against_warp(self.executions, include_anomalous=True)

    @property
    def table_per_object(self) -> dict[str, tuple[float, float, int]]:
        """:attr:`table` with one sample per (repetition, test object): the mean of the
        method's differences there (``relative_to_baseline(unit="object")``). Its interval
        does not treat a method's executions on one object as independent."""
        return _against_warp(self.executions, unit="object")

    def to_json(self) -> dict[str, Any]:
        """``{"SST-W": [mean, ci], ..., "n": ...}`` as in the issue's format, the same
        with anomalous executions counted under ``"including_anomalous"``, and with one
        sample per (repetition, test object) under ``"per_object"``, and under
        ``"cost_model_on_test_objects"`` how the SST cost model's predictions at the
        executed controls match their costs (:func:`prediction_check`), and under
        ``"failed"`` each method's failed executions (:attr:`failed_executions`), and
        under ``"unpaired"`` those left out for want of a WARP execution to pair with
        (:attr:`unpaired_executions`), and, for a run that chose SST's settings on its
        policy objects (``select_data_candidates``), each repetition's choice under
        ``"selection"`` (:attr:`RepetitionOutput.selection`)."""
        out: dict[str, Any] = {f"{m}-W": [mean, ci] for m, (mean, ci, _) in self.table.items()}
        out["n"] = {f"{m}-W": n for m, (_, _, n) in self.table.items()}
        out["including_anomalous"] = {
            f"{m}-W": [mean, ci, n] for m, (mean, ci, n) in self.table_including_anomalous.items()
        }
        out["per_object"] = {f"{m}-W": [mean, ci, n] for m, (mean, ci, n) in self.table_per_object.items()}
        out["cost_model_on_test_objects"] = prediction_check(self.executions)
        out["failed"] = self.failed_executions
        out["unpaired"] = self.unpaired_executions
        chosen = {str(r.split.repetition): r.selection for r in self.repetitions if r.selection is not None}
        if chosen:  # (only a run that chose its SST settings has the key)
            out["selection"] = chosen
        return out


def _against_warp(executions: list[Execution], **kwargs: Any) -> dict[str, tuple[float, float, int]]:
    """:func:`relative_to_baseline` against WARP, skipping what has no WARP execution to
    pair with (all of it, an empty table, where WARP has no valid execution at all)."""
    return relative_to_baseline(executions, baseline="WARP", missing_baseline="skip", **kwargs)


def run_protocol(
    config: ProtocolConfig,
    *,
    runner: Runner,
    out_dir: str | Path | None = None,
    data: TaskData | None = None,
    log: Callable[[str], None] = print,
) -> ProtocolResult:
    """Run every repetition and summarise each method against WARP (executions the env
    flagged anomalous are left out of the summary; see :func:`relative_to_baseline`)."""
    data = data if data is not None else read_task_data(config)
    # (checked before any work: each used to be a KeyError after the first collection)
    needed = [("partial cloud", data.partial_clouds, "SSTpartial"), ("features", data.features, "FSST")]
    for what, table, method in needed:
        missing = [o for o in data.objects if o not in table] if method in config.methods else []
        if missing:
            raise InputDataError(
                f"the task data hold no {what} of {missing[:5]}, which {method} needs; pass "
                f"data=read_task_data(config) with this config, or leave {method!r} out of config.methods."
            )
    # the splits are drawn from the objects read (the whole catalogue, unless the
    # task data were read for fewer: then a split must not draw an object not read)
    splits = protocol_splits(
        data.objects,
        n_repetitions=config.n_repetitions,
        n_shape=config.n_shape,
        n_policy=config.n_policy,
        seed=config.seed,
        policy_candidates=None if len(data.demonstrated) == len(data.objects) else data.demonstrated,
    )
    for s in splits:  # (before any shape space is fitted)
        check_cross_demonstrations(s.policy_set, data.spec.demonstrations, _collection_config(config, s.repetition))
    reps = [
        run_repetition(s, data, config=config, runner=runner, out_dir=out_dir, log=log)
        for s in splits
    ]
    executions = [e for r in reps for e in r.executions]
    return ProtocolResult.from_executions(executions, reps)


def warp_grid_source(data: TaskData) -> str:
    """The object whose demonstration :func:`warp_grid` warps by default: the first object
    read with a demonstration (:attr:`TaskData.demonstrated`)."""
    if not data.demonstrated:
        raise InputDataError("none of the objects read has a demonstration; warp_grid has nothing to warp")
    return data.demonstrated[0]


def warp_grid(
    data: TaskData,
    *,
    config: ProtocolConfig,
    runner: Runner,
    source: str | None = None,
) -> dict[str, float]:
    """The paper's Fig. 3: the cost of warping one object's first demonstration onto each object.

    The shape space is fitted on the objects read (the whole catalogue, unless ``data``
    was read for fewer) with ``source`` (default: :func:`warp_grid_source`, the first
    of them with a demonstration) as the canonical shape.

    Returns:
        ``{object: cost}`` for every object read, the source included.
    """
    spec = data.spec
    names = [n for n in spec.catalogue if n in spec.clouds]  # (the objects read)
    source = warp_grid_source(data) if source is None else source
    if source not in data.demonstrated or source not in names:
        raise InputDataError(
            f"source {source!r} has no demonstration among the objects read; choose one of "
            f"{[n for n in data.demonstrated if n in names]}"
        )
    space = ShapeSpace.fit(
        [spec.clouds[n] for n in names],
        config=replace(config.shape_space, n_components=min(config.n_components, len(names) - 1)),
        canonical=names.index(source),
    )
    warp = WarpPolicy(shape_space=space, demonstrations=spec.demonstrations[source][:1])
    jobs = [
        Job(
            config.env_id,
            n,
            tuple(torch.clamp(warp.act(spec.clouds[n]), *spec.object_psi_bounds[n]).tolist()),
            seed=derive_seed(config.seed, i, 5),
            env_kwargs=dict(config.env_kwargs),
            env_module=config.env_module,
        )
        for i, n in enumerate(names)
    ]
    return {n: float(r.cost) for n, r in zip(names, runner.run(jobs))}
