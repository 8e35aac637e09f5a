"""Transfer a collected skill to an object: SST's control for it, executed and scored.

The step after ``collect.py``: it loads the dataset, the cost model and the shape space
that ``collect.py --output`` saved, builds the SST policy (``argmin mu + kappa sigma``
over random controls in the object's box), encodes the object's cloud (its volume
sample, or with ``--partial`` a depth-camera view), executes the chosen control on
``--executions`` reset seeds through the runner and reports the costs with the model's
prediction at every executed control, beside the paper's baselines on the same seeds:
WARP (the canonical object's demonstrations warped onto the object) and R (a GP
regression from the policy objects' latents to one demonstration each, picked with
``--seed``). An object with an expert demonstration gets its demonstrations executed
too, for reference (a warning names the reset seeds among them that a demonstration was
chosen or verified on, and the report lists them, ``reused_demonstration_seeds``: its
cost on those is not one on new resets; ``--reset-seed`` scores the same controls on
others). ``--mesh`` transfers to your own object, a mesh file, instead of a catalogue
object (the runner's jobs carry it as a spec with the file's hash, so its cache stays
apart from any other file's). ``--candidates K`` executes SST's K
spread-apart candidates too (``SSTPolicy.propose``). ``--adapt N`` then adapts to the
object (``sst_torch.adaptation.adapt``: N trials on it, SST's choice and then UCB, the
cost model refitted after each, or with ``--adapt-hyperparameters keep`` conditioned on
them) and executes the trial the refitted model scores best as "SST adapted"
(``--adapt-baselines``: the trials after SST's choice start with the baselines'
controls); ``--adapted-out`` saves the collection's executions and the trials, with
the refitted cost model and the shape space beside them, as a collection that this
script and ``adapt_catalogue.py`` read (``--dataset``): a transfer to the next object
then starts from what was learnt on this one. ``--policy-out`` saves the policy
as one file (``SSTPolicy.load``), ``--png`` a strip of rendered frames of the first
execution.

    python scripts/collect.py --task pour --output runs/pour_data.pt
    python scripts/transfer.py --task pour --dataset runs/pour_data.pt --object cup_tulip \\
        --json runs/transfer_tulip.json --policy-out runs/sst_pour.pt --png runs/tulip.png
    python scripts/transfer.py --task pour --dataset runs/pour_data.pt --mesh my_cup.stl --mesh-scale 0.001
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from _cli import (
    check_at_least,
    check_choices,
    check_output_paths,
    check_reset_seeds,
    collection_cache_dir,
    collection_files,
    load_dataset,
    parse_dataclass_args,
    provenance,
    task_env_id,
)
from _strip import render_strip

from envs.errors import EnvError
from sst_torch.acquisition import read_task
from sst_torch.atomic import atomic_json_dump
from sst_torch.errors import InputDataError


@dataclass
class Args:
    dataset: str | None = None
    """A dataset saved by scripts/collect.py --output (its cost model beside it)."""
    shape_space: str | None = None
    """The shape space its latents live in; default: the one collect.py saved beside the dataset
    (give the file here if the collection ran with --shape-space)."""
    object: str | None = None
    """The catalogue object to transfer to (a policy object of the dataset is allowed, and marked)."""
    mesh: str | None = None
    """Or your own object: an OBJ, STL or PLY file, in the frame of the env's objects (a cup: base
    centred on the origin, opening up +z; a spatula: see sst/Scoop-v1); named by the file's stem, or --mesh-name."""
    mesh_name: str | None = None
    """--mesh's object name (default: the file's stem); not a catalogue object's or a policy object's of --dataset."""
    mesh_scale: float | None = None
    """--mesh's factor to metres (0.001 for a file in millimetres; default 1, a file in metres)."""
    task: str = "pour"
    """The skill the dataset was collected on: "pour" or "scoop"."""
    executions: int = 5
    """Executions of the chosen control, on reset seeds --reset-seed (default --seed), --reset-seed + 1, ..."""
    partial: bool = False
    """Encode a depth-camera view of the object (the env's partial cloud) instead of its volume sample."""
    kappa: float = 0.25
    """SST's risk weight: the control minimises mu + kappa * sigma (0.25 as in the paper)."""
    samples: int = 4096
    """Random controls SST scores."""
    refine_steps: int = 0
    """Adam steps refining SST's best samples (0: the paper's uniform samples)."""
    candidates: int = 0
    """Also execute SST's K spread-apart low-cost candidates (SSTPolicy.propose: distinct modes, e.g. a
    left and a right pour, for a planner to choose among); 0: only SST's choice."""
    adapt: int = 0
    """Then adapt to the object: this many trials on it, the first SST's choice and the others by UCB
    (sst_torch.adaptation.adapt), the cost model refitted on the collection and the trials after each (or
    conditioned on them: --adapt-hyperparameters keep);
    the trial the refitted model scores best is executed as "SST adapted" (0: the paper's one-shot transfer)."""
    adapt_beta: float | None = None
    """The adaptation's UCB beta (default: the collection's)."""
    adapt_target: float | None = None
    """Stop adapting after a trial whose cost is at most this (default: run every trial)."""
    adapt_proposals: str = "ucb"
    """How the trials after the first are chosen: "ucb", or "random" (uniform in the object's box: the ablation)."""
    adapt_recommend: str = "model"
    """Which trial is executed as "SST adapted": "model" (the one the refitted model scores best) or "observed"
    (the one with the lowest simulated cost)."""
    adapt_hyperparameters: str = "refit"
    """What each of the adaptation's rounds does to the cost model: "refit" (fit its hyperparameters again on the
    collection and the trials) or "keep" (keep the collection's and condition on the trials: no fit)."""
    adapt_baselines: bool = False
    """Try the baselines' controls (WARP's warped demonstrations, R's) right after SST's choice, then UCB: the
    trials also start where the demonstrations point (counted in --adapt)."""
    adapted_out: str | None = None
    """Save the adapted collection here (the dataset's executions and the trials, the refitted cost model and the
    shape space beside it, as collect.py --output saves them), once every execution has run: a --dataset for the
    next transfer. Its runner cache defaults to <stem>_cache; pass --cache-dir to reuse this run's simulations."""
    seed: int = 0
    """Seed of SST's samples, of the cloud's reset, of the first execution's reset (unless --reset-seed), of R's
    picks of one demonstration per policy object and of the adaptation's trials."""
    reset_seed: int | None = None
    """The first execution's reset seed (default --seed): the same controls scored on other resets, e.g. past
    those the object's demonstrations were chosen on."""
    json: str | None = None
    """Also write the report here."""
    policy_out: str | None = None
    """Save the SST policy here, as one file (shape space, the collection's cost model, the object's control box;
    the adapted one: --adapted-out's collection, transferred from)."""
    png: str | None = None
    """Write a strip of rendered frames of the first execution here."""
    frames: int = 6
    """Frames in the --png strip."""
    cache_dir: str | None = None
    """The runner's cache; default: the collection's (<dataset stem>_cache)."""
    workers: int | None = None
    """Simulation processes (default: one per core, at most one per execution)."""
    no_progress: bool = False
    """Hide the progress bar."""


