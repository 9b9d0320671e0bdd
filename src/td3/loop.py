"""The host loop: random start, exploration, one update per env step, evaluation, checkpoints.

The host owns the environment and the replay buffer; the device owns the math (``TD3.update``).
Per env step the only host-device traffic is the observation in and the action out (and the
sampled mini-batch in). Randomness comes from one seeded numpy Generator (actions, exploration
noise, mini-batch indices, reset seeds) and the JAX key inside the TrainState (smoothing noise).

``update_every`` > 1 (off by default) changes the schedule, as Spinning Up's TD3 does: every
update_every env steps, that many updates in one call, each on its own mini-batch; exploration
acts with a host copy of the actor. ``overlap_updates`` also lets the env collect the next round
while the device runs this one, so exploration uses the actor one round older.

Resume is exact: a checkpoint holds the TrainState, the buffer, the Generator state and, for the
episode in progress, its reset seed and the actions taken since. Resuming resets the training env
with that seed and replays those actions, which restores any deterministic env (MuJoCo qpos, qvel,
warm-start, time; wrappers' counters; the env's own RNG) without reaching into its internals.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from td3 import checkpoint, rundir
from td3.config import TD3Config, preset
from td3.envs import EnvLike, env_name, make_env, space_info
from td3.errors import (
    CheckpointError,
    ConfigError,
    EnvError,
    MemoryLimitError,
    NonFiniteError,
    TD3Error,
    WriteError,
    write_error,
)
from td3.evaluate import EVAL_BATCH, evaluate
from td3.logs import Progress, RunLogger
from td3.memory import check_buffer
from td3.networks import act_on_host
from td3.policy import Policy, train_state_from
from td3.replay import ReplayBuffer
from td3.update import TD3, Batch, TrainState

# Jitted once per (config, space sizes): TD3 is a frozen, hashable dataclass passed as a static argument,
# so runs with equal settings in one process (resumes, notebooks, tests) share the compiled functions.
_act = jax.jit(TD3.act, static_argnums=0)


@functools.partial(jax.jit, static_argnums=0, donate_argnums=1)
def _update_and_act(
    agent: TD3, state: TrainState, batch: Batch, obs: jax.Array
) -> tuple[TrainState, dict[str, jax.Array], jax.Array]:
    """One update (steps 4-15), then pi(s) for the next env step with the updated actor: one dispatch."""
    state, metrics = agent.update(state, batch)
    return state, metrics, agent.act(state.actor, obs)


@functools.partial(jax.jit, static_argnums=0, donate_argnums=1)
def _update_round(
    agent: TD3, state: TrainState, batches: Batch
) -> tuple[TrainState, dict[str, jax.Array], Any]:
    """A round of update_every updates (steps 4-15 each) in one call: lax.scan over the batches.

    Also returns a copy of the new actor that outlives the next round's donated state.
    """
    state, metrics = jax.lax.scan(agent.update, state, batches)
    return state, metrics, jax.tree.map(jnp.copy, state.actor)


EVAL_SEED_OFFSET = 100  # the eval env is seeded seed + 100, as in the authors' code


@dataclass
class Episode:
    """The training episode in progress: enough to rebuild the env's state by replay."""

    reset_seed: int
    obs: np.ndarray
    actions: list[np.ndarray] = field(default_factory=list)
    ret: float = 0.0


@dataclass
class Carry:
    """Everything the loop carries from one env step to the next; a checkpoint saves all of it."""

    state: TrainState
    buffer: ReplayBuffer
    rng: np.random.Generator
    episode: Episode
    t: int = 0  # env steps done
    elapsed: float = 0.0  # wall seconds spent, over all sessions of the run
    episodes_done: int = 0
    # update_every > 1: the actor's parameters that explore, on the host (act_on_host); None otherwise.
    acting: Any = None


@dataclass
class TrainResult:
    """What ``train`` returns."""

    run_dir: Path
    agent: TD3
    state: TrainState
    steps: int
    eval_returns: np.ndarray
    action_low: np.ndarray
    action_high: np.ndarray
    interrupted: bool = False

    def policy(self) -> Policy:
        """The deterministic policy, mapping observations to actions in the env's own units."""
        return Policy(self.agent, self.state.actor, self.action_low, self.action_high, self.state.obs_norm)


