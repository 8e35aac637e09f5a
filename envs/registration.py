"""Registration of SST's environments with Gymnasium (string entry points only).

Importing this module registers every id in :data:`ENV_IDS`; that is its only side
effect.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

#: Ids of the registered environments.
ENV_IDS: tuple[str, ...] = ("sst/Pour-v1", "sst/Scoop-v1")

_ENTRY_POINTS = {"sst/Pour-v1": "envs.pour:PourEnv", "sst/Scoop-v1": "envs.scoop:ScoopEnv"}

for _env_id, _entry in _ENTRY_POINTS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry)
