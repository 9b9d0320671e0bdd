"""SALE (Fujimoto et al. 2023, section 4): the state and state-action embeddings TD7 learns.

The encoder has two halves: f(s) -> z_s and g(z_s, a) -> z_sa, each three linear layers with ELU between
them (256 wide, embeddings 256 wide, as in the authors' code). z_s is AvgL1Norm-ed, z_sa is not. Its loss
makes g's output predict the next state's embedding, ``mean((g(f(s), a) - f(s'))^2)``, with no gradient
into the target f(s'): the embeddings learn the environment's dynamics, not the value.

The actor and critics read the embeddings of *fixed* copies of the encoder (refreshed at every hard
target copy, td3.agent.td7), so that their inputs change only every ``target_update_rate`` updates.
"""

from __future__ import annotations

from typing import cast

import flax.linen as nn
import jax
import jax.numpy as jnp

from td3.agent.networks import Linear


def elu(x: jax.Array) -> jax.Array:
    """ELU: x where x > 0, else exp(x) - 1 (torch's F.elu to float32 rounding). Written with exp rather
    than expm1, which XLA's CPU backend evaluates more slowly: 4% of td7's update on one core (measured
    at Ant-v5's sizes, the two versions interleaved in one process; docs/td7.md)."""
    return jnp.where(x > 0, x, jnp.exp(jnp.minimum(x, 0.0)) - 1.0)


def avg_l1_norm(x: jax.Array, eps: float = 1e-8) -> jax.Array:
    """x divided by the mean of its absolute values over the last axis (at least ``eps``):
    AvgL1Norm(x) = x / max(mean_i |x_i|, eps), so that every row's entries average 1 in magnitude."""
    return x / jnp.maximum(jnp.mean(jnp.abs(x), axis=-1, keepdims=True), eps)


class Encoder(nn.Module):
    """f (``zs``) and g (``zsa``); ``__call__`` runs both, which initialises every parameter."""

    zs_dim: int = 256
    hidden: int = 256
    matmul_dtype: str = "float32"

    def setup(self) -> None:
        self.zs1, self.zs2 = Linear(self.hidden, self.matmul_dtype), Linear(self.hidden, self.matmul_dtype)
        self.zs3 = Linear(self.zs_dim, self.matmul_dtype)
        self.zsa1, self.zsa2 = Linear(self.hidden, self.matmul_dtype), Linear(self.hidden, self.matmul_dtype)
        self.zsa3 = Linear(self.zs_dim, self.matmul_dtype)

    def zs(self, obs: jax.Array) -> jax.Array:
        """f(s): the state's embedding, AvgL1Norm-ed."""
        x = elu(self.zs1(obs))
        x = elu(self.zs2(x))
        return avg_l1_norm(self.zs3(x))

    def zsa(self, zs: jax.Array, action: jax.Array) -> jax.Array:
        """g(z_s, a): the state-action embedding, a prediction of f(s')."""
        x = elu(self.zsa1(jnp.concatenate([zs, action], -1)))
        x = elu(self.zsa2(x))
        return self.zsa3(x)

    def __call__(self, obs: jax.Array, action: jax.Array) -> tuple[jax.Array, jax.Array]:
        zs = self.zs(obs)
        return zs, self.zsa(zs, action)


def encoder_loss(
    encoder: Encoder, params: dict, obs: jax.Array, action: jax.Array, next_obs: jax.Array
) -> jax.Array:
    """SALE's loss: mean over the batch and the embedding of (g(f(s), a) - f(s'))^2, the target f(s')
    held fixed (no gradient flows into it)."""
    # flax types apply's result Any | (output, state); each of these methods returns one array
    next_zs = jax.lax.stop_gradient(cast(jax.Array, encoder.apply(params, next_obs, method=Encoder.zs)))
    zs = cast(jax.Array, encoder.apply(params, obs, method=Encoder.zs))
    pred = cast(jax.Array, encoder.apply(params, zs, action, method=Encoder.zsa))
    return jnp.mean((pred - next_zs) ** 2)
