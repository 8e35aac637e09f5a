"""Self-supervised GP-UCB data collection for the SST cost model.

Use it to build the policy dataset ``(object, theta, psi, cost)`` of a skill: every
policy object starts from its expert demonstrations, then gets ``--iterations`` UCB
executions (BoTorch ``UpperConfidenceBound``, ``maximize=False``, theta fixed; qUCB with
``--batch q``), run through the simulation runner. The dataset is saved atomically
after every batch; ``--resume`` continues it (and the runner's cache skips finished
simulations). The fitted cost model is saved beside it, and so is the shape space
(fitted on the whole catalogue unless ``--shape-space`` gives one) whose latents it holds.

    python scripts/collect.py --task pour --objects cup_tumbler,cup_shot,cup_pint,cup_flute \\
        --output runs/pour_data.pt
    python scripts/collect.py --task pour --quick
"""

from __future__ import annotations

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
    collection_cache_dir,
    collection_files,
    parse_dataclass_args,
    parse_names,
    task_env_id,
)

from sst_torch.acquisition import (
    CollectionConfig,
    check_cross_demonstrations,
    collect,
    read_task,
)
from sst_torch.cost_model import latent_bounds
from sst_torch.errors import ConfigError, InputDataError
from sst_torch.runner import Runner, RunnerConfig
from sst_torch.shape_space import ShapeSpace, ShapeSpaceConfig
from sst_torch.trust_region import TrustRegionConfig


@dataclass
class Args(AcquisitionArgs, CostModelArgs):
    task: str = "pour"
    """The skill: "pour" or "scoop"."""
    env_id: str | None = None
    """A Gymnasium id to use instead of the task's (e.g. a test env)."""
    env_module: str = "envs"
    """The module that registers the env id (imported by every worker)."""
    objects: str | None = None
    """Comma-separated policy objects; default: the first 4 of the catalogue (2 with --quick)."""
    shape_space: str | None = None
    """Shape-space file (ShapeSpace.save); default: fit one on the catalogue's clouds."""
    n_components: int = 5
    """Latent dimension when the shape space is fitted here (2 with --quick)."""
    iterations: int = 50
    """Executions per object after its demonstrations (3 with --quick): --initial space-filling ones, then UCB."""
    initial: int = 0
    """Space-filling (Sobol) controls per object, counted in --iterations (0: UCB only, as in the paper)."""
    cross_demonstrations: bool = False
    """Execute the other objects' demonstrations on each object first, counted in --iterations (off, as in the paper)."""
    trust_region: bool = False
    """UCB searches a TuRBO-style box around each object's best control so far (TrustRegionConfig defaults; off: the whole box, as in the paper)."""
    batch: int = 1
    """q: simulations proposed per object and round (qUCB when > 1)."""
    seed: int = 0
    """Seed of every random choice."""
    output: str | None = None
    """Dataset file; default runs/collect_<task>.pt. The cost model goes to <stem>_cost_model.pt after every batch,
    the shape space to <stem>_shape_space.pt (<name>.cost_model.pt and <name>.shape_space.pt for a file name without
    a suffix)."""
    backend: str = "local"
    """Runner backend: "local" (process pool) or "ray"."""
    ray_address: str | None = None
    """Address for ray.init; default: a local instance."""
    workers: int | None = None
    """Local worker processes; default: the CPU count."""
    resume: bool = False
    """Continue the dataset at --output (finished simulations come from the cache)."""
    overwrite: bool = False
    """Replace an existing dataset at --output (without it, or --resume, an existing one is an error)."""
    quick: bool = False
    """A tiny end-to-end run (2 objects, 3 iterations, small optimiser budget)."""
    no_progress: bool = False
    """Hide the progress bars."""


def parse_args() -> Args:
    return parse_dataclass_args(Args, __doc__)


