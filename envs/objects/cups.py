"""The procedural cup family: watertight solids of revolution with an open cavity.

Use :func:`make_cup` to build one cup from :class:`CupParams`, and
:func:`random_cup_params` to draw natural variation. The catalogue in
:mod:`envs.objects.catalogue` holds the default cups.

Frame: the origin is at the centre of the base, ``z`` is the cup's axis (up), and the
opening is at ``z = height``. The cavity is not part of the volume.

Profile: the outer radius rises from the base radius to the maximum radius at
``widest_height`` along ``t ** lower_exponent`` (``1`` is a straight taper, ``< 1``
bulges outwards, ``> 1`` flares near the top) and then falls to the lip radius along
``s ** 2``. The wall has a constant horizontal thickness ``wall``, and the cavity's
floor is at ``z = bottom``.
"""

from __future__ import annotations

import numbers
from dataclasses import asdict, dataclass

import numpy as np
import trimesh

from envs.errors import ParameterError
from envs.objects.base import SSTObject
from envs.sampling import _check_count, as_generator

#: Valid ranges of each parameter, in metres (the exponent is unitless).
CUP_RANGES: dict[str, tuple[float, float]] = {
    "height": (0.05, 0.16),
    "max_diameter": (0.045, 0.11),
    "lip_diameter": (0.035, 0.11),
    "widest_height": (0.01, 0.16),
    "base_diameter": (0.025, 0.11),
    "wall": (0.002, 0.008),
    "bottom": (0.003, 0.015),
    "lower_exponent": (0.4, 2.5),
}

#: The smallest inner radius, so that particles fit in every part of the cavity.
MIN_INNER_RADIUS = 0.01

#: Names of the hand-picked (FSST) features, in order.
CUP_FEATURES = ("height", "max_diameter", "lip_diameter", "widest_height")

_SECTIONS = 48  # facets around the axis of the mesh
_PROFILE_SAMPLES = 24  # profile points along the height
_PIECE_SECTORS = 16  # convex pieces around the axis
_PIECE_BANDS = 6  # convex pieces along the height


@dataclass(frozen=True)
class CupParams:
    """Parameters of one cup, in metres.

    Attributes:
        height: Total height.
        max_diameter: Largest outer diameter.
        lip_diameter: Outer diameter at the rim; at most ``max_diameter``.
        widest_height: Height of the widest point, in ``(0, height]``.
        base_diameter: Outer diameter of the base; at most ``max_diameter``.
        wall: Horizontal wall thickness.
        bottom: Thickness of the bottom.
        lower_exponent: Shape of the lower profile (``1`` straight, ``< 1`` bulged,
            ``> 1`` flared).
    """

    height: float
    max_diameter: float
    lip_diameter: float
    widest_height: float
    base_diameter: float
    wall: float = 0.004
    bottom: float = 0.006
    lower_exponent: float = 1.0

    def __post_init__(self) -> None:
        for key, (lo, hi) in CUP_RANGES.items():
            value = getattr(self, key)
            unit = "" if key == "lower_exponent" else " m"
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ParameterError(f"cup parameter {key} must be a number{' (in' + unit + ')' if unit else ''}; got {value!r}")
            if not np.isfinite(value) or not lo <= value <= hi:
                raise ParameterError(
                    f"cup parameter {key}={value!r} is outside its range [{lo}, {hi}]{unit}"
                )
        if self.lip_diameter > self.max_diameter + 1e-12:
            raise ParameterError(
                f"lip_diameter={self.lip_diameter} exceeds max_diameter={self.max_diameter}; "
                "the widest point must be at least as wide as the lip"
            )
        if self.base_diameter > self.max_diameter + 1e-12:
            raise ParameterError(
                f"base_diameter={self.base_diameter} exceeds max_diameter={self.max_diameter}"
            )
        if not 0 < self.widest_height <= self.height:
            raise ParameterError(
                f"widest_height={self.widest_height} must lie in (0, height={self.height}]"
            )
        if self.widest_height >= self.height and abs(self.lip_diameter - self.max_diameter) > 1e-12:
            # (the profile then ends at its widest point: the lip is max_diameter wide)
            raise ParameterError(
                f"a cup whose widest point is the rim (widest_height={self.widest_height} = height) "
                f"has lip_diameter = max_diameter; got lip_diameter={self.lip_diameter}, "
                f"max_diameter={self.max_diameter}: set them equal, or lower widest_height"
            )
        if self.widest_height < self.height and self.lip_diameter >= self.max_diameter:
            raise ParameterError(
                "a cup whose widest point is below the rim needs lip_diameter < "
                f"max_diameter; got lip_diameter={self.lip_diameter}, "
                f"max_diameter={self.max_diameter}"
            )
        if self.bottom >= 0.5 * self.height:
            raise ParameterError(
                f"bottom={self.bottom} must be less than half the height={self.height}"
            )
        z = np.linspace(self.bottom, self.height, 64)
        inner = outer_radius(self, z) - self.wall
        if inner.min() < MIN_INNER_RADIUS:
            raise ParameterError(
                f"the cavity is only {inner.min():.4f} m wide in radius at its narrowest; "
                f"it must be at least {MIN_INNER_RADIUS} m: use a thinner wall or wider cup"
            )


