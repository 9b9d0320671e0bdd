"""The id forms td3 takes for an env, at the bottom of td3.envs so that every other module can read them.

- a Gymnasium id (``Ant-v5``; ``module:EnvId`` imports ``module`` first, as ``gymnasium.make`` does);
- ``playground:TASK``: a MuJoCo Playground task as a JAX-native env, for the vectorized loop;
- ``playground-gym:TASK``: the same task as one Gymnasium env, for the classic loop (td3.envs.bridge).
"""

from __future__ import annotations

PLAYGROUND_PREFIX = "playground:"
PLAYGROUND_GYM_PREFIX = "playground-gym:"


def gym_env_id(env_id: str) -> str:
    """The id of one Gymnasium env of ``env_id``'s task: ``playground:TASK`` -> ``playground-gym:TASK``;
    any other id as it is (to evaluate a vectorized run one env at a time)."""
    if env_id.startswith(PLAYGROUND_PREFIX):
        return PLAYGROUND_GYM_PREFIX + env_id[len(PLAYGROUND_PREFIX) :]
    return env_id


def is_jax_native(env: object) -> bool:
    """True for a ``playground:TASK`` id, the form only the vectorized loop takes."""
    return isinstance(env, str) and env.startswith(PLAYGROUND_PREFIX)
