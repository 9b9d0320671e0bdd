"""The replay buffer on the device: a ring of fixed capacity, a pytree carried through the jitted loop.

The counterpart of ``replay.ReplayBuffer`` (the host's) for the vectorized loop: ``add`` writes the N
transitions of one step of all envs, ``sample`` draws a uniform mini-batch (step 4) with a JAX key.
Both are pure: they return a new buffer (XLA updates it in place inside the loop).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from td3.errors import ConfigError
from td3.update import Batch


class DeviceReplay(struct.PyTreeNode):
    obs: jax.Array  # [capacity, obs_dim]
    action: jax.Array  # [capacity, act_dim], in [-1, 1]
    reward: jax.Array  # [capacity]
    next_obs: jax.Array  # [capacity, obs_dim]: the true s', also at a time limit
    terminated: jax.Array  # [capacity]: 1 where the env ended the episode (not at a time limit)
    ptr: jax.Array  # int32: the next row to write
    size: jax.Array  # int32: rows filled, at most capacity

    @classmethod
    def create(cls, capacity: int, obs_dim: int, act_dim: int) -> DeviceReplay:
        if capacity < 1:
            raise ConfigError(f"buffer_size must be >= 1, got {capacity}")
        f32 = jnp.float32
        return cls(
            obs=jnp.zeros((capacity, obs_dim), f32),
            action=jnp.zeros((capacity, act_dim), f32),
            reward=jnp.zeros((capacity,), f32),
            next_obs=jnp.zeros((capacity, obs_dim), f32),
            terminated=jnp.zeros((capacity,), f32),
            ptr=jnp.zeros((), jnp.int32),
            size=jnp.zeros((), jnp.int32),
        )

    @property
    def capacity(self) -> int:
        return int(self.reward.shape[0])

    def add(self, rows: Batch) -> DeviceReplay:
        """Write ``rows`` (a leading axis of n <= capacity transitions), overwriting the oldest (step 1)."""
        n, capacity = rows.reward.shape[0], self.capacity
        if n > capacity:
            raise ConfigError(f"buffer_size ({capacity}) must be >= num_envs ({n})")
        idx = (self.ptr + jnp.arange(n, dtype=jnp.int32)) % capacity
        return self.replace(
            obs=self.obs.at[idx].set(rows.obs),
            action=self.action.at[idx].set(rows.action),
            reward=self.reward.at[idx].set(rows.reward),
            next_obs=self.next_obs.at[idx].set(rows.next_obs),
            terminated=self.terminated.at[idx].set(rows.terminated),
            ptr=(self.ptr + n) % capacity,
            size=jnp.minimum(self.size + n, capacity),
        )

    def sample(self, key: jax.Array, batch_size: int) -> Batch:
        """A mini-batch of rows drawn uniformly with replacement from those filled (step 4)."""
        idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(self.size, 1))
        return Batch(
            self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx], self.terminated[idx]
        )
