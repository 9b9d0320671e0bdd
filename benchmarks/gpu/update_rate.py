"""td3's update-only rate at Ant-v5's sizes: TD3.update jitted, per dtype and batch size, as JSON.

The classic figure of ``benchmarks/bench.py`` (``speed/limit.py``'s bench_update) without the env: the
batch is random and already on the device, the networks 256-256, obs 105 and act 8 (Ant-v5), policy
delay 2. Two rates per case: ``updates_per_s``, one jitted call per update (donated state, as the
classic loop calls it), and ``scan_updates_per_s``, ``--scan`` updates inside one ``lax.scan`` call (as
the vectorized loop runs them). Each is the median of three timings of about ``--seconds`` each, after a
compile and a warm-up, which ``compile_s`` times. No gymnasium, no MuJoCo: only jax, flax, optax and td3.

    python benchmarks/gpu/update_rate.py --json update_rate.json        # 4 cases, about a minute on a GPU
    python benchmarks/gpu/update_rate.py --batches 256 --seconds 0.3    # a quick look on a CPU
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # benchmarks/: update_clock
from update_clock import UpdateClock, random_batch, timed  # noqa: E402


def bench_case(
    obs_dim: int, act_dim: int, batch: int, dtype: str, seconds: float, scan_len: int
) -> dict[str, Any]:
    import jax

    from td3.agent.config import TD3Config
    from td3.agent.update import TD3

    config = TD3Config(hidden_sizes=(256, 256), batch_size=batch, policy_delay=2, matmul_dtype=dtype)
    agent = TD3(config, obs_dim, act_dim)
    data = jax.device_put(random_batch(np.random.default_rng(0), batch, obs_dim, act_dim))
    clock = UpdateClock(agent, scan_len, stacked=False)  # one batch: scan_len stacked 32768-row ones are GBs
    compile_s = timed(lambda: clock.loop(data, 1)) + timed(lambda: clock.scanned(data, 1))
    n = max(5, int(20 * seconds / max(timed(lambda: clock.loop(data, 20)), 1e-9)))  # about `seconds` a timing
    calls = max(1, int(seconds / max(timed(lambda: clock.scanned(data, 2)) / 2, 1e-9)))
    loop_t = statistics.median(timed(lambda: clock.loop(data, n)) for _ in range(3))
    scan_t = statistics.median(timed(lambda: clock.scanned(data, calls)) for _ in range(3))
    return {
        "batch_size": batch,
        "matmul_dtype": dtype,
        "updates_per_s": round(n / loop_t, 1),
        "scan_updates_per_s": round(calls * scan_len / scan_t, 1),
        "samples_per_s": round(batch * calls * scan_len / scan_t),
        "n_updates": n,
        "scan_len": scan_len,
        "scan_calls": calls,
        "compile_s": round(compile_s, 2),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--obs", type=int, default=105, help="observation size (Ant-v5: 105)")
    p.add_argument("--act", type=int, default=8, help="action size (Ant-v5: 8)")
    p.add_argument("--batches", default="256,32768", help="batch sizes, comma-separated")
    p.add_argument("--dtypes", default="float32,bfloat16", help="matmul_dtype settings, comma-separated")
    p.add_argument("--seconds", type=float, default=1.0, help="about how long each timing runs")
    p.add_argument("--scan", type=int, default=50, help="updates per lax.scan call")
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args(argv)

    import jax

    device = jax.devices()[0]
    out: dict[str, Any] = {
        "device": str(device),
        "device_kind": device.device_kind,
        "jax": jax.__version__,
        "obs_dim": args.obs,
        "act_dim": args.act,
        "hidden_sizes": [256, 256],
        "cases": [],
    }
    print(f"device: {device} ({device.device_kind}), jax {jax.__version__}", flush=True)
    for dtype in [d.strip() for d in args.dtypes.split(",") if d.strip()]:
        for batch in [int(b) for b in args.batches.split(",") if b.strip()]:
            case = bench_case(args.obs, args.act, batch, dtype, args.seconds, args.scan)
            out["cases"].append(case)
            print(
                f"{dtype:>8} batch {batch:>6}: {case['updates_per_s']:>9,.1f} updates/s one call each, "
                f"{case['scan_updates_per_s']:>9,.1f} in lax.scan ({case['compile_s']:.1f} s compile)",
                flush=True,
            )
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
