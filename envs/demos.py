"""Expert demonstrations stored with the package, as metric ``psi`` in the object frame.

Use :func:`load_demos` to read ``envs/data/<task>_demos.json`` (written by
``scripts/make_demos.py``) as ``{object name: [{"label", "psi", "cost"}, ...]}``; the file
holds that mapping under ``"demos"``, beside the search's record (e.g. ``frame``,
``made_by``, ``verification_seeds``; for scooping ``selection_seeds``, ``failed``). A
scoop's ``selection_cost`` is its mean over the selection and the re-scoring seeds
together.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
from collections.abc import Iterator
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

from envs.errors import DemoSearchError, InvalidArgumentError
from envs.files import atomic_write

TASKS = ("pour", "scoop")
#: The largest cost a verified demonstration may have (pour: a fraction of the
#: particles; scoop: metres from the goal).
BOUNDS = {"pour": 0.1, "scoop": 0.05}


def execution_cost(info: dict[str, Any]) -> float:
    """The cost of one execution as demonstrations are chosen and verified on it: ``inf``
    where the env flagged it anomalous (a simulator failure, whose cost says nothing
    about the control), so that it counts as failed, never as a success."""
    return math.inf if info.get("anomaly") else float(info["cost"])


def summarise_costs(costs, bound: float) -> dict[str, Any]:
    """``mean_cost`` and ``worst_cost`` over the executions that were not anomalous (None
    if all were), ``success_rate`` (share within ``bound``; an anomalous one fails) and
    the count of ``anomalous`` ones, from costs of :func:`execution_cost`."""
    valid = [float(c) for c in costs if math.isfinite(c)]
    return {
        "mean_cost": float(np.mean(valid)) if valid else None,
        "worst_cost": max(valid) if valid else None,
        "success_rate": float(np.mean([c <= bound for c in costs])),
        "anomalous": len(costs) - len(valid),
    }


def _check_seeds(**named) -> None:
    """Raise naming the first of ``named`` (``{argument: seeds}``) that is not a non-empty
    sequence of integer reset seeds >= 0."""
    for arg, seeds in named.items():
        ok = isinstance(seeds, (list, tuple, range, np.ndarray)) and len(seeds) > 0 and all(
            isinstance(x, (int, np.integer)) and not isinstance(x, bool) and x >= 0 for x in seeds
        )
        if not ok:
            raise InvalidArgumentError(
                f"{arg} must be a non-empty sequence of integer reset seeds >= 0, e.g. (0, 1); got {seeds!r}"
            )


@lru_cache(maxsize=None)
def _read_file(task: str) -> dict[str, Any]:
    if task not in TASKS:
        raise InvalidArgumentError(f"unknown task {task!r}; use one of {TASKS}")
    path = resources.files("envs") / "data" / f"{task}_demos.json"
    if not path.is_file():
        return {"demos": {}}
    with path.open("r") as f:
        return json.load(f)


def _read(task: str) -> dict[str, list[dict[str, Any]]]:
    return _read_file(task)["demos"]


def search_seeds(task: str, record: dict[str, Any] | None = None) -> set[int]:
    """Every reset seed on which the stored demonstrations of ``task`` were chosen or
    verified: the file's ``verification_seeds`` (pour), ``selection_seeds``,
    ``rescore_seeds`` and ``verify_seeds`` (scoop), and ``record``'s own
    ``verify_seeds``. A robustness check on these seeds is not one on new resets."""
    meta = _read_file(task)
    keys = ("verification_seeds", "selection_seeds", "rescore_seeds", "verify_seeds")
    seeds = {int(x) for k in keys for x in meta.get(k, [])}
    return seeds | {int(x) for x in (record or {}).get("verify_seeds", [])}


def load_demos(task: str) -> dict[str, list[dict[str, Any]]]:
    """The stored demonstrations of ``task`` (``"pour"`` or ``"scoop"``), by object name."""
    return copy.deepcopy(_read(task))  # (a caller's edit must not reach the cached records)


# ---------------------------------------------------------------------- the experts
#: Tilts tried by the pouring expert, degrees from upright, in order of preference.
POUR_TILTS_DEG = (120.0, 130.0, 140.0, 150.0)
#: Inward shifts of the pivot from the lip, m, in order of preference.
POUR_SHIFTS = (0.01, 0.02, 0.03, 0.04, 0.05)
#: Length of ``p2 - p1`` in the expert's ``psi``, m.
DIRECTION_LENGTH = 0.03


def pour_candidate(obj, side: str, tilt_deg: float, shift: float) -> np.ndarray:
    """The scripted pouring ``psi`` (`6`, cup frame) for one tilt and pivot shift.

    The pivot ``p1`` is at the rim's height at ``x = s * (lip - shift)``, with ``s = -1``
    for ``"left"`` and ``+1`` for ``"right"``: on the rim of the pouring side moved
    ``shift`` towards the axis, and past the axis, on the other side, when ``shift`` is
    larger than the lip's radius (14 of the 24 stored pours have ``p1`` there; the
    verified cost, not the pivot's side, is what makes a demonstration). ``p2 - p1`` is
    the direction that ends pointing down, so the cup ends tilted by ``tilt_deg``
    towards the pouring side.
    """
    if side not in ("left", "right"):
        raise InvalidArgumentError(f"side must be 'left' or 'right'; got {side!r}")
    s = -1.0 if side == "left" else 1.0
    height = float(obj.bounds[1, 2])
    lip = 0.5 * float(obj.features.get("lip_diameter", obj.bounds[1, 0] - obj.bounds[0, 0]))
    a = np.deg2rad(tilt_deg)
    p1 = np.array([s * (lip - shift), 0.0, height])
    d = np.array([s * np.sin(a), 0.0, -np.cos(a)])
    return np.concatenate([p1, p1 + DIRECTION_LENGTH * d])


def find_pour_demo(env, name: str, side: str, *, seeds=(0, 1), bound: float = BOUNDS["pour"]) -> dict[str, Any]:
    """The first scripted pour, in preference order, that the simulation verifies.

    Candidates are tried tilt by tilt (:data:`POUR_TILTS_DEG`), pivot shift by shift
    (:data:`POUR_SHIFTS`); the first whose cost is at most ``bound / 2`` on ``seeds[0]``
    and at most ``bound`` on every seed is returned.

    Args:
        env: An unwrapped :class:`envs.pour.PourEnv`.
        name: The cup.
        side: ``"left"`` or ``"right"``.
        seeds: Reset seeds of the verification runs.
        bound: The largest accepted cost.

    Returns:
        ``{"label": side, "psi": list of 6 floats, "cost": worst verified cost}``.

    Raises:
        ValueError: If no candidate passes.
    """
    _check_seeds(seeds=seeds)
    obj = env.get_object(name)
    tried = []
    for tilt in POUR_TILTS_DEG:
        for shift in POUR_SHIFTS:
            psi = pour_candidate(obj, side, tilt, shift)
            costs = []
            for i, seed in enumerate(seeds):
                env.reset(seed=seed, options={"object": name})
                costs.append(execution_cost(env.execute_psi(psi)))
                if costs[-1] > (bound / 2 if i == 0 else bound):
                    break
            tried.append((tilt, shift, costs))
            if len(costs) == len(seeds) and max(costs) <= bound and costs[0] <= bound / 2:
                return {"label": side, "psi": [float(x) for x in psi], "cost": float(max(costs))}
    raise DemoSearchError(f"no scripted {side} pour of {name!r} costs at most {bound}: {tried}")


def write_json_atomic(path, payload: Any) -> None:
    """Write ``payload`` as standard JSON to ``path`` atomically (temp file, fsync,
    ``os.replace``). A NaN or infinite float raises ``ValueError`` and leaves the file as
    it was: bare ``NaN`` is not JSON, and other readers refuse it."""

    def write(f) -> None:
        json.dump(payload, f, indent=1, sort_keys=True, allow_nan=False)
        f.write("\n")

    atomic_write(path, write)


#: Pivot positions along the head (spatula-frame x), m, tried by the scooping expert.
SCOOP_X = (0.0, 0.01, -0.01, 0.02, -0.02, 0.03, -0.03)
#: Heights of the pivot relative to the head's bottom face, m.
SCOOP_Z = (0.0, 0.001, 0.002, 0.003, 0.004, 0.005)
#: Pitch of the head during the sweep, degrees (positive: tip down).
SCOOP_PITCH_DEG = (0.0, 2.0, 4.0, 6.0, 8.0, 12.0, -2.0)


def scoop_candidate(x: float, z: float, pitch_deg: float) -> np.ndarray:
    """The scripted scooping ``psi`` (`6`, spatula frame): a point on the head's
    centre line and a direction tilted from the head's normal towards the tip."""
    a = np.deg2rad(pitch_deg)
    p1 = np.array([x, 0.0, z])
    return np.concatenate([p1, p1 + DIRECTION_LENGTH * np.array([np.sin(a), 0.0, np.cos(a)])])


