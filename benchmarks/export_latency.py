"""Per-call latency at batch 1 of an exported Ant-v5-sized policy, against the JAX policy, and file sizes.

    python benchmarks/export_latency.py [RUN_DIR] [--calls 20000]

Without RUN_DIR it trains a 300-step Ant-v5 run with the committed network size (105 -> 256 -> 256 -> 8;
the weights' values do not change the timing). Times, on one thread where the library allows it:
onnxruntime (intra/inter-op threads 1), ``td3.load(DIR).policy(obs)`` (jitted JAX plus its numpy
conversions), the jitted actor alone on a device array, and the npz's ``td3.use.export.numpy_policy``.
Prints one markdown table: per call, the fastest of 7 repeats of the mean over ``--calls`` calls.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):  # numpy on one thread too
    os.environ.setdefault(var, "1")
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1")

import jax  # noqa: E402
import numpy as np  # noqa: E402

import td3  # noqa: E402


def per_call_us(fn, obs: np.ndarray, calls: int) -> float:
    for _ in range(200):
        fn(obs)
    repeats = []
    for _ in range(7):
        start = time.perf_counter()
        for _ in range(calls):
            fn(obs)
        repeats.append((time.perf_counter() - start) / calls * 1e6)
    return float(np.min(repeats))  # the least-disturbed repeat: the machine may be shared


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir", nargs="?", type=Path)
    parser.add_argument("--calls", type=int, default=20_000)
    args = parser.parse_args()
    import onnxruntime as ort

    tmp = Path(tempfile.mkdtemp(prefix="td3-export-bench-"))
    run_dir = args.run_dir
    if run_dir is None:
        run_dir = tmp / "ant"
        config = td3.TD3Config(hidden_sizes=(256, 256), start_steps=100, batch_size=32, eval_every=10_000)
        td3.train("Ant-v5", config, steps=300, out=run_dir, progress=False)
    onnx_path = td3.export(run_dir, tmp / "policy.onnx").path
    npz_path = td3.export(run_dir, tmp / "policy.npz").path

    options = ort.SessionOptions()
    options.intra_op_num_threads = options.inter_op_num_threads = 1
    session = ort.InferenceSession(str(onnx_path), options, providers=["CPUExecutionProvider"])
    policy = td3.load(run_dir).policy
    host = td3.use.export.numpy_policy(npz_path)
    obs = np.random.default_rng(0).standard_normal((1, policy.agent.obs_dim)).astype(np.float32)
    device_obs = jax.device_put(obs)
    jitted = policy._act

    rows = [
        (
            "onnxruntime `session.run` (1 thread)",
            per_call_us(lambda o: session.run(None, {"obs": o}), obs, args.calls),
        ),
        ("JAX `td3.load(DIR).policy(obs)`", per_call_us(policy, obs, args.calls)),
        (
            "JAX jitted actor alone (device array in, blocked)",
            per_call_us(lambda o: jitted(policy.actor, o).block_until_ready(), device_obs, args.calls),
        ),
        ("numpy `td3.use.export.numpy_policy(npz)`", per_call_us(host, obs, args.calls)),
    ]
    print(f"onnxruntime {ort.__version__}, jax {jax.__version__}, numpy {np.__version__}; batch 1")
    print("| policy | per call (us) |\n|---|---|")
    for name, us in rows:
        print(f"| {name} | {us:.1f} |")
    print(f"| file size: ONNX | {onnx_path.stat().st_size / 1024:.0f} KiB |")
    print(f"| file size: npz | {npz_path.stat().st_size / 1024:.0f} KiB |")


if __name__ == "__main__":
    main()
