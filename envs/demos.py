"""Expert demonstrations stored with the package, as metric ``psi`` in the object frame.

Use :func:`load_demos` to read ``envs/data/<task>_demos.json`` (written by
``scripts/make_demos.py``): ``{object name: [{"label", "psi", "cost"}, ...]}``.
"""

from __future__ import annotations

import json
from functools import lru_cache
from importlib import resources
from typing import Any

import numpy as np

TASKS = ("pour", "scoop")


@lru_cache(maxsize=None)
def _read(task: str) -> dict[str, list[dict[str, Any]]]:
    if task not in TASKS:
        raise ValueError(f"unknown task {task!r}; use one of {TASKS}")
    path = resources.files("envs") / "data" / f"{task}_demos.json"
    if not path.is_file():
        return {}
    with path.open("r") as f:
        return json.load(f)["demos"]


def load_demos(task: str) -> dict[str, list[dict[str, Any]]]:
    """The stored demonstrations of ``task`` (``"pour"`` or ``"scoop"``), by object name."""
    return {k: [dict(d) for d in v] for k, v in _read(task).items()}


# ---------------------------------------------------------------------- the experts
#: Tilts tried by the pouring expert, degrees from upright, in order of preference.
POUR_TILTS_DEG = (120.0, 130.0, 140.0, 150.0)
#: Inward shifts of the pivot from the lip, m, in order of preference.
POUR_SHIFTS = (0.01, 0.02, 0.03, 0.04, 0.05)
#: Length of ``p2 - p1`` in the expert's ``psi``, m.
DIRECTION_LENGTH = 0.03


def pour_candidate(obj, side: str, tilt_deg: float, shift: float) -> np.ndarray:
    """The scripted pouring ``psi`` (`6`, cup frame) for one tilt and pivot shift.

    The pivot ``p1`` is on the rim, on the pouring side (``-x`` for ``"left"``, ``+x``
    for ``"right"``), moved ``shift`` towards the axis; ``p2 - p1`` is the direction
    that ends pointing down, so the cup ends tilted by ``tilt_deg`` towards that side.
    """
    if side not in ("left", "right"):
        raise ValueError(f"side must be 'left' or 'right'; got {side!r}")
    s = -1.0 if side == "left" else 1.0
    height = float(obj.bounds[1, 2])
    lip = 0.5 * float(obj.features.get("lip_diameter", obj.bounds[1, 0] - obj.bounds[0, 0]))
    a = np.deg2rad(tilt_deg)
    p1 = np.array([s * (lip - shift), 0.0, height])
    d = np.array([s * np.sin(a), 0.0, -np.cos(a)])
    return np.concatenate([p1, p1 + DIRECTION_LENGTH * d])


def find_pour_demo(env, name: str, side: str, *, seeds=(0, 1), bound: float = 0.1) -> dict[str, Any]:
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
    obj = env.get_object(name)
    tried = []
    for tilt in POUR_TILTS_DEG:
        for shift in POUR_SHIFTS:
            psi = pour_candidate(obj, side, tilt, shift)
            costs = []
            for i, seed in enumerate(seeds):
                env.reset(seed=seed, options={"object": name})
                costs.append(env.execute_psi(psi)["cost"])
                if costs[-1] > (bound / 2 if i == 0 else bound):
                    break
            tried.append((tilt, shift, costs))
            if len(costs) == len(seeds) and max(costs) <= bound and costs[0] <= bound / 2:
                return {"label": side, "psi": [float(x) for x in psi], "cost": float(max(costs))}
    raise ValueError(f"no scripted {side} pour of {name!r} costs at most {bound}: {tried}")


def write_json_atomic(path, payload: Any) -> None:
    """Write ``payload`` as JSON to ``path`` atomically (temp file, fsync, ``os.replace``)."""
    import os
    import tempfile

    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=folder, prefix=".tmp_", suffix=".json")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, indent=1, sort_keys=True)
            f.write("\n")
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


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


def _scoop_grid(env, name: str, seeds) -> tuple[float, tuple[float, float, float]]:
    """The grid candidate ``(x, z, pitch_deg)`` with the lowest worst-case cost over
    ``seeds``, and that cost; ties keep the earlier candidate."""
    best = None
    for x in SCOOP_X:
        for z in SCOOP_Z:
            for pitch in SCOOP_PITCH_DEG:
                psi = scoop_candidate(x, z, pitch)
                worst = 0.0
                for seed in seeds:
                    env.reset(seed=seed, options={"object": name})
                    worst = max(worst, env.execute_psi(psi)["cost"])
                    if best is not None and worst >= best[0]:
                        break
                if best is None or worst < best[0]:
                    best = (worst, (x, z, pitch))
    return best


