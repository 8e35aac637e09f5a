"""Choosing SST's settings on the policy objects alone: leave one object out.

Use :func:`leave_one_object_out` to compare settings of the SST policy's second phase
(e.g. ``data_candidates``, ``kappa``) without any test object. Each object of a
collected :class:`~sst_torch.acquisition.Dataset` is left out in turn: the cost model
(the collection's own settings, fitted cold) is fitted on the other objects' rows, and
each candidate :class:`~sst_torch.policies.sst.SSTPolicyConfig` chooses controls for
the left-out object from its latent, which are executed with fresh reset seeds. The
left-out object is then a new shape to the cost model, as a test object is, and its
own collected data play no part. The candidates share each fold's model, its controls'
seeds and its reset seeds, so their costs are paired per fold.

Two differences from the test phase remain: the left-out object's latent is its own
training latent (a test object's comes from registering its cloud, with that error),
and the latent bounds include it. Folds of one collection share its other objects'
data, and an object may be a policy object in several collections, so intervals that
treat folds as independent are optimistic.

Settings that change the collection itself (the kernel, ``psi_features``, the
acquisition) are not compared here: each needs its own collection; compare them with
:func:`~sst_torch.cost_model.compare_kernels` on the collected data.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import torch

from sst_torch.acquisition import Dataset, derive_seed, model_costs
from sst_torch.config_values import check_seed
from sst_torch.cost_model import CostModel, CostModelConfig
from sst_torch.errors import ConfigError, DroppedDataWarning, InputDataError
from sst_torch.evaluation import mean_ci
from sst_torch.policies.sst import SSTPolicy, SSTPolicyConfig, _FeatureSpace
from sst_torch.runner import Job, Runner

__all__ = ["COLLECTION_SEED_TAG", "FoldResult", "leave_one_object_out", "lowest_mean_cost", "summarise_folds"]

DTYPE = torch.float64
#: The tags of the policies' and the resets' seeds (see :func:`derive_seed`).
_POLICY_TAG, _RESET_TAG = 13, 17
#: The tag that derives a collection's ``seed`` for :func:`leave_one_object_out` from a run's
#: seed and repetition (``derive_seed(seed, repetition, COLLECTION_SEED_TAG)``), as
#: ``scripts/select_sst.py`` and the protocol's own choice do, so that both choose alike.
COLLECTION_SEED_TAG = 19


@dataclass(frozen=True)
class FoldResult:
    """The executions of one setting on one left-out object.

    Attributes:
        object: The left-out object.
        setting: The name of the :class:`SSTPolicyConfig` compared.
        psi: The executed controls, ``executions x 6`` (clipped to the object's box).
        costs: Their simulated costs (NaN: a failed simulation).
        anomaly: Whether the env flagged each simulation as anomalous.
        seeds: The reset seed of each simulation (the same for every setting).
        policy_seeds: The policy's seed for each control (the same for every setting).
    """

    object: str
    setting: str
    psi: list[list[float]]
    costs: list[float]
    anomaly: list[bool]
    seeds: list[int] = field(default_factory=list)
    policy_seeds: list[int] = field(default_factory=list)

    @property
    def valid_costs(self) -> list[float]:
        """The finite costs of the simulations not flagged anomalous."""
        return [c for c, a in zip(self.costs, self.anomaly) if math.isfinite(c) and not a]


def _collection_record(dataset: Dataset) -> tuple[dict[str, Any], dict[str, Any], list[str]]:
    config = dataset.config if isinstance(dataset.config, Mapping) else {}
    collection, inputs, objects = config.get("collection"), config.get("inputs"), config.get("objects")
    if not (isinstance(collection, Mapping) and isinstance(inputs, Mapping) and objects):
        raise InputDataError(
            "the dataset holds no record of its collection (config['collection'], ['inputs'] and "
            "['objects'], written by sst_torch.acquisition.collect); collect it with collect()."
        )
    return dict(collection), dict(inputs), list(objects)


def leave_one_object_out(
    dataset: Dataset,
    settings: Mapping[str, SSTPolicyConfig],
    *,
    runner: Runner,
    executions: int = 10,
    seed: int = 0,
    objects: list[str] | None = None,
) -> list[FoldResult]:
    r"""Execute each SST setting on each policy object, fitted without that object.

    Args:
        dataset: A collection made by :func:`~sst_torch.acquisition.collect` (its record
            gives the env, the cost model's settings and the control and latent bounds),
            with at least two objects.
        settings: Named policy settings to compare (e.g. ``{"uniform":
            SSTPolicyConfig(), "data": SSTPolicyConfig(data_candidates=1024)}``); each
            one's ``seed`` is replaced per execution.
        runner: Executes every simulation.
        executions: Controls chosen, and executed, per setting and object.
        seed: Seed of the policies' samples and of the resets.
        objects: The objects left out (default: every collected object).

    Returns:
        One :class:`FoldResult` per (object, setting), objects in order.
    """
    if not settings or not all(isinstance(s, SSTPolicyConfig) for s in settings.values()):
        raise ConfigError(
            f"settings must map names to SSTPolicyConfig instances; got {dict(settings)!r}, "
            "e.g. {'uniform': SSTPolicyConfig(), 'data': SSTPolicyConfig(data_candidates=1024)}."
        )
    if isinstance(executions, bool) or not isinstance(executions, int) or executions < 1:
        raise ConfigError(f"executions={executions!r} must be an integer >= 1.")
    check_seed(seed)
    collection, inputs, collected = _collection_record(dataset)
    objects = collected if objects is None else list(objects)
    unknown = [o for o in objects if o not in collected]
    if unknown:
        raise InputDataError(f"objects {unknown} were not collected; the dataset holds {collected}.")
    if len(collected) < 2:
        raise InputDataError(
            f"the dataset holds one object ({collected}); leaving it out leaves no data. Collect at least two."
        )
    cost_config = replace(CostModelConfig(**collection["cost_model"]), warm_start=False)
    psi_bounds = torch.tensor(inputs["psi_bounds"], dtype=DTYPE)
    theta_bounds = torch.tensor(inputs["theta_bounds"], dtype=DTYPE)
    boxes = inputs.get("object_psi_bounds") or {}
    results: list[FoldResult] = []
    for name in objects:
        i = collected.index(name)  # (seeds by the collection's order, whichever objects are left out)
        rows = [j for j, o in enumerate(dataset.objects) if o == name]
        if not rows:
            raise InputDataError(f"the dataset has no row of {name!r}, so no latent for it.")
        keep = torch.tensor([o != name for o in dataset.objects])
        # (the other objects' rows alone: even the worst valid cost that stands in for an
        # anomalous row's is theirs)
        cost = model_costs(dataset.cost[keep], [a for a, k in zip(dataset.anomaly, keep.tolist()) if k])
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", DroppedDataWarning)  # failed rows, as in the collection
            model = CostModel(config=cost_config, psi_bounds=psi_bounds, theta_bounds=theta_bounds).fit(
                dataset.theta[keep], dataset.psi[keep], cost
            )
        theta = dataset.theta[rows[0]]
        box = torch.tensor(boxes[name], dtype=DTYPE) if name in boxes else psi_bounds
        space = _FeatureSpace(theta.shape[0])  # the latent is known: only act_latent is used
        policy_seeds = [derive_seed(seed, i, e, _POLICY_TAG) for e in range(executions)]
        resets = [derive_seed(seed, i, e, _RESET_TAG) for e in range(executions)]  # the same for every setting
        chosen: dict[str, list[list[float]]] = {}
        jobs = []
        for setting, config in settings.items():
            chosen[setting] = []
            policy = SSTPolicy(shape_space=space, cost_model=model, psi_bounds=box, config=config)  # type: ignore[arg-type]
            for e, psi in enumerate(policy.act_latent_seeds(theta, policy_seeds)):
                psi = torch.clamp(psi, box[0], box[1])
                chosen[setting].append(psi.tolist())
                jobs.append(
                    Job(
                        collection["env_id"], name, tuple(psi.tolist()), seed=resets[e],
                        env_kwargs=dict(collection.get("env_kwargs", {})),
                        env_module=collection.get("env_module", "envs"),
                    )
                )
        ran = iter(runner.run(jobs))
        for setting in settings:
            mine = [next(ran) for _ in range(executions)]
            results.append(
                FoldResult(
                    name, setting, chosen[setting], [float(r.cost) for r in mine], [bool(r.anomaly) for r in mine],
                    seeds=resets, policy_seeds=policy_seeds,
                )
            )
    return results


def summarise_folds(
    results: list[FoldResult], *, reference: str | None = None, success_below: float | None = None
) -> dict[str, dict[str, Any]]:
    """Each setting's mean cost, and its difference from ``reference`` paired per fold.

    Args:
        results: From :func:`leave_one_object_out` (possibly several collections'
            results together, each fold one (collection, object)).
        reference: The setting the others are compared with (default: the first).
        success_below: Also report the share of executions with a cost below this.

    Returns:
        For each setting: ``mean_cost`` and ``n`` over its valid executions (finite, not
        flagged anomalous), ``anomalous`` and ``failed`` (non-finite) counts, which those
        figures leave out, ``fold_means`` (None for a fold without a valid execution),
        ``minus_reference`` (mean and 95 % half-width over the folds where both have a
        valid execution, and that count of folds) and, with ``success_below``,
        ``success_share`` (of the valid executions) and ``success_share_all`` (of every
        execution, an anomalous or failed one counting as no success).
    """
    settings = list(dict.fromkeys(r.setting for r in results))
    if not settings:
        raise InputDataError("no fold results to summarise")
    reference = settings[0] if reference is None else reference
    if reference not in settings:
        raise ConfigError(f"reference={reference!r} is not one of the settings {settings}.")
    means: dict[str, list[float | None]] = {s: [] for s in settings}
    for r in results:
        valid = r.valid_costs
        means[r.setting].append(sum(valid) / len(valid) if valid else None)
    out: dict[str, dict[str, Any]] = {}
    for s in settings:
        mine = [r for r in results if r.setting == s]
        costs = [c for r in mine for c in r.valid_costs]
        pairs = [a - b for a, b in zip(means[s], means[reference]) if a is not None and b is not None]
        entry: dict[str, Any] = {
            "mean_cost": sum(costs) / len(costs) if costs else math.nan,
            "n": len(costs),
            "anomalous": sum(a for r in mine for a in r.anomaly),
            "failed": sum(not math.isfinite(c) for r in mine for c in r.costs),
            "fold_means": means[s],
            "minus_reference": [*mean_ci(pairs), len(pairs)] if pairs else [math.nan, math.nan, 0],
        }
        if success_below is not None:
            entry["success_share"] = sum(c < success_below for c in costs) / len(costs) if costs else math.nan
            entry["success_share_all"] = sum(c < success_below for c in costs) / sum(len(r.costs) for r in mine)
        out[s] = entry
    return out


def lowest_mean_cost(summary: Mapping[str, Mapping[str, Any]]) -> str:
    """The setting of a :func:`summarise_folds` summary with the lowest mean cost.

    A setting without any valid execution (a NaN mean) ranks last, and of equal means
    the first in the summary's order wins (so with the paper's setting first, a tie
    keeps it).
    """
    if not summary:
        raise InputDataError("the summary holds no setting to choose from")

    def mean(name: str) -> float:
        value = summary[name]["mean_cost"]
        return value if math.isfinite(value) else math.inf

    return min(summary, key=mean)
