"""The actor and the twin critics (steps 2 and 3), as Flax modules.

Layers are initialised as PyTorch's ``nn.Linear`` is (weights and biases uniform in
+-1/sqrt(fan_in)), which is what the authors' code trains with; Flax's default (LeCun normal
weights, zero biases) is a different starting point.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

_BF16_MATMUL_FLAGS = ("amx_bf16", "avx512_bf16")  # x86 CPU flags (Linux /proc/cpuinfo names)


def cpu_flags(cpuinfo: str | None = None) -> set[str]:
    """The CPU's feature flags as Linux's /proc/cpuinfo (or the ``cpuinfo`` text given) lists them: its
    first "flags" line on x86, "Features" line on ARM; empty where there is none or it cannot be read."""
    if cpuinfo is None:
        try:
            with open("/proc/cpuinfo", encoding="utf-8", errors="replace") as f:
                cpuinfo = f.read()
        except OSError:
            return set()
    for line in cpuinfo.splitlines():
        key, _, value = line.partition(":")
        if key.strip() in ("flags", "Features"):
            return set(value.split())
    return set()


def cpu_has_bf16_matmul(cpuinfo: str | None = None) -> bool:
    """Whether the CPU multiplies bfloat16 matrices in hardware (AMX-BF16 or AVX512-BF16).

    Read with ``cpu_flags``; False where they cannot be read, so an unknown CPU gets float32. The
    speed-up of bfloat16 was measured on a CPU with both flags.
    """
    return not cpu_flags(cpuinfo).isdisjoint(_BF16_MATMUL_FLAGS)


@functools.cache
def auto_matmul_dtype() -> str:
    """What ``matmul_dtype="auto"`` means here: bfloat16 on a GPU or a CPU with bfloat16 matrix
    instructions, float32 elsewhere. (A GPU's or TPU's matrix units take bfloat16 natively.)"""
    if jax.default_backend() in ("gpu", "cuda", "rocm", "tpu"):
        return "bfloat16"
    return "bfloat16" if cpu_has_bf16_matmul() else "float32"


def matmul(x: jax.Array, kernel: jax.Array, dtype: str = "float32") -> jax.Array:
    """x @ kernel with its inputs rounded to ``dtype``, summed and returned in float32.

    "bfloat16" is mixed precision: parameters, activations, gradients and optimizer states stay
    float32; the inputs of every matmul, forward and backward, keep 8 mantissa bits instead of 24.
    On a CPU with AMX the benchmark measured these matmuls at ~2x the float32 rate (see README, Speed).
    """
    if dtype == "auto":
        dtype = auto_matmul_dtype()
    if dtype == "float32" or kernel.shape[-1] == 1:
        # A scalar output layer is a matrix-vector product: memory-bound, no faster in bfloat16.
        return x @ kernel
    return _low_precision_matmul(x, kernel)


def _dot(a: jax.Array, b: jax.Array, dims: tuple) -> jax.Array:
    a, b = a.astype(jnp.bfloat16), b.astype(jnp.bfloat16)
    return jax.lax.dot_general(a, b, (dims, ((), ())), preferred_element_type=jnp.float32)


@jax.custom_vjp
def _low_precision_matmul(x: jax.Array, kernel: jax.Array) -> jax.Array:
    return _dot(x, kernel, ((x.ndim - 1,), (0,)))


def _low_precision_fwd(x: jax.Array, kernel: jax.Array) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
    return _low_precision_matmul(x, kernel), (x, kernel)


def _low_precision_bwd(res: tuple[jax.Array, jax.Array], g: jax.Array) -> tuple[jax.Array, jax.Array]:
    # Without this rule JAX's own transpose multiplies the float32 cotangent by a bfloat16 operand,
    # which XLA runs as a float32 matmul: two thirds of the work would not get faster.
    x, kernel = res
    dx = _dot(g, kernel, ((g.ndim - 1,), (1,)))  # g @ kernel.T
    # x.T @ g with the transpose written out first: XLA's fast bfloat16 kernels (its YNN fusions) take
    # only row-major operands, the left one contracted over its last axis, and multiply anything else
    # in float32. A transpose behind a barrier alone stays a column-major view; flattening it behind
    # the barrier makes XLA write the transposed rows (measured: update 2.96 -> 2.35 ms on Ant-v5).
    x2 = x.reshape(-1, x.shape[-1]).astype(jnp.bfloat16)
    x_t = jax.lax.optimization_barrier(x2.T.reshape(-1)).reshape(x2.shape[1], x2.shape[0])
    dkernel = _dot(x_t, g.reshape(-1, g.shape[-1]), ((1,), (0,)))
    return dx, dkernel


_low_precision_matmul.defvjp(_low_precision_fwd, _low_precision_bwd)


def _uniform(bound: float | jax.Array):
    def init(key: jax.Array, shape: tuple[int, ...], dtype=jnp.float32) -> jax.Array:
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


class Linear(nn.Module):
    """A dense layer initialised like ``torch.nn.Linear``."""

    features: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        bound = 1.0 / jnp.sqrt(x.shape[-1])
        kernel = self.param("kernel", _uniform(bound), (x.shape[-1], self.features))
        bias = self.param("bias", _uniform(bound), (self.features,))
        return matmul(x, kernel, self.matmul_dtype) + bias


class MLP(nn.Module):
    hidden_sizes: Sequence[int]
    out_features: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden_sizes:
            x = nn.relu(Linear(width, self.matmul_dtype)(x))
        return Linear(self.out_features, self.matmul_dtype)(x)


# --8<-- [start:actor]
class Actor(nn.Module):
    """pi_phi(s) in [-1, 1]^act_dim (tanh output); the env wrapper maps it to the env's bounds."""

    hidden_sizes: Sequence[int]
    act_dim: int
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return jnp.tanh(MLP(self.hidden_sizes, self.act_dim, self.matmul_dtype)(obs))
        # --8<-- [end:actor]


