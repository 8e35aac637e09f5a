"""Measurements over the environments: the demo-transfer grid and simulation speed.

Use :func:`transfer_grid` to execute each object's demonstration unchanged (the same
metric ``psi``) on every object, and :func:`bench_episodes` / :func:`bench_parallel`
for the speed figures that ``scripts/bench_sim.py`` reports. The scripts are thin
wrappers around these functions.
"""

from __future__ import annotations

import multiprocessing as mp
import threading
import time
from typing import Any

import numpy as np

from envs.errors import InvalidArgumentError

ENV_OF_TASK = {"pour": "sst/Pour-v1", "scoop": "sst/Scoop-v1"}


def make_env(task: str, **kwargs):
    """An unwrapped env of ``task`` (``"pour"`` or ``"scoop"``)."""
    import gymnasium as gym

    import envs.registration  # noqa: F401

    if task not in ENV_OF_TASK:
        raise InvalidArgumentError(f"unknown task {task!r}; use one of {sorted(ENV_OF_TASK)}")
    return gym.make(ENV_OF_TASK[task], **kwargs).unwrapped


def transfer_grid(task: str, *, names: list[str] | None = None, seed: int = 0, label: str = "left") -> dict[str, Any]:
    """Cost of each object's ``label`` demonstration executed unchanged on every object.

    Args:
        task: ``"pour"`` or ``"scoop"``.
        names: Objects (default: the whole catalogue; retired or other names that
            :func:`envs.get_object` builds are allowed). Those with a stored ``label``
            demonstration are the sources (rows); all of them are targets (columns).
        seed: Reset seed of every execution.
        label: Which demonstration of each source object.

    Returns:
        ``{"task", "label", "seed", "objects", "targets", "cost"}`` (``cost[i][j]``:
        source ``objects[i]``'s demo on ``targets[j]``), ``"diagonal_mean"``,
        ``"off_diagonal_mean"``, ``"off_diagonal_std"``, ``"off_diagonal_min"``,
        ``"off_diagonal_max"`` (over pairs of different objects), ``"anomalous"`` (the
        ``[source, target]`` pairs whose execution the env flagged anomalous, left out
        of those figures, which are None when no pair is left), ``"target"`` and
        ``"meets_target"`` (whether the off-diagonal mean is at least the target: a
        transfer task, where an unchanged demonstration fails on other shapes). The
        pouring target is 0.3; for scooping it is half of ``"leave_on_table_cost"``
        (the mean over runs of the cost the patty would have had, had it stayed where it
        started), also returned.
    """
    if isinstance(names, str):
        raise InvalidArgumentError(f"names must be a list of object names; got the string {names!r} (use [{names!r}])")
    env = make_env(task, **({"objects": list(names)} if names is not None else {}))
    try:
        targets = list(env.object_names)
        if len(targets) < 2:
            raise InvalidArgumentError(
                f"a transfer grid needs at least 2 objects (it measures other objects' demonstrations); got {targets}"
            )
        demos = {}
        for n in targets:
            matches = [d for d in env.demonstration_records(n) if d["label"] == label]
            if matches:
                demos[n] = matches[0]["psi"]
        sources = [n for n in targets if n in demos]
        if not sources:
            raise InvalidArgumentError(f"none of {targets} has a {label!r} demonstration")
        cost = np.zeros((len(sources), len(targets)))
        anomalous = np.zeros(cost.shape, bool)
        left = []
        for i, src in enumerate(sources):
            for j, dst in enumerate(targets):
                env.reset(seed=seed, options={"object": dst})
                info = env.execute_psi(demos[src])
                cost[i, j] = info["cost"]
                anomalous[i, j] = bool(info.get("anomaly"))
                if "cost_if_left" in info:
                    left.append(info["cost_if_left"])
    finally:
        env.close()
    # an execution the env flagged anomalous (a simulator failure) is reported, and left
    # out of the summary figures: its cost says nothing about the demonstration
    same = np.array([[s == t for t in targets] for s in sources])
    off = cost[~same & ~anomalous]
    out: dict[str, Any] = {
        "task": task,
        "label": label,
        "seed": seed,
        "objects": sources,
        "targets": targets,
        "cost": cost.round(4).tolist(),
        "anomalous": [[sources[i], targets[j]] for i, j in zip(*np.nonzero(anomalous))],
        "diagonal_mean": _or_none(np.mean, cost[same & ~anomalous]),
        **{
            f"off_diagonal_{k}": _or_none(f, off)
            for k, f in (("mean", np.mean), ("std", np.std), ("min", np.min), ("max", np.max))
        },
    }
    if task == "pour":
        out["target"] = 0.3
    if left:
        out["leave_on_table_cost"] = float(np.mean(left))
        out["target"] = 0.5 * out["leave_on_table_cost"]
    mean = out["off_diagonal_mean"]
    out["meets_target"] = None if mean is None else bool(mean >= out["target"])
    return out


