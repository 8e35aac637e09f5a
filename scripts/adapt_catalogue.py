"""Transfer, then adapt, to every catalogue object a collection did not train on: a table.

For each object (default: every catalogue object that is not a policy object of the
dataset), runs ``transfer.py --adapt N`` (SST's one-shot choice, the baselines, and
``N`` trials on the object, the first SST's choice and the others by UCB with the cost
model refitted after each) and tabulates each method's mean cost over the
``--executions`` reset seeds, with the successes (a cost at most the task's
demonstration bound: pour 0.1, scoop 0.05) and the trials' costs. Every simulation goes
through the runner and the collection's cache, so a rerun resumes; each object's whole
report is written beside the JSON (``<json stem>/<object>.json``).

``--baselines`` starts each object's trials after SST's choice with the baselines'
controls (``transfer.py --adapt-baselines``); ``--recommend`` and ``--hyperparameters``
pass ``--adapt-recommend`` and ``--adapt-hyperparameters``.

``--sequential`` is continual transfer: each object starts from the collection adapted
on the objects before it, in the order given (``transfer.py --adapted-out``, saved as
``<json stem>/<object>_collection.pt``), so SST's one-shot choice on a later object
uses the trials on the earlier ones too. The runner's cache stays the first
collection's, so the rows of a sequential run repeat an independent one's up to the
first object. The JSON records, for each object, the collection it started from
(``started_from``; None for one adapted in a scratch folder, without ``--json``) and the
objects whose trials that collection held (``adapted_on``).

With ``--json``, a rerun resumes: every finished object is recorded in
``<json stem>/progress.json`` with the settings it ran with and the SHA-256 of the
collection it started from and of its report, and an object whose record matches (its
report, and with ``--sequential`` its adapted collection, as that run left them; a record
made before reports were hashed checks only that the report is there) is not transferred
again;
the JSON lists those under ``resumed``. Any other setting, or another starting
collection, runs the object again (and, with ``--sequential``, the objects after it,
whose starting collection it rewrites); so does, with ``--sequential``, an adapted
collection whose files are not the ones recorded (SHA-256), as after a run with other
settings was interrupted. ``--no-resume`` runs every object again. As with
the runner's cache, a resume assumes the same code: the record keeps the commit each
object ran at, the JSON gives it under ``resumed_commits``, and a resume at another
commit says so.

    python scripts/collect.py --task pour --output runs/pour.pt
    python scripts/adapt_catalogue.py --task pour --dataset runs/pour.pt --json runs/adapt_pour.json
    python scripts/adapt_catalogue.py --task pour --dataset runs/pour.pt --sequential --json runs/adapt_pour_seq.json
"""

from __future__ import annotations

import json
import math
import tempfile
from dataclasses import dataclass
from pathlib import Path

from _cli import (
    check_at_least,
    check_choices,
    check_output_paths,
    check_reset_seeds,
    collection_cache_dir,
    collection_files,
    load_dataset,
    parse_dataclass_args,
    parse_names,
    provenance,
    task_env_id,
)

from sst_torch.atomic import atomic_json_dump

#: The methods of the table, in its order (WARP: pooled over the canonical object's warped demonstrations).
COLUMNS = ("SST", "SST adapted", "WARP", "R", "demonstrations")


