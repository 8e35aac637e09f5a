"""The end-to-end transfer demo (``make demo``): pour from a cup the system never saw.

1. fit the shape space (PCA over CPD warps) on the catalogue cups but one;
2. collect a self-supervised data set with GP-UCB on 4 of them (50 executions each, as
   in the paper, with warm-started refits; two controls per cup and refit, by qUCB);
3. transfer a pour to the held-out cup with SST and with WARP, execute each on 5 reset
   seeds, and print the costs;
4. write a PNG strip of rendered frames of the SST pour.

It takes about 4 minutes on 2 cores. Everything is seeded.

    python scripts/demo.py --novel cup_tulip --out runs/demo
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from _cli import check_at_least, check_output_paths, parse_dataclass_args
from _strip import render_strip

from sst_torch.acquisition import (
    AcquisitionConfig,
    CollectionConfig,
    collect,
    read_task,
)
from sst_torch.cost_model import CostModelConfig, latent_bounds
from sst_torch.policies import SSTPolicy, SSTPolicyConfig
from sst_torch.policies.warp import WarpPolicy
from sst_torch.runner import Job, Runner, RunnerConfig
from sst_torch.shape_space import ShapeSpace, ShapeSpaceConfig

ENV_ID = "sst/Pour-v1"


@dataclass
class Args:
    novel: str = "cup_tulip"
    """The held-out cup the pour is transferred to."""
    policy_objects: int = 4
    """How many of the other cups get self-supervised executions."""
    iterations: int = 50
    """GP-UCB executions per policy cup, after its two demonstrations (50 as in the paper)."""
    batch: int = 2
    """Controls proposed per policy cup and round (qUCB for more than 1), so that each refit
    serves ``batch`` executions per cup; 1 is the paper's sequential UCB."""
    executions: int = 5
    """Executions of each method on the novel cup, one per reset seed; the mean is reported."""
    frames: int = 6
    """Frames in the PNG strip."""
    seed: int = 0
    """Seed of every random choice."""
    out: str = "runs/demo"
    """Output folder (the PNG strip and the runner's cache)."""


def _elapsed(start: float) -> str:
    return f"[{time.monotonic() - start:5.0f} s]"


def parse_args() -> Args:
    """The arguments, checked before anything runs (the demo takes minutes)."""
    args = parse_dataclass_args(Args, __doc__)
    check_at_least(args, {"policy_objects": 1, "iterations": 0, "batch": 1, "executions": 1, "frames": 1}, seed="seed")
    check_output_paths(folders={"out": args.out})  # (a file there failed at the first cache write)
    return args


def main() -> None:
    args = parse_args()
    out = Path(args.out)
    # seeding: one block; every random choice below derives from args.seed
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)

    start = time.monotonic()
    print(f"{_elapsed(start)} reading the pouring task's catalogue (clouds, demos, bounds)")
    task = read_task(ENV_ID, seed=args.seed)
    if args.novel not in task.catalogue:
        raise SystemExit(f"--novel {args.novel!r} is not a catalogue cup: {list(task.catalogue)}")
    known = [n for n in task.catalogue if n != args.novel]
    if args.policy_objects > len(known) - 1:  # neither the novel cup nor the canonical one is a policy object
        raise SystemExit(f"--policy-objects must be at most {len(known) - 1}; got {args.policy_objects}")
    space = ShapeSpace.fit([task.clouds[n] for n in known], config=ShapeSpaceConfig(n_components=5))
    canonical = known[space.canonical_index]
    print(f"{_elapsed(start)} shape space: {len(known)} cups, canonical {canonical}, k=5")

    policy_set = [n for n in known if n != canonical][: args.policy_objects]
    thetas = space.training_latents[[known.index(n) for n in policy_set]]
    print(f"{_elapsed(start)} GP-UCB collection on {policy_set}")
    with Runner(RunnerConfig(cache_dir=str(out / "cache"), progress=True)) as runner:
        data, model = collect(
            objects=policy_set,
            thetas=thetas,
            demonstrations=task.demonstrations,
            psi_bounds=task.psi_bounds,
            theta_bounds=latent_bounds(space.training_latents),
            object_psi_bounds={n: task.object_psi_bounds[n] for n in policy_set},
            runner=runner,
            config=CollectionConfig(
                env_id=ENV_ID,
                iterations=args.iterations,
                seed=args.seed,
                acquisition=AcquisitionConfig(num_restarts=4, raw_samples=128, batch=args.batch),
                cost_model=CostModelConfig(warm_start=True),
            ),
            on_batch=lambda d, m: print(f"{_elapsed(start)}   {len(d)} executions, mean cost {float(d.cost.nanmean()):.2f}"),
        )
        cloud = task.clouds[args.novel]
        bounds = task.object_psi_bounds[args.novel]
        sst = SSTPolicy(shape_space=space, cost_model=model, psi_bounds=bounds, config=SSTPolicyConfig(seed=args.seed))
        psi_sst = sst.act(cloud)
        warp = WarpPolicy(shape_space=space, demonstrations=task.demonstrations[canonical])
        psi_warp = torch.minimum(torch.maximum(warp.act(cloud), bounds[0]), bounds[1])
        seeds = [args.seed + i for i in range(args.executions)]
        jobs = [Job(ENV_ID, args.novel, tuple(p.tolist()), seed=s) for p in (psi_sst, psi_warp) for s in seeds]
        results = runner.run(jobs)
    print(f"{_elapsed(start)} transfer to the novel cup {args.novel}, {args.executions} reset seeds each:")
    for i, (name, psi) in enumerate((("SST ", psi_sst), ("WARP", psi_warp))):
        costs = [r.cost for r in results[i * len(seeds) : (i + 1) * len(seeds)]]
        print(f"    {name} psi = {np.round(psi.numpy(), 3).tolist()}  mean cost = {np.nanmean(costs):.3f}"
              f"  ({', '.join(f'{c:.3f}' for c in costs)})")
    print("    (cost = fraction of the 40 particles that miss the receptacle)")

    strip = out / "sst_pour.png"
    cost = render_strip(ENV_ID, args.novel, psi_sst, seed=args.seed, frames=args.frames, path=strip)
    print(f"{_elapsed(start)} wrote {strip} ({args.frames} frames of the SST pour, cost {cost:.3f})")


if __name__ == "__main__":
    main()