def _or_none(statistic, values: np.ndarray) -> float | None:
    """``statistic(values)`` as a float, or None when no value is left (every execution
    of that kind was anomalous), which JSON can hold where NaN cannot."""
    return float(statistic(values)) if values.size else None


def _episode_plan(env, n: int, seed: int) -> list[tuple[str, np.ndarray, int]]:
    from envs.demos import load_demos

    stored = load_demos(env.task)
    names = [n for n in env.object_names if n in stored]  # objects that have a demo
    plan = []
    for k in range(n):
        name = names[k % len(names)]
        demo = env.demonstrations(name)[0]
        action = np.clip(env.psi_to_action(demo, name), -1.0, 1.0).astype(np.float32)
        plan.append((name, action, seed + k))
    return plan


def bench_episodes(task: str, episodes: int, *, seed: int = 0, warmup: bool = True) -> list[float]:
    """Wall seconds of each of ``episodes`` episodes (``reset`` + ``step``) in this process.

    Episodes cycle through the catalogue, each executing the object's first demonstration
    (through the normalised action). With ``warmup``, one untimed episode per object
    first fills the per-object caches (cavity lattice, mesh files).
    """
    env = make_env(task)
    try:
        if warmup:
            for name, action, s in _episode_plan(env, 12, seed):
                env.reset(seed=s, options={"object": name})
                env.step(action)
        times = []
        for name, action, s in _episode_plan(env, episodes, seed):
            t0 = time.perf_counter()
            env.reset(seed=s, options={"object": name})
            env.step(action)
            times.append(time.perf_counter() - t0)
    finally:
        env.close()
    return times


def _worker(task: str, episodes: int, seed: int, barrier, queue, index: int = 0) -> None:
    """One :func:`bench_parallel` worker: puts ``(index, "ok", seconds)``, ``(index,
    "error", message)``, or ``(index, "aborted", message)`` when another worker's failure
    broke the barrier."""
    env = None
    try:
        env = make_env(task)
        plan = _episode_plan(env, episodes, seed)
        for name, action, s in _episode_plan(env, 12, seed):
            env.reset(seed=s, options={"object": name})
            env.step(action)
        barrier.wait()
        t0 = time.perf_counter()
        for name, action, s in plan:
            env.reset(seed=s, options={"object": name})
            env.step(action)
        queue.put((index, "ok", time.perf_counter() - t0))
    except threading.BrokenBarrierError:
        queue.put((index, "aborted", "another worker failed before the timed episodes"))
    except BaseException as exc:  # (reported to the parent, which would otherwise wait for ever)
        queue.put((index, "error", f"{type(exc).__name__}: {exc}"))
        barrier.abort()  # (the other workers stop waiting at the barrier)
    finally:
        if env is not None:
            env.close()