def act_on_host(actor: dict, obs: np.ndarray) -> np.ndarray:
    """pi_phi(s) in numpy float32 from the Actor's parameters on the host (``jax.device_get``).

    Used for exploration when update_every > 1, so that acting never waits behind a round of updates
    queued on the device. Matches ``Actor.apply`` to float32 rounding (bfloat16 runs act in float32 here).
    """
    layers = actor["params"]["MLP_0"]
    x = obs
    for i in range(len(layers)):
        x = x @ layers[f"Linear_{i}"]["kernel"] + layers[f"Linear_{i}"]["bias"]
        if i < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return np.tanh(x)


def ensemble(module: type[nn.Module], size: int) -> type[nn.Module]:
    """``size`` independent copies of ``module`` evaluated as one batched module: parameters stacked on a
    leading axis, inputs shared, outputs stacked (the twin critics of TD3 and TD7)."""
    return nn.vmap(
        module,
        variable_axes={"params": 0},
        split_rngs={"params": True},
        # flax leaves in_axes unannotated (typed int by its default 0); None, inputs shared, is valid
        in_axes=None,  # pyright: ignore[reportArgumentType]
        out_axes=0,
        axis_size=size,
    )


# --8<-- [start:critics]
class Critics(nn.Module):
    """``num_critics`` independent Q(s, a) networks, evaluated as one batched module.

    Input is concat(s, a) at the first layer (step 3). Output shape: (num_critics, batch), or with
    ``outputs`` = N > 1 (distributional critics) (num_critics, batch, N) logits.
    """

    hidden_sizes: Sequence[int]
    num_critics: int = 2
    matmul_dtype: str = "float32"
    outputs: int = 1  # 1: Q(s, a); N: the logits of a C51 distribution over N atoms

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        critics = ensemble(MLP, self.num_critics)(self.hidden_sizes, self.outputs, self.matmul_dtype)
        out = critics(jnp.concatenate([obs, action], -1))
        return out[..., 0] if self.outputs == 1 else out
        # --8<-- [end:critics]
