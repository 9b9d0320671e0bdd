"""JAX-native environments for the vectorized loop: N copies stepped as one vmapped call, auto-reset.

An env here is any object with ``reset(key) -> state`` and ``step(state, action) -> state`` whose
state has ``obs``, ``reward`` and ``done`` (MuJoCo Playground's and Brax's interface), plus
``action_size``. Actions are in [-1, 1] (Playground's DM Control Suite tasks take them so).

``AutoReset`` adds what TD3's bootstrap target needs and Playground's own training wrapper loses
(its issue #305): a step counter per env for the time limit, and at the end of an episode the *true*
next observation in the stored transition, with ``terminated`` = 1 only for the env's own ``done``.
A time-limit truncation stores ``terminated`` = 0, so its target bootstraps (ALGORITHM.md, step 9).
Only then are the finished envs reset, and the next action is taken from the reset observation.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import jax
import jax.numpy as jnp
from flax import struct

from td3.agent.update import Batch
from td3.envs.ids import PLAYGROUND_PREFIX
from td3.errors import EnvError


class JaxEnv(Protocol):
    """What the vectorized loop needs of an env (MuJoCo Playground's ``MjxEnv`` has all of it)."""

    @property
    def action_size(self) -> int: ...

    def reset(self, key: jax.Array) -> Any: ...

    def step(self, state: Any, action: jax.Array) -> Any: ...


def strong(tree: Any) -> Any:
    """``tree`` with every leaf strongly typed.

    A weak-typed leaf from ``reset`` (Playground's ``data.time``) and its strong twin from ``step`` are
    two input types to jit: the second call would compile everything again.
    """
    return jax.tree.map(lambda x: jax.lax.convert_element_type(x, jnp.result_type(x)), tree)


def check_jax_env(env: Any) -> int:
    """The length of ``env``'s flat observation; EnvError unless it has the JaxEnv interface."""
    if not all(hasattr(env, name) for name in ("reset", "step", "action_size")):
        raise EnvError(
            f"{type(env).__name__} is not a JAX env: it needs reset(key), step(state, action) "
            "and action_size (MuJoCo Playground's and Brax's interface)"
        )
    shape = jax.eval_shape(env.reset, jax.random.PRNGKey(0)).obs.shape
    if len(shape) != 1:
        raise EnvError(f"the env's observation has shape {shape}; td3 needs a flat vector")
    return int(shape[0])


class VecState(struct.PyTreeNode):
    """N envs' states (the env's own, one row per env) and each episode's step count."""

    inner: Any
    steps: jax.Array  # int32 [N]: steps taken in the current episode

    @property
    def obs(self) -> jax.Array:
        return self.inner.obs.astype(jnp.float32)


def _select(mask: jax.Array, on_true: Any, on_false: Any) -> Any:
    """Per env (leading axis), the leaves of ``on_true`` where ``mask``, else those of ``on_false``."""

    def pick(a: jax.Array, b: jax.Array) -> jax.Array:
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, on_true, on_false)


