"""Throughput of the vectorized loop: env-steps/s and updates/s of its jitted chunks, compile apart.

    python benchmarks/vector_speed.py --env toy --num-envs 64 --updates-per-step 2
    python benchmarks/vector_speed.py --env playground:CheetahRun --num-envs 128   # needs .[playground]

Times one chunk to compile (first call), then ``--chunks`` chunks of ``--iterations`` iterations, past
start_steps (so every iteration updates). Prints one JSON line. The toy env is tests/jax_toy_envs.py's
ConstantEnv (obs 3, action 2): it measures the loop and the learner with an env that costs nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import jax

from td3.agent.config import TD3Config
from td3.agent.update import TD3
from td3.envs.native import AutoReset, make_jax_env
from td3.training import vector


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="toy", help="toy, or playground:TASK")
    p.add_argument("--num-envs", type=int, default=64)
    p.add_argument("--updates-per-step", type=int, default=1)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--hidden", default="256,256")
    p.add_argument("--iterations", type=int, default=50, help="iterations per chunk")
    p.add_argument("--chunks", type=int, default=3)
    p.add_argument("--impl", default="jax", help="Playground backend: jax or warp")
    args = p.parse_args()

    if args.env == "toy":
        sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
        from jax_toy_envs import ConstantEnv

        env, length = ConstantEnv(), 1000
    else:
        env, length = make_jax_env(args.env, impl=args.impl)
    n = args.num_envs
    config = TD3Config(
        hidden_sizes=tuple(int(h) for h in args.hidden.split(",")),
        num_envs=n,
        updates_per_step=args.updates_per_step,
        batch_size=args.batch_size,
        buffer_size=max(100_000, n * args.iterations * (args.chunks + 1)),
        start_steps=0,
    )
    envs = AutoReset(env, n, length)
    vec = vector.Vector(TD3(config, envs.obs_dim, envs.act_dim), envs, 1)
    carry = vec.init(0)
    # Fill one batch's worth first so that every timed iteration updates.
    warm = max(1, -(-config.batch_size // n))
    tick = time.perf_counter()
    carry, _ = vector._chunk(vec, carry, warm)
    jax.block_until_ready(carry)
    warm_s = time.perf_counter() - tick
    tick = time.perf_counter()
    carry, _ = vector._chunk(vec, carry, args.iterations)  # compiles the timed length
    jax.block_until_ready(carry)
    compile_s = time.perf_counter() - tick
    tick = time.perf_counter()
    for _ in range(args.chunks):
        carry, _ = vector._chunk(vec, carry, args.iterations)
    jax.block_until_ready(carry)
    run_s = time.perf_counter() - tick
    iterations = args.chunks * args.iterations
    print(
        json.dumps(
            {
                "env": args.env,
                "num_envs": n,
                "updates_per_step": args.updates_per_step,
                "batch_size": args.batch_size,
                "hidden": args.hidden,
                "device": str(jax.devices()[0]),
                "first_call_s": round(warm_s, 1),
                "compile_and_first_chunk_s": round(compile_s, 1),
                "env_steps_per_s": round(iterations * n / run_s, 1),
                "updates_per_s": round(iterations * args.updates_per_step / run_s, 1),
                "iteration_ms": round(1000 * run_s / iterations, 2),
            }
        )
    )


if __name__ == "__main__":
    main()
