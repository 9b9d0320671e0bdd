"""The runs that each get a subprocess of their own, and how the main process starts them.

A worker is this benchmark's entry point, ``benchmarks/bench.py``, re-run with the hidden ``--worker KIND``
and ``--result FILE`` flags: it does one job (a td3 or peer training run, or the replay buffer's RSS) and
writes its result as JSON to that file.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from .clock import BURST_EPISODES, Phases, StepClock, episode_window, file_barrier, window
from .settings import BATCH, BUFFER, EXPL_NOISE, HIDDEN, LR, PEERS, POLICY_DELAY

SCRIPT = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "bench.py")
SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
ANT_OBS, ANT_ACT = 105, 8


@dataclass(frozen=True)
class Variant:
    """A td3 setting the benchmark trains: learner, matmul dtype and update schedule (rounds, overlap)."""

    dtype: str = "float32"
    update_every: int = 1
    overlap: bool = False
    algorithm: str = "td3"  # or "td7": the td7 preset's learner and schedule (bursts at episode ends)

    @property
    def key(self) -> str:
        """Result key: "td3" (float32, the paper's schedule), "td3_bf16", "td3_bf16_overlap10", "td7", ..."""
        key = self.algorithm if self.dtype == "float32" else f"{self.algorithm}_bf16"
        if self.update_every > 1:
            key += f"_{'overlap' if self.overlap else 'rounds'}{self.update_every}"
        return key

    @property
    def label(self) -> str:
        text = (
            f"td3 {self.algorithm} ({self.dtype} matmuls"
            if self.algorithm != "td3"
            else f"td3 ({self.dtype} matmuls"
        )
        if self.update_every > 1:
            text += f", update_every={self.update_every}" + (", overlap" if self.overlap else "")
        return text + ")"

    def cli(self) -> list[str]:
        return [
            "--dtype",
            self.dtype,
            "--update-every",
            str(self.update_every),
            "--algorithm",
            self.algorithm,
        ] + (["--overlap"] if self.overlap else [])


def td3_key(dtype: str) -> str:
    """Result key of td3 with this matmul dtype and the paper's schedule: "td3" or "td3_bf16"."""
    return Variant(dtype).key


def worker_td3(
    env_id: str,
    ph: Phases,
    seed: int,
    barrier: Callable[[], None] | None = None,
    variant: Variant = Variant(),
) -> dict[str, Any]:
    """td3.train, unmodified, on a StepClock-wrapped env; returns the learning-phase window."""
    import td3

    clocks: list[StepClock] = []

    def factory() -> gym.Env:  # first call: the training env; later calls: eval envs, unwrapped
        env = gym.make(env_id)
        if clocks:
            return env
        clocks.append(StepClock(env, ph.first, ph.total, barrier))
        return clocks[0]

    bursts = variant.algorithm == "td7"  # trains at episode ends: see clock.episode_window
    spec = gym.spec(env_id)
    steps = ph.total + ((spec.max_episode_steps or 1000) + 1) * (BURST_EPISODES if bursts else 0)
    config = td3.TD3Config(
        hidden_sizes=HIDDEN,
        batch_size=BATCH,
        policy_delay=POLICY_DELAY,
        actor_lr=LR,
        critic_lr=LR,
        buffer_size=BUFFER,
        expl_noise=EXPL_NOISE,
        start_steps=ph.start,
        eval_every=steps + 1,  # no evaluation inside the run
        eval_episodes=1,
        checkpoint_every=0,
        matmul_dtype=variant.dtype,
        update_every=variant.update_every,
        overlap_updates=variant.overlap,
        algorithm=variant.algorithm,  # td7's other settings are its fields' defaults
    )
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="td3-bench-") as tmp:
        td3.train(factory, config, steps=steps, seed=seed, out=Path(tmp) / "run", progress=False)
    out = window(clocks[0], ph.first, ph.total)
    if bursts:  # the rate over whole episodes, each followed by its burst (clock.episode_window)
        out = {**out, "step_window_env_steps_per_s": out["env_steps_per_s"]}
        out.update(episode_window(clocks[0], ph.first, ph.total))
    out["run_seconds"] = time.perf_counter() - t0
    return out


def worker_peer(lib: str, env_id: str, ph: Phases, seed: int) -> dict[str, Any]:
    """SB3 or SBX TD3 with td3's settings, on a StepClock-wrapped env."""
    from stable_baselines3.common.noise import NormalActionNoise

    if lib == "sb3":
        import torch
        from stable_baselines3 import TD3
    else:
        from sbx import TD3  # type: ignore[no-redef]

    env = StepClock(gym.make(env_id), ph.first, ph.total)
    act_dim = int(np.prod(env.action_space.shape))
    model = TD3(
        "MlpPolicy",
        env,
        learning_rate=LR,
        buffer_size=BUFFER,
        learning_starts=ph.start,
        batch_size=BATCH,
        tau=0.005,
        gamma=0.99,
        train_freq=1,
        gradient_steps=1,
        policy_delay=POLICY_DELAY,
        target_policy_noise=0.2,
        target_noise_clip=0.5,
        action_noise=NormalActionNoise(np.zeros(act_dim), EXPL_NOISE * np.ones(act_dim)),
        policy_kwargs={"net_arch": list(HIDDEN)},
        device="cpu",
        seed=seed,
        verbose=0,
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=ph.total, progress_bar=False)
    out = window(env, ph.first, ph.total)
    out["run_seconds"] = time.perf_counter() - t0
    if lib == "sb3":
        out["torch_threads"] = torch.get_num_threads()
    return out


