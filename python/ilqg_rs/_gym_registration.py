"""Registers the bundled iiwa task with Gymnasium's registry, when Gymnasium is installed.

``import ilqg_rs`` calls :func:`register`, so ``gymnasium.make(ENV_ID, ...)`` works after it
(Gymnasium 1.x registers third-party environments on their package's import; ``gymnasium.make(
"ilqg_rs:ilqg_rs/IiwaPositioning-v0")`` imports the package itself). Registering imports
Gymnasium but neither MuJoCo nor the environment's module: the entry point is a string, loaded
by the first ``gymnasium.make``.
"""

from __future__ import annotations

__all__ = ["ENV_ID", "register"]

#: The id of :class:`ilqg_rs.envs.gym_env.IiwaPositioningEnv` in Gymnasium's registry.
ENV_ID = "ilqg_rs/IiwaPositioning-v0"

_ENTRY_POINT = "ilqg_rs.envs.gym_env:IiwaPositioningEnv"


def register() -> bool:
    """Adds :data:`ENV_ID` to Gymnasium's registry (once); False when Gymnasium is missing.

    The registered episode is one step (``max_episode_steps=1``: one move to the target);
    ``gymnasium.make(ENV_ID, max_episode_steps=k)`` makes it ``k`` steps (``-1``: unlimited).
    Gymnasium's ``TimeLimit`` wrapper truncates the episode; the environment's own step limit
    is off by default.
    """
    try:
        import gymnasium
    except ImportError:
        return False
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point=_ENTRY_POINT,
            max_episode_steps=1,
        )
    return True
