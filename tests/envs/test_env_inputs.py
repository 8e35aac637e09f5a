"""Inputs a user gets wrong, and states a failed call must not leave behind (real envs)."""

from __future__ import annotations

import re

import gymnasium as gym
import numpy as np
import pytest
import trimesh

import envs  # noqa: F401  (registers the ids)
from envs.errors import EnvError, InvalidActionError, InvalidArgumentError, InvalidArgumentTypeError, ResetNeededError
from envs.objects.base import SSTObject
from envs.pour import PourEnv
from envs.scoop import ScoopEnv


def test_a_failed_reset_leaves_nothing_to_step(monkeypatch):
    env = ScoopEnv()
    env.reset(seed=0, options={"object": 0})

    def fail(obj):
        raise ValueError("the camera sees no pixel of the object")

    monkeypatch.setattr(env, "_observe", fail)  # the scene is built, then observing fails
    with pytest.raises(ValueError, match="no pixel"):
        env.reset(seed=1, options={"object": 1})
    with pytest.raises(ResetNeededError, match=r"call reset\(\) before step\(\)"):
        env.step(np.zeros(6, dtype=np.float32))
    env.close()


def test_demonstrations_by_index_are_those_by_name():
    env = ScoopEnv()
    name = env.object_names[0]
    assert env.demonstrations(name).shape[0] >= 1
    np.testing.assert_array_equal(env.demonstrations(0), env.demonstrations(name))
    env.close()


def test_a_user_mesh_named_like_a_catalogue_object_gets_no_demonstrations():
    box = trimesh.creation.box(extents=(0.08, 0.08, 0.1))
    impostor = SSTObject("cup_tumbler", "mesh", box, (np.asarray(box.vertices),))
    env = PourEnv(objects=[impostor])
    assert env.demonstrations("cup_tumbler").shape == (0, 6)
    env.close()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"objects": "spatula_turner"}, "got the string 'spatula_turner'"),
        ({"objects": [0]}, "got 0"),
        ({"objects": ["spatula_turner", "spatula_turner"]}, "two objects are named 'spatula_turner'"),
        ({"psi_margin": "wide"}, "psi_margin must be a length in m"),
    ],
)
def test_bad_constructor_arguments_are_named(kwargs, message):
    with pytest.raises(InvalidArgumentError, match=message) as caught:  # an EnvError and a ValueError
        ScoopEnv(**kwargs)
    assert isinstance(caught.value, EnvError) and isinstance(caught.value, ValueError)


def test_objects_that_are_not_a_list_are_named():
    with pytest.raises(InvalidArgumentTypeError, match=re.escape("objects must be a list of catalogue names or objects; got 5 (int)")):
        ScoopEnv(objects=5)
    env = ScoopEnv(objects=np.array(["spatula_turner"]))  # any sequence of names will do
    assert env.object_names == ("spatula_turner",)
    env.close()


def test_an_object_outside_the_observation_space_is_refused():
    box = trimesh.creation.box(extents=(1.5, 0.1, 0.1))
    box.apply_translation((0.6, 0.0, 0.0))  # reaches 1.35 m: its cloud would be clipped at 1 m
    big = SSTObject("long_tool", "mesh", box, (np.asarray(box.vertices),))
    with pytest.raises(InvalidArgumentError, match=r"'long_tool' reaches 1\.35 m"):
        ScoopEnv(objects=[big])


def test_a_spatula_below_its_frame_is_refused():
    # centred on its centroid (a common mesh frame), the head started 12 mm inside the
    # table, the carrier dragged it through, and the cost came back as if nothing was wrong
    from envs.objects import get_object

    turner = get_object("spatula_turner")
    mesh = turner.mesh.copy()
    mesh.apply_translation(-mesh.centroid)
    centred = SSTObject("centred_turner", "mesh", mesh, (np.asarray(mesh.vertices),))
    depth = -mesh.bounds[0, 2] * 1000
    with pytest.raises(InvalidArgumentError, match=rf"'centred_turner' reaches {depth:.1f} mm below .* bottom face lies at z = 0"):
        ScoopEnv(objects=[centred])
    ScoopEnv(objects=[turner]).close()  # the catalogue's frame: the head's bottom face at z = 0


