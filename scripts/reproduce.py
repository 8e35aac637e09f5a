"""Reproduce the paper's results table (section V) for one task.

Runs the protocol of :mod:`sst_torch.experiment` (5 repetitions; 7 shape objects, 4 of
them policy objects with 50 GP-UCB executions each; 20 executions of WARP, SST, FSST,
R and SST-on-partial-clouds on each of the 5 test objects) and writes, under --out:

- ``table.md``: the table in the paper's layout (each method's cost minus WARP's);
- ``results.json`` (and --json PATH): {"SST-W": [mean, ci], ..., "n": ...};
- ``bars.png``: the differences with their 95 % confidence intervals;
- ``executions.csv``: every execution (repetition, object, method, seed, cost, anomaly,
  and the SST cost model's prediction at its control), written first, with the settings
  that made them (``settings.json``); the other outputs listed here that an earlier run
  in --out wrote are removed then, so that a run stopped later leaves none beside
  executions they were not made from (``--from-csv`` prints the table of the new ones),
  and the same command resumes it;
- ``warp_grid.json`` / ``warp_grid.png``: Fig. 3, the first demonstration of the first
  object with one, warped onto every object.

Every simulation goes through the runner's cache under --out, so an interrupted run
resumes where it stopped (run the same command again), and --backend ray sends the
simulations to a Ray cluster.

    python scripts/reproduce.py --task pour --json results/pour.json
    python scripts/reproduce.py --task scoop --quick
"""

from __future__ import annotations

import csv
import io
import json
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch
from _cli import (
    AcquisitionArgs,
    CostModelArgs,
    check_at_least,
    check_output_paths,
    parse_dataclass_args,
    parse_numbers,
    provenance,
    task_env_id,
)

from sst_torch.atomic import atomic_json_dump, atomic_write_bytes
from sst_torch.evaluation import Execution, format_mean_ci
from sst_torch.experiment import (
    ProtocolConfig,
    ProtocolResult,
    read_task_data,
    run_protocol,
    warp_grid,
    warp_grid_source,
)
from sst_torch.policies.sst import SSTPolicyConfig
from sst_torch.runner import Runner, RunnerConfig
from sst_torch.shape_space import LatentFitConfig
from sst_torch.trust_region import TrustRegionConfig


@dataclass
class Args(AcquisitionArgs, CostModelArgs):
    task: str = "pour"
    """The skill: "pour" or "scoop"."""
    out: str | None = None
    """Output folder (default runs/reproduce_<task>, or runs/reproduce_<task>_quick)."""
    json: str | None = None
    """Also write the summary JSON here."""
    from_csv: str | None = None
    """Re-summarise the executions.csv of a finished run instead of running: print the table and write --json."""
    repetitions: int = 5
    """Repetitions of the protocol."""
    iterations: int = 50
    """GP-UCB executions per policy object."""
    cross_demonstrations: bool = False
    """Spend some of each policy object's executions on the other policy objects' demonstrations first (off, as in the paper)."""
    trust_region: bool = False
    """The collection's UCB searches a TuRBO-style box around each policy object's best control so far (off: the whole box, as in the paper)."""
    executions: int = 20
    """Executions of each method on each test object."""
    n_components: int = 5
    """Latent dimension of the shape space."""
    batch: int = 1
    """q: UCB proposals per object and round (qUCB when > 1)."""
    seed: int = 0
    """Seed of every random choice."""
    backend: str = "local"
    """Runner backend: "local" or "ray"."""
    ray_address: str | None = None
    """Address for ray.init (default: a local instance)."""
    workers: int | None = None
    """Local worker processes (default: the CPU count)."""
    kappa: float = 0.25
    """SST/FSST's weight of the posterior std in mu + kappa * sigma (0.25 as in the paper)."""
    data_candidates: int = 0
    """SST/FSST also score the controls in the cost model's data and this many perturbations of the best (SSTPolicyConfig.data_candidates; 0: uniform samples only, as in the paper)."""
    refine_steps: int = 0
    """SST/FSST refine their best uniform samples by this many Adam steps on mu + kappa * sigma (SSTPolicyConfig.refine_steps; 0: off, as in the paper's default)."""
    select_data_candidates: str = ""
    """Choose --data-candidates per repetition among these comma-separated values (e.g. 0,1024) on its policy objects
    alone, leaving each out in turn (select_sst.py's procedure), before any test object is seen; the choice goes into
    results.json's "selection" (empty: --data-candidates as given, as in the paper)."""
    select_executions: int = 10
    """With --select-data-candidates: executions per value and left-out policy object."""
    quick: bool = False
    """A small run for smoke tests: 1 repetition, 3 iterations, 2 executions."""
    overwrite: bool = False
    """Rerun into an --out that holds a run with other test-phase settings (--kappa, --data-candidates, --refine-steps,
    --select-data-candidates, --select-executions, --executions, --repetitions), replacing its table and reusing its collections (without it that is refused; the same settings
    resume, and a setting that changes the collections is refused even with it: choose another --out)."""
    no_progress: bool = False
    """Hide the progress bars."""


