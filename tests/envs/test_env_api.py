"""Gymnasium conventions, tested once for every registered SST environment."""

from __future__ import annotations

import functools
import pickle
import warnings

import gymnasium as gym
import numpy as np
import pybullet
import pytest
from gymnasium.utils.env_checker import check_env

from envs.errors import InvalidActionError, UnknownObjectError
from envs.registration import ENV_IDS
from envs.sim.experiments import reset_rss_growth_mb, rss_growth_mb

M = 32


def make(env_id, **kwargs):
    return gym.make(env_id, num_points=M, **kwargs)


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_check_env_passes_without_warnings(env_id):
    env = make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    env.close()
    assert [str(w.message) for w in caught] == []


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_gives_same_cost(env_id):
    costs, clouds = [], []
    for _ in range(2):
        env = make(env_id)
        obs, _ = env.reset(seed=3, options={"object": 1})
        action = np.full(6, 0.1, dtype=np.float32)
        _, reward, terminated, truncated, info = env.step(action)
        assert terminated and not truncated and reward == -info["cost"]
        costs.append(info["cost"])
        clouds.append(obs)
        env.close()
    assert costs[0] == costs[1]
    np.testing.assert_array_equal(clouds[0], clouds[1])


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_close_releases_the_client_and_is_idempotent(env_id):
    env = make(env_id)
    env.reset(seed=0)
    world = env.unwrapped._world
    client_id = world.client._client  # the PyBullet physicsClientId of this env's world
    assert pybullet.getConnectionInfo(physicsClientId=client_id)["isConnected"] == 1
    env.close()
    assert env.unwrapped._world is None and world.client is None
    assert pybullet.getConnectionInfo(physicsClientId=client_id)["isConnected"] == 0
    env.close()  # a second close is a no-op and does not raise
    assert env.unwrapped._world is None


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_pickle_round_trip(env_id):
    env = make(env_id).unwrapped
    env.reset(seed=0, options={"object": 0})
    clone = pickle.loads(pickle.dumps(env))
    obs_a, _ = env.reset(seed=5, options={"object": 2})
    obs_b, _ = clone.reset(seed=5, options={"object": 2})
    np.testing.assert_array_equal(obs_a, obs_b)
    a = np.zeros(6, dtype=np.float32)
    assert env.step(a)[4]["cost"] == clone.step(a)[4]["cost"]
    env.close()
    clone.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("mode", ["SAME_STEP", "DISABLED"])
def test_async_vector_env_with_spawn(env_id, mode):
    fn = functools.partial(gym.make, f"envs.registration:{env_id}", num_points=M)
    vec = gym.vector.AsyncVectorEnv(
        [fn, fn], context="spawn", autoreset_mode=getattr(gym.vector.AutoresetMode, mode)
    )
    try:
        obs, infos = vec.reset(seed=[0, 1], options={"object": 0})
        assert obs.shape == (2, M, 3)
        _, rewards, terminated, _, infos = vec.step(np.zeros((2, 6), dtype=np.float32))
        assert terminated.all()
        step_info = infos["final_info"] if mode == "SAME_STEP" else infos  # SAME_STEP resets
        np.testing.assert_allclose(rewards, -step_info["cost"])
    finally:
        vec.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_bad_actions_raise_clear_errors(env_id):
    env = make(env_id)
    env.reset(seed=0)
    with pytest.raises(InvalidActionError, match="NaN"):
        env.step(np.array([np.nan, 0, 0, 0, 0, 0], dtype=np.float32))
    with pytest.raises(InvalidActionError, match="outside the action space"):
        env.step(np.array([1.5, 0, 0, 0, 0, 0], dtype=np.float32))
    with pytest.raises(InvalidActionError, match="shape"):
        env.step(np.zeros(5, dtype=np.float32))
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_unknown_object_lists_valid_names(env_id):
    env = make(env_id)
    names = env.unwrapped.object_names
    with pytest.raises(UnknownObjectError) as err:
        env.reset(seed=0, options={"object": "no_such_thing"})
    assert all(n in str(err.value) for n in names)
    with pytest.raises(KeyError, match=rf"object index {len(names)} is out of range; use 0..{len(names) - 1} or a name"):
        env.reset(seed=0, options={"object": len(names)})
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_partial_observation_is_m_points_in_object_frame(env_id):
    env = make(env_id, observation_mode="partial")
    obs, info = env.reset(seed=0, options={"object": 0})
    assert obs.shape == (M, 3) and obs.dtype == np.float32
    lo, hi = env.unwrapped.get_object(info["object"]).bounds
    assert np.all(obs >= lo - 0.005) and np.all(obs <= hi + 0.005)
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_rgb_array_render(env_id):
    env = make(env_id, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    view = env.unwrapped.view
    assert frame.shape == (view.height, view.width, 3) and frame.dtype == np.uint8
    # A rendered scene, not a blank frame: at least the background, the table and one
    # more body (the carried object or the task's props) show as distinct colours.
    assert frame.std() > 0 and len(np.unique(frame.reshape(-1, 3), axis=0)) >= 3
    # execute_psi's frames come one per control step, so they play back at the control rate
    u = env.unwrapped
    control_hz = 240 / u.physics.control_substeps
    assert env.metadata["render_fps"] == control_hz == {"pour": 30, "scoop": 20}[u.task]
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_action_psi_mapping_round_trip(env_id):
    env = make(env_id).unwrapped
    env.reset(seed=0, options={"object": 0})
    a = np.random.default_rng(0).uniform(-1, 1, (5, 6))
    np.testing.assert_allclose(env.psi_to_action(env.action_to_psi(a)), a, atol=1e-12)
    lo, hi = env.psi_low, env.psi_high
    np.testing.assert_allclose(env.action_to_psi(-np.ones(6)), lo)
    np.testing.assert_allclose(env.action_to_psi(np.ones(6)), hi)
    env.close()


def test_create_close_cycles_keep_memory_flat():
    # 200 cycles are measured by scripts/bench_sim.py (rss_growth_mb); 20 here.
    assert rss_growth_mb("pour", 20) < 10.0


def test_resets_of_one_scoop_env_keep_memory_flat():
    # a fresh vertex list for the patty on every reset grew 18.8 MB over 1000 resets
    # (PyBullet keeps references to its items); one list per physics: 0.4 MB
    assert reset_rss_growth_mb("scoop", 1000) < 6.0


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_a_refused_first_reset_leaves_the_next_episode_intact(env_id):
    # Gymnasium's passive env checker counted a refused first reset as checked, so the
    # first step after a good reset ran the episode and then raised inside the wrapper
    env = make(env_id)
    with pytest.raises(UnknownObjectError):
        env.reset(options={"object": "no_such_object"})
    env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(np.full(6, 0.1, dtype=np.float32))
    assert terminated and not truncated and reward == -info["cost"]
    env.close()