def test_actions_and_psi_of_the_wrong_shape_are_refused():
    # numpy broadcasting made a (1,) action a (6,) psi and a (6, 1) one a (6, 6)
    env = ScoopEnv(objects=["spatula_turner"])
    for bad in (np.zeros(1), np.zeros((6, 1)), np.float64(0.0)):
        with pytest.raises(InvalidActionError, match=r"6 entries along its last axis"):
            env.action_to_psi(bad, "spatula_turner")
        with pytest.raises(InvalidActionError, match=r"psi must have 6 entries"):
            env.psi_to_action(bad, "spatula_turner")
    assert env.action_to_psi(np.zeros((3, 6)), "spatula_turner").shape == (3, 6)
    env.close()


def test_an_env_made_from_a_generator_of_objects_pickles():
    import copy
    import pickle

    env = ScoopEnv(objects=(n for n in ["spatula_turner", "spatula_long"]))
    for again in (pickle.loads(pickle.dumps(env)), copy.deepcopy(env)):
        assert again.object_names == ("spatula_turner", "spatula_long")
        again.close()
    env.close()


def test_a_complex_action_is_refused():
    env = ScoopEnv()
    env.reset(seed=0, options={"object": 0})
    with pytest.raises(InvalidActionError, match="real numbers"):
        env.step(np.zeros(6, dtype=np.complex128))
    env.close()


def test_render_needs_a_reset_and_does_not_reopen_a_closed_env():
    env = ScoopEnv(render_mode="rgb_array")
    with pytest.raises(ResetNeededError, match=r"nothing to render: call reset\(\) first"):
        env.render()
    env.reset(seed=0, options={"object": 0})
    assert env.render().ndim == 3
    env.close()
    with pytest.raises(ResetNeededError, match=r"nothing to render: call reset\(\) first"):
        env.render()
    assert env._world is None  # no PyBullet client was connected again


def test_human_render_without_a_display_raises_instead_of_ending_the_process(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    env = ScoopEnv(render_mode="human")
    with pytest.raises(InvalidArgumentError, match='use render_mode="rgb_array"') as caught:
        env.reset(seed=0)
    assert isinstance(caught.value, EnvError) and isinstance(caught.value, ValueError)  # as README says
    env.close()
    # PyBullet's GUI is X11 only: a Wayland session without XWayland ended the process
    monkeypatch.setenv("WAYLAND_DISPLAY", "wayland-0")
    env = ScoopEnv(render_mode="human")
    with pytest.raises(InvalidArgumentError, match="needs XWayland"):
        env.reset(seed=0)
    env.close()


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ("cup_jar", """got 'cup_jar' (type str). Pick an object by name or index with options={"object": 'cup_jar'}"""),
        (["cup_jar"], """got ['cup_jar'] (type list). Pick an object by name or index with options={"object": 'cup_"""),
    ],
    ids=["str", "list"],
)
def test_reset_options_that_are_not_a_dict_are_named(options, message):
    env = gym.make("sst/Pour-v1")
    with pytest.raises(InvalidArgumentTypeError, match=re.escape(message)) as caught:  # an EnvError and a TypeError
        env.reset(seed=0, options=options)
    assert isinstance(caught.value, EnvError) and isinstance(caught.value, TypeError)
    env.close()


def test_unknown_reset_options_and_a_step_before_reset_are_named():
    env = gym.make("sst/Pour-v1")
    # (gym.make's order check names it first; the unwrapped env, as the runner's workers use it, too)
    with pytest.raises(ResetNeededError, match=r"call reset\(\) before step\(\)"):  # (not "pass a name")
        env.unwrapped.step(np.zeros(6, dtype=np.float32))
    # keys of mixed types are named too (sorting them raised a TypeError)
    with pytest.raises(InvalidArgumentError, match=r"unknown reset options \['objet', 2\]; the only option is"):
        env.reset(seed=0, options={"objet": 1, 2: 3})
    env.close()


@pytest.mark.parametrize("env_id", envs.ENV_IDS)
def test_a_camera_that_is_not_a_depth_camera_is_refused_at_construction(env_id):
    message = "camera must be an envs.sim.camera.DepthCamera or None (the default camera); got 'x' (type str)"
    with pytest.raises(InvalidArgumentTypeError, match=re.escape(message)):
        gym.make(env_id, camera="x", observation_mode="partial")


