"""Benchmark the simulation: median seconds per episode on one core, the speed-up of 2
worker processes over 1, and the memory growth over create/close cycles and over the
resets of one env. Prints JSON (and writes it with ``--json``). Example::

    python scripts/bench_sim.py --task pour --json bench_pour.json
"""

from __future__ import annotations

import json
import os
import platform
from dataclasses import dataclass

os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core per process, spawned workers too

import numpy as np  # noqa: E402
from _cli import check_at_least, check_output_paths, parse_dataclass_args, provenance, task_env_id

from envs.demos import write_json_atomic  # noqa: E402
from envs.sim.experiments import (  # noqa: E402
    bench_episodes,
    bench_parallel,
    reset_rss_growth_mb,
    rss_growth_mb,
)


@dataclass
class Args:
    task: str = "pour"
    """Which task: "pour" or "scoop"."""
    episodes: int = 24
    """Timed episodes for episode_s (after one warm-up episode per object)."""
    parallel_episodes: int = 24
    """Timed episodes per worker for the parallel speed-up."""
    rss_cycles: int = 200
    """Create/reset/close cycles for the memory-growth figure (0 to skip)."""
    rss_resets: int = 1000
    """Resets of one env for the per-reset memory-growth figure (0 to skip)."""
    seed: int = 0
    """First reset seed."""
    json: str = ""
    """Where to write the JSON result; empty to only print it."""
    quick: bool = False
    """A tiny run for tests: 3 episodes, 2 per worker, 5 memory cycles, 10 resets."""


def parse_args() -> Args:
    """The arguments, checked before any episode runs."""
    args = parse_dataclass_args(Args, __doc__)
    task_env_id(args.task)  # an exit naming the tasks there are
    check_at_least(args, {"episodes": 1, "parallel_episodes": 1, "rss_cycles": 0, "rss_resets": 0}, seed="seed")
    check_output_paths(files={"json": args.json or None})
    return args


def main() -> None:
    args = parse_args()
    started = provenance()  # (the code and machine this run starts on)
    np.random.seed(args.seed)  # seeding: episodes reset with args.seed + k
    if args.quick:
        args.episodes, args.parallel_episodes, args.rss_cycles, args.rss_resets = 3, 2, 5, 10
    times = bench_episodes(args.task, args.episodes, seed=args.seed)
    one = bench_parallel(args.task, args.parallel_episodes, 1, seed=args.seed)
    two = bench_parallel(args.task, args.parallel_episodes, 2, seed=args.seed)
    result = {
        "task": args.task,
        "episode_s": float(np.median(times)),
        "episode_s_mean": float(np.mean(times)),
        "episodes": args.episodes,
        "episodes_per_s_1_worker": one,
        "episodes_per_s_2_workers": two,
        "parallel_speedup": two / one,
        "targets": {"episode_s_max": 0.5, "parallel_speedup_min": 1.8},
        "cpu_count": os.cpu_count(),
        "load_average_1min_at_end": os.getloadavg()[0],
        "machine": platform.processor() or platform.machine(),
        "quick": args.quick,
        "provenance": started,
    }
    if args.rss_cycles:
        result["rss_cycles"] = args.rss_cycles
        result["rss_growth_mb"] = rss_growth_mb(args.task, args.rss_cycles)
    if args.rss_resets:
        result["rss_resets"] = args.rss_resets
        result["rss_growth_resets_mb"] = reset_rss_growth_mb(args.task, args.rss_resets)
    print(json.dumps(result, indent=1))
    if args.json:
        write_json_atomic(args.json, result)


if __name__ == "__main__":
    main()
