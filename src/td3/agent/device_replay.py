"""The replay buffer on the device: a ring of fixed capacity, a pytree carried through the jitted loop.

The counterpart of ``replay.ReplayBuffer`` (the host's) for the vectorized loop: ``add`` writes the N
transitions of one step of all envs, ``sample`` draws a uniform mini-batch (step 4) with a JAX key.
Both are pure: they return a new buffer (XLA updates it in place inside the loop).

n-step returns (``sample(..., n_step=n)``): the N rows of one step are written side by side, so with a
capacity that is a multiple of N the next transition of the same env is always N rows on. A sampled row
sums the rewards of up to n consecutive transitions of its env, gamma^m r_{t+m}, stopping after the
first that ended its episode (terminated or at a time limit) and before any not yet written; with k
the steps actually summed it bootstraps from the k-th one's s' with gamma^k, and is cut only if that
one terminated. A return never crosses an episode boundary, and k is the true k (FastTD3 issue #6).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from td3.agent.update import Batch
from td3.errors import ConfigError


class DeviceReplay(struct.PyTreeNode):
    obs: jax.Array  # [capacity, obs_dim]
    action: jax.Array  # [capacity, act_dim], in [-1, 1]
    reward: jax.Array  # [capacity]
    next_obs: jax.Array  # [capacity, obs_dim]: the true s', also at a time limit
    terminated: jax.Array  # [capacity]: 1 where the env ended the episode (not at a time limit)
    done: jax.Array  # [capacity]: 1 where the episode ended, terminated or at its time limit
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
            done=jnp.zeros((capacity,), f32),
            ptr=jnp.zeros((), jnp.int32),
            size=jnp.zeros((), jnp.int32),
        )

    @property
    def capacity(self) -> int:
        return int(self.reward.shape[0])

    def add(self, rows: Batch, done: jax.Array) -> DeviceReplay:
        """Write ``rows`` (a leading axis of n <= capacity transitions), overwriting the oldest (step 1).

        ``done`` marks the rows that ended their episode (terminated or truncated)."""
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
            done=self.done.at[idx].set(done.astype(jnp.float32)),
            ptr=(self.ptr + n) % capacity,
            size=jnp.minimum(self.size + n, capacity),
        )

    def sample(
        self, key: jax.Array, batch_size: int, n_step: int = 1, gamma: float = 0.99, num_envs: int = 1
    ) -> Batch:
        """A mini-batch of rows drawn uniformly with replacement from those filled (step 4).

        ``n_step`` > 1: each row is an n-step transition of its env (see the module's doc), with
        ``discount`` = gamma^k; the buffer must have been filled ``num_envs`` rows at a time.
        """
        idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(self.size, 1))
        if n_step == 1:
            return Batch(
                self.obs[idx], self.action[idx], self.reward[idx], self.next_obs[idx], self.terminated[idx]
            )
        return self.n_step(idx, n_step, gamma, num_envs)

    def n_step(self, idx: jax.Array, n: int, gamma: float, num_envs: int) -> Batch:
        """The n-step transitions starting at rows ``idx`` (written num_envs rows a step)."""
        capacity = self.capacity
        if capacity % num_envs:
            raise ConfigError(
                f"n-step returns need buffer_size ({capacity}) to be a multiple of num_envs ({num_envs})"
            )
        oldest = jnp.where(self.size < capacity, 0, self.ptr)
        age = (idx - oldest) % capacity  # rows written before idx's, counted from the oldest
        offsets = num_envs * jnp.arange(n, dtype=jnp.int32)  # the same env's next n-1 transitions
        rows = (idx[:, None] + offsets) % capacity  # [batch, n]
        written = age[:, None] + offsets < self.size
        done = self.done[rows]
        ended_before = (jnp.cumsum(done, axis=1) - done) > 0  # an episode end at an earlier step
        summed = written & ~ended_before  # a prefix: the first is always summed
        k = jnp.sum(summed, axis=1)
        powers = gamma ** jnp.arange(n, dtype=jnp.float32)
        reward = jnp.sum(jnp.where(summed, powers * self.reward[rows], 0.0), axis=1)
        last = jnp.take_along_axis(rows, (k - 1)[:, None], axis=1)[:, 0]
        discount = (gamma ** k.astype(jnp.float32)).astype(jnp.float32)
        return Batch(
            self.obs[idx], self.action[idx], reward, self.next_obs[last], self.terminated[last], discount
        )
