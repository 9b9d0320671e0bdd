"""TD7's schedule on the classic loop: when it trains, what it acts with, and its policy checkpoints.

As the authors' main.py and TD7.py run it (sfujim/TD7):

- uniform random actions until the first episode that ends after ``start_steps`` env steps; from then on
  the current actor (reading the fixed encoder's z_s) plus N(0, expl_noise) explores;
- with ``policy_checkpoints`` (the default) no update happens during an episode: each episode's end is an
  assessment of the current policy (``CheckpointSchedule``) and then a burst of as many updates as the
  assessed episodes had steps; without it, one update per env step as TD3;
- the checkpoint policy (the actor and the fixed encoder as they were when the last assessment passed) is
  what evaluation, ``td3 eval``, ``td3 video`` and ``td3 export`` use.

A checkpoint of the run holds all of it (the learner's TD7State, LAP's priorities and max priority, the
schedule's counters), so a resumed td7 run equals an uninterrupted one bit for bit.
"""

from __future__ import annotations

import functools
from dataclasses import asdict, dataclass
from typing import Any, cast

import jax
import numpy as np

from td3.agent.lap import PrioritizedReplay
from td3.agent.replay import ReplayBuffer
from td3.agent.td7 import TD7, TD7State
from td3.agent.update import Batch
from td3.errors import CheckpointError
from td3.training.classic import Carry, ClassicLoop, Episode

_NO_RETURN = 1e8  # the authors' sentinels: min_return starts at 1e8, best_min_return at -1e8


@dataclass
class CheckpointSchedule:
    """The authors' maybe_train_and_checkpoint and train_and_reset, as host state and two calls.

    ``episode_end(length, ret)`` after each training episode says whether the current policy becomes the
    checkpoint policy now and how many updates to run; ``before_update(updates_done)`` runs before each
    of those updates (where, after ``after`` updates, assessments lengthen to ``episodes`` episodes and the
    best minimum return is scaled by ``reset_weight``).
    """

    episodes: int = 20  # max_eps_when_checkpointing
    after: int = 750_000  # steps_before_checkpointing, in updates
    reset_weight: float = 0.9
    eps_since_update: int = 0
    timesteps_since_update: int = 0
    max_eps_before_update: int = 1
    min_return: float = _NO_RETURN
    best_min_return: float = -_NO_RETURN

    def episode_end(self, length: int, ret: float) -> tuple[bool, int]:
        """(make the current policy the checkpoint policy, updates to run now)."""
        self.eps_since_update += 1
        self.timesteps_since_update += length
        self.min_return = min(self.min_return, ret)
        if self.min_return < self.best_min_return:  # the assessment fails early: train on
            return False, self._reset()
        if self.eps_since_update == self.max_eps_before_update:  # passed: a new checkpoint policy
            self.best_min_return = self.min_return
            return True, self._reset()
        return False, 0

    def _reset(self) -> int:
        updates = self.timesteps_since_update
        self.eps_since_update, self.timesteps_since_update, self.min_return = 0, 0, _NO_RETURN
        return updates

    def before_update(self, updates_done: int) -> None:
        if updates_done == self.after:
            self.best_min_return *= self.reset_weight
            self.max_eps_before_update = self.episodes

    def to_json(self) -> dict[str, Any]:
        return asdict(self)


def _update(agent: TD7, state: TD7State, batch: Batch) -> tuple[TD7State, dict[str, jax.Array], jax.Array]:
    return agent.update(state, batch)


_update_jit = jax.jit(_update, static_argnums=0, donate_argnums=1)
_checkpoint_jit = jax.jit(lambda agent, state: agent.checkpoint(state), static_argnums=0, donate_argnums=1)


class TD7Loop(ClassicLoop):
    """The classic loop with TD7's learner and schedule (td3.training.lifecycle drives it)."""

    agent: TD7

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._td7_update = functools.partial(_update_jit, self.agent)
        self._td7_checkpoint = functools.partial(_checkpoint_jit, self.agent)

    # -- state -------------------------------------------------------------------------------

    def _new_buffer(self) -> ReplayBuffer:
        cls = PrioritizedReplay if self.config.lap else ReplayBuffer
        return cls(self.config.buffer_size, self.agent.obs_dim, self.agent.act_dim)

    def _buffer_from(self, arrays: dict[str, np.ndarray]) -> ReplayBuffer:
        return (PrioritizedReplay if self.config.lap else ReplayBuffer).from_arrays(arrays)

    def fresh(self) -> Carry:
        carry = super().fresh()
        c = self.config
        carry.schedule = CheckpointSchedule(
            c.checkpoint_episodes, c.checkpoint_after, c.checkpoint_reset_weight
        )
        carry.allow_train = False
        return carry

    def save_groups(self, carry: Carry) -> tuple[dict[str, dict[str, np.ndarray]], dict[str, Any]]:
        groups, meta = super().save_groups(carry)
        meta["td7"] = {"allow_train": carry.allow_train, "schedule": carry.schedule.to_json()}
        return groups, meta

    def restore(self, groups: dict[str, dict[str, np.ndarray]], meta: dict[str, Any]) -> Carry:
        carry = super().restore(groups, meta)
        try:
            td7 = meta["td7"]
            carry.allow_train = bool(td7["allow_train"])
            carry.schedule = CheckpointSchedule(**td7["schedule"])
        except (KeyError, TypeError) as err:
            raise CheckpointError(f"checkpoint in {self.run_dir} lacks td7's schedule ({err})") from None
        return carry

    # -- acting and learning -----------------------------------------------------------------

    def _mean_action(self, carry: Carry) -> Any:
        return self._act(self.agent.exploring(cast(TD7State, carry.state)), None, carry.episode.obs)

    def _random(self, carry: Carry) -> bool:
        return not carry.allow_train

    def _learn(self, carry: Carry, ended: tuple[int, float] | None) -> None:
        c = self.config
        if carry.allow_train and not c.policy_checkpoints:
            self._train(carry, 1)
        if ended is not None:
            if carry.allow_train and c.policy_checkpoints:
                checkpoint_now, updates = carry.schedule.episode_end(*ended)
                if checkpoint_now:
                    carry.state = self._td7_checkpoint(carry.state)
                self._train(carry, updates)
            if carry.t > c.start_steps:  # the authors' t >= timesteps_before_training, t counted from 0
                carry.allow_train = True

    def _train(self, carry: Carry, updates: int) -> None:
        """``updates`` of TD7's update, each on a batch sampled after the previous one's priorities."""
        c, buffer, rng = self.config, carry.buffer, carry.rng
        assert self._updates is not None  # advance set it before the first step
        lap_buffer = cast(PrioritizedReplay, buffer)  # what _new_buffer makes where c.lap: used only then
        for _ in range(updates):
            if c.policy_checkpoints:
                carry.schedule.before_update(self._updates)
            if c.lap:
                batch, idx = lap_buffer.sample_prioritized(rng, c.batch_size)
            else:
                batch, idx = buffer.sample(rng, c.batch_size), None
            carry.state, m, prio = self._td7_update(carry.state, batch)
            self._updates += 1
            self._metrics.append(m)
            if idx is not None:
                lap_buffer.update_priority(idx, np.asarray(prio))
                if self._updates % c.target_update_rate == 0:
                    lap_buffer.reset_max_priority()

    def evaluate(self, carry: Carry) -> tuple[np.ndarray, np.ndarray | None]:
        return self._evaluate_params(self.agent.deployed(cast(TD7State, carry.state)))


__all__ = ["CheckpointSchedule", "Episode", "TD7Loop"]
