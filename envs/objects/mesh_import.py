"""Import of a user mesh (OBJ, STL or PLY) as an :class:`SSTObject`.

Use :func:`load_mesh_object` to bring your own cup, spatula or tool into the
environments, or :func:`mesh_spec` for the same object as JSON values (the env kwargs of
a runner job). The mesh is validated (watertight, or repaired, otherwise an error), its
units are checked, and its convex decomposition is computed with CoACD and cached on
disk under a key of the file's content and the settings.
"""

from __future__ import annotations

import hashlib
import math
import numbers
import os
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from envs.errors import MeshError
from envs.files import atomic_write, default_cache_dir
from envs.objects.base import SSTObject

#: Suffixes that :func:`load_mesh_object` reads.
MESH_SUFFIXES = (".obj", ".stl", ".ply")

#: A plausible object's largest extent, in metres.
PLAUSIBLE_EXTENT_M = (0.01, 2.0)


def load_mesh_object(
    path: str | os.PathLike[str],
    *,
    name: str | None = None,
    scale: float = 1.0,
    family: str = "mesh",
    threshold: float = 0.05,
    cache_dir: str | os.PathLike[str] | None = None,
) -> SSTObject:
    """Load a mesh file as an object in metres, with a cached convex decomposition.

    The object's frame is the file's frame, scaled by ``scale``.

    Args:
        path: An OBJ, STL or PLY file.
        name: The object's name (the file's stem by default).
        scale: Factor to metres, e.g. ``0.001`` for a file in millimetres.
        family: The family recorded on the object.
        threshold: CoACD's concavity threshold, in [0.01, 1] (smaller gives more, tighter
            pieces; CoACD does not end below its range).
        cache_dir: Where decompositions are cached (:func:`default_cache_dir` by default).

    Returns:
        An :class:`SSTObject` with the generic (containment-based) volume sampler and
        its bounding-box extents as features.

    Raises:
        MeshError: If the file cannot be read, is not watertight after repair, or its
            size in metres is implausible.
    """
    path = _check_mesh_file(Path(path).expanduser())  # (as mesh_spec reads it)
    _check_settings(scale, threshold)
    try:
        mesh = trimesh.load(path, force="mesh")
    except Exception as exc:  # trimesh raises many types for corrupt files
        raise MeshError(f"cannot read mesh file {str(path)!r}: {exc}") from exc
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise MeshError(f"mesh file {str(path)!r} holds no triangles")
    _check_finite_vertices(path)
    mesh = mesh.copy()
    mesh.apply_scale(scale)
    mesh = _repair(mesh, path)
    extent = float(mesh.extents.max())
    lo, hi = PLAUSIBLE_EXTENT_M
    if not lo <= extent <= hi:
        raise MeshError(
            f"mesh {str(path)!r} is {extent:g} m across after scale={scale}, outside the "
            f"plausible range [{lo}, {hi}] m; {_unit_hint(extent / scale)}"
        )
    pieces = _decompose_cached(path, mesh, threshold, cache_dir)
    return SSTObject(
        name=name or path.stem,
        family=family,
        mesh=mesh,
        convex_pieces=pieces,
        features={f"extent_{a}": float(e) for a, e in zip("xyz", mesh.extents)},
        params={"path": str(path), "scale": scale, "threshold": threshold},
    )


def _check_finite_vertices(path: Path) -> None:
    """Refuse a file with NaN or inf vertices: trimesh's processing drops the faces that
    use them without a word, and the hole filling then builds another shape."""
    raw = trimesh.load(path, force="mesh", process=False)
    bad = int((~np.isfinite(raw.vertices).all(axis=1)).sum()) if isinstance(raw, trimesh.Trimesh) else 0
    if bad:
        raise MeshError(
            f"mesh file {str(path)!r} has {bad} of its {len(raw.vertices)} vertices at NaN or inf "
            "coordinates; fix or delete them in a mesh editor (the faces that use them would be dropped)"
        )


def _check_mesh_file(path: Path) -> Path:
    """``path``, if it is a file with a suffix we read (else a :class:`MeshError` naming it)."""
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise MeshError(
            f"cannot read {str(path)!r}: the suffix {path.suffix!r} is not one of "
            f"{', '.join(MESH_SUFFIXES)}; convert the file first"
        )
    if path.is_dir():
        raise MeshError(f"{str(path)!r} is a folder, not a mesh file; give the path of the mesh file inside it")
    if not path.is_file():
        raise MeshError(f"mesh file {str(path)!r} does not exist")
    return path


