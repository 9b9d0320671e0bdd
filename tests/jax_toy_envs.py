"""Small JAX-native environments with known answers, in MuJoCo Playground's interface.

``reset(key) -> state`` and ``step(state, action) -> state``; the state has ``obs``, ``reward`` and
``done`` (float32, as Playground's). Class attributes count traces of ``step`` to catch recompiles.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from td3.agent.config import TD3Config


class ToyState(struct.PyTreeNode):
    obs: jax.Array
    reward: jax.Array
    done: jax.Array
    t: jax.Array  # steps since reset: inside the state, never in the observation of ConstantEnv


class ConstantEnv:
    """Reward 1 every step; the observation never changes, so it says nothing about time or the end.

    ``terminate_at``: the env itself ends the episode (``done`` = 1) after that many steps; None = never.
    With a time limit of T and no termination, Q = 1 / (1 - gamma) if truncation bootstraps. If the last
    step of each episode were (wrongly) cut, the one fixed point for an observation that cannot tell the
    steps apart is Q = 1 / (1 - gamma (1 - 1/T)).
    """

    action_size = 2
    step_traces = 0

    def __init__(self, obs_dim: int = 3, terminate_at: int | None = None) -> None:
        self.obs_dim, self.terminate_at = obs_dim, terminate_at

    def reset(self, key: jax.Array) -> ToyState:
        del key
        return ToyState(jnp.ones(self.obs_dim), jnp.zeros(()), jnp.zeros(()), jnp.zeros((), jnp.int32))

    def step(self, state: ToyState, action: jax.Array) -> ToyState:
        type(self).step_traces += 1
        t = state.t + 1
        done = (t >= self.terminate_at) if self.terminate_at is not None else jnp.zeros((), bool)
        return ToyState(state.obs, jnp.ones(()), done.astype(jnp.float32), t)


class CounterEnv:
    """The observation is (steps since reset, a random start drawn at reset); reward = the action's sum.

    Makes every stored transition checkable by hand.
    """

    action_size = 1

    def __init__(self, terminate_at: int | None = None) -> None:
        self.terminate_at = terminate_at

    def reset(self, key: jax.Array) -> ToyState:
        start = jax.random.uniform(key, ())
        return ToyState(jnp.stack([0.0, start]), jnp.zeros(()), jnp.zeros(()), jnp.zeros((), jnp.int32))

    def step(self, state: ToyState, action: jax.Array) -> ToyState:
        t = state.t + 1
        done = (t >= self.terminate_at) if self.terminate_at is not None else jnp.zeros((), bool)
        obs = state.obs.at[0].set(t.astype(jnp.float32))
        return ToyState(obs, jnp.sum(action), done.astype(jnp.float32), t)


class NanEnv(ConstantEnv):
    """ConstantEnv whose observation turns NaN at its ``nan_at``-th step."""

    def __init__(self, nan_at: int) -> None:
        super().__init__()
        self.nan_at = nan_at

    def step(self, state: ToyState, action: jax.Array) -> ToyState:
        nxt = super().step(state, action)
        return nxt.replace(obs=jnp.where(nxt.t >= self.nan_at, jnp.nan, nxt.obs))


def toy_config(**changes) -> TD3Config:
    """The vectorized loop's settings for these envs: small nets, 4 envs, 2 updates per step."""
    base = dict(
        hidden_sizes=(32, 32),
        actor_lr=1e-3,
        critic_lr=1e-3,
        batch_size=64,
        buffer_size=2000,
        start_steps=40,
        gamma=0.9,
        tau=0.1,
        num_envs=4,
        updates_per_step=2,
        log_every=400,
        eval_every=800,
        eval_episodes=2,
        checkpoint_every=0,
    )
    return TD3Config(**{**base, **changes})
