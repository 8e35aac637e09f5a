"""The end-to-end demo (``make demo``).

For now it runs the first stage of the method on the default catalogue: it samples a
volume point cloud of every cup, measures the paper's summed distance ``D`` between
every pair, and prints the canonical cup (the one closest to all others).
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass

import torch

import envs
from sst_torch.geometry import pairwise_summed_distance


@dataclass(frozen=True)
class Args:
    n_points: int = 1500
    """Number of volume samples per cup."""
    seed: int = 0
    """Seed for the point sampling."""


def parse_args() -> Args:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n-points", type=int, default=Args.n_points)
    parser.add_argument("--seed", type=int, default=Args.seed)
    ns = parser.parse_args()
    return Args(n_points=ns.n_points, seed=ns.seed)


def main() -> None:
    args = parse_args()
    torch.manual_seed(args.seed)
    start = time.perf_counter()
    clouds = [
        torch.as_tensor(envs.get_object(name).sample_volume(args.n_points, seed=args.seed + i))
        for i, name in enumerate(envs.CUPS)
    ]
    print(f"sampled {len(clouds)} cups x {args.n_points} points")
    dist = pairwise_summed_distance(clouds)
    totals = dist.sum(dim=1)
    order = torch.argsort(totals)
    for i in order.tolist():
        print(f"  {envs.CUPS[i]:<12} sum_j D(s, s_j) = {totals[i].item():8.3f} m")
    print(f"canonical cup: {envs.CUPS[order[0].item()]} ({time.perf_counter() - start:.1f} s)")


if __name__ == "__main__":
    main()