def write_csv(executions: list[Execution], path: Path) -> None:
    """Every execution, one row each, the floats at full precision (``repr``), so that
    ``--from-csv`` reproduces the run's summary exactly. (Runs before 2026-12-18 kept 6
    significant digits, which could reorder close predictions: their re-summarised
    Spearman figures differ in the fifth decimal.)"""
    buf = io.StringIO()
    writer = csv.writer(buf)
    writer.writerow(["repetition", "object", "method", "seed", "cost", "anomaly", "predicted"])
    for e in executions:
        writer.writerow([e.repetition, e.object, e.method, e.seed, repr(float(e.cost)), int(e.anomaly), repr(float(e.predicted))])
    atomic_write_bytes(buf.getvalue().encode(), path)


#: The columns every ``executions.csv`` has (``anomaly`` and ``predicted`` came later).
_CSV_COLUMNS = ("repetition", "object", "method", "seed", "cost")


def read_csv(path: Path) -> list[Execution]:
    """The executions of a run's ``executions.csv`` (as :func:`write_csv` wrote them; files
    written before a column was added read it as not recorded: no anomaly, NaN prediction).
    A missing file, missing columns, a value that does not parse (named with its line) or
    a file without executions exit with a message."""
    if not path.is_file():
        raise SystemExit(f"--from-csv {path}: no such file; give the executions.csv of a reproduce.py run.")
    executions = []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        missing = [c for c in _CSV_COLUMNS if c not in (reader.fieldnames or ())]
        if missing:
            raise SystemExit(
                f"--from-csv {path}: the columns {missing} are missing (header {reader.fieldnames}); "
                "give the executions.csv of a reproduce.py run."
            )
        for r in reader:
            try:
                executions.append(
                    Execution(int(r["repetition"]), r["object"], r["method"], int(r["seed"]), float(r["cost"]),
                              bool(int(r.get("anomaly") or 0)), float(r.get("predicted") or "nan"))
                )
            except (TypeError, ValueError) as exc:
                raise SystemExit(f"--from-csv {path}, line {reader.line_num}: {exc} (row {dict(r)}).") from None
    if not executions:
        raise SystemExit(f"--from-csv {path} holds no executions.")
    return executions


