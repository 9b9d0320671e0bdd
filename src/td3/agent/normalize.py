"""Running observation statistics: the normalizer in front of actor and critics (FastTD3's, and the one
Plappert et al. 2018 use on the Fetch tasks, whose standardized values are clipped at +-5).

``ObsNorm`` is a pytree (mean, variance, count) updated with every batch of collected observations by
the exact parallel form of Welford's algorithm (Chan et al. 1979): after any sequence of updates it
holds the mean and the population variance of every row seen, whatever the batch sizes. It lives in
``TrainState.obs_norm``, so checkpoints, ``td3.load`` and ``td3 export`` carry it with the actor. Its
leaves may be jax or numpy arrays: the classic loop keeps a numpy copy on the host, updated at each
episode's end, and the vectorized loop a jax one on the device; the same formulas serve both.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

STD_EPS = 1e-2  # added to the std: a feature that never varies is centred, not blown up


def _xp(x: Any) -> Any:
    """numpy for numpy arrays, jax.numpy otherwise."""
    return np if isinstance(x, np.ndarray) else jnp


class ObsNorm(struct.PyTreeNode):
    mean: jax.Array  # float32 [obs_dim]
    var: jax.Array  # float32 [obs_dim]: population variance of the rows seen
    count: jax.Array  # float32: rows seen
    clip: float = struct.field(pytree_node=False, default=0.0)  # > 0: standardized values clipped to +-clip

    @classmethod
    def create(cls, obs_dim: int, clip: float = 0.0) -> ObsNorm:
        """Before any observation: the identity up to STD_EPS (mean 0, variance 1)."""
        return cls(
            jnp.zeros(obs_dim, jnp.float32), jnp.ones(obs_dim, jnp.float32), jnp.zeros((), jnp.float32), clip
        )

    def update(self, obs: jax.Array | np.ndarray) -> ObsNorm:
        """The statistics of every row seen so far and the rows of ``obs`` ([n, obs_dim])."""
        xp = _xp(self.mean)
        obs = xp.asarray(obs).reshape(-1, self.mean.shape[0]).astype(xp.float32)
        n = xp.float32(obs.shape[0])
        batch_mean = xp.mean(obs, axis=0)
        batch_var = xp.mean(xp.square(obs - batch_mean), axis=0)
        total = self.count + n
        delta = batch_mean - self.mean
        mean = self.mean + delta * (n / total)
        m2 = self.var * self.count + batch_var * n + xp.square(delta) * (self.count * n / total)
        return ObsNorm(mean, (m2 / total).astype(xp.float32), xp.asarray(total, xp.float32), self.clip)

    def __call__(self, obs: Any) -> Any:
        """``(obs - mean) / (std + STD_EPS)`` in float32, clipped to +-clip where clip > 0."""
        xp = _xp(self.mean)
        out = (xp.asarray(obs).astype(xp.float32) - self.mean) / (xp.sqrt(self.var) + STD_EPS)
        return xp.clip(out, -self.clip, self.clip) if self.clip > 0 else out


def apply(norm: ObsNorm | None, obs: Any) -> Any:
    """``obs`` as the networks see it: standardized where the run normalizes, unchanged otherwise."""
    return obs if norm is None else norm(obs)
