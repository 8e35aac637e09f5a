"""Tests of :mod:`envs.demos`: the stored demonstrations and the experts' arguments (real envs)."""

from __future__ import annotations

import math

import pytest

from envs.demos import (
    best_effort,
    execution_cost,
    find_pour_demo,
    load_demos,
    search_scoop_demo,
    search_seeds,
    summarise_costs,
    verify_scoop,
)
from envs.errors import InvalidArgumentError
from envs.pour import PourEnv
from envs.scoop import ScoopEnv


def test_load_demos_returns_a_copy_the_caller_may_edit():
    first = load_demos("pour")
    name = next(iter(first))
    stored = list(first[name][0]["psi"])
    first[name][0]["psi"][0] = 99.0  # (used to change the cached records for the whole process)
    assert load_demos("pour")[name][0]["psi"] == stored
    env = PourEnv(num_points=16)
    assert env.demonstrations(name)[0].tolist() == stored
    env.close()


def test_bad_expert_arguments_are_named_not_recorded_as_failed_searches():
    pour, scoop = PourEnv(num_points=16), ScoopEnv(num_points=16)
    try:
        with pytest.raises(InvalidArgumentError, match=r"seeds must be a non-empty sequence of integer reset seeds >= 0, e.g. \(0, 1\); got \(\)"):
            find_pour_demo(pour, "cup_tumbler", "left", seeds=())
        with pytest.raises(InvalidArgumentError, match=r"seeds must be .*; got \[0.5\]"):
            verify_scoop(scoop, "spatula_pancake", [0.0] * 6, seeds=[0.5])
        with pytest.raises(InvalidArgumentError, match=r"verify_seeds must be .*; got \(-1,\)"):
            search_scoop_demo(scoop, "spatula_pancake", verify_seeds=(-1,))
        for kwargs, message in (
            ({"elites": 0}, "elites must be an integer >= 1; got 0"),
            ({"population": 1}, "population must be an integer >= 2; got 1"),
            ({"iterations": 0}, "iterations must be an integer >= 1; got 0"),
            ({"population": 4, "elites": 5}, "elites=5 must be at most population=4"),
        ):
            with pytest.raises(InvalidArgumentError, match=message):
                search_scoop_demo(scoop, "spatula_pancake", **kwargs)
        # best_effort records a search that found nothing, not a bad argument (it used to catch any ValueError)
        with pytest.raises(InvalidArgumentError, match="side must be 'left' or 'right'; got 'up'"):
            best_effort(find_pour_demo, pour, "cup_tumbler", "up")
    finally:
        pour.close()
        scoop.close()


def test_search_seeds_name_every_seed_a_stored_demo_was_chosen_or_verified_on() -> None:
    # pour entries were verified on the file's two seeds; demo_robustness.py warns on them
    assert search_seeds("pour") == {0, 1}
    assert search_seeds("pour", {"verify_seeds": [7]}) == {0, 1, 7}
    # scoops were chosen on 0-9, re-scored on 10-29 and verified on 1000-1019
    assert search_seeds("scoop") == set(range(30)) | set(range(1000, 1020))


def test_an_anomalous_execution_counts_as_failed() -> None:
    # a simulator failure's cost says nothing about the control: never a success
    assert execution_cost({"cost": 0.01, "anomaly": True}) == math.inf
    assert execution_cost({"cost": 0.01, "anomaly": False}) == 0.01
    summary = summarise_costs([0.01, math.inf, 0.2], bound=0.05)
    assert summary == {"mean_cost": pytest.approx(0.105), "worst_cost": 0.2,
                       "success_rate": pytest.approx(1 / 3), "anomalous": 1}
    assert summarise_costs([math.inf], bound=0.05) == {
        "mean_cost": None, "worst_cost": None, "success_rate": 0.0, "anomalous": 1}


def test_a_scoop_search_whose_every_execution_is_anomalous_raises_a_named_error(monkeypatch) -> None:
    # every execution flagged, by the env's own check: no speed is below a negative bound
    import envs.demos as demos
    import envs.scoop

    monkeypatch.setattr(envs.scoop, "PLAUSIBLE_SPEED", -1.0)
    env = ScoopEnv()
    try:
        stored = load_demos("scoop")
        name = next(iter(stored))
        psi = stored[name][0]["psi"]
        psis = [demos.scoop_candidate(*demos.SCOOP_GRID[0]), psi]
        env.reset(seed=0, options={"object": name})
        assert env.execute_psi(psi)["anomaly_reason"] == "patty faster than -1 m/s"
        with pytest.raises(demos.DemoSearchError, match=rf"every one of the 2 candidates for {name!r} had an execution"):
            demos._top_candidates(env, name, psis, seeds=(0,), top=1)
        # the rescoring and choice: the finite selection scores do not hide anomalous re-scorings
        with pytest.raises(demos.DemoSearchError, match=rf"each of the best 2 scoops of {name!r} found by grid"):
            demos._choose_and_verify(env, name, psis, [(0.01, 0), (0.02, 1)], "grid", 1, (1,), (2,), 0.05)
        # a verification whose runs are all anomalous fails, with no mean cost
        check = verify_scoop(env, name, psi, seeds=(3, 4))
        assert check["success_rate"] == 0.0 and check["anomalous"] == 2 and check["mean_cost"] is None
    finally:
        env.close()