def fill_episodes(buf: Any, rows: int, rng: np.random.Generator) -> None:
    """``rows`` random transitions added to ``buf`` as training adds them: 1,000-step episodes (Ant-v5's
    time limit), through ``add``."""
    obs_dim, act_dim = buf.obs.shape[1], buf.action.shape[1]
    obs, action = rng.random(obs_dim, dtype=np.float32), rng.random(act_dim, dtype=np.float32)
    for i in range(rows):
        nxt = rng.random(obs_dim, dtype=np.float32)
        end = (i + 1) % 1000 == 0
        buf.add(obs, action, 0.0, nxt, False, end)
        obs = rng.random(obs_dim, dtype=np.float32) if end else nxt


def worker_buffer() -> dict[str, Any]:
    """Peak RSS of a full 1M-transition Ant-sized replay buffer plus a few updates."""
    import resource

    import jax

    import td3
    from td3.agent.replay import ReplayBuffer
    from td3.agent.update import TD3

    def rss_mb(field: str) -> float:
        """VmRSS (now) or VmHWM (peak) of this process, in MiB.

        Not ru_maxrss: on Linux that keeps the parent's peak across fork + exec.
        """
        with contextlib.suppress(OSError):
            for line in Path("/proc/self/status").read_text().splitlines():
                if line.startswith(field + ":"):
                    return int(line.split()[1]) / 1024
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux

    before = rss_mb("VmRSS")
    buf = ReplayBuffer(BUFFER, ANT_OBS, ANT_ACT)
    rng = np.random.default_rng(0)
    fill_episodes(buf, BUFFER, rng)
    filled = rss_mb("VmRSS")
    agent = TD3(td3.TD3Config(hidden_sizes=HIDDEN, batch_size=BATCH), ANT_OBS, ANT_ACT)
    state = agent.init(jax.random.PRNGKey(0))
    update = jax.jit(agent.update, donate_argnums=0)
    for _ in range(10):
        state, _ = update(state, buf.sample(rng, BATCH))
    jax.block_until_ready(state)
    nbytes = sum(a.nbytes for a in buf.arrays().values())  # the rows written
    return {
        "rss_before_mb": before,
        "rss_after_fill_mb": filled,
        "peak_rss_mb": rss_mb("VmHWM"),
        "buffer_nbytes_mb": nbytes / 2**20,
    }


def run_worker(args: argparse.Namespace) -> None:
    if args.cpu is not None:
        cpus = sorted(os.sched_getaffinity(0))
        os.sched_setaffinity(0, {cpus[args.cpu % len(cpus)]})
    ph = Phases(args.start_steps, args.warmup, args.steps)
    if args.worker == "td3":
        barrier = file_barrier(args.barrier, args.parties, str(args.seed)) if args.barrier else None
        variant = Variant(args.dtype or "float32", args.update_every or 1, bool(args.overlap), args.algorithm)
        result = worker_td3(args.env, ph, args.seed, barrier, variant)
    elif args.worker == "td7_update":
        from .limit import env_spaces
        from .td7 import worker_td7_update

        result = worker_td7_update(*env_spaces(args.env), args.dtype or "float32", args.updates)
    elif args.worker == "td7_ref":
        from .td7 import worker_td7_reference

        result = worker_td7_reference(args.env, ph, args.seed, args.td7_reference)
    elif args.worker in PEERS:
        result = worker_peer(args.worker, args.env, ph, args.seed)
    else:
        result = worker_buffer()
    Path(args.result).write_text(json.dumps(result))


@contextlib.contextmanager
def spawned(
    kind: str,
    args: argparse.Namespace,
    seed: int = 0,
    cpu: int | None = None,
    single_thread: bool = False,
    barrier: tuple[str, int] | None = None,
    variant: Variant | None = None,
) -> Iterator[Callable[[], dict[str, Any]]]:
    """Start ``bench.py`` as a worker; yields ``wait()`` returning its result (or ``{"error": ...}``)."""
    fd, result = tempfile.mkstemp(prefix=f"bench-{kind}-", suffix=".json")
    os.close(fd)
    cmd = [sys.executable, SCRIPT, "--worker", kind, "--result", result]
    cmd += ["--env", args.env, "--steps", str(args.steps), "--start-steps", str(args.start_steps)]
    cmd += ["--warmup", str(args.warmup), "--seed", str(seed)]
    if cpu is not None:
        cmd += ["--cpu", str(cpu)]
    if barrier is not None:
        cmd += ["--barrier", barrier[0], "--parties", str(barrier[1])]
    if variant is not None:
        cmd += variant.cli()
    if kind == "td7_update":
        cmd += ["--updates", str(args.updates)]
    if kind == "td7_ref":
        cmd += ["--td7-reference", str(args.td7_reference)]
    env = dict(os.environ)
    if single_thread:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + SINGLE_THREAD_XLA).strip()
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)

    def wait() -> dict[str, Any]:
        log, _ = proc.communicate()
        if proc.returncode != 0:
            tail = "\n".join(log.strip().splitlines()[-15:])
            print(f"  worker {kind} failed (exit {proc.returncode}):\n{tail}", file=sys.stderr)
            return {"error": tail.splitlines()[-1] if tail else f"exit {proc.returncode}"}
        return json.loads(Path(result).read_text())

    try:
        yield wait
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        os.unlink(result)


def run_one(kind: str, args: argparse.Namespace, **kw: Any) -> dict[str, Any]:
    with spawned(kind, args, **kw) as wait:
        return wait()