@dataclass(frozen=True)
class Hooks:
    """Calls the loop makes to whoever drives it (a sweep trial reporting to its engine); both optional.

    ``on_evaluation(step, returns)`` runs after each evaluation is logged; ``on_checkpoint(step, folder)``
    after each checkpoint is complete on disk (at a step with both, the evaluation comes first).
    """

    on_evaluation: Callable[[int, np.ndarray], None] | None = None
    on_checkpoint: Callable[[int, Path], None] | None = None


class StopRun(BaseException):  # noqa: N818 - a stop, not an error
    """Raised by a hook to end the run at once, status.json already written by the hook.

    A sweep trial raises it when Tune's scheduler stops the trial: Tune may end the process any moment
    after, so the hook writes the status first and the loop leaves it as it is.
    """


def end_status(err: BaseException) -> tuple[str, str] | None:
    """status.json's (status, message) for a run that ``err`` ended; None for a StopRun (already written)."""
    if isinstance(err, StopRun):
        return None
    if isinstance(err, SystemExit):  # sys.exit from a hook or a library: a stop, not a failure
        return "interrupted", f"stopped by SystemExit({err.code})"
    status = "interrupted" if isinstance(err, KeyboardInterrupt) else "failed"
    return status, (str(err).splitlines()[0] if str(err) else type(err).__name__)


class _StopFlag:
    """SIGINT/SIGTERM set a flag; the loop checkpoints at the next step boundary and stops."""

    def __init__(self) -> None:
        self.raised: str | None = None
        self._old: dict[int, Any] = {}

    def __enter__(self) -> _StopFlag:
        try:
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        except ValueError:  # not the main thread: no signal handling
            self._old.clear()
        return self

    def _handle(self, signum: int, _frame: Any) -> None:
        if self.raised is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt  # second Ctrl-C: stop now
        self.raised = signal.Signals(signum).name

    def __exit__(self, *_: Any) -> None:
        for sig, handler in self._old.items():
            signal.signal(sig, handler)


def _check_finite(obs: np.ndarray, reward: float, step: int) -> None:
    if not np.all(np.isfinite(obs)):
        raise NonFiniteError(
            f"the environment returned a NaN or inf observation at step {step}; "
            "fix the env (or wrap it to sanitise observations) and start again"
        )
    if not np.isfinite(reward):
        raise NonFiniteError(f"the environment returned a NaN or inf reward ({reward}) at step {step}")


def check_steps_seed(steps: Any, seed: Any) -> None:
    """A run's step count and seed, as both loops take them; raises ConfigError naming the bad one."""
    if not isinstance(steps, int) or isinstance(steps, bool) or steps <= 0:
        raise ConfigError(f"steps must be a positive integer, got {steps!r}")
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"seed must be a non-negative integer, got {seed!r}")


def train(
    env: EnvLike,
    config: TD3Config | None = None,
    *,
    steps: int = 1_000_000,
    seed: int = 0,
    preset_name: str = "fujimoto",
    out: str | Path | None = None,
    progress: bool = True,
    hooks: Hooks | None = None,
) -> TrainResult:
    """Train TD3 on ``env`` (a Gymnasium id, an Env instance or a factory) and write a run directory.

    ``config`` defaults to the preset named ``preset_name``. Returns a TrainResult holding the
    final state, the last evaluation's returns and the run directory.
    """
    check_steps_seed(steps, seed)
    name = env_name(env)
    config = config if config is not None else preset(preset_name, name if isinstance(env, str) else None)
    check_classic(config)
    config = config.resolved()  # config.json records the dtype matmul_dtype="auto" chose here
    train_env = make_env(env)
    run_dir = Path(out) if out is not None else rundir.default_run_dir(name, preset_name, seed)
    record = {
        "env_id": env if isinstance(env, str) else None,
        "env_name": name,
        "preset": preset_name,
        "seed": seed,
        "steps": steps,
        "config": config.to_dict(),
        "spaces": space_info(train_env),
    }
    _check_memory(config, record["spaces"])
    with rundir.lock(run_dir):
        rundir.create(run_dir, record)
        return _Run(run_dir, record, config, train_env, env, hooks).run(steps, restored=None, show=progress)