def markdown_table(task: str, result: ProtocolResult) -> str:
    per_object = result.table_per_object
    lines = [f"| | {task.capitalize()} | per test object |", "|---|---|---|"]
    for method in ("SST", "FSST", "R", "SSTpartial"):
        if method in result.table:
            mean, ci, n = result.table[method]
            pm, pci, pn = per_object[method]
            lines.append(f"| {method}-W | {format_mean_ci(mean, ci)} (n={n}) | {format_mean_ci(pm, pci)} (n={pn}) |")
    lines += [
        "",
        "The paper's interval counts every execution; the last column averages each method's "
        "executions on each (repetition, test object) first, so that executions on one object "
        "do not count as independent samples.",
    ]
    anomalous = result.anomalous_executions
    if anomalous:
        counted = result.table_including_anomalous
        lines += [
            "",
            f"Left out: {sum(anomalous.values())} executions the env flagged anomalous ("
            + ", ".join(f"{m} {k}" for m, k in anomalous.items())
            + "). Counted at their simulated cost: "
            + ", ".join(f"{m}-W {format_mean_ci(*counted[m][:2])}" for m in counted)
            + ".",
        ]
    unpaired = result.unpaired_executions
    if unpaired:
        lines += [
            "",
            f"Unpaired and left out (WARP has no valid execution on their test object): {sum(unpaired.values())} "
            "executions (" + ", ".join(f"{m} {k}" for m, k in unpaired.items()) + ").",
        ]
    chosen = {r.split.repetition: r.selection["chosen"] for r in result.repetitions if r.selection is not None}
    if chosen:
        lines += [
            "",
            "SST's data candidates (SSTPolicyConfig.data_candidates, also FSST's and SST on partial clouds'), chosen "
            "per repetition on its policy objects alone (leave one out; results.json, \"selection\"): "
            + ", ".join(f"repetition {rep}: {n}" for rep, n in chosen.items())
            + ".",
        ]
    failed = {m: k for m, k in result.failed_executions.items() if k}
    if failed:
        lines += [
            "",
            f"Failed and left out (a failed simulation or a non-finite control): {sum(failed.values())} executions ("
            + ", ".join(f"{m} {k}" for m, k in failed.items())
            + "); a method is scored only where it ran.",
        ]
    return "\n".join(lines)


#: Flags that do not change a run's results (where it writes, how it runs), left out of
#: the settings a rerun into the same --out must repeat.
_NOT_SETTINGS = ("out", "json", "from_csv", "backend", "ray_address", "workers", "no_progress", "overwrite")
#: Settings of the test phase only: --overwrite may change them, since the collections
#: (rep*_dataset.pt) are reused as they are. Every other setting changes the collections.
_TEST_PHASE = (
    "kappa", "data_candidates", "refine_steps", "select_data_candidates", "select_executions", "executions", "repetitions"
)


def _settings(args: Args) -> dict[str, object]:
    return {k: v for k, v in asdict(args).items() if k not in _NOT_SETTINGS}


def check_same_settings(args: Args, out: Path) -> None:
    """Refuse to rerun into ``out`` with other settings than the run it holds, recorded
    in ``out/settings.json`` (or, for runs made before that file, in ``results.json``'s
    ``args``).

    The same settings resume, and ``--iterations`` may grow (the collections continue).
    Other test-phase settings (``--kappa``, ``--data-candidates``, ``--refine-steps``, ``--select-data-candidates``,
    ``--select-executions``, ``--executions``, ``--repetitions``) replace the run's table only with ``--overwrite``; the rest
    change the collections, which are resumed from ``out``, so they need another --out.
    """
    old = _recorded_settings(out)
    if old is None:
        return
    new = _settings(args)
    # a flag newer than the recorded run is compared with its default, which that run had
    old = {**_settings(Args()), **old}
    changed = sorted(
        k for k in new  # (every one is in old now)
        if old[k] != new[k] and not (k == "iterations" and isinstance(old[k], int) and new[k] > old[k])
    )
    if not changed:
        return
    diff = ", ".join(f"--{k.replace('_', '-')} {old[k]!r} -> {new[k]!r}" for k in changed)
    collection = [k for k in changed if k not in _TEST_PHASE]
    if collection:
        raise SystemExit(
            f"--out {out} holds a run with other settings ({diff}); "
            f"{', '.join('--' + k.replace('_', '-') for k in collection)} change the collections it would resume, "
            "so rerun with its settings to resume it, or choose another --out."
        )
    if not args.overwrite:
        raise SystemExit(
            f"--out {out} holds a run with other settings ({diff}); rerun with its settings to resume it, "
            "choose another --out, or pass --overwrite to replace its table (its collections are reused)."
        )


def _recorded_settings(out: Path) -> dict[str, object] | None:
    for name, key in (("settings.json", None), ("results.json", "args")):
        path = out / name
        if path.is_file():
            data = json.loads(path.read_text())
            data = data.get(key) if key else data
            if isinstance(data, dict):
                return {k: v for k, v in data.items() if k not in _NOT_SETTINGS}
    return None


