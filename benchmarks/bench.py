"""Throughput benchmark of td3 against Stable-Baselines3 TD3 and SBX TD3, and against the machine.

Run from the repository root::

    python benchmarks/bench.py --env Ant-v5 --steps 3000 --start-steps 1000 \\
        --seeds-parallel 2 --buffer-rss --json bench.json

Every figure comes from one invocation; each training run is its own subprocess (a fresh Python,
nothing shared between libraries, its own thread pools and peak RSS).

Method
------
1. Training throughput (env-steps/s of the learning phase), measured the same way for all three
   libraries. Each run is ``S + W + N`` env steps: ``S`` uniform-random steps (``--start-steps``;
   td3 ``start_steps``, SB3/SBX ``learning_starts``), then ``W`` warm-up learning steps
   (``--warmup``; these absorb the JIT compilation of td3's and SBX's update and acting functions),
   then the ``N`` measured steps (``--steps``). The training env is wrapped in ``StepClock``, a
   Gymnasium wrapper that records ``time.perf_counter()`` when its ``step()`` returns for the
   ``(S+W)``-th and the ``(S+W+N)``-th time. Between those two instants the learner ran exactly
   ``N`` whole iterations of its loop (act + exploration noise, env step, replay insert, one
   gradient update, its own logging), so the rate is ``N / (t2 - t1)``. The library is used
   unmodified through its public API (td3: ``td3.train`` with an env factory; SB3/SBX: ``learn``
   with the wrapped env). Evaluations, checkpoints, start-up and compilation fall outside the
   window: td3 evaluates at step 0 and at the end only (``eval_every`` > steps, one episode) and
   checkpoints only at the end. Settings are equal: 256-256 actor and critics, batch 256, one
   update per env step, policy delay 2, Adam 3e-4, replay 1e6, Gaussian exploration noise 0.1 (in
   [-1, 1] action units), target smoothing 0.2 clipped at 0.5, tau 0.005, gamma 0.99, CPU,
   seed 0. "env alone" is the same env stepped with random actions, the floor of every loop.
   On a shared machine the speed drifts over minutes, so the training runs go in ``--rounds``
   rounds (default 3), each running every library once, in an order rotated by one from the
   previous round. Each ratio is taken within a round (runs a minute apart) and the table shows
   the median over rounds with the range; a library's rate is its median over rounds.
   td3 also trains with ``update_every=K`` (``--update-every``, default 10): every K env steps, K
   updates in one call; ``--schedules`` picks ``overlap_updates`` on (``overlap``, the default:
   the env collects the next round while this one runs), off (``rounds``) or both. Same window,
   same number of updates per env step; with overlap one round may still run on the device when
   the window opens and one when it closes, so the count is exact to within K of N updates.
2. td3 update-only rate: ``jax.jit(TD3(config, obs_dim, act_dim).update, donate_argnums=0)``
   called ``--updates`` times on a fixed random batch already on the device, after warm-up; also
   with the batch as host numpy arrays (as the loop passes it, so one transfer per call), and as
   a ``lax.scan`` over ``--scan`` distinct device batches per call. Median of 3 repeats.
3. Machine limit: the matmul FLOPs of one update counted from the layer sizes, 2*m*k*n per
   (m x k) @ (k x n) product. Per update: target actor forward, two target critics forward, two
   critics forward + backward, and on every ``policy_delay``-th update the actor forward +
   backward through critic 1 (forward + backward of both). A backward is counted as two matmuls
   the size of the forward one (input gradient and weight gradient), i.e. 2x the forward FLOPs;
   this counts a few gradients XLA never computes (the critic's input gradient at its first
   layer, the critic's weight gradients in the actor step), so the count is a slight upper bound.
   Element-wise work (ReLU, tanh, Adam over ~0.3M parameters) is ignored. Every distinct matmul
   shape in that count is then timed alone, jitted, float32, in a ``fori_loop`` (so no dispatch
   cost), best of 5; the sum over the update's matmuls of count x time is the time a perfect
   implementation would need, ``1 / that`` the limit in updates/s, and td3's update-only rate and
   training rate are reported as fractions of it. The 256x256x256 rate alone is printed as the
   peak. XLA runs with its default threading here, as in (1) and (2).
4. ``--buffer-rss``: a subprocess allocates ``td3.replay.ReplayBuffer(1_000_000, 105, 8)`` (Ant-v5
   sizes), writes random data into every row, then samples and runs 10 jitted updates; peak RSS is
   the process's ``VmHWM`` (``/proc/self/status``; ``ru_maxrss`` would include the parent's peak,
   which Linux carries across fork + exec), with ``VmRSS`` before and after filling for reference.
5. ``--seeds-parallel K``: K td3 training runs (seeds 0..K-1) as K processes started together,
   each pinned to its own core (``sched_setaffinity``) with
   ``XLA_FLAGS="--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"``, against one
   such process alone. The K windows start together: each process waits at the start of its
   window (a file barrier inside ``StepClock``) until all K have reached it, so start-up, compile
   and random-phase skew do not leak in. Aggregate seed-steps/s is ``K * N / (last window end -
   common start)``, which never overstates (the sum of the K rates is in the JSON).

Peers (stable-baselines3, sbx-rl, torch) are imported only inside their worker functions; without
them the script says ``pip install -e ".[bench]"`` and measures td3 alone.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from importlib import metadata, util
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from td3.config import MATMUL_DTYPES

SINGLE_THREAD_XLA = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
HIDDEN = (256, 256)
BATCH = 256
POLICY_DELAY = 2
LR = 3e-4
BUFFER = 1_000_000
EXPL_NOISE = 0.1
ANT_OBS, ANT_ACT = 105, 8
PEERS = {"sb3": "Stable-Baselines3", "sbx": "SBX"}
INSTALL_HINT = 'pip install -e ".[bench]"'


# -- timing the learning phase from the env's side -------------------------------------------------


class StepClock(gym.Wrapper):
    """Records ``(perf_counter, time)`` when ``step()`` returns for the ``first``-th and ``last``-th time.

    ``barrier``, if given, is called at the ``first``-th return before the time is taken, so that
    parallel processes start their windows together.
    """

    def __init__(
        self, env: gym.Env, first: int, last: int, barrier: Callable[[], None] | None = None
    ) -> None:
        super().__init__(env)
        self.first, self.last, self.barrier = first, last, barrier
        self.calls = 0
        self.times: dict[int, tuple[float, float]] = {}

    def step(self, action: Any) -> Any:
        out = self.env.step(action)
        self.calls += 1
        if self.calls == self.first and self.barrier is not None:
            self.barrier()
        if self.calls in (self.first, self.last):
            self.times[self.calls] = (time.perf_counter(), time.time())
        return out


def file_barrier(folder: str, parties: int, name: str, timeout_s: float = 1800.0) -> Callable[[], None]:
    """A barrier between processes: each drops a file in ``folder`` and waits for ``parties`` files."""

    def wait() -> None:
        Path(folder, name).touch()
        deadline = time.monotonic() + timeout_s
        while len(os.listdir(folder)) < parties:
            if time.monotonic() > deadline:
                raise RuntimeError(f"barrier: only {len(os.listdir(folder))} of {parties} processes arrived")
            time.sleep(0.002)

    return wait


def window(clock: StepClock, first: int, last: int) -> dict[str, float]:
    """The learning-phase window between step-call ``first`` and ``last`` as a rate and wall times."""
    if first not in clock.times or last not in clock.times:
        raise RuntimeError(f"the run ended before env step {last} (made {clock.calls} steps)")
    (p1, w1), (p2, w2) = clock.times[first], clock.times[last]
    return {
        "env_steps_per_s": (last - first) / (p2 - p1),
        "seconds": p2 - p1,
        "wall_start": w1,
        "wall_end": w2,
    }


@dataclass(frozen=True)
class Phases:
    """S random steps, W warm-up learning steps, N measured learning steps."""

    start: int
    warmup: int
    measured: int

    @property
    def first(self) -> int:
        return self.start + self.warmup

    @property
    def total(self) -> int:
        return self.start + self.warmup + self.measured


# -- workers (each runs in its own subprocess) -----------------------------------------------------


@dataclass(frozen=True)
class Variant:
    """A td3 setting the benchmark trains: matmul dtype and update schedule (rounds, overlap)."""

    dtype: str = "float32"
    update_every: int = 1
    overlap: bool = False

    @property
    def key(self) -> str:
        """Result key: "td3" (float32, the paper's schedule), "td3_bf16", "td3_bf16_overlap10", ..."""
        key = "td3" if self.dtype == "float32" else "td3_bf16"
        if self.update_every > 1:
            key += f"_{'overlap' if self.overlap else 'rounds'}{self.update_every}"
        return key

    @property
    def label(self) -> str:
        text = f"td3 ({self.dtype} matmuls"
        if self.update_every > 1:
            text += f", update_every={self.update_every}" + (", overlap" if self.overlap else "")
        return text + ")"

    def cli(self) -> list[str]:
        return ["--dtype", self.dtype, "--update-every", str(self.update_every)] + (
            ["--overlap"] if self.overlap else []
        )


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

    config = td3.TD3Config(
        hidden_sizes=HIDDEN,
        batch_size=BATCH,
        policy_delay=POLICY_DELAY,
        actor_lr=LR,
        critic_lr=LR,
        buffer_size=BUFFER,
        expl_noise=EXPL_NOISE,
        start_steps=ph.start,
        eval_every=ph.total + 1,
        eval_episodes=1,
        checkpoint_every=0,
        matmul_dtype=variant.dtype,
        update_every=variant.update_every,
        overlap_updates=variant.overlap,
    )
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="td3-bench-") as tmp:
        td3.train(factory, config, steps=ph.total, seed=seed, out=Path(tmp) / "run", progress=False)
    out = window(clocks[0], ph.first, ph.total)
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