def main() -> None:
    args = parse_args()
    env_id = args.env_id or task_env_id(args.task)
    if args.quick:
        args.iterations = min(args.iterations, 3)
        args.n_components = min(args.n_components, 2)

    # every setting is checked before the catalogue is read and the shape space fitted
    # (the object names against the catalogue only after it is read)
    check_at_least(args, {"n_components": 1}, seed="seed")  # (a seed of 2**32 or more gave another seed's jobs)
    given_objects = parse_names(args.objects, "objects") if args.objects else None
    acq = args.acquisition_config(batch=args.batch)
    if args.quick:
        acq = args.acquisition_config(batch=args.batch, num_restarts=2, raw_samples=64, mc_samples=64)
    config = CollectionConfig(
        env_id=env_id,
        iterations=args.iterations,
        initial=min(args.initial, args.iterations) if args.quick else args.initial,
        cross_demonstrations=args.cross_demonstrations,
        trust_region=TrustRegionConfig() if args.trust_region else None,
        seed=args.seed,
        acquisition=acq,
        cost_model=args.cost_model_config(),
        env_module=args.env_module,
    )
    output = Path(args.output or f"runs/collect_{args.task}.pt")
    check_output_paths(files={"output": str(output)})
    if output.exists() and not (args.resume or args.overwrite):
        raise SystemExit(f"--output {output} exists; pass --resume to continue it, --overwrite to replace it, or another --output.")
    if args.resume and args.overwrite:
        raise SystemExit("--resume continues the dataset at --output and --overwrite replaces it; pass one.")
    files = collection_files(output, args.shape_space)
    space_path = files["shape space"]
    given_space = None
    if args.shape_space:  # (a missing or wrong file was found only after the catalogue was read)
        try:
            given_space = ShapeSpace.load(space_path)
        except (OSError, InputDataError) as exc:
            raise SystemExit(f"--shape-space {args.shape_space!r}: {exc}") from None
    runner_config = RunnerConfig(
        backend=args.backend,
        n_workers=args.workers,
        cache_dir=str(collection_cache_dir(output)),
        progress=not args.no_progress,
        ray_address=args.ray_address,
    )

    # seeding: one block, every random choice below derives from args.seed
    torch.manual_seed(args.seed)

    start = time.monotonic()
    task = read_task(env_id, env_module=args.env_module, seed=args.seed)  # the whole catalogue
    default_n = 2 if args.quick else 4
    objects = given_objects or list(task.catalogue[:default_n])
    unknown = [o for o in objects if o not in task.catalogue]
    if unknown:
        raise SystemExit(f"--objects {unknown} are not in the catalogue {list(task.catalogue)}.")
    try:  # (the demonstrations' count is known once the catalogue is read; before any CPD)
        check_cross_demonstrations(objects, task.demonstrations, config)
    except ConfigError as exc:
        raise SystemExit(f"--cross-demonstrations: {exc}") from None
    # a resume continues in the shape space the dataset's latents live in: the given one,
    # or the one saved beside the dataset (not a refit, which repeats the CPD of every object)
    resumed_space = args.resume and not args.shape_space and space_path.is_file() and output.exists()
    wanted = min(args.n_components, len(task.clouds) - 1)  # (PCA on the catalogue keeps at most n - 1)
    if args.shape_space or resumed_space:
        space = given_space if given_space is not None else ShapeSpace.load(space_path)
        if resumed_space and space.training_latents.shape[1] != wanted:
            raise SystemExit(
                f"--resume: the dataset's shape space {space_path} has {space.training_latents.shape[1]} components, "
                f"not --n-components {args.n_components} ({wanted} here); resume with its setting, or --overwrite."
            )
    else:
        space = ShapeSpace.fit(list(task.clouds.values()), config=ShapeSpaceConfig(n_components=wanted))
    thetas = torch.stack([space.encode(task.clouds[o].to(space.canonical.dtype)) for o in objects])

    saved = bool(args.shape_space) or resumed_space  # a given or resumed shape-space file is not rewritten
    # a new dataset collected in a given shape space: a space beside it from an earlier
    # run goes (a later --resume, or transfer.py, without --shape-space would load it)
    beside = collection_files(output)["shape space"]  # (with --shape-space, not space_path)
    stale = bool(not args.resume and args.shape_space and beside.is_file()
                 and beside.resolve() != space_path.resolve())

    def save_space(*_: object) -> None:
        # the space the dataset's latents live in, for evaluating or transferring later;
        # saved right after collect first saves the dataset (collect's on_save), once it
        # has accepted the output, so a refused resume changes nothing
        nonlocal saved, stale
        if stale:
            beside.unlink(missing_ok=True)
            stale = False
        if not saved:
            space.save(space_path)
            saved = True

    with Runner(runner_config) as runner:
        data, model = collect(
            objects=objects,
            thetas=thetas,
            demonstrations=task.demonstrations,
            psi_bounds=task.psi_bounds,
            theta_bounds=latent_bounds(space.training_latents, margin=config.cost_model.theta_margin),
            object_psi_bounds=task.object_psi_bounds,
            runner=runner,
            config=config,
            output=output,
            resume=args.resume,
            overwrite=args.overwrite,
            on_save=save_space,
        )
        save_space()
        executed = runner.n_executed
    summary = {
        "output": str(output),
        "cost_model": str(files["cost model"]),
        "shape_space": str(space_path),
        "rows": len(data),
        "executed": executed,
        "failed": int((~torch.isfinite(data.cost)).sum()),
        "anomalous": int(sum(data.anomaly)),
        "best_cost": {  # over valid costs (finite, not anomalous); None where there is none
            o: min((c for n, c in zip(data.objects, data.valid_cost.tolist()) if n == o and math.isfinite(c)), default=None)
            for o in objects
        },
        "wall_s": round(time.monotonic() - start, 1),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
