"""Check the cost model on held-out objects, and UCB against random sampling.

Use it after (or instead of) ``scripts/collect.py`` to measure what the GP cost model
has learned: collect on 4 policy objects, then execute 100 random controls on each of 2
held-out objects and report the Spearman correlation between predicted and simulated
cost (``spearman``, target >= 0.6). It also runs GP-UCB and random sampling at the same
budget on each held-out object, from its demonstrations, and reports the best cost each
found among its new executions (``ucb_best``, ``random_best``; target: UCB's mean best <= random's), and a
leave-one-object-out comparison of the kernels on the collected data
(``kernels_leave_one_object_out``, and ``kernels_on_random_controls``: each fitted on
all of it and scored on the random controls; ``--compare`` picks the settings).

Diagnostics say where a low ``spearman`` comes from. ``spearman_tie_ceiling`` is the
best ``spearman`` a model without exact ties could reach on these controls: most of
them cost exactly the same (``tied_fraction`` at ``tied_cost``; pouring nothing costs
1), and such a model orders those arbitrarily. ``spearman_untied`` scores the model on
the other controls only. ``spearman_retest`` ranks the
held-out objects' random controls against the same controls re-run with other reset
seeds (the noise ceiling), ``spearman_policy_objects``
scores 100 random controls on each policy object (shapes the model was trained on), and
``spearman_own_half`` fits one held-out object's GP on half of its own random controls
and scores the other half (no shape transfer). ``spearman_random_trained`` fits the GP
on the policy objects' random controls (drawn like the held-out ones) instead of the
collected data, keyed by how many per object: ``--iterations`` of them (the
collection's budget) and all ``--n-random``; ``spearman_random_and_collected`` fits it
on all of them and the collected data. ``features`` repeats the main figure, the policy
objects' one and the random-trained one at the collection's budget with FSST's
``theta`` (the objects' hand-picked features, standardised on the policy objects) in
place of the learned latent: whether the shape representation limits the transfer.
None of these needs a new simulation. ``--initial N`` makes N of each policy
object's executions space-filling (Sobol) instead of UCB.

Executions the env flagged anomalous (simulator failures) are left out of every best
cost and every Spearman figure. The collected data enter each fit with them at the
highest valid cost (``Dataset.model_cost``), as in the collection; the diagnostic fits
on random controls leave them out.

``collection`` records the settings of the collection the model was fitted on (with
``--dataset``, the dataset's; ``iterations`` and ``initial`` are its too); ``beta``,
``beta_schedule`` and the cost-model flags are this run's, which its held-out UCB
comparison used.

    python scripts/evaluate_cost_model.py --task pour --json runs/eval_pour.json
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import torch
from _cli import (
    AcquisitionArgs,
    CostModelArgs,
    check_at_least,
    check_output_paths,
    load_dataset,
    parse_dataclass_args,
    parse_names,
    provenance,
    task_env_id,
)

from sst_torch.acquisition import (
    CollectionConfig,
    collect,
    job_seed,
    read_task,
)
from sst_torch.atomic import atomic_json_dump
from sst_torch.cost_model import (
    CostModel,
    CostModelConfig,
    compare_kernels,
    latent_bounds,
    spearman,
)
from sst_torch.errors import InputDataError
from sst_torch.experiment import read_features
from sst_torch.policies.fsst import FeatureEncoder
from sst_torch.runner import Job, JobResult, Runner, RunnerConfig
from sst_torch.shape_space import ShapeSpace, ShapeSpaceConfig


@dataclass
class Args(AcquisitionArgs, CostModelArgs):
    task: str = "pour"
    """The skill: "pour" or "scoop"."""
    env_id: str | None = None
    """A Gymnasium id to use instead of the task's (e.g. a test env)."""
    env_module: str = "envs"
    """The module that registers the env id."""
    json: str = "runs/eval_cost_model.json"
    """Where the JSON report is written."""
    objects: str | None = None
    """Comma-separated policy objects (default: 4 drawn by --seed)."""
    held_out: str | None = None
    """Comma-separated held-out objects (default: 2 others drawn by --seed)."""
    shape_space: str | None = None
    """Shape-space file; default: fit on the catalogue without the held-out objects."""
    n_components: int = 5
    """Latent dimension when the shape space is fitted here."""
    dataset: str | None = None
    """A dataset from collect.py on the policy objects (its rows are re-encoded in this script's shape
    space; --objects defaults to its objects); default: collect here."""
    iterations: int = 50
    """Executions per policy object when collecting here (--initial of them space-filling, then UCB)."""
    initial: int = 0
    """Space-filling (Sobol) controls per policy object, counted in --iterations (0: UCB only, as in the paper)."""
    n_random: int = 100
    """Random controls executed on each held-out object."""
    budget: int = 20
    """Executions per held-out object for the UCB-versus-random comparison."""
    seed: int = 0
    """Seed of every random choice."""
    workers: int | None = None
    """Local worker processes; default: the CPU count."""
    backend: str = "local"
    """Runner backend: "local" or "ray"."""
    ray_address: str | None = None
    """With --backend ray: the cluster's address (default: a local Ray instance)."""
    cache_dir: str = "runs/eval_cache"
    """The runner's result cache (reruns skip finished simulations)."""
    compare: str = "all"
    """Comma-separated cost-model settings compared in kernels_leave_one_object_out and kernels_on_random_controls
    (product, product_nu1.5, product_nu0.5, product_shift, shared, rbf), or "all"."""
    quick: bool = False
    """A tiny run: 5 iterations, 20 random controls, budget 5."""
    no_progress: bool = False
    """Hide the progress bars."""


