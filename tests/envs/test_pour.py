"""The pouring environment: demonstrations, controller geometry, info and physics sanity."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from envs.objects import CUPS
from envs.pour import POUR_PHYSICS, PourEnv


@pytest.fixture(scope="module")
def env():
    e = PourEnv(num_points=32)
    yield e
    e.close()


@pytest.mark.slow
@pytest.mark.parametrize("name", CUPS)
def test_every_catalogue_demo_costs_at_most_0_1(env, name):
    records = env.demonstration_records(name)
    assert sorted(r["label"] for r in records) == ["left", "right"]
    for rec in records:
        env.reset(seed=0, options={"object": name})
        info = env.execute_psi(rec["psi"])
        assert info["cost"] <= 0.1, (name, rec["label"], info["cost"])
        assert not info["anomaly"], info["anomaly_reason"]


def test_info_counts_and_trajectory(env):
    env.reset(seed=0, options={"object": "cup_tumbler"})
    info = env.execute_psi(env.demonstrations("cup_tumbler")[0])
    assert info["landed"] + info["spilled"] + info["in_cup"] == POUR_PHYSICS.num_particles
    assert info["cost"] == pytest.approx(1 - info["landed"] / POUR_PHYSICS.num_particles)
    traj = info["trajectory"]
    assert traj.ndim == 2 and traj.shape[1] == 7
    assert len(traj) >= POUR_PHYSICS.translate_steps + POUR_PHYSICS.rotate_steps
    assert info["object"] == "cup_tumbler" and "height" in info["features"]


def test_upright_cup_that_never_tilts_keeps_its_particles(env):
    env.reset(seed=0, options={"object": "cup_mug"})
    psi = np.array([0.0, 0.0, 0.2, 0.0, 0.0, 0.2])  # p1 == p2: no rotation
    info = env.execute_psi(psi)
    assert info["in_cup"] == POUR_PHYSICS.num_particles and info["cost"] == 1.0


@pytest.mark.parametrize("name", ["cup_tumbler", "cup_pint", "cup_vase"])
def test_an_upright_cup_lowered_into_the_receptacle_pours_nothing(env, name):
    # p1 5 cm above the rim goes to f, 15 cm above the table: the cup's base ends inside
    # the receptacle, upright (p2 - p1 already points down). v0 counted its particles as
    # landed, and this cost 0 on these three cups.
    env.reset(seed=0, options={"object": name})
    h = env.get_object(name).features["height"]
    info = env.execute_psi(np.array([0.0, 0.0, h + 0.05, 0.0, 0.0, h + 0.02]))
    base_z = info["trajectory"][-1, 2]
    assert base_z < POUR_PHYSICS.receptacle_wall_height  # the cup is in the receptacle
    assert info["landed"] == 0 and info["in_cup"] == POUR_PHYSICS.num_particles and info["cost"] == 1.0


def test_controller_puts_p1_on_f_and_turns_direction_down(env):
    env.reset(seed=0, options={"object": "cup_shot"})
    psi = np.array([0.02, 0.01, 0.05, -0.01, 0.0, 0.07])
    pos, quat = env.controller_waypoints(psi)
    f = POUR_PHYSICS.target_position
    n1 = POUR_PHYSICS.translate_steps
    np.testing.assert_allclose(pos[n1 - 1] + psi[:3], f, atol=1e-12)  # end of phase 1, upright
    rot = Rotation.from_quat(quat[-1])
    np.testing.assert_allclose(pos[-1] + rot.apply(psi[:3]), f, atol=1e-9)  # p1 stays on f
    d = (psi[3:] - psi[:3]) / np.linalg.norm(psi[3:] - psi[:3])
    np.testing.assert_allclose(rot.apply(d), POUR_PHYSICS.target_axis, atol=1e-9)
    steps = np.linalg.norm(np.diff(pos[:n1], axis=0), axis=1)
    np.testing.assert_allclose(steps, steps[0], rtol=1e-9)  # linear


def test_step_after_the_episode_needs_reset(env):
    from envs.errors import ResetNeededError

    env.reset(seed=0, options={"object": 0})
    env.step(np.zeros(6, dtype=np.float32))
    with pytest.raises(ResetNeededError, match=r"the episode has ended \(or never started\); call reset\(\) before step"):
        env.step(np.zeros(6, dtype=np.float32))


def test_user_mesh_cup_can_be_poured(tmp_path):
    import trimesh

    from envs.objects import load_mesh_object

    outline = np.array([[0, 0], [0.035, 0], [0.035, 0.09], [0.031, 0.09], [0.031, 0.006], [0, 0.006]])
    path = tmp_path / "user_cup.stl"
    trimesh.creation.revolve(outline, sections=32).export(path)
    obj = load_mesh_object(path, name="user_cup", family="cup", cache_dir=tmp_path)
    assert len(obj.convex_pieces) > 1  # CoACD keeps the cavity open
    e = PourEnv(num_points=16, objects=[obj])
    e.reset(seed=0)
    info = e.execute_psi(np.array([0.0, 0, 0.09, -0.026, 0, 0.105]))
    # The imported cup holds its particles and pours them like a catalogue cup.
    assert info["landed"] + info["spilled"] + info["in_cup"] == POUR_PHYSICS.num_particles
    assert not info["anomaly"]
    assert info["cost"] <= 0.2
    e.close()
