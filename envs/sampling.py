"""Point sampling on meshes: uniform in the volume, or on the surface.

Use :func:`sample_volume` for any watertight mesh (for example an imported one); the
procedural families have faster exact samplers of their own, reached through
``SSTObject.sample_volume``.
"""

from __future__ import annotations

import numpy as np
import trimesh

from envs.errors import MeshError, ParameterError


def _check_count(n: int, what: str = "points") -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ParameterError(f"the number of {what} must be a positive integer; got {n!r}")
    return int(n)


def as_generator(seed: int | np.random.Generator | None) -> np.random.Generator:
    """A numpy Generator from a seed, or the generator itself."""
    if isinstance(seed, np.random.Generator):
        return seed
    return np.random.default_rng(seed)


def sample_volume(
    mesh: trimesh.Trimesh,
    n: int,
    *,
    seed: int | np.random.Generator | None = 0,
    max_rounds: int = 200,
) -> np.ndarray:
    """Exactly ``n`` points uniform in the volume of a watertight mesh.

    Rejection sampling in the bounding box with the mesh's containment test.

    Args:
        mesh: A watertight mesh.
        n: Number of points.
        seed: Seed or generator.
        max_rounds: Give up after this many rounds of candidates.

    Returns:
        A `(n, 3)` float64 array.

    Raises:
        MeshError: If the mesh is not watertight (its volume is undefined).
    """
    n = _check_count(n)
    max_rounds = _check_count(max_rounds, "rounds (max_rounds)")
    if not mesh.is_watertight:
        raise MeshError(
            "volume sampling needs a watertight mesh, but this mesh has "
            f"{len(mesh.faces)} faces and open edges; repair it first (for example "
            "trimesh.repair.fill_holes) or load it with envs.objects.load_mesh_object."
        )
    rng = as_generator(seed)
    lo, hi = mesh.bounds
    fill = max(float(mesh.volume) / float(np.prod(hi - lo)), 1e-3)
    out: list[np.ndarray] = []
    count = 0
    for _ in range(max_rounds):
        m = int(min(max(1.3 * (n - count) / fill, 256), 200_000))
        pts = rng.uniform(lo, hi, size=(m, 3))
        pts = pts[mesh.contains(pts)]
        out.append(pts)
        count += len(pts)
        if count >= n:
            return np.concatenate(out)[:n]
    raise MeshError(
        f"volume sampling found only {count} of {n} points inside the mesh after "
        f"{max_rounds} rounds; the mesh may be inside-out (try mesh.fix_normals())."
    )


def sample_surface(
    mesh: trimesh.Trimesh, n: int, *, seed: int | np.random.Generator | None = 0
) -> np.ndarray:
    """Exactly ``n`` points uniform on the surface of a mesh, `(n, 3)` float64."""
    n = _check_count(n)
    rng = as_generator(seed)
    pts, _ = trimesh.sample.sample_surface(mesh, n, seed=rng)
    return np.asarray(pts, dtype=float)
