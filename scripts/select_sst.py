"""Choose SST's settings on the policy objects only: leave one policy object out.

For each collection of a ``scripts/reproduce.py`` run (its ``rep*_dataset.pt``), or one
``scripts/collect.py`` dataset, each policy object is left out in turn: the cost model
is fitted on the other objects' executions, and SST with each setting (every
combination of ``--data-candidates``, ``--kappa`` and ``--refine-steps``) chooses ``--executions``
controls for the left-out object, which are simulated with fresh reset seeds. No test
object is used, so the choice can be made before the test phase. Prints each setting's
mean cost and its difference from the first setting, paired per fold, and writes them
with every execution as JSON. Simulations are cached (``--cache-dir``), so an
interrupted run resumes. Example::

    python scripts/select_sst.py --run runs/repro10_scoop --success-below 0.05 --json select_scoop.json
"""

from __future__ import annotations

import re
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from _cli import check_at_least, check_output_paths, load_dataset, parse_dataclass_args, parse_numbers, provenance


@dataclass
class Args:
    run: str = ""
    """A reproduce.py --out folder (its rep<i>_dataset.pt collections are used) or one collect.py dataset file."""
    data_candidates: str = "0,1024"
    """Comma-separated SSTPolicyConfig.data_candidates values to compare (0: uniform candidates only, the paper's)."""
    kappa: str = "0.25"
    """Comma-separated SSTPolicyConfig.kappa values to compare (the paper's 0.25)."""
    refine_steps: str = "0"
    """Comma-separated SSTPolicyConfig.refine_steps values to compare (0: no gradient refinement, the default)."""
    executions: int = 10
    """Controls chosen and simulated per setting and left-out object."""
    repetitions: str = ""
    """Comma-separated repetition indices of a reproduce.py folder; empty for all of them."""
    seed: int = 0
    """Seed of the policies' samples and the reset seeds."""
    success_below: float | None = None
    """Also report the share of executions with a cost below this (e.g. 0.05 m for a scoop, 0.1 for a pour)."""
    cache_dir: str = ""
    """The runner's cache (resume); empty for <run>/select_cache (beside a dataset file: <file>_select_cache)."""
    workers: int | None = None
    """Local worker processes (default: the CPU count)."""
    backend: str = "local"
    """"local" or "ray"."""
    ray_address: str | None = None
    """With --backend ray: the cluster's address (default: a local instance)."""
    no_progress: bool = False
    """Hide the progress bars."""
    quick: bool = False
    """Smoke test: the first collection only and at most 2 executions per setting."""
    json: str = ""
    """Where to write the JSON result; empty to only print it."""


def datasets_of(run: str, repetitions: str) -> dict[int, Path]:
    """The collections to use, by repetition index (0 for one dataset file)."""
    path = Path(run)
    if path.is_file():
        if repetitions:
            raise SystemExit("--repetitions selects among a reproduce.py folder's collections; --run is one file.")
        return {0: path}
    if not path.is_dir():
        raise SystemExit(f"--run {run!r} does not exist; give a reproduce.py --out folder or a collect.py dataset.")
    found = {}
    for p in path.iterdir():
        m = re.fullmatch(r"rep(\d+)_dataset\.pt", p.name)
        if m:
            found[int(m.group(1))] = p
    if not found:
        raise SystemExit(f"--run {run} holds no rep<i>_dataset.pt; run scripts/reproduce.py --out {run} first.")
    if repetitions:
        wanted = parse_numbers(repetitions, "repetitions", int)
        missing = [r for r in wanted if r not in found]
        if missing:
            raise SystemExit(f"--repetitions {missing} are not in {run} (it holds {sorted(found)}).")
        found = {r: found[r] for r in wanted}
    return dict(sorted(found.items()))


