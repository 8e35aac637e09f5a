"""SST's Gymnasium environments and object families (PyBullet, trimesh, numpy).

Importing this package registers the environments listed in :data:`ENV_IDS`; it has no
other side effects. It never imports :mod:`sst_torch`.
"""

from __future__ import annotations

from envs.objects import CUPS, SPATULAS, get_object

__all__ = ["CUPS", "ENV_IDS", "SPATULAS", "get_object"]

#: Ids of the registered environments (filled by :mod:`envs.registration`).
ENV_IDS: tuple[str, ...] = ()
