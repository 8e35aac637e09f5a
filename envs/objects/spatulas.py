"""The procedural spatula family: a flat head with a bevelled tip, a neck and a handle.

Use :func:`make_spatula` to build one spatula from :class:`SpatulaParams`, and
:func:`generate_spatulas` for any number of random ones.

Frame: the origin is at the centre of the bottom face of the head, ``x`` runs along the
head towards the tip, ``z`` is the head's normal (up), and the handle leaves the back
of the head towards ``-x``, rising at ``handle_angle`` above the head's plane. The
bottom face of the head lies in ``z = 0``.

The solid is the union of three convex pieces (head, neck, handle), so its convex
decomposition is exact.
"""

from __future__ import annotations

import numbers
from dataclasses import asdict, dataclass

import numpy as np
import trimesh

from envs.errors import ParameterError
from envs.objects.base import SSTObject, convex_hull_mesh, sample_union_of_convex
from envs.sampling import _check_count, as_generator

#: Valid ranges: metres, and degrees for the angles.
SPATULA_RANGES: dict[str, tuple[float, float]] = {
    "handle_angle": (0.0, 60.0),
    "head_thickness": (0.0015, 0.008),
    "head_length": (0.04, 0.16),
    "head_width": (0.035, 0.13),
    "tip_angle": (5.0, 60.0),
    "handle_length": (0.08, 0.30),
}

#: Names of the hand-picked (FSST) features, in order.
SPATULA_FEATURES = ("handle_angle", "head_thickness", "head_length", "head_width", "tip_angle")

#: Fixed dimensions of the handle's cross-section and of the neck, in metres.
HANDLE_WIDTH = 0.02
HANDLE_THICKNESS = 0.01
NECK_LENGTH = 0.015


@dataclass(frozen=True)
class SpatulaParams:
    """Parameters of one spatula.

    Attributes:
        handle_angle: Angle of the handle above the head's plane, in degrees.
        head_thickness: Thickness of the head, in metres.
        head_length: Length of the head along ``x``, tip included, in metres.
        head_width: Width of the head along ``y``, in metres.
        tip_angle: Bevel angle of the leading edge, in degrees (the top face slopes
            down to a sharp edge at the tip over ``head_thickness / tan(tip_angle)``).
        handle_length: Length of the handle, in metres.
    """

    handle_angle: float
    head_thickness: float
    head_length: float
    head_width: float
    tip_angle: float
    handle_length: float

    def __post_init__(self) -> None:
        for key, (lo, hi) in SPATULA_RANGES.items():
            value = getattr(self, key)
            unit = " deg" if key.endswith("angle") else " m"
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise ParameterError(f"spatula parameter {key} must be a number{' (in' + unit + ')' if unit else ''}; got {value!r}")
            if not np.isfinite(value) or not lo <= value <= hi:
                raise ParameterError(
                    f"spatula parameter {key}={value!r} is outside its range [{lo}, {hi}]{unit}"
                )
        if self.bevel_length >= 0.5 * self.head_length:
            raise ParameterError(
                f"tip_angle={self.tip_angle} gives a bevel of {self.bevel_length:.4f} m, "
                f"more than half the head_length={self.head_length}; use a larger tip_angle"
            )
        if self.head_width <= HANDLE_WIDTH:
            raise ParameterError(
                f"head_width={self.head_width} must exceed the handle width {HANDLE_WIDTH}"
            )

    @property
    def bevel_length(self) -> float:
        """Length of the bevelled tip along ``x``, in metres."""
        return self.head_thickness / np.tan(np.radians(self.tip_angle))


@dataclass(frozen=True, eq=False)
class SpatulaObject(SSTObject):
    """A procedural spatula, with an exact sampler over its three convex pieces."""

    def sample_volume(self, n: int, seed: int | np.random.Generator | None = 0) -> np.ndarray:
        """Exactly ``n`` points uniform in the spatula's solid."""
        n = _check_count(n)
        return sample_union_of_convex(self.convex_pieces, n, as_generator(seed))


def _box(center: np.ndarray, axes: np.ndarray, half: np.ndarray) -> np.ndarray:
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float)
    return center + (signs * half) @ axes


