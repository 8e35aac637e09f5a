"""Shared simulation pieces: poses, psi mapping, loading, carrier, camera and particles."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from envs.objects import get_object
from envs.sim.camera import DepthCamera
from envs.sim.carrier import Carrier
from envs.sim.loading import MAX_COMPOUND_CHILDREN, Material, load_object
from envs.sim.particles import cavity_points
from envs.sim.poses import lerp_positions, psi_frame, shortest_arc, slerp
from envs.sim.psi import action_to_psi, psi_bounds, psi_to_action
from envs.sim.world import World

unit = st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 1e-2)


@settings(max_examples=50, deadline=None)
@given(unit, unit)
def test_shortest_arc_maps_u_to_v(u, v):
    u, v = np.asarray(u), np.asarray(v)
    r = shortest_arc(u, v, fallback_axis=np.array([0.0, 1.0, 0.0]))
    np.testing.assert_allclose(r.apply(u / np.linalg.norm(u)), v / np.linalg.norm(v), atol=1e-9)


def test_shortest_arc_of_opposite_directions_uses_the_fallback():
    r = shortest_arc(np.array([0, 0, 1.0]), np.array([0, 0, -1.0]), np.array([0, 1.0, 0]))
    np.testing.assert_allclose(r.apply([0, 0, 1.0]), [0, 0, -1.0], atol=1e-12)
    np.testing.assert_allclose(r.apply([0, 1.0, 0]), [0, 1.0, 0], atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1, 1), min_size=6, max_size=6))
def test_action_psi_round_trip(a):
    lo, hi = psi_bounds(np.array([[-0.03, -0.03, 0.0], [0.03, 0.03, 0.1]]))
    np.testing.assert_allclose(psi_to_action(action_to_psi(np.asarray(a), lo, hi), lo, hi), a, atol=1e-12)


def test_psi_bounds_cover_the_object_with_the_margin():
    lo, hi = psi_bounds(np.array([[-0.03, -0.02, 0.0], [0.03, 0.02, 0.1]]), margin=0.05)
    np.testing.assert_allclose(lo, [-0.08, -0.07, -0.05] * 2)
    np.testing.assert_allclose(hi, [0.08, 0.07, 0.15] * 2)


def test_interpolation_is_linear_and_ends_at_the_target():
    pos = lerp_positions(np.zeros(3), np.array([1.0, 2.0, 3.0]), 4)
    np.testing.assert_allclose(pos[-1], [1, 2, 3])
    np.testing.assert_allclose(np.diff(pos, axis=0), np.tile([0.25, 0.5, 0.75], (3, 1)))
    q_end = Rotation.from_euler("y", 90, degrees=True).as_quat()
    qs = slerp(np.array([0, 0, 0, 1.0]), q_end, 3)
    angles = Rotation.from_quat(qs).magnitude()
    np.testing.assert_allclose(angles, np.deg2rad([30, 60, 90]), atol=1e-9)


def test_psi_frame_has_direction_as_z():
    origin, rot = psi_frame(np.array([0.1, 0, 0, 0.1, 0.3, 0.4]))
    np.testing.assert_allclose(origin, [0.1, 0, 0])
    np.testing.assert_allclose(rot.apply([0, 0, 1.0]), [0, 0.6, 0.8], atol=1e-12)
    assert abs(np.linalg.det(rot.as_matrix()) - 1) < 1e-12


def test_loading_keeps_every_convex_piece():
    # Regression: a PyBullet compound keeps only 16 children; a cup has ~97 pieces and
    # lost its walls above the first band, so particles fell through.
    obj = get_object("cup_tumbler")
    assert len(obj.convex_pieces) > MAX_COMPOUND_CHILDREN
    world = World()
    body = load_object(world, "cup", obj, mass=0.0, position=np.zeros(3),
                       orientation=np.array([0, 0, 0, 1.0]), material=Material())
    c = world.client
    inner = obj.params["profile"]
    for z in np.linspace(0.02, obj.bounds[1, 2] - 0.005, 5):
        hit = c.rayTest([0, 0, z], [0.2, 0, z])[0]
        assert hit[0] == body, f"no wall at z={z:.3f}"
        r_inner = np.interp(z, inner["z_inner"], inner["r_inner"])
        assert hit[3][0] == pytest.approx(r_inner, abs=0.003)
    world.close()


def test_carrier_moves_the_body_continuously_along_the_path():
    obj = get_object("cup_shot")
    world = World()
    body = load_object(world, "cup", obj, mass=0.2, position=np.array([0, 0, 0.2]),
                       orientation=np.array([0, 0, 0, 1.0]), material=Material())
    carrier = Carrier(world, body, max_force=50.0)
    path = lerp_positions(np.array([0, 0, 0.2]), np.array([0.2, 0, 0.3]), 30)
    traj = carrier.follow(path, np.tile([0, 0, 0, 1.0], (30, 1)), 8)
    np.testing.assert_allclose(traj[-1, :3], path[-1], atol=3e-3)
    jumps = np.linalg.norm(np.diff(traj[:, :3], axis=0), axis=1)
    assert jumps.max() < 0.02  # no teleport: each control step moves a little
    world.close()


def test_depth_camera_cloud_lies_on_the_object_surface():
    obj = get_object("cup_jar")
    world = World()
    body = load_object(world, "cup", obj, mass=0.0, position=np.array([0.1, -0.2, 0.05]),
                       orientation=Rotation.from_euler("z", 30, degrees=True).as_quat(),
                       material=Material())
    pose = world.client.getBasePositionAndOrientation(body)
    pts = DepthCamera().capture(world, body, (np.asarray(pose[0]), np.asarray(pose[1])),
                                obj.bounds, 200, np.random.default_rng(0))
    assert pts.shape == (200, 3)
    from trimesh.proximity import ProximityQuery

    dist = np.abs(ProximityQuery(obj.mesh).signed_distance(pts))
    # on the surface, bar a silhouette pixel (the pixel-centre back-projection put the
    # median 1.3 mm and the 90th percentile 2.2 mm off it)
    assert np.median(dist) < 1e-4 and np.percentile(dist, 90) < 5e-4 and dist.max() < 2e-3
    world.close()


def test_cavity_points_fit_inside_without_overlap():
    obj = get_object("cup_shot")
    pts = cavity_points(obj, 0.004, 40)
    assert pts.shape == (40, 3)
    d = np.linalg.norm(pts[:, None] - pts[None], axis=-1) + np.eye(40)
    assert d.min() >= 0.008
    assert not obj.mesh.contains(np.minimum(pts, [1, 1, obj.bounds[1, 2] - 0.005])).any()


def test_cavity_points_are_cached_by_geometry_not_by_name():
    import dataclasses

    obj = get_object("cup_shot")
    first = cavity_points(obj, 0.004, 40)
    first[:] = 0.0  # (a caller's edit must not reach the cache)
    again = cavity_points(obj, 0.004, 40)
    assert np.abs(again).max() > 0
    # another mesh under the same name gets its own lattice (the key held id(mesh), which can be reused)
    wide = obj.mesh.copy()
    wide.apply_scale([1.5, 1.5, 1.0])
    other = dataclasses.replace(obj, mesh=wide)
    assert np.abs(cavity_points(other, 0.004, 40)).max() > 0
    assert not np.allclose(cavity_points(other, 0.004, 40), again)
    np.testing.assert_array_equal(cavity_points(dataclasses.replace(obj, mesh=obj.mesh.copy()), 0.004, 40), again)


def test_world_looks_bodies_up_by_name():
    world = World()
    table = world.body("table")
    # the body of that id is the table's box: its half extents, its top at z = 0
    (shape,) = world.client.getCollisionShapeData(table, -1)
    np.testing.assert_allclose(shape[3], 2 * np.array(world.settings.table_half_extents))
    top = world.client.getAABB(table)[1][2]
    assert abs(top) < 1e-3
    with pytest.raises(KeyError, match="table"):
        world.body("nothing")
    world.close()
    world.close()


def test_bench_parallel_reports_a_failed_worker_instead_of_waiting_for_ever():
    from envs.errors import InvalidArgumentError
    from envs.sim.experiments import bench_parallel

    with pytest.raises(InvalidArgumentError, match=r"unknown task 'poor'; use one of \['pour', 'scoop'\]"):
        bench_parallel("poor", 1, 1)  # (checked before any worker starts; it used to hang)
    with pytest.raises(InvalidArgumentError, match="workers must be an integer >= 1; got 0"):
        bench_parallel("pour", 1, 0)
    # a worker whose reset fails (a negative seed) names its error; the other one, at the barrier, is released
    with pytest.raises(RuntimeError, match=r"a worker failed: .*(Seed|seed)"):
        bench_parallel("pour", 1, 2, seed=-1000, timeout_s=300)


def test_transfer_grid_names_a_string_or_empty_list_of_objects():
    from envs.errors import InvalidArgumentError
    from envs.sim.experiments import transfer_grid

    # a string was split into letters ("unknown object 'c'"); [] ran the whole catalogue
    with pytest.raises(InvalidArgumentError, match=r"got the string 'cup_mug' \(use \['cup_mug'\]\)"):
        transfer_grid("pour", names="cup_mug")
    with pytest.raises(InvalidArgumentError, match="objects must name at least one object"):
        transfer_grid("pour", names=[])


def test_bench_parallel_names_a_worker_killed_without_a_result():
    # a worker killed by a signal reported nothing, and the benchmark waited the whole
    # timeout (30 min by default) while the other worker waited at the barrier
    import multiprocessing as mp
    import os
    import signal
    import threading
    import time

    from envs.sim.experiments import bench_parallel

    caught = []

    def run():
        try:
            bench_parallel("scoop", 100000, 2, timeout_s=120)
        except RuntimeError as exc:
            caught.append(exc)

    before = {p.pid for p in mp.active_children()}  # (another test's children are not the bench's)
    thread = threading.Thread(target=run, daemon=True)
    start = time.monotonic()
    thread.start()
    workers = []
    while len(workers) < 2 and time.monotonic() - start < 60:
        time.sleep(0.05)
        workers = [p for p in mp.active_children() if p.pid not in before]
    assert len(workers) == 2
    os.kill(workers[0].pid, signal.SIGKILL)
    thread.join(timeout=60)
    assert not thread.is_alive() and time.monotonic() - start < 90
    assert caught and re.search(r"worker \d died without a result \(exit code -9\)", str(caught[0]))


def test_grid_figures_of_no_valid_execution_are_none() -> None:
    # (every pair of a kind anomalous: None, which JSON holds, in place of NaN or a raise)
    from envs.sim.experiments import _or_none

    assert _or_none(np.min, np.array([])) is None and _or_none(np.mean, np.array([])) is None
    assert _or_none(np.max, np.array([0.1, 0.3])) == 0.3
