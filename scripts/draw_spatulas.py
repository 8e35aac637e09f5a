"""Draw spatulas for the catalogue: seeded random shapes that an expert can scoop with.

A catalogue spatula must have a verified scooping demonstration (the scoop issue's
rule: every catalogue spatula has one, costing at most 0.05 m). This script draws
shapes with :func:`envs.objects.spatulas.random_spatula_params` from
``np.random.default_rng(--seed)``, in order, and admits a shape when the scripted
expert (:func:`envs.demos.find_scoop_demo`: the grid, re-scored and verified on
held-out reset seeds, succeeding on at least half of them) finds a demonstration. It
stops after ``--count`` admissions or ``--max-draws`` draws, and writes every draw with
its verdict (admitted or why not) to the JSON, atomically after each draw; ``--resume``
continues a file. An existing ``--json`` is refused unless ``--resume`` (continue it) or
``--overwrite`` (start again, replacing it at the first draw) is given. Nothing about
the physics or the expert depends on the draws: this is rejection sampling of the shape
family against the expert. The five spatulas added to the catalogue in version 0.2
came from::

    python scripts/draw_spatulas.py --seed 2026 --count 5 --json results/spatula_draws.json
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from _cli import check_at_least, check_output_paths, parse_dataclass_args

from envs import demos
from envs.objects.spatulas import make_spatula, random_spatula_params
from envs.scoop import ScoopEnv


@dataclass
class Args:
    seed: int = 2026
    """Seed of the shape draws."""
    count: int = 5
    """Stop after this many admitted shapes."""
    max_draws: int = 40
    """Stop after this many draws, admitted or not."""
    json: str = "runs/spatula_draws.json"
    """Where to write the draws and their verdicts (atomically, after each draw)."""
    resume: bool = False
    """Continue the draws recorded in --json instead of starting again."""
    overwrite: bool = False
    """Start again even though --json exists, replacing its draws (refused with --resume)."""


def parse_args() -> Args:
    args = parse_dataclass_args(Args, __doc__)
    check_at_least(args, {"count": 1, "max_draws": 1, "seed": 0})  # (default_rng takes any seed >= 0)
    check_output_paths(files={"json": args.json})
    if args.resume and args.overwrite:
        raise SystemExit("--resume continues --json and --overwrite replaces it; give one of them, not both.")
    if Path(args.json).exists() and not (args.resume or args.overwrite):
        raise SystemExit(
            f"{args.json} exists; add --resume to continue its draws, --overwrite to replace them, "
            "or choose another --json."
        )
    return args


def main() -> None:
    args = parse_args()
    # seeding: every shape comes from this generator, in draw order
    rng = np.random.default_rng(args.seed)
    path = Path(args.json)
    draws: list[dict] = []
    if args.resume and path.exists():
        try:
            recorded = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise SystemExit(f"--resume: cannot read {path} as JSON ({exc}); fix it, or write to another --json.") from None
        if not isinstance(recorded, dict) or not isinstance(recorded.get("draws"), list):
            raise SystemExit(f'--resume: {path} holds no "draws" list; it is not a file of this script. Use another --json.')
        if recorded.get("seed") != args.seed:
            raise SystemExit(f"{path} holds draws of seed {recorded.get('seed')}, not --seed {args.seed}")
        draws = recorded["draws"]
    t0 = time.time()
    for i in range(args.max_draws):
        params = random_spatula_params(rng)  # drawn even when resumed, to keep the order
        if i < len(draws):
            # a resumed draw must be the one this seed draws here (code that draws in another
            # order, or rounds otherwise, would continue another sampling run as this one)
            if draws[i].get("params") != json.loads(json.dumps(asdict(params))):
                raise SystemExit(
                    f"--resume: draw {i} in {path} has other parameters than --seed {args.seed} draws now "
                    f"({draws[i].get('params')} against {asdict(params)}); it was written by other code. "
                    "Use --overwrite or another --json."
                )
            continue
        if sum(d["admitted"] for d in draws) >= args.count:
            break
        obj = make_spatula(params, name=f"draw_{args.seed}_{i:02d}")
        env = ScoopEnv(objects=[obj], num_points=32)
        try:
            found = demos.best_effort(demos.find_scoop_demo, env, obj.name)
        finally:
            env.close()
        record = {"index": i, "params": asdict(params), "admitted": bool(found["meets_bound"])}
        if found["meets_bound"]:
            record.update(psi=found["psi"], cost=found["cost"], success_rate=found["success_rate"])
        else:
            record["reason"] = found["error"]
        draws.append(record)
        demos.write_json_atomic(path, {"seed": args.seed, "count": args.count, "draws": draws})
        print(f"draw {i}: {'admitted' if record['admitted'] else 'rejected'} {record['params']} "
              f"({time.time() - t0:.0f} s)", flush=True)
    admitted = [d for d in draws if d["admitted"]]
    print(json.dumps({"draws": len(draws), "admitted": [d["index"] for d in admitted]}))


if __name__ == "__main__":
    main()
