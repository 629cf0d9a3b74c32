"""Gymnasium environments of the testbed; ``register_envs()`` registers them (idempotent).

gymnasium 1.x does not load the ``gymnasium.envs`` entry points itself (plugin loading was removed in 1.0),
so this package also registers on import: ``import sim_bridge.envs`` then
``gymnasium.make("lagat/MergeZone-v0")``, or in one call ``gymnasium.make("sim_bridge.envs:lagat/MergeZone-v0")``.
Tools that do load entry points call ``register_envs`` through the ``gymnasium.envs`` group (``lagat =
"sim_bridge.envs:register_envs"`` in pyproject.toml) inside gymnasium's ``namespace("lagat")``.
"""
from __future__ import annotations

def register_envs() -> None:
    """Register every env of this package under the ``lagat`` namespace (again = no-op)."""
    from gymnasium.envs.registration import register, registry
    if "lagat/MergeZone-v0" not in registry:
        # make_vec's default for it is async, one process per env (libsumo: one simulation per process)
        register(id="lagat/MergeZone-v0", entry_point="sim_bridge.envs.merge_zone:MergeZoneEnv",
                 vector_entry_point="sim_bridge.envs.merge_zone:make_vector_env")


register_envs()
