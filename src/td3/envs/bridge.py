"""One JAX-native env as a ``gymnasium.Env``, so the classic loop (td3.training.classic) can train on it.

``td3 train playground-gym:CheetahRun`` runs the classic single-env loop on MuJoCo Playground's task
through this bridge, for a comparison with the vectorized loop (``playground:CheetahRun``) on the same
task. The env is any object with ``reset(key)``, ``step(state, action)`` and ``action_size`` (see
td3.envs.native); its state stays on the device between steps, and only the observation, reward and
``done`` come to the host.

- Spaces: observations a float32 Box (-inf, inf), actions a Box [-1, 1] (Playground's DM Control Suite
  tasks take them so).
- Time limit: gymnasium's TimeLimit at the task's ``episode_length``: the step that reaches it returns
  ``truncated`` and the env's own next observation; ``terminated`` only where the env says ``done``.
- Seeding: each reset's JAX key is two 32-bit words drawn from the env's ``np_random``, which gymnasium
  seeds from ``reset(seed=...)``; the same seed gives the same bits, and nothing global is drawn from.
- Compiles: reset and step are jitted once per env object and shared by every wrapper of it (the
  classic loop's training env and its evaluation envs), and every leaf of the state is strongly typed,
  so the second step does not compile again (Playground's reset returns a weak-typed ``data.time``).
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium.envs.registration import EnvSpec
from gymnasium.wrappers import TimeLimit

from td3.envs.ids import PLAYGROUND_GYM_PREFIX
from td3.envs.native import check_jax_env, load_playground, strong
from td3.errors import EnvError


@functools.partial(jax.jit, static_argnums=0)
def _reset(env: Any, key: jax.Array) -> tuple[Any, jax.Array]:
    state = strong(env.reset(key))
    return state, state.obs.astype(jnp.float32)


@functools.partial(jax.jit, static_argnums=0)
def _step(env: Any, state: Any, action: jax.Array) -> tuple[Any, tuple[jax.Array, jax.Array, jax.Array]]:
    nxt = strong(env.step(state, action))
    return nxt, (nxt.obs.astype(jnp.float32), nxt.reward.astype(jnp.float32), nxt.done.astype(jnp.float32))


class JaxGymEnv(gym.Env):
    """A JAX env as a gymnasium.Env without a time limit (``wrap`` adds it). Renders nothing."""

    metadata: dict[str, Any] = {"render_modes": []}

    def __init__(self, env: Any, env_id: str | None = None) -> None:
        obs_dim = check_jax_env(env)
        self.env = env  # hashable (by identity unless it defines equality): the jitted functions' key
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (int(env.action_size),), np.float32)
        # A registered task's spec is set by gymnasium.make (see register); a JAX env wrapped by hand keeps
        # this one, which names it but cannot rebuild it (the env object is not in it).
        self.spec = EnvSpec(id=env_id or type(env).__name__, entry_point=f"{__name__}:JaxGymEnv")
        self._state: Any = None

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        key = jnp.asarray(self.np_random.integers(0, 2**32, size=2, dtype=np.uint32))
        self._state, obs = _reset(self.env, key)
        return np.array(obs), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        if self._state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        action = np.asarray(action, np.float32)
        if action.shape != self.action_space.shape:
            raise EnvError(f"action has shape {action.shape}; the env takes {self.action_space.shape}")
        self._state, out = _step(self.env, self._state, action)
        obs, reward, done = jax.device_get(out)
        return np.array(obs), float(reward), bool(done > 0.5), False, {}


def wrap(env: Any, episode_length: int, env_id: str | None = None) -> gym.Env:
    """``env`` (a JAX env) as a gymnasium.Env truncated at ``episode_length`` steps; ``env_id`` names it."""
    if not isinstance(episode_length, int) or isinstance(episode_length, bool) or episode_length < 1:
        raise EnvError(f"episode_length must be a positive integer, got {episode_length!r}")
    return TimeLimit(JaxGymEnv(env, env_id), max_episode_steps=episode_length)


@functools.cache
def _load(task: str, env_id: str) -> tuple[Any, int]:
    """One env object per task and process, so that all its wrappers share one compile."""
    return load_playground(task, "jax", env_id)


GYM_NAMESPACE = "playground"  # Gymnasium's ids of the tasks: playground/CheetahRun-v0


def gym_id(task: str) -> str:
    """Gymnasium's id of a Playground task, e.g. ``playground/CheetahRun-v0``."""
    return f"{GYM_NAMESPACE}/{task}-v0"


def task_env(task: str) -> JaxGymEnv:
    """The Gymnasium entry point of every registered task: the JAX env as a ``gymnasium.Env`` (the time
    limit comes from the spec's ``max_episode_steps``, which ``gymnasium.make`` turns into TimeLimit)."""
    env, _ = _load(task, PLAYGROUND_GYM_PREFIX + task)
    return JaxGymEnv(env, gym_id(task))


def register(task: str) -> str:
    """Register ``task`` with Gymnasium (once per process) and return its id; EnvError for an unknown task.

    The spec names ``task_env`` and the task, so ``gymnasium.make(env.spec)``, ``env.spec.make()`` and
    Gymnasium's ``check_env`` rebuild the env from it.
    """
    _, length = _load(task, PLAYGROUND_GYM_PREFIX + task)
    env_id = gym_id(task)
    if env_id not in gym.registry:
        gym.register(
            env_id, entry_point=f"{__name__}:task_env", kwargs={"task": task}, max_episode_steps=length
        )
    return env_id


def register_all() -> list[str]:
    """Register every DM Control Suite task of MuJoCo Playground, so that a fresh process can
    ``gymnasium.make("playground/CheetahRun-v0")`` after ``td3.envs.bridge.register_all()``."""
    from mujoco_playground import registry

    return [register(task) for task in sorted(registry.dm_control_suite.ALL_ENVS)]


def make(env_id: str) -> gym.Env:
    """``playground-gym:TASK`` (e.g. ``playground-gym:CheetahRun``) as a gymnasium.Env (impl=jax), made by
    ``gymnasium.make`` from the task's registered spec."""
    if not env_id.startswith(PLAYGROUND_GYM_PREFIX):
        raise EnvError(f"{env_id!r} is not a {PLAYGROUND_GYM_PREFIX}TASK id, e.g. playground-gym:CheetahRun")
    return gym.make(register(env_id[len(PLAYGROUND_GYM_PREFIX) :]))
