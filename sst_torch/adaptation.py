"""Few-shot adaptation on a new object: SST's transfer, then UCB trials on the object itself.

The paper stops at the transfer: SST executes ``argmin mu + kappa * sigma`` on the new
object once. Where the policy objects have not taught the cost model how the new shape
behaves, that first control can fail, and a robot that may try again should learn from
it. :func:`adapt` does what :func:`~sst_torch.acquisition.collect` does for a policy
object, but on the new object and starting from the collection's data: its first trial
is SST's choice, every later one is proposed by BoTorch UCB with the object's ``theta``
fixed (:func:`~sst_torch.acquisition.propose_controls`), and after every round the cost
model is refitted on the collection's executions plus the trials (with
``hyperparameters="keep"``, conditioned on them with the collection's hyperparameters).
It recommends the executed control that the last model scores best (``mu + kappa *
sigma``; with ``recommend="observed"``, the one with the lowest simulated cost), so it
only recommends a control it has seen work or fail. ``proposals="random"`` draws the later
trials uniformly in the box instead: the ablation of UCB's proposals. ``initial=`` adds
controls to try right after SST's choice, such as the baselines' (WARP's warped
demonstrations, R's regression), so that the trials also start where the demonstrations
point.

Example:
    >>> adaptation = adapt(policy, theta, data=data, runner=runner, env_id="sst/Pour-v1",
    ...                    object="my_cup", config=AdaptationConfig(trials=5))
    >>> adaptation.best_psi, adaptation.trials.cost      # `6`, `5`
    >>> adaptation.policy.act_latent(theta)              # SST on the adapted model

The trials go through the :class:`~sst_torch.runner.Runner`, so with its cache an
interrupted adaptation resumes: the fits are deterministic given the data (and, with
``warm_start``, given the same starting model), so a rerun proposes the same controls
and finds their results in the cache. The runner does not cache a failed simulation,
so a rerun simulates a failed trial again (and, where it now succeeds, goes on from a
different model).
"""

from __future__ import annotations

import copy
import hashlib
import math
import warnings
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field, replace
from typing import Any

import torch
from torch import Tensor

from sst_torch.acquisition import AcquisitionConfig, Dataset, derive_seed, propose_controls
from sst_torch.config_values import check_choices, check_seed, normalise_numbers
from sst_torch.cost_model import CostModel
from sst_torch.errors import ConfigError, DroppedDataWarning, ImputedDataWarning, InputDataError
from sst_torch.policies.sst import SSTPolicy, _as_latent
from sst_torch.runner import Job, Runner

__all__ = ["HYPERPARAMETERS", "PROPOSALS", "RECOMMENDATIONS", "Adaptation", "AdaptationConfig", "adapt"]

DTYPE = torch.float64
#: The tag of the adaptation's seeds, the last part of each
#: :func:`~sst_torch.acquisition.derive_seed` (the protocol's are 3, 5, 7 and 11, model
#: selection's 13, 17 and 19), so that they differ from every other seed of the project.
_SEED_TAG = 23
#: How :func:`adapt` proposes the trials after the first (:attr:`AdaptationConfig.proposals`).
PROPOSALS = ("ucb", "random")
#: How :func:`adapt` picks the trial it recommends (:attr:`AdaptationConfig.recommend`).
RECOMMENDATIONS = ("model", "observed")
#: What :func:`adapt`'s refits do with the cost model's hyperparameters (:attr:`AdaptationConfig.hyperparameters`).
HYPERPARAMETERS = ("refit", "keep")