def parse_args(argv: list[str] | None = None) -> Args:
    """The arguments, checked before the dataset is read."""
    args = parse_dataclass_args(Args, __doc__, argv)
    if not args.dataset:
        raise SystemExit("--dataset is required (see --help).")
    if bool(args.object) == bool(args.mesh):
        raise SystemExit("give one of --object (a catalogue object) and --mesh (a mesh file); "
                         f"got --object {args.object!r} and --mesh {args.mesh!r}")
    if args.mesh_scale is not None and not args.mesh:
        raise SystemExit(f"--mesh-scale applies to --mesh only; got --mesh-scale {args.mesh_scale} "
                         f"with --object {args.object}")
    if args.mesh_name is not None and not args.mesh:
        raise SystemExit(f"--mesh-name applies to --mesh only; got --mesh-name {args.mesh_name!r} "
                         f"with --object {args.object}")
    if args.mesh_name is not None and not args.mesh_name.strip():
        raise SystemExit("--mesh-name must not be empty; give a name, or leave it out for the file's stem.")
    if args.mesh_scale is not None and not (math.isfinite(args.mesh_scale) and args.mesh_scale > 0):
        raise SystemExit(f"--mesh-scale must be a positive number (the factor to metres); got {args.mesh_scale}")
    if args.mesh:
        mesh_spec_of(args)  # (the file is there and readable by suffix: checked before the dataset is read)
    check_at_least(args, {"executions": 1, "samples": 1, "refine_steps": 0, "frames": 1, "candidates": 0, "adapt": 0},
                   seed="seed")
    check_reset_seeds(args, "reset_seed", "executions")
    if not args.adapt and (args.adapt_beta is not None or args.adapt_target is not None
                           or args.adapt_proposals != "ucb" or args.adapted_out or args.adapt_baselines
                           or args.adapt_recommend != "model" or args.adapt_hyperparameters != "refit"):
        raise SystemExit("--adapt-beta, --adapt-target, --adapt-proposals, --adapt-recommend, "
                         "--adapt-hyperparameters, --adapt-baselines and --adapted-out apply with --adapt N "
                         f"(N >= 1 trials); got --adapt {args.adapt}")
    from sst_torch.adaptation import HYPERPARAMETERS, PROPOSALS, RECOMMENDATIONS

    check_choices(args, {"adapt_proposals": PROPOSALS, "adapt_recommend": RECOMMENDATIONS,
                         "adapt_hyperparameters": HYPERPARAMETERS})
    if args.adapt_beta is not None and not (math.isfinite(args.adapt_beta) and args.adapt_beta >= 0):
        raise SystemExit(f"--adapt-beta must be a finite number >= 0 (UCB's beta; 2 by default); got {args.adapt_beta}")
    if args.adapt_target is not None and not math.isfinite(args.adapt_target):
        raise SystemExit(f"--adapt-target must be a finite cost; got {args.adapt_target}")
    if args.candidates > args.samples:
        raise SystemExit(f"--candidates {args.candidates} exceeds --samples {args.samples}: "
                         "they are chosen among the samples")
    if not (math.isfinite(args.kappa) and args.kappa >= 0):
        raise SystemExit(f"--kappa must be a finite number >= 0 (0.25 in the paper); got {args.kappa}")
    check_output_paths(files={"json": args.json, "policy-out": args.policy_out, "png": args.png,
                              "adapted-out": args.adapted_out}, folders={"cache-dir": args.cache_dir})
    if args.adapted_out:
        check_adapted_out(args)
    return args