def outer_radius(params: CupParams, z: np.ndarray) -> np.ndarray:
    """The smooth outer radius of the profile at heights ``z`` (clipped to the cup)."""
    z = np.clip(np.asarray(z, dtype=float), 0.0, params.height)
    r_b, r_m, r_l = params.base_diameter / 2, params.max_diameter / 2, params.lip_diameter / 2
    h_w, h = params.widest_height, params.height
    t = np.clip(z / h_w, 0.0, 1.0)
    lower = r_b + (r_m - r_b) * t**params.lower_exponent
    if h_w >= h:
        return lower
    s = np.clip((z - h_w) / (h - h_w), 0.0, 1.0)
    upper = r_m - (r_m - r_l) * s**2
    return np.where(z <= h_w, lower, upper)


def _profile_heights(params: CupParams) -> np.ndarray:
    z = np.linspace(0.0, params.height, _PROFILE_SAMPLES + 1)
    z = np.union1d(z, [params.widest_height, params.bottom])
    return z


@dataclass(frozen=True, eq=False)
class CupObject(SSTObject):
    """A procedural cup, with an exact volume sampler for its faceted mesh."""

    def sample_volume(self, n: int, seed: int | np.random.Generator | None = 0) -> np.ndarray:
        """Exactly ``n`` points uniform in the cup's solid (walls and bottom)."""
        n = _check_count(n)
        rng = as_generator(seed)
        prof = self.params["profile"]
        z_out, r_out = prof["z_outer"], prof["r_outer"]
        z_in, r_in = prof["z_inner"], prof["r_inner"]
        height, bottom = float(z_out[-1]), float(z_in[0])
        r_max = float(r_out.max())
        sector = 2 * np.pi / _SECTIONS
        out, count = [], 0
        while count < n:
            m = max(4 * (n - count), 256)
            z = rng.uniform(0.0, height, m)
            r = r_max * np.sqrt(rng.uniform(0.0, 1.0, m))
            phi = rng.uniform(0.0, 2 * np.pi, m)
            # The faceted surface is the profile scaled radially by this factor.
            local = np.mod(phi, sector) - sector / 2
            r_eff = r * np.cos(local) / np.cos(sector / 2)
            inside = r_eff <= np.interp(z, z_out, r_out)
            cavity = (z > bottom) & (r_eff < np.interp(z, z_in, r_in))
            keep = inside & ~cavity
            pts = np.stack([r[keep] * np.cos(phi[keep]), r[keep] * np.sin(phi[keep]), z[keep]], 1)
            out.append(pts)
            count += len(pts)
        return np.concatenate(out)[:n]


def make_cup(params: CupParams, *, name: str = "cup") -> CupObject:
    """Build the mesh, convex decomposition and features of a cup.

    Args:
        params: The cup's parameters.
        name: The object's name.

    Returns:
        A :class:`CupObject` whose mesh is watertight, with the cavity open at the top.
    """
    z_all = _profile_heights(params)
    r_all = outer_radius(params, z_all)
    z_in = z_all[z_all >= params.bottom]
    r_in = outer_radius(params, z_in) - params.wall
    # Closed (r, z) outline: along the base, up the outside, over the rim, down the
    # inside, then back to the axis along the cavity floor.
    outline = np.concatenate(
        [
            [[0.0, 0.0]],
            np.stack([r_all, z_all], 1),
            np.stack([r_in[::-1], z_in[::-1]], 1),
            [[0.0, params.bottom]],
        ]
    )
    mesh = trimesh.creation.revolve(outline, sections=_SECTIONS)
    mesh.merge_vertices()
    if not mesh.is_watertight:  # pragma: no cover - guards the construction above
        raise ParameterError(f"cup {name!r} did not produce a watertight mesh: {params}")
    features = {
        "height": params.height,
        "max_diameter": params.max_diameter,
        "lip_diameter": params.lip_diameter,
        "widest_height": params.widest_height,
    }
    record = asdict(params)
    record["profile"] = {
        "z_outer": z_all,
        "r_outer": r_all,
        "z_inner": z_in,
        "r_inner": r_in,
    }
    return CupObject(
        name=name,
        family="cup",
        mesh=mesh,
        convex_pieces=_cup_pieces(params, z_all, r_all),
        features=features,
        params=record,
    )


