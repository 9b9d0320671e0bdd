"""Timing td3's jitted TD3 update with no env: what ``speed/limit.py`` (the CPU benchmark's update-only
rate) and ``gpu/update_rate.py`` (the GPU run) share. Imports only numpy, jax and td3, so the GPU run
needs neither gymnasium nor MuJoCo.

Two ways to run updates, each on the state of the last call (donated, as the loops call them):
``loop``, one jitted call per update (the classic loop); ``scanned``, ``scan_len`` updates in one
``lax.scan`` call (the vectorized loop), over ``scan_len`` stacked batches or one batch again and again.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np


def random_batch(
    rng: np.random.Generator, rows: int, obs_dim: int, act_dim: int, lead: tuple[int, ...] = ()
) -> Any:
    """A random float32 Batch of ``rows`` transitions (``lead`` stacks several), 1% of them terminal."""
    from td3.agent.update import Batch

    f32 = np.float32
    return Batch(
        obs=rng.standard_normal((*lead, rows, obs_dim)).astype(f32),
        action=rng.uniform(-1, 1, (*lead, rows, act_dim)).astype(f32),
        reward=rng.standard_normal((*lead, rows)).astype(f32),
        next_obs=rng.standard_normal((*lead, rows, obs_dim)).astype(f32),
        terminated=(rng.random((*lead, rows)) < 0.01).astype(f32),
    )


def timed(fn: Callable[[], Any]) -> float:
    """Seconds one call of ``fn`` takes."""
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


class UpdateClock:
    """``agent``'s update, jitted with its state donated, and a ``lax.scan`` of ``scan_len`` of them.

    ``stacked``: the scan reads one batch per update from a batch with a leading ``scan_len`` axis;
    otherwise it repeats the one batch it is given ``scan_len`` times.
    """

    def __init__(self, agent: Any, scan_len: int, stacked: bool) -> None:
        import jax

        self.update = jax.jit(agent.update, donate_argnums=0)
        if stacked:

            def scan_fn(state: Any, batches: Any) -> Any:
                return jax.lax.scan(lambda s, b: (agent.update(s, b)[0], None), state, batches)[0]

        else:

            def scan_fn(state: Any, batch: Any) -> Any:
                step = lambda s, _: (agent.update(s, batch)[0], None)  # noqa: E731
                return jax.lax.scan(step, state, None, length=scan_len)[0]

        self.scan = jax.jit(scan_fn, donate_argnums=0)
        self.scan_len = scan_len
        self.state = agent.init(jax.random.PRNGKey(0))

    def loop(self, batch: Any, n: int) -> None:
        """``n`` updates, one jitted call each, on ``batch`` (on the device or a host numpy one)."""
        import jax

        state = self.state
        for _ in range(n):
            state, _ = self.update(state, batch)
        self.state = jax.block_until_ready(state)

    def scanned(self, batches: Any, n_calls: int) -> None:
        """``n_calls`` scan calls, ``n_calls * scan_len`` updates."""
        import jax

        state = self.state
        for _ in range(n_calls):
            state = self.scan(state, batches)
        self.state = jax.block_until_ready(state)
