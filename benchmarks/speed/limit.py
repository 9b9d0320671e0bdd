"""The measurements run in the main process: the env alone (the floor of every training loop), td3's
update-only rate, and the machine limit (the update's matmuls timed one by one, back to back).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from update_clock import UpdateClock, random_batch, timed

from .settings import BATCH, HIDDEN, POLICY_DELAY


def env_spaces(env_id: str) -> tuple[int, int]:
    from td3.envs.make import make_env, space_info

    info = space_info(make_env(env_id))
    return info["obs_dim"], info["act_dim"]


def bench_env_alone(env_id: str, steps: int) -> dict[str, float]:
    """Random-action env steps/s: the part of every training loop no learner can remove."""
    env = gym.make(env_id)
    env.action_space.seed(0)
    env.reset(seed=0)
    actions = [env.action_space.sample() for _ in range(steps)]
    t0 = time.perf_counter()
    for a in actions:
        _, _, terminated, truncated, _ = env.step(a)
        if terminated or truncated:
            env.reset()
    return {"env_steps_per_s": steps / (time.perf_counter() - t0)}


def _timed(fn: Callable[[], Any], repeats: int = 3) -> list[float]:
    return [timed(fn) for _ in range(repeats)]


def bench_update(
    obs_dim: int, act_dim: int, n_updates: int, scan_len: int, dtype: str = "float32"
) -> dict[str, float]:
    """Updates/s of td3's jitted update: device batch, host numpy batch, and lax.scan."""
    import jax

    import td3
    from td3.agent.update import TD3

    config = td3.TD3Config(
        hidden_sizes=HIDDEN, batch_size=BATCH, policy_delay=POLICY_DELAY, matmul_dtype=dtype
    )
    agent = TD3(config, obs_dim, act_dim)
    rng = np.random.default_rng(0)
    host = random_batch(rng, BATCH, obs_dim, act_dim)
    device = jax.device_put(host)
    stacked = jax.device_put(random_batch(rng, BATCH, obs_dim, act_dim, (scan_len,)))
    clock = UpdateClock(agent, scan_len, stacked=True)
    clock.loop(device, 20)  # compile and warm up
    clock.loop(host, 20)
    clock.scanned(stacked, 2)
    calls = max(1, n_updates // scan_len)
    dev_t = statistics.median(_timed(lambda: clock.loop(device, n_updates)))
    host_t = statistics.median(_timed(lambda: clock.loop(host, n_updates)))
    scan_t = statistics.median(_timed(lambda: clock.scanned(stacked, calls)))
    return {
        "updates_per_s": n_updates / dev_t,
        "host_batch_updates_per_s": n_updates / host_t,
        "scan_updates_per_s": calls * scan_len / scan_t,
        "n_updates": n_updates,
        "scan_len": scan_len,
    }


@dataclass(frozen=True)
class Matmul:
    """``count`` products (m x k) @ (k x n) per update (fractional: every policy_delay-th update)."""

    m: int
    k: int
    n: int
    count: float

    @property
    def flops(self) -> float:
        return 2.0 * self.m * self.k * self.n * self.count


def mlp_matmuls(in_dim: int, out_dim: int, count: float, backward: bool) -> list[Matmul]:
    """The matmuls of one MLP (``HIDDEN`` widths) on a batch: forward, and if asked backward."""
    dims = [in_dim, *HIDDEN, out_dim]
    out: list[Matmul] = []
    for i, o in zip(dims[:-1], dims[1:], strict=True):
        out.append(Matmul(BATCH, i, o, count))  # forward: X @ W
        if backward:
            out.append(Matmul(BATCH, o, i, count))  # input gradient: dY @ W^T
            out.append(Matmul(i, BATCH, o, count))  # weight gradient: X^T @ dY
    return out


def update_matmuls(obs_dim: int, act_dim: int) -> list[Matmul]:
    """Every matmul of one td3 update, as TD3.update runs them (two critics, policy delay)."""
    q_in, delayed = obs_dim + act_dim, 1.0 / POLICY_DELAY
    return [
        *mlp_matmuls(obs_dim, act_dim, 1, backward=False),  # target actor forward (step 5)
        *mlp_matmuls(q_in, 1, 2, backward=False),  # two target critics forward (step 7)
        *mlp_matmuls(q_in, 1, 2, backward=True),  # two critics forward + backward (steps 10-12)
        *mlp_matmuls(obs_dim, act_dim, delayed, backward=True),  # actor forward + backward (step 13)
        *mlp_matmuls(q_in, 1, delayed, backward=True),  # ... through critic 1
    ]


def time_matmul(
    m: int, k: int, n: int, dtype: str = "float32", reps: int = 64, min_seconds: float = 0.1
) -> float:
    """Seconds per (m x k) @ (k x n) with ``dtype`` inputs, summed in float32; jitted, in a fori_loop."""
    import jax
    import jax.numpy as jnp

    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.standard_normal((m, k)), dtype)
    b = jnp.asarray(rng.standard_normal((k, n)), dtype)
    perturb_a = m * k <= k * n  # perturb the smaller operand each iteration, so nothing is hoisted

    @jax.jit
    def chain(a: jax.Array, b: jax.Array) -> jax.Array:
        def body(_: int, s: jax.Array) -> jax.Array:
            s = s.astype(dtype)
            lhs, rhs = (a + s, b) if perturb_a else (a, b + s)
            out = jnp.dot(lhs, rhs, preferred_element_type=jnp.float32)
            return 1e-30 * jnp.sum(out)

        return jax.lax.fori_loop(0, reps, body, jnp.zeros((), jnp.float32))

    chain(a, b).block_until_ready()
    calls = 1
    while True:
        t0 = time.perf_counter()
        for _ in range(calls):
            chain(a, b).block_until_ready()
        if time.perf_counter() - t0 >= min_seconds:
            break
        calls *= 2
    best = min(_timed(lambda: [chain(a, b).block_until_ready() for _ in range(calls)], repeats=5))
    return best / (calls * reps)


def bench_limit(obs_dim: int, act_dim: int, dtype: str = "float32") -> dict[str, Any]:
    """FLOPs per update and the update rate a perfect implementation would reach here.

    For bfloat16 the critics' scalar output layers stay float32, as td3 runs them.
    """
    matmuls = update_matmuls(obs_dim, act_dim)
    shapes = sorted({(mm.m, mm.k, mm.n) for mm in matmuls} | {(BATCH, 256, 256)})

    def shape_dtype(m: int, k: int, n: int) -> str:
        return "float32" if 1 in (k, n) else dtype

    seconds = {shape: time_matmul(*shape, dtype=shape_dtype(*shape)) for shape in shapes}
    flops = sum(mm.flops for mm in matmuls)
    ideal = sum(mm.count * seconds[(mm.m, mm.k, mm.n)] for mm in matmuls)
    return {
        "flops_per_update": flops,
        "peak_gflops_256": 2 * BATCH * 256 * 256 / seconds[(BATCH, 256, 256)] / 1e9,
        "shape_weighted_gflops": flops / ideal / 1e9,
        "limit_updates_per_s": 1 / ideal,
        "matmul_gflops": {f"{m}x{k}x{n}": 2 * m * k * n / s / 1e9 for (m, k, n), s in seconds.items()},
    }