def _ring(r: np.ndarray, z: np.ndarray, phis: np.ndarray) -> np.ndarray:
    """Points at radii ``r`` and heights ``z`` (paired) for every angle in ``phis``."""
    r = np.asarray(r, float)[:, None]
    z = np.broadcast_to(np.asarray(z, float)[:, None], (len(r), len(phis)))
    return np.stack([r * np.cos(phis), r * np.sin(phis), z], -1).reshape(-1, 3)


def _cup_pieces(params: CupParams, z_all: np.ndarray, r_all: np.ndarray) -> tuple[np.ndarray, ...]:
    """Convex decomposition: a base disc, then wall slabs by angular sector and band.

    The slabs are convex hulls of a few profile points at the sector's two edge angles,
    so they follow the cup's outline; their inner faces are chords, which intrude into
    the cavity by at most ``r * (1 - cos(pi / 16))`` (about 2 % of the radius).
    """
    pieces = []
    phis_full = np.linspace(0, 2 * np.pi, 2 * _PIECE_SECTORS, endpoint=False)
    base_z = z_all[z_all <= params.bottom]
    pieces.append(_ring(outer_radius(params, base_z), base_z, phis_full))
    band_edges = np.linspace(params.bottom, params.height, _PIECE_BANDS + 1)
    sector_edges = np.linspace(0, 2 * np.pi, _PIECE_SECTORS + 1)
    for b0, b1 in zip(band_edges[:-1], band_edges[1:]):
        z = np.union1d([b0, b1], z_all[(z_all > b0) & (z_all < b1)])
        r_o = outer_radius(params, z)
        r_i = r_o - params.wall
        for a0, a1 in zip(sector_edges[:-1], sector_edges[1:]):
            phis = np.array([a0, a1])
            pieces.append(np.concatenate([_ring(r_o, z, phis), _ring(r_i, z, phis)]))
    return tuple(pieces)


def random_cup_params(rng: np.random.Generator) -> CupParams:
    """Draw one cup from the family's natural variation: tapered, flared or bulged."""
    style = rng.choice(["tapered", "flared", "bulged"])
    height = rng.uniform(0.07, 0.14)
    max_d = rng.uniform(0.06, 0.10)
    wall = rng.uniform(0.003, 0.006)
    bottom = rng.uniform(0.004, 0.010)
    base_d = max_d * rng.uniform(0.55, 0.95)
    if style == "bulged":
        widest = height * rng.uniform(0.3, 0.7)
        lip_d = max_d * rng.uniform(0.7, 0.92)
        exponent = rng.uniform(0.45, 0.8)
    else:
        widest = height
        lip_d = max_d
        exponent = 1.0 if style == "tapered" else rng.uniform(1.5, 2.4)
    # Keep the cavity wide enough everywhere.
    base_d = max(base_d, 2 * (MIN_INNER_RADIUS + wall) + 0.004)
    lip_d = max(lip_d, min(max_d - 1e-4, 2 * (MIN_INNER_RADIUS + wall) + 0.004))
    return CupParams(
        height=round(height, 4),
        max_diameter=round(max_d, 4),
        lip_diameter=round(lip_d, 4) if style == "bulged" else round(max_d, 4),
        widest_height=round(widest, 4) if style == "bulged" else round(height, 4),
        base_diameter=round(min(base_d, max_d), 4),
        wall=round(wall, 4),
        bottom=round(bottom, 4),
        lower_exponent=round(float(exponent), 3),
    )


def generate_cups(n: int, seed: int = 0, *, prefix: str = "gen_cup") -> list[CupObject]:
    """Make ``n`` random cups from a seed; the same seed gives the same cups."""
    n = _check_count(n, "cups")
    rng = np.random.default_rng(seed)
    return [make_cup(random_cup_params(rng), name=f"{prefix}_{seed}_{i:04d}") for i in range(n)]