@dataclass(frozen=True)
class AdaptationConfig:
    """Settings of :func:`adapt`.

    Attributes:
        trials: Executions on the object, the first SST's choice (at least 1).
        acquisition: UCB settings of the later trials (``beta``; ``batch`` q runs q
            trials per round in parallel).
        target: Stop after the first round in which a trial's valid cost is at most
            this (a success: e.g. the task's success threshold); None: run every trial.
        seed: Seed of the trials' env resets and of the acquisition optimiser.
        proposals: How the trials after the first are chosen: ``"ucb"`` (default) or
            ``"random"``, uniform random controls in the object's box (seeded), ``q``
            per round, with the same refits and the same recommendation: the ablation
            that shows what the cost model's proposals add to trying controls at random.
        recommend: Which trial is recommended: ``"model"`` (default), the one the
            refitted model scores best (``mu + kappa * sigma``), which discounts a lucky
            reset; or ``"observed"``, the one with the lowest valid cost as simulated,
            which keeps a success that the model smooths away as noise (a narrow dip,
            such as a scoop among pushes). Both pick among the trials with a valid cost.
        hyperparameters: What each round does to the cost model: ``"refit"`` (default)
            fits its hyperparameters again on the collection and the trials
            (:meth:`~sst_torch.cost_model.CostModel.fit`, warm-started from the
            collection's only with its ``CostModelConfig.warm_start``); ``"keep"``
            keeps the policy's cost model's hyperparameters and conditions it on the
            collection and the trials (:meth:`~sst_torch.cost_model.CostModel.condition`:
            no fit, so a few trials cannot move the kernel's lengthscales, and a round
            costs a GP solve instead of a fit).
    """

    trials: int = 10
    acquisition: AcquisitionConfig = field(default_factory=AcquisitionConfig)
    target: float | None = None
    seed: int = 0
    proposals: str = "ucb"
    recommend: str = "model"
    hyperparameters: str = "refit"

    def __post_init__(self) -> None:
        normalise_numbers(self)
        if isinstance(self.trials, bool) or not isinstance(self.trials, int) or self.trials < 1:
            raise ConfigError(f"trials={self.trials!r} must be an integer >= 1 (the first is SST's choice).")
        if not isinstance(self.acquisition, AcquisitionConfig):
            raise ConfigError(f"acquisition must be an AcquisitionConfig; got {type(self.acquisition).__name__}.")
        if self.target is not None and not (isinstance(self.target, (int, float)) and math.isfinite(self.target)):
            raise ConfigError(f"target={self.target!r} must be a finite cost or None (run every trial).")
        check_seed(self.seed)
        check_choices(self, {"proposals": PROPOSALS, "recommend": RECOMMENDATIONS, "hyperparameters": HYPERPARAMETERS})


@dataclass
class Adaptation:
    """What :func:`adapt` did.

    Attributes:
        trials: The trials as a :class:`~sst_torch.acquisition.Dataset` (source
            ``"transfer"`` for the first, ``"initial"`` for the ``initial`` controls,
            ``"ucb"`` or ``"random"`` for the others;
            rounds 0, 1, ...).
        data: The collection's rows and then the trials, as one dataset: what
            :attr:`model` was fitted on. Its record is the collection's, with the
            adaptation's settings appended to ``config["adaptations"]``. Passed to
            :func:`adapt` on another object with an SST policy on :attr:`model` (in that
            object's box), it carries what was learnt on this one (continual transfer);
            saved beside the model in ``scripts/collect.py``'s layout, it is a collection
            that ``transfer.py`` and ``adapt_catalogue.py`` read.
        model: The cost model refitted on the collection's executions and the trials
            (conditioned on them, with :attr:`AdaptationConfig.hyperparameters` ``"keep"``).
        policy: The SST policy on that model (the same shape space, box and settings).
        best_index: The recommended trial (:attr:`AdaptationConfig.recommend`): by
            default the one whose control the refitted model scores best, among those
            with a valid cost (among all where none has one; where every trial failed in
            the runner, :func:`adapt` raises ``InputDataError`` instead).
        best_psi: That trial's control, the recommendation: a `6` float64 tensor.
        best_score: Its score ``mu + kappa * sigma`` under :attr:`model`.
        stopped_early: Whether ``target`` was reached before the last trial.
    """

    trials: Dataset
    data: Dataset
    model: CostModel
    policy: SSTPolicy
    best_index: int
    best_psi: Tensor
    best_score: float
    stopped_early: bool

    def summary(self) -> dict[str, Any]:
        """Plain values, for a report."""
        valid = self.trials.valid_cost
        return {
            "psi": self.trials.psi.tolist(),
            "cost": [None if not math.isfinite(c) else c for c in self.trials.cost.tolist()],
            "left_out": [not math.isfinite(c) for c in valid.tolist()],  # (failed or flagged anomalous)
            "seeds": list(self.trials.seeds),
            "source": list(self.trials.source),
            "best_index": self.best_index,
            "best_psi": self.best_psi.tolist(),
            "best_score": self.best_score,
            "stopped_early": self.stopped_early,
        }