def _check_settings(scale: Any, threshold: Any) -> None:
    """A :class:`MeshError` naming ``scale`` or ``threshold`` where one is not a valid number."""
    if isinstance(scale, bool) or not isinstance(scale, numbers.Real) or not (math.isfinite(scale) and scale > 0):
        raise MeshError(f"scale must be a positive number (the factor to metres, e.g. 0.001 for millimetres); got {scale!r}")
    if isinstance(threshold, bool) or not isinstance(threshold, numbers.Real) or not 0.01 <= threshold <= 1.0:
        raise MeshError(
            f"threshold must be a number in CoACD's range [0.01, 1] (smaller: more, tighter convex pieces; "
            f"0.05 by default); got {threshold!r}"
        )


#: The keys of a mesh spec (:func:`mesh_spec`), and those it must hold: the file, by its
#: absolute path (a relative one would be read from each worker's own folder), and its hash.
_SPEC_KEYS = ("mesh", "name", "scale", "family", "threshold", "sha256")
_SPEC_REQUIRED = ("mesh", "sha256")
#: The keys whose values are text.
_SPEC_TEXT = ("mesh", "name", "family", "sha256")


def file_sha256(path: str | os.PathLike[str]) -> str:
    """The SHA-256 of a file's bytes, in hex."""
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        for block in iter(lambda: handle.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def mesh_spec(
    path: str | os.PathLike[str],
    *,
    name: str | None = None,
    scale: float = 1.0,
    family: str = "mesh",
    threshold: float = 0.05,
) -> dict[str, Any]:
    """A mesh object as JSON values, for env kwargs that must be JSON (a runner job's).

    ``gymnasium.make("sst/Pour-v1", objects=[mesh_spec("my_cup.stl", scale=0.001)])``
    builds the env with the file's object, as :func:`load_mesh_object` loads it, in every
    process that makes the env; a :class:`sst_torch.runner.Job` can therefore carry it.
    The spec holds the file's SHA-256, so that a job key (the runner's cache) changes when
    the file does, and an env refuses a file edited after its spec was made.

    Args:
        path: An OBJ, STL or PLY file (stored as an absolute path).
        name, scale, family, threshold: As in :func:`load_mesh_object`; the name is the
            file's stem by default.

    Raises:
        MeshError: If the file does not exist, is a folder, or its suffix is not one we
            read, or ``scale``, ``threshold``, ``name`` or ``family`` is not valid.
    """
    path = _check_mesh_file(Path(path).expanduser().resolve())
    _check_settings(scale, threshold)
    for key, value in (("name", name), ("family", family)):
        if value is not None and not isinstance(value, str):
            raise MeshError(f"{key} must be text; got {value!r} ({type(value).__name__})")
    return {"mesh": str(path), "name": name or path.stem, "scale": float(scale), "family": family,
            "threshold": float(threshold), "sha256": file_sha256(path)}


def load_mesh_spec(spec: Mapping[str, Any], *, cache_dir: str | os.PathLike[str] | None = None) -> SSTObject:
    """The object a :func:`mesh_spec` describes, its file's ``sha256`` checked.

    Raises:
        MeshError: If a key is unknown, ``mesh`` or ``sha256`` missing, a text value is
            not text, the file's path is not absolute, its content is not the one the
            spec was made from, or :func:`load_mesh_object` refuses the file.
    """
    unknown = sorted(set(spec) - set(_SPEC_KEYS))
    missing = [k for k in _SPEC_REQUIRED if k not in spec]
    text = [k for k in _SPEC_TEXT if k in spec and not isinstance(spec[k], str)]
    if unknown or missing or text:
        raise MeshError(
            f"a mesh spec holds the keys {list(_SPEC_KEYS)} ({' and '.join(_SPEC_REQUIRED)} required; "
            f"make one with envs.objects.mesh_spec); got {dict(spec)!r}"
            + (f", whose keys {unknown} are unknown" if unknown else "") + (f", without {missing}" if missing else "")
            + (f", whose {text} are not text" if text else "")
        )
    path = Path(spec["mesh"])
    if not path.is_absolute():
        raise MeshError(
            f"a mesh spec's file must be an absolute path (each process that makes the env reads it from its own "
            f"folder); got {spec['mesh']!r}; make the spec with envs.objects.mesh_spec"
        )
    expected = spec["sha256"]
    if path.is_file() and file_sha256(path) != expected:
        raise MeshError(
            f"mesh file {str(path)!r} changed since its spec was made (sha256 {expected[:12]}..., now "
            f"{file_sha256(path)[:12]}...); make a new spec with envs.objects.mesh_spec, so that results "
            "cached for the old file are not taken for the new one"
        )
    kwargs = {k: spec[k] for k in ("name", "scale", "family", "threshold") if k in spec}
    return load_mesh_object(path, cache_dir=cache_dir, **kwargs)


#: Factors to metres of the units mesh files come in.
_UNITS = (("metres", 1.0), ("millimetres", 0.001), ("centimetres", 0.01), ("inches", 0.0254))


def _unit_hint(raw_extent: float) -> str:
    """Which ``scale`` gives the file (``raw_extent`` across in its own units) a hand-held size."""
    fits = [(unit, f) for unit, f in _UNITS if 0.02 <= raw_extent * f <= 0.5]
    if not fits:
        return "pass scale=<the file's unit in metres> (e.g. 0.001 for millimetres)"
    options = ", ".join(f"scale={f:g} if it is in {unit} ({raw_extent * f:.3g} m across)" for unit, f in fits)
    return f"pass {options}"


def _close(mesh: trimesh.Trimesh) -> None:
    # (across texture seams and normals too: a file with texture coordinates, as most OBJ
    # exports have, splits its vertices at every seam, and a hole filler would close each
    # loose face with a back-to-back copy, a "watertight" mesh of no volume)
    mesh.merge_vertices(merge_tex=True, merge_norm=True)
    trimesh.repair.fill_holes(mesh)
    trimesh.repair.fix_normals(mesh)


def _rewind(mesh: trimesh.Trimesh) -> None:
    trimesh.repair.fix_winding(mesh)
    trimesh.repair.fix_normals(mesh)


#: What :func:`_repair` checks, in order: the property, its repair, and the problem left
#: when the repair fails (a watertight mesh can still have flipped faces).
_REPAIRS = (
    (
        "is_watertight", _close,
        "is not watertight and could not be repaired (open boundaries remain after merging "
        "vertices and filling holes); close it in a mesh editor, e.g. with a 'make manifold' "
        "or 'fill holes' tool, but give a cup or spatula modelled as one surface a wall "
        "thickness (e.g. a 'solidify' modifier) instead: filling a cup's opening closes its cavity",
    ),
    (
        "is_winding_consistent", _rewind,
        "has faces wound against their neighbours that could not be made consistent; "
        "recompute its normals in a mesh editor (e.g. 'recalculate normals')",
    ),
)


def _repair(mesh: trimesh.Trimesh, path: Path) -> trimesh.Trimesh:
    for prop, repair, problem in _REPAIRS:
        if not getattr(mesh, prop):
            repair(mesh)
        if not getattr(mesh, prop):
            raise MeshError(f"mesh {str(path)!r} {problem}")
    with np.errstate(divide="ignore", invalid="ignore"):  # (trimesh's centre of mass of a zero volume)
        volume = float(mesh.volume)
    if volume < 0:
        mesh.invert()
        volume = -volume
    # (CoACD crashes the process on a mesh that encloses nothing: refused before it runs)
    if not volume > 1e-9 * float(mesh.extents.max()) ** 3:
        raise MeshError(
            f"mesh {str(path)!r} encloses no volume after repair ({volume:.3g} m^3 for "
            f"{float(mesh.extents.max()):.3g} across): it is an open surface, or its faces come in "
            "back-to-back pairs; give a closed solid (close it in a mesh editor)"
        )
    return mesh


def _decompose_cached(
    path: Path, mesh: trimesh.Trimesh, threshold: float, cache_dir: str | os.PathLike[str] | None
) -> tuple[np.ndarray, ...]:
    digest = hashlib.sha256()
    digest.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    digest.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    digest.update(f"coacd|{threshold}".encode())
    folder = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    file = folder / "decompositions" / f"{digest.hexdigest()[:32]}.npz"
    if file.is_file():
        try:
            with np.load(file) as data:
                cached = tuple(data[f"piece_{i}"] for i in range(int(data["count"])))
            if cached and all(p.ndim == 2 and p.shape[1] == 3 and len(p) >= 4 for p in cached):
                return cached
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
            pass  # an unreadable entry (a disk error, an edit) is a miss: decomposed again, and replaced
    pieces = decompose(mesh, threshold=threshold)
    atomic_write(
        file, lambda handle: np.savez(handle, count=len(pieces), **{f"piece_{i}": p for i, p in enumerate(pieces)}),
        binary=True,
    )
    return pieces


def decompose(mesh: trimesh.Trimesh, *, threshold: float = 0.05, seed: int = 0) -> tuple[np.ndarray, ...]:
    """Approximate convex decomposition with CoACD: the vertices `(v_i, 3)` of each piece."""
    import coacd

    coacd.set_log_level("error")
    parts = coacd.run_coacd(
        coacd.Mesh(np.asarray(mesh.vertices), np.asarray(mesh.faces)),
        threshold=threshold,
        seed=seed,
    )
    return tuple(np.asarray(v, dtype=float) for v, _ in parts)
