"""Object families (cups, spatulas), the default catalogue, and user-mesh import."""

from __future__ import annotations

from envs.objects.base import SSTObject
from envs.objects.catalogue import CUPS, RETIRED_SPATULAS, SPATULAS, get_object
from envs.objects.cups import CupObject, CupParams, generate_cups, make_cup
from envs.objects.mesh_import import load_mesh_object, load_mesh_spec, mesh_spec
from envs.objects.spatulas import SpatulaObject, SpatulaParams, generate_spatulas, make_spatula

__all__ = [
    "CUPS",
    "RETIRED_SPATULAS",
    "SPATULAS",
    "CupObject",
    "CupParams",
    "SSTObject",
    "SpatulaObject",
    "SpatulaParams",
    "generate_cups",
    "generate_spatulas",
    "get_object",
    "load_mesh_object",
    "load_mesh_spec",
    "make_cup",
    "make_spatula",
    "mesh_spec",
]