def record_settings(args: Args, out: Path) -> None:
    """Record this run's settings in ``out/settings.json`` (once its executions are written)."""
    atomic_json_dump(_settings(args), out / "settings.json")


#: The object family of each task's catalogue (its objects are named ``<family>_...``).
_TASK_FAMILY = {"pour": "cup", "scoop": "spatula"}


def check_csv_task(task: str, executions: list[Execution], path: str) -> None:
    """Exit when --task disagrees with the objects of a --from-csv file: every object
    named after another task's family (``cup_...`` is pouring, ``spatula_...`` scooping)."""
    objects = {e.object for e in executions}
    for other, family in _TASK_FAMILY.items():
        if other != task and all(o.startswith(family + "_") for o in objects):
            raise SystemExit(
                f"--from-csv {path} holds {family} executions (e.g. {sorted(objects)[0]!r}), a {other} run, "
                f"but --task is {task!r}; add --task {other}."
            )


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    return buf.getvalue()


def plot_bars(task: str, result: ProtocolResult, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = list(result.table)
    means = [result.table[m][0] for m in methods]
    cis = [result.table[m][1] for m in methods]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.bar([f"{m}-W" for m in methods], means, yerr=cis, capsize=5, color="#4c72b0")
    ax.axhline(0.0, color="k", lw=0.8)
    ax.set_ylabel("cost minus WARP's (95% CI)")
    ax.set_title(f"{task}: each method against WARP")
    atomic_write_bytes(_png(fig), path)
    plt.close(fig)


def plot_grid(task: str, grid: dict[str, float], path: Path, source: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(grid)
    fig, ax = plt.subplots(figsize=(0.7 * len(names) + 1, 1.8))
    ax.imshow([[grid[n] for n in names]], cmap="viridis_r", vmin=0.0, aspect="auto")
    for i, n in enumerate(names):
        ax.text(i, 0, f"{grid[n]:.2f}", ha="center", va="center", color="w", fontsize=8)
    ax.set_xticks(range(len(names)), [n.split("_", 1)[-1] for n in names], rotation=45, ha="right")
    ax.set_yticks([])
    ax.set_title(f"{task}: cost of warping {source}'s demonstration (Fig. 3)")
    atomic_write_bytes(_png(fig), path)
    plt.close(fig)


def apply_quick(args: Args) -> None:
    """With ``--quick``, cap the counts at 1 repetition, 3 iterations and 2 executions (and
    2 executions per value of ``--select-data-candidates``; a smaller value given with it
    is kept)."""
    if args.quick:
        args.repetitions, args.iterations, args.executions = (
            min(args.repetitions, 1), min(args.iterations, 3), min(args.executions, 2)
        )
        args.select_executions = min(args.select_executions, 2)


def policy_config(args: Args) -> SSTPolicyConfig:
    """SST's settings (also FSST's and SST on partial clouds') from the test-phase flags;
    --quick scores fewer samples and fits partial clouds' latents more briefly."""
    policy = SSTPolicyConfig(kappa=args.kappa, data_candidates=args.data_candidates, refine_steps=args.refine_steps)
    if args.quick:
        policy = replace(policy, n_samples=1024, latent_fit=LatentFitConfig(n_restarts=2, n_steps=60))
    return policy


#: The outputs a run writes after its ``executions.csv``.
DERIVED_OUTPUTS = ("table.md", "results.json", "bars.png", "warp_grid.json", "warp_grid.png")


def record_executions(executions: list[Execution], args: Args, out: Path) -> None:
    """Write this run's ``executions.csv`` into ``out``, record the settings that made
    them (``settings.json``), and remove the outputs an earlier run in ``out`` wrote after
    its executions.

    Were this run stopped later (in the Fig. 3 grid, say), the earlier run's table would
    otherwise sit beside executions it was not made from, and its settings would refuse
    the same command's resume as another run's (``--from-csv out/executions.csv`` prints
    the table of the new executions)."""
    write_csv(executions, out / "executions.csv")
    record_settings(args, out)
    for name in DERIVED_OUTPUTS:
        (out / name).unlink(missing_ok=True)


def main() -> None:
    args = parse_dataclass_args(Args, __doc__)
    env_id = task_env_id(args.task)
    # checked before --quick replaces the counts, so a bad value is named, not hidden
    check_at_least(
        args, {"repetitions": 1, "iterations": 0, "executions": 1, "n_components": 1, "batch": 1, "select_executions": 1,
                "refine_steps": 0},
        seed="seed",
    )
    select = parse_numbers(args.select_data_candidates, "select-data-candidates", int) if args.select_data_candidates else []
    if any(v < 0 for v in select):
        raise SystemExit(f"--select-data-candidates {args.select_data_candidates!r} must hold integers >= 0, e.g. 0,1024.")
    if select and args.data_candidates:
        raise SystemExit(
            f"--data-candidates {args.data_candidates} and --select-data-candidates {args.select_data_candidates!r} "
            "both set SST's data candidates; give one of them (the choice replaces --data-candidates)."
        )
    if args.from_csv:
        check_output_paths(files={"json": args.json})
        executions = read_csv(Path(args.from_csv))
        check_csv_task(args.task, executions, args.from_csv)
        result = ProtocolResult.from_executions(executions)
        print(markdown_table(args.task, result))
        if args.json:
            started = provenance()
            atomic_json_dump({**result.to_json(), "task": args.task, "from_csv": args.from_csv,
                              "commit": started["commit"], "provenance": started}, args.json)
        return
    apply_quick(args)
    out = Path(args.out or f"runs/reproduce_{args.task}{'_quick' if args.quick else ''}")
    check_output_paths(files={"json": args.json}, folders={"out": str(out)})

    # seeding: one block; every random choice below derives from args.seed
    torch.manual_seed(args.seed)

    acquisition = args.acquisition_config(batch=args.batch)
    if args.quick:
        acquisition = args.acquisition_config(batch=args.batch, num_restarts=2, raw_samples=64)
    policy = policy_config(args)
    config = ProtocolConfig(
        env_id=env_id,
        n_repetitions=args.repetitions,
        iterations=args.iterations,
        cross_demonstrations=args.cross_demonstrations,
        trust_region=TrustRegionConfig() if args.trust_region else None,
        executions=args.executions,
        n_components=args.n_components,
        acquisition=acquisition,
        cost_model=args.cost_model_config(),
        policy=policy,
        select_data_candidates=tuple(select),
        select_executions=args.select_executions,
        seed=args.seed,
    )
    runner_config = RunnerConfig(
        backend=args.backend,
        n_workers=args.workers,
        cache_dir=str(out / "cache"),
        progress=not args.no_progress,
        ray_address=args.ray_address,
    )
    check_same_settings(args, out)
    started = provenance()  # the code and machine this run starts on
    start = time.monotonic()
    with Runner(runner_config) as runner:
        data = read_task_data(config)
        result = run_protocol(config, runner=runner, out_dir=out, data=data)
        record_executions(result.executions, args, out)  # (first: the rest can be re-made from them)
        grid = warp_grid(data, config=config, runner=runner)
    wall = time.monotonic() - start

    summary = result.to_json()
    summary["task"] = args.task
    summary["wall_s"] = round(wall, 1)
    summary["commit"] = started["commit"]
    summary["provenance"] = started
    summary["args"] = asdict(args)
    summary["clipped_to_action_box"] = {
        str(r.split.repetition): r.clipped for r in result.repetitions
    }
    # executions the env flagged as anomalous (simulator failures: kept in the CSV, left
    # out of the table, counted in summary["including_anomalous"])
    summary["anomalous_executions"] = result.anomalous_executions
    table = markdown_table(args.task, result)
    atomic_write_bytes((table + "\n").encode(), out / "table.md")
    atomic_json_dump(summary, out / "results.json")
    if args.json:
        atomic_json_dump(summary, args.json)
    plot_bars(args.task, result, out / "bars.png")
    atomic_json_dump(grid, out / "warp_grid.json")
    plot_grid(args.task, grid, out / "warp_grid.png", warp_grid_source(data))
    print(table)
    print(f"wall time {wall:.0f} s; outputs in {out}")


if __name__ == "__main__":
    main()
