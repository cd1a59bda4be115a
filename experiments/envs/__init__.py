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
#: Env steps of the default episode (two stoop lifts at 35 bpm, 10 ms steps): the registered
#: ``max_episode_steps`` (tests/test_gym_env.py checks it against a real episode). Pass
#: ``gymnasium.make(..., max_episode_steps=N)`` for a longer ``motion``.
DEFAULT_EPISODE_STEPS = 1134


def register() -> None:
    """Register :data:`ENV_ID` (idempotent)."""
    import gymnasium as gym

    if ENV_ID not in gym.registry:
        gym.register(id=ENV_ID, entry_point=ENTRY_POINT, max_episode_steps=DEFAULT_EPISODE_STEPS)


register()