def bench_parallel(
    task: str, episodes_per_worker: int, workers: int, *, seed: int = 0, timeout_s: float = 1800.0
) -> float:
    """Episodes per second of ``workers`` spawned processes running together.

    Each worker warms up, waits at a barrier, then times ``episodes_per_worker``
    episodes; the throughput is all episodes over the slowest worker's time.

    Raises:
        InvalidArgumentError: For an unknown ``task`` or a count below 1.
        RuntimeError: If a worker fails (its error is named), dies without a result
            (its exit code is named, within about a second), or gives no result within
            ``timeout_s``; the workers left are terminated.
    """
    if task not in ENV_OF_TASK:
        raise InvalidArgumentError(f"unknown task {task!r}; use one of {sorted(ENV_OF_TASK)}")
    for arg, value in (("episodes_per_worker", episodes_per_worker), ("workers", workers)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise InvalidArgumentError(f"{arg} must be an integer >= 1; got {value!r}")
    ctx = mp.get_context("spawn")
    barrier = ctx.Barrier(workers)
    queue = ctx.Queue()
    procs = [
        ctx.Process(target=_worker, args=(task, episodes_per_worker, seed + 1000 * w, barrier, queue, w))
        for w in range(workers)
    ]
    for p in procs:
        p.start()
    try:
        deadline = time.monotonic() + timeout_s
        results, reported = [], set()
        while len(results) < len(procs):
            try:
                w, kind, value = queue.get(timeout=min(1.0, max(deadline - time.monotonic(), 0.0)))
                results.append((kind, value))
                reported.add(w)
            except Exception as exc:  # (queue.Empty)
                # a worker killed (a segfault, the OOM killer) reports nothing: the others
                # would wait at the barrier, and this loop, until the timeout (one that
                # reported and then crashed on exit is not blamed)
                dead = [
                    (w, p.exitcode) for w, p in enumerate(procs) if w not in reported and p.exitcode not in (None, 0)
                ]
                if dead:
                    raise RuntimeError(
                        f"bench_parallel: worker {dead[0][0]} died without a result (exit code {dead[0][1]})"
                    ) from exc
                if time.monotonic() >= deadline:
                    raise RuntimeError(f"bench_parallel: no result from a worker within {timeout_s} s") from exc
                continue
            if results[-1][0] == "error":  # (the cause; the workers it released report "aborted")
                raise RuntimeError(f"bench_parallel: a worker failed: {results[-1][1]}")
    finally:
        for p in procs:
            p.join(timeout=5.0)
            if p.is_alive():
                p.terminate()
                p.join()
    if any(kind != "ok" for kind, _ in results):  # (only "aborted" left: its cause gave no message)
        raise RuntimeError(f"bench_parallel: the workers were aborted: {[m for k, m in results if k != 'ok']}")
    elapsed = [t for _, t in results]
    return workers * episodes_per_worker / max(elapsed)


def _rss_mb() -> float:
    """This process's resident memory, MB (Linux: read from /proc), after a garbage
    collection and, with glibc, ``malloc_trim(0)``: memory that is free but still held by
    the allocator (a 20 MB block came and went between measurements of pour's cycles)
    is not counted as growth."""
    import ctypes
    import gc
    import os

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # (not glibc)
        pass
    with open("/proc/self/statm") as f:
        pages = int(f.read().split()[1])
    return pages * os.sysconf("SC_PAGE_SIZE") / 2**20


def rss_growth_mb(task: str, cycles: int) -> float:
    """Resident-memory growth, MB, over ``cycles`` create/reset/close cycles (after one
    warm-up cycle)."""

    def cycle():
        env = make_env(task)
        env.reset(seed=0, options={"object": 0})
        env.close()

    cycle()
    before = _rss_mb()
    for _ in range(cycles):
        cycle()
    return _rss_mb() - before


def reset_rss_growth_mb(task: str, resets: int, *, warmup: int = 20) -> float:
    """Resident-memory growth, MB, over ``resets`` resets of one env (after ``warmup``
    resets), cycling through the catalogue's objects: what a long-lived worker, or a
    demonstration search that resets one env thousands of times, grows by."""
    env = make_env(task)
    try:
        n = len(env.objects)
        for i in range(warmup):
            env.reset(seed=i, options={"object": i % n})
        before = _rss_mb()
        for i in range(resets):
            env.reset(seed=warmup + i, options={"object": i % n})
        return _rss_mb() - before
    finally:
        env.close()
