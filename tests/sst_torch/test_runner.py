"""Tests of :mod:`sst_torch.runner` with a real (toy) Gymnasium env in spawned workers."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

import sst_toy_env  # noqa: E402
from sst_toy_env import ENV_ID, targets, toy_cost  # noqa: E402

from sst_torch.atomic import atomic_json_dump  # noqa: E402
from sst_torch.errors import ConfigError, InputDataError  # noqa: E402
from sst_torch.runner import Job, Runner, RunnerConfig  # noqa: E402

MODULE = "sst_toy_env"


def make_jobs(n: int, **env_kwargs: object) -> list[Job]:
    names = list(sst_toy_env.OBJECTS)
    jobs = []
    for i in range(n):
        name = names[i % len(names)]
        psi = targets(name)[i % 2] + 0.01 * (i // 2)
        jobs.append(Job(ENV_ID, name, tuple(psi), seed=i, env_kwargs=env_kwargs, env_module=MODULE))
    return jobs


def read_log(path: Path) -> list[dict]:
    return [json.loads(x) for x in path.read_text().splitlines()] if path.exists() else []


def test_results_in_order_and_one_env_per_worker(tmp_path: Path) -> None:
    log = tmp_path / "log.jsonl"
    jobs = make_jobs(10, log_path=str(log))
    with Runner(RunnerConfig(n_workers=2, progress=False)) as runner:
        results = runner.run(jobs)
        again = runner.run(jobs[:4])  # same workers, same envs
    assert [r.key for r in results] == [j.key for j in jobs]
    for job, res in zip(jobs, results):
        assert res.ok and not res.cached
        assert res.cost == pytest.approx(toy_cost(job.object, job.psi), abs=1e-5)
        assert res.info["name"] == job.object
        assert res.info["reset_info"]["name"] == job.object
    assert [r.cost for r in again] == [r.cost for r in results[:4]]
    instances = {e["instance"] for e in read_log(log)}
    assert len(read_log(log)) == 14
    assert len(instances) <= 2  # one env (one client) per worker, reused across jobs


def test_crashing_worker_gives_error_result_only_for_its_job(tmp_path: Path) -> None:
    jobs = make_jobs(6, crash_above_x=0.0)
    crashing = [j.psi[0] > 0 for j in jobs]
    assert any(crashing) and not all(crashing)
    with Runner(RunnerConfig(n_workers=2, progress=False)) as runner:
        results = runner.run(jobs)
        after = runner.run(make_jobs(2))  # the pool still works
    for job, res, crash in zip(jobs, results, crashing):
        if crash:
            assert not res.ok and "WorkerCrash" in res.error
            assert "exit code 3" in res.error  # the toy env's os._exit(3): tells a segfault from a kill
            assert res.cost != res.cost  # NaN
        else:
            assert res.ok and res.cost == pytest.approx(toy_cost(job.object, job.psi), abs=1e-5)
    assert all(r.ok for r in after)


def test_worker_killed_while_idle_is_replaced_and_no_job_lost(tmp_path: Path) -> None:
    log = tmp_path / "log.jsonl"
    jobs = make_jobs(6, log_path=str(log))
    with Runner(RunnerConfig(n_workers=2, progress=False)) as runner:
        runner.run(make_jobs(2))
        victim = runner._workers[0].proc
        os.kill(victim.pid, signal.SIGKILL)  # dies while idle (OOM killer, a user's kill)
        victim.join(timeout=30)
        assert victim.exitcode == -signal.SIGKILL
        results = runner.run(jobs)
        again = runner.run(make_jobs(2))  # the pool stays usable
        assert victim not in [w.proc for w in runner._workers]
    assert all(r.ok for r in results + again)
    for job, res in zip(jobs, results):
        assert res.cost == pytest.approx(toy_cost(job.object, job.psi), abs=1e-5)
    assert sorted(e["seed"] for e in read_log(log)) == [j.seed for j in jobs]  # each ran exactly once


def test_env_exception_and_timeout_become_error_results(tmp_path: Path) -> None:
    jobs = make_jobs(4, raise_above_x=0.0)
    slow = make_jobs(1, sleep_s=30.0)
    # 2 s is less than a fresh worker's start-up (spawn, imports, gymnasium.make): the
    # limit counts from when its env is ready, so the fast jobs of fresh workers pass
    with Runner(RunnerConfig(n_workers=2, progress=False, job_timeout_s=2.0)) as runner:
        results = runner.run(jobs)
        timed_out = runner.run(slow)
        again = runner.run(make_jobs(2))  # the killed worker's fresh replacement, and the other
        slow_to_build = runner.run(make_jobs(2, build_s=3.0))  # building the env is not the job's time
    assert all(r.ok for r in again + slow_to_build), [r.error for r in again + slow_to_build]
    for job, res in zip(jobs, results):
        if job.psi[0] > 0:
            assert "simulated failure" in res.error
        else:
            assert res.ok
    assert not timed_out[0].ok and "job_timeout_s" in timed_out[0].error


def test_cache_skips_finished_jobs_but_retries_errors(tmp_path: Path) -> None:
    cache = tmp_path / "cache"
    log = tmp_path / "log.jsonl"
    jobs = make_jobs(4, log_path=str(log), raise_above_x=0.0)
    cfg = RunnerConfig(n_workers=1, progress=False, cache_dir=str(cache))
    with Runner(cfg) as runner:
        first = runner.run(jobs + jobs[:1])  # a duplicate runs once
    n_ok = sum(r.ok for r in first[:4])
    assert len(read_log(log)) == n_ok and first[4] == first[0]
    with Runner(cfg) as runner:
        second = runner.run(jobs)
        assert runner.n_executed == 4 - n_ok  # only the errors ran again
    for a, b in zip(first, second):
        assert b.cached == a.ok
        if a.ok:
            assert a.cost == b.cost
    assert len(list(cache.glob("*.json"))) == n_ok
    assert not list(cache.glob(".*.tmp"))


_BAD_CACHE_ENTRIES = [
    "[]",
    "{}",
    "null",
    '{"cost": null, "info": {}}',
    '{"cost": "0.5", "info": {}}',
    '{"cost": true, "info": {}}',
    '{"cost": 0.5, "info": []}',
    '{"cost": 0.5, "info": {}, "error": 1}',
    '{"cost": 0.5, "info": {}, "error": "boom"}',  # error results are retried, never cached
]


@pytest.mark.parametrize("content", _BAD_CACHE_ENTRIES)
def test_cache_entry_of_wrong_shape_is_run_again_and_replaced(tmp_path: Path, content: str) -> None:
    cache = tmp_path / "cache"
    cache.mkdir()
    job = make_jobs(1)[0]
    (cache / f"{job.key}.json").write_text(content)
    with Runner(RunnerConfig(n_workers=1, progress=False, cache_dir=str(cache))) as runner:
        (res,) = runner.run([job])
        assert runner.n_executed == 1
    assert res.ok and not res.cached
    assert res.cost == pytest.approx(toy_cost(job.object, job.psi), abs=1e-5)
    assert json.loads((cache / f"{job.key}.json").read_text())["cost"] == res.cost  # overwritten


def test_cache_entry_with_nan_cost_is_a_hit(tmp_path: Path) -> None:
    # A finished job may report a NaN cost; json stores it as the bare token NaN.
    cache = tmp_path / "cache"
    job = make_jobs(1)[0]
    entry = {"job": job.to_dict(), "cost": float("nan"), "info": {"name": job.object}}
    atomic_json_dump(entry, cache / f"{job.key}.json", strict=False)  # (as the runner writes it)
    with Runner(RunnerConfig(n_workers=1, progress=False, cache_dir=str(cache))) as runner:
        (res,) = runner.run([job])
        assert runner.n_executed == 0
    assert res.ok and res.cached and res.cost != res.cost and res.info == {"name": job.object}


def fail_first_store(runner: Runner) -> None:
    """Make the next cache write of ``runner`` raise OSError("disk full"), and only that one."""
    store = runner._store

    def failing_store(job: Job, result: object) -> None:
        runner._store = store
        raise OSError("disk full")

    runner._store = failing_store


def test_interrupted_batch_leaves_no_stale_result_for_the_next(tmp_path: Path) -> None:
    # A batch that raises midway (here: the cache write of its first result fails)
    # leaves a worker still owing a result; the next batch must not read it as its own.
    jobs = make_jobs(2, sleep_s=0.5)
    fresh = make_jobs(6)[5]
    with Runner(RunnerConfig(n_workers=2, progress=False, cache_dir=str(tmp_path / "cache"))) as runner:
        fail_first_store(runner)
        with pytest.raises(OSError, match="disk full"):
            runner.run(jobs)
        (res,) = runner.run([fresh])
    assert res.ok and res.cost == pytest.approx(toy_cost(fresh.object, fresh.psi), abs=1e-5)
    for path in (tmp_path / "cache").glob("*.json"):  # nothing cached under another job's key
        entry = json.loads(path.read_text())
        assert entry["cost"] == pytest.approx(toy_cost(entry["job"]["object"], entry["job"]["psi"]), abs=1e-5)


_KILL_SCRIPT = """
import sys
sys.path.insert(0, {here!r})
from test_runner import make_jobs
from sst_torch.runner import Runner, RunnerConfig
jobs = make_jobs(12, log_path={log!r}, sleep_s=0.4)
with Runner(RunnerConfig(n_workers=2, progress=False, cache_dir={cache!r})) as r:
    r.run(jobs)
