"""SST's Gymnasium environments and object families (PyBullet, trimesh, numpy).

Importing this package registers the environments listed in :data:`ENV_IDS`
(``sst/Pour-v1`` and ``sst/Scoop-v1``); it has no other side effects. It never imports
:mod:`sst_torch`.
"""

from __future__ import annotations

from envs.objects import CUPS, SPATULAS, get_object
from envs.registration import ENV_IDS

__all__ = ["CUPS", "ENV_IDS", "SPATULAS", "get_object"]