def adapt(
    policy: SSTPolicy,
    theta: Tensor,
    *,
    data: Dataset,
    runner: Runner,
    env_id: str,
    object: str,
    env_kwargs: Mapping[str, Any] | None = None,
    env_module: str = "envs",
    config: AdaptationConfig | None = None,
    initial: Tensor | None = None,
) -> Adaptation:
    r"""Transfer to an object, then improve on it with UCB trials (see the module's docstring).

    Args:
        policy: The SST policy of the collection (its cost model is not changed: the
            refits work on a copy). Its box, :attr:`SSTPolicy.psi_bounds`, is the
            object's, and bounds the trials.
        theta: The object's `k` latent (:meth:`SSTPolicy.latent` of its cloud).
        data: The executions the cost model was fitted on (the collection's dataset);
            the refits use them with the trials.
        runner: Executes the trials.
        env_id: The Gymnasium id of the skill.
        object: The object's name in the env (a catalogue name, or a mesh spec's name,
            with the spec in ``env_kwargs["objects"]``).
        env_kwargs: ``gymnasium.make`` keyword arguments (JSON values).
        env_module: The module that registers ``env_id``.
        config: Settings; None means :class:`AdaptationConfig` defaults.
        initial: An `m x 6` tensor of controls to try after SST's choice and before
            UCB, in one round (source ``"initial"``), counted in ``config.trials``: e.g.
            the baselines' controls for the object (WARP's warped demonstrations, R's
            regression), which start the trials from where the demonstrations point
            when SST's model does not know the shape. Each must lie in the policy's box.
            None (default): SST's choice, then the proposals.

    Returns:
        An :class:`Adaptation`.
    """
    config = config if config is not None else AdaptationConfig()
    if not isinstance(config, AdaptationConfig):
        raise ConfigError(f"config must be an AdaptationConfig; got {type(config).__name__}.")
    k = policy.cost_model.dim_theta
    theta = _as_latent(theta, k=k)
    if len(data) == 0:
        raise InputDataError(
            "data holds no executions; adapt refits the cost model on the collection's data and the trials."
        )
    if data.theta.shape[1] != k:
        raise InputDataError(
            f"data holds {data.theta.shape[1]}-d latents but the cost model takes k={k}; "
            "give the dataset the model was fitted on."
        )
    if policy.cost_model.all_count != len(data):
        raise InputDataError(
            f"data holds {len(data)} executions but the policy's cost model was fitted on "
            f"{policy.cost_model.all_count}; give the dataset the model was fitted on (the refits replace "
            "the model's data with data and the trials)."
        )
    initial = _initial_controls(initial, policy.psi_bounds, config.trials)
    model = copy.deepcopy(policy.cost_model)
    adapted = SSTPolicy(shape_space=policy.shape_space, cost_model=model, psi_bounds=policy.psi_bounds,
                        config=policy.config)
    trials = Dataset(config={"adaptation": asdict(config), "object": object, "env_id": env_id,
                             "initial": None if initial is None else initial.tolist()})
    kwargs = dict(env_kwargs or {})

    def run_round(psi: Tensor, source: str, round_index: int) -> None:
        # (four parts, so that numpy's padding of shorter entropy cannot make it a collection's job_seed)
        seeds = [derive_seed(config.seed, len(trials) + j + 1, 0, _SEED_TAG) for j in range(psi.shape[0])]
        jobs = [Job(env_id, object, tuple(float(v) for v in p.tolist()), seed=s, env_kwargs=kwargs,
                    env_module=env_module) for p, s in zip(psi, seeds)]
        results = runner.run(jobs)
        trials.append(objects=[object] * len(jobs), theta=theta.expand(len(jobs), k), psi=psi, results=results,
                      seeds=seeds, source=source, round_index=round_index)
        # the collection's rows and the trials, anomalous ones at the worst valid cost of both (Dataset.model_cost)
        both = data.joined(trials)
        with warnings.catch_warnings():  # (the fit names every left-out row on every refit; named here once)
            warnings.simplefilter("ignore", DroppedDataWarning)
            (model.fit if config.hyperparameters == "refit" else model.condition)(
                both.theta, both.psi, both.model_cost)
        failed = [len(trials) - len(jobs) + j for j, r in enumerate(results) if not math.isfinite(r.cost)]
        if failed:
            first = next((r.error for r in results if r.error), None)
            warnings.warn(
                f"Adaptation trial(s) {failed} on {object!r} failed (a NaN or inf cost), so the cost model "
                f"leaves them out; they stay in the trials."
                + (f" The first failure: {first.splitlines()[0][:500]}" if first else ""),
                DroppedDataWarning, stacklevel=3,
            )
        flagged = [len(trials) - len(jobs) + j for j, r in enumerate(results) if r.anomaly and math.isfinite(r.cost)]
        if flagged:
            warnings.warn(
                f"Adaptation trial(s) {flagged} on {object!r} were flagged anomalous by the env; the cost model "
                "takes them at the highest valid cost (Dataset.model_cost), and they are not recommended.",
                ImputedDataWarning, stacklevel=3,
            )

    def reached() -> bool:
        valid = trials.valid_cost
        return config.target is not None and bool((valid[torch.isfinite(valid)] <= config.target).any())

    run_round(policy.act_latent(theta).reshape(1, -1), "transfer", 0)
    round_index = 1
    if initial is not None and not reached():
        run_round(initial, "initial", round_index)
        round_index += 1
    # the proposals' seeds take the object's name too, so that random trials differ between objects
    code = int.from_bytes(hashlib.sha256(object.encode()).digest()[:4], "big") >> 1
    while len(trials) < config.trials and not reached():
        q = min(config.acquisition.batch, config.trials - len(trials))
        acq = replace(config.acquisition, batch=q)
        # (the proposals' round count, so that a round of initial controls leaves their seeds as they were)
        seed = derive_seed(config.seed, round_index - (initial is not None), code, _SEED_TAG)
        if config.proposals == "ucb":
            # (step: the index of the trial to come, as collect counts an object's executions; GP-UCB's beta_t)
            psi = propose_controls(model, theta, config=acq, psi_bounds=policy.psi_bounds, seed=seed,
                                   step=len(trials) + 1)
        else:
            lo, hi = policy.psi_bounds
            u = torch.rand(q, lo.shape[0], generator=torch.Generator().manual_seed(seed), dtype=DTYPE)
            psi = lo + u * (hi - lo)
        run_round(psi, config.proposals, round_index)
        round_index += 1
    if all(trials.errors):
        raise InputDataError(
            f"Every one of the {len(trials)} trials on {object!r} in {env_id} (module {env_module}) failed, so there "
            f"is nothing to recommend. The first failure: {trials.errors[0].splitlines()[0][:500]} Check the env "
            "id, the object's name and env_kwargs (a mesh's spec in env_kwargs['objects'])."
        )
    with torch.no_grad():
        scores = adapted.score(theta, trials.psi)
    # recommended among the trials that gave a valid cost: a failed or anomalous one is
    # not (the model may score it well, having left it out or imputed it); where none
    # did (all anomalous, or failed), among all
    valid = torch.isfinite(trials.valid_cost)
    if config.recommend == "observed" and valid.any():  # (the lowest simulated cost; the first of equal ones)
        best = int(torch.where(valid, trials.valid_cost, torch.full_like(scores, math.inf)).argmin())
    else:
        best = int((torch.where(valid, scores, torch.full_like(scores, math.inf)) if valid.any() else scores).argmin())
    # the data the adapted model holds, as one dataset that a next adaptation can start from
    record = dict(data.config) | {"adaptations": list(data.config.get("adaptations", [])) + [trials.config]}
    return Adaptation(
        trials=trials, data=data.joined(trials, config=record), model=model, policy=adapted, best_index=best,
        best_psi=trials.psi[best].clone(), best_score=float(scores[best]), stopped_early=len(trials) < config.trials,
    )


