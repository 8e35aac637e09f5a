"""The simulation runner: execute batches of one-step episodes, in parallel, with a cache.

Use this module for every simulation SST runs (data collection, evaluation,
experiments). A :class:`Job` names an environment by its Gymnasium id, an object, a
metric control ``psi`` and a seed; :meth:`Runner.run` returns one :class:`JobResult`
per job, in order.

- ``backend="local"``: a pool of spawned processes (never forked, since torch is
  loaded). Each worker keeps one environment, so one PyBullet client, per env id and
  kwargs, and reuses it across jobs and batches. A worker that crashes (segfault,
  ``os._exit``) or runs past ``job_timeout_s`` gives that job an error result and is
  replaced; the rest of the batch goes on. One found dead between jobs (killed, OOM)
  is replaced before it is given one.
- ``backend="ray"``: the same jobs as Ray tasks, on ``ray.init(address=...)`` or a
  local instance (the optional ``ray`` extra).
- With ``cache_dir``, every finished job is written atomically to
  ``cache_dir/<job key>.json`` and never run again, so an interrupted run resumes
  where it stopped. Error results are not cached, so they are retried.

The runner knows the environment only through the Gymnasium API and the env <-> library
contract: ``reset(seed=..., options={"object": ...})``, then ``step(action)`` with the
normalised action obtained from metric ``psi`` by the unwrapped env's public
``psi_to_action``, and ``info["cost"]``. It never imports ``envs`` or pybullet itself;
the worker imports :attr:`Job.env_module`, which registers the id.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import math
import multiprocessing as mp
import numbers
import os
import signal
import threading
import time
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from multiprocessing.connection import Connection, wait
from pathlib import Path
from typing import Any, Literal

from tqdm.auto import tqdm

from sst_torch.atomic import atomic_json_dump
from sst_torch.config_values import normalise_numbers
from sst_torch.errors import ConfigError, InputDataError

__all__ = ["ACTION_MAPPING", "Job", "JobResult", "Runner", "RunnerConfig", "execute_job"]

#: Name of the unwrapped env's public method that maps metric ``psi`` (6,) to the
#: normalised action in ``[-1, 1]^6``.
ACTION_MAPPING = "psi_to_action"
_CACHE_VERSION = 1


def _jsonable(value: Any, *, max_items: int = 256) -> Any:
    """A JSON-friendly copy of ``value`` (numpy and torch scalars and small arrays)."""
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v, max_items=max_items) for k, v in value.items()}
    if hasattr(value, "tolist") and hasattr(value, "size"):  # numpy arrays/scalars, tensors
        size = value.size if isinstance(value.size, int) else value.numel()
        return value.tolist() if size <= max_items else f"<array of {size} values>"
    if isinstance(value, (list, tuple)):
        if len(value) > max_items:
            return f"<sequence of {len(value)} values>"
        return [_jsonable(v, max_items=max_items) for v in value]
    return repr(value)


@dataclass(frozen=True)
class Job:
    """One execution: reset ``env_id`` on ``object`` with ``seed``, then step ``psi``.

    Attributes:
        env_id: The Gymnasium id, e.g. ``"sst/Pour-v1"``.
        object: The object's name or catalogue index, passed as
            ``reset(options={"object": object})``.
        psi: The metric control, 6 floats in the object frame.
        seed: The seed passed to ``reset``.
        env_kwargs: Keyword arguments of ``gymnasium.make`` (JSON values only, since
            they are part of the job key).
        env_module: The module the worker imports to register ``env_id``.
    """

    env_id: str
    object: str | int
    psi: tuple[float, ...]
    seed: int
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    env_module: str = "envs"

    def __post_init__(self) -> None:
        if isinstance(self.psi, (str, bytes)):
            raise InputDataError(f"psi must be 6 numbers, not text; got {self.psi!r}.")
        try:
            psi = tuple(float(v) for v in self.psi)
        except (TypeError, ValueError) as exc:
            raise InputDataError(
                f"psi must be 6 numbers (a flat sequence, e.g. tuple(tensor.tolist())); got {self.psi!r}."
            ) from exc
        if len(psi) != 6:
            raise InputDataError(f"psi must have 6 values (x1, y1, z1, x2, y2, z2); got {len(psi)}.")
        if not all(math.isfinite(v) for v in psi):
            raise InputDataError(f"psi must be finite; got {psi}.")
        if isinstance(self.seed, bool) or not isinstance(self.seed, numbers.Integral):
            raise TypeError(f"seed must be an int; got {type(self.seed).__name__}.")
        if self.seed < 0:
            raise InputDataError(f"seed={self.seed} must be >= 0 (Gymnasium's reset takes no negative seed).")
        if isinstance(self.object, bool) or not isinstance(self.object, (str, numbers.Integral)):
            raise InputDataError(f"object must be a catalogue name (str) or an index (int); got {self.object!r}.")
        # (numpy integers, e.g. from np.argmin, become ints: the key is JSON)
        object.__setattr__(self, "seed", int(self.seed))
        if not isinstance(self.object, str):
            object.__setattr__(self, "object", int(self.object))
        object.__setattr__(self, "psi", psi)
        object.__setattr__(self, "env_kwargs", dict(self.env_kwargs))
        try:
            json.dumps(self.env_kwargs, sort_keys=True)
        except TypeError as exc:
            raise InputDataError(
                f"env_kwargs must hold JSON values (they form the job key); got {self.env_kwargs!r}."
            ) from exc

    def to_dict(self) -> dict[str, Any]:
        """The job as plain JSON values."""
        return {
            "env_id": self.env_id,
            "object": self.object,
            "psi": list(self.psi),
            "seed": self.seed,
            "env_kwargs": dict(self.env_kwargs),
            "env_module": self.env_module,
        }

    @property
    def key(self) -> str:
        """A stable hash of everything that determines the result (the cache key)."""
        blob = json.dumps({"v": _CACHE_VERSION, **self.to_dict()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:40]


@dataclass(frozen=True)
class JobResult:
    """The result of one :class:`Job`.

    Attributes:
        key: The job's key.
        cost: ``info["cost"]`` of the step; NaN when the job failed.
        info: The step's ``info``, made JSON-friendly (large arrays summarised), plus
            ``"reset_info"`` with the reset's info.
        error: None on success; otherwise a description (exception and traceback, or
            how the worker died).
        cached: Whether the result came from the cache rather than a new simulation.
    """

    key: str
    cost: float
    info: dict[str, Any]
    error: str | None = None
    cached: bool = False

    @property
    def ok(self) -> bool:
        """Whether the job ran to the end of its step."""
        return self.error is None

    @property
    def anomaly(self) -> bool:
        """Whether the env flagged the step as anomalous (``info["anomaly"]``: a simulator
        failure, such as a body pushed through the table); False where not recorded."""
        return bool(self.info.get("anomaly", False))


def _env_key(job: Job) -> str:
    return json.dumps([job.env_module, job.env_id, job.env_kwargs], sort_keys=True)


def execute_job(job: Job, envs: dict[str, Any], on_ready: Callable[[], None] | None = None) -> dict[str, Any]:
    """Run one job in this process, reusing (and filling) the env cache ``envs``.

    ``on_ready`` is called once the env exists, before its reset: the local pool's
    ``job_timeout_s`` counts from there, so a worker's start-up (imports, the first
    ``gymnasium.make``) does not count against a job.

    Returns:
        ``{"cost", "info", "error"}``; an exception in the env becomes an error (and the
        env is closed and dropped, since its state is unknown).
    """
    ekey = _env_key(job)
    try:
        import gymnasium
        import numpy as np

        env = envs.get(ekey)
        if env is None:
            importlib.import_module(job.env_module)
            env = gymnasium.make(job.env_id, **job.env_kwargs)
            envs[ekey] = env
        if on_ready is not None:
            on_ready()
        _, reset_info = env.reset(seed=job.seed, options={"object": job.object})
        mapping = getattr(env.unwrapped, ACTION_MAPPING, None)
        if mapping is None:
            raise TypeError(
                f"{job.env_id} does not expose {ACTION_MAPPING}(psi) on its unwrapped env; "
                "the env <-> library contract needs a public metric-to-normalised mapping."
            )
        action = np.asarray(mapping(np.asarray(job.psi, dtype=np.float64)), dtype=np.float32)
        _, _, _, _, info = env.step(action)
        info = dict(info)
        cost = float(info["cost"])
        info["reset_info"] = reset_info
        return {"cost": cost, "info": _jsonable(info), "error": None}
    except Exception as exc:  # noqa: BLE001 - any env failure becomes an error result
        env = envs.pop(ekey, None)
        if env is not None:
            try:
                env.close()
            except Exception:  # noqa: BLE001
                pass
        return {
            "cost": float("nan"),
            "info": {},
            "error": f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}",
        }


def _worker_main(conn: Connection) -> None:
    """Worker loop: receive jobs, send results, until None or the pipe closes."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C
    envs: dict[str, Any] = {}
    try:
        while True:
            try:
                job = conn.recv()
            except (EOFError, OSError):
                break
            if job is None:
                break
            conn.send(execute_job(job, envs, on_ready=lambda: conn.send(_STARTED)))
    finally:
        for env in envs.values():
            try:
                env.close()
            except Exception:  # noqa: BLE001
                pass


