"""The host loop: random start, exploration, one update per env step, evaluation, checkpoints.

The host owns the environment and the replay buffer; the device owns the math (``TD3.update``).
Per env step the only host-device traffic is the observation in and the action out (and the
sampled mini-batch in). Randomness comes from one seeded numpy Generator (actions, exploration
noise, mini-batch indices, reset seeds) and the JAX key inside the TrainState (smoothing noise).

``update_every`` > 1 (off by default) changes the schedule, as Spinning Up's TD3 does: every
update_every env steps, that many updates (or ``updates_per_round``) in one call, each on its own
mini-batch; exploration acts with a host copy of the actor. ``overlap_updates`` also lets the env
collect the next round while the device runs this one, so exploration uses the actor one round older.

Goal envs (a Dict observation, flattened by td3.envs.make): ``her_strategy`` fills a HER buffer
(td3.agent.her) that relabels goals as it samples; ``normalize_obs`` keeps running statistics of every
observation collected, updated on the host with each finished episode's observations and copied into
the learner's state, which acts, updates, evaluates and is saved with them; ``random_action_prob``
replaces that share of the noisy actions by uniform ones (Plappert et al. 2018). Evaluation also
reports the success rate of a goal env (``info["is_success"]`` at each episode's last step).

Resume is exact: a checkpoint holds the TrainState, the buffer, the Generator state and, for the
episode in progress, its reset seed and the actions taken since. Resuming resets the training env
with that seed and replays those actions, which restores any deterministic env (MuJoCo qpos, qvel,
warm-start, time; wrappers' counters; the env's own RNG) without reaching into its internals.
"""

from __future__ import annotations

import copy
import functools
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from td3.agent.config import TD3Config
from td3.agent.her import HerReplay, Relabel
from td3.agent.learners import LearnerState, learner
from td3.agent.networks import act_on_host
from td3.agent.normalize import ObsNorm
from td3.agent.normalize import apply as normalize
from td3.agent.replay import ReplayBuffer
from td3.agent.update import TD3, Batch, TrainState
from td3.envs.goals import reward_fn
from td3.envs.make import EnvLike, make_env
from td3.errors import (
    CheckpointError,
    EnvError,
    MemoryLimitError,
    NonFiniteError,
)
from td3.store import checkpoint
from td3.training.lifecycle import (
    EVAL_SEED_OFFSET,
    Session,
)
from td3.use.evaluate import EVAL_BATCH, evaluate
from td3.use.policy import train_state_from

# Jitted once per (config, space sizes): TD3 is a frozen, hashable dataclass passed as a static argument,
# so runs with equal settings in one process (resumes, notebooks, tests) share the compiled functions.
_act = jax.jit(
    lambda agent, params, obs_norm, obs: agent.policy(params, obs_norm, obs), static_argnums=0
)  # obs_norm None (no normalize_obs) is the plain pi(s)


@functools.partial(jax.jit, static_argnums=0, donate_argnums=1)
def _update_and_act(
    agent: TD3, state: TrainState, batch: Batch, obs: jax.Array
) -> tuple[TrainState, dict[str, jax.Array], jax.Array]:
    """One update (steps 4-15), then pi(s) for the next env step with the updated actor: one dispatch."""
    state, metrics = agent.update(state, batch)
    return state, metrics, agent.policy(state.actor, state.obs_norm, obs)


@functools.partial(jax.jit, static_argnums=0, donate_argnums=1)
def _update_round(
    agent: TD3, state: TrainState, batches: Batch
) -> tuple[TrainState, dict[str, jax.Array], Any]:
    """A round of update_every updates (steps 4-15 each) in one call: lax.scan over the batches.

    Also returns a copy of the new actor that outlives the next round's donated state.
    """
    state, metrics = jax.lax.scan(agent.update, state, batches)
    return state, metrics, jax.tree.map(jnp.copy, state.actor)


@dataclass
class Episode:
    """The training episode in progress: enough to rebuild the env's state by replay."""

    reset_seed: int
    obs: np.ndarray
    actions: list[np.ndarray] = field(default_factory=list)
    ret: float = 0.0
    seen: list[np.ndarray] | None = None  # normalize_obs: its observations so far, for the statistics


