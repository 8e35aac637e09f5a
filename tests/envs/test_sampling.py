"""Tests of volume and surface sampling."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

import envs
from envs.errors import MeshError, ParameterError
from envs.objects import get_object
from envs.sampling import sample_surface, sample_volume


def _inside(mesh: trimesh.Trimesh, pts: np.ndarray) -> np.ndarray:
    # trimesh's signed distance is positive inside; ray-based containment is flaky on
    # points within a micron of the surface, so use the distance with a tolerance.
    return trimesh.proximity.signed_distance(mesh, pts) > -1e-7


@pytest.mark.parametrize("name", ["cup_tumbler", "cup_belly", "spatula_fish", "spatula_steep"])
def test_family_volume_samples_are_exact_in_count_seeded_and_inside(name):
    obj = get_object(name)
    a = obj.sample_volume(1500, seed=4)
    b = obj.sample_volume(1500, seed=4)
    c = obj.sample_volume(1500, seed=5)
    assert a.shape == (1500, 3)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert _inside(obj.mesh, a[:300]).all()


def test_cup_volume_samples_avoid_the_cavity_and_fill_the_wall():
    obj = get_object("cup_pint")
    p = obj.params
    pts = obj.sample_volume(3000, seed=0)
    r = np.hypot(pts[:, 0], pts[:, 1])
    in_cavity = (pts[:, 2] > p["bottom"] + 1e-6) & (
        r < np.interp(pts[:, 2], p["profile"]["z_inner"], p["profile"]["r_inner"]) * 0.98
    )
    assert not in_cavity.any()
    # Uniform in volume: the bottom disc's share of the points matches its volume share.
    bottom_share = (pts[:, 2] < p["bottom"]).mean()
    # Volume of the faceted disc below the cavity floor: pi r^2 dz, times the
    # area ratio of a regular 48-gon to its circumscribed circle.
    z = np.linspace(0.0, p["bottom"], 200)
    r = np.interp(z, p["profile"]["z_outer"], p["profile"]["r_outer"])
    facet = 48 / (2 * np.pi) * np.sin(2 * np.pi / 48)
    disc = facet * np.pi * np.sum((r[1:] ** 2 + r[:-1] ** 2) / 2 * np.diff(z))
    assert bottom_share == pytest.approx(disc / obj.mesh.volume, abs=0.02)


class _CountingGenerator(np.random.Generator):
    """A real PCG64 generator that records the size of every ``uniform`` draw."""

    def __init__(self, seed: int) -> None:
        super().__init__(np.random.PCG64(seed))
        self.sizes: list[int] = []

    def uniform(self, low=0.0, high=1.0, size=None):
        self.sizes.append(int(np.prod(size)))
        return super().uniform(low, high, size)


@pytest.mark.parametrize("name", envs.CUPS)
def test_cup_sampler_rejection_work_is_bounded(name):
    # Speed is timed (in whole episodes) by scripts/bench_sim.py; here the work is counted. It
    # draws candidates uniformly in the cylinder of radius r_max around the faceted cup
    # and keeps those in the solid, so it needs about 1/p candidates per point, p the
    # solid's share of that cylinder. Its last round overshoots by at most one round
    # (measured <= 1.09/p over the catalogue); 1.3/p catches a sampler that draws in
    # the square box around the cylinder (4/pi more: >= 1.32/p on some seed of every cup).
    obj = get_object(name)
    prof = obj.params["profile"]
    cylinder = np.pi * prof["r_outer"].max() ** 2 * prof["z_outer"][-1]
    p = obj.mesh.volume / cylinder
    n = 1500
    rounds = []
    for seed in range(20):
        rng = _CountingGenerator(seed)
        pts = obj.sample_volume(n, seed=rng)
        # The counting generator is the same stream as an integer seed.
        np.testing.assert_array_equal(pts, obj.sample_volume(n, seed=seed))
        assert len(rng.sizes) % 3 == 0  # z, r and phi per round, all the same size
        candidates = rng.sizes[::3]
        # (the counter sees the sampler's draws: at least the n points kept, so the
        # bounds below cannot hold vacuously)
        assert candidates and sum(candidates) >= n
        assert rng.sizes[1::3] == candidates == rng.sizes[2::3]
        assert sum(candidates) <= 1.3 * n / p
        rounds.append(len(candidates))
    # Each round draws 4x the points still missing (at least 256), so the shortfall
    # shrinks by about (1 - 4p) per round: for the thinnest cup (p = 0.115) ~5 rounds
    # to get under 64 missing, then ~3 rounds of 256 (measured worst: 9). A sampler
    # that drew only the shortfall needs 9-22 rounds (11 on cup_jar).
    assert max(rounds) <= 12
    if name == "cup_jar":  # p = 0.23: 1500 -> ~140 -> ~14 -> done
        assert max(rounds) <= 5


def test_generic_volume_sampler_on_a_box():
    box = trimesh.creation.box(extents=[0.1, 0.05, 0.02])
    pts = sample_volume(box, 400, seed=1)
    assert pts.shape == (400, 3)
    assert (np.abs(pts) <= [0.05, 0.025, 0.01]).all()
    np.testing.assert_array_equal(pts, sample_volume(box, 400, seed=1))
    # Uniform: the mean is near the centre.
    assert np.abs(pts.mean(0)).max() < 0.006


def test_volume_sampling_rejects_open_meshes():
    box = trimesh.creation.box()
    open_box = trimesh.Trimesh(box.vertices, box.faces[:-2])
    with pytest.raises(MeshError, match="watertight"):
        sample_volume(open_box, 10)


@pytest.mark.parametrize("n", [0, -3, 2.5, True])
def test_bad_counts(n):
    with pytest.raises(ParameterError, match="positive integer"):
        get_object("cup_mug").sample_volume(n)
    # max_rounds too: 0 used to say "found only 0 of 10 points ... the mesh may be inside-out"
    with pytest.raises(ParameterError, match=r"the number of rounds \(max_rounds\) must be a positive integer; got"):
        sample_volume(trimesh.creation.box(), 10, max_rounds=n)


def test_surface_samples():
    obj = get_object("cup_squat")
    pts = sample_surface(obj.mesh, 500, seed=2)
    assert pts.shape == (500, 3)
    np.testing.assert_array_equal(pts, obj.sample_surface(500, seed=2))
    dist = np.abs(trimesh.proximity.signed_distance(obj.mesh, pts[:100]))
    assert dist.max() < 1e-6


def test_package_reexports_the_catalogue_and_registry():
    # Counts and names are checked in test_objects.py; here the package's own surface.
    import envs.objects
    import envs.registration

    assert sorted(envs.__all__) == ["CUPS", "ENV_IDS", "SPATULAS", "get_object"]
    assert envs.CUPS is envs.objects.CUPS and envs.SPATULAS is envs.objects.SPATULAS
    assert envs.get_object is envs.objects.get_object
    assert envs.ENV_IDS is envs.registration.ENV_IDS