def worker_buffer() -> dict[str, Any]:
    """Peak RSS of a full 1M-transition Ant-sized replay buffer plus a few updates."""
    import resource

    import jax

    import td3
    from td3.replay import ReplayBuffer
    from td3.update import TD3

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
    # Filled through add() as training fills it: 1,000-step episodes (Ant-v5's time limit).
    obs, action = rng.random(ANT_OBS, dtype=np.float32), rng.random(ANT_ACT, dtype=np.float32)
    for i in range(BUFFER):
        nxt = rng.random(ANT_OBS, dtype=np.float32)
        end = (i + 1) % 1000 == 0
        buf.add(obs, action, 0.0, nxt, False, end)
        obs = rng.random(ANT_OBS, dtype=np.float32) if end else nxt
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
        variant = Variant(args.dtype or "float32", args.update_every or 1, bool(args.overlap))
        result = worker_td3(args.env, ph, args.seed, barrier, variant)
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
    """Start this script as a worker; yields ``wait()`` returning its result (or ``{"error": ...}``)."""
    fd, result = tempfile.mkstemp(prefix=f"bench-{kind}-", suffix=".json")
    os.close(fd)
    cmd = [sys.executable, os.path.abspath(__file__), "--worker", kind, "--result", result]
    cmd += ["--env", args.env, "--steps", str(args.steps), "--start-steps", str(args.start_steps)]
    cmd += ["--warmup", str(args.warmup), "--seed", str(seed)]
    if cpu is not None:
        cmd += ["--cpu", str(cpu)]
    if barrier is not None:
        cmd += ["--barrier", barrier[0], "--parties", str(barrier[1])]
    if variant is not None:
        cmd += variant.cli()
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


