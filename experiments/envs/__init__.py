"""Gymnasium environments of exolift.

``exolift/Lift-v0`` (:class:`exolift.experiments.envs.lift.LiftEnv`) is registered with a
string entry point, so registering imports nothing heavy: the simulation loads on the first
``gymnasium.make``. It is registered by any of

* Gymnasium's plugin group ``gymnasium.envs`` (read by the Gymnasium versions that load
  plugins; Gymnasium 1.x removed that loader);
* ``gymnasium.make("exolift.experiments.envs:exolift/Lift-v0")``, which imports this module;
* ``import exolift.experiments.envs`` (or ``gymnasium.register_envs(exolift.experiments.envs)``).
"""

from __future__ import annotations

ENV_ID = "exolift/Lift-v0"
ENTRY_POINT = "exolift.experiments.envs.lift:LiftEnv"


def register() -> None:
    """Register :data:`ENV_ID` (idempotent)."""
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=ENTRY_POINT)


register()