@dataclass
class Args:
    dataset: str | None = None
    """A dataset saved by scripts/collect.py --output (its cost model and shape space beside it)."""
    task: str = "pour"
    """The skill the dataset was collected on: "pour" or "scoop"."""
    objects: str | None = None
    """Comma-separated catalogue objects (default: every one that is not a policy object of the dataset)."""
    adapt: int = 10
    """Trials on each object (the first SST's choice)."""
    executions: int = 10
    """Executions of each method's control, on reset seeds --reset-seed (default --seed), --reset-seed + 1, ..."""
    seed: int = 0
    """transfer.py's --seed: SST's samples, the resets, R's picks and the trials' seeds."""
    reset_seed: int | None = None
    """transfer.py's --reset-seed: the first execution's reset seed (default --seed), e.g. past the seeds the
    demonstrations were chosen on (pour 0-1, scoop 0-29 and 1000-1019: --reset-seed 1020)."""
    proposals: str = "ucb"
    """How the trials after the first are chosen: "ucb", or "random" (uniform in the object's box: the ablation)."""
    recommend: str = "model"
    """transfer.py's --adapt-recommend: "model" (the trial the refitted model scores best) or "observed" (the
    lowest simulated cost)."""
    hyperparameters: str = "refit"
    """transfer.py's --adapt-hyperparameters: "refit" (each round fits the cost model's hyperparameters again) or
    "keep" (the collection's, conditioned on the trials)."""
    baselines: bool = False
    """transfer.py's --adapt-baselines: the trials after SST's choice start with the baselines' controls (WARP's
    warped demonstrations, R's), then the proposals."""
    sequential: bool = False
    """Continual transfer: each object starts from the collection adapted on the ones before it (default: each
    starts from --dataset)."""
    json: str | None = None
    """Write the table's JSON here, and each object's report in a folder beside it named after its stem."""
    cache_dir: str | None = None
    """The runner's cache; default: the collection's (<dataset stem>_cache)."""
    workers: int | None = None
    """Simulation processes (default: one per core)."""
    no_progress: bool = False
    """Hide the progress bars."""
    no_resume: bool = False
    """Run every object again, even where <json stem>/progress.json records it as finished with these settings."""
    quick: bool = False
    """Tiny run for the tests: 2 trials and 1 execution, on the first object only unless --objects names them."""


def parse_args(argv: list[str] | None = None) -> Args:
    """The arguments, checked before anything is read or simulated."""
    args = parse_dataclass_args(Args, __doc__, argv)
    if not args.dataset:
        raise SystemExit("--dataset is required (see --help).")
    task_env_id(args.task)
    if args.quick:
        args.adapt, args.executions = 2, 1
    check_at_least(args, {"adapt": 1, "executions": 1}, seed="seed")
    check_reset_seeds(args, "reset_seed", "executions")
    from sst_torch.adaptation import HYPERPARAMETERS, PROPOSALS, RECOMMENDATIONS

    check_choices(args, {"proposals": PROPOSALS, "recommend": RECOMMENDATIONS, "hyperparameters": HYPERPARAMETERS})
    if args.json and Path(args.json).with_suffix("") == Path(args.json):  # (the JSON would be its own folder)
        raise SystemExit(f"--json {args.json} has no suffix, so the folder beside it for each object's report "
                         f"(<json stem>/) would be the same path; give a file name such as {args.json}.json.")
    check_output_paths(files={"json": args.json}, folders={"cache-dir": args.cache_dir})
    return args


def objects_to_adapt(args: Args, env_id: str, policy_objects: list[str]) -> list[str]:
    """``--objects``, or every catalogue object outside the policy set, checked against the catalogue."""
    import gymnasium

    import envs  # noqa: F401  (registers the ids)

    env = gymnasium.make(env_id)
    try:
        catalogue = list(env.unwrapped.objects)
    finally:
        env.close()
    if args.objects is None:
        names = [o for o in catalogue if o not in policy_objects]
        if not names:
            raise SystemExit(f"--dataset {args.dataset} trained on every catalogue object; name some with --objects.")
    else:
        names = parse_names(args.objects, "objects")
        unknown = [o for o in names if o not in catalogue]
        if unknown:
            raise SystemExit(f"--objects {unknown} are not in the catalogue of {env_id}: {catalogue}")
    return names[:1] if args.quick and args.objects is None else names