def resume(
    run_dir: str | Path,
    *,
    steps: int | None = None,
    env: EnvLike | None = None,
    progress: bool = True,
    hooks: Hooks | None = None,
) -> TrainResult:
    """Continue a run from its latest checkpoint to its configured step count (or ``steps``).

    Runs trained on an env id remake it; runs trained on a custom env need ``env`` again.
    """
    run_dir = Path(run_dir)
    record = rundir.read_config(run_dir)
    try:
        config = TD3Config.from_dict(record["config"])
    except (KeyError, TypeError) as err:
        raise CheckpointError(f"{run_dir / 'config.json'} has no valid config ({err})") from None
    env_like: EnvLike | None = env if env is not None else record.get("env_id")
    if env_like is None:
        raise EnvError(f"{run_dir} was trained on a custom env; resume it from Python: resume(DIR, env=...)")
    _check_memory(config, record["spaces"])
    with rundir.lock(run_dir):  # before reading the checkpoint: a live writer may be replacing it
        groups, meta = checkpoint.load(run_dir / "checkpoints")
        target = steps if steps is not None else int(record["steps"])
        if target < meta["step"]:
            raise ConfigError(f"--steps {target} is below the checkpoint's step {meta['step']}")
        train_env = make_env(env_like)
        if space_info(train_env) != record["spaces"]:
            raise CheckpointError(
                f"the env's spaces {space_info(train_env)['observation_space']} / "
                f"{space_info(train_env)['action_space']} do not match the run's "
                f"{record['spaces']['observation_space']} / {record['spaces']['action_space']}"
            )
        record["steps"] = target  # written to config.json only once the checkpoint has loaded
        return _Run(run_dir, record, config, train_env, env_like, hooks).run(target, (groups, meta), progress)


# Settings of the vectorized loop (td3.vector) that this loop does not implement, with their no-op value.
VECTOR_ONLY = {
    "num_envs": 1,
    "updates_per_step": 1,
    "n_step": 1,
    "expl_noise_max": 0.0,
    "normalize_obs": False,
}


def check_classic(config: TD3Config) -> None:
    """Refuse settings that only the vectorized loop implements, instead of ignoring them."""
    used = [f"{k}={getattr(config, k)}" for k, off in VECTOR_ONLY.items() if getattr(config, k) != off]
    if used:
        raise ConfigError(
            f"{', '.join(used)} needs the vectorized loop, which trains on JAX-native envs "
            "(e.g. td3 train playground:CheetahRun); leave it at its default for a Gymnasium env"
        )


def _check_memory(config: TD3Config, spaces: dict[str, Any]) -> None:
    """Refuse a replay buffer that cannot fit in memory, before it (or anything else) is made."""
    check_buffer(config.buffer_size, ReplayBuffer.row_bytes(int(spaces["obs_dim"]), int(spaces["act_dim"])))