def find_scoop_demo(env, name: str, *, seeds=(0, 1), bound: float = 0.05) -> dict[str, Any]:
    """The scripted scoop (from the left) with the lowest worst-case cost over ``seeds``.

    Every candidate of the grid :data:`SCOOP_X` x :data:`SCOOP_Z` x
    :data:`SCOOP_PITCH_DEG` is simulated on each seed; ties keep the earlier candidate.

    Raises:
        ValueError: If the best candidate costs more than ``bound`` on some seed.
    """
    worst, (x, z, pitch) = _scoop_grid(env, name, seeds)
    if worst > bound:
        raise ValueError(f"the best scripted scoop of {name!r} costs {worst:.3f} m > {bound} m")
    return {"label": "left", "psi": [float(v) for v in scoop_candidate(x, z, pitch)], "cost": float(worst)}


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
    seeds=(0, 1),
    bound: float = 0.05,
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
    scores each by its worst cost over ``seeds``, and refits the mean and standard
    deviation to the ``elites`` best. Budget: ``iterations * population * len(seeds)``
    simulated episodes plus the grid's. Every draw comes from ``np.random.default_rng(seed)``.

    With the fixed physics it finds nothing for ``spatula_thick``, ``spatula_short`` and
    ``spatula_mini`` (best about 0.33 m, also with 16 iterations of 64): the thick head's
    6 mm, 40-degree bevel (the heads that pass are at most 4 mm and 30 degrees) kicks the
    patty forwards on first contact instead of sliding under it, and the 65 and 60 mm heads, shorter than the 80 mm patty, carry it
    overhanging the tip, so it slides off when the sweep stops at the start of stage 2.

    Returns:
        ``{"label": "left", "psi", "cost": worst cost over seeds, "method": "cem"}``.

    Raises:
        ValueError: If the best candidate found costs more than ``bound`` on some seed.
    """
    lo, hi = env.psi_bounds(name)
    t = SCOOP_SEARCH_TILT_DEG
    u_lo = np.array([lo[0], lo[1], max(lo[2], SCOOP_SEARCH_Z[0]), -t, -t])
    u_hi = np.array([hi[0], hi[1], min(hi[2], SCOOP_SEARCH_Z[1]), t, t])
    _, (x, z, pitch) = _scoop_grid(env, name, seeds)
    mean = np.clip(np.array([x, 0.0, z, pitch, 0.0]), u_lo, u_hi)
    std = (u_hi - u_lo) / 4.0
    rng = np.random.default_rng(seed)

    def score(u: np.ndarray) -> float:
        psi = scoop_search_candidate(u)
        worst = 0.0
        for s in seeds:
            env.reset(seed=s, options={"object": name})
            worst = max(worst, env.execute_psi(psi)["cost"])
        return worst

    best = (np.inf, mean)
    for _ in range(iterations):
        draws = np.clip(mean + std * rng.standard_normal((population - 1, 5)), u_lo, u_hi)
        draws = np.concatenate([mean[None], draws])
        costs = np.array([score(u) for u in draws])
        order = np.argsort(costs, kind="stable")
        if costs[order[0]] < best[0]:
            best = (float(costs[order[0]]), draws[order[0]])
        elite = draws[order[:elites]]
        mean, std = elite.mean(0), np.maximum(elite.std(0), 1e-3 * (u_hi - u_lo))
    if best[0] > bound:
        raise ValueError(
            f"the cross-entropy search found no scoop of {name!r} within {bound} m "
            f"(best {best[0]:.3f} m at u={np.round(best[1], 4).tolist()})"
        )
    psi = scoop_search_candidate(best[1])
    return {"label": "left", "psi": [float(v) for v in psi], "cost": best[0], "method": "cem"}


def best_effort(find, *args, **kwargs) -> dict[str, Any]:
    """``find(*args, **kwargs)``; when no candidate meets the bound, the best one found,
    marked ``"meets_bound": False`` (so a failure is recorded, not hidden)."""
    try:
        return dict(find(*args, **kwargs), meets_bound=True)
    except ValueError as err:
        return {"label": "none", "psi": None, "cost": None, "meets_bound": False, "error": str(err)}