KERNEL_SETTINGS = {
    "product": dict(kernel="product", control_nu=2.5, control_shift=False),
    "product_nu1.5": dict(kernel="product", control_nu=1.5, control_shift=False),
    "product_nu0.5": dict(kernel="product", control_nu=0.5, control_shift=False),
    "product_shift": dict(kernel="product", control_nu=2.5, control_shift=True),
    "shared": dict(kernel="shared", control_nu=2.5, control_shift=False),
    "rbf": dict(kernel="rbf", control_shift=False),
}
"""The cost-model settings the report compares on the collected data (``--compare``)."""


def compared_settings(compare: str) -> list[str]:
    """The names ``--compare`` selects from :data:`KERNEL_SETTINGS`, checked before any work."""
    if compare.strip() == "all":
        return list(KERNEL_SETTINGS)
    names = [n.strip() for n in compare.split(",") if n.strip()]
    unknown = [n for n in names if n not in KERNEL_SETTINGS]
    if unknown or not names:
        raise SystemExit(
            f"--compare {compare!r} names {unknown or 'no setting'}; give a comma-separated list of "
            f"{', '.join(KERNEL_SETTINGS)}, or all."
        )
    return list(dict.fromkeys(names))


def valid_costs(results: list[JobResult]) -> torch.Tensor:
    """The costs of runner results, with NaN where the simulation failed or the env
    flagged it anomalous (as :attr:`~sst_torch.acquisition.Dataset.valid_cost` masks the
    collected ones): every figure, and every fit on random controls, below leaves those out."""
    return torch.tensor(
        [math.nan if r.anomaly else r.cost for r in results], dtype=torch.float64
    )


def choose_objects(args: Args, order: list[str], recorded: list[str] | None) -> tuple[list[str], list[str]]:
    """The policy and held-out objects: ``--objects`` (else the dataset's ``recorded``
    ones, else the first 4 of the seeded catalogue ``order`` that are not ``--held-out``)
    and ``--held-out`` (else the next 2 of ``order``); exits naming a bad choice."""
    catalogue = sorted(order)
    given_held_out = parse_names(args.held_out, "held-out") if args.held_out else []
    objects = parse_names(args.objects, "objects") if args.objects else recorded or [o for o in order if o not in given_held_out][:4]
    held_out = given_held_out or [o for o in order if o not in objects][:2]
    unknown = [o for o in objects + held_out if o not in catalogue]
    if unknown:
        raise SystemExit(f"--objects/--held-out: {unknown} are not in the catalogue {catalogue}.")
    if set(objects) & set(held_out):
        raise SystemExit(f"--held-out {held_out} must not share objects with the policy objects {objects}.")
    if len(set(objects)) < 2:
        raise SystemExit(
            f"--objects {objects}: the cost model needs at least 2 policy objects (the kernels are compared "
            "leaving one object out); give more, or a --dataset on more."
        )
    if not held_out:
        raise SystemExit(
            f"No held-out object is left: the catalogue's objects {catalogue} are all policy objects; "
            "give fewer --objects, or name --held-out."
        )
    if recorded is not None and set(recorded) != set(objects):
        raise SystemExit(f"--dataset holds {recorded}, not the policy objects {objects}; omit --objects to use the dataset's.")
    return objects, held_out