def row(report: dict, bound: float) -> dict:
    """One object's figures: each method's mean cost and successes (WARP's and the
    demonstrations' pooled over their controls; None where it has none), and the trials."""
    methods = report["methods"]

    def pooled(names: list[str]) -> dict | None:
        costs = [c for m in names for c in methods[m]["costs"]]
        if not costs:
            return None
        valid = [c for c in costs if c is not None]  # (None: failed, or flagged anomalous)
        return {"mean_cost": sum(valid) / len(valid) if valid else None,
                "successes": sum(c <= bound for c in valid), "executions": len(costs)}

    out = {m: pooled([m] if m in methods else []) for m in ("SST", "SST adapted", "R")}
    out["WARP"] = pooled([m for m in methods if m.startswith("WARP ")])
    out["demonstrations"] = pooled([m for m in methods if m.startswith("demonstration ")])
    trials = report["adaptation"]
    good = [not left and c <= bound for c, left in zip(trials["cost"], trials["left_out"])]
    out["trials"] = {"cost": trials["cost"], "left_out": trials["left_out"], "best_index": trials["best_index"],
                     "successes": sum(good), "first_success": good.index(True) if any(good) else None}
    return out


#: The record of the finished objects, in the folder beside ``--json``.
PROGRESS_FILE = "progress.json"


def collection_hashes(dataset: str | Path) -> dict[str, str | None]:
    """The SHA-256 of each file of the collection at ``dataset`` (None for a missing one)."""
    from envs.objects.mesh_import import file_sha256

    return {what: file_sha256(p) if p.is_file() else None for what, p in collection_files(dataset).items()}


