"""Registration of SST's environments with Gymnasium (string entry points only).

Importing this module registers every id in :data:`ENV_IDS`; that is its only side
effect.

They are registered without Gymnasium's passive env checker (``disable_env_checker``):
that wrapper counts its first ``reset`` as checked before calling it, so after a first
reset the env refused (an unknown object, say) and a good one, the first ``step`` ran
the whole episode and then raised ``TypeError`` inside the wrapper, losing its result.
The test suite runs Gymnasium's full ``check_env`` on each env instead;
``gym.make(env_id, disable_env_checker=False)`` still adds the wrapper.
"""

from __future__ import annotations

from gymnasium.envs.registration import register, registry

#: Ids of the registered environments.
ENV_IDS: tuple[str, ...] = ("sst/Pour-v1", "sst/Scoop-v1")

_ENTRY_POINTS = {"sst/Pour-v1": "envs.pour:PourEnv", "sst/Scoop-v1": "envs.scoop:ScoopEnv"}

for _env_id, _entry in _ENTRY_POINTS.items():
    if _env_id not in registry:
        register(id=_env_id, entry_point=_entry, disable_env_checker=True)