def _initial_controls(initial: Tensor | None, bounds: Tensor, trials: int) -> Tensor | None:
    """``initial`` as an `m x 6` float64 tensor inside ``bounds``, with room for it among
    the trials after SST's choice, or an error naming the bad value."""
    if initial is None:
        return None
    initial = torch.as_tensor(initial, dtype=DTYPE, device=bounds.device)
    if initial.dim() != 2 or initial.shape[1] != bounds.shape[1] or initial.shape[0] == 0:
        raise InputDataError(
            f"initial must be an `m x {bounds.shape[1]}` tensor of controls (m >= 1); got shape {tuple(initial.shape)}."
        )
    if not torch.isfinite(initial).all():
        raise InputDataError(f"initial holds a non-finite control: {initial.tolist()}.")
    tol = 1e-9 * (bounds[1] - bounds[0])
    outside = ((initial < bounds[0] - tol) | (initial > bounds[1] + tol)).any(dim=1).nonzero().flatten().tolist()
    if outside:
        raise InputDataError(
            f"initial controls {outside} lie outside the policy's box (lower={bounds[0].tolist()}, "
            f"upper={bounds[1].tolist()}): clip them into it, as the baselines' controls are."
        )
    if initial.shape[0] > trials - 1:
        raise ConfigError(
            f"{initial.shape[0]} initial controls do not fit in trials={trials} after SST's choice; "
            f"give trials >= {initial.shape[0] + 1}."
        )
    return initial