def resume_key(argv: list[str], dataset: str) -> dict:
    """What an object's result depends on: transfer.py's arguments that set it (``argv``,
    without those that only change how it runs: --cache-dir, --workers, --no-progress) and
    the SHA-256 of each file of the collection it starts from (None for a missing one,
    which transfer.py names)."""
    return {"argv": list(argv), "inputs": collection_hashes(dataset)}


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    started = provenance()
    env_id = task_env_id(args.task)
    data = load_dataset(args.dataset, "dataset", env_id=env_id)
    names = objects_to_adapt(args, env_id, data.policy_objects)

    import transfer

    from envs.demos import BOUNDS
    from envs.objects.mesh_import import file_sha256

    bound = BOUNDS[args.task]
    folder = Path(args.json).with_suffix("") if args.json else None
    if folder:
        folder.mkdir(parents=True, exist_ok=True)
    # (--sequential without --json: the adapted collections in a folder removed at the end)
    scratch = tempfile.TemporaryDirectory() if args.sequential and not folder else None
    # one cache for every object: with --sequential, the first collection's, not each adapted one's
    cache = args.cache_dir or str(collection_cache_dir(args.dataset))
    rows, dataset, started_from, adapted_on, resumed, resumed_commits = {}, args.dataset, {}, {}, [], {}
    progress_path = folder / PROGRESS_FILE if folder else None
    progress = {}
    if progress_path is not None and progress_path.is_file() and not args.no_resume:
        try:
            progress = json.loads(progress_path.read_text())["objects"]
            if not isinstance(progress, dict):
                raise TypeError(f"'objects' is a {type(progress).__name__}, not a dict")
        except (ValueError, KeyError, TypeError) as exc:
            raise SystemExit(f"{progress_path} is not the record this script writes ({exc!r}); remove it, "
                             "or pass --no-resume to run every object again (it is rewritten).") from None
    try:
        for name in names:
            argv_one = ["--task", args.task, "--dataset", dataset, "--object", name, "--adapt", str(args.adapt),
                        "--executions", str(args.executions), "--seed", str(args.seed),
                        "--adapt-proposals", args.proposals]
            argv_one += ["--adapt-baselines"] if args.baselines else []
            argv_one += ["--reset-seed", str(args.reset_seed)] if args.reset_seed is not None else []
            argv_one += ["--adapt-recommend", args.recommend, "--adapt-hyperparameters", args.hyperparameters]
            report_path = folder / f"{name}.json" if folder else None
            argv_one += ["--json", str(report_path)] if report_path else []
            adapted = Path(folder or scratch.name) / f"{name}_collection.pt" if args.sequential else None
            argv_one += ["--adapted-out", str(adapted)] if adapted else []
            key = resume_key(argv_one, dataset) if folder else None
            # (how it runs, not what it gives: left out of the key)
            argv_one += ["--cache-dir", cache] + (["--workers", str(args.workers)] if args.workers else [])
            argv_one += ["--no-progress"] if args.no_progress else []
            done = progress.get(name)
            # finished with these settings, its report still there as that run wrote it (one
            # that a run with other settings, stopped before it recorded its own, rewrote is
            # that run's; a record made before reports were hashed names no hash), and with
            # --sequential its adapted collection as that run left it (one that a later,
            # interrupted run rewrote is not the one the next object should start from);
            # hashed only when the rest holds
            finished = (done is not None and done["key"] == key and report_path.is_file()
                        and done.get("report") in (None, file_sha256(report_path))
                        and (adapted is None or done.get("adapted") == collection_hashes(adapted)))
            if finished:
                ran_at = done.get("commit")  # (None: recorded before the commit was)
                other = ("" if ran_at == started["commit"] else
                         f" at commit {ran_at}, not this run's {started['commit']}")
                print(f"--- {name}: finished with these settings{other} ({progress_path}); not run again "
                      "(--no-resume runs it again)", flush=True)
                rows[name] = done["row"]
                resumed.append(name)
                resumed_commits[name] = ran_at
            else:
                print(f"--- {name}" + (f" (from {dataset})" if args.sequential else ""), flush=True)
                rows[name] = row(transfer.main(argv_one), bound)
                if progress_path is not None:
                    progress[name] = {"key": key, "row": rows[name], "commit": started["commit"],
                                      "report": file_sha256(report_path)}
                    if adapted:
                        progress[name]["adapted"] = collection_hashes(adapted)
                    atomic_json_dump({"objects": progress}, progress_path)
            # (a collection adapted in the scratch folder is gone after the run: None)
            started_from[name] = dataset if folder or dataset == args.dataset else None
            adapted_on[name] = list(rows)[:-1] if args.sequential else []
            dataset = str(adapted) if adapted else dataset
    finally:
        if scratch is not None:
            scratch.cleanup()

    def cell(r: dict | None) -> str:
        if r is None or r["mean_cost"] is None:
            return "-"
        return f"{r['mean_cost']:.3f} ({r['successes']}/{r['executions']})"

    print(f"\nmean cost (successes / executions; a success costs at most {bound}) of each method:\n")
    print(f"| object | {' | '.join(COLUMNS)} | trials' costs |")
    print("|---" * (len(COLUMNS) + 2) + "|")
    for name, r in rows.items():
        # (a trial that failed or that the env flagged anomalous, left out of the figures: "-")
        trials = ", ".join("-" if left else f"{c:.2f}" for c, left in zip(r["trials"]["cost"], r["trials"]["left_out"]))
        print(f"| `{name}` | {' | '.join(cell(r[c]) for c in COLUMNS)} | {trials} |")
    means = {}
    for c in COLUMNS:
        values = [r[c]["mean_cost"] for r in rows.values() if r[c] is not None and r[c]["mean_cost"] is not None]
        means[c] = sum(values) / len(values) if values else math.nan
    print("| mean over the objects | " + " | ".join(f"{means[c]:.3f}" for c in COLUMNS) + " | |")
    report = {"task": args.task, "env_id": env_id, "dataset": args.dataset, "adapt": args.adapt,
              "proposals": args.proposals, "baselines": args.baselines, "recommend": args.recommend,
              "hyperparameters": args.hyperparameters,
              "sequential": args.sequential,
              "started_from": started_from if args.sequential else None,
              "adapted_on": adapted_on if args.sequential else None, "resumed": resumed,
              "resumed_commits": resumed_commits,
              "executions": args.executions, "seed": args.seed, "reset_seed": args.reset_seed,
              "success_bound": bound, "order": names, "objects": rows,
              "mean_cost": means, "provenance": started}
    if args.json:
        atomic_json_dump(report, args.json)
    return report


if __name__ == "__main__":
    main()