@dataclass(frozen=True)
class AutoReset:
    """``num_envs`` copies of ``env`` with a time limit of ``episode_length`` steps and auto-reset.

    Hashable (part of a static argument of jitted functions): the env by its identity, unless it defines
    its own equality.
    """

    env: Any
    num_envs: int
    episode_length: int
    _obs_dim: int = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.num_envs, int) or self.num_envs < 1:
            raise EnvError(f"num_envs must be a positive integer, got {self.num_envs!r}")
        if not isinstance(self.episode_length, int) or self.episode_length < 1:
            raise EnvError(f"episode_length must be a positive integer, got {self.episode_length!r}")
        # Traced once here: tracing a Playground reset takes seconds, and obs_dim is read often.
        object.__setattr__(self, "_obs_dim", check_jax_env(self.env))

    @property
    def obs_dim(self) -> int:
        return self._obs_dim

    @property
    def act_dim(self) -> int:
        return int(self.env.action_size)

    def reset(self, key: jax.Array) -> VecState:
        """Every env reset from its own split of ``key``: one compiled call.

        Compiled, not run op by op, for three reasons (Playground, measured on the shared 2-core CPU):
        it is faster (td3.training.vector.Vector.init for CheetahRun: 89 s instead of 280 s); its
        output is uncommitted throughout, where op by op mixes in committed arrays (the model's), so the
        chunk it is handed compiled a second time for the committed state it returns; and no buffer
        comes out twice (op by op, PendulumSwingup's qacc and qacc_smooth are one array), which the
        chunk's donation refuses ("Attempt to donate the same buffer twice").
        """
        return _reset(self, key)

    def _reset(self, key: jax.Array) -> VecState:
        inner = jax.vmap(self.env.reset)(jax.random.split(key, self.num_envs))
        return VecState(strong(inner), jnp.zeros(self.num_envs, jnp.int32))

    def step(self, state: VecState, action: jax.Array, key: jax.Array) -> tuple[VecState, Batch, jax.Array]:
        """One step of every env: (states to act from next, the transitions to store, episode ended)."""
        nxt = strong(jax.vmap(self.env.step)(state.inner, action))
        steps = state.steps + 1
        terminated = nxt.done.astype(jnp.float32) > 0.5  # the env's own end: the target is cut
        truncated = (steps >= self.episode_length) & ~terminated  # the time limit: the target bootstraps
        done = terminated | truncated
        transition = Batch(
            obs=state.obs,
            action=action,
            reward=nxt.reward.astype(jnp.float32),
            next_obs=nxt.obs.astype(jnp.float32),  # the true s', also at a time limit
            terminated=terminated.astype(jnp.float32),
        )

        def reset_finished(_: None) -> Any:
            fresh = strong(jax.vmap(self.env.reset)(jax.random.split(key, self.num_envs)))
            return _select(done, fresh, nxt)

        # Resets are rare (all envs usually reach the time limit together): compute them only then.
        inner = jax.lax.cond(jnp.any(done), reset_finished, lambda _: nxt, None)
        return VecState(inner, jnp.where(done, 0, steps)), transition, done


_reset = jax.jit(AutoReset._reset, static_argnums=0)


def make_jax_env(env_id: str, impl: str = "jax") -> tuple[Any, int]:
    """(env, episode_length) for ``playground:TASK``, e.g. ``playground:CheetahRun``; EnvError otherwise."""
    if not env_id.startswith(PLAYGROUND_PREFIX):
        raise EnvError(
            f"{env_id!r} is not a JAX-native env id; use playground:TASK, e.g. playground:CheetahRun"
        )
    return load_playground(env_id[len(PLAYGROUND_PREFIX) :], impl, env_id)


def load_playground(task: str, impl: str = "jax", env_id: str | None = None) -> tuple[Any, int]:
    """(env, episode_length) of the DM Control Suite task ``task`` (e.g. CheetahRun) from MuJoCo
    Playground; ``env_id`` is the id errors name. EnvError (one line) when the extra or the task is missing.
    """
    env_id = env_id or f"{PLAYGROUND_PREFIX}{task}"
    try:
        from mujoco_playground import registry
    except ImportError:
        raise EnvError(
            f"{env_id} needs the optional extra: pip install -e '.[playground]' "
            "(or pip install 'td3[playground]')"
        ) from None
    tasks = sorted(registry.dm_control_suite.ALL_ENVS)
    if task not in tasks:
        import difflib

        close = difflib.get_close_matches(task, tasks, n=3)
        hint = (
            f"did you mean {', '.join(close)}?"
            if close
            else f"the DM Control Suite tasks: {', '.join(tasks)}"
        )
        raise EnvError(f"unknown Playground task {task!r}; {hint}")
    config = registry.get_default_config(task)
    env = registry.load(task, config_overrides={"impl": impl})
    # ml_collections types a ConfigDict field as any value it may hold; Playground's episode_length is an int
    return env, int(config.episode_length)  # pyright: ignore[reportArgumentType]
