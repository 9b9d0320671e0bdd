"""td7's figures (``bench.py --td7``): its update alone on one core and on all, its matmul FLOPs by layer
shapes and XLA's count, the CPU's best float32 matmul rate as the limit, and the authors' TD7 code.

- ``td7_matmuls``: every matmul of one ``TD7.update`` (td3.agent.td7) from its layer shapes, forward and
  backward as autodiff needs them: a weight gradient for every trained layer, an input gradient for every
  layer whose input carries a gradient (none at a network's input, none into a fixed copy). Element-wise
  work (ELU, AvgL1Norm, Adam over ~1.1M parameters) is not counted, which is why XLA's cost analysis
  counts more.
- ``worker_td7_update``: the jitted update with its state donated, on one device batch, ``n`` calls after
  warm-up, best of 5; run in a subprocess pinned to one core (and single-threaded XLA) or on every core.
  Then the same as a burst runs it (LAP's batch drawn on the host from the sum tree, the update, its
  priorities written back before the next draw): what a burst spends outside the update's compute.
- ``best_matmul_rate``: the best of large square float32 matmuls (1024 and 2048) and the 256-row chain
  of the update's widest shape, all cores: the rate no schedule of these matmuls can beat here.
- ``worker_td7_reference``: the authors' TD7 (sfujim/TD7: ``TD7.py`` and ``buffer.py`` imported from the
  folder ``--td7-reference`` names; PyTorch) driven as its main.py drives it (uniform random actions until
  the first episode end after ``--start-steps``, then its actor with exploration noise, a burst of
  updates and a checkpoint assessment at each episode's end), through Gymnasium's API.

td7 and the reference train in bursts at episode ends, so their training rate is taken over whole
episodes (``clock.episode_window``): N env steps from the second episode start at or after step S+W, so
that the first burst (td7's compilation of its update and checkpoint) is behind the window, as it is in a
long run, and every env step in it has been followed by its update.
"""

from __future__ import annotations

import statistics
import sys
import time
from typing import Any

import numpy as np

from .clock import BURST_EPISODES, Phases, StepClock, episode_window
from .limit import Matmul, time_matmul

HIDDEN = ZS = 256  # the td7 preset's widths (the authors' hdim and zs_dim)


def _layer(m: int, k: int, n: int, count: float, dx: bool, dw: bool) -> list[Matmul]:
    """A dense layer (m x k) @ (k x n): its forward, and the input and weight gradients asked for."""
    out = [Matmul(m, k, n, count)]
    if dx:
        out.append(Matmul(m, n, k, count))  # dY @ W^T
    if dw:
        out.append(Matmul(k, m, n, count))  # X^T @ dY
    return out


def _net(widths: list[int], rows: int, count: float, grad: str, dx_first: bool = False) -> list[Matmul]:
    """A network of dense layers ``widths[i] -> widths[i + 1]``. ``grad``: "" (forward only), "input"
    (input gradients, no weight gradients: a fixed network a gradient flows through), "train" (weight
    gradients, and input gradients past the first layer, or at it too with ``dx_first``)."""
    out: list[Matmul] = []
    for i, (k, n) in enumerate(zip(widths[:-1], widths[1:], strict=True)):
        dx = grad == "input" or (grad == "train" and (i > 0 or dx_first))
        out += _layer(rows, k, n, count, dx, grad == "train")
    return out


def td7_matmuls(obs_dim: int, act_dim: int, batch: int = 256, policy_delay: int = 2) -> list[Matmul]:
    """Every matmul of one td7 update, in TD7.update's order (the actor's every ``policy_delay``-th)."""
    h, z = HIDDEN, ZS
    f = [obs_dim, h, h, z]  # the encoder's f(s) -> z_s
    g = [z + act_dim, h, h, z]  # g(z_s, a) -> z_sa
    actor = [obs_dim, h]  # AvgL1Norm(l0(s)), then [l0 | z_s] -> h -> h -> act
    actor_rest = [h + z, h, h, act_dim]
    critic = [obs_dim + act_dim, h]  # AvgL1Norm(q0(s, a)), then [q0 | z_sa | z_s] -> h -> h -> 1
    critic_rest = [h + 2 * z, h, h, 1]
    b, d = batch, 1.0 / policy_delay
    return [
        # 1. the encoder's step: f(s') as the target, f(s) and g(z_s, a) trained (z_s's gradient flows
        # from g into f, so g's first layer takes an input gradient)
        *_net(f, b, 1, ""),
        *_net(f, b, 1, "train"),
        *_net(g, b, 1, "train", dx_first=True),
        # 2. the target: the fixed target encoder on s' and (s', a'), the target actor, both target critics
        *_net(f, b, 1, ""),
        *_net(actor, b, 1, ""),
        *_net(actor_rest, b, 1, ""),
        *_net(g, b, 1, ""),
        *_net(critic, b, 2, ""),
        *_net(critic_rest, b, 2, ""),
        # the fixed encoder's z_s and z_sa of the batch; both critics forward and backward
        *_net(f, b, 1, ""),
        *_net(g, b, 1, ""),
        *_net(critic, b, 2, "train"),
        *_net(critic_rest, b, 2, "train", dx_first=True),  # into q0, through AvgL1Norm
        # 4. the actor's step: pi(s) trained, the fixed g on (z_s, pi), both critics carrying the gradient
        # to pi's action (through q0 and g's first layer)
        *_net(actor, b, d, "train"),
        *_net(actor_rest, b, d, "train", dx_first=True),
        *_net(g, b, d, "input"),
        *_net(critic, b, 2 * d, "input"),
        *_net(critic_rest, b, 2 * d, "input"),
    ]