def check_adapted_out(args: Args) -> None:
    """Exit if a file --adapted-out writes is one the run reads (the collection is never
    overwritten) or one another flag writes."""
    reads = {p.resolve(): f"the {what} of --dataset {args.dataset}"
             for what, p in collection_files(args.dataset, args.shape_space).items()}
    reads |= {Path(v).resolve(): f"--{flag}'s file" for flag, v in
              (("json", args.json), ("policy-out", args.policy_out), ("png", args.png)) if v}
    for what, path in collection_files(args.adapted_out).items():
        if path.resolve() in reads:
            raise SystemExit(f"--adapted-out {args.adapted_out} would write its {what} to {path}, which is "
                             f"{reads[path.resolve()]}; give another path.")


def save_adapted(path: str, adaptation, space) -> dict[str, str]:
    """Write the adapted collection at ``path`` in collect.py's layout: an old dataset there
    goes first and the new one comes last, so that a run stopped midway leaves no dataset
    beside another one's model; returns its files."""
    files = collection_files(path)
    files["dataset"].unlink(missing_ok=True)
    space.save(files["shape space"])
    adaptation.model.save(files["cost model"])
    adaptation.data.save(files["dataset"])
    return {what: str(p) for what, p in files.items()}


def load_collection(path: str, env_id: str, shape_space: str | None = None):
    """The dataset at ``path``, and the shape space and the cost model saved beside it (a
    model fitted on fewer rows than the dataset holds, as after an interruption, is fitted
    again on all of them)."""
    from sst_torch.cost_model import CostModel
    from sst_torch.shape_space import ShapeSpace

    data = load_dataset(path, "dataset", env_id=env_id)
    if len(data) == 0:
        raise SystemExit(f"--dataset {path} holds no executions; run scripts/collect.py into it first.")
    recorded = data.config.get("collection", {}).get("env_id")
    if recorded is None:
        raise SystemExit(f"--dataset {path} does not record its env; give a dataset saved by scripts/collect.py.")
    files = collection_files(path, shape_space)
    shape_path, model_path = files["shape space"], files["cost model"]
    for what, p in (("shape space", shape_path), ("cost model", model_path)):
        if not p.is_file():
            raise SystemExit(
                f"--dataset {path}: its {what} {p} is missing; collect.py saves both beside the dataset "
                "(--output; the shape space only without --shape-space, whose file --shape-space names here)."
            )
    try:
        space = ShapeSpace.load(shape_path)
        model = CostModel.load(model_path)
    except (OSError, InputDataError) as exc:
        raise SystemExit(f"--dataset {path}: {exc}") from None
    if data.theta.shape[1] != space.training_latents.shape[1]:
        raise SystemExit(
            f"--dataset {path} holds {data.theta.shape[1]}-d latents, but the shape space {shape_path} has "
            f"{space.training_latents.shape[1]} components: they were not saved together."
        )
    if model.all_count > len(data):
        raise SystemExit(f"--dataset {path} holds {len(data)} executions but its cost model {model_path} was fitted "
                         f"on {model.all_count}: they were not saved together.")
    if model.all_count < len(data):
        model.fit(data.theta, data.psi, data.model_cost)
    return data, space, model