def spatula_pieces(params: SpatulaParams) -> tuple[np.ndarray, ...]:
    """The head, neck and handle as convex vertex sets `(v_i, 3)` in the spatula frame."""
    half_l, half_w, t = params.head_length / 2, params.head_width / 2, params.head_thickness
    head = np.array(
        [
            [-half_l, -half_w, 0.0],
            [-half_l, half_w, 0.0],
            [-half_l, -half_w, t],
            [-half_l, half_w, t],
            [half_l - params.bevel_length, -half_w, t],
            [half_l - params.bevel_length, half_w, t],
            [half_l, -half_w, 0.0],
            [half_l, half_w, 0.0],
        ]
    )
    beta = np.radians(params.handle_angle)
    along = np.array([-np.cos(beta), 0.0, np.sin(beta)])
    normal = np.array([np.sin(beta), 0.0, np.cos(beta)])
    side = np.array([0.0, 1.0, 0.0])
    # The handle's start face is just behind the neck, raised so that its lower edge
    # stays at or above the head's bottom plane.
    start = np.array([-half_l - NECK_LENGTH, 0.0, 0.5 * HANDLE_THICKNESS * np.cos(beta) + 0.5 * t])
    axes = np.stack([along, side, normal])
    handle = _box(
        start + along * params.handle_length / 2,
        axes,
        np.array([params.handle_length / 2, HANDLE_WIDTH / 2, HANDLE_THICKNESS / 2]),
    )
    # (the box's first four corners are its -along face: with no length, the start face's
    # four distinct corners; version 0.2 took every other corner, only the face's lower
    # edge, so the neck met the handle along a line and the mesh had two bodies)
    start_face = _box(start, axes, np.array([0.0, HANDLE_WIDTH / 2, HANDLE_THICKNESS / 2]))[:4]
    head_back = np.array(
        [[-half_l + 0.005, sy * HANDLE_WIDTH / 2, z] for sy in (-1, 1) for z in (0.0, t)]
    )
    neck = np.concatenate([head_back, start_face])
    return head, neck, handle


def make_spatula(params: SpatulaParams, *, name: str = "spatula") -> SpatulaObject:
    """Build the watertight mesh, convex pieces and features of a spatula."""
    pieces = spatula_pieces(params)
    mesh = trimesh.boolean.union([convex_hull_mesh(p) for p in pieces], engine="manifold")
    if not mesh.is_watertight:  # pragma: no cover - guards the construction above
        raise ParameterError(f"spatula {name!r} did not produce a watertight mesh: {params}")
    features = {key: float(getattr(params, key)) for key in SPATULA_FEATURES}
    return SpatulaObject(
        name=name,
        family="spatula",
        mesh=mesh,
        convex_pieces=tuple(pieces),
        features=features,
        params=asdict(params),
    )


def random_spatula_params(rng: np.random.Generator) -> SpatulaParams:
    """Draw one spatula from the family's natural variation.

    The ranges are drawn independently, and about 1 draw in 10,000 (a thick head, a
    sharp tip and a short head together) has a bevel longer than half the head, which
    :class:`SpatulaParams` refuses; such a draw is drawn again, so a draw that was valid
    before is unchanged.
    """
    while True:
        thickness = rng.uniform(0.002, 0.006)
        values = dict(
            handle_angle=round(rng.uniform(5.0, 45.0), 2),
            head_thickness=round(thickness, 4),
            head_length=round(rng.uniform(0.06, 0.14), 4),
            head_width=round(rng.uniform(0.05, 0.11), 4),
            tip_angle=round(rng.uniform(10.0, 45.0), 2),
            handle_length=round(rng.uniform(0.10, 0.25), 4),
        )
        try:
            return SpatulaParams(**values)
        except ParameterError:
            continue


def generate_spatulas(n: int, seed: int = 0, *, prefix: str = "gen_spatula") -> list[SpatulaObject]:
    """Make ``n`` random spatulas from a seed; the same seed gives the same spatulas."""
    n = _check_count(n, "spatulas")
    rng = np.random.default_rng(seed)
    return [
        make_spatula(random_spatula_params(rng), name=f"{prefix}_{seed}_{i:04d}") for i in range(n)
    ]
