"""The default catalogue: 12 cups and 12 spatulas with stable names.

Use :func:`get_object` to build a catalogue object by name. The names and their
parameters never change between versions; new objects get new names, and an object
that leaves the catalogue (:data:`RETIRED_SPATULAS`) can still be built by name. (Version
0.3 corrected how a spatula's neck is built from those parameters: see
:func:`envs.objects.spatulas.spatula_pieces`.)
"""

from __future__ import annotations

from functools import lru_cache

from envs.errors import UnknownObjectError
from envs.objects.base import SSTObject
from envs.objects.cups import CupParams, make_cup
from envs.objects.spatulas import SpatulaParams, make_spatula

# name: (height, max_diameter, lip_diameter, widest_height, base_diameter, wall, bottom,
#        lower_exponent)
_CUP_TABLE: dict[str, tuple[float, ...]] = {
    "cup_tumbler": (0.100, 0.075, 0.075, 0.100, 0.055, 0.004, 0.008, 1.0),
    "cup_shot": (0.060, 0.050, 0.050, 0.060, 0.040, 0.003, 0.006, 1.0),
    "cup_pint": (0.150, 0.085, 0.085, 0.150, 0.060, 0.004, 0.010, 1.0),
    "cup_flute": (0.130, 0.070, 0.070, 0.130, 0.035, 0.003, 0.008, 2.2),
    "cup_bowl": (0.070, 0.100, 0.100, 0.070, 0.050, 0.004, 0.006, 1.8),
    "cup_mug": (0.095, 0.080, 0.080, 0.095, 0.074, 0.005, 0.007, 1.0),
    "cup_barrel": (0.110, 0.085, 0.070, 0.055, 0.065, 0.004, 0.008, 0.6),
    "cup_jar": (0.130, 0.090, 0.065, 0.080, 0.070, 0.005, 0.010, 0.7),
    "cup_tulip": (0.120, 0.080, 0.072, 0.090, 0.045, 0.003, 0.008, 1.3),
    "cup_belly": (0.090, 0.095, 0.060, 0.035, 0.075, 0.004, 0.006, 0.5),
    "cup_squat": (0.065, 0.095, 0.095, 0.065, 0.080, 0.004, 0.006, 1.0),
    "cup_vase": (0.140, 0.075, 0.055, 0.045, 0.050, 0.004, 0.012, 0.6),
}

# name: (handle_angle, head_thickness, head_length, head_width, tip_angle, handle_length)
# Every catalogue spatula has a verified scoop demonstration (envs/data/scoop_demos.json).
# Catalogue 0.3 corrected the neck (see envs.objects.spatulas.spatula_pieces). Of the
# twelve spatulas of 0.2, these seven still have a scoop; spatula_offset, spatula_sharp
# and spatula_grill were drawn for 0.2 (random_spatula_params, seed 2026: draws 5, 9 and
# 12 of ``python scripts/draw_spatulas.py --seed 2026 --count 5``,
# results/spatula_draws.json). The last five were drawn for 0.3 the same way and
# admitted because the scripted expert scoops with them: draws 2, 7, 8, 9 and 11 of
# ``python scripts/draw_spatulas.py --seed 2027 --count 5`` (results/spatula_draws_v1.json,
# which also records the 7 rejected draws).
_SPATULA_TABLE: dict[str, tuple[float, ...]] = {
    "spatula_fish": (25.0, 0.0020, 0.130, 0.070, 12.0, 0.20),
    "spatula_long": (22.0, 0.0025, 0.140, 0.090, 15.0, 0.25),
    "spatula_square": (30.0, 0.0040, 0.100, 0.100, 30.0, 0.18),
    "spatula_pancake": (8.0, 0.0020, 0.110, 0.100, 10.0, 0.21),
    "spatula_offset": (39.98, 0.0028, 0.1238, 0.0864, 22.08, 0.242),
    "spatula_sharp": (32.03, 0.0039, 0.1062, 0.075, 10.06, 0.2191),
    "spatula_grill": (43.34, 0.0051, 0.1311, 0.0873, 15.61, 0.2421),
    "spatula_paddle": (6.16, 0.0056, 0.1369, 0.0947, 35.32, 0.1276),
    "spatula_blunt": (34.48, 0.0029, 0.0873, 0.091, 44.06, 0.2038),
    "spatula_angled": (32.76, 0.0034, 0.1312, 0.0783, 30.15, 0.1428),
    "spatula_broad": (13.2, 0.0047, 0.1181, 0.1068, 35.73, 0.1246),
    "spatula_crank": (37.74, 0.0037, 0.1012, 0.0949, 21.08, 0.1037),
}

