"""How often each stored demonstration succeeds on reset seeds it was not chosen on.

A demonstration in ``envs/data/<task>_demos.json`` is verified on the reset seeds listed
there (pouring: two; scooping: 20 held-out seeds from 1000). Each reset also draws small perturbations (pouring: the particles' lattice
jitter; scooping: the patty's offset of up to 2 mm and its yaw), so this script
executes every demonstration unchanged on ``--num-seeds`` other seeds (from
``--first-seed``) and reports its mean and worst cost and its success rate (cost within
``--bound``, by default the bound the demonstrations were made to,
``envs.demos.BOUNDS``: pour 0.1, scoop 0.05). An execution the env flags anomalous counts
as a failure, is left out of the mean and worst cost, is counted under ``anomalous`` and
appears as ``null`` among the JSON's ``costs``. It prints a Markdown table and writes JSON with ``--json PATH``.

    python scripts/demo_robustness.py --task scoop --first-seed 2000 --json results/demo_robustness_scoop.json
    python scripts/demo_robustness.py --task pour --num-seeds 10 --json results/demo_robustness_pour.json
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass

import numpy as np
from _cli import check_output_paths, check_reset_seeds, parse_dataclass_args, provenance, task_env_id

import envs.registration  # noqa: F401  (registers the ids)
from envs.demos import BOUNDS, costs_on_seeds, search_seeds, summarise_costs
from sst_torch.atomic import atomic_json_dump


@dataclass
class Args:
    task: str = "scoop"
    """The skill: "pour" or "scoop"."""
    num_seeds: int = 20
    """Reset seeds each demonstration is executed on."""
    first_seed: int | None = None
    """The first of those seeds (default: pour 1000, scoop 2000; pour demonstrations were verified on
    0 and 1, scoop ones chosen on 0-29 and verified on 1000-1019)."""
    bound: float | None = None
    """A run within this cost counts as a success (default: the task's demonstration bound, pour 0.1, scoop 0.05)."""
    json: str = ""
    """Write the JSON here (atomically) as well as printing the table."""
    quick: bool = False
    """Tiny run for the tests: 2 seeds, the first 2 objects with demonstrations."""


def parse_args() -> Args:
    """The arguments, checked before any simulation."""
    args = parse_dataclass_args(Args, __doc__)
    task_env_id(args.task)
    check_output_paths(files={"json": args.json or None})
    if args.num_seeds < 1:
        raise SystemExit(f"--num-seeds must be >= 1; got {args.num_seeds}")
    check_reset_seeds(args, "first_seed", "num_seeds")
    if args.bound is not None and not (math.isfinite(args.bound) and args.bound >= 0):
        raise SystemExit(f"--bound must be a finite cost of at least 0 (a success is a cost at most it); got {args.bound}")
    return args


def main() -> None:
    args = parse_args()
    started = provenance()  # (the code and machine this run starts on)
    env_id = task_env_id(args.task)
    if args.quick:
        args.num_seeds = 2
    if args.bound is None:
        args.bound = BOUNDS[args.task]
    import gymnasium as gym

    env = gym.make(env_id).unwrapped
    if args.first_seed is None:
        args.first_seed = {"pour": 1000, "scoop": 2000}[args.task]
    seeds = [args.first_seed + i for i in range(args.num_seeds)]
    names = [n for n in env.object_names if len(env.demonstration_records(n))]
    if args.quick:
        names = names[:2]
    rows = {}
    for name in names:
        for record in env.demonstration_records(name):
            reused = sorted(set(seeds) & search_seeds(args.task, record))
            if reused:
                print(f"warning: {name}/{record['label']} was chosen or verified on seeds {reused} measured here; "
                      "pick --first-seed outside them to measure it on new resets", file=sys.stderr)
            costs = costs_on_seeds(env, name, record["psi"], seeds)  # (inf: anomalous, a failure)
            rows[f"{name}/{record['label']}"] = {
                "stored_cost": float(record["cost"]),
                **summarise_costs(costs, args.bound),
                "costs": [c if np.isfinite(c) else None for c in costs],
            }
    env.close()

    def cost(value: float | None) -> str:  # (None: every execution was anomalous)
        return "-" if value is None else f"{value:.3f}"

    print(f"| demonstration | stored cost | mean cost | worst cost | success rate ({args.num_seeds} seeds) | anomalous |")
    print("|---|---|---|---|---|---|")
    for key, r in rows.items():
        print(f"| {key} | {r['stored_cost']:.3f} | {cost(r['mean_cost'])} | {cost(r['worst_cost'])} "
              f"| {r['success_rate']:.2f} | {r['anomalous']} |")
    rates = [r["success_rate"] for r in rows.values()]
    print(f"\nmean success rate {np.mean(rates):.2f} over {len(rows)} demonstrations")
    if args.json:
        atomic_json_dump(
            {"task": args.task, "seeds": seeds, "bound": args.bound, "demos": rows,
             "mean_success_rate": float(np.mean(rates)), "provenance": started},
            args.json,
        )


if __name__ == "__main__":
    main()