#: What a local worker sends once its env is ready and the job's simulation starts.
_STARTED = "started"
#: The longest a local worker may take from receiving a job to :data:`_STARTED` (its
#: imports and first ``gymnasium.make``) when ``job_timeout_s`` is set.
STARTUP_LIMIT_S = 300.0

# Ray workers keep their envs here between tasks (one per worker process).
_RAY_ENVS: dict[str, Any] = {}


#: Exit status of a Ray worker whose job ran past ``job_timeout_s``.
_RAY_TIMEOUT_EXIT = 124


def _ray_execute(job: Job, timeout_s: float | None = None) -> dict[str, Any]:
    if timeout_s is None:
        return execute_job(job, _RAY_ENVS)
    # A simulation stuck in PyBullet's C code cannot be interrupted from Python: as in
    # the local pool, the job's process ends, and Ray replaces the worker.
    watchdog = threading.Timer(timeout_s, os._exit, args=(_RAY_TIMEOUT_EXIT,))
    watchdog.daemon = True
    try:
        return execute_job(job, _RAY_ENVS, on_ready=watchdog.start)
    finally:
        watchdog.cancel()


@dataclass(frozen=True)
class RunnerConfig:
    """Settings of :class:`Runner`.

    Attributes:
        backend: ``"local"`` (spawned process pool) or ``"ray"``.
        n_workers: Local worker processes; None means ``min(os.cpu_count(), jobs)``.
            Ignored by ``backend="ray"``, which uses the cluster's CPUs.
        cache_dir: Folder of the on-disk result cache; None disables caching. A result
            is stored under :attr:`Job.key`, a hash of the env id, env module, env
            kwargs, object, psi and seed: not of the env's code or physics. After a
            change to how an env simulates, bump its id's version (Gymnasium's
            convention, e.g. ``-v0`` to ``-v1``) or use a new folder, or cached costs
            of the old env are reused.
        progress: Show a tqdm progress bar.
        job_timeout_s: A local job whose simulation runs longer than this is killed
            and gets an error result; None means no limit. It counts from the moment the
            worker's env is ready, so a fresh worker's start-up (imports, building the
            env) does not count; that may take up to :data:`STARTUP_LIMIT_S` more.
            With ``backend="ray"`` the task ends its own worker process when the limit
            passes (Ray starts another), and the job's error names the limit; there the
            start-up has no limit.
        ray_address: Address for ``ray.init``; None starts (or joins) a local instance.
            Only with ``backend="ray"``.
    """

    backend: Literal["local", "ray"] = "local"
    n_workers: int | None = None
    cache_dir: str | None = None
    progress: bool = True
    job_timeout_s: float | None = None
    ray_address: str | None = None

    def __post_init__(self) -> None:
        normalise_numbers(self)
        if self.backend not in ("local", "ray"):
            raise ConfigError(f"backend={self.backend!r} is unknown; use 'local' or 'ray'.")
        if self.n_workers is not None and self.n_workers < 1:
            raise ConfigError(f"n_workers={self.n_workers} must be >= 1 (or None for the CPU count).")
        if self.job_timeout_s is not None and not self.job_timeout_s > 0:
            raise ConfigError(f"job_timeout_s={self.job_timeout_s} must be > 0 (or None).")
        if self.ray_address is not None and self.backend != "ray":
            raise ConfigError(
                f"ray_address={self.ray_address!r} needs backend='ray', but backend={self.backend!r}; "
                "pass backend='ray' to use that cluster, or ray_address=None to run locally."
            )