"""


def test_kill_midway_and_resume_runs_no_finished_sim_twice(tmp_path: Path) -> None:
    cache, log = tmp_path / "cache", tmp_path / "log.jsonl"
    code = _KILL_SCRIPT.format(here=str(HERE), log=str(log), cache=str(cache))
    proc = subprocess.Popen([sys.executable, "-c", code], start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while len(list(cache.glob("*.json"))) < 4:
            assert proc.poll() is None, "the run ended before it could be killed"
            assert time.monotonic() < deadline, "no progress"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGKILL)  # the parent and its workers, at once
    finally:
        proc.wait()
    finished = {p.stem for p in cache.glob("*.json")}
    ran_before = len(read_log(log))
    assert 4 <= len(finished) < 12

    jobs = make_jobs(12, log_path=str(log), sleep_s=0.4)
    with Runner(RunnerConfig(n_workers=2, progress=False, cache_dir=str(cache))) as runner:
        results = runner.run(jobs)
        executed = runner.n_executed
    assert len(results) == 12 and all(r.ok for r in results)  # none lost
    assert {r.key for r in results if r.cached} == finished  # all finished ones reused
    assert executed == 12 - len(finished)  # no finished sim ran again
    assert len(read_log(log)) - ran_before == 12 - len(finished)
    for job, res in zip(jobs, results):
        assert res.cost == pytest.approx(toy_cost(job.object, job.psi), abs=1e-5)


def test_ray_backend_runs_the_same_jobs(tmp_path: Path) -> None:
    ray = pytest.importorskip("ray")
    jobs = make_jobs(4)
    os.environ["PYTHONPATH"] = os.pathsep.join([str(HERE), os.environ.get("PYTHONPATH", "")])
    try:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
        runner = Runner(RunnerConfig(backend="ray", progress=False))
        results = runner.run(jobs + make_jobs(2, crash_above_x=0.0)[1:2])
        # job_timeout_s holds under Ray too (it was ignored): the slow job's worker ends,
        # the others finish, and the batch does not wait out the 30 s simulation
        limited = Runner(RunnerConfig(backend="ray", progress=False, job_timeout_s=3.0))
        start = time.monotonic()
        timed = limited.run(make_jobs(1, sleep_s=30.0) + jobs[:2])
        elapsed = time.monotonic() - start
        # A batch that raises midway (the cache write of its first result fails) cancels
        # its running and queued jobs: the next batch gets both CPUs at once instead of
        # waiting behind two 30 s simulations nobody will read
        cached = Runner(RunnerConfig(backend="ray", progress=False, cache_dir=str(tmp_path / "cache")))
        fail_first_store(cached)
        with pytest.raises(OSError, match="disk full"):
            cached.run(make_jobs(1) + make_jobs(3, sleep_s=30.0)[1:])
        start = time.monotonic()
        after = cached.run(jobs[2:])
        after_s = time.monotonic() - start
    finally:
        ray.shutdown()
    for job, res in zip(jobs, results):
        assert res.ok and res.cost == pytest.approx(toy_cost(job.object, job.psi), abs=1e-5)
    assert not results[-1].ok
    assert not timed[0].ok and "job_timeout_s=3.0" in timed[0].error and elapsed < 25
    assert [r.cost for r in timed[1:]] == [r.cost for r in results[:2]]
    assert [r.cost for r in after] == [r.cost for r in results[2:4]] and after_s < 20


def test_ray_backend_runs_a_user_mesh_job(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A job whose env kwargs carry a mesh spec (a user's file, by path and hash) gives
    the same result on a Ray worker as in the local pool."""
    ray = pytest.importorskip("ray")
    import trimesh

    from envs.objects import mesh_spec

    monkeypatch.setenv("SST_CACHE_DIR", str(tmp_path / "sst_cache"))  # (the decomposition; the workers inherit it)
    outline = np.array([[0, 0], [35, 0], [35, 90], [31, 90], [31, 6], [0, 6]], dtype=float)  # (a plain cup, in mm)
    path = tmp_path / "my_cup.stl"
    trimesh.creation.revolve(outline, sections=32).export(path)
    spec = mesh_spec(path, scale=0.001)
    job = Job("sst/Pour-v1", spec["name"], (0.0, 0.0, 0.09, -0.026, 0.0, 0.105), seed=0,
              env_kwargs={"objects": [spec]})
    with Runner(RunnerConfig(n_workers=1, progress=False)) as local:
        expected = local.run([job])[0]
    try:
        ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
        (got,) = Runner(RunnerConfig(backend="ray", progress=False)).run([job])
    finally:
        ray.shutdown()
    assert expected.ok and not expected.anomaly and expected.cost <= 0.2  # (it pours, as a catalogue cup does)
    assert got.ok and got.cost == expected.cost and got.info == expected.info


