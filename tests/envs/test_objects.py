"""Tests of the procedural cup and spatula families and the catalogue."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial import ConvexHull

import envs
from envs.errors import ParameterError, UnknownObjectError
from envs.objects import CupParams, SpatulaParams, generate_cups, generate_spatulas, get_object
from envs.objects.catalogue import cup_params, spatula_params
from envs.objects.cups import CUP_FEATURES, outer_radius
from envs.objects.spatulas import SPATULA_FEATURES

ALL = envs.CUPS + envs.SPATULAS


def test_catalogue_has_twelve_stable_names_each():
    assert len(envs.CUPS) == 12 and len(envs.SPATULAS) == 12
    assert len(set(ALL)) == 24
    assert envs.CUPS[0] == "cup_tumbler" and envs.SPATULAS[0] == "spatula_fish"


@pytest.mark.parametrize("name", ALL)
def test_catalogue_objects_are_watertight_volumes(name):
    obj = get_object(name)
    assert obj.mesh.is_watertight and obj.mesh.is_volume
    assert obj.mesh.volume > 0
    assert obj.name == name


@pytest.mark.parametrize("name", ALL)
def test_convex_pieces_are_convex_and_within_bounds(name):
    obj = get_object(name)
    lo, hi = obj.bounds
    tol = 1e-6  # the boolean union rounds vertices to float32
    volume = 0.0
    for piece in obj.convex_pieces:
        hull = ConvexHull(piece)
        assert hull.volume > 0
        assert (piece >= lo - tol).all() and (piece <= hi + tol).all()
        volume += hull.volume
    # PyBullet collides with each piece's hull: a non-convex piece would be filled in (a
    # hulled cavity or bend adds volume), so the hulls must add up to the mesh's volume
    # (measured 0.98-1.04 over the catalogue; a point set always lies in its own hull, the
    # check this replaced)
    assert 0.95 < volume / obj.mesh.volume < 1.06


@pytest.mark.parametrize("name", envs.CUPS)
def test_cup_pieces_leave_the_cavity_open(name):
    obj = get_object(name)
    p = cup_params(name)
    # A point on the axis, halfway up the cavity, is in no convex piece.
    probe = np.array([0.0, 0.0, 0.5 * (p.bottom + p.height)])
    for piece in obj.convex_pieces:
        eq = ConvexHull(piece).equations
        assert not (probe @ eq[:, :3].T + eq[:, 3] <= 0).all()
    # The pieces' union covers most of the solid's volume.
    total = sum(ConvexHull(piece).volume for piece in obj.convex_pieces)
    assert 0.9 * obj.mesh.volume < total < 1.1 * obj.mesh.volume


@pytest.mark.parametrize("name", envs.CUPS)
def test_cup_features_match_the_mesh(name):
    obj = get_object(name)
    assert tuple(obj.features) == CUP_FEATURES
    v = obj.mesh.vertices
    radius = np.hypot(v[:, 0], v[:, 1])
    assert obj.features["height"] == pytest.approx(v[:, 2].max() - v[:, 2].min(), abs=1e-6)
    assert obj.features["max_diameter"] == pytest.approx(2 * radius.max(), abs=1e-6)
    top = np.isclose(v[:, 2], v[:, 2].max())
    assert obj.features["lip_diameter"] == pytest.approx(2 * radius[top].max(), abs=1e-6)
    widest = v[np.isclose(radius, radius.max()), 2]
    assert obj.features["widest_height"] == pytest.approx(widest.min(), abs=1e-6)
    # The frame: base centre at the origin, z up.
    assert v[:, 2].min() == pytest.approx(0.0, abs=1e-12)
    assert np.abs(obj.mesh.bounds.mean(0)[:2]).max() < 1e-9


@pytest.mark.parametrize("name", envs.SPATULAS)
def test_spatula_features_match_the_mesh(name):
    obj = get_object(name)
    p = spatula_params(name)
    assert tuple(obj.features) == SPATULA_FEATURES
    v = obj.mesh.vertices
    head = v[v[:, 0] > -p.head_length / 2 + 1e-6]
    assert head[:, 2].min() == pytest.approx(0.0, abs=1e-6)
    assert head[:, 2].max() == pytest.approx(obj.features["head_thickness"], abs=1e-6)
    assert v[:, 0].max() - (-p.head_length / 2) == pytest.approx(obj.features["head_length"], abs=1e-6)
    assert np.ptp(v[:, 1]) == pytest.approx(obj.features["head_width"], abs=1e-6)
    # Tip angle from the bevel's slope.
    top = head[np.isclose(head[:, 2], p.head_thickness)]
    bevel = v[:, 0].max() - top[:, 0].max()
    assert np.degrees(np.arctan2(p.head_thickness, bevel)) == pytest.approx(obj.features["tip_angle"], abs=0.05)
    # Handle angle from the normal of the handle's end face (its 4 lowest-x corners).
    end = v[np.argsort(v[:, 0])[:4]]
    normal = np.linalg.svd(end - end.mean(0))[2][-1]
    angle = np.degrees(np.arctan2(abs(normal[2]), abs(normal[0])))
    assert angle == pytest.approx(obj.features["handle_angle"], abs=0.01)
    # One solid: the neck meets the handle's whole start face (in catalogue 0.2 it met
    # only the face's lower edge, and the mesh had two bodies)
    assert obj.mesh.body_count == 1
    handle_start = obj.convex_pieces[2][:4]
    neck = obj.convex_pieces[1]
    assert len(np.unique(neck.round(9), axis=0)) == 8
    for corner in handle_start:
        assert np.abs(neck - corner).max(axis=1).min() < 1e-9


def test_families_vary_naturally():
    cups = generate_cups(30, seed=3)
    feats = np.array([[c.features[k] for k in CUP_FEATURES] for c in cups])
    assert (feats.std(0) > 0).all()
    styles = {
        "bulged": sum(c.params["widest_height"] < c.params["height"] for c in cups),
        "flared": sum(c.params["lower_exponent"] > 1.2 for c in cups),
        "tapered": sum(c.params["lower_exponent"] == 1.0 for c in cups),
    }
    assert all(count > 0 for count in styles.values()), styles


def test_generator_is_seeded_and_scales_to_510_spatulas():
    a = generate_spatulas(510, seed=7)
    b = generate_spatulas(3, seed=7)
    assert len(a) == 510 and len({s.name for s in a}) == 510
    for x, y in zip(a[:3], b):
        assert x.params == y.params
        np.testing.assert_array_equal(x.mesh.vertices, y.mesh.vertices)
    assert generate_spatulas(1, seed=8)[0].params != a[0].params
    assert all(s.mesh.is_watertight and s.mesh.body_count == 1 for s in a[::50])


@pytest.mark.parametrize("n", [-1, 0, 2.5, True])
def test_a_bad_object_count_names_the_objects(n):
    with pytest.raises(ParameterError, match=rf"number of spatulas must be a positive integer; got {n!r}"):
        generate_spatulas(n)
    with pytest.raises(ParameterError, match=rf"number of cups must be a positive integer; got {n!r}"):
        generate_cups(n)


def test_outer_radius_is_widest_at_widest_height():
    p = cup_params("cup_barrel")
    z = np.linspace(0, p.height, 1001)
    r = outer_radius(p, z)
    assert z[np.argmax(r)] == pytest.approx(p.widest_height, abs=p.height / 1000)


def test_unknown_object_lists_valid_names():
    with pytest.raises(UnknownObjectError, match="cup_tumbler") as info:
        get_object("cup_nonexistent")
    assert isinstance(info.value, KeyError)
    assert "cup_nonexistent" in str(info.value)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"height": 0.5}, "height=0.5"),
        ({"lip_diameter": 0.09, "max_diameter": 0.08}, "lip_diameter"),
        ({"wall": 0.03}, "wall"),
        ({"widest_height": 0.2}, "widest_height"),
        # a rim at the widest point is max_diameter wide: a narrower lip was silently ignored
        ({"lip_diameter": 0.05}, r"widest point is the rim .* got lip_diameter=0.05, max_diameter=0.08"),
        ({"height": float("nan")}, "height"),
        ({"height": 10.0}, r"height=10.0 is outside its range \[0.05, 0.16\] m$"),  # (a cup given in cm)
        ({"height": "0.1"}, r"height must be a number \(in m\); got '0.1'"),
    ],
)
def test_cup_parameters_out_of_range(kwargs, match):
    base = dict(
        height=0.1, max_diameter=0.08, lip_diameter=0.08, widest_height=0.1, base_diameter=0.06
    )
    base.update(kwargs)
    with pytest.raises(ParameterError, match=match):
        CupParams(**base)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"handle_angle": 80.0}, r"handle_angle=80.0 is outside its range \[0.0, 60.0\] deg"),
        ({"head_width": None}, r"head_width must be a number \(in m\); got None"),
        ({"head_width": 0.5}, "head_width"),
        ({"tip_angle": 5.0, "head_thickness": 0.008, "head_length": 0.04}, "bevel"),
    ],
)
def test_spatula_parameters_out_of_range(kwargs, match):
    base = dict(
        handle_angle=15.0, head_thickness=0.003, head_length=0.1, head_width=0.08, tip_angle=20.0,
        handle_length=0.18,
    )
    base.update(kwargs)
    with pytest.raises(ParameterError, match=match):
        SpatulaParams(**base)


def test_objects_are_picklable():
    import pickle

    obj = get_object("spatula_fish")
    back = pickle.loads(pickle.dumps(obj))
    np.testing.assert_array_equal(back.sample_volume(50, 1), obj.sample_volume(50, 1))
    assert isinstance(back.mesh, trimesh.Trimesh)


def test_a_random_spatula_draw_with_too_long_a_bevel_is_drawn_again(monkeypatch):
    # seed 35's 20 draws hold one whose bevel is longer than half its head, which
    # SpatulaParams refuses; generate_spatulas(20, seed=35) raised ParameterError
    from envs.objects import spatulas

    refused, accepted = [], []
    real = spatulas.SpatulaParams

    def counting(**values):
        try:
            out = real(**values)
        except ParameterError:
            refused.append(values)
            raise
        accepted.append(out)
        return out

    monkeypatch.setattr(spatulas, "SpatulaParams", counting)
    rng = np.random.default_rng(35)
    params = [spatulas.random_spatula_params(rng) for _ in range(20)]
    # exactly the one refused draw was drawn again, and every draw returned is a valid one
    assert len(refused) == 1 and params == accepted and len(params) == 20