class _Run:
    """One training run in one directory."""

    def __init__(
        self,
        run_dir: Path,
        record: dict[str, Any],
        config: TD3Config,
        train_env: Any,
        env_like: EnvLike,
        hooks: Hooks | None = None,
    ) -> None:
        self.run_dir, self.record, self.config = run_dir, record, config
        self.hooks = hooks or Hooks()
        self.env = train_env
        spaces = record["spaces"]
        self.agent = TD3(config, spaces["obs_dim"], spaces["act_dim"])
        self.seed = int(record["seed"])
        self.low = np.asarray(spaces["action_low"], np.float32)
        self.high = np.asarray(spaces["action_high"], np.float32)
        n_eval = min(config.eval_episodes, EVAL_BATCH)
        self.eval_envs = [_eval_env(env_like) for _ in range(n_eval)]
        self._update_and_act = functools.partial(_update_and_act, self.agent)
        self._update_round = functools.partial(_update_round, self.agent)
        self._act = functools.partial(_act, self.agent)

    # -- state -------------------------------------------------------------------------------

    def _fresh(self) -> Carry:
        state = self.agent.init(jax.random.PRNGKey(self.seed))  # steps 2-3
        try:
            buffer = ReplayBuffer(self.config.buffer_size, self.agent.obs_dim, self.agent.act_dim)  # step 1
        except MemoryError:  # where the address space is limited (ulimit -v), numpy refuses it outright
            raise MemoryLimitError(
                f"cannot allocate a replay buffer of buffer_size={self.config.buffer_size:,} "
                f"({ReplayBuffer.row_bytes(self.agent.obs_dim, self.agent.act_dim)} bytes a transition): "
                "lower it with --set buffer_size=N"
            ) from None
        rng = np.random.default_rng(self.seed)
        reset_seed = int(rng.integers(2**31))
        obs, _ = self.env.reset(seed=reset_seed)
        obs = np.asarray(obs, np.float32)
        _check_finite(obs, 0.0, 0)
        acting = jax.device_get(state.actor) if self.config.update_every > 1 else None
        return Carry(state, buffer, rng, Episode(reset_seed, obs), acting=acting)

    def _save(self, carry: Carry) -> None:
        episode = carry.episode
        actions = np.asarray(episode.actions, np.float32).reshape(-1, self.agent.act_dim)
        groups = {
            "state": checkpoint.tree_to_arrays(carry.state),
            "replay": carry.buffer.arrays(),
            "episode": {"actions": actions, "obs": episode.obs},
        }
        if carry.acting is not None:
            groups["acting"] = checkpoint.tree_to_arrays(carry.acting)
        meta = {
            "rng": carry.rng.bit_generator.state,
            "episode": {"reset_seed": episode.reset_seed, "return": episode.ret},
            "elapsed_s": carry.elapsed,
            "episodes_done": carry.episodes_done,
        }
        folder = checkpoint.save(self.run_dir / "checkpoints", carry.t, groups, meta)
        if self.hooks.on_checkpoint is not None:
            self.hooks.on_checkpoint(carry.t, folder)

    def _restore(self, groups: dict[str, dict[str, np.ndarray]], meta: dict[str, Any]) -> Carry:
        state = train_state_from(self.agent, groups, self.run_dir)
        try:
            buffer = ReplayBuffer.from_arrays(groups["replay"])
            rng = np.random.default_rng()
            rng.bit_generator.state = meta["rng"]
            ep_meta, ep_arrays = meta["episode"], groups["episode"]
            episode = Episode(int(ep_meta["reset_seed"]), ep_arrays["obs"], ret=float(ep_meta["return"]))
            carry = Carry(
                state,
                buffer,
                rng,
                episode,
                int(meta["step"]),
                float(meta["elapsed_s"]),
                int(meta["episodes_done"]),
            )
            if self.config.update_every > 1:
                like = jax.device_get(state.actor)
                carry.acting = checkpoint.arrays_to_tree(like, groups["acting"], "checkpoint exploring actor")
        except (KeyError, ValueError, TypeError) as err:
            raise CheckpointError(f"checkpoint in {self.run_dir} is inconsistent ({err})") from None
        if buffer.obs.shape[1] != self.agent.obs_dim or buffer.capacity != self.config.buffer_size:
            raise CheckpointError("the checkpoint's replay buffer does not match the run's settings")
        # Rebuild the env's state: same reset seed, same actions.
        obs, _ = self.env.reset(seed=episode.reset_seed)
        for action in ep_arrays["actions"]:
            obs, *_ = self.env.step(action)
            episode.actions.append(action)
        if not np.array_equal(np.asarray(obs, np.float32), episode.obs):
            raise CheckpointError(
                "replaying the episode in progress did not reproduce its observation: this env is not "
                "deterministic, so it cannot be resumed exactly"
            )
        return carry

    # -- the loop ----------------------------------------------------------------------------

    def _write_failure(self, err: OSError, step: int) -> str:
        """One line: what could not be written, at which step, the last good checkpoint, how to go on."""
        try:
            folder = checkpoint.latest(self.run_dir / "checkpoints")
        except TD3Error:
            folder = None
        where = f"{write_error(err, self.run_dir)} (at step {step})"
        if folder is None or not folder.is_dir():
            return f"{where}; no checkpoint was written yet, so start the run again once it is fixed"
        good = int(folder.name.removeprefix("step_"))
        return (
            f"{where}; the last good checkpoint is step {good} ({folder}); once fixed, continue with "
            f"`td3 train --resume {self.run_dir}`"
        )

    def _eval_policy(self, state: TrainState) -> Callable[[np.ndarray], np.ndarray]:
        return lambda obs: np.asarray(self._act(state.actor, obs))

    def run(self, steps: int, restored: Any, show: bool) -> TrainResult:
        carry = self._fresh() if restored is None else self._restore(*restored)
        bar = Progress(steps, carry.t, self.record["env_name"], enabled=show)
        logger: RunLogger | None = None
        stop = _StopFlag()
        try:
            if restored is not None and rundir.read_config(self.run_dir)["steps"] != steps:
                rundir.write_json_atomic(self.run_dir / "config.json", self.record)  # --steps extended it
            logger = RunLogger(self.run_dir, resume_step=carry.t if restored is not None else None)
            bar.message(f"run directory: {self.run_dir}")
            if self.config.start_steps >= steps > carry.t:
                bar.message(
                    f"note: start_steps ({self.config.start_steps}) >= steps ({steps}): this run only "
                    "takes random actions and never learns; lower it with --set start_steps=N"
                )
            with stop:
                last_returns = self._loop(carry, steps, logger, bar, stop)
            logger, closing = None, logger
            closing.close()
            if stop.raised:
                rundir.set_status(self.run_dir, "interrupted", carry.t, f"stopped by {stop.raised}")
                bar.message(
                    f"stopped at step {carry.t} ({stop.raised}); continue: td3 train --resume {self.run_dir}"
                )
            else:
                rundir.set_status(self.run_dir, "complete", carry.t)
        except BaseException as err:
            if logger is not None:
                with contextlib.suppress(OSError):  # the error being raised says more than this one
                    logger.close()
            if isinstance(err, WriteError):  # the disk or the directory failed: say where things stand
                err = WriteError(self._write_failure(err, carry.t))
            ended = end_status(err)
            if ended is not None:
                with contextlib.suppress(OSError):  # status.json too may be impossible to write
                    rundir.set_status(self.run_dir, ended[0], carry.t, ended[1])
            if isinstance(err, WriteError):
                raise err from None
            raise
        finally:
            bar.close()
        return TrainResult(
            self.run_dir,
            self.agent,
            carry.state,
            carry.t,
            last_returns,
            self.low,
            self.high,
            bool(stop.raised),
        )

    def _loop(
        self, carry: Carry, steps: int, logger: RunLogger, bar: Progress, stop: _StopFlag
    ) -> np.ndarray:
        """Env steps until ``steps`` or a stop signal; mutates ``carry``; returns the last eval's returns."""
        c, act_dim = self.config, self.agent.act_dim
        t_start = time.perf_counter() - carry.elapsed
        tick_t, tick_step = time.perf_counter(), carry.t
        metrics: list[dict[str, jax.Array]] = []
        last_returns = np.zeros(0)

        def evaluation(step: int) -> np.ndarray:
            policy = self._eval_policy(carry.state)
            returns, _ = evaluate(policy, self.eval_envs, c.eval_episodes, self.seed + EVAL_SEED_OFFSET)
            logger.evaluation(step, returns, time.perf_counter() - t_start)
            bar.evaluated(step, float(returns.mean()), float(returns.std()))
            if self.hooks.on_evaluation is not None:
                self.hooks.on_evaluation(step, returns)
            return returns

        if carry.t == 0:
            last_returns = evaluation(0)
        rng, buffer = carry.rng, carry.buffer
        updates = int(carry.state.step)  # host mirror of state.step: no device sync per step
        ahead: jax.Array | None = None  # pi(s) for the current obs, computed before the last update ran
        # overlap_updates: the actor after the latest round, which explores once the next round is queued.
        # It equals state.actor whenever a checkpoint is written, so it is not saved.
        newest_actor: Any = jax.device_get(carry.state.actor) if c.overlap_updates else None
        while carry.t < steps:
            t, episode = carry.t, carry.episode
            if t < c.start_steps:
                action = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
            else:
                if carry.acting is not None:  # update_every > 1: act on the host, never behind a round
                    mean = act_on_host(carry.acting, episode.obs)
                else:
                    mean = ahead if ahead is not None else self._act(carry.state.actor, episode.obs)
                noise = rng.normal(0.0, c.expl_noise, act_dim)
                action = np.clip(np.asarray(mean) + noise, -1.0, 1.0).astype(np.float32)
            ahead = None
            next_obs, reward, terminated, truncated, _ = self.env.step(action)
            next_obs, reward = np.asarray(next_obs, np.float32), float(reward)
            _check_finite(next_obs, reward, t + 1)
            buffer.add(episode.obs, action, reward, next_obs, terminated, truncated)  # step 1
            episode.actions.append(action)
            episode.ret += reward
            episode.obs = next_obs
            carry.t = t = t + 1
            if terminated or truncated:
                logger.episode(t, episode.ret, len(episode.actions))
                carry.episodes_done += 1
                reset_seed = int(rng.integers(2**31))
                obs, _ = self.env.reset(seed=reset_seed)
                obs = np.asarray(obs, np.float32)
                _check_finite(obs, 0.0, t)
                carry.episode = Episode(reset_seed, obs)
            learning = t > c.start_steps and len(buffer) >= c.batch_size
            if learning and c.update_every > 1:
                if t % c.update_every == 0:
                    # update_every updates in one call (Spinning Up's schedule; off by default), each on
                    # its own mini-batch drawn now (step 4), dispatched asynchronously.
                    batches = buffer.sample(rng, c.batch_size, rounds=c.update_every)
                    carry.state, m, new_actor = self._update_round(carry.state, batches)
                    updates += c.update_every
                    metrics.append(m)
                    if c.overlap_updates:
                        # Explore with the previous round's actor while this round runs on the device.
                        carry.acting, newest_actor = jax.device_get(newest_actor), new_actor
                    else:
                        carry.acting = jax.device_get(new_actor)  # waits for the round
            elif learning:
                batch = buffer.sample(rng, c.batch_size)  # step 4
                early = None
                if (updates + 1) % c.policy_delay:
                    # This update leaves the actor as it is (step 13 runs every policy_delay-th update), so
                    # the next action is the same before and after it: dispatch it first, and the env steps
                    # on the host while the update runs on the device.
                    early = self._act(carry.state.actor, carry.episode.obs)
                # Steps 4-15, dispatched asynchronously; also returns pi(s') with the updated actor.
                carry.state, m, ahead = self._update_and_act(carry.state, batch, carry.episode.obs)
                ahead = early if early is not None else ahead
                updates += 1
                metrics.append(m)
            if t % c.log_every == 0:
                now = time.perf_counter()
                rate = (t - tick_step) / (now - tick_t)
                tick_t, tick_step = now, t
                logger.scalars(t, {"perf/steps_per_s": rate, **_mean_metrics(metrics)})
                metrics.clear()
                rundir.set_status(self.run_dir, "running", t)
            if t % c.eval_every == 0 or t == steps:
                last_returns = evaluation(t)
            bar.advance(t)
            if (c.checkpoint_every and t % c.checkpoint_every == 0) or t == steps or stop.raised:
                carry.elapsed = time.perf_counter() - t_start
                self._save(carry)
            if stop.raised:
                break
        return last_returns


def _eval_env(env_like: EnvLike) -> Any:
    """A separate env instance for evaluation: remade from an id or factory, else a deep copy."""
    if isinstance(env_like, gym.Env):
        try:
            return make_env(copy.deepcopy(env_like))
        except Exception as err:  # noqa: BLE001 - any failure to copy means the same fix
            raise EnvError(
                f"cannot copy the Env instance for evaluation ({type(err).__name__}); "
                "pass a factory instead, e.g. train(lambda: MyEnv(), ...)"
            ) from None
    return make_env(env_like)


def _mean_metrics(metrics: list[dict[str, jax.Array]]) -> dict[str, float]:
    if not metrics:
        return {}
    host = jax.device_get(metrics)
    out = {}
    for name in host[0]:
        values = np.asarray([m[name] for m in host], np.float64)
        finite = values[np.isfinite(values)]
        out[f"losses/{name}"] = float(finite.mean()) if finite.size else float("nan")
    return out
