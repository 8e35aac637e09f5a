"""Make the expert demonstrations stored in ``envs/data/<task>_demos.json``.

The experts are scripted from each object's geometry and verified in simulation; see
:func:`envs.demos.find_pour_demo` and :func:`envs.demos.find_scoop_demo`. A spatula whose
scripted scoop grid finds nothing within the bound gets a seeded cross-entropy search
over psi from the grid's best (:func:`envs.demos.search_scoop_demo`, seed ``--seed``);
objects that still fail are listed under ``"failed"`` in the JSON; when every requested
object fails, nothing is written (the script exits non-zero and the file stays as it was).
``--update`` checks the existing file (a demo file of the same ``--task``) before any
search starts, and keeps an object's old demonstration where its new search fails (see
:func:`merge_update`). Every entry records the seeds it was verified on. Example::

    python scripts/make_demos.py --task pour

Scoops are sensitive to the patty's millimetre offset and yaw on reset (demonstrations
chosen on 2 seeds succeeded on 0 to 100 % of 20 others, 49 % on average), so a scoop is
chosen on 10 seeds, its best 8 re-scored on 20 more, and the chosen one verified on 20
held-out seeds, on at least half of which it must succeed (see
:func:`envs.demos.find_scoop_demo`).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from _cli import check_at_least, check_output_paths, parse_dataclass_args, parse_names, task_env_id

import envs
import envs.registration  # noqa: F401  (registers the ids)
from envs import demos
from envs.errors import EnvError


@dataclass
class Args:
    task: str = "pour"
    """Which task: "pour" or "scoop"."""
    objects: str = ""
    """Comma-separated object names; empty for the whole catalogue."""
    out: str = ""
    """Output JSON path; empty for the package's envs/data/<task>_demos.json."""
    seed: int = 0
    """Pour: the first verification run's reset seed (the next ones use seed + 1, ...). Scoop: the cross-entropy
    search's seed (its reset seeds are the fixed envs.demos.SCOOP_*_SEEDS)."""
    num_seeds: int = 2
    """Pour only: verification runs per demonstration (scoop: see envs.demos.SCOOP_*_SEEDS)."""
    cem_iterations: int = 8
    """Scoop only: iterations of the cross-entropy search."""
    cem_population: int = 32
    """Scoop only: candidates per cross-entropy iteration (the best quarter are the elites)."""
    update: bool = False
    """Keep the other objects' entries of the output file and replace only those of --objects."""


def parse_args() -> Args:
    """The arguments, checked before anything runs (a scoop search takes minutes)."""
    args = parse_dataclass_args(Args, __doc__)
    check_at_least(args, {"num_seeds": 1, "cem_iterations": 1, "cem_population": 2}, seed="seed")
    check_output_paths(files={"out": args.out or None})
    return args


def kept_keys(path: Path, task: str) -> dict:
    """The existing file at ``path`` as a dict, when it is a demo file of ``task`` (its
    keys that this script does not write are kept by a full rebuild too); else ``{}``:
    a file of another kind, which the rebuild replaces."""
    try:
        existing = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return {}
    return existing if isinstance(existing, dict) and existing.get("task") == task else {}


def read_existing(path: Path, task: str) -> dict:
    """The demo file ``path`` that ``--update`` merges into (``{}`` if there is none),
    checked before any search so that a bad file cannot lose a search's result."""
    if not path.exists():
        return {}
    try:
        old = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise SystemExit(f"--update: cannot read {path} as JSON ({exc}); fix it, or write to --out PATH.") from None
    if not isinstance(old, dict) or not isinstance(old.get("demos"), dict):
        raise SystemExit(
            f'--update: {path} is not a demo file (no "demos" object); fix it, or write to --out PATH.'
        )
    if not isinstance(old.get("failed", {}), dict):
        raise SystemExit(
            f'--update: {path} has a "failed" entry that is not an object; fix it, or write to --out PATH.'
        )
    if old.get("task") != task:
        raise SystemExit(
            f"--update: {path} holds demonstrations of task {old.get('task')!r}, not --task {task!r}; "
            "pick the matching --task, or write to --out PATH."
        )
    return old


def merge_update(
    old: dict, result: dict[str, list], failures: dict[str, list[str]], names: list[str]
) -> tuple[dict[str, list], dict[str, list[str]]]:
    """``--update``: this run's demonstrations and failures merged into the ``old`` file's.

    The other objects keep their entries. A remade object's new demonstrations replace
    its old ones of the same label; an old demonstration whose new search failed is
    kept (printed), and the failure is still listed under ``"failed"``, so a failed
    search never deletes a verified demonstration. Old pour entries without seeds of
    their own get the old file's ``verification_seeds``, which this run's replace.
    """
    old_seeds = old.get("verification_seeds")

    def with_seeds(entry: dict) -> dict:
        if old_seeds is not None and "verify_seeds" not in entry:
            return {**entry, "verify_seeds": list(old_seeds)}
        return entry

    merged = {k: [with_seeds(d) for d in v] for k, v in old["demos"].items() if k not in names}
    for name in names:
        new = result.get(name, [])
        labels = {d["label"] for d in new}
        kept = [with_seeds(d) for d in old["demos"].get(name, []) if d.get("label") not in labels]
        for d in kept:
            print(f"{name}: kept the old {d.get('label')} demonstration (its new search failed)", flush=True)
        if new or kept:
            merged[name] = new + kept
    failed = {**{k: v for k, v in old.get("failed", {}).items() if k not in names}, **failures}
    return merged, failed


