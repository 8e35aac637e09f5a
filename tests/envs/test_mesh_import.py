"""Tests of user-mesh import."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from envs.errors import InvalidArgumentError, MeshError
from envs.objects import load_mesh_object


@pytest.mark.parametrize("suffix", [".stl", ".obj", ".ply"])
def test_import_roundtrip_and_cached_decomposition(tmp_path, suffix):
    mesh = trimesh.creation.box(extents=[0.08, 0.06, 0.04])
    path = tmp_path / f"block{suffix}"
    mesh.export(path)
    obj = load_mesh_object(path, cache_dir=tmp_path / "cache")
    assert obj.name == "block" and obj.family == "mesh"
    assert obj.mesh.is_watertight
    assert obj.mesh.volume == pytest.approx(0.08 * 0.06 * 0.04, rel=1e-6)
    assert obj.features["extent_x"] == pytest.approx(0.08)
    assert len(obj.convex_pieces) >= 1
    cached = list((tmp_path / "cache" / "decompositions").glob("*.npz"))
    assert len(cached) == 1
    again = load_mesh_object(path, cache_dir=tmp_path / "cache")
    for a, b in zip(obj.convex_pieces, again.convex_pieces):
        np.testing.assert_array_equal(a, b)
    # a damaged cache entry is a miss, decomposed again and replaced (it was a bare
    # numpy ValueError on every later load)
    cached[0].write_bytes(b"not a zip")
    repaired = load_mesh_object(path, cache_dir=tmp_path / "cache")
    for a, b in zip(obj.convex_pieces, repaired.convex_pieces):
        np.testing.assert_array_equal(a, b)
    assert cached[0].read_bytes()[:2] == b"PK"  # (rewritten as an npz)
    pts = obj.sample_volume(200, seed=0)
    assert pts.shape == (200, 3) and (np.abs(pts) <= [0.04, 0.03, 0.02]).all()


def test_millimetre_file_is_flagged_with_the_scale_to_use(tmp_path):
    path = tmp_path / "mm.stl"
    trimesh.creation.box(extents=[80.0, 60.0, 40.0]).export(path)
    # (an 80 mm part; the suggestion was once scale=0.01, which gave an accepted 0.8 m object)
    with pytest.raises(MeshError, match=r"80 m across .*; pass scale=0.001 if it is in millimetres \(0.08 m across\)$"):
        load_mesh_object(path, cache_dir=tmp_path)
    obj = load_mesh_object(path, scale=0.001, cache_dir=tmp_path)
    assert obj.mesh.extents.max() == pytest.approx(0.08)
    metres = tmp_path / "m.stl"
    trimesh.creation.box(extents=[0.08, 0.06, 0.04]).export(metres)
    with pytest.raises(MeshError, match=r"pass scale=1 if it is in metres \(0.08 m across\)"):
        load_mesh_object(metres, scale=0.001, cache_dir=tmp_path)


@pytest.mark.parametrize("kwargs, match", [
    ({"threshold": 0}, r"threshold must be a number in CoACD's range \[0.01, 1\]"),  # CoACD never ended
    ({"threshold": float("nan")}, "threshold must be a number in CoACD's range"),
    ({"scale": "0.001"}, "scale must be a positive number"),
    ({"scale": None}, "scale must be a positive number"),
])
def test_bad_scale_or_threshold_is_refused_before_any_work(tmp_path, kwargs, match):
    path = tmp_path / "m.stl"
    trimesh.creation.box(extents=[0.08, 0.06, 0.04]).export(path)
    with pytest.raises(MeshError, match=match):
        load_mesh_object(path, cache_dir=tmp_path / "cache", **kwargs)
    assert not (tmp_path / "cache").exists()


def test_hole_is_repaired(tmp_path):
    box = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    holed = trimesh.Trimesh(box.vertices, box.faces[:-1], process=False)
    path = tmp_path / "holed.obj"
    holed.export(path)
    assert load_mesh_object(path, cache_dir=tmp_path).mesh.is_watertight


def test_flipped_faces_of_a_watertight_mesh_are_rewound(tmp_path):
    box = trimesh.creation.box(extents=[0.05, 0.05, 0.05])
    faces = box.faces.copy()
    faces[:2] = faces[:2, ::-1]  # two triangles wound the wrong way: still watertight
    flipped = trimesh.Trimesh(box.vertices, faces, process=False)
    assert flipped.is_watertight and not flipped.is_winding_consistent
    path = tmp_path / "flipped.stl"
    flipped.export(path)
    mesh = load_mesh_object(path, cache_dir=tmp_path).mesh
    # (the volume was half the cube's, and the renderer dropped the flipped faces)
    assert mesh.is_winding_consistent and mesh.volume == pytest.approx(0.05**3, rel=1e-6)


def test_unrepairable_mesh(tmp_path):
    sheet = trimesh.Trimesh(
        [[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0], [0.1, 0.1, 0], [0.2, 0.0, 0.05]],
        [[0, 1, 2], [1, 3, 2], [1, 4, 3]],
    )
    path = tmp_path / "sheet.ply"
    sheet.export(path)
    with pytest.raises(MeshError, match="not watertight"):
        load_mesh_object(path, cache_dir=tmp_path)


def _uv_seamed_cube(path, half=0.03):
    """An OBJ of a closed box with texture coordinates of its own on each face, as mesh
    editors export: trimesh splits its 8 corners at every seam (24 vertices, open)."""
    corners = [(x, y, z) for x in (-half, half) for y in (-half, half) for z in (0.0, 2 * half)]
    quads = [[0, 2, 6, 4], [1, 5, 7, 3], [0, 4, 5, 1], [4, 6, 7, 5], [6, 2, 3, 7], [2, 0, 1, 3]]  # (outward)
    lines = [f"v {x} {y} {z}" for x, y, z in corners]
    faces = []
    for f, quad in enumerate(quads):
        lines += [f"vt {0.1 * f + 0.05 * a} {0.05 * b}" for a, b in ((0, 0), (1, 0), (1, 1), (0, 1))]
        v, t = [i + 1 for i in quad], [4 * f + k + 1 for k in range(4)]
        faces += [f"f {v[0]}/{t[0]} {v[1]}/{t[1]} {v[2]}/{t[2]}", f"f {v[0]}/{t[0]} {v[2]}/{t[2]} {v[3]}/{t[3]}"]
    path.write_text("\n".join(lines + faces) + "\n")


def test_a_texture_mapped_obj_and_a_flat_mesh(tmp_path, monkeypatch):
    path = tmp_path / "uv cube.obj"  # (a space in the name too)
    _uv_seamed_cube(path)
    raw = trimesh.load(path, force="mesh")
    assert len(raw.vertices) == 24 and not raw.is_watertight
    # merged across the seams, it is the closed box (it was closed by back-to-back faces
    # of no volume, on which CoACD crashed the process)
    obj = load_mesh_object(path, cache_dir=tmp_path / "cache")
    assert len(obj.mesh.vertices) == 8 and obj.mesh.is_watertight
    assert obj.mesh.volume == pytest.approx(0.06 * 0.06 * 0.06, rel=1e-6)
    # a mesh that encloses nothing is refused before the decomposition
    flat = tmp_path / "flat.obj"
    trimesh.Trimesh([[0, 0, 0], [0.05, 0, 0], [0, 0.05, 0]], [[0, 1, 2], [0, 2, 1]], process=False).export(flat)
    with pytest.raises(MeshError, match="encloses no volume after repair"):
        load_mesh_object(flat, cache_dir=tmp_path / "cache")
    # a path and a cache folder under ~, as mesh_spec reads them
    monkeypatch.setenv("HOME", str(tmp_path))
    again = load_mesh_object("~/uv cube.obj", cache_dir="~/cache")
    np.testing.assert_array_equal(again.convex_pieces[0], obj.convex_pieces[0])
    assert not (tmp_path / "~").exists()


def test_unreadable_files(tmp_path):
    bad = tmp_path / "garbage.stl"
    bad.write_bytes(b"\x00\x01 not a mesh at all")
    with pytest.raises(MeshError, match="garbage.stl"):
        load_mesh_object(bad, cache_dir=tmp_path)
    with pytest.raises(MeshError, match="does not exist"):
        load_mesh_object(tmp_path / "missing.obj", cache_dir=tmp_path)
    with pytest.raises(MeshError, match="suffix"):
        load_mesh_object(tmp_path / "model.fbx", cache_dir=tmp_path)
    (tmp_path / "folder.obj").mkdir()
    with pytest.raises(MeshError, match="is a folder, not a mesh file"):
        load_mesh_object(tmp_path / "folder.obj", cache_dir=tmp_path)
    # a NaN vertex: trimesh dropped the faces that used it, and the hole filling made another shape
    box = trimesh.creation.box(extents=[0.06] * 3)
    vertices = box.vertices.copy()
    vertices[0] = np.nan
    rows = [f"v {x} {y} {z}" for x, y, z in vertices.tolist()]
    rows += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in box.faces.tolist()]
    (tmp_path / "nan.obj").write_text("\n".join(rows) + "\n")
    with pytest.raises(MeshError, match=r"nan.obj' has 1 of its 8 vertices at NaN or inf coordinates"):
        load_mesh_object(tmp_path / "nan.obj", cache_dir=tmp_path)


def test_mesh_spec_builds_the_env_as_json_and_refuses_an_edited_file(tmp_path, monkeypatch):
    import json

    import gymnasium as gym

    import envs  # noqa: F401  (registers the ids)
    from envs.objects import load_mesh_spec, mesh_spec
    from sst_torch.runner import Job

    monkeypatch.setenv("SST_CACHE_DIR", str(tmp_path / "cache"))  # (the env decomposes into the default cache)
    path = tmp_path / "mug.stl"
    outline = np.array([[0, 0], [35, 0], [35, 90], [31, 90], [31, 6], [0, 6]], dtype=float)  # (a cup, in mm)
    trimesh.creation.revolve(outline, sections=32).export(path)
    spec = mesh_spec(path, scale=0.001)
    assert json.loads(json.dumps(spec)) == spec and spec["name"] == "mug" and spec["mesh"] == str(path.resolve())
    env = gym.make("sst/Pour-v1", objects=[spec], num_points=32)
    try:
        assert env.unwrapped.object_names == ("mug",)
        assert env.unwrapped.get_object("mug").mesh.extents.max() == pytest.approx(0.09)
        obs, _ = env.reset(seed=0)  # (the cup holds its particles: a cavity where a cup's is)
        assert obs.shape == (32, 3) and np.abs(obs).max() <= 0.09
    finally:
        env.close()
    # a runner job carries the spec; its key follows the file's content, not only its path
    job = Job("sst/Pour-v1", "mug", (0.0,) * 6, seed=0, env_kwargs={"objects": [spec]})
    trimesh.creation.revolve(outline * [1.0, 0.8], sections=32).export(path)  # (edited: 72 mm tall)
    edited = mesh_spec(path, scale=0.001)
    assert edited["sha256"] != spec["sha256"]
    assert Job("sst/Pour-v1", "mug", (0.0,) * 6, seed=0, env_kwargs={"objects": [edited]}).key != job.key
    with pytest.raises(MeshError, match=r"mug.stl' changed since its spec was made .*make a new spec"):
        load_mesh_spec(spec)
    assert load_mesh_spec(edited).mesh.extents[2] == pytest.approx(0.072)
    with pytest.raises(MeshError, match=r"whose keys \['colour'\] are unknown"):
        load_mesh_spec(edited | {"colour": "red"})
    with pytest.raises(MeshError, match=r"without \['mesh'\]"):
        load_mesh_spec({"name": "mug", "sha256": edited["sha256"]})
    with pytest.raises(MeshError, match=r"without \['sha256'\]"):  # (a hand-written spec: the cache would not follow the file)
        load_mesh_spec({"mesh": edited["mesh"]})
    with pytest.raises(MeshError, match=r"whose \['mesh', 'name'\] are not text"):
        load_mesh_spec(edited | {"mesh": 5, "name": 7})
    with pytest.raises(MeshError, match="must be an absolute path .*got 'mug.stl'"):
        load_mesh_spec(edited | {"mesh": "mug.stl"})
    with pytest.raises(MeshError, match="name must be text; got 7"):
        mesh_spec(path, name=7)
    with pytest.raises(MeshError, match="scale must be a positive number"):
        mesh_spec(path, scale="0.001")
    assert type(mesh_spec(path, scale=np.float32(0.001))["scale"]) is float  # (JSON, as a job key needs)
    with pytest.raises(InvalidArgumentError, match=r"got one mesh spec .*\(use \[spec\]\)"):
        gym.make("sst/Pour-v1", objects=edited)
    with pytest.raises(MeshError, match="does not exist"):
        mesh_spec(tmp_path / "missing.obj")
    with pytest.raises(MeshError, match="suffix '.fbx'"):
        mesh_spec(tmp_path / "model.fbx")