# Spatulas with which the scripted expert finds no scoop (see NO_SCOOP_REASONS in
# tests/envs/test_scoop.py). They left the catalogue (in 0.2 or 0.3) but keep their names
# and parameters: get_object builds them, e.g. as test shapes.
_RETIRED_SPATULA_TABLE: dict[str, tuple[float, ...]] = {
    "spatula_wide": (10.0, 0.0040, 0.090, 0.110, 25.0, 0.16),
    "spatula_narrow": (20.0, 0.0030, 0.120, 0.050, 18.0, 0.22),
    "spatula_thick": (18.0, 0.0060, 0.080, 0.080, 40.0, 0.17),
    "spatula_short": (12.0, 0.0030, 0.065, 0.070, 25.0, 0.12),
    "spatula_mini": (35.0, 0.0025, 0.060, 0.055, 20.0, 0.10),
    # Spatulas of 0.2 with which, after 0.3 corrected the neck, the expert's best scoop
    # (grid, then cross-entropy search) succeeds on fewer than half of the held-out
    # resets (python scripts/make_demos.py --task scoop). They left the catalogue in 0.3.
    "spatula_turner": (15.0, 0.0030, 0.100, 0.080, 20.0, 0.18),
    "spatula_steep": (40.0, 0.0030, 0.090, 0.075, 22.0, 0.15),
    "spatula_flat": (5.0, 0.0035, 0.100, 0.085, 30.0, 0.20),
    "spatula_stubby": (14.05, 0.0031, 0.1021, 0.0759, 33.21, 0.1019),
    "spatula_slim": (19.33, 0.0022, 0.1184, 0.0689, 29.85, 0.1625),
}

#: Names of the catalogue cups, in catalogue order.
CUPS: tuple[str, ...] = tuple(_CUP_TABLE)
#: Names of the catalogue spatulas, in catalogue order.
SPATULAS: tuple[str, ...] = tuple(_SPATULA_TABLE)
#: Names of the retired spatulas (no scoop demonstration): buildable, not in the catalogue.
RETIRED_SPATULAS: tuple[str, ...] = tuple(_RETIRED_SPATULA_TABLE)


def cup_params(name: str) -> CupParams:
    """The parameters of a catalogue cup."""
    return CupParams(*_CUP_TABLE[_check(name, CUPS)])


def spatula_params(name: str) -> SpatulaParams:
    """The parameters of a catalogue (or retired) spatula."""
    table = {**_SPATULA_TABLE, **_RETIRED_SPATULA_TABLE}
    return SpatulaParams(*table[_check(name, SPATULAS + RETIRED_SPATULAS)])


def get_object(name: str) -> SSTObject:
    """Build (once, then cached) the catalogue (or retired) object called ``name``.

    Raises:
        UnknownObjectError: If ``name`` is not a catalogue name; the message lists them.
    """
    return _build(_check(name, CUPS + SPATULAS + RETIRED_SPATULAS))


@lru_cache(maxsize=None)
def _build(name: str) -> SSTObject:
    if name in _CUP_TABLE:
        return make_cup(cup_params(name), name=name)
    return make_spatula(spatula_params(name), name=name)


def _check(name: object, valid: tuple[str, ...]) -> str:
    if not isinstance(name, str) or name not in valid:
        raise UnknownObjectError(
            f"unknown object {name!r}; valid names are: {', '.join(valid)}"
        )
    return name
