"""Making environments, checking their spaces, and mapping actions from [-1, 1] to the env's bounds.

The learner only ever sees actions in [-1, 1] (max_action = 1 in ALGORITHM.md); ``make_env`` wraps
the env so that a in [-1, 1] is sent as low + (a + 1) / 2 * (high - low), which handles asymmetric
bounds. Observations are flattened to float32 vectors.
"""

from __future__ import annotations

import difflib
import importlib
from collections.abc import Callable
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium.wrappers import FlattenObservation, RescaleAction

from td3.envs.ids import PLAYGROUND_GYM_PREFIX, PLAYGROUND_PREFIX, gym_env_id
from td3.errors import EnvError

EnvLike = str | gym.Env | Callable[[], gym.Env]

# Env ids registered by optional extras when their package is imported: id prefix -> (module, extra).
_OPTIONAL_ENVS = {"Bullet": ("pybullet_envs_gymnasium", "pybullet")}


def env_name(env: EnvLike) -> str:
    """A short name for run directories and logs."""
    if isinstance(env, str):
        return env
    if isinstance(env, gym.Env):
        spec = env.unwrapped.spec
        return spec.id if spec is not None else type(env.unwrapped).__name__
    return getattr(env, "__name__", "custom-env")


def _import_optional(env_id: str) -> None:
    for marker, (module, extra) in _OPTIONAL_ENVS.items():
        if marker in env_id and ":" not in env_id and env_id not in gym.registry:
            try:
                importlib.import_module(module)
            except ImportError:
                raise EnvError(
                    f"{env_id} needs the optional extra: pip install -e '.[{extra}]' "
                    f"(or pip install 'td3[{extra}]')"
                ) from None


def _make_from_id(env_id: str, **kwargs: Any) -> gym.Env:
    _import_optional(env_id)
    try:
        return gym.make(env_id, **kwargs)
    except (gym.error.NameNotFound, gym.error.VersionNotFound, gym.error.NamespaceNotFound) as err:
        close = difflib.get_close_matches(env_id, list(gym.registry), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(close)}?" if close else ""
        raise EnvError(f"unknown env id {env_id!r}{hint} ({err})") from None
    except ModuleNotFoundError as err:
        raise EnvError(f"cannot make {env_id!r}: module {err.name!r} is not installed") from None
    except gym.error.Error as err:
        raise EnvError(f"cannot make {env_id!r}: {err}") from None


def check_spaces(env: gym.Env) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """Raise EnvError unless observation and action spaces are Boxes with finite action bounds; else
    return the two Boxes (observation, action)."""
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(act_space, gym.spaces.Box):
        raise EnvError(
            f"action space is {type(act_space).__name__}; td3 needs a continuous Box action space "
            "(for discrete actions use DQN or PPO)"
        )
    if not isinstance(obs_space, gym.spaces.Box):
        raise EnvError(
            f"observation space is {type(obs_space).__name__}; td3 needs a Box observation space "
            "(flatten it first, e.g. gymnasium.wrappers.FlattenObservation)"
        )
    low, high = np.asarray(act_space.low, np.float64), np.asarray(act_space.high, np.float64)
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        raise EnvError(
            f"action bounds must be finite, got low={low.tolist()} high={high.tolist()}; "
            "wrap the env with gymnasium.wrappers.ClipAction or give the Box finite bounds"
        )
    if np.any(high <= low):
        raise EnvError(f"action bounds need high > low, got low={low.tolist()} high={high.tolist()}")
    return obs_space, act_space


def make_env(
    env: EnvLike, render_mode: str | None = None, make_kwargs: dict[str, Any] | None = None
) -> gym.Env:
    """An env ready for td3: spaces checked, actions in [-1, 1], observations flat float32.

    ``env`` is a Gymnasium id (``module:EnvId`` imports ``module`` first, as ``gymnasium.make``
    does; ``playground-gym:TASK`` is MuJoCo Playground's task through td3.envs.bridge), an ``Env``
    instance (used as it is, so do not share it), or a zero-argument factory.
    ``make_kwargs`` (ids only) go to ``gymnasium.make``, e.g. ``{"width": 320, "height": 240}``
    for a MuJoCo env's ``rgb_array`` frames.
    """
    if make_kwargs and not isinstance(env, str):
        raise EnvError("make_kwargs only apply to an env id; configure the Env instance or factory yourself")
    if isinstance(env, str) and env.startswith(PLAYGROUND_GYM_PREFIX):
        if render_mode or make_kwargs:
            raise EnvError(f"{env} does not render (td3.envs.bridge wraps the JAX env without a renderer)")
        from td3.envs import bridge

        base = bridge.make(env)
    elif isinstance(env, str) and env.startswith(PLAYGROUND_PREFIX):
        raise EnvError(
            f"{env} is a JAX-native env id for the vectorized loop (td3.training.vector.train); as one "
            f"Gymnasium env for this loop use {gym_env_id(env)}"
        )
    elif isinstance(env, str):
        kwargs = dict(make_kwargs or {})
        if render_mode:
            kwargs["render_mode"] = render_mode
        base = _make_from_id(env, **kwargs)
    elif isinstance(env, gym.Env):
        base = env
    elif callable(env):
        base = env()
        if not isinstance(base, gym.Env):
            raise EnvError(f"the env factory returned {type(base).__name__}, not a gymnasium.Env")
    else:
        raise EnvError(f"env must be an id, a gymnasium.Env or a factory, got {type(env).__name__}")
    obs_space, act_space = check_spaces(base)
    wrapped: gym.Env = base
    if len(obs_space.shape) != 1:
        wrapped = FlattenObservation(wrapped)
    shape = act_space.shape
    if np.all(act_space.low == -1.0) and np.all(act_space.high == 1.0):
        return wrapped  # already [-1, 1] (the MuJoCo tasks): the affine map is the identity, ~60 us a step
    return RescaleAction(
        wrapped, min_action=np.full(shape, -1.0, np.float32), max_action=np.full(shape, 1.0, np.float32)
    )


def space_info(env: gym.Env) -> dict[str, Any]:
    """JSON-ready description of the spaces the agent sees (after wrapping) and the env's own."""
    base = env.unwrapped
    # Boxes both (make_env checked them): gymnasium types them as the Space they may be elsewhere
    obs_space, act = cast(gym.spaces.Box, env.observation_space), cast(gym.spaces.Box, base.action_space)
    return {
        "obs_dim": int(np.prod(obs_space.shape)),
        "act_dim": int(np.prod(act.shape)),
        "observation_space": str(base.observation_space),
        "action_space": str(act),
        "action_low": np.asarray(act.low, np.float64).ravel().tolist(),
        "action_high": np.asarray(act.high, np.float64).ravel().tolist(),
        "max_episode_steps": env.spec.max_episode_steps if env.spec is not None else None,
    }