def test_bad_jobs_and_settings_raise() -> None:
    with pytest.raises(InputDataError, match="6 values"):
        Job(ENV_ID, "cup_a", (0.0,) * 5, seed=0)
    with pytest.raises(InputDataError, match="finite"):
        Job(ENV_ID, "cup_a", (float("nan"),) * 6, seed=0)
    with pytest.raises(InputDataError, match="JSON"):
        Job(ENV_ID, "cup_a", (0.0,) * 6, seed=0, env_kwargs={"x": object()})
    with pytest.raises(ConfigError, match="backend"):
        RunnerConfig(backend="dask")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="n_workers"):
        RunnerConfig(n_workers=0)
    with pytest.raises(ConfigError, match=r"ray_address='10\.0\.0\.1:6379'.*backend='local'"):
        RunnerConfig(backend="local", ray_address="10.0.0.1:6379")
    assert RunnerConfig(backend="ray", ray_address="10.0.0.1:6379").ray_address == "10.0.0.1:6379"
    a = Job(ENV_ID, "cup_a", (0.0,) * 6, seed=0)
    assert a.key == Job(ENV_ID, "cup_a", [0] * 6, seed=0).key != Job(ENV_ID, "cup_a", (0.0,) * 6, seed=1).key
    # numpy integers (np.argmin, an index array) are taken as ints; their key is JSON
    b = Job(ENV_ID, np.int64(1), np.zeros(6), seed=np.int64(3))
    assert b.key == Job(ENV_ID, 1, (0.0,) * 6, seed=3).key and type(b.object) is int and type(b.seed) is int
    for kwargs, message in (
        ({"psi": "123456"}, "psi must be 6 numbers, not text"),  # (was read as the digits 1..6)
        ({"psi": torch.zeros(2, 6)}, r"psi must be 6 numbers \(a flat sequence"),  # (a bare ValueError)
        ({"seed": -1}, r"seed=-1 must be >= 0"),  # (every run failed, and was never cached)
        ({"object": 1.5}, r"object must be a catalogue name \(str\) or an index \(int\); got 1.5"),
        ({"object": True}, "object must be a catalogue name"),
    ):
        with pytest.raises(InputDataError, match=message):
            Job(**{"env_id": ENV_ID, "object": "cup_a", "psi": (0.0,) * 6, "seed": 0, **kwargs})