# -- measurements run in this process --------------------------------------------------------------


def env_spaces(env_id: str) -> tuple[int, int]:
    from td3.envs import make_env, space_info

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
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def bench_update(
    obs_dim: int, act_dim: int, n_updates: int, scan_len: int, dtype: str = "float32"
) -> dict[str, float]:
    """Updates/s of td3's jitted update: device batch, host numpy batch, and lax.scan."""
    import jax

    import td3
    from td3.update import TD3, Batch

    config = td3.TD3Config(
        hidden_sizes=HIDDEN, batch_size=BATCH, policy_delay=POLICY_DELAY, matmul_dtype=dtype
    )
    agent = TD3(config, obs_dim, act_dim)
    rng = np.random.default_rng(0)

    def random_batch(lead: tuple[int, ...] = ()) -> Batch:
        f32 = np.float32
        return Batch(
            obs=rng.standard_normal((*lead, BATCH, obs_dim)).astype(f32),
            action=rng.uniform(-1, 1, (*lead, BATCH, act_dim)).astype(f32),
            reward=rng.standard_normal((*lead, BATCH)).astype(f32),
            next_obs=rng.standard_normal((*lead, BATCH, obs_dim)).astype(f32),
            terminated=(rng.random((*lead, BATCH)) < 0.01).astype(f32),
        )

    host = random_batch()
    device = jax.device_put(host)
    stacked = jax.device_put(random_batch((scan_len,)))
    update = jax.jit(agent.update, donate_argnums=0)

    def scan_fn(state: Any, batches: Batch) -> Any:
        return jax.lax.scan(lambda s, b: (agent.update(s, b)[0], None), state, batches)[0]

    scan = jax.jit(scan_fn, donate_argnums=0)
    box = {"state": agent.init(jax.random.PRNGKey(0))}

    def loop(batch: Any, n: int) -> None:
        state = box["state"]
        for _ in range(n):
            state, _ = update(state, batch)
        box["state"] = jax.block_until_ready(state)

    def scanned(n_calls: int) -> None:
        state = box["state"]
        for _ in range(n_calls):
            state = scan(state, stacked)
        box["state"] = jax.block_until_ready(state)

    loop(device, 20)  # compile and warm up
    loop(host, 20)
    scanned(2)
    calls = max(1, n_updates // scan_len)
    dev_t = statistics.median(_timed(lambda: loop(device, n_updates)))
    host_t = statistics.median(_timed(lambda: loop(host, n_updates)))
    scan_t = statistics.median(_timed(lambda: scanned(calls)))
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


def td3_key(dtype: str) -> str:
    """Result key of td3 with this matmul dtype and the paper's schedule: "td3" or "td3_bf16"."""
    return Variant(dtype).key


# -- report ----------------------------------------------------------------------------------------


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


def fmt(x: float | None, unit: str = "", digits: int = 0) -> str:
    if x is None or x != x:
        return "-"
    return f"{x:,.{digits}f}{unit}"


def table(results: dict[str, Any], args: argparse.Namespace) -> str:
    r = results
    rows: list[tuple[str, str]] = []
    train = r["train"]
    label = f"(N={args.steps} after S={args.start_steps} random + W={args.warmup} warm-up)"
    names = {v.key: v.label for v in args.variants}
    rows.append((f"{args.env} env alone, random actions", fmt(r["env_alone"]["env_steps_per_s"], " steps/s")))
    for lib, name in (*names.items(), *PEERS.items()):
        res = train.get(lib, {})
        value = (
            fmt(res["env_steps_per_s"], " env-steps/s") if "env_steps_per_s" in res else res.get("skip", "")
        )
        if value and len(res.get("rounds", [])) > 1:
            value += " (rounds: " + ", ".join(fmt(x) for x in res["rounds"]) + ")"
        rows.append((f"{name} training, learning phase {label}", value or res.get("error", "-")))
    for key, name in names.items():
        for lib, peer in PEERS.items():
            if f"ratio_{key}_{lib}" in r:
                value = fmt(r[f"ratio_{key}_{lib}"], "x", 2)
                per_round = train[key].get(f"ratio_{lib}_rounds", [])
                if len(per_round) > 1:
                    value += f" (range {fmt(min(per_round), '', 2)}-{fmt(max(per_round), 'x', 2)})"
                rows.append((f"ratio {name} / {peer}, median of within-round ratios", value))
    for dtype in args.dtypes:
        key, name = td3_key(dtype), Variant(dtype).label
        u, lim = r["update_" + key], r["limit_" + key]
        rate = u["updates_per_s"]
        rows.append(
            (f"{name} update only, device batch", f"{fmt(rate, ' updates/s')} ({fmt(1e3 / rate, ' ms', 3)})")
        )
        rows.append(
            (f"{name} update only, host numpy batch", fmt(u["host_batch_updates_per_s"], " updates/s"))
        )
        rows.append(
            (f"{name} lax.scan over {u['scan_len']} updates", fmt(u["scan_updates_per_s"], " updates/s"))
        )
        if dtype == args.dtypes[0]:
            rows.append(
                ("matmul FLOPs per update (analytic)", fmt(lim["flops_per_update"] / 1e9, " GFLOP", 3))
            )
        rows.append((f"{dtype} matmul rate, 256x256 @ 256x256", fmt(lim["peak_gflops_256"], " GFLOP/s", 1)))
        rows.append(
            (
                f"{dtype} matmul rate, weighted over the update's shapes",
                fmt(lim["shape_weighted_gflops"], " GFLOP/s", 1),
            )
        )
        rows.append(
            (
                f"{dtype} machine limit (update's matmuls back to back)",
                fmt(lim["limit_updates_per_s"], " updates/s"),
            )
        )
        rows.append(
            (f"{name} update only, fraction of that limit", fmt(100 * r["update_fraction_" + key], " %", 1))
        )
        if "train_fraction_" + key in r:
            rows.append(
                (
                    f"{name} training loop, fraction of that limit",
                    fmt(100 * r["train_fraction_" + key], " %", 1),
                )
            )
    if "buffer" in r:
        b = r["buffer"]
        rows.append(
            (
                "peak RSS, full 1M Ant-v5 replay + 10 updates",
                fmt(b.get("peak_rss_mb"), " MB") if "peak_rss_mb" in b else b.get("error", "-"),
            )
        )
        if "buffer_nbytes_mb" in b:
            rows.append(("  of which the buffer's arrays", fmt(b["buffer_nbytes_mb"], " MB")))
    for key, name in ((td3_key(d), Variant(d).label) for d in args.dtypes):
        if "parallel_" + key not in r:
            continue
        p = r["parallel_" + key]
        rows.append((f"{name}, 1 single-threaded process", fmt(p.get("one"), " seed-steps/s")))
        rows.append(
            (f"{name}, {p['k']} single-threaded processes at once", fmt(p.get("many"), " seed-steps/s"))
        )
        rows.append((f"  scaling ({p['k']} processes / 1)", fmt(p.get("scaling"), "x", 2)))
        for lib, peer in PEERS.items():
            if "ratio_" + lib in p:
                rows.append((f"  {p['k']} processes / {peer} one seed", fmt(p["ratio_" + lib], "x", 2)))
    width = max(len(a) for a, _ in rows)
    lines = [f"| {'measurement':<{width}} | value |", f"|{'-' * (width + 2)}|-------|"]
    lines += [f"| {a:<{width}} | {b} |" for a, b in rows]
    return "\n".join(lines)


def training_rounds(args: argparse.Namespace, log: Callable[[str], None]) -> dict[str, Any]:
    """Every library's training run once per round, in an order rotated each round; medians and ratios.

    Per library: the median round's result plus ``rounds`` (each round's env-steps/s). Per td3 variant
    and peer: ``ratio_<peer>`` = the median over rounds of the within-round ratio, with its range.
    """
    missing = [m for m in ("stable_baselines3", "sbx", "torch") if util.find_spec(m) is None]
    train: dict[str, Any] = {}
    for lib in PEERS:
        if args.no_peers:
            train[lib] = {"skip": "skipped (--no-peers)"}
        elif missing:
            train[lib] = {"skip": f"not installed: {INSTALL_HINT}"}
    if missing and not args.no_peers:
        print(f"peers not installed ({', '.join(missing)}); to compare: {INSTALL_HINT}", file=sys.stderr)
    variant_of = {v.key: v for v in args.variants}
    names = {key: f"{v.label} training run" for key, v in variant_of.items()}
    names.update({lib: f"{name} training run" for lib, name in PEERS.items() if lib not in train})
    order = list(names)
    rounds: list[dict[str, dict[str, Any]]] = []
    for i in range(args.rounds):
        done: dict[str, dict[str, Any]] = {}
        for lib in order[i % len(order) :] + order[: i % len(order)]:
            log(f"round {i + 1}/{args.rounds}: {names[lib]}")
            v = variant_of.get(lib)
            done[lib] = run_one("td3", args, variant=v) if v else run_one(lib, args)
        rounds.append(done)
    for lib in names:
        ok = [r[lib] for r in rounds if "env_steps_per_s" in r[lib]]
        if not ok:
            train[lib] = rounds[-1][lib]
            continue
        ok.sort(key=lambda res: res["env_steps_per_s"])
        train[lib] = {**ok[(len(ok) - 1) // 2], "rounds": [r[lib].get("env_steps_per_s") for r in rounds]}
    for key in variant_of:
        for lib in PEERS:
            ratios = [
                r[key]["env_steps_per_s"] / r[lib]["env_steps_per_s"]
                for r in rounds
                if lib in r and "env_steps_per_s" in r[key] and "env_steps_per_s" in r[lib]
            ]
            if ratios:
                train[key][f"ratio_{lib}"] = statistics.median(ratios)
                train[key][f"ratio_{lib}_rounds"] = ratios
    return train


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--env", default="Ant-v5", help="Gymnasium id (default Ant-v5)")
    p.add_argument("--steps", type=int, default=3000, help="measured learning-phase env steps N")
    p.add_argument("--start-steps", type=int, default=1000, help="random steps S before learning")
    p.add_argument("--warmup", type=int, default=200, help="learning steps W before the window (JIT)")
    p.add_argument("--updates", type=int, default=300, help="updates per timing of the update-only rate")
    p.add_argument("--scan", type=int, default=50, help="updates per lax.scan call")
    p.add_argument("--rounds", type=int, default=3, help="training rounds, each library once a round")
    p.add_argument("--seeds-parallel", type=int, default=0, metavar="K", help="also run K td3 seeds at once")
    p.add_argument("--buffer-rss", action="store_true", help="peak RSS of a full 1M-transition buffer")
    p.add_argument("--no-peers", action="store_true", help="skip SB3 and SBX")
    p.add_argument(
        "--matmul-dtypes",
        default="float32,bfloat16",
        help="td3's matmul_dtype settings to measure, comma-separated (default: float32,bfloat16)",
    )
    p.add_argument(
        "--update-every",
        type=int,
        default=10,
        metavar="K",
        help="also train each dtype with update_every=K (default 10; 0 = don't), see --schedules",
    )
    p.add_argument(
        "--schedules",
        default="overlap",
        help="with --update-every: overlap (overlap_updates=true), rounds (false) or both, comma-separated",
    )
    p.add_argument("--json", type=Path, help="also write the figures as JSON here")
    for hidden in ("--worker", "--result", "--barrier", "--dtype"):  # internal: a subprocess's job
        p.add_argument(hidden, help=argparse.SUPPRESS)
    for hidden in ("--seed", "--cpu", "--parties"):
        p.add_argument(hidden, help=argparse.SUPPRESS, type=int)
    p.add_argument("--overlap", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.worker:
        run_worker(args)
        return 0
    if args.start_steps < BATCH or args.warmup < 1 or args.steps < 1 or args.rounds < 1:
        p.error(f"need --start-steps >= {BATCH} (the batch size), --warmup, --steps and --rounds >= 1")
    args.dtypes = [d.strip() for d in args.matmul_dtypes.split(",") if d.strip()]
    if not args.dtypes or any(d not in MATMUL_DTYPES for d in args.dtypes):
        p.error(f"--matmul-dtypes takes float32 and/or bfloat16, got {args.matmul_dtypes!r}")
    if args.update_every < 0 or args.update_every == 1:
        p.error(f"--update-every takes 0 (off) or K >= 2, got {args.update_every}")
    schedules = [x.strip() for x in args.schedules.split(",") if x.strip()]
    if not schedules or any(x not in ("rounds", "overlap") for x in schedules):
        p.error(f"--schedules takes rounds and/or overlap, got {args.schedules!r}")
    args.variants = [Variant(d) for d in args.dtypes]
    for schedule in schedules if args.update_every else []:
        args.variants += [Variant(d, args.update_every, schedule == "overlap") for d in args.dtypes]

    t_begin = time.perf_counter()
    command = "python " + " ".join(shlex.quote(a) for a in [os.path.relpath(__file__), *sys.argv[1:]])
    results: dict[str, Any] = {}
    obs_dim, act_dim = env_spaces(args.env)

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_begin:6.1f}s] {msg}", file=sys.stderr, flush=True)

    load, cores = os.getloadavg()[0], len(os.sched_getaffinity(0))
    results["load_avg_1m_at_start"] = load
    if load > 0.5:
        log(f"warning: load average {load:.2f} on {cores} cores; other work will distort every figure")

    log(f"{args.env}: obs {obs_dim}, act {act_dim}; env alone")
    results["env_alone"] = bench_env_alone(args.env, max(args.steps, 1000))
    train = training_rounds(args, log)
    results["train"] = train
    for variant in args.variants:
        for lib in PEERS:
            if f"ratio_{lib}" in train[variant.key]:
                results[f"ratio_{variant.key}_{lib}"] = train[variant.key][f"ratio_{lib}"]
    for dtype in args.dtypes:
        key = td3_key(dtype)
        rate = train[key].get("env_steps_per_s")
        log(f"td3 update-only rate ({dtype})")
        results["update_" + key] = bench_update(obs_dim, act_dim, args.updates, args.scan, dtype)
        log(f"matmul rates, machine limit ({dtype})")
        limit = results["limit_" + key] = bench_limit(obs_dim, act_dim, dtype)
        results["update_fraction_" + key] = (
            results["update_" + key]["updates_per_s"] / limit["limit_updates_per_s"]
        )
        if rate:
            results["train_fraction_" + key] = rate / limit["limit_updates_per_s"]

    if args.buffer_rss:
        log("replay buffer RSS")
        results["buffer"] = run_one("buffer", args)
    if args.seeds_parallel > 0:
        k = args.seeds_parallel
        if k > len(os.sched_getaffinity(0)):
            print(f"warning: {k} processes on {len(os.sched_getaffinity(0))} cores", file=sys.stderr)
        for dtype in args.dtypes:
            log(f"td3, 1 single-threaded process ({dtype})")
            v1 = Variant(dtype)
            one = run_one("td3", args, cpu=0, single_thread=True, variant=v1)
            log(f"td3, {k} single-threaded processes at once ({dtype})")
            with contextlib.ExitStack() as stack:
                folder = stack.enter_context(tempfile.TemporaryDirectory(prefix="bench-barrier-"))
                runs = [
                    spawned("td3", args, seed=i, cpu=i, single_thread=True, barrier=(folder, k), variant=v1)
                    for i in range(k)
                ]
                waits = [stack.enter_context(run) for run in runs]
                many = [w() for w in waits]
            par: dict[str, Any] = {"k": k, "one_run": one, "runs": many}
            if "env_steps_per_s" in one:
                par["one"] = one["env_steps_per_s"]
            if all("env_steps_per_s" in m for m in many):
                span = max(m["wall_end"] for m in many) - min(m["wall_start"] for m in many)
                par["many"] = k * args.steps / span
                par["sum_of_rates"] = sum(m["env_steps_per_s"] for m in many)
                if "one" in par:
                    par["scaling"] = par["many"] / par["one"]
                for lib in PEERS:
                    if "env_steps_per_s" in train[lib]:
                        par["ratio_" + lib] = par["many"] / train[lib]["env_steps_per_s"]
            results["parallel_" + td3_key(dtype)] = par

    results["total_seconds"] = time.perf_counter() - t_begin
    mach, vers = machine(), versions()
    print()
    print(table(results, args))
    print()
    print(
        f"machine: {mach['cpu']}, {mach['usable_cores']} usable of {mach['logical_cores']} logical cores, "
        f"{mach['memory_gb']} GB, load average {load:.2f} at the start, {mach['load_avg_1m']:.2f} at the end"
    )
    print("versions: " + ", ".join(f"{k} {v}" for k, v in vers.items()))
    print(f"took {results['total_seconds']:.0f} s; reproduce: {command}")
    fractions = [v for k, v in results.items() if k.startswith(("update_fraction", "train_fraction"))]
    if any(f > 1 for f in fractions):
        print("note: a fraction above 100 % means the matmul timings were disturbed (busy machine?)")
    if args.json:
        internal = ("worker", "result", "seed", "cpu", "barrier", "parties", "json", "dtype", "overlap")
        settings = {k: v for k, v in vars(args).items() if k not in internal}
        settings["variants"] = [v.key for v in args.variants]
        payload = {"command": command, "settings": settings, "machine": mach, "versions": vers, **results}
        args.json.write_text(json.dumps(payload, indent=2, default=str) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