@dataclass
class Carry:
    """Everything the loop carries from one env step to the next; a checkpoint saves all of it."""

    state: LearnerState  # TD3's TrainState, or TD7State in td3.training.td7's loop
    buffer: ReplayBuffer
    rng: np.random.Generator
    episode: Episode
    t: int = 0  # env steps done
    # update_every > 1: the actor's parameters that explore, on the host (act_on_host); None otherwise.
    acting: Any = None
    # td7 (td3.training.td7): whether its updates have started, and its policy checkpoints' counters.
    allow_train: bool = False
    schedule: Any = None
    # normalize_obs: the running statistics on the host (numpy), the master copy of state.obs_norm.
    obs_norm: ObsNorm | None = None


def _check_finite(obs: np.ndarray, reward: float, step: int) -> None:
    if not np.all(np.isfinite(obs)):
        raise NonFiniteError(
            f"the environment returned a NaN or inf observation at step {step}; "
            "fix the env (or wrap it to sanitise observations) and start again"
        )
    if not np.isfinite(reward):
        raise NonFiniteError(f"the environment returned a NaN or inf reward ({reward}) at step {step}")


class ClassicLoop:
    """The classic loop's part of a run (td3.training.lifecycle drives it): one Gymnasium env on the host,
    the replay buffer on the host, one update per env step on the device."""

    def __init__(
        self, run_dir: Path, record: dict[str, Any], config: TD3Config, train_env: Any, env_like: EnvLike
    ) -> None:
        self.run_dir, self.config = run_dir, config
        self.env = train_env
        spaces = record["spaces"]
        self.agent = learner(config, spaces["obs_dim"], spaces["act_dim"])
        self.seed = int(record["seed"])
        self.relabel = self._relabel(spaces) if config.her_strategy != "none" else None
        self.success = "goal" in spaces  # a goal env: evaluations report the success rate
        n_eval = min(config.eval_episodes, EVAL_BATCH)
        self.eval_envs = [_eval_env(env_like) for _ in range(n_eval)]
        self._update_and_act = functools.partial(_update_and_act, self.agent)
        self._update_round = functools.partial(_update_round, self.agent)
        self._act = functools.partial(_act, self.agent)
        # Between chunks: pi(s) for the current obs computed before the last update ran, the update
        # metrics since the last log line, the host mirror of state.step, and the log window's start.
        self._ahead: jax.Array | None = None
        self._metrics: list[dict[str, jax.Array]] = []
        self._updates: int | None = None
        self._tick: tuple[float, int] | None = None
        self._newest_actor: Any = None

    # -- state -------------------------------------------------------------------------------

    def fresh(self) -> Carry:
        state = self.agent.init(jax.random.PRNGKey(self.seed))  # steps 2-3
        try:
            buffer = self._new_buffer()  # step 1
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
        obs_norm = jax.device_get(state.obs_norm) if state.obs_norm is not None else None
        episode = Episode(reset_seed, obs, seen=[obs] if obs_norm is not None else None)
        return Carry(state, buffer, rng, episode, acting=acting, obs_norm=obs_norm)

    def _relabel(self, spaces: dict[str, Any]) -> Relabel:
        """HER's relabeling for this env: its goal columns and its compute_reward (EnvError if none)."""
        reward = reward_fn(self.env, spaces)
        goal = spaces["goal"]
        achieved, desired = tuple(goal["achieved"]), tuple(goal["desired"])
        return Relabel(achieved, desired, reward, self.config.her_strategy, self.config.her_k)  # type: ignore[arg-type]

    def _new_buffer(self) -> ReplayBuffer:
        c, obs_dim, act_dim = self.config, self.agent.obs_dim, self.agent.act_dim
        if self.relabel is not None:
            return HerReplay(c.buffer_size, obs_dim, act_dim, self.relabel)
        return ReplayBuffer(c.buffer_size, obs_dim, act_dim)

    def _buffer_from(self, arrays: dict[str, np.ndarray]) -> ReplayBuffer:
        if self.relabel is not None:
            return HerReplay.from_arrays(arrays, self.relabel)
        return ReplayBuffer.from_arrays(arrays)

    def steps_done(self, carry: Carry) -> int:
        return carry.t

    def train_state(self, carry: Carry) -> LearnerState:
        return carry.state

    def save_groups(self, carry: Carry) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, Any]]:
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
        }
        return groups, meta

    def restore(self, groups: dict[str, dict[str, np.ndarray]], meta: dict[str, Any]) -> Carry:
        state = train_state_from(self.agent, groups, self.run_dir)
        try:
            buffer = self._buffer_from(groups["replay"])
            rng = np.random.default_rng()
            rng.bit_generator.state = meta["rng"]
            ep_meta, ep_arrays = meta["episode"], groups["episode"]
            episode = Episode(int(ep_meta["reset_seed"]), ep_arrays["obs"], ret=float(ep_meta["return"]))
            carry = Carry(state, buffer, rng, episode, int(meta["step"]))
            if self.config.update_every > 1:
                like = jax.device_get(state.actor)
                carry.acting = checkpoint.arrays_to_tree(like, groups["acting"], "checkpoint exploring actor")
        except (KeyError, ValueError, TypeError) as err:
            raise CheckpointError(f"checkpoint in {self.run_dir} is inconsistent ({err})") from None
        if buffer.obs.shape[1] != self.agent.obs_dim or buffer.capacity != self.config.buffer_size:
            raise CheckpointError("the checkpoint's replay buffer does not match the run's settings")
        if state.obs_norm is not None:
            carry.obs_norm = jax.device_get(state.obs_norm)
        # Rebuild the env's state: same reset seed, same actions.
        obs, _ = self.env.reset(seed=episode.reset_seed)
        episode.seen = [np.asarray(obs, np.float32)] if carry.obs_norm is not None else None
        for action in ep_arrays["actions"]:
            obs, *_ = self.env.step(action)
            episode.actions.append(action)
            if episode.seen is not None:
                episode.seen.append(np.asarray(obs, np.float32))
        if not np.array_equal(np.asarray(obs, np.float32), episode.obs):
            raise CheckpointError(
                "replaying the episode in progress did not reproduce its observation: this env is not "
                "deterministic, so it cannot be resumed exactly"
            )
        return carry

    # -- the chunk ---------------------------------------------------------------------------

    def evaluate(self, carry: Carry) -> tuple[np.ndarray, np.ndarray | None]:
        return self._evaluate_params(self.agent.deployed(carry.state), carry.state.obs_norm)

    def _evaluate_params(
        self, params: Any, obs_norm: ObsNorm | None = None
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """The returns (and a goal env's successes) of the deterministic policy of ``params``."""
        policy = lambda obs: np.asarray(self._act(params, obs_norm, obs))  # noqa: E731
        seed = self.seed + EVAL_SEED_OFFSET
        scores = evaluate(policy, self.eval_envs, self.config.eval_episodes, seed)
        return scores.returns, scores.success if self.success else None

    def advance(self, carry: Carry, until: int, session: Session) -> tuple[Carry, dict[str, float] | None]:
        """Env steps up to ``until`` (or the step at which a stop signal arrived); mutates ``carry``."""
        c = self.config
        if self._updates is None:  # the first chunk of this process
            self._updates = int(carry.state.step)  # host mirror of state.step: no device sync per step
            self._tick = (time.perf_counter(), carry.t)
            # overlap_updates: the actor after the latest round, which explores once the next round is
            # queued. It equals state.actor whenever a checkpoint is written, so it is not saved.
            self._newest_actor = jax.device_get(carry.state.actor) if c.overlap_updates else None
        while carry.t < until:
            ended = self._step(carry, self._action(carry), session)
            self._learn(carry, ended)
            session.bar.advance(carry.t)
            if session.stop.raised:
                break
        if carry.t % c.log_every:
            return carry, None
        now = time.perf_counter()
        assert self._tick is not None  # set with self._updates in the first chunk
        tick_t, tick_step = self._tick
        rate = (carry.t - tick_step) / (now - tick_t)
        self._tick = (now, carry.t)
        scalars = {"perf/steps_per_s": rate, **_mean_metrics(self._metrics)}
        self._metrics.clear()
        return carry, scalars

    def _random(self, carry: Carry) -> bool:
        """Whether this step's action is uniform random (the first start_steps steps)."""
        return carry.t < self.config.start_steps

    def _mean_action(self, carry: Carry) -> Any:
        """pi(s) of the current observation, before exploration noise."""
        if carry.acting is not None:  # update_every > 1: act on the host, never behind a round
            return act_on_host(carry.acting, normalize(carry.obs_norm, carry.episode.obs))
        if self._ahead is not None:
            return self._ahead
        return self._act(self.agent.exploring(carry.state), carry.state.obs_norm, carry.episode.obs)

    def _action(self, carry: Carry) -> np.ndarray:
        c, act_dim, rng = self.config, self.agent.act_dim, carry.rng
        if self._random(carry):
            action = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
        else:
            noise_free = self._mean_action(carry)
            noise = rng.normal(0.0, c.expl_noise, act_dim)
            action = np.clip(np.asarray(noise_free) + noise, -1.0, 1.0).astype(np.float32)
            if c.random_action_prob and rng.random() < c.random_action_prob:  # Plappert et al.'s random_eps
                action = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
        self._ahead = None
        return action

    def _step(self, carry: Carry, action: np.ndarray, session: Session) -> tuple[int, float] | None:
        """One env step stored in the buffer (step 1); at an episode's end, its (length, return), logged,
        and the env reset with a seed from the run's Generator."""
        episode, t = carry.episode, carry.t
        next_obs, reward, terminated, truncated, _ = self.env.step(action)
        next_obs, reward = np.asarray(next_obs, np.float32), float(reward)
        _check_finite(next_obs, reward, t + 1)
        carry.buffer.add(episode.obs, action, reward, next_obs, terminated, truncated)  # step 1
        episode.actions.append(action)
        episode.ret += reward
        episode.obs = next_obs
        if episode.seen is not None:
            episode.seen.append(next_obs)
        carry.t = t = t + 1
        if not (terminated or truncated):
            return None
        session.episode(t, episode.ret, len(episode.actions))
        if carry.obs_norm is not None and episode.seen is not None:
            self._observe(carry, np.stack(episode.seen))
        reset_seed = int(carry.rng.integers(2**31))
        obs, _ = self.env.reset(seed=reset_seed)
        obs = np.asarray(obs, np.float32)
        _check_finite(obs, 0.0, t)
        carry.episode = Episode(reset_seed, obs, seen=[obs] if carry.obs_norm is not None else None)
        return len(episode.actions), episode.ret

    def _observe(self, carry: Carry, observations: np.ndarray) -> None:
        """normalize_obs: a finished episode's observations join the running statistics, on the host and
        in the learner's state (a copy of a few numbers that queues behind any update in flight)."""
        assert carry.obs_norm is not None
        carry.obs_norm = carry.obs_norm.update(observations)
        carry.state = carry.state.replace(obs_norm=jax.tree.map(jnp.asarray, carry.obs_norm))

    def _learn(self, carry: Carry, ended: tuple[int, float] | None) -> None:
        """TD3's schedule: one update after each env step once start_steps are done (or rounds of them)."""
        c, t, buffer, rng = self.config, carry.t, carry.buffer, carry.rng
        if not (t > c.start_steps and buffer.sampleable >= c.batch_size):
            return
        assert self._updates is not None  # advance set it before the first step
        if c.update_every > 1:
            if t % c.update_every == 0:
                # A round of updates in one call (Spinning Up's schedule, or Plappert et al.'s 40 every
                # 2 episodes; off by default), each on its own mini-batch drawn now (step 4), dispatched
                # asynchronously.
                batches = buffer.sample(rng, c.batch_size, rounds=c.round_updates)
                carry.state, m, new_actor = self._update_round(carry.state, batches)
                self._updates += c.round_updates
                self._metrics.append(m)
                if c.overlap_updates:
                    # Explore with the previous round's actor while this round runs on the device.
                    carry.acting, self._newest_actor = jax.device_get(self._newest_actor), new_actor
                else:
                    carry.acting = jax.device_get(new_actor)  # waits for the round
            return
        batch = buffer.sample(rng, c.batch_size)  # step 4
        early = None
        if (self._updates + 1) % c.policy_delay:
            # This update leaves the actor as it is (step 13 runs every policy_delay-th update), so the
            # next action is the same before and after it: dispatch it first, and the env steps on the
            # host while the update runs on the device.
            early = self._act(carry.state.actor, carry.state.obs_norm, carry.episode.obs)
        # Steps 4-15, dispatched asynchronously; also returns pi(s') with the updated actor.
        carry.state, m, ahead = self._update_and_act(carry.state, batch, carry.episode.obs)
        self._ahead = early if early is not None else ahead
        self._updates += 1
        self._metrics.append(m)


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