#: Reset seeds every scoop candidate is scored on (mean cost).
SCOOP_SELECT_SEEDS = tuple(range(10))
#: Further seeds the best :data:`SCOOP_RESCORE_TOP` candidates are re-scored on, which
#: curbs the luck of the best of hundreds of 10-seed scores.
SCOOP_RESCORE_SEEDS = tuple(range(10, 30))
SCOOP_RESCORE_TOP = 8
#: Held-out seeds the chosen demonstration is verified on, never used to choose it.
SCOOP_VERIFY_SEEDS = tuple(range(1000, 1020))


def _costs(env, name: str, psi, seeds) -> Iterator[float]:
    """The cost (:func:`execution_cost`) of executing metric ``psi`` on ``name`` once
    after each reset seed, lazily."""
    psi = np.asarray(psi, float)
    for seed in seeds:
        env.reset(seed=seed, options={"object": name})
        yield execution_cost(env.execute_psi(psi))


def _mean_cost(env, name: str, psi: np.ndarray, seeds, stop_above: float = np.inf) -> float:
    """Mean cost of ``psi`` over the reset ``seeds``; ``inf`` as soon as the partial sum
    shows that it cannot be below ``stop_above`` (costs are non-negative)."""
    total = 0.0
    for cost in _costs(env, name, psi, seeds):
        total += cost
        if total >= stop_above * len(seeds):
            return np.inf
    return total / len(seeds)


