"""Running observation statistics: the normalizer FastTD3 puts in front of actor and critics.

``ObsNorm`` is a pytree (mean, variance, count) updated with every batch of collected observations by
the exact parallel form of Welford's algorithm (Chan et al. 1979): after any sequence of updates it
holds the mean and the population variance of every row seen, whatever the batch sizes. It lives in
``TrainState.obs_norm``, so checkpoints, ``td3.load`` and ``td3 export`` carry it with the actor.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

STD_EPS = 1e-2  # added to the std: a feature that never varies is centred, not blown up


class ObsNorm(struct.PyTreeNode):
    mean: jax.Array  # float32 [obs_dim]
    var: jax.Array  # float32 [obs_dim]: population variance of the rows seen
    count: jax.Array  # float32: rows seen

    @classmethod
    def create(cls, obs_dim: int) -> ObsNorm:
        """Before any observation: the identity up to STD_EPS (mean 0, variance 1)."""
        return cls(
            jnp.zeros(obs_dim, jnp.float32), jnp.ones(obs_dim, jnp.float32), jnp.zeros((), jnp.float32)
        )

    def update(self, obs: jax.Array) -> ObsNorm:
        """The statistics of every row seen so far and the rows of ``obs`` ([n, obs_dim])."""
        obs = obs.reshape(-1, self.mean.shape[0]).astype(jnp.float32)
        n = jnp.float32(obs.shape[0])
        batch_mean = jnp.mean(obs, axis=0)
        batch_var = jnp.mean(jnp.square(obs - batch_mean), axis=0)
        total = self.count + n
        delta = batch_mean - self.mean
        mean = self.mean + delta * (n / total)
        m2 = self.var * self.count + batch_var * n + jnp.square(delta) * (self.count * n / total)
        return ObsNorm(mean, m2 / total, total)

    def __call__(self, obs: jax.Array) -> jax.Array:
        """``(obs - mean) / (std + STD_EPS)``, in float32."""
        return (obs.astype(jnp.float32) - self.mean) / (jnp.sqrt(self.var) + STD_EPS)


def apply(norm: ObsNorm | None, obs: jax.Array) -> jax.Array:
    """``obs`` as the networks see it: standardized where the run normalizes, unchanged otherwise."""
    return obs if norm is None else norm(obs)
