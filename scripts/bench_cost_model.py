"""Benchmark the cost model: its refit in a collection loop (warm start against cold),
and its prediction on an SST decision's candidates.

Each of ``--rounds`` rounds adds ``--add`` points to ``--start`` synthetic points over
``k + 6 = 11`` inputs and refits, once with ``warm_start=True`` and once with ``False``
(the default). Prints JSON: the median seconds per refit of each (for an even
``--rounds``, the upper of the two middle refits), their ratio, and the
held-out RMSE of the final models (so the speed does not come at a loss of fit). Then,
on the final cold model, the median seconds (of ``--repeats``, the two methods taking
turns) to predict the mean and std of ``--candidates`` controls for one theta in chunks
of 1024, as the SST policy scores them, with ``CostModel.predict`` (marginals only) and
with BoTorch's ``model.posterior`` (the joint covariance's diagonal), their ratio and the
largest difference between the two.

    python scripts/bench_cost_model.py --json bench_cost_model.json
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import torch
from _cli import check_at_least, check_output_paths, parse_dataclass_args, provenance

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
    candidates: int = 4096
    """Controls per timed prediction (the SST policy's N)."""
    repeats: int = 9
    """Timed predictions per method."""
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


def time_prediction(model: CostModel, theta: torch.Tensor, bounds: torch.Tensor, args: Args) -> dict[str, float]:
    """Seconds to score ``args.candidates`` controls for ``theta``: predict against the posterior."""
    g = torch.Generator().manual_seed(args.seed + 1)
    psi = bounds[0] + torch.rand(args.candidates, 6, generator=g, dtype=torch.float64) * (bounds[1] - bounds[0])

    def marginals() -> torch.Tensor:
        return torch.cat([torch.stack(model.predict(theta, chunk)) for chunk in psi.split(1024)], -1)

    def posterior() -> torch.Tensor:
        parts = []
        for chunk in psi.split(1024):
            post = model.model.posterior(torch.cat([theta.expand(len(chunk), -1), chunk], -1))
            parts.append(torch.stack([post.mean.reshape(-1), post.variance.clamp_min(0).sqrt().reshape(-1)]))
        return torch.cat(parts, -1)

    out, values, times = {}, {}, {"predict": [], "posterior": []}
    with torch.no_grad():
        for _ in range(args.repeats):  # (alternating, so that both see the same machine load)
            for name, fn in (("predict", marginals), ("posterior", posterior)):
                t0 = time.perf_counter()
                values[name] = fn()
                times[name].append(time.perf_counter() - t0)
    for name, ts in times.items():
        out[f"{name}_{args.candidates}_s"] = sorted(ts)[len(ts) // 2]
    out["predict_speedup"] = out[f"posterior_{args.candidates}_s"] / out[f"predict_{args.candidates}_s"]
    out["predict_max_abs_difference"] = float((values["predict"] - values["posterior"]).abs().max())
    return out


def parse_args() -> Args:
    """The arguments, checked before any fit."""
    args = parse_dataclass_args(Args, __doc__)
    check_at_least(args, {"start": 1, "add": 1, "rounds": 1, "candidates": 1, "repeats": 1})
    check_output_paths(files={"json": args.json or None})  # (an empty --json writes nothing)
    return args


def main() -> None:
    args = parse_args()
    started = provenance()  # (the code and machine this run starts on)
    if args.quick:
        args.start, args.rounds, args.candidates, args.repeats = 30, 2, 512, 2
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
    out.update(time_prediction(model, theta[0], bounds, args))
    out["provenance"] = started
    print(json.dumps(out, indent=1))
    if args.json:
        atomic_json_dump(out, args.json)


if __name__ == "__main__":
    main()