def settings_of(data_candidates: str, kappa: str, refine_steps: str = "0") -> dict:
    """Every combination of the flags' values, as named :class:`SSTPolicyConfig` (a
    setting with gradient refinement is named with its ``refine_steps``; one without it
    keeps the name it had before the flag, e.g. ``data_candidates=0,kappa=0.25``)."""
    from sst_torch.errors import ConfigError
    from sst_torch.policies.sst import SSTPolicyConfig

    try:
        return {
            f"data_candidates={d},kappa={k!r}" + (f",refine_steps={r}" if r else ""):
                SSTPolicyConfig(data_candidates=d, kappa=k, refine_steps=r)
            for d in parse_numbers(data_candidates, "data-candidates", int)
            for k in parse_numbers(kappa, "kappa", float)
            for r in parse_numbers(refine_steps, "refine-steps", int)
        }
    except ConfigError as exc:
        raise SystemExit(f"a setting is invalid: {exc}") from None


def parse_args(argv: list[str] | None = None) -> Args:
    """The arguments, checked before any fit or simulation."""
    args = parse_dataclass_args(Args, __doc__, argv)
    if not args.run:
        raise SystemExit("--run is required: a reproduce.py --out folder or a collect.py dataset.")
    check_at_least(args, {"executions": 1}, seed="seed")
    settings_of(args.data_candidates, args.kappa, args.refine_steps)  # (each value, and each setting, checked)
    for path in datasets_of(args.run, args.repetitions).values():
        load_dataset(str(path), "run")  # (a saved dataset, of an env that is registered)
    check_output_paths(files={"json": args.json or None}, folders={"cache-dir": args.cache_dir or None})
    return args


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    from sst_torch.acquisition import Dataset, derive_seed
    from sst_torch.atomic import atomic_json_dump
    from sst_torch.runner import Runner, RunnerConfig
    from sst_torch.selection import COLLECTION_SEED_TAG, leave_one_object_out, lowest_mean_cost, summarise_folds

    start, started = time.time(), provenance()  # (the code and machine this run starts on)
    datasets = datasets_of(args.run, args.repetitions)
    if args.quick:
        datasets = dict(list(datasets.items())[:1])
        args.executions = min(args.executions, 2)
    settings = settings_of(args.data_candidates, args.kappa, args.refine_steps)
    run = Path(args.run)
    cache = args.cache_dir or str(run / "select_cache" if run.is_dir() else run.with_name(run.stem + "_select_cache"))
    folds, results = [], []
    with Runner(RunnerConfig(
        backend=args.backend, n_workers=args.workers, cache_dir=cache,
        progress=not args.no_progress, ray_address=args.ray_address,
    )) as runner:
        for rep, path in datasets.items():
            out = leave_one_object_out(
                Dataset.load(path), settings, runner=runner, executions=args.executions,
                seed=derive_seed(args.seed, rep, COLLECTION_SEED_TAG),
            )
            results += out
            folds += [{"repetition": rep, "dataset": str(path), **asdict(r)} for r in out]
            print(f"[rep {rep}] " + ", ".join(f"{r.object} {r.setting}: {_mean(r.valid_costs)}" for r in out), flush=True)
    summary = summarise_folds(results, success_below=args.success_below)
    best = lowest_mean_cost(summary)
    for name, s in summary.items():
        d, ci, n = s["minus_reference"]
        share = f", below {args.success_below:g}: {s['success_share']:.3f}" if args.success_below is not None else ""
        print(f"{name}: mean cost {s['mean_cost']:.3f} (n={s['n']}{share}; left out: {s['anomalous']} anomalous, "
              f"{s['failed']} failed); minus the first {d:+.3f} ± {ci:.3f} over {n} folds")
    print(f"lowest mean cost: {best}")
    result = {
        "run": args.run, "repetitions": list(datasets), "commit": started["commit"], "provenance": started,
        "args": asdict(args),
        "settings": {n: asdict(c) for n, c in settings.items()}, "summary": summary, "best": best,
        "folds": folds, "wall_s": round(time.time() - start, 1),
    }
    if args.json:
        atomic_json_dump(result, args.json, indent=1)
    return result


def _mean(costs: list[float]) -> str:
    return f"{sum(costs) / len(costs):.3f}" if costs else "n/a (no valid execution)"


if __name__ == "__main__":
    main()
