"""Making environments, checking their spaces, and mapping actions from [-1, 1] to the env's bounds.

The learner only ever sees actions in [-1, 1] (max_action = 1 in ALGORITHM.md); ``make_env`` wraps
the env so that a in [-1, 1] is sent as low + (a + 1) / 2 * (high - low), which handles asymmetric
bounds. Observations are flattened to float32 vectors: a Box's as it is, a Dict of Boxes (a goal env's
``observation``, ``achieved_goal`` and ``desired_goal``, or any one-level Dict) as the concatenation of its
values in the Dict space's own key order (Gymnasium sorts the keys), which config.json records.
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
GOAL_KEYS = {"achieved_goal", "desired_goal"}  # Gymnasium-Robotics' goal convention (with "observation")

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
    if env_id.startswith("Fetch") and env_id not in gym.registry:
        from td3.envs.robotics import load_robotics  # Gymnasium-Robotics on td3's MuJoCo

        load_robotics()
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


def _check_dict(space: gym.spaces.Dict) -> None:
    """A Dict observation space td3 flattens: one level, every value a Box."""
    if not space.spaces:
        raise EnvError("the observation space is an empty Dict; td3 needs at least one Box in it")
    for key, leaf in space.spaces.items():
        if isinstance(leaf, (gym.spaces.Dict, gym.spaces.Tuple)):
            raise EnvError(
                f"observation key {key!r} is a nested {type(leaf).__name__}; td3 reads a Dict of Boxes one "
                "level deep: flatten the inner space first (gymnasium.wrappers.FlattenObservation on it)"
            )
        if not isinstance(leaf, gym.spaces.Box):
            raise EnvError(
                f"observation key {key!r} is a {type(leaf).__name__} space; td3 reads Dicts of Box spaces "
                "only: map it to a Box first"
            )


def check_spaces(env: gym.Env) -> tuple[gym.spaces.Box | gym.spaces.Dict, gym.spaces.Box]:
    """Raise EnvError unless the observation space is a Box or a one-level Dict of Boxes and the action
    space a Box with finite bounds; else return the two spaces (observation, action)."""
    obs_space, act_space = env.observation_space, env.action_space
    if not isinstance(act_space, gym.spaces.Box):
        raise EnvError(
            f"action space is {type(act_space).__name__}; td3 needs a continuous Box action space "
            "(for discrete actions use DQN or PPO)"
        )
    if isinstance(obs_space, gym.spaces.Dict):
        _check_dict(obs_space)
    elif not isinstance(obs_space, gym.spaces.Box):
        raise EnvError(
            f"observation space is {type(obs_space).__name__}; td3 needs a Box or a Dict of Boxes "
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
    if isinstance(obs_space, gym.spaces.Dict):
        wrapped = FlattenDict(wrapped)
    elif len(obs_space.shape) != 1:
        wrapped = FlattenObservation(wrapped)
    shape = act_space.shape
    if np.all(act_space.low == -1.0) and np.all(act_space.high == 1.0):
        return wrapped  # already [-1, 1] (the MuJoCo tasks): the affine map is the identity, ~60 us a step
    return RescaleAction(
        wrapped, min_action=np.full(shape, -1.0, np.float32), max_action=np.full(shape, 1.0, np.float32)
    )


class FlattenDict(gym.ObservationWrapper):
    """A Dict of Boxes as one float32 vector: its values, each flattened, in the Dict's key order.

    ``obs_keys`` is that layout, ``[[key, size], ...]``, as config.json records it.
    """

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        space = cast(gym.spaces.Dict, env.observation_space)
        self.obs_keys = [[key, int(np.prod(leaf.shape or ()))] for key, leaf in space.spaces.items()]
        lows, highs = [], []
        for leaf in space.spaces.values():
            box = cast(gym.spaces.Box, leaf)
            lows.append(np.asarray(box.low, np.float32).ravel())
            highs.append(np.asarray(box.high, np.float32).ravel())
        self.observation_space = gym.spaces.Box(np.concatenate(lows), np.concatenate(highs), dtype=np.float32)

    def observation(self, observation: dict[str, Any]) -> np.ndarray:
        return np.concatenate([np.asarray(observation[key], np.float32).ravel() for key, _ in self.obs_keys])


def obs_keys(env: gym.Env) -> list[list[Any]] | None:
    """The key order and sizes of a Dict observation as make_env flattened it; None for a Box."""
    try:
        return env.get_wrapper_attr("obs_keys")
    except AttributeError:
        return None


def space_info(env: gym.Env) -> dict[str, Any]:
    """JSON-ready description of the spaces the agent sees (after wrapping) and the env's own.

    A Dict observation adds ``obs_keys`` (the flattened layout); a goal env's (``achieved_goal`` and
    ``desired_goal`` among them) also ``goal``: the columns of each, as [start, stop].
    """
    base = env.unwrapped
    # Boxes both (make_env checked them): gymnasium types them as the Space they may be elsewhere
    obs_space, act = cast(gym.spaces.Box, env.observation_space), cast(gym.spaces.Box, base.action_space)
    extra: dict[str, Any] = {}
    keys = obs_keys(env)
    if keys is not None:
        extra["obs_keys"] = keys
        columns, start = {}, 0
        for key, size in keys:
            columns[key] = [start, start + size]
            start += size
        if GOAL_KEYS <= set(columns):
            extra["goal"] = {"achieved": columns["achieved_goal"], "desired": columns["desired_goal"]}
    return {
        "obs_dim": int(np.prod(obs_space.shape)),
        "act_dim": int(np.prod(act.shape)),
        "observation_space": str(base.observation_space),
        "action_space": str(act),
        "action_low": np.asarray(act.low, np.float64).ravel().tolist(),
        "action_high": np.asarray(act.high, np.float64).ravel().tolist(),
        "max_episode_steps": env.spec.max_episode_steps if env.spec is not None else None,
        **extra,
    }
