"""The actor and the twin critics (steps 2 and 3), as Flax modules.

Layers are initialised as PyTorch's ``nn.Linear`` is (weights and biases uniform in
+-1/sqrt(fan_in)), which is what the authors' code trains with; Flax's default (LeCun normal
weights, zero biases) is a different starting point.
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def _uniform(bound: float):
    def init(key: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class Linear(nn.Module):
    """A dense layer initialised like ``torch.nn.Linear``."""

    features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        bound = 1.0 / jnp.sqrt(x.shape[-1])
        kernel = self.param("kernel", _uniform(bound), (x.shape[-1], self.features))
        bias = self.param("bias", _uniform(bound), (self.features,))
        return x @ kernel + bias


class MLP(nn.Module):
    hidden_sizes: Sequence[int]
    out_features: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden_sizes:
            x = nn.relu(Linear(width)(x))
        return Linear(self.out_features)(x)


class Actor(nn.Module):
    """pi_phi(s) in [-1, 1]^act_dim (tanh output); the env wrapper maps it to the env's bounds."""

    hidden_sizes: Sequence[int]
    act_dim: int

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.tanh(MLP(self.hidden_sizes, self.act_dim)(obs))


class Critics(nn.Module):
    """``num_critics`` independent Q(s, a) networks, evaluated as one batched module.

    Input is concat(s, a) at the first layer (step 3). Output shape: (num_critics, batch).
    """

    hidden_sizes: Sequence[int]
    num_critics: int = 2

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(
            MLP,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=None,
            out_axes=0,
            axis_size=self.num_critics,
        )
        q = ensemble(self.hidden_sizes, 1)(jnp.concatenate([obs, action], axis=-1))
        return q[..., 0]