def _mesh_error(exc: Exception) -> SystemExit:
    """A mesh's error for the command line: the library's ``scale=`` is ``--mesh-scale``."""
    return SystemExit(f"--mesh: {str(exc).replace('scale=', '--mesh-scale ')}")


def taken_names(data) -> set[str]:
    """The names a user mesh may not take: the catalogue's (cups and spatulas, retired ones
    too) and the collection's policy objects. An adapted collection's trials on a mesh of
    the same name are the mesh's own (read back with --dataset), so they do not count."""
    from envs.objects import CUPS, RETIRED_SPATULAS, SPATULAS

    return {*CUPS, *SPATULAS, *RETIRED_SPATULAS, *data.policy_objects}


def mesh_spec_of(args: Args) -> dict:
    """The spec of the --mesh file (``envs.objects.mesh_spec``), or an exit naming the flag."""
    from envs.errors import MeshError
    from envs.objects import mesh_spec

    try:
        return mesh_spec(args.mesh, scale=1.0 if args.mesh_scale is None else args.mesh_scale, name=args.mesh_name)
    except MeshError as exc:
        raise _mesh_error(exc) from None


def reused_demonstration_seeds(task: str, name: str, seeds: list[int]) -> tuple[dict[str, list[int]], int]:
    """``({"demonstration j": reset seeds}, first new seed)``: those of ``seeds`` on which
    the catalogue object's stored demonstration j was chosen or verified
    (``envs.demos.search_seeds``; pouring: 0 and 1, scooping: 0-9, 1000-1019 and more),
    where there are any, and the first seed past every such one."""
    from envs.demos import load_demos, search_seeds

    found, past = {}, 0
    for j, record in enumerate(load_demos(task).get(name, [])):
        searched = search_seeds(task, record)
        past = max(past, max(searched, default=-1) + 1)
        if overlap := sorted(set(seeds) & searched):
            found[f"demonstration {j}"] = overlap
    return found, past


def object_to_transfer(args: Args) -> tuple[str, dict, str]:
    """The object's name, the env kwargs that hold it (none for a catalogue object; for
    --mesh its spec, JSON values that the runner's jobs carry) and what to tell the user
    when its control box leaves the cost model's."""
    if not args.mesh:
        return args.object, {}, f"--object {args.object}'s control box"
    from envs.errors import MeshError
    from envs.objects import load_mesh_spec

    spec = mesh_spec_of(args)
    try:
        mesh = load_mesh_spec(spec).mesh  # (checked, and decomposed into the cache, before the env reads it)
    except MeshError as exc:
        raise _mesh_error(exc) from None
    return spec["name"], {"objects": [spec]}, (
        f"--mesh {args.mesh} ({float(mesh.extents.max()):.3f} m across with --mesh-scale {spec['scale']:g}): "
        "its control box")


