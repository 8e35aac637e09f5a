"""Execute each object's demonstration unchanged on every other object ("shape must matter").

Prints the cost matrix and writes it, with its off-diagonal statistics, as JSON.
Example::

    python scripts/transfer_grid.py --task pour --json transfer_pour.json
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
from _cli import check_at_least, check_output_paths, parse_dataclass_args, parse_names, provenance, task_env_id

from envs.demos import write_json_atomic
from envs.errors import EnvError
from envs.sim.experiments import transfer_grid


@dataclass
class Args:
    task: str = "pour"
    """Which task: "pour" or "scoop"."""
    objects: str = ""
    """Comma-separated object names; empty for the whole catalogue."""
    label: str = "left"
    """Which demonstration of each source object to transfer."""
    seed: int = 0
    """Reset seed of every execution."""
    json: str = ""
    """Where to write the JSON result; empty to only print it."""


def parse_args() -> Args:
    """The arguments, checked before the grid's simulations start."""
    args = parse_dataclass_args(Args, __doc__)
    task_env_id(args.task)  # an exit naming the tasks there are
    check_at_least(args, {}, seed="seed")
    check_output_paths(files={"json": args.json or None})
    return args


def main() -> None:
    args = parse_args()
    started = provenance()  # (the code and machine this run starts on)
    np.random.seed(args.seed)  # seeding: every execution resets with args.seed
    names = parse_names(args.objects, "objects") if args.objects else None  # (empty: every object)
    try:  # (the objects and the label are checked before the first simulation)
        result = transfer_grid(args.task, names=names, seed=args.seed, label=args.label)
    except EnvError as exc:
        raise SystemExit(f"--objects {args.objects!r} / --label {args.label!r}: {exc}") from None
    width = max(len(n) for n in result["targets"])
    print(" " * width + " " + " ".join(f"{n[-6:]:>6}" for n in result["targets"]))
    for name, row in zip(result["objects"], result["cost"]):
        print(f"{name:>{width}} " + " ".join(f"{c:6.3f}" for c in row))
    summary = {k: v for k, v in result.items() if k not in ("cost", "objects", "targets")}
    print(json.dumps(summary, indent=1))
    if args.json:
        write_json_atomic(args.json, {**result, "provenance": started})


if __name__ == "__main__":
    main()