def apply_quick(args: Args) -> None:
    """``--quick``'s limits: 5 iterations (``--initial`` at most as many, as collect.py
    does), 20 random controls, budget 5."""
    args.iterations, args.n_random, args.budget = min(args.iterations, 5), min(args.n_random, 20), min(args.budget, 5)
    args.initial = min(args.initial, args.iterations)


def parse_args() -> Args:
    return parse_dataclass_args(Args, __doc__)


def main() -> None:
    args = parse_args()
    started = provenance()  # (the code and machine this run starts on)
    env_id = args.env_id or task_env_id(args.task)
    if args.quick:
        apply_quick(args)
    # the counts are checked before any work (the own-half ceiling fits half the random
    # controls and ranks the other half; random sampling's best takes the first --budget)
    if args.n_random < 4:
        raise SystemExit(f"--n-random must be at least 4 (half to fit, half to rank); got {args.n_random}.")
    if not 1 <= args.budget <= args.n_random:
        raise SystemExit(f"--budget must be between 1 and --n-random ({args.n_random}); got {args.budget}.")
    if args.n_components < 1:
        raise SystemExit(f"--n-components must be at least 1; got {args.n_components}.")
    if args.iterations < 1:
        raise SystemExit(
            f"--iterations must be at least 1 (executions per policy object, and the random controls per policy "
            f"object of spearman_random_trained); got {args.iterations}."
        )
    check_at_least(args, {}, seed="seed")  # (a seed of 2**32 or more gave another seed's simulations)
    compared = compared_settings(args.compare)
    check_output_paths(files={"json": args.json}, folders={"cache-dir": args.cache_dir})
    data = load_dataset(args.dataset, "dataset", env_id=env_id) if args.dataset else None
    if data is not None and data.adapted_objects:
        raise SystemExit(f"--dataset {args.dataset} is an adapted collection (trials on {data.adapted_objects}, "
                         "from transfer.py --adapted-out): a held-out evaluation needs the collection itself, whose "
                         "objects are all policy objects; give the dataset the adaptation started from.")
    given_space = None
    if args.shape_space:  # (read before the catalogue, so that a wrong file is named at once)
        try:
            given_space = ShapeSpace.load(args.shape_space)
        except (OSError, InputDataError) as exc:
            raise SystemExit(f"--shape-space {args.shape_space!r}: {exc}") from None

    fast = dict(num_restarts=2, raw_samples=64, mc_samples=64) if args.quick else {}
    config = CollectionConfig(
        env_id=env_id, iterations=args.iterations, initial=args.initial, seed=args.seed, env_module=args.env_module,
        acquisition=args.acquisition_config(**fast), cost_model=args.cost_model_config(),
    )
    runner_config = RunnerConfig(
        backend=args.backend, n_workers=args.workers, ray_address=args.ray_address, cache_dir=args.cache_dir,
        progress=not args.no_progress,
    )

    # seeding: one block; every random choice below derives from args.seed
    gen = torch.Generator().manual_seed(args.seed)
    torch.manual_seed(args.seed)

    start = time.monotonic()
    task = read_task(env_id, env_module=args.env_module, seed=args.seed)
    order = [task.catalogue[i] for i in torch.randperm(len(task.catalogue), generator=gen).tolist()]
    recorded = None if data is None else list(dict.fromkeys(data.objects))
    # the collection the report describes: the dataset's (its executions per object set
    # the random-trained budget), else this run's
    collection = config.to_dict() if data is None else dict(data.config.get("collection", {}))
    budget_per_object = int(collection.get("iterations", args.iterations))
    objects, held_out = choose_objects(args, order, recorded)
    try:  # read before any simulation: FSST's features, for the features diagnostic
        features = read_features(env_id, objects + held_out, env_module=args.env_module, seed=args.seed)
    except KeyError:  # (the env reports no info["features"]: the diagnostic is left out)
        features = None
    if given_space is not None:
        space = given_space
    else:
        clouds = [c for n, c in task.clouds.items() if n not in held_out]
        space = ShapeSpace.fit(clouds, config=ShapeSpaceConfig(n_components=min(args.n_components, len(clouds) - 1)))
    theta = {o: space.encode(task.clouds[o].to(space.canonical.dtype)) for o in objects + held_out}
    tb = latent_bounds(
        torch.cat([space.training_latents, torch.stack(list(theta.values()))]), margin=config.cost_model.theta_margin
    )
    with Runner(runner_config) as runner:
        # 1. the cost model from the policy objects
        if data is not None:
            # the dataset's latents come from collect.py's shape space; re-encode each row's
            # object in this one, so that training and held-out latents share one space
            data.theta = torch.stack([theta[o] for o in data.objects]).to(data.theta)
            model = CostModel(psi_bounds=task.psi_bounds, theta_bounds=tb, config=config.cost_model)
            model.fit(data.theta, data.psi, data.model_cost)
        else:
            data, model = collect(
                objects=objects, thetas=torch.stack([theta[o] for o in objects]),
                demonstrations=task.demonstrations, psi_bounds=task.psi_bounds, theta_bounds=tb,
                object_psi_bounds=task.object_psi_bounds, runner=runner, config=config,
            )
        # 2. random controls on the held-out objects: predicted against simulated
        random_psi, random_cost = {}, {}
        # (and on the policy objects, which separates the shapes' generalisation from
        # the controls' coverage; drawn after the held-out ones so those stay the same)
        for h, o in enumerate(held_out + objects):
            lo, hi = task.object_psi_bounds[o]
            psi = lo + torch.rand(args.n_random, 6, generator=gen, dtype=torch.float64) * (hi - lo)
            jobs = [Job(env_id, o, tuple(p.tolist()), seed=job_seed(args.seed, 100 + h, i), env_module=args.env_module) for i, p in enumerate(psi)]
            random_psi[o] = psi
            random_cost[o] = valid_costs(runner.run(jobs))

        def on_random(
            fitted: CostModel, names: list[str], encoding: dict[str, torch.Tensor] = theta
        ) -> tuple[torch.Tensor, torch.Tensor]:
            """A model's predictions at the finite random controls of ``names``, and their costs."""
            return pool({o: predict_random(fitted, o, encoding) for o in names})

        def predict_random(
            fitted: CostModel, o: str, encoding: dict[str, torch.Tensor] = theta
        ) -> tuple[torch.Tensor, torch.Tensor]:
            ok = torch.isfinite(random_cost[o])
            with torch.no_grad():
                return fitted.predict(encoding[o], random_psi[o][ok])[0], random_cost[o][ok]

        def pool(per: dict[str, tuple[torch.Tensor, torch.Tensor]]) -> tuple[torch.Tensor, torch.Tensor]:
            return torch.cat([p for p, _ in per.values()]), torch.cat([c for _, c in per.values()])

        def fitted_on(
            theta_rows: torch.Tensor, psi_rows: torch.Tensor, cost_rows: torch.Tensor,
            model_config: CostModelConfig | None = None, theta_bounds: torch.Tensor = tb,
        ) -> CostModel:
            fitted = CostModel(psi_bounds=task.psi_bounds, theta_bounds=theta_bounds, config=model_config or config.cost_model)
            return fitted.fit(theta_rows, psi_rows, cost_rows)

        per = {o: predict_random(model, o) for o in held_out + objects}
        per_object = {o: spearman(*ps) for o, ps in per.items()}
        held_pred, held_sim = pool({o: per[o] for o in held_out})
        pooled = {"held_out": spearman(held_pred, held_sim), "policy": spearman(*pool({o: per[o] for o in objects}))}
        # the ceiling that ties set: most random controls cost exactly the same (nothing
        # poured), and a model that never predicts exact ties, however good, orders them
        # arbitrarily; the best it can score ranks every control in the simulated order
        order = torch.empty_like(held_sim)
        order[held_sim.argsort(stable=True)] = torch.arange(held_sim.numel(), dtype=held_sim.dtype)
        tie_value = held_sim.max()
        untied = held_sim < tie_value
        tie_diagnostics = {
            "spearman_tie_ceiling": spearman(order, held_sim),
            "tied_fraction": float((~untied).double().mean()),
            "tied_cost": float(tie_value),
            "spearman_untied": spearman(held_pred[untied], held_sim[untied]) if untied.sum() >= 2 else float("nan"),
        }
        # the noise ceiling: the held-out objects' random controls again, other reset seeds
        retest = {}
        for h, o in enumerate(held_out):
            jobs = [Job(env_id, o, tuple(p.tolist()), seed=job_seed(args.seed, 300 + h, i), env_module=args.env_module) for i, p in enumerate(random_psi[o])]
            again = valid_costs(runner.run(jobs))
            ok = torch.isfinite(random_cost[o]) & torch.isfinite(again)
            retest[o] = spearman(random_cost[o][ok], again[ok])
        # a ceiling: one object's GP fitted on half of its random controls, scored on the
        # other half (no shape transfer; controls from the same distribution)
        ceiling = {}
        for o in held_out:
            ok = torch.isfinite(random_cost[o])
            psi_o, cost_o = random_psi[o][ok], random_cost[o][ok]
            half = len(cost_o) // 2
            own = fitted_on(theta[o].expand(half, -1), psi_o[:half], cost_o[:half])
            with torch.no_grad():
                ceiling[o] = spearman(own.predict(theta[o], psi_o[half:])[0], cost_o[half:])
        # the data's share: the same GP fitted on the policy objects' random controls (drawn
        # like the held-out ones, none chosen by UCB; the first n per object, at the
        # collection's budget and at all of them), and on all of them added to the
        # collected data, scored on the held-out random controls (no new simulation)
        def fit_score(theta_rows: torch.Tensor, psi_rows: torch.Tensor, cost_rows: torch.Tensor) -> float:
            return spearman(*on_random(fitted_on(theta_rows, psi_rows, cost_rows), held_out))

        def random_rows(n: int, encoding: dict[str, torch.Tensor] = theta) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            return (
                torch.cat([encoding[o].expand(n, -1) for o in objects]),
                torch.cat([random_psi[o][:n] for o in objects]),
                torch.cat([random_cost[o][:n] for o in objects]),
            )

        random_trained = {str(n): fit_score(*random_rows(n)) for n in sorted({min(budget_per_object, args.n_random), args.n_random})}
        rows = random_rows(args.n_random)
        random_and_collected = fit_score(
            torch.cat([rows[0], data.theta]), torch.cat([rows[1], data.psi]), torch.cat([rows[2], data.model_cost])
        )
        # the representation's share: the same data with FSST's theta, the objects'
        # hand-picked features standardised on the policy objects (no new simulation)
        feature_diagnostics = None  # (an env without features: no such diagnostic)
        if features is not None:
            feature_names = tuple(next(iter(features.values())))
            encoder = FeatureEncoder(feature_names, [features[o] for o in objects])
            feature_theta = {o: encoder.encode(features[o]) for o in objects + held_out}
            ftb = latent_bounds(torch.stack(list(feature_theta.values())), margin=config.cost_model.theta_margin)

            def feature_score(theta_rows: torch.Tensor, psi_rows: torch.Tensor, cost_rows: torch.Tensor, names: list[str]) -> float:
                fitted = fitted_on(theta_rows, psi_rows, cost_rows, theta_bounds=ftb)
                return spearman(*on_random(fitted, names, feature_theta))

            collected_rows = (torch.stack([feature_theta[o] for o in data.objects]), data.psi, data.model_cost)
            n_budget = min(budget_per_object, args.n_random)
            feature_diagnostics = {
                "names": list(feature_names),
                "spearman": feature_score(*collected_rows, held_out),
                "spearman_policy_objects": feature_score(*collected_rows, objects),
                "spearman_random_trained": {str(n_budget): feature_score(*random_rows(n_budget, feature_theta), held_out)},
            }
        # 3. GP-UCB against random sampling, same budget, from the same demonstrations
        ucb_best, random_best, demo_best = {}, {}, {}
        for o in held_out:
            ucb_data, _ = collect(
                objects=[o], thetas=theta[o][None], demonstrations=task.demonstrations,
                psi_bounds=task.object_psi_bounds[o], theta_bounds=tb,
                runner=runner, config=dataclasses.replace(config, iterations=args.budget, initial=0),
            )
            costs = ucb_data.valid_cost.tolist()  # NaN where failed or anomalous
            demo_costs = [c for c, s in zip(costs, ucb_data.source) if s == "demo"]
            ucb_costs = [c for c, s in zip(costs, ucb_data.source) if s == "ucb"]
            rand = random_cost[o][: args.budget].tolist()
            # best of the new executions only: the demonstrations are shared by both
            ucb_best[o] = min((x for x in ucb_costs if x == x), default=float("nan"))
            random_best[o] = min((x for x in rand if x == x), default=float("nan"))
            demo_best[o] = min((x for x in demo_costs if x == x), default=float("nan"))
        executed = runner.n_executed
    finite = torch.isfinite(data.model_cost)
    group = torch.tensor([objects.index(o) for o in data.objects])
    # the kernels compared on the collected data: leave one policy object out, and fitted
    # on all of it and scored on the random controls (no new simulation)
    base = dataclasses.replace(config.cost_model, warm_start=False)
    configs = {name: dataclasses.replace(base, **KERNEL_SETTINGS[name]) for name in compared}
    kernels = compare_kernels(
        data.theta[finite], data.psi[finite], data.model_cost[finite], psi_bounds=task.psi_bounds, group=group[finite],
        seed=args.seed, configs=configs,
    )
    kernels_on_random = {}
    for name, kernel_config in configs.items():
        fitted = fitted_on(data.theta, data.psi, data.model_cost, kernel_config)
        kernels_on_random[name] = {
            "policy_objects": spearman(*on_random(fitted, objects)),
            "held_out": spearman(*on_random(fitted, held_out)),
        }
    report = {
        "task": args.task, "env_id": env_id, "objects": objects, "held_out": held_out,
        "spearman": pooled["held_out"],
        "spearman_policy_objects": pooled["policy"],
        **tie_diagnostics,
        "spearman_per_object": per_object,
        "spearman_own_half": ceiling,
        "spearman_retest": retest,
        "spearman_random_trained": random_trained,
        "spearman_random_and_collected": random_and_collected,
        "random_cost_mean": {o: float(c[torch.isfinite(c)].mean()) for o, c in random_cost.items()},
        "ucb_best": ucb_best, "random_best": random_best, "demo_best": demo_best,
        "ucb_best_mean": sum(ucb_best.values()) / len(ucb_best),
        "random_best_mean": sum(random_best.values()) / len(random_best),
        "features": feature_diagnostics,
        "kernels_leave_one_object_out": kernels,
        "kernels_on_random_controls": kernels_on_random,
        "n_train": model.num_data, "n_random": args.n_random, "budget": args.budget,
        "iterations": budget_per_object, "initial": collection.get("initial", args.initial),
        "collection": collection, "dataset": args.dataset,
        "kernel": args.kernel, "control_nu": args.control_nu, "control_shift": args.control_shift,
        "psi_features": args.psi_features,
        "prior_mean": args.prior_mean, "beta": args.beta, "beta_schedule": args.beta_schedule,
        "seed": args.seed, "executed": executed,
        "wall_s": round(time.monotonic() - start, 1),
        "provenance": started,
    }
    report["targets_met"] = {
        "spearman>=0.6": report["spearman"] >= 0.6,
        "ucb_best<=random_best": report["ucb_best_mean"] <= report["random_best_mean"],
    }
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    atomic_json_dump(report, args.json)
    print(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
