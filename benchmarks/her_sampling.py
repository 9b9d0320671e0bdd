"""What HER's relabeling costs an update: sampling from a full 1M-transition HER buffer against the update.

Run from the repository root (one core: ``taskset -c 1``)::

    python benchmarks/her_sampling.py --json her_sampling.json

Both buffers hold 1,000,000 transitions of 50-step episodes at FetchPush-v4's sizes (a flat observation of
31 numbers: achieved goal, desired goal, observation; 4 actions). Timed, each the median of ``--repeats``
timings of ``--calls`` calls:

- ``ReplayBuffer.sample`` of 256 (td3's plain replay) and ``HerReplay.sample`` of 256 with the ``future``
  strategy (k = 4: 204 rows relabeled, their rewards recomputed by a vectorized distance threshold, what
  the Fetch tasks' compute_reward does);
- the same for a round of 40 mini-batches in one draw, as the ``her`` preset samples them;
- the update alone at the ``her`` preset's sizes (3 x 256, batch 256): one jitted TD3 update, and a round
  of 40 in one ``lax.scan`` call, per update, on device-resident batches.

The figure that matters is sampling time per mini-batch over update time per update, for a round.
"""

from __future__ import annotations

import argparse
import functools
import json
import statistics
import time
from pathlib import Path

import jax
import numpy as np

import td3
from td3.agent.her import HerReplay, Relabel
from td3.agent.replay import ReplayBuffer
from td3.agent.update import TD3

OBS, ACT, GOAL, EPISODE = 31, 4, 3, 50
ACHIEVED, DESIRED = (0, 3), (3, 6)


def fetch_like_reward(achieved: np.ndarray, desired: np.ndarray) -> np.ndarray:
    """The Fetch tasks' sparse reward: -1 unless the goals are within 5 cm."""
    return -(np.linalg.norm(achieved - desired, axis=-1) > 0.05).astype(np.float32)


def fill(buf: ReplayBuffer, transitions: int, rng: np.random.Generator) -> None:
    obs = rng.normal(size=(EPISODE + 1, OBS)).astype(np.float32)
    action = rng.uniform(-1, 1, (EPISODE, ACT)).astype(np.float32)
    for episode in range(transitions // EPISODE):
        obs[:, :GOAL] += 0.01 * episode  # distinct episodes
        for t in range(EPISODE):
            buf.add(obs[t], action[t], -1.0, obs[t + 1], False, t == EPISODE - 1)


def median_s(fn, calls: int, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        for _ in range(calls):
            fn()
        times.append((time.perf_counter() - start) / calls)
    return statistics.median(times)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--transitions", type=int, default=1_000_000)
    p.add_argument("--calls", type=int, default=50)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--json", type=Path)
    args = p.parse_args()
    config = td3.preset("her", "FetchPush-v4")
    rng = np.random.default_rng(0)
    plain = ReplayBuffer(args.transitions, OBS, ACT)
    her = HerReplay(args.transitions, OBS, ACT, Relabel(ACHIEVED, DESIRED, fetch_like_reward, "future", 4))
    t0 = time.perf_counter()
    fill(plain, args.transitions, rng)
    fill(her, args.transitions, rng)
    fill_s = time.perf_counter() - t0
    batch, rounds = config.batch_size, config.round_updates
    out: dict[str, float] = {}
    out["plain_sample_256_ms"] = 1e3 * median_s(lambda: plain.sample(rng, batch), args.calls, args.repeats)
    out["her_sample_256_ms"] = 1e3 * median_s(lambda: her.sample(rng, batch), args.calls, args.repeats)
    out["plain_round_per_batch_ms"] = (
        1e3 * median_s(lambda: plain.sample(rng, batch, rounds), args.calls // 5, args.repeats) / rounds
    )
    out["her_round_per_batch_ms"] = (
        1e3 * median_s(lambda: her.sample(rng, batch, rounds), args.calls // 5, args.repeats) / rounds
    )

    agent = TD3(config, OBS, ACT)
    state = agent.init(jax.random.PRNGKey(0))
    one = jax.device_put(her.sample(rng, batch))
    many = jax.device_put(her.sample(rng, batch, rounds))
    update = jax.jit(agent.update)
    scan = jax.jit(functools.partial(jax.lax.scan, agent.update))
    jax.block_until_ready(update(state, one))
    jax.block_until_ready(scan(state, many))

    def run_one() -> None:
        jax.block_until_ready(update(state, one))

    def run_round() -> None:
        jax.block_until_ready(scan(state, many))

    out["update_ms"] = 1e3 * median_s(run_one, args.calls, args.repeats)
    out["round_per_update_ms"] = 1e3 * median_s(run_round, max(1, args.calls // 10), args.repeats) / rounds
    out["her_sampling_share_of_round"] = out["her_round_per_batch_ms"] / (
        out["her_round_per_batch_ms"] + out["round_per_update_ms"]
    )
    out["fill_s"] = fill_s
    for name, value in out.items():
        print(f"{name:32s} {value:10.4f}")
    if args.json:
        info = {"jax": jax.__version__, "numpy": np.__version__, "transitions": args.transitions}
        args.json.write_text(json.dumps({**out, **info}, indent=1) + "\n")


if __name__ == "__main__":
    main()
