"""The machine and the library versions the figures were taken with."""

from __future__ import annotations

import contextlib
import os
import platform
from importlib import metadata
from pathlib import Path
from typing import Any

from td3.agent.networks import cpu_flags, cpu_has_bf16_matmul

MATMUL_FLAGS = {"avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_bf16", "amx_tile"}


def machine() -> dict[str, Any]:
    model = "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    mem_gb = float("nan")
    with contextlib.suppress(OSError, ValueError, IndexError):
        line = Path("/proc/meminfo").read_text().splitlines()[0]
        mem_gb = int(line.split()[1]) / 2**20
    return {
        "cpu": model,
        "logical_cores": os.cpu_count(),
        "usable_cores": len(os.sched_getaffinity(0)),
        "memory_gb": round(mem_gb, 1),
        "platform": platform.platform(),
        "python": platform.python_version(),
        "load_avg_1m": os.getloadavg()[0],
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "matmul_flags": sorted(cpu_flags() & MATMUL_FLAGS),  # what the CPU multiplies matrices with
        "auto_matmul_dtype": "bfloat16" if cpu_has_bf16_matmul() else "float32",  # matmul_dtype=auto here
    }


def versions() -> dict[str, str]:
    out = {}
    for pkg in ("td3", "jax", "jaxlib", "flax", "optax", "torch", "stable-baselines3", "sbx-rl"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    for pkg in ("gymnasium", "mujoco", "numpy"):
        out[pkg] = metadata.version(pkg)
    return out