def main() -> None:
    args = parse_args()
    # seeding: every random choice below comes from these reset seeds
    seeds = tuple(args.seed + i for i in range(args.num_seeds))
    np.random.seed(args.seed)

    import gymnasium as gym

    env_id = task_env_id(args.task)
    names = parse_names(args.objects, "objects") if args.objects else []  # (empty: every object)
    for name in names:  # every name is checked before minutes of searching start
        try:
            envs.get_object(name)
        except KeyError as exc:
            raise SystemExit(f"--objects: {exc.args[0]}") from None
    package_file = Path(demos.__file__).parent / "data" / f"{args.task}_demos.json"
    out = Path(args.out) if args.out else package_file
    if names and not args.update and out.resolve() == package_file.resolve():
        raise SystemExit(
            f"--objects without --update would rewrite {package_file} with only {names}, losing every "
            "other object's demonstrations; add --update to replace just these, or write to --out PATH."
        )
    old = read_existing(out, args.task) if args.update else {}
    kept = old or kept_keys(out, args.task)  # (a full rebuild dropped them, against the note below)
    # objects outside the catalogue (e.g. retired spatulas) are still built by name
    try:
        env = gym.make(env_id, **({"objects": names} if names else {})).unwrapped
    except EnvError as exc:  # e.g. a spatula for the pouring env
        raise SystemExit(f"--objects {args.objects!r} for --task {args.task}: {exc}") from None
    names = names or list(env.object_names)
    result: dict[str, list] = {}
    failures: dict[str, list[str]] = {}
    t0 = time.time()
    for name in names:
        if args.task == "pour":
            found = [demos.best_effort(demos.find_pour_demo, env, name, s, seeds=seeds) for s in ("left", "right")]
            for d in found:  # each entry says how it was verified (--update mixes runs)
                if d["meets_bound"]:
                    d["verify_seeds"] = list(seeds)
        else:
            found = [demos.best_effort(demos.find_scoop_demo, env, name)]
            if not found[0]["meets_bound"]:
                print(f"{name}: grid failed ({found[0]['error']}); cross-entropy search", flush=True)
                cem = {"iterations": args.cem_iterations, "population": args.cem_population, "seed": args.seed}
                found = [
                    demos.best_effort(
                        demos.search_scoop_demo, env, name, seed=args.seed, iterations=args.cem_iterations,
                        population=args.cem_population, elites=max(1, args.cem_population // 4),
                    )
                ]
                found[0]["cem"] = cem  # each entry says how it was searched (--update mixes runs)
        failed = [d for d in found if not d["meets_bound"]]
        for d in failed:
            print(f"FAILED {name}: {d['error']}", flush=True)
            failures.setdefault(name, []).append(d["error"])
        result[name] = [d for d in found if d["meets_bound"]]
        if not result[name]:
            del result[name]
        print(name, [(d["label"], round(d["cost"], 3), [round(x, 4) for x in d["psi"]]) for d in found if d["meets_bound"]],
              f"{time.time() - t0:.0f}s", flush=True)
    env.close()
    if not result:  # an empty file would replace every demonstration there was
        raise SystemExit(
            f"every requested object failed ({', '.join(failures)}; see the FAILED lines above); "
            f"nothing was written, {out} is unchanged."
        )
    if old:
        result, failures = merge_update(old, result, failures, names)
    payload = {
        "task": args.task,
        "frame": "object frame, metres; psi = (x1, y1, z1, x2, y2, z2)",
        "made_by": "scripts/make_demos.py (scripted expert from the object's geometry, verified in simulation;"
        " scoop: a seeded cross-entropy search over psi where the scripted grid fails)",
        **(
            {
                "selection_seeds": list(demos.SCOOP_SELECT_SEEDS),
                "rescore_seeds": list(demos.SCOOP_RESCORE_SEEDS),
                "verify_seeds": list(demos.SCOOP_VERIFY_SEEDS),
                "cem": {"iterations": args.cem_iterations, "population": args.cem_population, "seed": args.seed},
            }
            if args.task == "scoop"
            else {"verification_seeds": list(seeds)}
        ),
        "demos": result,
        "failed": failures,
    }
    # keys this script does not write (e.g. the notes on retired spatulas) are kept
    payload = {**{k: v for k, v in kept.items() if k not in payload}, **payload}
    demos.write_json_atomic(out, payload)
    print(f"wrote {out}")
    lost = [n for n in names if n in failures and n not in result]  # (this run's objects)
    if lost:  # (a full rebuild drops their stored demonstrations: said once more, at the end)
        print(f"WARNING: {len(lost)} object(s) have no demonstration in {out} now: {lost} (the FAILED lines above); "
              "a catalogue object without one leaves the catalogue by its rule, or search again with "
              f"--objects {','.join(lost)} --update", flush=True)


if __name__ == "__main__":
    main()
