"""Several seeds at once on one machine: one ``td3 train`` process per seed, one XLA thread each.

Measured on a 2-core machine, one single-threaded process per core beats one process with two XLA
threads (XLA gains little from its second thread at these matrix sizes); see benchmarks/bench.py.
When no more processes run than there are cores, each is pinned to a core of its own (Linux), so
the scheduler never stacks two on one core while another idles.
The parent only starts the processes, shows their progress (read from each run's status.json and
eval.csv) and reports how they ended; each seed writes its own run directory. Sweeps across machines
belong in an engine such as Ray, not here.
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from td3.errors import ConfigError

SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"


def parse_seeds(text: str) -> list[int]:
    """``"0-3"`` -> [0, 1, 2, 3]; ``"0,2,5"`` -> [0, 2, 5]; mixed forms allowed (``"0-2,7"``)."""
    seeds: list[int] = []
    try:
        for part in text.split(","):
            lo, sep, hi = part.strip().partition("-")
            seeds += list(range(int(lo), int(hi) + 1)) if sep else [int(lo)]
    except ValueError:
        raise ConfigError(f"--seeds expects a range like 0-3 or a list like 0,1,5, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds) or min(seeds) < 0:
        raise ConfigError(f"--seeds must name distinct non-negative seeds, got {text!r}")
    return seeds


def _read_status(run_dir: Path) -> tuple[str, int]:
    try:
        record = json.loads((run_dir / "status.json").read_text())
        return record["status"], int(record["step"])
    except (OSError, ValueError, KeyError):
        return "starting", 0


def run_parallel(jobs: list[tuple[str, Path, list[str]]], max_procs: int, show: bool) -> int:
    """Run ``td3 train`` once per job (label, run_dir, arguments); returns how many did not complete.

    At most ``max_procs`` run at once; each gets one XLA thread when more than one runs. Ctrl-C reaches
    the children too (they checkpoint and stop); the parent then starts no more and waits for them.
    """
    env = dict(os.environ)
    if min(max_procs, len(jobs)) > 1:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + SINGLE_THREAD_XLA).strip()
    pending = list(jobs)
    cores = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    free_cores = cores if 1 < min(max_procs, len(jobs)) <= len(cores) else []
    running: dict[str, tuple[subprocess.Popen, Path, int | None]] = {}
    finished: dict[str, tuple[int, Path]] = {}
    t0 = time.perf_counter()
    last_print = 0.0
    while pending or running:
        try:
            _poll(pending, running, finished, max_procs, env, free_cores)
        except KeyboardInterrupt:
            pending.clear()
            continue
        now = time.perf_counter()
        if show and (now - last_print > 30 or not (pending or running)):
            last_print = now
            steps = {label: _read_status(d)[1] for label, (_, d, _) in running.items()}
            steps.update({label: _read_status(d)[1] for label, (_, d) in finished.items()})
            done = sum(steps.values())
            rate = done / (now - t0) if now > t0 else 0.0
            parts = "  ".join(f"{k}:{v}" for k, v in sorted(steps.items()))
            print(f"[{now - t0:7.0f}s] {parts}  total {rate:.0f} seed-steps/s", flush=True)
    failed = 0
    for label, (code, run_dir) in sorted(finished.items()):
        status, step = _read_status(run_dir)
        if code != 0 or status != "complete":
            failed += 1
        if show:
            print(f"{label}: {status} at step {step} (exit {code}) -> {run_dir}")
    return failed


def _poll(
    pending: list, running: dict, finished: dict, max_procs: int, env: dict[str, str], free_cores: list[int]
) -> None:
    """Start jobs while there is room, then collect finished ones (their cores go back to the pool)."""
    while pending and len(running) < max_procs:
        label, run_dir, args = pending.pop(0)
        cmd = [sys.executable, "-m", "td3.cli", "train", *args, "--quiet"]
        proc = subprocess.Popen(cmd, env=env)
        core = free_cores.pop(0) if free_cores else None
        if core is not None:
            # Set before the child has imported anything, so every thread it starts inherits it.
            with contextlib.suppress(ProcessLookupError):  # it already exited: _poll collects it below
                os.sched_setaffinity(proc.pid, {core})
        running[label] = (proc, run_dir, core)
    for label, (proc, run_dir, core) in list(running.items()):
        if proc.poll() is not None:
            finished[label] = (proc.returncode, run_dir)
            if core is not None:
                free_cores.append(core)
            del running[label]
    time.sleep(0.5)