def _top_candidates(env, name: str, psis, seeds, top: int) -> list[tuple[float, int]]:
    """The ``top`` lowest ``(mean cost over seeds, index)`` of ``psis``; ties keep the
    earlier candidate. Candidates that cannot enter the top are cut short."""
    best: list[tuple[float, int]] = []
    for i, psi in enumerate(psis):
        bar = best[-1][0] if len(best) == top else np.inf
        cost = _mean_cost(env, name, psi, seeds, stop_above=bar)
        if cost < bar:
            best = sorted([*best, (cost, i)])[:top]
    if not best:  # (inf < inf: every candidate had an anomalous execution)
        raise DemoSearchError(
            f"every one of the {len(psis)} candidates for {name!r} had an execution the env flagged "
            f"anomalous on the seeds {list(seeds)}; none can be scored"
        )
    return best


def _rescored(env, name: str, psis, scored, n_select: int, rescore_seeds) -> tuple[float, int]:
    """The candidate of ``scored`` (``(mean, index)`` on ``n_select`` selection seeds)
    with the lowest mean over the selection and the ``rescore_seeds`` together."""
    best = (np.inf, scored[0][1])
    for mean, i in scored:
        extra = _mean_cost(env, name, psis[i], rescore_seeds)
        total = (mean * n_select + extra * len(rescore_seeds)) / (n_select + len(rescore_seeds))
        if total < best[0]:
            best = (total, i)
    return best


def costs_on_seeds(env, name: str, psi, seeds) -> list[float]:
    """The cost of executing metric ``psi`` on ``name`` once after each reset seed
    (``inf`` for an execution the env flagged anomalous: :func:`execution_cost`)."""
    return list(_costs(env, name, psi, seeds))