def baseline_controls(data, space, env_id: str, theta: torch.Tensor, cloud: torch.Tensor, bounds: torch.Tensor, *,
                      partial: bool, seed: int, catalogue=None):
    """The baselines' controls for the object, each clipped into its box, as in the protocol.

    - WARP: each demonstration of the shape space's canonical object warped onto
      ``cloud``. The canonical object is known where the shape space is the one
      collect.py fitted on the catalogue (its canonical cloud is the catalogue cloud at
      its index, read as collect.py read it, with the collection's seed); otherwise (a
      --shape-space fitted elsewhere) there is no WARP, nor where the canonical object
      has no demonstration.
    - R: a GP regression from the policy objects' latents (the dataset's; not an
      adapted collection's other objects, whose rows are trials) to one demonstration
      each (of those the collection recorded, picked with ``seed``), at the
      object's latent ``theta`` (the partial cloud's, with --partial).

    ``catalogue`` is that catalogue read, where the caller has it; else it is read here.
    A control that is not finite is left out.

    Returns:
        ``(canonical name or None, {"WARP j" or "R": control}, notes, fitted)``: the
        notes say why a baseline, or one of its controls, is missing, and which controls
        were clipped into the box; ``fitted`` what R was fitted on.
    """
    from sst_torch.policies.regress import RegressPolicy, pick_demonstrations
    from sst_torch.policies.warp import WarpPolicy

    if catalogue is None:
        catalogue = read_task(env_id, seed=collection_seed(data))
    raw, notes, fitted = {}, [], {}
    index = space.canonical_index
    name = catalogue.catalogue[index] if 0 <= index < len(catalogue.catalogue) else None
    canonical = space.canonical
    if name is None or not torch.equal(catalogue.clouds[name].to(canonical.dtype), canonical):
        name = None
        notes.append("WARP: the shape space's canonical cloud is not a catalogue cloud "
                     "(a --shape-space fitted elsewhere)")
    elif len(catalogue.demonstrations[name]) == 0:
        notes.append(f"WARP: the canonical object {name} has no demonstration")
    else:
        warp = WarpPolicy(shape_space=space, demonstrations=catalogue.demonstrations[name])
        warped = warp.candidates(cloud, partial=partial)
        raw |= {f"WARP {j}": control for j, control in enumerate(warped)}
    # R: the demonstrations the collection recorded (a dataset saved before they were
    # recorded: the catalogue's), one picked per policy object
    recorded = data.config.get("inputs", {}).get("demonstrations")
    demos_of = ({o: torch.tensor(d, dtype=torch.float64).reshape(-1, 6) for o, d in recorded.items()}
                if recorded is not None else catalogue.demonstrations)
    objects = data.policy_objects  # (an adapted collection's trials on other objects are no demonstrations)
    policy = [o for o in objects if len(demos_of.get(o, ())) > 0]
    if len(policy) < len(objects):
        notes.append(f"R: {[o for o in objects if o not in policy]} have no demonstration; "
                     + ("fitted without them" if policy else "no R"))
    if policy:
        rows = [data.objects.index(o) for o in policy]  # (an object's latent is the same on each of its rows)
        demos = pick_demonstrations([demos_of[o] for o in policy], seed=seed)
        raw["R"] = RegressPolicy(shape_space=space, theta=data.theta[rows], psi=demos).act_latent(theta)
        fitted["R"] = {"objects": policy, "demonstrations": demos.tolist(), "seed": seed}
    controls = {}
    for method, control in raw.items():
        if not torch.isfinite(control).all():
            notes.append(f"{method}: a non-finite control {control.tolist()}; not executed")
            continue
        inside = torch.minimum(torch.maximum(control, bounds[0]), bounds[1])
        if not torch.equal(inside, control):
            notes.append(f"{method}: clipped into the object's control box")
        controls[method] = inside
    return name, controls, notes, fitted


def adaptation_config(args: Args, data):
    """The adaptation's settings: ``--adapt`` trials, the collection's UCB settings (its
    beta unless ``--adapt-beta``), ``--adapt-target``, ``--adapt-proposals``,
    ``--adapt-recommend``, ``--adapt-hyperparameters`` and ``--seed``."""
    from dataclasses import fields, replace

    from sst_torch.acquisition import AcquisitionConfig
    from sst_torch.adaptation import AdaptationConfig

    recorded = data.config.get("collection", {}).get("acquisition", {})
    acquisition = AcquisitionConfig(**{f.name: recorded[f.name] for f in fields(AcquisitionConfig)
                                       if f.name in recorded})
    if args.adapt_beta is not None:
        acquisition = replace(acquisition, beta=args.adapt_beta)
    return AdaptationConfig(trials=args.adapt, acquisition=acquisition, target=args.adapt_target, seed=args.seed,
                            proposals=args.adapt_proposals, recommend=args.adapt_recommend,
                            hyperparameters=args.adapt_hyperparameters)


def model_record(model) -> dict:
    """How a cost model was made, for the report: whether its GP was conditioned on data
    other than its hyperparameters' (``CostModel.condition``), and on how many points each."""
    return {"conditioned": model.conditioned, "fitted_count": model.fitted_count, "num_data": model.num_data}


