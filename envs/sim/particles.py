"""Granular particles: where they fit in an object's cavity, and adding them to a world.

Use :func:`cavity_points` to find lattice positions that lie in the open cavity of a
container mesh (any mesh, not only the procedural cups): a position qualifies when it
is outside the solid, at least a particle radius (plus a gap) from its surface, and
enclosed (rays cast downwards and along ``+-x`` and ``+-y`` all hit the mesh). Lattice
positions up to a few layers above the rim, over the opening, also qualify, so that a
small cup is filled by letting the top layers fall in.
"""

from __future__ import annotations

import numpy as np
import pybullet
from trimesh.proximity import ProximityQuery

from envs.errors import SceneError
from envs.sim.loading import Material, apply_material, mesh_digest
from envs.sim.world import World

_CACHE: dict[tuple, np.ndarray] = {}


def _enclosed(mesh, pts: np.ndarray) -> np.ndarray:
    ok = np.ones(len(pts), dtype=bool)
    for d in ([0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]):
        idx = np.nonzero(ok)[0]
        if len(idx) == 0:
            break
        ok[idx] = mesh.ray.intersects_any(pts[idx], np.tile(np.asarray(d, float), (len(idx), 1)))
    return ok


def cavity_points(obj, radius: float, count: int, *, gap: float = 0.0015) -> np.ndarray:
    """The ``count`` lowest lattice positions in the cavity of ``obj``, object frame.

    The lattice has spacing ``2 * radius + gap`` in x and y, layers ``0.8`` of that apart
    in z, and every other layer shifted by half a spacing (so spheres of ``radius`` never
    overlap). Results are cached per object.

    Returns:
        A `count x 3` array, sorted by height.

    Raises:
        ValueError: If the cavity holds fewer than ``count`` positions.
    """
    # keyed by the geometry: an id() could be reused by a later mesh of the same name
    key = (mesh_digest(obj.mesh), float(radius), int(count), float(gap))
    if key in _CACHE:
        return _CACHE[key].copy()
    mesh = obj.mesh
    lo, hi = np.asarray(mesh.bounds, float)
    top = hi[2]
    s = 2.0 * radius + gap
    k = int(np.ceil(max(-lo[0], hi[0], -lo[1], hi[1]) / s)) + 1
    xs = s * np.arange(-k, k + 1)
    zs = np.arange(lo[2] + radius, top + 4 * s, 0.8 * s)
    gx, gy = np.meshgrid(xs, xs, indexing="ij")
    query = ProximityQuery(mesh)
    found: list[np.ndarray] = []
    n = 0
    for layer, z in enumerate(zs):
        xy = np.stack([gx.ravel(), gy.ravel()], 1) + (0.5 * s if layer % 2 else 0.0)
        p = np.column_stack([xy, np.full(len(xy), z)])
        test = p.copy()
        test[:, 2] = min(z, top - radius - gap)  # above the rim: test the opening below it
        keep = _enclosed(mesh, test)
        keep[keep] = ~mesh.contains(test[keep])
        if keep.any():
            dist = np.abs(query.signed_distance(test[keep]))
            keep[np.nonzero(keep)[0][dist <= radius + gap / 3]] = False
        found.append(p[keep])
        n += int(keep.sum())
        if n >= count:
            break
    pts = np.concatenate(found) if found else np.empty((0, 3))
    if len(pts) < count:
        raise SceneError(
            f"the cavity of {obj.name!r} holds only {len(pts)} particles of radius {radius} m "
            f"(needs {count}); use a larger container"
            + (
                ". No cavity was found at all: a cup must open towards +z of its frame, with its base "
                "at the origin (rotate a Y-up OBJ first, e.g. trimesh's apply_transform), and be hollow"
                if len(pts) == 0 else ""
            )
        )
    # within a layer, nearest the axis first, so partial layers stay centred
    order = np.lexsort((np.hypot(pts[:, 0], pts[:, 1]), pts[:, 2]))
    out = pts[order][:count]
    _CACHE[key] = out
    return out.copy()


def add_spheres(
    world: World,
    names: list[str],
    positions: np.ndarray,
    *,
    radius: float,
    mass: float,
    material: Material,
    rgba: tuple[float, float, float, float] = (0.9, 0.35, 0.1, 1.0),
) -> list[int]:
    """Add one sphere per position, registered under ``names``; returns their ids."""
    c = world.client
    col = c.createCollisionShape(pybullet.GEOM_SPHERE, radius=radius)
    vis = c.createVisualShape(pybullet.GEOM_SPHERE, radius=radius, rgbaColor=list(rgba))
    ids = []
    for name, p in zip(names, positions):
        b = c.createMultiBody(mass, col, vis, basePosition=[float(x) for x in p])
        apply_material(world, b, material)
        ids.append(world.add(name, b))
    return ids
