"""The vectorized loop: N JAX-native envs, the replay buffer and TD3's update compiled into one program.

One *iteration* steps all ``num_envs`` envs once (uniform actions for the first ``start_steps`` env
steps, then pi(s) plus Gaussian exploration noise), writes the N transitions to the device buffer,
and runs ``updates_per_step`` calls of the same ``TD3.update`` the classic loop runs, each on its own
uniformly sampled mini-batch. A *chunk* is many iterations inside one ``jax.lax.scan``; between
chunks the host only evaluates, logs and checkpoints. Every random draw comes from the JAX key in
the carried state, so a run is a pure function of its seed.

Resume is exact: a checkpoint holds the whole carried state (TrainState, device buffer, env states,
keys, counters). Chunks end at fixed multiples of ``chunk_steps``, so a resumed run runs the same
compiled chunks on the same bits as an uninterrupted one.

Departures from the classic loop, by design: the step count advances by N per iteration (``steps``
is rounded up to a multiple of N); updates start once more than ``start_steps`` env steps are done,
as there, but K = ``updates_per_step`` of them follow each step of all N envs (FastTD3's schedule).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from td3.agent.config import TD3Config, preset
from td3.agent.device_replay import DeviceReplay
from td3.agent.replay import ReplayBuffer
from td3.agent.update import TD3, TrainState
from td3.envs.native import AutoReset, VecState, make_jax_env
from td3.errors import CheckpointError, ConfigError, EnvError, NonFiniteError
from td3.store import checkpoint, rundir
from td3.training.lifecycle import (
    EVAL_SEED_OFFSET,
    Hooks,
    Session,
    TrainResult,
    check_steps_seed,
    new_record,
    read_record,
    resume_run,
    start,
)
from td3.training.memory import check_buffer
from td3.use.policy import train_state_from

LOOP = "vector"  # config.json's "loop" for runs of this module


class Carry(struct.PyTreeNode):
    """Everything one iteration reads and writes; a checkpoint saves all of it."""

    train: TrainState
    replay: DeviceReplay
    env: VecState
    key: jax.Array  # exploration, env resets and mini-batch indices (TrainState has its own)
    t: jax.Array  # int32: env steps done, over all envs
    ep_return: jax.Array  # float32 [N]: return of each env's episode in progress
    ep_length: jax.Array  # int32 [N]
    noise_std: jax.Array  # float32 [N]: each env's exploration std (expl_noise_max), else expl_noise


class StepLog(NamedTuple):
    """What one iteration reports to the host (stacked over a chunk's iterations)."""

    done: jax.Array  # bool [N]: the env's episode ended at this step
    ep_return: jax.Array  # float32 [N]: its return, where done
    ep_length: jax.Array  # int32 [N]
    metrics: dict[str, jax.Array]  # the update's, averaged over this step's updates; NaN before learning
    finite: jax.Array  # bool: every observation and reward of this step is finite


@dataclass(frozen=True)
class Vector:
    """The pure pieces of the loop for one agent, one vector of envs and one evaluation size.

    Hashable: the static argument of the jitted ``chunk`` and ``evaluate``, so that equal settings on the
    same env object (a resume in the same process, tests) share one compiled program.
    """

    agent: TD3
    envs: AutoReset
    eval_episodes: int

    def __post_init__(self) -> None:
        envs, agent = self.envs, self.agent
        if envs.obs_dim != agent.obs_dim or envs.act_dim != agent.act_dim:
            raise EnvError(
                f"the env has obs {envs.obs_dim} / action {envs.act_dim}, the agent "
                f"{agent.obs_dim} / {agent.act_dim}"
            )

    @property
    def config(self) -> TD3Config:
        return self.agent.config

    def init(self, seed: int) -> Carry:
        """The state before the first step: networks as the classic loop makes them (steps 2-3), an empty
        buffer (step 1), every env reset."""
        c, envs = self.config, self.envs
        key = jax.random.PRNGKey(seed)
        train = self.agent.init(key)  # the classic loop's networks for the same seed
        env_key, key = jax.random.split(jax.random.fold_in(key, 1))
        n = envs.num_envs
        noise_key, key = jax.random.split(key)
        return Carry(
            train=train,
            replay=DeviceReplay.create(c.buffer_size, self.agent.obs_dim, self.agent.act_dim),
            env=envs.reset(env_key),
            key=key,
            t=jnp.zeros((), jnp.int32),
            ep_return=jnp.zeros(n, jnp.float32),
            ep_length=jnp.zeros(n, jnp.int32),
            noise_std=self.noise_stds(noise_key),
        )

    def noise_stds(self, key: jax.Array) -> jax.Array:
        """One exploration std per env: uniform on [expl_noise, expl_noise_max] (FastTD3's per-env
        scales), or expl_noise for every env where expl_noise_max is 0."""
        c, n = self.config, self.envs.num_envs
        if not c.expl_noise_max:
            return jnp.full(n, c.expl_noise, jnp.float32)
        return jax.random.uniform(key, (n,), jnp.float32, c.expl_noise, c.expl_noise_max)

    def _updates(self, train: TrainState, replay: DeviceReplay, key: jax.Array) -> tuple[TrainState, Any]:
        """updates_per_step calls of TD3.update (steps 4-15), each on its own mini-batch."""

        def one(state: TrainState, k: jax.Array) -> tuple[TrainState, dict[str, jax.Array]]:
            c = self.config
            batch = replay.sample(k, c.batch_size, c.n_step, c.gamma, self.envs.num_envs)  # step 4
            return self.agent.update(state, batch)  # steps 5-15

        train, metrics = jax.lax.scan(one, train, jax.random.split(key, self.config.updates_per_step))
        return train, jax.tree.map(jnp.nanmean, metrics)  # actor_loss is NaN on delayed updates

    def iteration(self, carry: Carry, _: Any = None) -> tuple[Carry, StepLog]:
        """One step of all envs, its N transitions stored, then updates_per_step updates."""
        c, n, act_dim = self.config, self.envs.num_envs, self.agent.act_dim
        key, act_key, env_key, update_key, noise_key = jax.random.split(carry.key, 5)
        obs = carry.env.obs
        train = carry.train
        if train.obs_norm is not None:  # the statistics include every observation acted on
            train = train.replace(obs_norm=train.obs_norm.update(obs))

        def explore(_: None) -> jax.Array:
            mean = self.agent.policy(train.actor, train.obs_norm, obs)
            noise = carry.noise_std[:, None] * jax.random.normal(act_key, mean.shape)  # per env and dim
            return jnp.clip(mean + noise, -1.0, 1.0)

        def uniform(_: None) -> jax.Array:
            return jax.random.uniform(act_key, (n, act_dim), jnp.float32, -1.0, 1.0)

        action = jax.lax.cond(carry.t < c.start_steps, uniform, explore, None)
        env, transition, done = self.envs.step(carry.env, action, env_key)
        replay = carry.replay.add(transition, done)  # step 1
        t = carry.t + n
        ep_return = carry.ep_return + transition.reward
        ep_length = carry.ep_length + 1

        learning = (t > c.start_steps) & (replay.size >= c.batch_size)
        shapes = jax.eval_shape(self._updates, train, replay, update_key)[1]

        def hold(train: TrainState, *_: Any) -> tuple[TrainState, Any]:
            return train, jax.tree.map(lambda s: jnp.full(s.shape, jnp.nan, s.dtype), shapes)

        train, metrics = jax.lax.cond(learning, self._updates, hold, train, replay, update_key)
        finite = jnp.all(jnp.isfinite(transition.next_obs)) & jnp.all(jnp.isfinite(transition.reward))
        log = StepLog(done, ep_return, ep_length, metrics, finite)
        carry = Carry(
            train=train,
            replay=replay,
            env=env,
            key=key,
            t=t,
            ep_return=jnp.where(done, 0.0, ep_return),
            ep_length=jnp.where(done, 0, ep_length),
            noise_std=jnp.where(done, self.noise_stds(noise_key), carry.noise_std),  # redrawn at ends
        )
        return carry, log

    def chunk(self, carry: Carry, iterations: int) -> tuple[Carry, StepLog]:
        """``iterations`` iterations in one lax.scan."""
        return jax.lax.scan(self.iteration, carry, None, length=iterations)

    def evaluate(self, train: TrainState, key: jax.Array) -> jax.Array:
        """Returns of eval_episodes deterministic episodes (pi(s), no noise), each at most episode_length
        steps, on fresh envs reset from ``key``."""
        env, length = self.envs.env, self.envs.episode_length
        state = jax.vmap(env.reset)(jax.random.split(key, self.eval_episodes))
        actor, obs_norm = train.actor, train.obs_norm

        def step(c: tuple[Any, jax.Array, jax.Array], _: Any) -> tuple[Any, None]:
            state, ret, alive = c
            nxt = jax.vmap(env.step)(state, self.agent.policy(actor, obs_norm, state.obs.astype(jnp.float32)))
            ret = ret + jnp.where(alive, nxt.reward.astype(jnp.float32), 0.0)
            return (nxt, ret, alive & (nxt.done.astype(jnp.float32) <= 0.5)), None

        ret0 = jnp.zeros(self.eval_episodes, jnp.float32)
        alive0 = jnp.ones(self.eval_episodes, bool)
        (_, ret, _), _ = jax.lax.scan(step, (state, ret0, alive0), None, length=length)
        return ret


# Jitted once per Vector (a static argument) and chunk length.
_chunk = jax.jit(Vector.chunk, static_argnums=(0, 2), donate_argnums=1)
_evaluate = jax.jit(Vector.evaluate, static_argnums=0)


def chunk_steps(config: TD3Config) -> int:
    """Env steps per chunk: log_every rounded up to a multiple of num_envs."""
    n = config.num_envs
    return -(-config.log_every // n) * n


def _check(config: TD3Config) -> None:
    if config.algorithm != "td3":
        raise ConfigError(
            f"{config.algorithm} runs on the classic loop (one Gymnasium env, e.g. playground-gym:TASK); "
            "the vectorized loop has no prioritized device buffer or policy checkpoints"
        )
    if config.update_every != 1 or config.overlap_updates:
        raise ConfigError(
            "the vectorized loop runs updates_per_step updates after each step of all envs; "
            "leave update_every at 1 and overlap_updates off"
        )
    goal = {"her_strategy": "none", "random_action_prob": 0.0, "updates_per_round": 0}
    used = [f"{k}={getattr(config, k)}" for k, off in goal.items() if getattr(config, k) != off]
    if used:
        raise ConfigError(
            f"{', '.join(used)} is for goal envs on the classic loop (a Gymnasium env with a Dict "
            "observation, e.g. FetchPush-v4); the vectorized loop has no HER buffer"
        )
    if config.n_step > 1 and config.buffer_size % config.num_envs:
        raise ConfigError(
            f"n_step > 1 needs buffer_size ({config.buffer_size}) to be a multiple of num_envs "
            f"({config.num_envs}), e.g. {config.buffer_size // config.num_envs * config.num_envs}"
        )


def _resolve(env: Any, episode_length: int | None, impl: str) -> tuple[Any, int, str | None, str]:
    """(env, episode_length, env_id, name) from a playground id or a JAX env instance."""
    if isinstance(env, str):
        made, length = make_jax_env(env, impl=impl)
        return made, episode_length or length, env, env
    if episode_length is None:
        raise EnvError("a JAX env instance needs episode_length=N (its time limit)")
    return env, episode_length, None, type(env).__name__


def _spaces(envs: AutoReset) -> dict[str, Any]:
    """config.json's spaces, in the classic loop's keys (td3.load reads them)."""
    a = envs.act_dim
    return {
        "obs_dim": envs.obs_dim,
        "act_dim": a,
        "observation_space": f"Box(-inf, inf, ({envs.obs_dim},), float32)",
        "action_space": f"Box(-1.0, 1.0, ({a},), float32)",
        "action_low": [-1.0] * a,
        "action_high": [1.0] * a,
        "max_episode_steps": envs.episode_length,
    }


def train(
    env: Any,
    config: TD3Config | None = None,
    *,
    steps: int = 1_000_000,
    seed: int = 0,
    preset_name: str = "fujimoto",
    out: str | Path | None = None,
    progress: bool = True,
    hooks: Hooks | None = None,
    episode_length: int | None = None,
    impl: str = "jax",
) -> TrainResult:
    """Train TD3 with the vectorized loop on ``env`` (``playground:TASK`` or a JAX env instance with
    ``episode_length``) and write an ordinary td3 run directory."""
    check_steps_seed(steps, seed)
    config = config if config is not None else preset(preset_name)
    _check(config)
    config = config.resolved()  # config.json records the dtype matmul_dtype="auto" chose here
    made, length, env_id, name = _resolve(env, episode_length, impl)
    envs = AutoReset(made, config.num_envs, length)
    run_dir = Path(out) if out is not None else rundir.default_run_dir(name, preset_name, seed)
    extra = {"loop": LOOP, "episode_length": length, "impl": impl}
    record = new_record(env_id, name, preset_name, seed, steps, config, _spaces(envs), **extra)
    check_buffer(config.buffer_size, ReplayBuffer.row_bytes(envs.obs_dim, envs.act_dim))
    return start(run_dir, record, lambda: VectorLoop(run_dir, record, config, envs), hooks, progress)


def resume(
    run_dir: str | Path,
    *,
    steps: int | None = None,
    env: Any = None,
    progress: bool = True,
    hooks: Hooks | None = None,
) -> TrainResult:
    """Continue a vectorized run from its latest checkpoint; exact (the same bits as never stopping)."""
    run_dir = Path(run_dir)
    record, config = read_record(run_dir)
    if record.get("loop") != LOOP:
        raise CheckpointError(f"{run_dir} is not a vectorized run; resume it with td3.resume")
    length = int(record["episode_length"])
    if env is None:
        if record.get("env_id") is None:
            raise EnvError(
                f"{run_dir} was trained on a custom JAX env; resume it from Python: resume(DIR, env=...)"
            )
        env, _ = make_jax_env(record["env_id"], impl=record.get("impl", "jax"))
    envs = AutoReset(env, config.num_envs, length)
    if _spaces(envs) != record["spaces"]:
        raise CheckpointError(f"the env's spaces {_spaces(envs)} do not match the run's {record['spaces']}")
    return resume_run(
        run_dir, record, steps, lambda: VectorLoop(run_dir, record, config, envs), hooks, progress
    )


class VectorLoop:
    """The vectorized loop's part of a run (td3.training.lifecycle drives it): chunks of iterations, each
    compiled as one ``lax.scan``; between chunks the host only logs, evaluates and checkpoints."""

    def __init__(self, run_dir: Path, record: dict[str, Any], config: TD3Config, envs: AutoReset) -> None:
        self.run_dir, self.config = run_dir, config
        self.seed = int(record["seed"])
        self.agent = TD3(config, envs.obs_dim, envs.act_dim)
        self.vector = Vector(self.agent, envs, config.eval_episodes)
        self.eval_key = jax.random.PRNGKey(self.seed + EVAL_SEED_OFFSET)
        self.steps = int(record["steps"])

    def _committed(self, carry: Carry) -> Carry:
        # Commit every leaf to the device, as the chunk's outputs are: with some leaves committed and
        # others not (Playground's reset returns both), the first chunk's inputs differ from every later
        # one's in committedness, which jit keys on, and the whole chunk compiled twice (minutes on a CPU).
        return jax.device_put(carry, jax.devices()[0])

    def fresh(self) -> Carry:
        return self._committed(self.vector.init(self.seed))

    def restore(self, groups: dict[str, dict[str, np.ndarray]], meta: dict[str, Any]) -> Carry:
        template = self.vector.init(self.seed)
        train = train_state_from(self.agent, groups, self.run_dir)
        if "vector" not in groups or meta.get("loop") != LOOP:
            raise CheckpointError(f"the checkpoint in {self.run_dir} is not a vectorized run's")
        rest = checkpoint.arrays_to_tree(template.replace(train=None), groups["vector"], "checkpoint")
        carry = jax.tree.map(jnp.asarray, rest).replace(train=train)
        if int(carry.t) != int(meta["step"]):
            raise CheckpointError(f"the checkpoint in {self.run_dir} is inconsistent (step {meta['step']})")
        return self._committed(carry)

    def steps_done(self, carry: Carry) -> int:
        return int(carry.t)

    def train_state(self, carry: Carry) -> TrainState:
        return carry.train

    def save_groups(self, carry: Carry) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, Any]]:
        groups = {
            "state": checkpoint.tree_to_arrays(carry.train),  # what td3.load reads
            "vector": checkpoint.tree_to_arrays(carry.replace(train=None)),
        }
        return groups, {"loop": LOOP}

    def evaluate(self, carry: Carry) -> tuple[np.ndarray, None]:
        return np.asarray(_evaluate(self.vector, carry.train, self.eval_key), np.float64), None

    def advance(self, carry: Carry, until: int, session: Session) -> tuple[Carry, dict[str, float] | None]:
        """One chunk. Chunks end at multiples of chunk_steps (and at the end), whichever session of the
        run they belong to, so a resumed run compiles and runs the same chunks: ``until`` is not used."""
        n = self.config.num_envs
        t = int(carry.t)
        end = min((t // chunk_steps(self.config) + 1) * chunk_steps(self.config), -(-self.steps // n) * n)
        tick = time.perf_counter()
        carry, log = _chunk(self.vector, carry, (end - t) // n)
        log = jax.device_get(log)
        before, t = t, int(carry.t)
        if not np.all(log.finite):
            raise NonFiniteError(
                f"the environment returned a NaN or inf observation or reward between steps {before} "
                f"and {t}; fix the env and start again"
            )
        for i, j in zip(*np.nonzero(log.done), strict=True):
            session.episode(before + (i + 1) * n, float(log.ep_return[i, j]), int(log.ep_length[i, j]))
        rate = (t - before) / (time.perf_counter() - tick)
        return carry, {"perf/steps_per_s": rate, **_mean_metrics(log.metrics)}


def _mean_metrics(metrics: dict[str, np.ndarray]) -> dict[str, float]:
    out = {}
    for name, values in metrics.items():
        finite = np.asarray(values, np.float64)
        finite = finite[np.isfinite(finite)]
        out[f"losses/{name}"] = float(finite.mean()) if finite.size else float("nan")
    return out
