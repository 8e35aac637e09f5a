"""Load an :class:`~envs.objects.SSTObject` into a PyBullet world from its convex pieces.

Use :func:`load_object` to add a rigid body whose collision shape is the compound of
the object's convex pieces (so a cup's cavity stays open and can hold particles) and
whose visual shape is the object's mesh. PyBullet reads mesh collision shapes from
files, so each piece is written once, as an OBJ named by the hash of its vertices, to
the per-user cache folder (:func:`envs.files.default_cache_dir`, ``convex_pieces/``;
written atomically, so processes can share it).
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass

import numpy as np
import pybullet
from scipy.spatial import ConvexHull

from envs.errors import SceneError
from envs.files import atomic_write, default_cache_dir
from envs.sim.world import World

#: PyBullet's limit on the children of one compound collision shape.
MAX_COMPOUND_CHILDREN = 16

def _cache_dir() -> str:
    return os.path.join(default_cache_dir(), "convex_pieces")


def _cached_obj(name: str, vertices: np.ndarray, faces: np.ndarray) -> str:
    """Path of ``convex_pieces/name``, an OBJ of ``vertices`` and ``faces``, written once (atomically)."""
    path = os.path.join(_cache_dir(), name)
    if os.path.exists(path):
        return path
    lines = [f"v {x:.9f} {y:.9f} {z:.9f}" for x, y, z in vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    atomic_write(path, lambda fh: fh.write("\n".join(lines) + "\n"))
    return path


def piece_file(vertices: np.ndarray) -> str:
    """Path of an OBJ file holding the convex hull of ``vertices`` `(v, 3)`, written once."""
    v = np.ascontiguousarray(np.asarray(vertices, dtype=np.float64))
    digest = hashlib.sha1(v.tobytes()).hexdigest()[:20]
    path = os.path.join(_cache_dir(), f"{digest}.obj")
    if os.path.exists(path):
        return path
    return _cached_obj(f"{digest}.obj", v, ConvexHull(v).simplices)


def mesh_file(mesh) -> str:
    """Path of an OBJ file holding ``mesh`` (a trimesh), written once (atomically).

    Visual shapes are made from files because PyBullet 3.2.7 does not free visual shapes
    made from vertex lists when a client disconnects (about 1 MB per create/close).
    """
    v, f = _mesh_arrays(mesh)
    return _cached_obj(f"mesh_{_digest(v, f)}.obj", v, f)


def mesh_digest(mesh) -> str:
    """A short hash of a trimesh's vertices and faces: the same geometry, the same key."""
    return _digest(*_mesh_arrays(mesh))


def _mesh_arrays(mesh) -> tuple[np.ndarray, np.ndarray]:
    """A trimesh's vertices (float64) and faces (int64), contiguous."""
    v = np.ascontiguousarray(np.asarray(mesh.vertices, dtype=np.float64))
    f = np.ascontiguousarray(np.asarray(mesh.faces, dtype=np.int64))
    return v, f


def _digest(v: np.ndarray, f: np.ndarray) -> str:
    return hashlib.sha1(v.tobytes() + f.tobytes()).hexdigest()[:20]


@dataclass(frozen=True)
class Material:
    """Contact properties of a body.

    Attributes:
        lateral_friction: Coulomb friction coefficient.
        rolling_friction: Rolling friction coefficient (m).
        spinning_friction: Spinning friction coefficient (m).
        restitution: Coefficient of restitution.
    """

    lateral_friction: float = 0.5
    rolling_friction: float = 0.0
    spinning_friction: float = 0.0
    restitution: float = 0.0


def apply_material(world: World, body: int, material: Material, *, link: int = -1) -> None:
    """Set ``material`` on one link (the base by default) of ``body``."""
    world.client.changeDynamics(
        body,
        link,
        lateralFriction=material.lateral_friction,
        rollingFriction=material.rolling_friction,
        spinningFriction=material.spinning_friction,
        restitution=material.restitution,
    )


def load_object(
    world: World,
    name: str,
    obj,
    *,
    mass: float,
    position: np.ndarray,
    orientation: np.ndarray,
    material: Material,
    rgba: tuple[float, float, float, float] = (0.2, 0.45, 0.8, 1.0),
) -> int:
    """Add ``obj`` as a rigid body called ``name``; its base frame is the object frame.

    The inertial frame is put at the object-frame origin (PyBullet then reports the
    object frame's pose directly); the body is always carried by a stiff constraint, so
    where its centre of mass lies does not change the motion.

    Args:
        world: The world to add to.
        name: Registry name.
        obj: An :class:`~envs.objects.SSTObject`.
        mass: Mass, kg.
        position: Initial position `3` of the object frame.
        orientation: Initial quaternion `4` (x, y, z, w).
        material: Contact properties.
        rgba: Colour of the visual mesh.

    Returns:
        The body id.
    """
    c = world.client
    files = [piece_file(v) for v in obj.convex_pieces]
    groups = [files[i : i + MAX_COMPOUND_CHILDREN] for i in range(0, len(files), MAX_COMPOUND_CHILDREN)]
    cols = []
    for group in groups:
        n = len(group)
        col = c.createCollisionShapeArray(
            shapeTypes=[pybullet.GEOM_MESH] * n,
            fileNames=group,
            meshScales=[[1.0, 1.0, 1.0]] * n,
            collisionFramePositions=[[0.0, 0.0, 0.0]] * n,
            collisionFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * n,
        )
        if col < 0:
            raise SceneError(f"PyBullet could not build the collision shape of {obj.name!r}")
        cols.append(col)
    vis = c.createVisualShape(pybullet.GEOM_MESH, fileName=mesh_file(obj.mesh), rgbaColor=list(rgba))
    share = mass / len(cols)
    n_links = len(cols) - 1
    body = c.createMultiBody(
        baseMass=share,
        baseCollisionShapeIndex=cols[0],
        baseVisualShapeIndex=vis,
        basePosition=list(map(float, position)),
        baseOrientation=list(map(float, orientation)),
        baseInertialFramePosition=[0.0, 0.0, 0.0],
        linkMasses=[share] * n_links,
        linkCollisionShapeIndices=cols[1:],
        linkVisualShapeIndices=[-1] * n_links,
        linkPositions=[[0.0, 0.0, 0.0]] * n_links,
        linkOrientations=[[0.0, 0.0, 0.0, 1.0]] * n_links,
        linkInertialFramePositions=[[0.0, 0.0, 0.0]] * n_links,
        linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * n_links,
        linkParentIndices=[0] * n_links,
        linkJointTypes=[pybullet.JOINT_FIXED] * n_links,
        linkJointAxis=[[0.0, 0.0, 1.0]] * n_links,
    )
    for link in range(-1, n_links):
        apply_material(world, body, material, link=link)
    return world.add(name, body)