def verify_scoop(env, name: str, psi, seeds=SCOOP_VERIFY_SEEDS, bound: float = BOUNDS["scoop"]) -> dict[str, Any]:
    """Execute ``psi`` once per reset seed and summarise: ``cost`` (the lower median),
    ``mean_cost``, ``worst_cost``, ``success_rate`` (share within ``bound``), ``anomalous``
    (:func:`summarise_costs`) and the seeds. The lower median is within ``bound`` exactly
    when at least half the runs succeed; an anomalous run counts as failed (``inf``)."""
    _check_seeds(seeds=seeds)
    costs = costs_on_seeds(env, name, psi, seeds)
    return {
        "cost": sorted(costs)[(len(costs) - 1) // 2],
        **summarise_costs(costs, bound),
        "verify_seeds": [int(s) for s in seeds],
    }


def _choose_and_verify(
    env, name, psis, scored, method, n_select, rescore_seeds, verify_seeds, bound
) -> dict[str, Any]:
    selection, i = _rescored(env, name, psis, scored, n_select, rescore_seeds)
    if not math.isfinite(selection):
        raise DemoSearchError(
            f"each of the best {len(scored)} scoops of {name!r} found by {method} had an execution the "
            "env flagged anomalous on the selection or re-scoring seeds; none can be chosen"
        )
    check = verify_scoop(env, name, psis[i], verify_seeds, bound)
    if check["cost"] > bound:
        raise DemoSearchError(
            f"the best scoop of {name!r} found by {method} (mean {selection:.3f} m on the selection and "
            "re-scoring seeds) "
            f"succeeds on {check['success_rate']:.0%} of the held-out seeds, fewer than half"
        )
    return {"label": "left", "psi": [float(v) for v in psis[i]], "method": method,
            "selection_cost": float(selection), **check}


#: Every ``(x, z, pitch_deg)`` of the scripted scoop grid, in the order they are tried.
SCOOP_GRID = tuple(itertools.product(SCOOP_X, SCOOP_Z, SCOOP_PITCH_DEG))


def _grid_psis() -> list[np.ndarray]:
    return [scoop_candidate(*params) for params in SCOOP_GRID]


def find_scoop_demo(
    env,
    name: str,
    *,
    seeds=SCOOP_SELECT_SEEDS,
    rescore_seeds=SCOOP_RESCORE_SEEDS,
    verify_seeds=SCOOP_VERIFY_SEEDS,
    bound: float = BOUNDS["scoop"],
) -> dict[str, Any]:
    """The scripted scoop (from the left) that scores best on the reset seeds, verified
    on held-out ones.

    Every candidate of the grid :data:`SCOOP_X` x :data:`SCOOP_Z` x :data:`SCOOP_PITCH_DEG`
    is scored by its mean cost over ``seeds``; the best :data:`SCOOP_RESCORE_TOP` are
    re-scored on ``rescore_seeds`` as well, and the best of those is verified with
    :func:`verify_scoop` on ``verify_seeds``. Scoops are sensitive to the patty's offset
    (up to 2 mm) and yaw on reset: a demonstration chosen on two seeds succeeded on as
    few as 0 of 20 others.

    Returns:
        ``{"label": "left", "psi", "method": "grid", "selection_cost", "cost" (lower
        median over ``verify_seeds``), "mean_cost", "worst_cost", "success_rate",
        "verify_seeds"}``.

    Raises:
        ValueError: If the chosen candidate succeeds on fewer than half of ``verify_seeds``.
    """
    _check_seeds(seeds=seeds, rescore_seeds=rescore_seeds, verify_seeds=verify_seeds)
    psis = _grid_psis()
    scored = _top_candidates(env, name, psis, seeds, SCOOP_RESCORE_TOP)
    return _choose_and_verify(
        env, name, psis, scored, "grid", len(seeds), rescore_seeds, verify_seeds, bound
    )


#: Bounds of the searched scoop parameters ``(x, y, z, pitch_deg, roll_deg)`` beyond the
#: env's psi box: the pivot's height above the head's bottom face (m) and the tilts of
#: ``p2 - p1`` from the head's normal (degrees). Tilts of at most 30 degrees keep the
#: meaning of "from the left": the head stays face up with its tip leading towards ``+y``.
SCOOP_SEARCH_Z = (-0.005, 0.02)
SCOOP_SEARCH_TILT_DEG = 30.0


def scoop_search_candidate(u: np.ndarray) -> np.ndarray:
    """The scooping ``psi`` (`6`) of search parameters ``u = (x, y, z, pitch_deg, roll_deg)``:
    ``p1 = (x, y, z)`` and a direction tilted by ``pitch`` towards the tip (as in
    :func:`scoop_candidate`) and by ``roll`` towards ``-y``."""
    x, y, z, pitch, roll = (float(v) for v in u)
    a, b = np.deg2rad(pitch), np.deg2rad(roll)
    d = np.array([np.sin(a) * np.cos(b), -np.sin(b), np.cos(a) * np.cos(b)])
    p1 = np.array([x, y, z])
    return np.concatenate([p1, p1 + DIRECTION_LENGTH * d])


def search_scoop_demo(
    env,
    name: str,
    *,
    seeds=SCOOP_SELECT_SEEDS,
    rescore_seeds=SCOOP_RESCORE_SEEDS,
    verify_seeds=SCOOP_VERIFY_SEEDS,
    bound: float = BOUNDS["scoop"],
    seed: int = 0,
    iterations: int = 8,
    population: int = 32,
    elites: int = 8,
) -> dict[str, Any]:
    """A scoop (from the left) found by a seeded cross-entropy search, for spatulas whose
    scripted grid (:func:`find_scoop_demo`) finds none.

    The search runs over ``u = (x, y, z, pitch_deg, roll_deg)`` (see
    :func:`scoop_search_candidate`), ``p1`` inside the env's psi box (``z`` also inside
    :data:`SCOOP_SEARCH_Z`) and both tilts within :data:`SCOOP_SEARCH_TILT_DEG`. It starts
    from the grid's best candidate (Gaussian mean) with standard deviations of a quarter
    of each range; each iteration draws ``population`` candidates (the mean included),
    scores each by its mean cost over ``seeds``, and refits the mean and standard
    deviation to the ``elites`` best. The best :data:`SCOOP_RESCORE_TOP` candidates
    drawn are re-scored and the best verified as in :func:`find_scoop_demo`. Budget:
    ``iterations * population * len(seeds)`` simulated episodes plus the grid's. Every
    draw comes from ``np.random.default_rng(seed)``.

    With the fixed physics it finds nothing for ``spatula_thick``, ``spatula_short`` and
    ``spatula_mini`` (best about 0.33 m, also with 16 iterations of 64; they were retired
    from the catalogue for it): the thick head's 6 mm, 40-degree bevel kicks the patty
    forwards on first contact instead of sliding under it, and the 65 and 60 mm heads,
    shorter than the 80 mm patty, carry it overhanging the tip, so it slides off when
    the sweep stops at the start of stage 2.

    Returns:
        As :func:`find_scoop_demo`, with ``"method": "cem"``.

    Raises:
        ValueError: If the chosen candidate succeeds on fewer than half of ``verify_seeds``.
    """
    _check_seeds(seeds=seeds, rescore_seeds=rescore_seeds, verify_seeds=verify_seeds)
    for arg, value, low in (("iterations", iterations, 1), ("population", population, 2), ("elites", elites, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise InvalidArgumentError(f"{arg} must be an integer >= {low}; got {value!r}")
    if elites > population:
        raise InvalidArgumentError(f"elites={elites} must be at most population={population} (the draws of one iteration)")
    lo, hi = env.psi_bounds(name)
    t = SCOOP_SEARCH_TILT_DEG
    u_lo = np.array([lo[0], lo[1], max(lo[2], SCOOP_SEARCH_Z[0]), -t, -t])
    u_hi = np.array([hi[0], hi[1], min(hi[2], SCOOP_SEARCH_Z[1]), t, t])
    x, z, pitch = SCOOP_GRID[_top_candidates(env, name, _grid_psis(), seeds, 1)[0][1]]
    mean = np.clip(np.array([x, 0.0, z, pitch, 0.0]), u_lo, u_hi)
    std = (u_hi - u_lo) / 4.0
    rng = np.random.default_rng(seed)

    psis, scores = [], []
    for _ in range(iterations):
        draws = np.clip(mean + std * rng.standard_normal((population - 1, 5)), u_lo, u_hi)
        draws = np.concatenate([mean[None], draws])
        drawn = [scoop_search_candidate(u) for u in draws]
        costs = np.array([_mean_cost(env, name, psi, seeds) for psi in drawn])
        psis += drawn
        scores += costs.tolist()
        order = np.argsort(costs, kind="stable")
        elite = draws[order[:elites]]
        mean, std = elite.mean(0), np.maximum(elite.std(0), 1e-3 * (u_hi - u_lo))
    order = np.argsort(scores, kind="stable")[:SCOOP_RESCORE_TOP]
    scored = [(scores[i], int(i)) for i in order]
    return _choose_and_verify(
        env, name, psis, scored, "cem", len(seeds), rescore_seeds, verify_seeds, bound
    )


def best_effort(find, *args, **kwargs) -> dict[str, Any]:
    """``find(*args, **kwargs)`` marked ``"meets_bound": True``; when no candidate meets
    the bound, a record of the failure instead (``"label": "none"``, ``"psi"`` and
    ``"cost"`` None, ``"meets_bound": False`` and the search's ``"error"``), so a failure
    is recorded, not hidden."""
    try:
        return dict(find(*args, **kwargs), meets_bound=True)
    except DemoSearchError as err:  # (any other error is a bug or a bad argument: it propagates)
        return {"label": "none", "psi": None, "cost": None, "meets_bound": False, "error": str(err)}