def best_matmul_rate(dtype: str = "float32") -> dict[str, Any]:
    """GFLOP/s of large square matmuls and of the update's widest shape, this process's cores; the best."""
    shapes = [(1024, 1024, 1024), (2048, 2048, 2048), (256, 2 * ZS + HIDDEN, HIDDEN)]
    rates = {f"{m}x{k}x{n}": 2 * m * k * n / time_matmul(m, k, n, dtype) / 1e9 for m, k, n in shapes}
    return {"gflops": rates, "best_gflops": max(rates.values())}


def worker_td7_update(obs_dim: int, act_dim: int, dtype: str, n: int) -> dict[str, Any]:
    """The td7 preset's update alone: updates/s on one device batch, and XLA's FLOP count."""
    import jax
    from update_clock import random_batch

    from td3.agent.config import preset
    from td3.agent.td7 import TD7

    agent = TD7(preset("td7", matmul_dtype=dtype), obs_dim, act_dim)
    batch = jax.device_put(random_batch(np.random.default_rng(0), 256, obs_dim, act_dim))
    state = agent.init(jax.random.PRNGKey(0))
    update = jax.jit(agent.update, donate_argnums=0).lower(state, batch).compile()
    cost = update.cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    for _ in range(10):
        state = update(state, batch)[0]
    jax.block_until_ready(state)
    times = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            state = update(state, batch)[0]
        jax.block_until_ready(state)
        times.append((time.perf_counter() - t0) / n)
    # The same updates as a burst runs them (td3.training.td7): each batch drawn from LAP's sum tree on
    # the host after the previous update's priorities were written back, so nothing overlaps.
    buf = _filled_lap_buffer(100_000, obs_dim, act_dim)
    rng = np.random.default_rng(1)
    bursts = []
    for _ in range(5):
        t0 = time.perf_counter()
        for _ in range(n):
            sampled, idx = buf.sample_prioritized(rng, 256)
            state, _, prio = update(state, sampled)
            buf.update_priority(idx, np.asarray(prio))
        jax.block_until_ready(state)
        bursts.append((time.perf_counter() - t0) / n)
    return {
        "updates_per_s": 1 / min(times),
        "ms_best": 1e3 * min(times),
        "ms_median": 1e3 * statistics.median(times),
        "burst_ms_best": 1e3 * min(bursts),
        "burst_outside_update_ms": 1e3 * (min(bursts) - min(times)),
        "xla_flops": float(cost.get("flops", float("nan"))),
        "n": n,
    }


def _filled_lap_buffer(rows: int, obs_dim: int, act_dim: int) -> Any:
    """td3's PrioritizedReplay holding ``rows`` random transitions (workers.fill_episodes) and priorities."""
    from td3.agent.lap import PrioritizedReplay

    from .workers import fill_episodes

    rng = np.random.default_rng(0)
    buf = PrioritizedReplay(1_000_000, obs_dim, act_dim)
    fill_episodes(buf, rows, rng)
    buf.update_priority(np.arange(rows), rng.uniform(1.0, 3.0, rows))
    return buf


def worker_td7_reference(env_id: str, ph: Phases, seed: int, folder: str) -> dict[str, Any]:
    """The authors' TD7 Agent, as their main.py trains it, on a StepClock-wrapped Gymnasium env."""
    import gymnasium as gym
    import torch

    sys.path.insert(0, str(folder))  # the authors' TD7.py imports its buffer.py by that name
    import TD7  # type: ignore[import-not-found]

    torch.manual_seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - the authors' code draws from numpy's global generator, as main.py seeds it
    env = StepClock(gym.make(env_id), ph.first, ph.total)
    limit = env.spec.max_episode_steps if env.spec and env.spec.max_episode_steps else 1000
    agent = TD7.Agent(
        env.observation_space.shape[0], env.action_space.shape[0], float(env.action_space.high[0])
    )
    env.action_space.seed(seed)
    state, _ = env.reset(seed=seed)
    allow_train, ep_steps, ep_return = False, 0, 0.0
    t0 = time.perf_counter()
    for t in range(ph.total + (limit + 1) * BURST_EPISODES):
        action = agent.select_action(np.array(state)) if allow_train else env.action_space.sample()
        next_state, reward, terminated, truncated, _ = env.step(action)
        ep_steps, ep_return = ep_steps + 1, ep_return + float(reward)
        # main.py's done: the env's end unless the time limit made it (Gymnasium says which)
        agent.replay_buffer.add(state, action, next_state, reward, float(terminated))
        state = next_state
        if terminated or truncated:
            if allow_train:
                agent.maybe_train_and_checkpoint(ep_steps, ep_return)
            if t >= ph.start:
                allow_train = True
            state, _ = env.reset()
            ep_steps, ep_return = 0, 0.0
    out = episode_window(env, ph.first, ph.total)
    out["run_seconds"] = time.perf_counter() - t0
    out["torch_threads"] = torch.get_num_threads()
    return out