def collection_seed(data) -> int:
    """The seed collect.py read the catalogue's clouds with (its --seed)."""
    return int(data.config["collection"].get("seed", 0))


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    started = provenance()  # (the code and machine this run starts on)
    env_id = task_env_id(args.task)
    data, space, model = load_collection(args.dataset, env_id, args.shape_space)
    if args.mesh and (mesh_name := mesh_spec_of(args)["name"]) in taken_names(data):
        # (its trials would mix with that object's rows under one name)
        raise SystemExit(
            f"--mesh {args.mesh} is named {mesh_name!r}, as a catalogue object or a policy object of --dataset "
            f"{args.dataset}; give it another name with --mesh-name."
        )

    from sst_torch.policies import SSTPolicy, SSTPolicyConfig
    from sst_torch.runner import Job, Runner, RunnerConfig

    # seeding: every random choice below derives from args.seed
    torch.manual_seed(args.seed)
    observation = {"observation_mode": "partial"} if args.partial else {}
    name, env_kwargs, which = object_to_transfer(args)
    # the whole catalogue, as collect.py reads it (or the mesh alone)
    try:
        task = read_task(env_id, env_kwargs=observation | env_kwargs, seed=args.seed)
    except EnvError as exc:  # (a mesh the env refuses: no cavity where a cup's is, a spatula inside the table, ...)
        if not args.mesh:
            raise
        raise SystemExit(f"--mesh {args.mesh}: {env_id} refuses it: {exc}") from None
    if name not in task.catalogue:
        raise SystemExit(f"--object {name!r} is not in the catalogue of {env_id}: {list(task.catalogue)}")
    bounds = task.object_psi_bounds[name]
    if not (torch.all(bounds[0] >= model.psi_bounds[0]) and torch.all(bounds[1] <= model.psi_bounds[1])):
        raise SystemExit(
            f"{which} {bounds.tolist()} leaves the cost model's {model.psi_bounds.tolist()}: the model never saw "
            "such controls. "
            + ("Is --mesh-scale right, and is the mesh in the frame of the env's objects?" if args.mesh else
               "Collect with the object's catalogue (scripts/collect.py).")
        )
    config = SSTPolicyConfig(kappa=args.kappa, n_samples=args.samples, refine_steps=args.refine_steps, seed=args.seed)
    policy = SSTPolicy(shape_space=space, cost_model=model, psi_bounds=bounds, config=config)
    cloud = task.clouds[name]
    theta = policy.latent(cloud, partial=args.partial)
    psi = policy.act_latent(theta)
    if args.policy_out:
        policy.save(args.policy_out)

    first = args.seed if args.reset_seed is None else args.reset_seed
    seeds = [first + i for i in range(args.executions)]
    same_read = not args.mesh and not args.partial and args.seed == collection_seed(data)  # (the catalogue, as read)
    canonical, baselines, notes, fitted = baseline_controls(
        data, space, env_id, theta, cloud, bounds, partial=args.partial, seed=args.seed,
        catalogue=task if same_read else None)
    demos = task.demonstrations[name]  # (none for a mesh)
    reused, new_seed = ({}, 0) if args.mesh else reused_demonstration_seeds(args.task, name, seeds)
    proposed = policy.propose_latent(theta, args.candidates) if args.candidates else []
    controls = ({"SST": psi} | {f"SST candidate {j}": c for j, c in enumerate(proposed)} | baselines
                | {f"demonstration {j}": d for j, d in enumerate(demos)})
    cache = args.cache_dir or str(collection_cache_dir(args.dataset))
    with Runner(RunnerConfig(cache_dir=cache, n_workers=args.workers, progress=not args.no_progress)) as runner:
        adaptation = None
        if args.adapt:
            from sst_torch.adaptation import adapt
            from sst_torch.errors import ConfigError

            initial = list(baselines) if args.adapt_baselines else []  # (the methods whose controls start the trials)
            if args.adapt_baselines and not initial:
                notes.append("--adapt-baselines: no baseline control for this object; the trials are SST's and UCB's")
            try:
                adaptation = adapt(policy, theta, data=data, runner=runner, env_id=env_id, object=name,
                                   env_kwargs=env_kwargs, config=adaptation_config(args, data),
                                   initial=torch.stack([baselines[m] for m in initial]) if initial else None)
            except ConfigError as exc:  # (more baseline controls than trials after SST's choice)
                raise SystemExit(f"--adapt {args.adapt} --adapt-baselines: {exc}") from None
            except InputDataError as exc:  # (every trial failed in the env)
                raise SystemExit(f"--adapt {args.adapt}: {exc}") from None
            controls["SST adapted"] = adaptation.best_psi
        jobs = [Job(env_id, name, tuple(float(v) for v in c.tolist()), seed=s, env_kwargs=env_kwargs)
                for c in controls.values() for s in seeds]
        results = runner.run(jobs)
    # (saved once every execution has run, so that a run stopped before leaves an old collection there as it was)
    adapted_files = None
    if adaptation is not None and args.adapted_out:
        adapted_files = save_adapted(args.adapted_out, adaptation, space)
    report = {
        "task": args.task, "env_id": env_id, "object": name, "dataset": args.dataset,
        "mesh": env_kwargs["objects"][0] if args.mesh else None,
        "policy_object": not args.mesh and name in data.policy_objects,
        "adapted_object": name in data.adapted_objects,  # (an adapted collection holds trials on it)
        "partial": args.partial,
        "theta": theta.tolist(), "seeds": seeds, "methods": {},
        "policy": asdict(config), "policy_out": args.policy_out,
        "baselines": {"canonical": canonical, "notes": notes} | fitted,
        # the reset seeds of these executions that the object's demonstrations were chosen or verified on
        "reused_demonstration_seeds": reused,
        "cost_model": model_record(model),  # (the collection's, as loaded)
        "provenance": started,
    }
    with torch.no_grad():  # the cost model's prediction at every executed control, of every method
        means, stds = model.predict(theta, torch.stack(list(controls.values())))
    for i, (method, control) in enumerate(controls.items()):
        rows = results[i * len(seeds) : (i + 1) * len(seeds)]
        costs = [r.cost if r.ok and not r.anomaly else None for r in rows]
        valid = [c for c in costs if c is not None]
        report["methods"][method] = {
            "psi": control.tolist(), "costs": costs,
            "mean_cost": sum(valid) / len(valid) if valid else None,
            "left_out": len(costs) - len(valid),  # (failed or flagged anomalous by the env)
            "predicted": {"mean": float(means[i]), "std": float(stds[i])},
        }
    report["predicted"] = report["methods"]["SST"]["predicted"]  # (SST's, as before every method had one)
    if adaptation is not None:
        with torch.no_grad():  # what the adapted model predicts at its recommendation
            mean, std = adaptation.model.predict(theta, adaptation.best_psi)
        report["adaptation"] = adaptation.summary() | {
            "config": adaptation.trials.config["adaptation"],
            "predicted_best": {"mean": float(mean), "std": float(std)},
            "cost_model": model_record(adaptation.model),
            "adapted_out": adapted_files,
            "initial_methods": initial,  # (whose controls the "initial" trials are)
        }
    if args.png:
        report["png"] = {"path": args.png, "cost": render_strip(env_id, name, psi, seed=seeds[0], frames=args.frames,
                                                               path=Path(args.png), env_kwargs=env_kwargs)}
    for method, r in report["methods"].items():
        mean_cost = "-" if r["mean_cost"] is None else f"{r['mean_cost']:.3f}"
        print(f"{method:>16}: psi {[round(v, 3) for v in r['psi']]}  mean cost {mean_cost} "
              f"(predicted {r['predicted']['mean']:.3f} ± {r['predicted']['std']:.3f}): "
              f"{', '.join('-' if c is None else f'{c:.3f}' for c in r['costs'])}")
    for note in notes:
        print(f"{'':>16}  {note}")
    for method, reused_seeds in reused.items():
        print(f"warning: {method} was chosen or verified on reset seeds {reused_seeds} executed here, so its cost "
              f"on them is not one on new resets; --reset-seed {new_seed} or more gives new ones", file=sys.stderr)
    if adaptation is not None:
        a = report["adaptation"]
        print(f"{'adaptation':>16}: trial costs {', '.join('-' if c is None else f'{c:.3f}' for c in a['cost'])}; "
              f"SST adapted = trial {a['best_index']}" + (" (stopped at --adapt-target)" if a["stopped_early"] else ""))
    if args.json:
        atomic_json_dump(report, args.json)
    else:
        print(json.dumps({k: v for k, v in report.items() if k != "provenance"}, indent=1))
    return report


if __name__ == "__main__":
    main()