def test_a_user_shape_given_a_catalogue_name_gets_no_demonstrations():
    # built from the cup family, but from another cup's parameters: cup_jar's stored
    # demonstrations do not apply to it (they did, by name, until the parameters were compared)
    from envs.objects import get_object, make_cup
    from envs.objects.catalogue import cup_params

    other = make_cup(cup_params("cup_shot"), name="cup_jar")
    env = PourEnv(objects=[other, "cup_tumbler"])
    assert env.demonstrations("cup_jar").shape == (0, 6)
    assert env.demonstrations("cup_tumbler").shape == (2, 6)  # the catalogue's own object keeps its own
    env.close()
    import pickle

    copy = pickle.loads(pickle.dumps(get_object("cup_jar")))  # the same cup, another Python object
    env = PourEnv(objects=[copy])
    assert env.demonstrations("cup_jar").shape == (2, 6)
    env.close()


def test_an_object_chosen_by_a_numpy_index_or_a_wrong_type():
    env = PourEnv(num_points=32)
    _, info = env.reset(seed=0, options={"object": np.random.default_rng(0).integers(12, size=1)})
    assert info["object"] == env.object_names[int(np.random.default_rng(0).integers(12, size=1)[0])]
    _, info = env.reset(seed=0, options={"object": np.array(3)})
    assert info["object"] == env.object_names[3]
    for bad in (["cup_jar"], 2.0):
        with pytest.raises(InvalidArgumentTypeError, match="an object is chosen by its name .str. or its index .int.; got"):
            env.reset(seed=0, options={"object": bad})
    env.close()


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"width": -3}, "DepthCamera.width must be a whole number of pixels in [1, 4096]; got -3"),  # (aborted the process)
        ({"height": 2.5}, "DepthCamera.height must be a whole number of pixels"),
        ({"fov_deg": 200}, "DepthCamera.fov_deg must lie in (0, 180) degrees; got 200"),
        ({"distance": 5.0}, "DepthCamera needs 0 < near < distance < far (m)"),
        ({"near": float("nan")}, "DepthCamera.near must be a finite number; got nan"),
        ({"elevation_deg": 90}, "DepthCamera.elevation_deg must lie in (-90, 90) degrees"),
        ({"elevation_deg": -120.0}, "DepthCamera.elevation_deg must lie in (-90, 90) degrees"),
    ],
)
def test_bad_camera_settings_are_named(kwargs, message):
    from envs.sim.camera import DepthCamera

    with pytest.raises(InvalidArgumentError, match=re.escape(message)):
        DepthCamera(**kwargs)


def test_a_camera_below_the_table_or_unused_is_told_so():
    from envs.errors import SceneError
    from envs.sim.camera import DepthCamera

    env = ScoopEnv(observation_mode="partial", num_points=32, camera=DepthCamera(elevation_deg=-60.0))
    with pytest.raises(SceneError, match=r"elevation_deg=-60.0.*the table may hide it, so raise elevation_deg"):
        env.reset(seed=0, options={"object": 0})
    env.close()
    with pytest.warns(UserWarning, match="camera is used only with observation_mode='partial'"):
        PourEnv(num_points=32, camera=DepthCamera()).close()


def test_a_bad_frame_every_is_refused_and_keeps_the_episode():
    env = PourEnv(num_points=32)
    env.reset(seed=0, options={"object": "cup_tumbler"})
    with pytest.raises(InvalidArgumentError, match="frame_every must be a whole number of control steps >= 0"):
        env.execute_psi(env.demonstrations("cup_tumbler")[0], frame_every="2")
    # psi that numpy would cast (complex: the imaginary part dropped; bool; text) is refused, as step() refuses it
    demo = env.demonstrations("cup_tumbler")[0]
    for bad, dtype in ((demo + 0j, "complex128"), (np.ones(6, dtype=bool), "bool"), ([str(x) for x in demo], "<U")):
        with pytest.raises(InvalidActionError, match=f"psi must be real numbers in metres; got dtype {dtype}"):
            env.execute_psi(bad)
    info = env.execute_psi(env.demonstrations("cup_tumbler")[0])  # the episode was not used up
    assert info["cost"] <= 0.1
    env.close()


def test_a_solid_or_sideways_cup_is_told_which_way_to_open():
    from envs.errors import SceneError

    box = trimesh.creation.box(extents=(0.08, 0.08, 0.1))
    box.apply_translation((0.0, 0.0, 0.05))
    solid = SSTObject("solid_cup", "mesh", box, (np.asarray(box.vertices),))
    env = PourEnv(objects=[solid], num_points=32)
    with pytest.raises(SceneError, match="a cup must open towards \\+z of its frame"):
        env.reset(seed=0)
    env.close()
