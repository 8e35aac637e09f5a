"""The object record shared by every family, and sampling inside convex pieces.

Use :class:`SSTObject` for anything an environment can hold or use as a tool: a
procedural cup or spatula, or an imported mesh. Families subclass it to provide an
exact, fast volume sampler; the generic one uses the mesh's containment test.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import trimesh
from scipy.spatial import ConvexHull, Delaunay

from envs import sampling


@dataclass(frozen=True, eq=False)
class SSTObject:
    """A rigid object in its own frame, in metres.

    Attributes:
        name: Stable name (catalogue objects keep theirs across versions).
        family: ``"cup"``, ``"spatula"`` or ``"mesh"``.
        mesh: Watertight triangle mesh in the object frame.
        convex_pieces: Vertices `(v_i, 3)` of each convex piece of a decomposition that
            PyBullet can simulate; their union approximates the solid (a cup's cavity
            stays open).
        features: The hand-picked (FSST) features, in SI units (metres, degrees for
            angles).
        params: The family parameters the object was built from.
    """

    name: str
    family: str
    mesh: trimesh.Trimesh
    convex_pieces: tuple[np.ndarray, ...]
    features: dict[str, float] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)

    def sample_volume(self, n: int, seed: int | np.random.Generator | None = 0) -> np.ndarray:
        """Exactly ``n`` points uniform in the solid's volume, `(n, 3)` float64."""
        return sampling.sample_volume(self.mesh, n, seed=seed)

    def sample_surface(self, n: int, seed: int | np.random.Generator | None = 0) -> np.ndarray:
        """Exactly ``n`` points uniform on the mesh surface, `(n, 3)` float64."""
        return sampling.sample_surface(self.mesh, n, seed=seed)

    @property
    def bounds(self) -> np.ndarray:
        """Axis-aligned bounds `(2, 3)`: the minimum and maximum corner."""
        return np.asarray(self.mesh.bounds, dtype=float)

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, family={self.family!r})"


def sample_union_of_convex(
    pieces: tuple[np.ndarray, ...], n: int, rng: np.random.Generator
) -> np.ndarray:
    """Exactly ``n`` points uniform in the union of convex pieces.

    Each piece is split into tetrahedra; a point drawn in piece ``i`` is kept only if no
    earlier piece contains it, so overlaps are not sampled twice.

    Args:
        pieces: Vertices `(v_i, 3)` of each convex piece.
        n: Number of points.
        rng: The random generator.

    Returns:
        A `(n, 3)` array.
    """
    tets, vols, owner = [], [], []
    for i, verts in enumerate(pieces):
        tri = Delaunay(np.asarray(verts, dtype=float))
        simp = tri.points[tri.simplices]  # (t, 4, 3)
        d = simp[:, 1:] - simp[:, :1]
        vol = np.abs(np.linalg.det(d)) / 6.0
        keep = vol > 0
        tets.append(simp[keep])
        vols.append(vol[keep])
        owner.append(np.full(int(keep.sum()), i))
    tets_a = np.concatenate(tets)
    vols_a = np.concatenate(vols)
    owner_a = np.concatenate(owner)
    halfspaces = [ConvexHull(np.asarray(v, dtype=float)).equations for v in pieces]
    prob = vols_a / vols_a.sum()
    out: list[np.ndarray] = []
    count = 0
    while count < n:
        m = max(2 * (n - count), 64)
        idx = rng.choice(len(tets_a), size=m, p=prob)
        bary = rng.dirichlet(np.ones(4), size=m)
        pts = np.einsum("mk,mkd->md", bary, tets_a[idx])
        ok = np.ones(m, dtype=bool)
        for j in range(len(pieces)):
            later = owner_a[idx] > j
            if later.any():
                eq = halfspaces[j]
                inside = (pts[later] @ eq[:, :3].T + eq[:, 3] <= 1e-12).all(axis=1)
                sub = np.flatnonzero(later)
                ok[sub[inside]] = False
        pts = pts[ok]
        out.append(pts)
        count += len(pts)
    return np.concatenate(out)[:n]


def convex_hull_mesh(points: np.ndarray) -> trimesh.Trimesh:
    """The convex hull of ``points`` `(v, 3)` as a watertight mesh."""
    return trimesh.Trimesh(np.asarray(points, dtype=float)).convex_hull