class _Worker:
    def __init__(self, ctx: Any) -> None:
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child,), daemon=True)
        self.proc.start()
        child.close()
        self.job: Job | None = None
        self.sent = 0.0  # when it was sent its job
        self.started: float | None = None  # when that job's env was ready (None: not yet)
        self.used = False  # whether it was ever sent a job

    def exit_status(self) -> str:
        """How the process ended, e.g. ``"exit code -9, SIGKILL"`` (a segfault is SIGSEGV)."""
        code = self.proc.exitcode
        if code is not None and code < 0:
            try:
                return f"exit code {code}, {signal.Signals(-code).name}"
            except ValueError:
                pass
        return f"exit code {code}"

    def stop(self, *, kill: bool = False) -> None:
        if not kill:
            try:
                self.conn.send(None)
            except (OSError, BrokenPipeError):
                pass
            self.proc.join(timeout=5)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5)
        self.conn.close()


class Runner:
    """Runs batches of :class:`Job`; a context manager that owns its worker processes.

    Example:
        >>> with Runner(RunnerConfig(cache_dir="runs/cache")) as runner:
        ...     results = runner.run([Job("sst/Pour-v1", "cup_tumbler", psi, seed=0)])

    Args:
        config: Settings; None means :class:`RunnerConfig` defaults.
    """

    def __init__(self, config: RunnerConfig | None = None) -> None:
        self.config = config if config is not None else RunnerConfig()
        self._workers: list[_Worker] = []
        self._ctx = mp.get_context("spawn")
        #: Number of simulations this runner executed (cache hits excluded).
        self.n_executed = 0

    def __enter__(self) -> Runner:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Stop the worker processes (safe to call twice)."""
        for w in self._workers:
            w.stop()
        self._workers = []

    # ------------------------------------------------------------------ cache
    def _cache_path(self, key: str) -> Path | None:
        return None if self.config.cache_dir is None else Path(self.config.cache_dir) / f"{key}.json"

    def _load_cached(self, key: str) -> JobResult | None:
        path = self._cache_path(key)
        if path is None or not path.exists():
            return None
        try:
            data = json.loads(path.read_text())
        except (OSError, ValueError):
            return None  # unreadable: run again
        if not isinstance(data, dict):
            return None  # wrong shape (a hand edit, another writer): run again
        cost, info, error = data.get("cost"), data.get("info"), data.get("error")
        if isinstance(cost, bool) or not isinstance(cost, (int, float)) or not isinstance(info, dict):
            return None  # NaN is fine: json writes and reads it as the bare token NaN
        if error is not None:
            return None  # error results are never cached but retried: not an entry of ours
        return JobResult(key=key, cost=float(cost), info=info, cached=True)

    def _store(self, job: Job, result: JobResult) -> None:
        path = self._cache_path(job.key)
        if path is not None and result.ok:
            atomic_json_dump(
                {"job": job.to_dict(), "cost": result.cost, "info": result.info}, path, strict=False
            )  # (NaN in an info reads back as NaN)

    # ------------------------------------------------------------------ run
    def run(self, jobs: Sequence[Job]) -> list[JobResult]:
        """Run ``jobs`` and return one result per job, in the same order.

        Jobs already in the cache are not run; identical jobs in one batch run once.
        """
        for j in jobs:
            if not isinstance(j, Job):
                raise TypeError(f"jobs must be Job instances; got {type(j).__name__}.")
        results: list[JobResult | None] = [None] * len(jobs)
        todo: dict[str, tuple[Job, list[int]]] = {}
        for i, job in enumerate(jobs):
            cached = self._load_cached(job.key)
            if cached is not None:
                results[i] = cached
            elif job.key in todo:
                todo[job.key][1].append(i)
            else:
                todo[job.key] = (job, [i])
        bar = tqdm(total=len(jobs), disable=not self.config.progress, desc="sims", leave=False)
        bar.update(len(jobs) - sum(len(v[1]) for v in todo.values()))

        def finish(job: Job, raw: dict[str, Any]) -> None:
            res = JobResult(key=job.key, cost=raw["cost"], info=raw["info"], error=raw["error"])
            self.n_executed += 1
            self._store(job, res)
            for i in todo[job.key][1]:
                results[i] = res
            bar.update(len(todo[job.key][1]))

        try:
            pending = [job for job, _ in todo.values()]
            if pending and self.config.backend == "ray":
                self._run_ray(pending, finish)
            elif pending:
                self._run_local(pending, finish)
        finally:
            bar.close()
        return [r for r in results if r is not None]

    def _run_local(self, jobs: list[Job], finish: Any) -> None:
        n = self.config.n_workers or min(os.cpu_count() or 1, len(jobs))
        while len(self._workers) < n:
            self._workers.append(_Worker(self._ctx))
        queue = list(reversed(jobs))
        busy: list[_Worker] = []
        idle = list(self._workers[:n])
        try:
            self._drain(queue, busy, idle, finish)
        except BaseException:
            # Interrupted (Ctrl-C, a failing cache write): a worker with a job still owes
            # its result, which the next batch would read as its own. Drop them.
            for w in [w for w in self._workers if w.job is not None]:
                w.stop(kill=True)
                self._workers.remove(w)
            raise

    def _drain(self, queue: list[Job], busy: list[_Worker], idle: list[_Worker], finish: Any) -> None:
        timeout = self.config.job_timeout_s
        while queue or busy:
            while queue and idle:
                w = idle.pop()
                job = queue.pop()
                was_used = w.used
                # (the job is set before it is sent: an interrupt right after the send
                # finds the worker owing a result, and the handler drops it)
                w.job, w.sent, w.started, w.used = job, time.monotonic(), None, True
                sent = w.proc.is_alive()
                if sent:
                    try:
                        w.conn.send(job)
                    except OSError:  # BrokenPipeError, ConnectionResetError: it died just now
                        sent = False
                if not sent and was_used:  # it died while idle (killed, OOM): a fresh one takes the job
                    idle.append(self._replace(w))
                    queue.append(job)
                    continue
                # Not sent to a fresh worker: it died at start, and the job gets a WorkerCrash below.
                busy.append(w)
            wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=1.0)
            for w in list(busy):
                job = w.job
                assert job is not None
                crashed: str | None = None
                raw = None
                try:
                    while raw is None and w.conn.poll():
                        raw = w.conn.recv()
                        if raw == _STARTED:  # its env is ready: the job's own time starts
                            w.started, raw = time.monotonic(), None
                except (EOFError, OSError):
                    w.proc.join(timeout=5)  # the pipe closes as it dies: wait for its exit code
                    crashed = f"the worker process closed its pipe ({w.exit_status()})"
                if raw is None and crashed is None:
                    now = time.monotonic()
                    if not w.proc.is_alive():
                        crashed = f"the worker process died ({w.exit_status()})"
                    elif timeout is not None and w.started is not None and now - w.started > timeout:
                        crashed = f"the job ran past job_timeout_s={timeout} and was killed"
                    elif timeout is not None and w.started is None and now - w.sent > STARTUP_LIMIT_S:
                        crashed = (
                            f"the worker's env was not ready within STARTUP_LIMIT_S={STARTUP_LIMIT_S} s "
                            "(its imports and gymnasium.make) and it was killed"
                        )
                    else:
                        continue
                busy.remove(w)
                w.job = None
                if crashed is not None:
                    w = self._replace(w)
                    raw = {"cost": float("nan"), "info": {}, "error": f"WorkerCrash: {crashed}"}
                idle.append(w)
                finish(job, raw)

    def _replace(self, w: _Worker) -> _Worker:
        """Kill ``w`` and put a fresh worker in its place in the pool."""
        w.stop(kill=True)
        self._workers.remove(w)
        fresh = _Worker(self._ctx)
        self._workers.append(fresh)
        return fresh

    def _run_ray(self, jobs: list[Job], finish: Any) -> None:
        try:
            import ray
        except ImportError as exc:
            raise ConfigError(
                "backend='ray' needs the ray extra: pip install 'sst-torch[ray]'."
            ) from exc
        if not ray.is_initialized():
            ray.init(address=self.config.ray_address, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(max_retries=0)(_ray_execute)
        timeout = self.config.job_timeout_s
        refs = {remote.remote(job, timeout): job for job in jobs}
        try:
            while refs:
                done, _ = ray.wait(list(refs), num_returns=1)
                for ref in done:
                    job = refs.pop(ref)
                    try:
                        raw = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - a dead Ray worker or task
                        error = f"{type(exc).__name__}: {exc}"
                        if timeout is not None:
                            error = (
                                f"the Ray worker running the job died: it crashed, or the job ran past "
                                f"job_timeout_s={timeout} and was ended. Ray says: {error}"
                            )
                        raw = {"cost": float("nan"), "info": {}, "error": error}
                    finish(job, raw)
        except BaseException:
            # interrupted (Ctrl-C) or a failed cache write: the jobs still queued or
            # running would hold the cluster's CPUs into the next batch (the local pool
            # stops its workers likewise); what finished is cached, so a rerun resumes
            for ref in refs:
                ray.cancel(ref, force=True)
            raise
