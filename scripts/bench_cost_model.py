"""Benchmark the cost model's refit in a collection loop: warm start against cold.

Each of ``--rounds`` rounds adds ``--add`` points to ``--start`` synthetic points over
``k + 6 = 11`` inputs and refits, once with ``warm_start=True`` and once with ``False``
(the default). Prints JSON: the median seconds per refit of each (for an even
``--rounds``, the upper of the two middle refits), their ratio, and the
held-out RMSE of the final models (so the speed does not come at a loss of fit).

    python scripts/bench_cost_model.py --json bench_cost_model.json
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import torch
from _cli import check_at_least, check_output_paths, parse_dataclass_args

from sst_torch.atomic import atomic_json_dump
from sst_torch.cost_model import CostModel, CostModelConfig


@dataclass
class Args:
    start: int = 150
    """Points before the first timed refit."""
    add: int = 4
    """Points added per round (one collection round of 4 objects)."""
    rounds: int = 8
    """Timed refits per variant."""
    seed: int = 0
    """Seed of the synthetic data."""
    json: str | None = None
    """Also write the JSON here."""
    quick: bool = False
    """A tiny run for the tests."""


def synthetic(n: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    theta = torch.rand(n, 5, generator=g, dtype=torch.float64)
    psi = (torch.rand(n, 6, generator=g, dtype=torch.float64) - 0.5) * 0.2
    centre = 0.04 * (theta[:, :3] - 0.5)
    cost = 1 - torch.exp(-((psi[:, :3] - centre) ** 2).sum(-1) / 0.004)
    return theta, psi, cost


def parse_args() -> Args:
    """The arguments, checked before any fit."""
    args = parse_dataclass_args(Args, __doc__)
    check_at_least(args, {"start": 1, "add": 1, "rounds": 1})
    check_output_paths(files={"json": args.json or None})  # (an empty --json writes nothing)
    return args


def main() -> None:
    args = parse_args()
    if args.quick:
        args.start, args.rounds = 30, 2
    torch.manual_seed(args.seed)  # seeding: the data come from args.seed
    n = args.start + args.add * args.rounds
    theta, psi, cost = synthetic(n + 200, args.seed)
    bounds = torch.tensor([[-0.1] * 6, [0.1] * 6], dtype=torch.float64)
    out = {}
    for warm in (True, False):
        model = CostModel(psi_bounds=bounds, config=CostModelConfig(warm_start=warm))
        model.fit(theta[: args.start], psi[: args.start], cost[: args.start])
        times = []
        for r in range(1, args.rounds + 1):
            m = args.start + r * args.add
            t0 = time.perf_counter()
            model.fit(theta[:m], psi[:m], cost[:m])
            times.append(time.perf_counter() - t0)
        mean, _ = model.predict(theta[n:], psi[n:])
        key = "warm" if warm else "cold"
        out[f"{key}_refit_s"] = sorted(times)[len(times) // 2]
        out[f"{key}_rmse"] = float((mean.detach() - cost[n:]).pow(2).mean().sqrt())
    out["speedup"] = out["cold_refit_s"] / out["warm_refit_s"]
    out["points"] = n
    print(json.dumps(out, indent=1))
    if args.json:
        atomic_json_dump(out, args.json)


if __name__ == "__main__":
    main()
